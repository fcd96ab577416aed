"""The open-loop choice probe (``eval.choice_probe``): the classifier against an angle-based
float64 re-derivation, the paired report against hand counts, and the replay against the
policy's public step on a tiny random-weight policy (the same noise drawn by hand)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax.config import MEMORYLESS, TempoFitConfig
from tempofit_jax.envs import scene as S
from tempofit_jax.envs.tasks import stove
from tempofit_jax.eval import alias_probe as ap
from tempofit_jax.eval import choice_probe as cp
from tempofit_jax.models import pi0
from tempofit_jax.policy import make_policy

from eval_common import tiny_bundle_and_episodes


# ---------------------------------------------------------------- classify
def _reference(chunks, hand, xy, valid, right, max_delta, still):
    """Per chunk: the valid option whose bearing from the hand is nearest the travel's bearing."""
    e, n = chunks.shape[:2]
    out = np.zeros((e, n), np.int8)
    for i in range(e):
        for j in range(n):
            tx, ty = max_delta * chunks[i, j, :, :2].sum(0)
            if np.hypot(tx, ty) < still:
                continue
            gap = []
            for m in range(xy.shape[1]):
                d = np.arctan2(xy[i, m, 1] - hand[i, 1], xy[i, m, 0] - hand[i, 0]) - np.arctan2(ty, tx)
                gap.append(abs((d + np.pi) % (2 * np.pi) - np.pi) if valid[i, m] else np.inf)
            out[i, j] = cp.RIGHT if int(np.argmin(gap)) == right[i] else cp.WRONG
    return out


def test_classify_matches_the_bearing_reference():
    rng = np.random.default_rng(3)
    e, n, m = 12, 40, 4
    hand = rng.uniform(-0.1, 0.1, (e, 2))
    xy = rng.uniform(-0.3, 0.3, (e, m, 2))
    valid = rng.uniform(size=(e, m)) < 0.7
    right = rng.integers(0, m, e)
    valid[np.arange(e), right] = True
    chunks = rng.uniform(-1, 1, (e, n, 10, 4)) * rng.uniform(0, 1, (e, n, 1, 1))
    got = cp.classify(chunks, hand, xy, valid, right, max_delta=0.02, still=0.03)
    want = _reference(chunks, hand, xy, valid, right, 0.02, 0.03)
    np.testing.assert_array_equal(got, want)
    assert {cp.RIGHT, cp.WRONG, cp.STILL} <= set(np.unique(got).tolist())


def test_classify_hand_made_moves():
    hand = np.zeros((1, 2))
    xy = np.array([[[0.0, 0.2], [-0.2, 0.0], [0.2, 0.0]]])
    step = lambda dx, dy: np.tile([dx, dy, 0.0, -1.0], (10, 1))
    chunks = np.stack([step(0, 1), step(-1, 0.1), step(1, 0), step(0.01, 0.01)])[None]
    got = cp.classify(chunks, hand, xy, np.array([[True, True, False]]), np.array([0]), max_delta=0.02, still=0.02)
    # up: right; left: the left option; right: the right option is invalid -> nearest valid is
    # "up" (90 degrees off, against 180 for the left one): right; a tiny move: still
    np.testing.assert_array_equal(got, [[cp.RIGHT, cp.WRONG, cp.RIGHT, cp.STILL]])


def test_classify_refuses_bad_shapes_and_invalid_right_options():
    hand, xy, valid, right = np.zeros((2, 2)), np.zeros((2, 3, 2)), np.ones((2, 3), bool), np.zeros(2, int)
    chunks = np.zeros((2, 5, 10, 4))
    with pytest.raises(ValueError, match=r"hand must have shape \(2, 2\)"):
        cp.classify(chunks, hand[:1], xy, valid, right, max_delta=0.02, still=0.02)
    with pytest.raises(ValueError, match=r"valid must have shape \(2, 3\)"):
        cp.classify(chunks, hand, xy, valid[:, :2], right, max_delta=0.02, still=0.02)
    bad = valid.copy()
    bad[1, 0] = False
    with pytest.raises(ValueError, match="right option must be a valid row"):
        cp.classify(chunks, hand, xy, bad, right, max_delta=0.02, still=0.02)


# ---------------------------------------------------------------- the report
def test_report_pairs_episodes_over_present_calls():
    # 3 episodes, 2 calls, 4 samples; episode 2 has ended before call 1
    base = np.array([[[1, 1, -1, 0], [1, -1, -1, -1]],
                     [[1, 1, 1, 1], [1, 1, 1, 1]],
                     [[-1, -1, -1, -1], [1, 1, 1, 1]]])
    other = np.array([[[1, 1, 1, 0], [1, 1, -1, -1]],
                      [[1, 1, 1, 1], [1, 1, 1, 0]],
                      [[-1, -1, -1, -1], [-1, -1, -1, -1]]])
    present = np.array([[True, True], [True, True], [True, False]])
    rep = cp.choice_report({"memoryless": base, "tempofit": other}, present, groups=np.array([3, 4, 3]))
    # path p(right): base (0.5+0.25)/2, (1+1)/2, 0 ; other (0.75+0.5)/2, (1+0.75)/2, 0
    d = np.array([0.625 - 0.375, 0.875 - 1.0, 0.0])
    row = rep["path"]["tempofit"]
    assert row["d_right"] == pytest.approx(d.mean()) and (row["up"], row["down"]) == (1, 1)
    assert rep["path"]["memoryless"]["right"] == pytest.approx((0.375 + 1 + 0) / 3)
    assert rep["path"]["tempofit"]["still"] == pytest.approx((0.25 / 2 + 0.25 / 2 + 0) / 3)
    lo, hi = row["d_right_ci95"]
    assert d.min() <= lo <= row["d_right"] <= hi <= d.max()
    # call 1 counts only episodes 0 and 1
    o1 = rep["offsets"][1]
    assert o1["memoryless"]["episodes"] == 2 and o1["tempofit"]["right"] == pytest.approx((0.5 + 0.75) / 2)
    assert rep["groups"][3]["tempofit"]["d_right"] == pytest.approx((d[0] + d[2]) / 2)
    assert rep["groups"][4]["tempofit"]["episodes"] == 1
    with pytest.raises(ValueError, match="base variant"):
        cp.choice_report({"tempofit": other}, present)
    with pytest.raises(ValueError, match="present"):
        cp.choice_report({"memoryless": base[:, :1]}, present)
    with pytest.raises(ValueError, match="offset 0"):
        cp.choice_report({"memoryless": base}, np.array([[True, True], [False, True], [True, True]]))


def test_plan_change_against_a_loop_over_draws():
    rng = np.random.default_rng(3)
    e, o, n, ah, da, md = 3, 2, 4, 5, 3, 0.05
    base = rng.uniform(-1, 1, (e, o, n, ah, da))
    other = base.copy()
    other[0, 0, 1, :, 0] += 0.2  # one draw moved: its travel shifts by md * ah * 0.2 along x
    other[1] = rng.uniform(-1, 1, (o, n, ah, da))
    present = np.array([[True, True], [True, False], [True, True]])
    cb = rng.choice([cp.RIGHT, cp.WRONG, cp.STILL], (e, o, n))
    co = cb.copy()
    co[2, 1, :3] = np.where(cb[2, 1, :3] == cp.RIGHT, cp.WRONG, cp.RIGHT)
    ch = cp.plan_change({"memoryless": base, "tempofit": other}, {"memoryless": cb, "tempofit": co}, present,
                        base="memoryless", max_delta=md)
    shift, travel, flip, cnt = 0.0, 0.0, 0, 0
    for i in range(e):
        for j in range(o):
            if not present[i, j]:
                continue
            for k in range(n):
                tb, to = md * base[i, j, k, :, :2].sum(0), md * other[i, j, k, :, :2].sum(0)
                shift += float(np.hypot(*(to - tb)))
                travel += float(np.hypot(*to))
                flip += int(co[i, j, k] != cb[i, j, k])
                cnt += 1
    row = ch["tempofit"]
    assert row["shift_m"] == pytest.approx(shift / cnt) and row["travel_m"] == pytest.approx(travel / cnt)
    assert row["flip"] == pytest.approx(3 / cnt) and flip == 3
    assert ch["memoryless"]["shift_m"] == 0.0 and ch["memoryless"]["flip"] == 0.0
    # only the moved draw of episode 0 counts there: restrict to it
    only0 = np.zeros_like(present)
    only0[0, 0] = True
    ch0 = cp.plan_change({"memoryless": base, "tempofit": other}, {"memoryless": cb, "tempofit": co}, only0,
                         base="memoryless", max_delta=md)
    assert ch0["tempofit"]["shift_m"] == pytest.approx(md * ah * 0.2 / n)
    assert "| tempofit |" in cp.plan_change_markdown(ch, "memoryless")
    with pytest.raises(ValueError, match="base variant"):
        cp.plan_change({"tempofit": other}, {"tempofit": co}, present, base="memoryless", max_delta=md)
    with pytest.raises(ValueError, match="different variants"):
        cp.plan_change({"memoryless": base, "tempofit": other}, {"memoryless": cb}, present, base="memoryless",
                       max_delta=md)
    with pytest.raises(ValueError, match="expected"):
        cp.plan_change({"memoryless": base, "tempofit": other[:, :, :2]}, {"memoryless": cb, "tempofit": co[:, :, :2]},
                       present, base="memoryless", max_delta=md)


# ---------------------------------------------------------------- the replay
@pytest.fixture(scope="module")
def setup():
    lengths = (13, 9, 15)
    b, dev = tiny_bundle_and_episodes(lengths, "turn on the stove")
    calls = ap.DecisionCalls(start=np.array([0, 13, 22]), length=np.array(lengths), call=np.array([4, 3, 5]),
                             label=np.zeros(3, np.int64))
    tf = TempoFitConfig(capacity=3, write_every=2)
    variants = {"memoryless": MEMORYLESS, "tempofit": tf, "placebo": dataclasses.replace(tf, gain=0.0)}
    chunks = cp.replay_chunks(b, dev, calls, variants, replan_every=2, samples=3, offsets=2, seed=7)
    return b, dev, calls, tf, chunks


def test_replay_samples_the_policys_own_cache_with_shared_noise(setup):
    b, data, calls, tf, chunks = setup
    params = jax.tree.map(jnp.asarray, b.params)
    m = b.model
    noise = jax.random.normal(jax.random.key(7), (2, 3, 3, m.action_horizon, m.action_dim), jnp.float32)
    assert chunks["tempofit"].shape == (3, 2, 3, m.action_horizon, 4)
    for name, cfg in (("tempofit", tf), ("memoryless", MEMORYLESS)):
        pol = make_policy(m, cfg, num_steps=m.num_flow_steps)
        for e in range(3):
            for o in range(2):
                c = int(calls.call[e]) + o
                fr = lambda i: [calls.start[e] + min(i * 2, calls.length[e] - 1)]
                st = pol.init_state(1, jax.random.key(0))
                for i in range(c):  # the public step: what a rollout of these frames stores
                    _, st = pol.step(params, st, ap.batch_at(b, data, np.asarray(fr(i)))["obs"])
                cache, _ = pol.prefix_fn(params, st, ap.batch_at(b, data, np.asarray(fr(c)))["obs"])
                for j in range(3):
                    a = pi0.sample_from_cache(params, pol.prefix_config, cache, noise[o, j, e][None],
                                              num_steps=pol.num_steps)
                    np.testing.assert_allclose(chunks[name][e, o, j], np.asarray(b.adapter.actions_to_env(a))[0],
                                               rtol=1e-4, atol=1e-4, err_msg=f"{name} e={e} o={o} j={j}")


def test_replay_placebo_plans_as_memoryless_and_tempofit_does_not(setup):
    _, _, _, _, chunks = setup
    np.testing.assert_allclose(chunks["placebo"], chunks["memoryless"], rtol=1e-5, atol=1e-5)
    assert np.abs(chunks["tempofit"] - chunks["memoryless"]).max() > 1e-3


def test_replay_refuses_bad_arguments(setup):
    b, data, calls, tf, _ = setup
    from tempofit_jax.eval.variants import FrameStacking

    with pytest.raises(ValueError, match="samples and offsets"):
        cp.replay_chunks(b, data, calls, {"t": tf}, replan_every=2, samples=0)
    with pytest.raises(ValueError, match="not TempoFitConfigs"):
        cp.replay_chunks(b, data, calls, {"fs": FrameStacking(2)}, replan_every=2, samples=1)


# ---------------------------------------------------------------- recording the lead
@pytest.fixture(scope="module")
def recorded(setup):
    b = setup[0]
    env = b.make_env("stove_toggle")
    kw = dict(episodes=3, batch=3, seed=5, replan_every=2, offsets=3, record_steps=40, env=env)
    return env, cp.record_decisions(b, "stove_toggle", **kw), cp.record_decisions(b, "stove_toggle", driver=MEMORYLESS, **kw)


def test_record_decisions_hands_over_at_the_guides_step_and_the_driver_takes_over(recorded):
    env, (d_ex, dec_ex, n_ex), (d_ml, dec_ml, n_ml) = recorded
    assert n_ex == n_ml == 3
    np.testing.assert_array_equal(dec_ex.handover, dec_ml.handover)
    # the decision call is the last one at or before the handover: its frame shows no driven step
    np.testing.assert_array_equal(dec_ex.calls.call, dec_ex.handover // 2)
    assert dec_ex.present[:, 0].all() and dec_ex.present.shape == (dec_ex.calls.call.size, 3)
    # the stove's options at the decision: the pot (right) and the switch, the hand home
    np.testing.assert_allclose(dec_ex.hand[:, 0], np.broadcast_to(S.HAND_HOME[:2], dec_ex.hand[:, 0].shape), atol=2e-3)
    np.testing.assert_array_equal(dec_ex.right, 0)
    np.testing.assert_allclose(dec_ex.xy[:, 0, 1], np.broadcast_to(stove.SWITCH, dec_ex.xy[:, 0, 1].shape))
    st_ex, st_ml = np.asarray(d_ex.state), np.asarray(d_ml.state)
    for e in range(dec_ex.calls.call.size):
        s, h = int(dec_ex.calls.start[e]), int(dec_ex.handover[e])
        # the same expert lead up to the handover (its frames and proprio), the driver's own after
        np.testing.assert_array_equal(st_ex[s:s + h + 1], st_ml[s:s + h + 1])
        assert np.abs(st_ex[s + h + 2:s + h + 6] - st_ml[s + h + 2:s + h + 6]).max() > 1e-4
    # the expert heads for the pot from the decision; its recorded moves say so
    kw = dict(max_delta=env.config.max_delta, still=0.02)
    got = cp.classify(dec_ex.expert[:, 0, None], dec_ex.hand[:, 0], dec_ex.xy[:, 0], dec_ex.valid[:, 0],
                      dec_ex.right[:, 0], **kw)
    assert np.all(got == cp.RIGHT)


def test_record_decisions_refuses_a_task_without_options(setup):
    with pytest.raises(ValueError, match="no decision options"):
        cp.record_decisions(setup[0], "return_to_pad", episodes=1, batch=1, seed=0, replan_every=2)
