#!/usr/bin/env python
"""Compare one variant of two ``scripts/evaluate.py`` runs episode by episode (same seeded
episodes: e.g. a new policy bundle against the old one), with paired sign tests per task on
successes and on subgoals.

    python scripts/compare_results.py old/results.json new/results.json --variant memoryless

Several seed sets at once: give one (base, other) pair per seed set, in that order. The sets'
episodes are pooled (``eval.merge.compare_seed_sets``) so the tests count all of them:

    python scripts/compare_results.py old/results.json new/results.json \\
        old_val/results.json new_val/results.json

Prints a markdown table, and where both runs record their step limits a second one of how the
failures ended (timed out, or ended early by the task's failure condition, paired) and a third of
how far the early endings got (at most k subgoals met, paired); where both record the memory
decision (tasks with ``Task.decision``), one of the right choices there, paired; ``--out`` also
writes them as JSON.
"""

import dataclasses
from pathlib import Path

import tyro

from tempofit_jax.eval.merge import (compare_seed_sets, comparison_table, decision_table, early_stage_table,
                                     failure_table, read_results)
from tempofit_jax.train.runinfo import write_json


@dataclasses.dataclass(frozen=True)
class CompareArgs:
    """runs: results.json files, base then other, one pair per seed set (BASE OTHER [BASE OTHER
    ...]); variant: the variant compared (other_variant: its name in the others when it
    differs); names: column labels; out: optional JSON output."""

    runs: tyro.conf.Positional[tuple[Path, ...]]
    variant: str = "memoryless"
    other_variant: str | None = None
    names: tuple[str, str] = ("base", "other")
    out: Path | None = None


def pairs_of(runs: tuple[Path, ...]) -> list[tuple[Path, Path]]:
    """(base, other) pairs of the positional files; an odd count or none is refused."""
    if len(runs) < 2 or len(runs) % 2:
        raise SystemExit(f"compare_results: runs: expected BASE OTHER [BASE OTHER ...] (an even number of "
                         f"results.json files, at least 2), got {len(runs)}: {[str(r) for r in runs]}")
    return [(runs[i], runs[i + 1]) for i in range(0, len(runs), 2)]


def main(args: CompareArgs) -> None:
    pairs = pairs_of(args.runs)
    rows, seeds = compare_seed_sets([(read_results(b), read_results(o)) for b, o in pairs],
                                    variant=args.variant, other_variant=args.other_variant)
    if len(pairs) > 1:
        print(f"{len(pairs)} seed sets pooled (seed bases {seeds})\n")
    print(comparison_table(rows, *args.names))
    decided = decision_table(rows, *args.names)
    if decided:  # both runs recorded the memory decision (Task.decision)
        print("\nAt the memory decision: episodes that chose right, paired\n")
        print(decided)
    modes = failure_table(rows, *args.names)
    if modes:  # both runs recorded their step limits: how the failures ended
        print("\nFailures: timed out (ran to the step limit) or ended early (the task's failure condition)\n")
        print(modes)
        stages = early_stage_table(rows, *args.names)
        if stages:  # and how far the early endings got
            print("\nEarly endings by the subgoals met when the episode ended\n")
            print(stages)
    if args.out is not None:
        def row(r):
            return {"task": r["task"], "base": r["base"].to_json(), "other": r["other"].to_json(),
                    "more": r["more"], "fewer": r["fewer"], "p": r["p"],
                    "won": r["won"], "lost": r["lost"], "p_success": r["p_success"],
                    **{k: r[k] for k in ("base_subgoal_frac", "other_subgoal_frac", "timeouts", "early",
                                         "early_more", "early_fewer", "p_early", "early_upto", "right",
                                         "right_more", "right_fewer", "p_right", "decision_tasks") if k in r}}
        one = len(pairs) == 1
        write_json({"base": str(pairs[0][0]) if one else [str(b) for b, _ in pairs],
                    "other": str(pairs[0][1]) if one else [str(o) for _, o in pairs],
                    "seeds": seeds, "variant": args.variant,
                    "other_variant": args.other_variant or args.variant, "rows": [row(r) for r in rows]}, args.out)
        print(f"-> {args.out}")


if __name__ == "__main__":
    main(tyro.cli(CompareArgs))
