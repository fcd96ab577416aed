"""The aliasing probe (``eval.alias_probe``): its choice of decision calls and of the memory's
reach against a hand count and the memory's own FIFO, the read-out against a float64 primal
ridge and grouped-leakage properties, and the replay against the policy's public step."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax.config import MEMORYLESS, TempoFitConfig
from tempofit_jax.eval import alias_probe as ap
from tempofit_jax.memory import state as mstate
from tempofit_jax.policy import make_policy
from tempofit_jax.train.data import chunk_indices

from eval_common import tiny_bundle_and_episodes


# ---------------------------------------------------------------- decision calls, reach
def _episode(n_cubes, in_bin):
    in_bin = np.asarray(in_bin)
    return np.arange(in_bin.size), in_bin, np.full(in_bin.size, n_cubes)


def test_decision_calls_hand_counted():
    # ep 0: 3 cubes, the first cube lands at step 5 -> first even step with in_bin == 1 is 6 (call 3)
    # ep 1: 4 cubes, second cube at step 8 -> call 4; ep 2: 4 cubes, never two in -> left out
    # ep 3: 3 cubes, lands at step 2 (even) -> call 1
    eps = [_episode(3, [0] * 5 + [1] * 7), _episode(4, [0] * 3 + [1] * 5 + [2] * 4),
           _episode(4, [0] * 4 + [1] * 6), _episode(3, [0, 0, 1, 1, 2])]
    step, in_bin, n = (np.concatenate([e[i] for e in eps]) for i in range(3))
    eid = np.repeat(np.arange(4), [e[0].size for e in eps])
    got = ap.decision_calls(eid, step, in_bin, n, replan_every=2)
    np.testing.assert_array_equal(got.call, [3, 4, 1])
    np.testing.assert_array_equal(got.label, [3, 4, 3])
    np.testing.assert_array_equal(got.start, [0, 12, 34])
    np.testing.assert_array_equal(got.length, [12, 12, 5])


def test_decision_calls_refuse_partial_episodes_and_bad_shapes():
    step, in_bin, n = _episode(3, [0, 1, 1])
    with pytest.raises(ValueError, match="step 0, 1"):
        ap.decision_calls(np.zeros(3, int), step + 1, in_bin, n, 2)
    with pytest.raises(ValueError, match=r"in_bin must have shape \(3,\)"):
        ap.decision_calls(np.zeros(3, int), step, in_bin[:2], n, 2)
    with pytest.raises(ValueError, match="replan_every"):
        ap.decision_calls(np.zeros(3, int), step, in_bin, n, 0)


@pytest.mark.parametrize("capacity,every", [(3, 1), (4, 3), (8, 2)])
def test_reach_is_the_oldest_frame_the_fifo_holds(capacity, every):
    # the memory's own write (FIFO ring, stride k): after calls 0 .. c-1 the oldest valid slot
    # holds call reach_call(c)
    mem = mstate.init(1, 1, capacity, 1, 1, 1, jnp.float32)
    kv = jnp.zeros((1, 1, 1, 1, 1))
    for c in range(1, 30):
        mem = mstate.write(mem, kv, kv, jnp.ones((1, 1), bool), every=every)
        stored = np.asarray(mem.tau)[0][np.asarray(mem.slot_valid)[0]]
        assert ap.reach_call(np.array([c]), capacity, every)[0] == stored.min(), (c, stored)


# ---------------------------------------------------------------- read-out
def test_ridge_dual_equals_primal_float64():
    rng = np.random.default_rng(1)
    x, y, xt = rng.normal(size=(12, 30)), np.sign(rng.normal(size=12)), rng.normal(size=(5, 30))
    lam = 0.3
    got = ap._ridge_predict(x, y, xt, lam)
    mu = x.mean(0)
    a, b = x - mu, xt - mu
    s = np.sqrt(np.mean(a * a))
    a, b = a / s, b / s
    d = a.shape[1]
    # primal: min ||a w + m - y||² + λ d ||w||²  (the dual's Gram is a aᵀ / d)
    w = np.linalg.solve(a.T @ a + lam * d * np.eye(d), a.T @ (y - y.mean()))
    np.testing.assert_allclose(got, b @ w + y.mean(), rtol=1e-9, atol=1e-9)


def test_grouped_folds_keep_groups_whole():
    g = np.repeat(np.arange(11), 3)
    f = ap.grouped_folds(g, 4, seed=3)
    for grp in range(11):
        assert np.unique(f[g == grp]).size == 1
    assert set(f.tolist()) == {0, 1, 2, 3}
    with pytest.raises(ValueError, match="n_folds"):
        ap.grouped_folds(g, 12)


def test_decode_separable_and_chance():
    rng = np.random.default_rng(2)
    y = np.repeat([3, 4], 40)
    x = rng.normal(size=(80, 50))
    x[:, 0] += np.where(y == 4, 3.0, -3.0)
    sep = ap.decode(x, y, np.arange(80))
    assert sep["balanced_accuracy"] >= 0.95
    null = ap.decode(rng.normal(size=(80, 50)), y, np.arange(80))
    assert 0.3 <= null["balanced_accuracy"] <= 0.7
    with pytest.raises(ValueError, match="two values"):
        ap.decode(x, np.full(80, 3), np.arange(80))


def test_decode_does_not_leak_across_a_group():
    # five identical copies of a random vector per group, a random label per group: held-out
    # groups carry nothing, but a fold that split a group would recognise its copies
    rng = np.random.default_rng(4)
    lab = rng.permutation(np.repeat([0, 1], 20))
    x = np.repeat(rng.normal(size=(40, 60)), 5, axis=0)
    grouped = ap.decode(x, np.repeat(lab, 5), np.repeat(np.arange(40), 5))
    assert grouped["balanced_accuracy"] <= 0.75
    ungrouped = ap.decode(x, np.repeat(lab, 5), np.arange(200))  # the leak the grouping prevents
    assert ungrouped["balanced_accuracy"] >= 0.9


# ---------------------------------------------------------------- replay
@pytest.fixture(scope="module")
def setup():
    lengths = (13, 9, 15)
    b, dev = tiny_bundle_and_episodes(lengths, "put two cubes in the bin")
    calls = ap.DecisionCalls(start=np.array([0, 13, 22]), length=np.array(lengths), call=np.array([4, 3, 5]),
                             label=np.array([3, 4, 3]))
    tf = TempoFitConfig(capacity=3, write_every=2)
    rep = ap.replay_features(b, dev, calls, tempofit=tf, replan_every=2, offsets=2)
    return b, dev, calls, tf, rep


def _frame_batch(b, data, frames):
    return ap.batch_at(b, data, np.asarray(frames))


def test_replay_matches_the_policy_step(setup):
    b, data, calls, tf, rep = setup
    params = jax.tree.map(jnp.asarray, b.params)
    pol = make_policy(b.model, tf, num_steps=b.model.num_flow_steps)
    depth = b.model.depth
    for o in range(2):
        for e in range(3):
            c = int(calls.call[e]) + o
            last = calls.length[e] - 1
            fr = lambda i: [calls.start[e] + min(i * 2, last)]
            st = pol.init_state(1, jax.random.key(0))
            for i in range(c):  # the public step: what a rollout of these frames stores
                _, st = pol.step(params, st, _frame_batch(b, data, fr(i))["obs"])
            obs = _frame_batch(b, data, fr(c))["obs"]
            cache, _ = pol.prefix_fn(params, st, obs)
            ml, _ = make_policy(b.model, MEMORYLESS).prefix_fn(
                params, make_policy(b.model, MEMORYLESS).init_state(1, jax.random.key(0)), obs)
            for l in range(depth):
                for src, ca in (("tempofit", cache), ("memoryless", ml)):
                    want = np.concatenate([np.asarray(ca.k[l, 0]), np.asarray(ca.v[l, 0])], -1)
                    want = np.where(np.asarray(ca.mask[0])[:, None, None], want, 0).reshape(want.shape[0], -1)
                    got = rep["features"][src][o, e, l].astype(np.float32)
                    np.testing.assert_allclose(got, want, rtol=2e-3, atol=2e-3, err_msg=f"{src} o={o} e={e} l={l}")
            np.testing.assert_allclose(
                rep["actions"]["expert"][o, e],
                np.asarray(b.adapter.actions_to_model(np.asarray(data.actions)[np.asarray(
                    chunk_indices(jnp.asarray(fr(c)), data.episode_end, b.model.action_horizon))][0])),
                rtol=1e-6, atol=1e-6)
            assert rep["valid"][o, e] == (c * 2 <= last)


def test_replay_memory_moves_only_its_layers_and_above(setup):
    b, data, calls, tf, rep = setup
    first = min(tf.resolved_layers(b.model.depth))
    f_tf, f_ml = rep["features"]["tempofit"], rep["features"]["memoryless"]
    np.testing.assert_array_equal(f_tf[:, :, :first], f_ml[:, :, :first])
    assert np.abs(f_tf[:, :, first:].astype(np.float32) - f_ml[:, :, first:].astype(np.float32)).max() > 1e-2


def test_reach_features_are_the_oldest_stored_frame(setup):
    b, data, calls, tf, rep = setup
    params = jax.tree.map(jnp.asarray, b.params)
    ml = make_policy(b.model, MEMORYLESS)
    r = ap.reach_call(calls.call, tf.capacity, tf.write_every)
    frames = calls.start + np.minimum(r * 2, calls.length - 1)
    cache, _ = ml.prefix_fn(params, ml.init_state(3, jax.random.key(0)), _frame_batch(b, data, frames)["obs"])
    want = np.concatenate([np.asarray(cache.k), np.asarray(cache.v)], -1)[:, :, :, 0]  # [L,B,P,2H]
    want = np.where(np.asarray(cache.mask)[None, :, :, None], want, 0)
    np.testing.assert_allclose(rep["features"]["reach"][0].astype(np.float32), want.transpose(1, 0, 2, 3),
                               rtol=2e-3, atol=2e-3)


def test_replay_refuses_bad_arguments(setup):
    b, data, calls, tf, _ = setup
    with pytest.raises(ValueError, match="enabled"):
        ap.replay_features(b, data, calls, tempofit=MEMORYLESS, replan_every=2)
    with pytest.raises(ValueError, match="offsets"):
        ap.replay_features(b, data, calls, tempofit=tf, replan_every=2, offsets=0)
    with pytest.raises(ValueError, match="layers"):
        ap.replay_features(b, data, calls, tempofit=tf, replan_every=2, layers=(9,))


def test_ridge_from_the_gram_equals_the_feature_form():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(20, 40)) * 3 + 1
    y = np.sign(rng.normal(size=20))
    tr, te = np.arange(14), np.arange(14, 20)
    for lam in (1e-3, 0.5, 10.0):
        np.testing.assert_allclose(ap._ridge_predict_gram(x @ x.T, tr, te, y[tr], lam, 40),
                                   ap._ridge_predict(x[tr], y[tr], x[te], lam), rtol=1e-8, atol=1e-8)


def test_recorded_policy_episodes_keep_every_frame_with_its_info(setup):
    from tempofit_jax.envs.rollout import make_rollout
    from tempofit_jax.eval.harness import policy_fns
    from tempofit_jax.train.demos import concat_demos

    b = setup[0]
    env = b.make_env("two_in_bin", max_steps=6)
    pol, policy_fn, reset_fn = policy_fns(b, MEMORYLESS, 2)
    run = jax.jit(make_rollout(env, policy_fn, 2, replan_every=2, reset_fn=reset_fn, privileged=True,
                               record=True, jit=False))
    params = jax.tree.map(jnp.asarray, b.params)
    state = lambda key: (params, pol.init_state(2, key), jnp.zeros((2,), bool))
    parts, info, success = ap.recorded_episodes(env, run, 2, 2, 7, state)
    assert success.shape == (4,) and len(parts) == 2
    eid = np.concatenate([p["episode_id"] for p in parts])
    np.testing.assert_array_equal(eid, np.repeat(np.arange(4), 6))  # every episode runs all 6 steps
    np.testing.assert_array_equal(info["step"], np.tile(np.arange(6), 4))
    assert set(np.unique(info["n_cubes"]).tolist()) <= {3, 4}
    assert info["objects"].shape == (24, 4, 3)
    # the first batch again, by hand: its frames are the recorded observations
    r = run(state(jax.random.fold_in(jax.random.key(7), 0)), jax.random.fold_in(jax.random.key(7), 0))
    cam = b.model.camera_names[0]
    np.testing.assert_array_equal(parts[0]["images"][cam][:6], np.asarray(r.frames[cam])[:, 0])
    concat_demos(parts)  # a valid FrameData


def test_input_features_and_report_read_the_probed_frames(setup):
    b, data, calls, tf, rep = setup
    inp = ap.input_features(data, calls, replan_every=2, offsets=2)
    cam = b.model.camera_names[0]
    f = calls.start + np.minimum((calls.call + 1) * 2, calls.length - 1)
    np.testing.assert_array_equal(inp[f"camera:{cam}"][1], np.asarray(data.images[cam])[f].reshape(3, -1))
    np.testing.assert_array_equal(inp["proprio"][0], np.asarray(data.state)[calls.start + calls.call * 2])
    # three episodes cannot fill two folds per label: the read-outs are skipped, the rest reported
    r = ap.alias_report(rep, calls, n_folds=2, inputs=inp)
    assert [row["episodes"] for row in r["offsets"]] == rep["valid"].sum(1).tolist()
    assert all(not row["decode"] and not row["inputs"] for row in r["offsets"])
    assert set(r["offsets"][0]["agreement"]) == {"memoryless", "tempofit"}
