#!/usr/bin/env python
"""Merge several ``scripts/evaluate.py`` outputs into one table, JSON and bar plot.

    python scripts/merge_results.py eval/*/results.json --out-dir docs/results/main

Cells found in two inputs must agree; inputs must share the episode seed base. With
``--pool-seeds`` the inputs are runs over *disjoint* seed sets instead (the test seeds and
``--seed 20000``, say) and each cell pools every set's episodes, still paired across variants:

    python scripts/merge_results.py test/results.json val/results.json --pool-seeds \
        --variants memoryless span256 --out-dir eval_pooled
"""

import dataclasses
from pathlib import Path

import tyro

from tempofit_jax.eval.merge import merge_results, pool_seed_sets, read_results
from tempofit_jax.eval.report import bar_plot, markdown_table, write_json


@dataclasses.dataclass(frozen=True)
class MergeArgs:
    """inputs: results.json files; out_dir: where table.md, results.json, success.png go;
    variants: column order (default: first seen; the first is the paired tables' baseline);
    pool_seeds: pool runs over different seed bases (every cell must be in every seed set);
    tasks: with pool_seeds, pool only these tasks (default: all);
    title: the plot's title."""

    inputs: tyro.conf.Positional[tuple[Path, ...]]
    out_dir: Path = Path("eval_merged")
    variants: tuple[str, ...] | None = None
    pool_seeds: bool = False
    tasks: tuple[str, ...] | None = None
    title: str = "success rate"


def main(args: MergeArgs) -> None:
    parts = [read_results(p) for p in args.inputs]
    if args.pool_seeds:
        results, meta = pool_seed_sets(parts, variant_order=args.variants, tasks=args.tasks)
    elif args.tasks is not None:
        raise SystemExit("merge_results.py: --tasks applies with --pool-seeds only (a merge keeps every cell)")
    else:
        results, meta = merge_results(parts, variant_order=args.variants)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    table = markdown_table(results, limits=meta.get("max_steps"))  # + how episodes ended, where recorded
    if args.pool_seeds:
        table = (f"Pooled over seed bases {', '.join(map(str, meta['seeds']))} "
                 f"({' + '.join('/'.join(map(str, n)) for n in meta['episodes_per_seed'].values())} "
                 "episodes per cell).\n\n" + table)
    print(table)
    (args.out_dir / "table.md").write_text(table)
    write_json(results, args.out_dir / "results.json", meta={**meta, "inputs": [str(p) for p in args.inputs]})
    bar_plot(results, args.out_dir / "success.png", title=args.title)


if __name__ == "__main__":
    main(tyro.cli(MergeArgs))
