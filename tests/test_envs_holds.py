"""The expert's hold modes (``envs.expert``): the settle rule on hand-built states, the fallback,
the refusals, ``hold_statistics`` against a per-step float64 re-derivation, and on the control
task's own expert episodes (physics only, one compile per mode): visible holds solve every
episode, never wait at rest and never restart from a view they waited at, while counted holds
do both; resync leaves the visible expert's own plan where it is.
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax.envs import EnvConfig, make_env
from tempofit_jax.envs import scene as S
from tempofit_jax.envs.expert import (SETTLE_TOL, _plan_one, expert_state, fallback_hold, parse_holds,
                                      hold_statistics, make_expert, seen, settled)
from tempofit_jax.envs.render import no_renderer
from tempofit_jax.envs.rollout import make_rollout

from expert_common import replay_expert_plan

TASK = "two_in_bin_open"
B = 6
MAX_DELTA = 0.02


class _TwoPoints:
    """A plan of two waypoints: close the gripper at P (hold 3), then go to Q."""

    P = np.array([0.0, 0.1, 0.1], np.float32)
    Q = np.array([0.2, 0.1, 0.1], np.float32)

    def waypoints(self, info):
        return (jnp.asarray(np.stack([self.P, self.Q])), jnp.asarray([1.0, 1.0], jnp.float32),
                jnp.asarray([3, 0], jnp.int32))


def _info(hand, fingers, grip):
    return {"hand": jnp.asarray(hand, jnp.float32), "fingers": jnp.asarray(fingers, jnp.float32),
            "target": jnp.asarray(_TwoPoints.P), "grip": jnp.float32(grip)}


def _plan(info, idx, count, prev, holds="visible", calm=0, with_calm=False):
    a, i, c, k = _plan_one(_TwoPoints(), MAX_DELTA, 1, 1, False, info, jnp.int32(idx), jnp.int32(count),
                           holds, jnp.asarray(prev, jnp.float32), jnp.int32(calm))
    return (np.asarray(a[0]), int(i), int(c)) + ((int(k),) if with_calm else ())


def test_settled_needs_rest_and_the_waypoints_gripper():
    info = _info(_TwoPoints.P, [0.026, 0.026], 1.0)
    prev = np.asarray(seen(info))
    assert bool(settled(info, prev, 1.0))
    assert not bool(settled(info, prev, -1.0))  # the state's gripper is not the waypoint's
    moved = prev.copy()
    moved[3] += 2 * SETTLE_TOL  # a finger still closing
    assert not bool(settled(info, moved, 1.0))
    moved = prev.copy()
    moved[2] -= 0.5 * SETTLE_TOL  # below the tolerance: at rest
    assert bool(settled(info, moved, 1.0))


def test_visible_hold_ends_at_the_first_settled_view():
    info = _info(_TwoPoints.P, [0.026, 0.026], 1.0)
    rest = np.asarray(seen(info))
    # settled, and the expert has been at the waypoint for a step: it leaves before acting
    a, i, c = _plan(info, 0, 1, rest)
    assert i == 1 and a[0] == pytest.approx(1.0) and abs(a[1]) < 1e-6
    # the same view under counted holds waits out the count
    a, i, c = _plan(info, 0, 1, rest, holds="count")
    assert (i, c) == (0, 2) and np.all(a[:3] == 0)
    # just arrived (count 0): the waypoint's command is executed once first
    a, i, c = _plan(info, 0, 0, rest)
    assert (i, c) == (0, 1) and np.all(a[:3] == 0) and a[3] == 1.0
    # fingers still moving: wait
    moving = rest.copy()
    moving[4] += 0.004
    a, i, c = _plan(info, 0, 1, moving)
    assert (i, c) == (0, 2) and np.all(a[:3] == 0)
    # the gripper executed open (a perturbation, say): wait for the close to happen
    a, i, c = _plan(_info(_TwoPoints.P, [0.05, 0.05], -1.0), 0, 1, rest)
    assert i == 0


def test_a_margin_waits_that_many_settled_views_more():
    info = _info(_TwoPoints.P, [0.026, 0.026], 1.0)
    rest = np.asarray(seen(info))
    for m in (1, 3):
        idx, count, calm, waits = 0, 1, 0, 0
        while idx == 0:
            a, idx, count, calm = _plan(info, idx, count, rest, f"visible+{m}", calm, with_calm=True)
            if idx == 0:
                assert np.all(a[:3] == 0) and calm == waits + 1
                waits += 1
        assert waits == m and calm == 0 and a[0] == pytest.approx(1.0)
    # a view that moves again restarts the margin
    moving = rest.copy()
    moving[4] += 0.004
    _, i, c, k = _plan(info, 0, 3, moving, "visible+2", calm=2, with_calm=True)
    assert (i, k) == (0, 0)
    # counted holds keep no settled-view count
    assert _plan(info, 0, 1, rest, "count", calm=5, with_calm=True)[3] == 0


def test_hold_specs():
    assert parse_holds("count") == ("count", 0) and parse_holds("visible") == ("visible", 0)
    assert parse_holds("visible+1") == ("visible", 1) and parse_holds("visible+16") == ("visible", 16)
    for bad in ("visible+0", "visible+17", "visible+02", "visible+", "visible+x", "count+2", "Visible"):
        with pytest.raises(ValueError, match="holds must be one of .* got " + re.escape(repr(bad))):
            parse_holds(bad)


def test_visible_hold_falls_back_to_a_count_when_nothing_settles():
    info = _info(_TwoPoints.P, [0.03, 0.03], 1.0)
    moving = np.asarray(seen(info)) + 0.01
    idx, count, waited = 0, 0, 0
    while idx == 0:
        _, idx, count = _plan(info, idx, count, moving)
        waited += 1
        assert waited < 100
    assert waited == fallback_hold(3) + 1  # reached (count 1) ... count > fallback


def test_refusals():
    env = make_env(EnvConfig(task=TASK, image_size=8), renderer_factory=no_renderer)
    with pytest.raises(ValueError, match="holds must be one of"):
        make_expert(env, 1, holds="timer")
    with pytest.raises(ValueError, match="replan_every == 1"):
        make_expert(env, 5, advance=1, holds="visible")
    with pytest.raises(ValueError, match="holds='visible\\+2' reads the state"):
        make_expert(env, 2, holds="visible+2")
    from tempofit_jax.train.configs import DataConfig

    with pytest.raises(ValueError, match="DataConfig.expert_holds: holds='visible' .* got 5"):
        DataConfig(expert_holds="visible", replan_every=5)
    with pytest.raises(ValueError, match="DataConfig.expert_holds: holds must be one of"):
        DataConfig(expert_holds="timer", replan_every=1)
    # the demo generator hands the mode to the expert (refused there before anything compiles)
    from tempofit_jax.train.demos import make_recorder

    with pytest.raises(ValueError, match="make_expert: holds='visible'"):
        make_recorder(make_env(EnvConfig(task=TASK, image_size=8), renderer_factory=no_renderer,
                               tokenizer=lambda s: (np.zeros(32, np.int32), np.ones(32, bool))),
                      2, replan_every=2, holds="visible")


def _reference_stats(info, actions, valid, move_tol=1e-6, settle_tol=SETTLE_TOL):
    """Per step, in float64: waits, views at rest, restarts (the definitions of the docstring)."""
    hand, fing, grip = (np.asarray(info[k], np.float64) for k in ("hand", "fingers", "grip"))
    a = np.asarray(actions, np.float64)
    T, nb = valid.shape
    wait = np.zeros((T, nb), bool)
    rest = np.zeros((T, nb), bool)
    for t in range(T):
        for b in range(nb):
            if not valid[t, b]:
                continue
            wait[t, b] = all(abs(a[t, b, k]) <= move_tol for k in range(3)) and (
                np.sign(a[t, b, 3]) == np.sign(grip[t, b]))
            if t > 0:
                d = [abs(hand[t, b, k] - hand[t - 1, b, k]) for k in range(3)] + [
                    abs(fing[t, b, k] - fing[t - 1, b, k]) for k in range(2)]
                rest[t, b] = max(d) < settle_tol
    restarts = blind = longest = 0
    for b in range(nb):
        run = 0
        for t in range(T):
            if valid[t, b] and not wait[t, b] and t > 0 and wait[t - 1, b]:
                restarts += 1
                blind += int(rest[t, b] and rest[t - 1, b])
            run = run + 1 if wait[t, b] else 0
            longest = max(longest, run)
    n = valid.sum()
    return {"steps": int(n), "wait": wait.sum() / n, "wait_at_rest": (wait & rest).sum() / n,
            "restarts": restarts, "restarts_from_rest": blind, "longest_wait": longest}


def test_hold_statistics_match_a_per_step_rederivation():
    rng = np.random.default_rng(0)
    T, nb = 40, 5
    # piecewise-constant hand/finger tracks (rests) with moves, and actions that are often zero
    hand = np.cumsum(rng.normal(0, 0.004, (T, nb, 3)) * (rng.random((T, nb, 1)) < 0.5), 0)
    fing = 0.03 + np.cumsum(rng.normal(0, 0.002, (T, nb, 2)) * (rng.random((T, nb, 1)) < 0.4), 0)
    grip = np.where(rng.random((T, nb)) < 0.5, 1.0, -1.0)
    acts = rng.uniform(-1, 1, (T, nb, 4)) * (rng.random((T, nb, 1)) < 0.5)
    acts[..., 3] = np.where(rng.random((T, nb)) < 0.8, grip, -grip)
    valid = np.arange(T)[:, None] < rng.integers(T // 2, T + 1, nb)[None]
    info = {"hand": hand.astype(np.float32), "fingers": fing.astype(np.float32), "grip": grip}
    got = hold_statistics(info, acts, valid)
    want = _reference_stats(info, acts, valid)
    assert got.keys() == want.keys()
    for k in want:
        assert got[k] == pytest.approx(want[k], rel=1e-12), k
    assert 0 < got["wait_at_rest"] < got["wait"] and got["restarts_from_rest"] > 0


@pytest.fixture(scope="module")
def episodes():
    env = make_env(EnvConfig(task=TASK), renderer_factory=no_renderer)
    out = {}
    for holds in ("count", "visible"):
        pf, rf = make_expert(env, 1, 1, holds=holds)
        run = make_rollout(env, pf, B, replan_every=1, reset_fn=rf, privileged=True, record=True)
        out[holds] = jax.device_get(run(expert_state(B), jax.random.key(5)))
    return env, out


def test_visible_holds_wait_only_while_something_moves(episodes):
    _, res = episodes
    stats = {h: hold_statistics(r.info, r.actions, ~np.asarray(r.done)) for h, r in res.items()}
    assert np.all(res["visible"].success) and np.all(res["count"].success)
    assert stats["visible"]["wait_at_rest"] == 0 and stats["visible"]["restarts_from_rest"] == 0
    assert stats["count"]["wait_at_rest"] > 0.02 and stats["count"]["restarts_from_rest"] >= B
    # every grasp, drop and press still happens: the visible expert is not slower
    assert res["visible"].length.mean() <= res["count"].length.mean()
    # the same scenes (same reset keys): the first frames agree
    np.testing.assert_array_equal(res["visible"].info["objects"][0], res["count"].info["objects"][0])


def test_resync_keeps_the_visible_experts_own_plan(episodes):
    """Replaying the visible planner step by step (with the view one step back as ``prev``)
    reproduces the recorded actions, and ``Task.resync`` never moves its plan."""
    env, res = episodes
    r = res["visible"]
    moved = replay_expert_plan(env, r, holds="visible")
    assert moved == 0, f"resync moved the visible expert's own plan {moved} times"
    assert np.all(np.asarray(r.info["hand"])[0] == np.asarray(S.HAND_HOME, np.float32))


def test_demo_holds_of_a_bundle(tmp_path):
    """The hold mode a bundle's demos used, from its train_config.json (probe_actions labels with it)."""
    import json

    from tempofit_jax.eval.bundle import demo_holds
    from tempofit_jax.eval.demo import BUNDLED_POLICY

    assert demo_holds(BUNDLED_POLICY) == "count"  # stage 10 records it (stages up to 5 predate the field)
    assert demo_holds(tmp_path) == "count"  # no train_config.json
    for value in ("visible", "count"):
        (tmp_path / "train_config.json").write_text(json.dumps({"data": {"expert_holds": value}}))
        assert demo_holds(tmp_path) == value
    (tmp_path / "train_config.json").write_text(json.dumps({"data": {"expert_holds": "timer"}}))
    with pytest.raises(ValueError, match="train_config.json: data.expert_holds: holds must be one of"):
        demo_holds(tmp_path)
