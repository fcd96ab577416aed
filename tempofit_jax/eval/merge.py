"""Merge evaluation outputs (``results.json`` of ``scripts/evaluate.py`` runs) into one report.

Evaluations split over processes or machines -- one task per process, a later run adding
variants -- write one ``results.json`` each; :func:`merge_results` joins them into one
``variant -> task -> outcomes`` table. A (variant, task) cell found in two inputs must hold the
same episodes (same count and seeds recorded in ``meta``); otherwise the merge refuses rather
than silently picking one. :func:`pool_seed_sets` instead pools runs over *disjoint* seed sets
(the test seeds and a validation ``--seed``) into cells holding every set's episodes. Both refuse
parts run under different protocols (re-planning, flow steps, noise, step limits, or one
variant name standing for two configs).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from tempofit_jax.envs.config import TASK_NAMES
from tempofit_jax.eval.results import Results, TaskResult, failure_split, results_from_json


def read_results(path: str | os.PathLike) -> tuple[Results, dict]:
    """(results, meta) of one ``results.json``."""
    d = json.loads(Path(path).read_text())
    if "results" not in d:
        raise ValueError(f"{path}: not an evaluation results.json (no 'results' key; keys {sorted(d)})")
    return results_from_json(d["results"]), d.get("meta", {})


def merge_results(parts: list[tuple[Results, dict]], *, variant_order=None,
                  complete: bool = True) -> tuple[Results, dict]:
    """Join ``(results, meta)`` parts; returns the merged results (tasks in suite order,
    variants in first-seen order or ``variant_order``) and a meta listing the parts' seeds.

    Raises ValueError if two parts disagree on a cell, or were run with different seed bases,
    or (``complete``, the default) a (variant, task) cell of the table is in no part; with
    ``complete=False`` such cells are left out instead (a variant keeps only its tasks).
    """
    if not parts:
        raise ValueError("merge_results: nothing to merge")
    seeds = {m.get("seed") for _, m in parts}
    if len(seeds) > 1:
        raise ValueError(f"merge_results: the parts use different episode seed bases {sorted(map(str, seeds))}")
    check_same_protocol([m for _, m in parts], what="merge_results")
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
    if holes and complete:
        raise ValueError(f"merge_results: cells missing from every part: {holes}")
    out = {v: {t: merged[v][t] for t in tasks if t in merged[v]} for v in order}
    meta = {"seed": seeds.pop(), "parts": len(parts), **_step_limits(parts, tasks),
            "episodes_per_task": sorted({r.n for per in out.values() for r in per.values()})}
    return out, meta


def _step_limits(parts, tasks) -> dict:
    """``{"max_steps": task -> limit}`` of the parts (which :func:`check_same_protocol` has
    made agree) when they record every one of ``tasks``; else nothing."""
    limits = {t: l for _, m in parts for t, l in (m.get("max_steps") or {}).items() if t in tasks}
    return {"max_steps": limits} if set(limits) == set(tasks) else {}


def _episode_plan(meta: dict) -> tuple:
    """(seed base, or the tuple of seed bases of a pooled table; packed or per-batch keying)."""
    ec = meta.get("eval_config", {})
    seed = meta["seed"] if "seed" in meta else (tuple(meta["seeds"]) if "seeds" in meta else None)
    return seed, bool(meta.get("packed", ec.get("per_episode_seeds", False)))


def variant_rows(rb: Results, ro: Results, variant: str, other_variant: str, *, what: str):
    """(base row, other row, the tasks both have, in suite order) of two runs' variants; refused
    (naming ``what``) when a run lacks its variant or no task is in both."""
    for res, v, which in ((rb, variant, "base"), (ro, other_variant, "other")):
        if v not in res:
            raise ValueError(f"{what}: the {which} run has no variant {v!r} (it has {sorted(res)})")
    tb, to = rb[variant], ro[other_variant]
    tasks = [t for t in TASK_NAMES if t in tb and t in to]
    if not tasks:
        raise ValueError(f"{what}: no task in both runs ({sorted(tb)} vs {sorted(to)})")
    return tb, to, tasks


def compare_runs(base: tuple[Results, dict], other: tuple[Results, dict], *, variant: str = "memoryless",
                 other_variant: str | None = None) -> list[dict]:
    """Episode-by-episode comparison of one variant in two evaluations of the same seeded
    episodes (two policies, or one policy before and after a change): per task and pooled,
    successes and subgoal fractions of each, the paired subgoal split (+ / −) and the paired
    success split, each with its exact two-sided sign test.

    Both runs must have the same seed base (or the same seed bases, for tables pooled by
    :func:`pool_seed_sets`), the same episode keying (packed or per batch) and the same episode
    count per task; tasks found in only one run are left out. Returns rows {"task", "base":
    TaskResult, "other": TaskResult, "more", "fewer", "p", "won", "lost", "p_success"} ("more" /
    "fewer": episodes where the other run met more / fewer subgoals; "won" / "lost": episodes only
    the other / only the base run solved), the last with task "all" (episodes of every task
    pooled; its "base_subgoal_frac" / "other_subgoal_frac" are the mean of the tasks'
    fractions). Where both runs record the memory decision (``TaskResult.decision``) a row also
    has "right" (each run's episodes that chose right there), "right_more" / "right_fewer"
    (only the other / only the base chose right) and "p_right"; the "all" row sums the tasks
    that have them.
    """
    from tempofit_jax.eval.results import paired_decisions, paired_subgoals, paired_successes, pooled
    from tempofit_jax.eval.wilson import sign_test

    (rb, mb), (ro, mo) = base, other
    other_variant = variant if other_variant is None else other_variant
    if _episode_plan(mb) != _episode_plan(mo):
        raise ValueError(f"compare_runs: the runs met different episodes (seed base, packed) "
                         f"{_episode_plan(mb)} vs {_episode_plan(mo)}")
    tb, to, tasks = variant_rows(rb, ro, variant, other_variant, what="compare_runs")
    rows, more_all, fewer_all, won_all, lost_all = [], 0, 0, 0, 0
    lim_b, lim_o = mb.get("max_steps") or {}, mo.get("max_steps") or {}
    modes = all(t in lim_b and t in lim_o for t in tasks)  # both runs record every task's step limit
    splits = {}
    for t in tasks:
        more, fewer = paired_subgoals(tb[t], to[t])
        won, lost = paired_successes(tb[t], to[t])
        more_all, fewer_all, won_all, lost_all = more_all + more, fewer_all + fewer, won_all + won, lost_all + lost
        rows.append({"task": t, "base": tb[t], "other": to[t], "more": more, "fewer": fewer,
                     "p": sign_test(more, fewer), "won": won, "lost": lost, "p_success": sign_test(won, lost)})
        if tb[t].decision and to[t].decision:
            up, down = paired_decisions(tb[t], to[t])
            rows[-1].update({"right": (tb[t].decisions[0], to[t].decisions[0]), "right_more": up,
                             "right_fewer": down, "p_right": sign_test(up, down)})
        if modes:
            splits[t] = (failure_split(tb[t], int(lim_b[t])), failure_split(to[t], int(lim_o[t])))
            rows[-1].update(_failure_modes(*splits[t]))
            if tb[t].n_subgoals == to[t].n_subgoals:  # (paired_subgoals above: both record subgoals)
                rows[-1]["early_upto"] = _early_upto(tb[t], to[t], splits[t][0][1], splits[t][1][1])

    rows.append({"task": "all", "base": pooled(tb, tasks), "other": pooled(to, tasks), "more": more_all, "fewer": fewer_all,
                 "p": sign_test(more_all, fewer_all), "won": won_all, "lost": lost_all,
                 "p_success": sign_test(won_all, lost_all),
                 "base_subgoal_frac": sum(tb[t].subgoal_frac for t in tasks) / len(tasks),
                 "other_subgoal_frac": sum(to[t].subgoal_frac for t in tasks) / len(tasks)})
    decided = [r for r in rows[:-1] if "right" in r]
    if decided:
        up, down = sum(r["right_more"] for r in decided), sum(r["right_fewer"] for r in decided)
        rows[-1].update({"right": (sum(r["right"][0] for r in decided), sum(r["right"][1] for r in decided)),
                         "right_more": up, "right_fewer": down, "p_right": sign_test(up, down),
                         "decision_tasks": [r["task"] for r in decided]})
    if modes:
        cat = lambda i, j: np.concatenate([splits[t][i][j] for t in tasks])  # noqa: E731
        rows[-1].update(_failure_modes((cat(0, 0), cat(0, 1)), (cat(1, 0), cat(1, 1))))
    return rows


def _failure_modes(base: tuple, other: tuple) -> dict:
    """Row fields of the failure modes of one paired cell, from :func:`failure_split` masks
    (timed out, ended early) of each run: counts of each, and the paired split of ended-early
    failures ("early_more": episodes only the other run ended early; "early_fewer": only the
    base) with its sign test."""
    from tempofit_jax.eval.wilson import sign_test

    (tb, eb), (to, eo) = base, other
    more, fewer = int((eo & ~eb).sum()), int((eb & ~eo).sum())
    return {"timeouts": (int(tb.sum()), int(to.sum())), "early": (int(eb.sum()), int(eo.sum())),
            "early_more": more, "early_fewer": fewer, "p_early": sign_test(more, fewer)}


def _early_upto(rb: TaskResult, ro: TaskResult, eb: np.ndarray, eo: np.ndarray) -> list[dict]:
    """How far the early endings of one paired cell got: for k = 0 .. n_subgoals - 2, the
    episodes of each run that ended early with at most k ordered subgoals met, and their paired
    split ("more": only the other run, "fewer": only the base) with its sign test. (k = n - 1
    is every early ending, :func:`_failure_modes`' count.)"""
    from tempofit_jax.eval.wilson import sign_test

    gb, go = np.asarray(rb.subgoals), np.asarray(ro.subgoals)
    out = []
    for k in range(rb.n_subgoals - 1):
        b, o = eb & (gb <= k), eo & (go <= k)
        more, fewer = int((o & ~b).sum()), int((b & ~o).sum())
        out.append({"k": k, "n_subgoals": rb.n_subgoals, "base": int(b.sum()), "other": int(o.sum()),
                    "more": more, "fewer": fewer, "p": sign_test(more, fewer)})
    return out


def early_stage_table(rows: list[dict], base_name: str = "base", other_name: str = "other") -> str:
    """Markdown table of how far the early endings in :func:`compare_runs` rows got (tasks
    whose runs recorded step limits and per-episode subgoals; empty when none did): per task
    and k, the episodes each run ended early with at most k of the task's subgoals met, and
    the paired split (e.g. "done" pressed before the second cube was in)."""
    lines = [(r["task"], e) for r in rows for e in r.get("early_upto", ())]
    if not lines:
        return ""
    out = [f"| task | ended early with at most k subgoals met | {base_name} | {other_name} | paired "
           f"(only {other_name} / only {base_name}, p) |", "|---|---|---|---|---|"]
    for t, e in lines:
        out.append(f"| {t} | k = {e['k']} of {e['n_subgoals']} | {e['base']} | {e['other']} | "
                   f"+{e['more']} / −{e['fewer']} ({e['p']:.3g}) |")
    return "\n".join(out)


def failure_table(rows: list[dict], base_name: str = "base", other_name: str = "other") -> str:
    """Markdown table of the failure modes in :func:`compare_runs` rows (empty when the runs
    did not record their step limits): per run, successes / timeouts / failures the task ended
    before its limit, and the paired split of the last."""
    if not rows or "early" not in rows[-1]:
        return ""
    out = [f"| task | {base_name}: solved / timed out / ended early | {other_name}: solved / timed out / ended "
           f"early | ended early, paired (only {other_name} / only {base_name}, p) |", "|---|---|---|---|"]
    for r in rows:
        b, o = r["base"], r["other"]
        out.append(f"| {r['task']} | {b.successes} / {r['timeouts'][0]} / {r['early'][0]} | {o.successes} / "
                   f"{r['timeouts'][1]} / {r['early'][1]} | +{r['early_more']} / −{r['early_fewer']} "
                   f"({r['p_early']:.3g}) |")
    return "\n".join(out)


def decision_table(rows: list[dict], base_name: str = "base", other_name: str = "other") -> str:
    """Markdown table of the memory decision in :func:`compare_runs` rows (tasks whose runs both
    recorded it; empty when none did): each run's right choices out of its episodes and the
    paired split. The "all" line pools the tasks listed in it."""
    from tempofit_jax.eval.wilson import format_p

    lines = [r for r in rows if "right" in r]
    if not lines:
        return ""
    out = [f"| task | right, {base_name} | right, {other_name} | paired (only {other_name} / only {base_name}, p) |",
           "|---|---|---|---|"]
    for r in lines:
        name = r["task"] if r["task"] != "all" else f"all ({', '.join(r['decision_tasks'])})"
        n = r["base"].n if r["task"] != "all" else sum(x["base"].n for x in lines if x["task"] != "all")
        out.append(f"| {name} | {r['right'][0]} / {n} | {r['right'][1]} / {n} | "
                   f"+{r['right_more']} / −{r['right_fewer']} ({format_p(r['p_right'])}) |")
    return "\n".join(out)


def comparison_table(rows: list[dict], base_name: str = "base", other_name: str = "other") -> str:
    """Markdown table of :func:`compare_runs` rows."""
    out = [f"| task | success, {base_name} | success, {other_name} | {other_name} vs {base_name}, paired "
           f"successes (+ / −, p) | subgoals, {base_name} | subgoals, {other_name} | {other_name} vs "
           f"{base_name}, paired subgoals (+ / −, p) |",
           "|---|---|---|---|---|---|---|"]
    for r in rows:
        b, o = r["base"], r["other"]
        fb = r.get("base_subgoal_frac", b.subgoal_frac)
        fo = r.get("other_subgoal_frac", o.subgoal_frac)
        out.append(f"| {r['task']} | {b.successes} / {b.n} | {o.successes} / {o.n} | "
                   f"+{r['won']} / −{r['lost']} ({r['p_success']:.3g}) | {fb:.3f} | {fo:.3f} | "
                   f"+{r['more']} / −{r['fewer']} ({r['p']:.3g}) |")
    return "\n".join(out)


def compare_seed_sets(pairs: list[tuple[tuple[Results, dict], tuple[Results, dict]]], *,
                      variant: str = "memoryless", other_variant: str | None = None) -> tuple[list[dict], list]:
    """:func:`compare_runs` over several seed sets at once: ``pairs`` holds one (base, other)
    evaluation pair per seed set, each pair run on the same episodes. The bases are pooled by
    :func:`pool_seed_sets`, the others likewise, and the pooled tables compared episode by
    episode, so the sign tests count every set's episodes; tasks missing from any run are left
    out, as :func:`compare_runs` leaves out a task of one run only. One pair is a plain
    :func:`compare_runs`. Refused: no pair; a pair whose two runs met different episodes (its
    index is named); two pairs on one seed base (the same episodes counted twice). Returns (rows,
    seed bases in pooled order).
    """
    if not pairs:
        raise ValueError("compare_seed_sets: no (base, other) pair given")
    for i, ((_, mb), (_, mo)) in enumerate(pairs):
        if _episode_plan(mb) != _episode_plan(mo):
            raise ValueError(f"compare_seed_sets: pair {i}: base and other met different episodes (seed base, "
                             f"packed) {_episode_plan(mb)} vs {_episode_plan(mo)}")
    seeds = [_episode_plan(mb)[0] for (_, mb), _ in pairs]
    if len(pairs) == 1:
        return compare_runs(*pairs[0], variant=variant, other_variant=other_variant), seeds
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"compare_seed_sets: pairs share a seed base ({seeds}); each pair must be a different "
                         "seed set (join one set's files with merge_results first)")
    other_variant = variant if other_variant is None else other_variant
    for i, ((rb, _), (ro, _)) in enumerate(pairs):
        for res, v, which in ((rb, variant, "base"), (ro, other_variant, "other")):
            if v not in res:
                raise ValueError(f"compare_seed_sets: pair {i}: the {which} run has no variant {v!r} (it has {sorted(res)})")
    tasks = [t for t in TASK_NAMES if all(t in rb[variant] and t in ro[other_variant] for (rb, _), (ro, _) in pairs)]
    if not tasks:
        raise ValueError("compare_seed_sets: no task is in every run of every pair")
    base = pool_seed_sets([b for b, _ in pairs], variant_order=[variant], tasks=tasks)
    other = pool_seed_sets([o for _, o in pairs], variant_order=[other_variant], tasks=tasks)
    return compare_runs(base, other, variant=variant, other_variant=other_variant), sorted(seeds)


# eval_config fields that change what an episode is (not how many or which): parts that
# disagree on one of them ran different protocols and are not pooled or merged.
_PROTOCOL_KEYS = ("replan_every", "num_flow_steps", "noise_scale", "temporal_ensemble", "hold_commit", "hold_tol")


def check_same_protocol(metas: list[dict], *, what: str = "merge") -> None:
    """Refuse parts run under different protocols: an ``eval_config`` field of
    ``_PROTOCOL_KEYS``, a task's step limit (``max_steps``) or a variant's config that two parts
    record differently, field by field. Fields a part does not record (older outputs, a config
    field added since) are not compared."""
    seen: dict[tuple, tuple] = {}

    def note(key, value, i):
        if key in seen and seen[key][0] != value:
            raise ValueError(f"{what}: parts {seen[key][1]} and {i} differ in {'.'.join(map(str, key))}: "
                             f"{seen[key][0]!r} vs {value!r}")
        seen.setdefault(key, (value, i))

    for i, m in enumerate(metas):
        ec = m.get("eval_config", {})
        for k in _PROTOCOL_KEYS:
            if k in ec:
                note(("eval_config", k), ec[k], i)
        for t, limit in (m.get("max_steps") or {}).items():
            note(("max_steps", t), limit, i)
        for v, c in (m.get("variants") or {}).items():
            if isinstance(c, dict):  # field by field: a field added since an older output is not compared
                for f, x in c.items():
                    note(("variants", v, f), json.dumps(x, sort_keys=True), i)
            else:
                note(("variants", v), json.dumps(c, sort_keys=True), i)


def pool_seed_sets(parts: list[tuple[Results, dict]], *, variant_order=None, tasks=None) -> tuple[Results, dict]:
    """Pool evaluations of *disjoint* episode sets (runs with different seed bases, e.g. the
    test seeds and ``--seed 20000``) into one table whose cells hold every set's episodes.

    Parts with the same seed base are first joined by :func:`merge_results` (one seed set may
    come in several files). Every (variant, task) cell must then be present in every seed set,
    so that two variants of the pooled table still met the same episodes and stay paired; the
    cell's episodes are concatenated in increasing seed order. Refused: a single seed set
    (nothing to pool: use :func:`merge_results`), parts with different episode keying (packed
    vs per batch), different protocols (:func:`check_same_protocol`), a cell missing from a
    seed set, or a task whose subgoal count differs between sets. ``variant_order`` / ``tasks``
    restrict the pool to those variants / tasks (default: all), each of which must then be in
    every set.
    """
    if not parts:
        raise ValueError("pool_seed_sets: nothing to pool")
    plans = {_episode_plan(m) for _, m in parts}
    if any(seed is None for seed, _ in plans):
        raise ValueError("pool_seed_sets: a part records no seed base in its meta; its episodes cannot be "
                         "told apart from another part's")
    if len({packed for _, packed in plans}) > 1:
        raise ValueError("pool_seed_sets: the parts key their episodes differently (packed and per batch); "
                         "pool runs of one kind")
    check_same_protocol([m for _, m in parts], what="pool_seed_sets")
    seeds = sorted(seed for seed, _ in plans)
    if len(seeds) < 2:
        raise ValueError(f"pool_seed_sets: all parts use seed base {seeds[0]}: one episode set, nothing to "
                         "pool (merge_results joins the cells of one set)")
    sets = {s: merge_results([p for p in parts if p[1].get("seed") == s], complete=False)[0] for s in seeds}
    cells = {s: {(v, t) for v, per in res.items() for t in per} for s, res in sets.items()}
    common = set.intersection(*cells.values())
    if variant_order is not None:
        order = list(variant_order)
        missing = [v for v in order if not any(c[0] == v for c in common)]
        if missing:
            raise ValueError(f"pool_seed_sets: variant_order names {missing}, not in every seed set")
    else:
        order = list(dict.fromkeys(v for s in seeds for v in sets[s]))
    if tasks is not None:
        unknown = [t for t in tasks if t not in TASK_NAMES]
        if unknown:
            raise ValueError(f"pool_seed_sets: unknown tasks {unknown}; the suite has {list(TASK_NAMES)}")
    wanted = TASK_NAMES if tasks is None else [t for t in TASK_NAMES if t in tasks]
    holes = sorted({(s, v, t) for s in seeds for v in order for t in wanted
                    if (tasks is not None or any((v, t) in cells[x] for x in seeds)) and (v, t) not in cells[s]})
    if holes:
        raise ValueError("pool_seed_sets: cells missing from a seed set (seed, variant, task): "
                         f"{holes}; pool only what every set ran (variant_order / tasks) or run the rest")
    tasks = [t for t in wanted if all((v, t) in common for v in order)]
    out: Results = {}
    for v in order:
        out[v] = {}
        for t in tasks:
            rs = [sets[s][v][t] for s in seeds]
            n_sub = {r.n_subgoals for r in rs if r.subgoals}
            if len(n_sub) > 1:
                raise ValueError(f"pool_seed_sets: ({v}, {t}) has {sorted(n_sub)} subgoals in different sets")
            keep_sub = all(r.subgoals for r in rs)
            led = {bool(r.handover) for r in rs}
            if len(led) > 1:
                raise ValueError(f"pool_seed_sets: ({v}, {t}) ran with the expert's handover in some seed sets "
                                 f"and without it in others; those are different protocols")
            out[v][t] = TaskResult(t, tuple(x for r in rs for x in r.success), tuple(x for r in rs for x in r.length),
                                   tuple(x for r in rs for x in r.subgoals) if keep_sub else (),
                                   n_sub.pop() if keep_sub else 0,
                                   tuple(x for r in rs for x in r.handover),
                                   tuple(x for r in rs for x in r.decision) if all(r.decision for r in rs) else ())
    meta = {"seeds": seeds, "parts": len(parts), "packed": next(iter(plans))[1], **_step_limits(parts, tasks),
            "episodes_per_task": sorted({r.n for per in out.values() for r in per.values()}),
            "episodes_per_seed": {str(s): sorted({r.n for per in sets[s].values() for r in per.values()}) for s in seeds}}
    return out, meta
