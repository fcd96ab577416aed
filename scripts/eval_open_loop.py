#!/usr/bin/env python
"""Open-loop imitation check of a policy bundle on fresh expert episodes (see
``tempofit_jax/eval/open_loop.py``): flow-matching loss and action error per task.

    python scripts/eval_open_loop.py --policy tempofit_jax/assets/pi05_small --out-dir runs/open_loop

Prints a table; writes ``open_loop.json`` and ``open_loop.md``. The expert episodes use
``--seed`` (default 999, not a training seed); ``--demo-cache`` reuses / stores them.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import tyro

from tempofit_jax.envs.config import TASK_NAMES
from tempofit_jax.eval.demo import BUNDLED_POLICY


@dataclasses.dataclass(frozen=True)
class Args:
    """Command-line arguments.

    Attributes:
      policy: policy bundle directory.
      out_dir: where the JSON and markdown go.
      tasks: suite tasks.
      episodes: fresh expert episodes per task.
      seed: their seed base (the bundled policy's demos used seed 0).
      frames_per_task: evenly spaced frames evaluated per task.
      demo_cache: optional ``.npz`` of the expert frames (read if it exists, else written).
    """

    policy: Path = BUNDLED_POLICY
    out_dir: Path = Path("runs/open_loop")
    tasks: tuple[str, ...] = TASK_NAMES
    episodes: int = 2
    seed: int = 999
    frames_per_task: int = 64
    demo_cache: Path | None = None


def main(a: Args) -> None:
    from tempofit_jax.eval.bundle import load_bundle
    from tempofit_jax.eval.open_loop import markdown, open_loop_report
    from tempofit_jax.train.demos import generate_demos
    from tempofit_jax.train.job import load_frames, make_envs, save_frames
    from tempofit_jax.train.runinfo import write_json

    b = load_bundle(a.policy)
    if a.demo_cache is not None and a.demo_cache.exists():
        data = load_frames(a.demo_cache, supersample=b.supersample)
    else:
        envs = make_envs(b.tokenizer, b.model, a.tasks, **b.env_defaults)
        data, _ = generate_demos(envs, a.episodes, a.episodes, a.seed)
        if a.demo_cache is not None:
            save_frames(data, a.demo_cache, supersample=b.supersample)
    rep = open_loop_report(b, data, a.tasks, frames_per_task=a.frames_per_task)
    a.out_dir.mkdir(parents=True, exist_ok=True)
    write_json({"policy": str(a.policy), "seed": a.seed, "episodes": a.episodes, "tasks": rep},
               a.out_dir / "open_loop.json")
    table = markdown(rep)
    (a.out_dir / "open_loop.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main(tyro.cli(Args))
