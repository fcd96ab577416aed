#!/usr/bin/env python
"""Split stored evaluation outcomes by what each episode's scene hid: ``two_in_bin``'s cube
count, ``return_to_pad``'s start pad, ``two_drawers``' open drawer, ``cup_shell_game``'s cube
slot, ``button_sequence``'s order (``eval.scenes``). The scenes are recomputed from each run's
seeds (packed evaluations only), nothing is rolled out again.

    python scripts/split_by_scene.py runs/eval/results.json --task two_in_bin

Several results files (seed sets) are pooled; prints a markdown table per file and pooled,
``--out`` writes them as JSON. ``--across VARIANT`` compares two bundles (or any two runs) on
the same scenes instead: the files are read as ``BASE OTHER`` pairs, one pair per seed set, and
each value's row pairs the base run's ``VARIANT`` with the other run's, scene by scene:

    python scripts/split_by_scene.py old/results.json new/results.json --across memoryless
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
    others are paired against per value (None: no pairing); across: a variant, to read ``runs``
    as ``BASE OTHER`` pairs of the same seeds and pair that variant of each (the columns
    ``base`` and ``other``; ``base`` is then ignored); out: optional JSON."""

    runs: tyro.conf.Positional[tuple[Path, ...]]
    task: str = "two_in_bin"
    key: str | None = None
    base: str | None = "memoryless"
    across: str | None = None
    out: Path | None = None


def read_pair(paths: tuple[Path, Path], variant: str, task: str) -> tuple[dict, dict]:
    """``({"base": ..., "other": ...}, meta)``: ``variant``'s results of two runs over the same
    scenes (the same seed base, episode count and step limit of ``task``); raises otherwise."""
    (rb, mb), (ro, mo) = (read_results(p) for p in paths)
    for p, r in zip(paths, (rb, ro)):
        if task not in r.get(variant, {}):
            raise ValueError(f"{p}: no variant {variant!r} with task {task!r} (variants {sorted(r)})")
    for field, get in (("meta.seed", lambda m, r: m.get("seed")),
                       (f"the episode count of {task}", lambda m, r: len(r[variant][task].success)),
                       (f"meta.max_steps of {task}", lambda m, r: (m.get("max_steps") or {}).get(task)),
                       ("eval_config.per_episode_seeds", lambda m, r: m.get("eval_config", {}).get("per_episode_seeds"))):
        if get(mb, rb) != get(mo, ro):
            raise ValueError(f"split_by_scene --across: {paths[0]} and {paths[1]} are not the same scenes: "
                             f"{field} {get(mb, rb)!r} against {get(mo, ro)!r}")
    return {"base": rb[variant], "other": ro[variant]}, mb


def main(args: SplitArgs) -> dict:
    if not args.runs:
        raise ValueError("split_by_scene: give at least one results.json")
    key = args.key or default_key(args.task)
    env = make_env(EnvConfig(task=args.task))
    splits, report = [], {"task": args.task, "key": key, "runs": []}
    if args.across is not None:
        if len(args.runs) % 2:
            raise ValueError(f"split_by_scene --across {args.across}: give BASE OTHER pairs of results.json, "
                             f"got {len(args.runs)} files")
        report["across"] = args.across
        runs = [(args.runs[i], args.runs[i + 1]) for i in range(0, len(args.runs), 2)]
    else:
        runs = list(args.runs)
    base = "base" if args.across is not None else args.base
    for path in runs:
        res, meta = read_pair(path, args.across, args.task) if args.across is not None else read_results(path)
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
        split = split_by_value(res, args.task, values, base=base, limit=limit)
        splits.append(split)
        name = " against ".join(map(str, path[::-1])) if isinstance(path, tuple) else str(path)
        report["runs"].append({"path": name, "seed": meta["seed"], "episodes": n, "split": split})
        print(f"{name} (seed {meta['seed']}, {n} episodes)\n\n{split_table(split, args.task, key)}\n")
    if len(splits) > 1:
        report["pooled"] = pool_splits(splits)
        print(f"pooled over {len(splits)} runs\n\n{split_table(report['pooled'], args.task, key)}")
    if args.out is not None:
        write_json(report, args.out)
    return report


if __name__ == "__main__":
    main(tyro.cli(SplitArgs))
