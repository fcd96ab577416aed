#!/usr/bin/env python
"""Per-layer diagnostic of what TempoFit would inject into a policy (see
``tempofit_jax/eval/memory_probe.py``): retrieval sharpness, recency, and how far the injection
moves the keys and values compared with how far they move between two policy calls.

    python scripts/probe_memory.py --policy tempofit_jax/assets/pi05_small --out-dir runs/probe

Prints one table per task; writes ``memory_probe.json`` and ``memory_probe.md``. Expert episodes
from ``--seed`` (default 999, not a training seed); training-free, no rollout.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import tyro

from tempofit_jax.config import TempoFitConfig
from tempofit_jax.envs.config import EVAL_REPLAN_EVERY, TASK_NAMES
from tempofit_jax.eval.demo import BUNDLED_POLICY


@dataclasses.dataclass(frozen=True)
class Args:
    """Command-line arguments.

    Attributes:
      policy: policy bundle directory.
      out_dir: where the JSON and markdown go.
      tasks: suite tasks.
      episodes: expert episodes per task.
      seed: their seed base.
      windows: probed frames per task (each with its C predecessors).
      stride: control steps between two policy calls (the evaluation's replan_every; stages 3-5
        were probed at 5, the protocol before session 9).
      tempofit: retrieval / injection settings (layers ignored: every layer is probed).
    """

    policy: Path = BUNDLED_POLICY
    out_dir: Path = Path("runs/probe")
    tasks: tuple[str, ...] = TASK_NAMES
    episodes: int = 4
    seed: int = 999
    windows: int = 16
    stride: int = EVAL_REPLAN_EVERY
    tempofit: TempoFitConfig = TempoFitConfig()


def main(a: Args) -> None:
    from tempofit_jax.eval.bundle import load_bundle
    from tempofit_jax.eval.memory_probe import markdown, memory_probe
    from tempofit_jax.train.demos import generate_demos
    from tempofit_jax.train.job import make_envs
    from tempofit_jax.train.runinfo import write_json

    b = load_bundle(a.policy)
    envs = make_envs(b.tokenizer, b.model, a.tasks, **b.env_defaults)
    data, _ = generate_demos(envs, a.episodes, a.episodes, a.seed)
    rep = memory_probe(b, data, a.tasks, tempofit=a.tempofit, stride=a.stride, windows=a.windows)
    a.out_dir.mkdir(parents=True, exist_ok=True)
    write_json({"policy": str(a.policy), "seed": a.seed, "episodes": a.episodes, "stride": a.stride,
                "tempofit": dataclasses.asdict(a.tempofit), "tasks": rep}, a.out_dir / "memory_probe.json")
    table = markdown(rep, a.tempofit)
    (a.out_dir / "memory_probe.md").write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main(tyro.cli(Args))
