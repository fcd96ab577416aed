"""openpi-style normalization of state (in) and actions (out), from a ``norm_stats.json``.

File layout (openpi's ``assets/<asset_id>/norm_stats.json``)::

    {"norm_stats": {"state":   {"mean": [...], "std": [...], "q01": [...], "q99": [...]},
                    "actions": {"mean": [...], "std": [...], "q01": [...], "q99": [...]}}}

Modes (as openpi): ``"zscore"`` x -> (x - mean) / (std + 1e-6); ``"quantile"`` (π0.5)
x -> (x - q01) / (q99 - q01 + 1e-6) * 2 - 1. Unnormalize is the exact inverse. A vector of
stats must have the robot's dim, or the model's (padded) dim, in which case its first robot-dim
entries are used. All arithmetic is float64 then cast to float32.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Literal

import numpy as np

Mode = Literal["zscore", "quantile"]
_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class Stats:
    """Per-dim statistics of one field, each [D] float64."""

    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray | None = None
    q99: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class NormStats:
    state: Stats
    actions: Stats
    mode: Mode = "zscore"

    def __post_init__(self):
        if self.mode not in ("zscore", "quantile"):
            raise ValueError(f"NormStats.mode must be 'zscore' or 'quantile', got {self.mode!r}")
        if self.mode == "quantile":
            for name, s in (("state", self.state), ("actions", self.actions)):
                if s.q01 is None or s.q99 is None:
                    raise ValueError(f"NormStats: quantile mode needs q01/q99 for {name!r}")


def _vec(d: dict, field: str, key: str) -> np.ndarray | None:
    if key not in d:
        return None
    v = np.asarray(d[key], dtype=np.float64)
    if v.ndim != 1 or not np.all(np.isfinite(v)):
        raise ValueError(f"norm stats {field}.{key}: expected a finite 1-D list, got shape {v.shape}")
    return v


def load_norm_stats(path: str, mode: Mode | None = None) -> NormStats:
    """Read an openpi ``norm_stats.json``; raises ValueError naming a missing/bad field.

    ``mode`` None takes the file's top-level ``"mode"`` (written by ``tempofit_jax.train``);
    openpi's files have none, so pass it (openpi: ``"quantile"`` for π0.5, ``"zscore"`` for π0).
    """
    with open(path) as f:
        raw = json.load(f)
    if mode is None:
        if "mode" not in raw:
            raise ValueError(f"{path}: no 'mode' in the file; pass mode='zscore' or 'quantile'")
        mode = raw["mode"]
    if "norm_stats" not in raw:
        raise ValueError(f"{path}: no top-level 'norm_stats' key (keys: {sorted(raw)})")
    out = {}
    for field in ("state", "actions"):
        if field not in raw["norm_stats"]:
            raise ValueError(f"{path}: norm_stats has no {field!r} entry")
        d = raw["norm_stats"][field]
        mean, std = _vec(d, field, "mean"), _vec(d, field, "std")
        if mean is None or std is None:
            raise ValueError(f"{path}: norm_stats.{field} needs 'mean' and 'std'")
        out[field] = Stats(mean, std, _vec(d, field, "q01"), _vec(d, field, "q99"))
    return NormStats(out["state"], out["actions"], mode)


def _fit(v: np.ndarray, dim: int, model_dim: int, what: str) -> np.ndarray:
    if v.shape[0] == dim:
        return v
    if v.shape[0] == model_dim and model_dim >= dim:
        return v[:dim]
    raise ValueError(f"norm stats {what}: length {v.shape[0]}, expected {dim} (robot) or {model_dim} (model)")


def normalize(x: np.ndarray, s: Stats, mode: Mode, model_dim: int) -> np.ndarray:
    """x: [D] robot-dim vector -> normalized float32 [D]."""
    d = x.shape[-1]
    x = x.astype(np.float64)
    if mode == "zscore":
        m, sd = _fit(s.mean, d, model_dim, "mean"), _fit(s.std, d, model_dim, "std")
        y = (x - m) / (sd + _EPS)
    else:
        lo, hi = _fit(s.q01, d, model_dim, "q01"), _fit(s.q99, d, model_dim, "q99")
        y = (x - lo) / (hi - lo + _EPS) * 2.0 - 1.0
    return y.astype(np.float32)


def unnormalize(y: np.ndarray, s: Stats, mode: Mode, model_dim: int) -> np.ndarray:
    """y: [..., D] normalized -> float32 [..., D] in robot units (inverse of :func:`normalize`)."""
    d = y.shape[-1]
    y = y.astype(np.float64)
    if mode == "zscore":
        m, sd = _fit(s.mean, d, model_dim, "mean"), _fit(s.std, d, model_dim, "std")
        x = y * (sd + _EPS) + m
    else:
        lo, hi = _fit(s.q01, d, model_dim, "q01"), _fit(s.q99, d, model_dim, "q99")
        x = (y + 1.0) / 2.0 * (hi - lo + _EPS) + lo
    return x.astype(np.float32)
