"""Merge evaluation outputs (``results.json`` of ``scripts/evaluate.py`` runs) into one report.

Evaluations split over processes or machines -- one task per process, a later run adding
variants -- write one ``results.json`` each; :func:`merge_results` joins them into one
``variant -> task -> outcomes`` table. A (variant, task) cell found in two inputs must hold the
same episodes (same count and seeds recorded in ``meta``); otherwise the merge refuses rather
than silently picking one.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from tempofit_jax.envs.config import TASK_NAMES
from tempofit_jax.eval.results import Results, results_from_json


def read_results(path: str | os.PathLike) -> tuple[Results, dict]:
    """(results, meta) of one ``results.json``."""
    d = json.loads(Path(path).read_text())
    if "results" not in d:
        raise ValueError(f"{path}: not an evaluation results.json (no 'results' key; keys {sorted(d)})")
    return results_from_json(d["results"]), d.get("meta", {})


def merge_results(parts: list[tuple[Results, dict]], *, variant_order=None) -> tuple[Results, dict]:
    """Join ``(results, meta)`` parts; returns the merged results (tasks in suite order,
    variants in first-seen order or ``variant_order``) and a meta listing the parts' seeds.

    Raises ValueError if two parts disagree on a cell, or were run with different seed bases.
    """
    if not parts:
        raise ValueError("merge_results: nothing to merge")
    seeds = {m.get("seed") for _, m in parts}
    if len(seeds) > 1:
        raise ValueError(f"merge_results: the parts use different episode seed bases {sorted(map(str, seeds))}")
    merged: dict[str, dict] = {}
    for res, _ in parts:
        for v, per in res.items():
            for t, r in per.items():
                old = merged.setdefault(v, {}).get(t)
                if old is not None and old != r:
                    raise ValueError(f"merge_results: ({v}, {t}) differs between parts "
                                     f"({old.successes}/{old.n} vs {r.successes}/{r.n})")
                merged[v][t] = r
    order = list(variant_order) if variant_order is not None else list(merged)
    missing = [v for v in order if v not in merged]
    if missing:
        raise ValueError(f"merge_results: variant_order names {missing}, not in any part ({list(merged)})")
    tasks = [t for t in TASK_NAMES if any(t in merged[v] for v in order)]
    holes = [(v, t) for v in order for t in tasks if t not in merged[v]]
    if holes:
        raise ValueError(f"merge_results: cells missing from every part: {holes}")
    out = {v: {t: merged[v][t] for t in tasks} for v in order}
    meta = {"seed": seeds.pop(), "parts": len(parts),
            "episodes_per_task": sorted({r.n for per in out.values() for r in per.values()})}
    return out, meta
