"""The memory probe's per-layer statistics against a float64 NumPy re-derivation, and its
choice of frame windows."""

from __future__ import annotations

import types

import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax.config import TempoFitConfig
from tempofit_jax.eval.memory_probe import _window_stats, probe_windows


def _numpy_stats(k, v, mask, beta, norm, every=1):
    """The module docstring's definitions, written out in float64."""
    k, v = np.float64(k), np.float64(v)
    w_, c1, s, kh, h = k.shape
    c = c1 - 1
    slopes = 2.0 ** (-8.0 * np.arange(1, kh + 1) / kh)
    acc = {n: [] for n in ("eff_tokens", "eff_frac", "w_same_token", "w_newest", "cos_k_ctx",
                           "dk_inject", "dv_inject", "dk_frame", "dv_frame")}
    for w in range(w_):
        hm = mask[w, 1:]  # [C,S]
        if not hm.any():
            continue
        for i in range(s):
            for hd in range(kh):
                q = k[w, 0, i, hd]
                if mask[w, 0, i] and mask[w, 1, i]:
                    acc["dk_frame"].append(np.linalg.norm(k[w, 1, i, hd] - q) / np.linalg.norm(q))
                    acc["dv_frame"].append(np.linalg.norm(v[w, 1, i, hd] - v[w, 0, i, hd]) / np.linalg.norm(v[w, 0, i, hd]))
                if not mask[w, 0, i]:
                    continue
                gaps = every * (1 + np.arange(c))  # slot j holds the frame k·(1 + j) calls back
                logits = k[w, 1:, :, hd] @ q / np.sqrt(h) - beta * slopes[hd] * gaps[:, None] * s
                logits = np.where(hm, logits, -np.inf)
                p = np.exp(logits - logits.max())
                p /= p.sum()
                nz = p[p > 0]
                eff = np.exp(-(nz * np.log(nz)).sum())
                acc["eff_tokens"].append(eff)
                acc["eff_frac"].append(eff / hm.sum())
                acc["w_same_token"].append(p[:, i].sum())
                acc["w_newest"].append(p[0].sum())
                kc = (p[..., None] * k[w, 1:, :, hd]).sum((0, 1))
                vc = (p[..., None] * v[w, 1:, :, hd]).sum((0, 1))
                acc["cos_k_ctx"].append(q @ kc / (np.linalg.norm(q) * np.linalg.norm(kc)))
                for name, x, ctx in (("dk_inject", q, kc), ("dv_inject", v[w, 0, i, hd], vc)):
                    y = x + ctx
                    if norm:
                        y = y * np.linalg.norm(x) / max(np.linalg.norm(y), 1e-6)
                    acc[name].append(np.linalg.norm(y - x) / np.linalg.norm(x))
    return {n: float(np.mean(a)) for n, a in acc.items()}


@pytest.mark.parametrize("injection,every", [("residual_norm", 1), ("residual", 1), ("residual_norm", 3)])
def test_window_stats_match_numpy(injection, every):
    rng = np.random.default_rng(0)
    w_, c, s, kh, h = 3, 4, 7, 2, 8
    k = rng.normal(size=(w_, c + 1, s, kh, h)).astype(np.float32)
    v = rng.normal(size=(w_, c + 1, s, kh, h)).astype(np.float32)
    mask = rng.uniform(size=(w_, c + 1, s)) > 0.25
    mask[:, :, 0] = True
    mask[2, 1:] = False  # a window without any valid history: nothing injected, nothing counted
    tf = TempoFitConfig(capacity=c, beta=0.1, injection=injection, write_every=every)
    got = _window_stats(jnp.asarray(k), jnp.asarray(v), jnp.asarray(mask), tf)
    want = _numpy_stats(k, v, mask, 0.1, injection == "residual_norm", every)
    for name, val in want.items():
        assert abs(float(got[name]) - val) <= 1e-5 * max(1.0, abs(val)), (name, float(got[name]), val)


def test_probe_windows_stay_in_one_episode_of_the_task():
    # episodes of lengths 30, 12, 40 with tasks 0, 0, 1
    ends = np.repeat([30, 42, 82], [30, 12, 40])
    task = np.repeat([0, 0, 1], [30, 12, 40])
    data = types.SimpleNamespace(episode_end=ends, task=task)
    win = probe_windows(data, 0, capacity=3, stride=5, n=50)
    assert win.shape[1] == 4 and win.shape[0] == 15  # frames 15..29 of episode 0 only (12 < 15)
    np.testing.assert_array_equal(win[:, :-1] - win[:, 1:], 5)
    assert (win >= 0).all() and (win < 30).all() and len(np.unique(win[:, 0])) == win.shape[0]
    few = probe_windows(data, 1, capacity=3, stride=5, n=4)
    assert few.shape == (4, 4) and (few[:, -1] >= 42).all() and (few[:, 0] < 82).all()
    assert probe_windows(data, 0, capacity=9, stride=5, n=4).shape == (0, 10)
    with pytest.raises(ValueError, match="capacity, stride, n must be >= 1"):
        probe_windows(data, 0, capacity=0, stride=5, n=4)
