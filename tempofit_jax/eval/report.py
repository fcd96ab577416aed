"""Reports of a ``Results``: the per-task markdown table (Table I's shape), JSON, a bar plot."""

from __future__ import annotations

import json
import os

import numpy as np

from tempofit_jax.convert.atomic import atomic_path
from tempofit_jax.eval.results import (Results, failure_split, paired_decisions, paired_subgoals, paired_successes,
                                      pooled, results_to_json)
from tempofit_jax.eval.wilson import format_p, sign_test


def _cell(r) -> str:
    lo, hi = r.ci
    return f"{100 * r.rate:.1f} [{100 * lo:.0f}, {100 * hi:.0f}]"


def _paired_table(results: Results, tasks: list[str], pair, caption: str) -> str:
    """Every variant after the first against the first, per task and pooled ("all"): the
    ``pair(base, other) -> (+, −)`` split and its exact sign test."""
    variants = list(results)
    base, others = variants[0], variants[1:]
    out = [f"\n{caption}\n\n| task | " + " | ".join(others) + " |\n|---|" + "---|" * len(others) + "\n"]
    for t in tasks + ["all"]:
        cells = []
        for v in others:
            pairs = [pair(results[base][x], results[v][x]) for x in (tasks if t == "all" else [t])]
            plus, minus = sum(p[0] for p in pairs), sum(p[1] for p in pairs)
            cells.append(f"+{plus} / -{minus} (p = {format_p(sign_test(plus, minus))})")
        out.append(f"| {'**all**' if t == 'all' else t} | " + " | ".join(cells) + " |\n")
    return "".join(out)


def markdown_table(results: Results, *, lengths: bool = True, limits: dict[str, int] | None = None) -> str:
    """Rows = tasks (+ a pooled "mean" row), columns = variants.

    Success cells read ``rate% [lo, hi]`` (95 % Wilson); a second table gives mean episode
    length. The header says the number of episodes per cell. With ``limits`` (task -> the step
    limit the episodes ran under, as ``meta["max_steps"]``), a table of how the failures ended:
    solved / timed out / ended early (:func:`eval.results.failure_split`) per cell.
    """
    variants = list(results)
    if not variants:
        raise ValueError("markdown_table: no results")
    tasks = list(results[variants[0]])
    for v in variants:
        if list(results[v]) != tasks:
            raise ValueError(f"markdown_table: variant {v!r} has tasks {list(results[v])}, expected {tasks}")
    ns = sorted({results[v][t].n for v in variants for t in tasks})
    head = "| task | " + " | ".join(variants) + " |\n|---|" + "---|" * len(variants) + "\n"
    out = [f"Success % [95 % Wilson interval], {'/'.join(map(str, ns))} episodes per task and variant.\n\n", head]
    for t in tasks:
        out.append(f"| {t} | " + " | ".join(_cell(results[v][t]) for v in variants) + " |\n")
    out.append("| **mean** | " + " | ".join(_cell(pooled(results[v])) for v in variants) + " |\n")
    if lengths:
        out.append("\nMean episode length (control steps).\n\n" + head)
        for t in tasks:
            out.append(f"| {t} | " + " | ".join(f"{results[v][t].mean_length:.1f}" for v in variants) + " |\n")
    if all(results[v][t].subgoals for v in variants for t in tasks):
        out.append("\nSubgoals met, mean fraction of each task's ordered subgoals (graded progress; "
                   "`n` per task in brackets).\n\n" + head)
        for t in tasks:
            out.append(f"| {t} [{results[variants[0]][t].n_subgoals}] | "
                       + " | ".join(f"{results[v][t].subgoal_frac:.3f}" for v in variants) + " |\n")
        out.append("| **mean** | " + " | ".join(
            f"{np.mean([results[v][t].subgoal_frac for t in tasks]):.3f}" for v in variants) + " |\n")
        if len(variants) > 1:
            out.append(_paired_table(results, tasks, paired_subgoals,
                                     f"Paired against `{variants[0]}` on the same episodes: episodes with more / fewer "
                                     "subgoals met, two-sided exact sign test p."))
    if limits is not None:
        missing = [t for t in tasks if t not in limits]
        if missing:
            raise ValueError(f"markdown_table: limits has no step limit for tasks {missing} (given: {sorted(limits)})")
        out.append("\nHow episodes ended: solved / timed out (ran to the step limit) / ended early (the task's "
                   "failure condition).\n\n" + head)
        for t in tasks:
            cells = []
            for v in variants:
                timeout, early = failure_split(results[v][t], int(limits[t]))
                cells.append(f"{results[v][t].successes} / {int(timeout.sum())} / {int(early.sum())}")
            out.append(f"| {t} (limit {int(limits[t])}) | " + " | ".join(cells) + " |\n")
    if all(results[v][t].decision for v in variants for t in tasks):
        out.append("\nAt the memory decision (`Task.decision`, the first commitment once the first stage is "
                   "done): chose right / chose wrong / never chose (or never got there).\n\n" + head)
        for t in tasks:
            out.append(f"| {t} | " + " | ".join("{} / {} / {}".format(*results[v][t].decisions) for v in variants)
                       + " |\n")
        if len(variants) > 1:
            out.append(_paired_table(results, tasks, paired_decisions,
                                     f"Right choices paired against `{variants[0]}`: episodes only the column's "
                                     f"variant chose right / only `{variants[0]}` did, two-sided exact sign test p."))
    if len(variants) > 1:
        out.append(_paired_table(results, tasks, paired_successes,
                                 f"Successes paired against `{variants[0]}`: episodes only the column's variant "
                                 f"solved / only `{variants[0]}` solved, two-sided exact sign test p."))
    return "".join(out)


def write_json(results: Results, path: str | os.PathLike, *, meta: dict | None = None) -> None:
    """``{"meta": meta, "results": variant -> task -> outcomes}`` written atomically."""
    with atomic_path(path, force=True) as tmp:
        tmp.write_text(json.dumps({"meta": meta or {}, "results": results_to_json(results)}, indent=1))


def bar_plot(results: Results, path: str | os.PathLike, *, title: str = "success rate") -> None:
    """Grouped bars: one group per task (+ mean), one bar per variant, Wilson 95 % error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = list(results)
    tasks = list(results[variants[0]])
    groups = tasks + ["mean"]
    width = 0.8 / len(variants)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(groups) * max(1, len(variants)) ** 0.5 + 2), 3.8))
    x = np.arange(len(groups))
    for i, v in enumerate(variants):
        rs = [results[v][t] for t in tasks] + [pooled(results[v])]
        rate = np.array([r.rate for r in rs])
        lo = np.array([r.ci[0] for r in rs])
        hi = np.array([r.ci[1] for r in rs])
        ax.bar(x + (i - (len(variants) - 1) / 2) * width, 100 * rate, width,
               yerr=100 * np.clip(np.stack([rate - lo, hi - rate]), 0.0, None), capsize=2, label=v)
    ax.set_xticks(x, groups, rotation=20, ha="right")
    ax.set_ylabel("success % (95 % Wilson)")
    ax.set_ylim(0, 105)
    n = results[variants[0]][tasks[0]].n
    ax.set_title(f"{title} ({n} episodes per task)")
    ax.legend(fontsize=7, ncol=min(4, len(variants)))
    fig.tight_layout()
    with atomic_path(path, force=True) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
