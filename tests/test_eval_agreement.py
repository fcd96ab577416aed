"""On-policy action agreement (``eval.agreement``): the statistics against a per-step float64
re-derivation and their limiting cases, and the refusals. The closed-loop run itself is tested
in tests/test_eval_harness.py, against the harness's own compiled rollout."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tempofit_jax.eval.agreement import METRICS, agreement_stats, markdown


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


def test_bin_stall_state_classes():
    """scripts/probe_stalls_bin.py's state classes on hand-built states: holding (closed
    fingers around cube 0 or 1 at grasp depth) wins over the hand's height and place."""
    import importlib.util
    from pathlib import Path

    from tempofit_jax.envs import scene as S
    from tempofit_jax.envs.tasks import base as B
    from tempofit_jax.envs.tasks import bin as binmod

    path = Path(__file__).resolve().parents[1] / "scripts" / "probe_stalls_bin.py"
    spec = importlib.util.spec_from_file_location("probe_stalls_bin", path)
    mod = importlib.util.module_from_spec(spec)
    import sys

    sys.modules[spec.name] = mod  # the script's dataclass resolves its module by name
    spec.loader.exec_module(mod)
    cube = lambda x, y, z: [x, y, z]
    table = [cube(-0.17, 0.03, S.CUBE_HALF), cube(-0.06, 0.03, S.CUBE_HALF), cube(0.0, -2.5, S.CUBE_HALF),
             cube(0.1, -2.5, S.CUBE_HALF)]
    bx, by = binmod.BIN
    states = [  # (hand, grip, cubes, class)
        ((-0.17, 0.03, B.SAFE_Z), B.CLOSED, [cube(-0.17, 0.03, B.SAFE_Z - B.CUBE_GRASP_DEPTH)] + table[1:], 0),
        ((-0.17, 0.03, B.GRASP_Z), B.OPEN, table, 1),  # at grasp height, open: not holding
        ((bx, by, B.SAFE_Z), B.OPEN, table, 2),
        ((bx, by, B.SAFE_Z), B.CLOSED, [cube(bx, by, B.SAFE_Z - B.CUBE_GRASP_DEPTH)] + table[1:], 0),
        (S.HAND_HOME, B.OPEN, table, 3),
        ((0.0, -2.5, B.GRASP_Z + 0.05), B.CLOSED, table, 3),  # cube 2 is not one the task picks
    ]
    info = {"hand": np.asarray([[s[0]] for s in states], np.float32),
            "grip": np.asarray([[s[1]] for s in states], np.float32),
            "objects": np.asarray([[s[2]] for s in states], np.float32)}
    np.testing.assert_array_equal(mod.state_classes(info)[:, 0], [s[3] for s in states])
    got = mod.shares(mod.state_classes(info), np.ones((len(states), 1), bool))
    assert got["n"] == 6 and got["holding a cube"] == pytest.approx(2 / 6) and got["elsewhere"] == pytest.approx(2 / 6)
