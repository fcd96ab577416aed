#!/usr/bin/env python
"""Compare one variant of two ``scripts/evaluate.py`` runs episode by episode (same seeded
episodes: e.g. a new policy bundle against the old one), with a paired sign test per task.

    python scripts/compare_results.py old/results.json new/results.json --variant memoryless

Prints a markdown table; ``--out`` also writes it as JSON.
"""

import dataclasses
import json
from pathlib import Path

import tyro

from tempofit_jax.eval.merge import compare_runs, comparison_table, read_results
from tempofit_jax.train.runinfo import write_json


@dataclasses.dataclass(frozen=True)
class CompareArgs:
    """base / other: results.json files; variant: the variant compared (other_variant: its name
    in ``other`` when it differs); names: column labels; out: optional JSON output."""

    base: tyro.conf.Positional[Path]
    other: tyro.conf.Positional[Path]
    variant: str = "memoryless"
    other_variant: str | None = None
    names: tuple[str, str] = ("base", "other")
    out: Path | None = None


def main(args: CompareArgs) -> None:
    rows = compare_runs(read_results(args.base), read_results(args.other), variant=args.variant,
                        other_variant=args.other_variant)
    print(comparison_table(rows, *args.names))
    if args.out is not None:
        def row(r):
            return {"task": r["task"], "base": r["base"].to_json(), "other": r["other"].to_json(),
                    "more": r["more"], "fewer": r["fewer"], "p": r["p"],
                    **{k: r[k] for k in ("base_subgoal_frac", "other_subgoal_frac") if k in r}}
        write_json({"base": str(args.base), "other": str(args.other), "variant": args.variant,
                    "other_variant": args.other_variant or args.variant, "rows": [row(r) for r in rows]}, args.out)
        print(f"-> {args.out}")


if __name__ == "__main__":
    main(tyro.cli(CompareArgs))
