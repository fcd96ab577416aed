"""On-policy action agreement (``eval.agreement``): the statistics against a per-step float64
re-derivation and their limiting cases, the refusals, and the closed-loop run: with a switch
step past the episode's end the executed actions are exactly the policy's own rollout (the
evaluation's episodes), and the labels are the expert's."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval_common import bundle  # noqa: F401 (fixture)
from tempofit_jax.config import MEMORYLESS
from tempofit_jax.eval.agreement import METRICS, agreement_stats, make_agreement_run, markdown

TASK = "stove_toggle"


def _reference(e, p, valid, lo, hi, stop_tol, move_tol):
    """The metrics of one window, step by step in float64."""
    speeds_e, speeds_p, coss, along, stops_p, stops_e, stalls, grips = [], [], [], [], [], [], [], []
    for t in range(max(lo, 0), min(hi, e.shape[0])):
        for b in range(e.shape[1]):
            if not valid[t, b]:
                continue
            x, y = e[t, b, :3].astype(np.float64), p[t, b, :3].astype(np.float64)
            nx, ny = math.sqrt((x * x).sum()), math.sqrt((y * y).sum())
            speeds_e.append(nx)
            speeds_p.append(ny)
            if nx > 1e-6 and ny > 1e-6:
                coss.append(float(x @ y) / (nx * ny))
            along.append(float(x @ y) / nx if nx > 1e-6 else 0.0)
            stops_p.append(ny < stop_tol)
            stops_e.append(nx < stop_tol)
            stalls.append(ny < stop_tol and nx > move_tol)
            grips.append(np.sign(e[t, b, 3]) == np.sign(p[t, b, 3]))
    return {"n": len(speeds_e), "speed_expert": np.mean(speeds_e), "speed_policy": np.mean(speeds_p),
            "cos_median": np.median(coss), "cos_mean": np.mean(coss), "progress": sum(along) / sum(speeds_e),
            "stop_policy": np.mean(stops_p), "stop_expert": np.mean(stops_e), "stall": np.mean(stalls),
            "grip_agree": np.mean(grips)}


def test_stats_match_a_per_step_rederivation():
    rng = np.random.default_rng(3)
    T, B = 37, 5
    e = rng.uniform(-1, 1, (T, B, 4)).astype(np.float32)
    p = rng.uniform(-1, 1, (T, B, 4)).astype(np.float32)
    e[rng.random((T, B)) < 0.2, :3] *= 0.05  # some expert stops
    p[rng.random((T, B)) < 0.3, :3] *= 0.05  # some policy stops
    valid = rng.random((T, B)) < 0.8
    windows = (0, 5, 12, 30, 60)
    rows = agreement_stats(e, p, valid, windows=windows, stop_tol=0.2, move_tol=0.6)
    assert [r["window"] for r in rows] == [[0, 5], [5, 12], [12, 30], [30, 60]]
    for r, (lo, hi) in zip(rows, zip(windows, windows[1:])):
        want = _reference(e, p, valid, lo, hi, 0.2, 0.6)
        assert r["n"] == want["n"]
        for k in METRICS:
            np.testing.assert_allclose(r[k], want[k], rtol=1e-12, atol=1e-12, err_msg=k)


def test_limiting_cases_and_empty_windows():
    rng = np.random.default_rng(4)
    e = rng.uniform(-1, 1, (20, 3, 4))
    valid = np.ones((20, 3), bool)
    same, = agreement_stats(e, e.copy(), valid, windows=(0, 20))
    assert same["cos_median"] == pytest.approx(1.0) and same["progress"] == pytest.approx(1.0)
    assert same["grip_agree"] == 1.0 and same["stall"] == 0.0
    assert same["stop_policy"] == same["stop_expert"]
    still = np.zeros_like(e)
    still[..., 3] = -np.sign(e[..., 3])
    zero, = agreement_stats(e, still, valid, windows=(0, 20), stop_tol=0.1, move_tol=0.5)
    assert zero["progress"] == 0.0 and zero["stop_policy"] == 1.0 and zero["grip_agree"] == 0.0
    assert zero["stall"] == pytest.approx((np.linalg.norm(e[..., :3], axis=-1) > 0.5).mean())
    assert math.isnan(zero["cos_median"])  # the policy never moves: no angle
    back, = agreement_stats(e, -e, valid, windows=(0, 20))
    assert back["progress"] == pytest.approx(-1.0) and back["cos_mean"] == pytest.approx(-1.0)
    rows = agreement_stats(e, e, valid, windows=(0, 10, 20, 40))
    assert rows[2]["n"] == 0 and all(math.isnan(rows[2][k]) for k in METRICS)
    assert "–" in markdown({"t": {"episodes": 3, "successes": 1, "rows": rows}})


@pytest.mark.parametrize("args, match", [
    ((np.zeros((4, 2, 3)), np.zeros((4, 2, 3)), np.ones((4, 2), bool)), "A >= 4"),
    ((np.zeros((4, 2, 4)), np.zeros((4, 3, 4)), np.ones((4, 2), bool)), "policy must be"),
    ((np.zeros((4, 2, 4)), np.zeros((4, 2, 4)), np.ones((4, 2))), "valid must be"),
    ((np.zeros((4, 2, 4), np.int32), np.zeros((4, 2, 4)), np.ones((4, 2), bool)), "expert must be"),
])
def test_bad_arrays_are_refused(args, match):
    with pytest.raises(ValueError, match=match):
        agreement_stats(*args)


def test_bad_windows_and_tolerances_are_refused():
    a, v = np.zeros((4, 2, 4)), np.ones((4, 2), bool)
    for w in [(0,), (0, 5, 5), (-1, 3), (3, 1)]:
        with pytest.raises(ValueError, match="windows"):
            agreement_stats(a, a, v, windows=w)
    with pytest.raises(ValueError, match="stop_tol < move_tol"):
        agreement_stats(a, a, v, stop_tol=0.5, move_tol=0.5)


def test_the_run_is_the_policys_own_closed_loop(bundle):
    """Executed actions = the policy's rollout from the same reset and policy keys (no expert
    action is ever executed); labels = the expert's; the run is reproducible."""
    from tempofit_jax.envs.expert import make_expert
    from tempofit_jax.envs.rollout import make_rollout
    from tempofit_jax.envs.tasks import TASKS
    from tempofit_jax.eval.harness import policy_fns

    scale = 12 / TASKS[TASK]().default_max_steps  # 12 control steps = 6 policy calls
    go = make_agreement_run(bundle, TASK, 2, replan_every=2, num_flow_steps=2, max_steps_scale=scale)
    r = go(7)
    assert r.policy.shape == r.expert.shape == (12, 2, 4) and r.valid.shape == (12, 2)
    assert r.valid[0].all()

    env = bundle.make_env(TASK, max_steps=12)
    policy, pfn, _ = policy_fns(bundle, MEMORYLESS, num_steps=2)
    alone = make_rollout(env, pfn, 2, replan_every=2, record=True)
    base = jax.random.key(7)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(2))
    ps = (bundle.params, policy.init_state(2, jax.random.fold_in(base, 1_000_003)), jnp.zeros((2,), bool))
    ref = jax.device_get(alone(ps, keys))
    np.testing.assert_array_equal(r.valid, ~np.asarray(ref.done))
    np.testing.assert_allclose(r.policy[r.valid], np.asarray(ref.actions)[r.valid], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(r.length, np.asarray(ref.length))

    # the labels are the expert's: at the reset state, its planner's first action; throughout,
    # gripper commands in {-1, 1} and translations within max_delta units
    from tempofit_jax.envs.expert import expert_state

    efn, _ = make_expert(env, horizon=1, advance=1)
    states = jax.vmap(env.reset)(keys)
    first, _ = efn(expert_state(2), dict(states.obs, info=states.info))
    np.testing.assert_allclose(r.expert[0], np.asarray(first)[:, 0], rtol=0, atol=1e-6)
    assert set(np.unique(r.expert[..., 3][r.valid])) <= {-1.0, 1.0}
    assert np.abs(r.expert[..., :3][r.valid]).max() <= 1.0 + 1e-6
    assert not np.allclose(r.expert[r.valid], r.policy[r.valid])  # random weights: not the expert
    again = go(7)
    np.testing.assert_array_equal(again.policy, r.policy)
    np.testing.assert_array_equal(again.expert, r.expert)
