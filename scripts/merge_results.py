#!/usr/bin/env python
"""Merge several ``scripts/evaluate.py`` outputs into one table, JSON and bar plot.

    python scripts/merge_results.py eval/*/results.json --out-dir docs/results/main

Cells found in two inputs must agree; inputs must share the episode seed base.
"""

import dataclasses
from pathlib import Path

import tyro

from tempofit_jax.eval.merge import merge_results, read_results
from tempofit_jax.eval.report import bar_plot, markdown_table, write_json


@dataclasses.dataclass(frozen=True)
class MergeArgs:
    """inputs: results.json files; out_dir: where table.md, results.json, success.png go;
    variants: column order (default: first seen); title: the plot's title."""

    inputs: tuple[Path, ...]
    out_dir: Path = Path("eval_merged")
    variants: tuple[str, ...] | None = None
    title: str = "success rate"


def main(args: MergeArgs) -> None:
    results, meta = merge_results([read_results(p) for p in args.inputs], variant_order=args.variants)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    table = markdown_table(results)
    print(table)
    (args.out_dir / "table.md").write_text(table)
    write_json(results, args.out_dir / "results.json", meta={**meta, "inputs": [str(p) for p in args.inputs]})
    bar_plot(results, args.out_dir / "success.png", title=args.title)


if __name__ == "__main__":
    main(tyro.cli(MergeArgs))
