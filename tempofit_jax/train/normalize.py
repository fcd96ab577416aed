"""Per-dim normalization statistics of demo actions and states, and their (jnp) application.

Stats are computed in float64 over every frame of the demos and written in openpi's
``norm_stats.json`` layout (what ``tempofit_jax.serving.normalize.load_norm_stats`` reads)::

    {"norm_stats": {"state":   {"mean": [D], "std": [D], "q01": [D], "q99": [D]},
                    "actions": {"mean": [D], "std": [D], "q01": [D], "q99": [D]}}}

Formulas (openpi's): ``"quantile"`` (π0.5) x -> (x - q01) / (q99 - q01 + 1e-6) * 2 - 1;
``"zscore"`` x -> (x - mean) / (std + 1e-6). ``unnormalize`` is the exact inverse. The jnp
functions run inside jit (rollouts, the train step); the stats are static-shape arrays.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

import jax.numpy as jnp
import numpy as np

from tempofit_jax.convert.atomic import atomic_path

Mode = Literal["quantile", "zscore"]
EPS = 1e-6
_KEYS = ("mean", "std", "q01", "q99")


@dataclasses.dataclass(frozen=True)
class FieldStats:
    """Statistics of one field (``state`` or ``actions``); each a float64 ``[D]`` array."""

    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray

    def __post_init__(self):
        dims = {k: np.asarray(getattr(self, k)).shape for k in _KEYS}
        if len(set(dims.values())) != 1 or len(dims["mean"]) != 1:
            raise ValueError(f"FieldStats: mean/std/q01/q99 must be 1-D of one length, got {dims}")

    @property
    def dim(self) -> int:
        return int(np.asarray(self.mean).shape[0])


@dataclasses.dataclass(frozen=True)
class NormStats:
    state: FieldStats
    actions: FieldStats
    mode: Mode = "quantile"

    def __post_init__(self):
        if self.mode not in ("quantile", "zscore"):
            raise ValueError(f"NormStats.mode must be 'quantile' or 'zscore', got {self.mode!r}")


def field_stats(x: np.ndarray, name: str = "x") -> FieldStats:
    """Stats of ``x`` [N, D] (N frames) computed in float64."""
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[0] < 1:
        raise ValueError(f"field_stats({name}): expected [N>=1, D], got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"field_stats({name}): non-finite values in the data")
    x = x.astype(np.float64)
    return FieldStats(x.mean(0), x.std(0), np.quantile(x, 0.01, axis=0), np.quantile(x, 0.99, axis=0))


def compute_norm_stats(states: np.ndarray, actions: np.ndarray, mode: Mode = "quantile") -> NormStats:
    """states [N, Ds], actions [N, Da] (every frame of every demo, env units)."""
    return NormStats(field_stats(states, "state"), field_stats(actions, "actions"), mode)


def save_norm_stats(stats: NormStats, path: str | Path, *, force: bool = True) -> None:
    """Write openpi's ``norm_stats.json`` (plus our ``mode``) atomically."""
    body = {
        "norm_stats": {
            f: {k: np.asarray(getattr(getattr(stats, f), k), np.float64).tolist() for k in _KEYS}
            for f in ("state", "actions")
        },
        "mode": stats.mode,
    }
    with atomic_path(path, force=force) as tmp:
        tmp.write_text(json.dumps(body, indent=1))


def load_norm_stats(path: str | Path) -> NormStats:
    """Read what :func:`save_norm_stats` wrote; a missing/bad field is an error naming it."""
    raw = json.loads(Path(path).read_text())
    if "norm_stats" not in raw:
        raise ValueError(f"{path}: no top-level 'norm_stats' key (keys: {sorted(raw)})")
    fields = {}
    for f in ("state", "actions"):
        if f not in raw["norm_stats"]:
            raise ValueError(f"{path}: norm_stats has no {f!r} entry")
        d = raw["norm_stats"][f]
        missing = [k for k in _KEYS if k not in d]
        if missing:
            raise ValueError(f"{path}: norm_stats.{f} lacks {missing}")
        fields[f] = FieldStats(*(np.asarray(d[k], np.float64) for k in _KEYS))
    return NormStats(fields["state"], fields["actions"], raw.get("mode", "quantile"))


def _check_dim(x, s: FieldStats, what: str):
    if x.shape[-1] != s.dim:
        raise ValueError(f"{what}: last dim must be {s.dim} (the stats' dim), got shape {x.shape}")


def normalize(x, s: FieldStats, mode: Mode):
    """x [..., D] env units -> float32 [..., D] normalized (jnp, jit-safe)."""
    _check_dim(x, s, "normalize")
    x = jnp.asarray(x, jnp.float32)
    if mode == "quantile":
        lo, hi = jnp.asarray(s.q01, jnp.float32), jnp.asarray(s.q99, jnp.float32)
        return (x - lo) / (hi - lo + EPS) * 2.0 - 1.0
    m, sd = jnp.asarray(s.mean, jnp.float32), jnp.asarray(s.std, jnp.float32)
    return (x - m) / (sd + EPS)


def unnormalize(y, s: FieldStats, mode: Mode):
    """y [..., D] normalized -> float32 [..., D] env units; the inverse of :func:`normalize`."""
    _check_dim(y, s, "unnormalize")
    y = jnp.asarray(y, jnp.float32)
    if mode == "quantile":
        lo, hi = jnp.asarray(s.q01, jnp.float32), jnp.asarray(s.q99, jnp.float32)
        return (y + 1.0) / 2.0 * (hi - lo + EPS) + lo
    m, sd = jnp.asarray(s.mean, jnp.float32), jnp.asarray(s.std, jnp.float32)
    return y * (sd + EPS) + m
