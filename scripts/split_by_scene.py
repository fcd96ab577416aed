#!/usr/bin/env python
"""Split stored evaluation outcomes by what each episode's scene hid: ``two_in_bin``'s cube
count, ``return_to_pad``'s start pad, ``two_drawers``' open drawer, ``cup_shell_game``'s cube
slot, ``button_sequence``'s order (``eval.scenes``). The scenes are recomputed from each run's
seeds (packed evaluations only), nothing is rolled out again.

    python scripts/split_by_scene.py runs/eval/results.json --task two_in_bin

Several results files (seed sets) are pooled; prints a markdown table per file and pooled,
``--out`` writes them as JSON.
"""

import dataclasses
from pathlib import Path

import tyro

from tempofit_jax.envs import EnvConfig, make_env
from tempofit_jax.eval.merge import read_results
from tempofit_jax.eval.scenes import default_key, pool_splits, scene_values, split_by_value, split_table
from tempofit_jax.train.runinfo import write_json


@dataclasses.dataclass(frozen=True)
class SplitArgs:
    """runs: results.json files of packed evaluations (``scripts/evaluate.py``); task: the task
    to split; key: the reset info field (default: the task's hidden fact); base: the variant the
    others are paired against per value (None: no pairing); out: optional JSON."""

    runs: tyro.conf.Positional[tuple[Path, ...]]
    task: str = "two_in_bin"
    key: str | None = None
    base: str | None = "memoryless"
    out: Path | None = None


def main(args: SplitArgs) -> dict:
    if not args.runs:
        raise ValueError("split_by_scene: give at least one results.json")
    key = args.key or default_key(args.task)
    env = make_env(EnvConfig(task=args.task))
    splits, report = [], {"task": args.task, "key": key, "runs": []}
    for path in args.runs:
        res, meta = read_results(path)
        ec = meta.get("eval_config", {})
        if not ec.get("per_episode_seeds", False):
            raise ValueError(f"{path}: not a packed evaluation (eval_config.per_episode_seeds is "
                             f"{ec.get('per_episode_seeds')!r}); its scenes cannot be recomputed here")
        counts = {len(per[args.task].success) for per in res.values() if args.task in per}
        if len(counts) != 1:
            raise ValueError(f"{path}: task {args.task!r} has episode counts {sorted(counts)} across "
                             "variants (need one, and at least one variant with the task)")
        n = counts.pop()
        if not isinstance(meta.get("seed"), int):
            raise ValueError(f"{path}: meta.seed must be the evaluation's int seed base, got {meta.get('seed')!r}")
        values = scene_values(env, meta["seed"], n, key)
        limit = (meta.get("max_steps") or {}).get(args.task)  # older results do not record it
        split = split_by_value(res, args.task, values, base=args.base, limit=limit)
        splits.append(split)
        report["runs"].append({"path": str(path), "seed": meta["seed"], "episodes": n, "split": split})
        print(f"{path} (seed {meta['seed']}, {n} episodes)\n\n{split_table(split, args.task, key)}\n")
    if len(splits) > 1:
        report["pooled"] = pool_splits(splits)
        print(f"pooled over {len(splits)} runs\n\n{split_table(report['pooled'], args.task, key)}")
    if args.out is not None:
        write_json(report, args.out)
    return report


if __name__ == "__main__":
    main(tyro.cli(SplitArgs))
