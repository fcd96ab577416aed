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


def _episode_plan(meta: dict) -> tuple:
    ec = meta.get("eval_config", {})
    return meta.get("seed"), bool(meta.get("packed", ec.get("per_episode_seeds", False)))


def compare_runs(base: tuple[Results, dict], other: tuple[Results, dict], *, variant: str = "memoryless",
                 other_variant: str | None = None) -> list[dict]:
    """Episode-by-episode comparison of one variant in two evaluations of the same seeded
    episodes (two policies, or one policy before and after a change): per task and pooled,
    successes and subgoal fractions of each, and the paired subgoal split (+ / −) with its
    exact sign test.

    Both runs must have the same seed base, the same episode keying (packed or per batch) and
    the same episode count per task; tasks found in only one run are left out. Returns rows
    {"task", "base": TaskResult, "other": TaskResult, "more", "fewer", "p"}, the last with task
    "all" (episodes of every task pooled; its "base_subgoal_frac" / "other_subgoal_frac" are the
    mean of the tasks' fractions).
    """
    from tempofit_jax.eval.results import paired_subgoals, pooled
    from tempofit_jax.eval.wilson import sign_test

    (rb, mb), (ro, mo) = base, other
    other_variant = variant if other_variant is None else other_variant
    if _episode_plan(mb) != _episode_plan(mo):
        raise ValueError(f"compare_runs: the runs met different episodes (seed base, packed) "
                         f"{_episode_plan(mb)} vs {_episode_plan(mo)}")
    for res, v, which in ((rb, variant, "base"), (ro, other_variant, "other")):
        if v not in res:
            raise ValueError(f"compare_runs: the {which} run has no variant {v!r} (it has {sorted(res)})")
    tb, to = rb[variant], ro[other_variant]
    tasks = [t for t in TASK_NAMES if t in tb and t in to]
    if not tasks:
        raise ValueError(f"compare_runs: no task in both runs ({sorted(tb)} vs {sorted(to)})")
    rows, more_all, fewer_all = [], 0, 0
    for t in tasks:
        more, fewer = paired_subgoals(tb[t], to[t])
        more_all, fewer_all = more_all + more, fewer_all + fewer
        rows.append({"task": t, "base": tb[t], "other": to[t], "more": more, "fewer": fewer,
                     "p": sign_test(more, fewer)})

    rows.append({"task": "all", "base": pooled(tb, tasks), "other": pooled(to, tasks), "more": more_all, "fewer": fewer_all,
                 "p": sign_test(more_all, fewer_all),
                 "base_subgoal_frac": sum(tb[t].subgoal_frac for t in tasks) / len(tasks),
                 "other_subgoal_frac": sum(to[t].subgoal_frac for t in tasks) / len(tasks)})
    return rows


def comparison_table(rows: list[dict], base_name: str = "base", other_name: str = "other") -> str:
    """Markdown table of :func:`compare_runs` rows."""
    out = [f"| task | success, {base_name} | success, {other_name} | subgoals, {base_name} | "
           f"subgoals, {other_name} | {other_name} vs {base_name}, paired (+ / −, p) |",
           "|---|---|---|---|---|---|"]
    for r in rows:
        b, o = r["base"], r["other"]
        fb = r.get("base_subgoal_frac", b.subgoal_frac)
        fo = r.get("other_subgoal_frac", o.subgoal_frac)
        out.append(f"| {r['task']} | {b.successes} / {b.n} | {o.successes} / {o.n} | {fb:.3f} | {fo:.3f} | "
                   f"+{r['more']} / −{r['fewer']} ({r['p']:.3g}) |")
    return "\n".join(out)
