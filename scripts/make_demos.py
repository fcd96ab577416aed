"""Write scripted-expert demo datasets for the MJX task suite (format: docs/DATA.md).

    python scripts/make_demos.py --out-dir data/demos --episodes-per-task 64 --image-size 64
"""

from __future__ import annotations

import dataclasses

import tyro

from tempofit_jax.envs.config import TASK_NAMES, EnvConfig
from tempofit_jax.envs.demos import write_demos


@dataclasses.dataclass
class Args:
    out_dir: str
    tasks: tuple[str, ...] = TASK_NAMES
    episodes_per_task: int = 64  # 0: media only
    batch_size: int = 32
    image_size: int = 64
    seed: int = 0
    replan_every: int = 5
    keep_failures: bool = False
    perturb_prob: float = 0.0  # DART-style bursts (envs.rollout.ActionPerturbation); needs --replan-every 1
    perturb_max_len: int = 4
    perturb_scale: float = 1.0
    holds: str = "count"  # the expert's waits (envs.expert): count, visible or visible+m; visible needs --replan-every 1
    media_dir: str = ""  # also write one expert GIF + contact sheet per task here (docs/media)


def main(args: Args) -> None:
    bad = [t for t in args.tasks if t not in TASK_NAMES]
    if bad:
        raise SystemExit(f"unknown tasks {bad}; choose from {TASK_NAMES}")
    if args.media_dir:
        from tempofit_jax.envs.media import export_task_media

        for t in args.tasks:
            m = export_task_media(t, args.media_dir, seed=args.seed)
            print(f"{t:18s} {m['gif']} ({m['bytes'] // 1024} KiB, success={m['success']})")
    if args.episodes_per_task == 0:
        return
    configs = [EnvConfig(task=t, image_size=args.image_size) for t in args.tasks]
    perturb = None
    if args.perturb_prob > 0:
        from tempofit_jax.envs.rollout import ActionPerturbation

        perturb = ActionPerturbation(args.perturb_prob, args.perturb_max_len, args.perturb_scale)
    meta = write_demos(args.out_dir, configs, args.episodes_per_task, batch_size=args.batch_size,
                       seed=args.seed, replan_every=args.replan_every,
                       keep_failures=args.keep_failures, perturb=perturb, holds=args.holds)
    for name, t in meta["tasks"].items():
        print(f"{name:18s} kept {t['kept']}/{t['simulated']} episodes")
    print(f"{sum(c['frames'] for c in meta['chunks'])} frames in {len(meta['chunks'])} chunks "
          f"-> {args.out_dir}")


if __name__ == "__main__":
    main(tyro.cli(Args))
