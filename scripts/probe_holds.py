"""How the scripted expert waits, per task and hold mode, and whether a single frame can time it.

The expert re-plans every control step (as in the training demos) on physics-only envs (it
reads privileged state; no images are rendered). For each task and each ``--holds`` mode it
reports the expert's success and episode length, the share of steps that are waits, the share
that are *waits at rest* (the view shows hand and fingers at rest, yet the expert waits: only a
clock ends them), the restarts after a wait and those made from a view that was already at
rest while it waited (``envs.expert.hold_statistics``). ``--perturb`` adds the demos'
DART-style bursts (``DataConfig``'s ``perturb_prob 0.05``, ``perturb_grip_close 0.3``).

    python scripts/probe_holds.py                      # all tasks, count vs visible (≈ 5 min here)
    python scripts/probe_holds.py --perturb --episodes 64

Prints a table; writes ``hold_stats.json`` under ``--out-dir``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np
import tyro

from tempofit_jax.envs import TASK_NAMES, EnvConfig, make_env
from tempofit_jax.envs.expert import check_holds, expert_state, hold_statistics, make_expert
from tempofit_jax.envs.render import no_renderer
from tempofit_jax.envs.rollout import ActionPerturbation, make_rollout
from tempofit_jax.train.runinfo import write_json


@dataclasses.dataclass(frozen=True)
class Args:
    """Command-line arguments.

    Attributes:
      tasks: suite tasks.
      holds: the hold modes to compare (``envs.expert``: count, visible, visible+m).
      episodes: episodes per task and mode (one batch; the same reset keys for every mode).
      seed: their seed.
      perturb: the training demos' bursts in the executed actions (labels stay the expert's).
      out_dir: where ``hold_stats.json`` goes.
    """

    tasks: tuple[str, ...] = TASK_NAMES
    holds: tuple[str, ...] = ("count", "visible")
    episodes: int = 32
    seed: int = 0
    perturb: bool = False
    out_dir: Path = Path("runs/hold_stats")


def probe(task: str, holds: str, episodes: int, seed: int, perturb: bool) -> dict:
    env = make_env(EnvConfig(task=task), renderer_factory=no_renderer)
    pf, rf = make_expert(env, horizon=1, advance=1, holds=holds)
    pert = ActionPerturbation(0.05, 4, 1.0, 0.3) if perturb else None
    run = make_rollout(env, pf, episodes, replan_every=1, reset_fn=rf, privileged=True, record=True,
                       perturb=pert)
    r = jax.device_get(run(expert_state(episodes), jax.random.key(seed)))
    valid = ~np.asarray(r.done)
    stats = hold_statistics(r.info, r.actions, valid)
    ok = np.asarray(r.success)
    return {"task": task, "holds": holds, "episodes": episodes, "success": float(ok.mean()),
            "mean_length": float(np.asarray(r.length)[ok].mean()) if ok.any() else None,
            "max_steps": env.max_steps, **stats}


def main(a: Args) -> None:
    unknown = [t for t in a.tasks if t not in TASK_NAMES]
    if unknown:
        raise ValueError(f"Args.tasks: unknown task(s) {unknown}; the suite's are {list(TASK_NAMES)}")
    if a.episodes < 1:
        raise ValueError(f"Args.episodes must be >= 1, got {a.episodes}")
    for h in a.holds:
        check_holds(h, 1, "Args.holds")
    a.out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    head = ("| task | holds | success | length (limit) | waits | waits at rest | restarts | "
            "from rest | longest wait |\n|---|---|---|---|---|---|---|---|---|")
    print(head, flush=True)
    for task in a.tasks:
        for holds in a.holds:
            t0 = time.time()
            r = probe(task, holds, a.episodes, a.seed, a.perturb)
            r["seconds"] = round(time.time() - t0, 1)
            rows.append(r)
            ln = "-" if r["mean_length"] is None else f"{r['mean_length']:.1f}"
            print(f"| {task} | {holds} | {r['success']:.3f} | {ln} ({r['max_steps']}) | {r['wait']:.3f} | "
                  f"{r['wait_at_rest']:.3f} | {r['restarts']} | {r['restarts_from_rest']} | "
                  f"{r['longest_wait']} |", flush=True)
            write_json({"args": dataclasses.asdict(a), "jax": jax.__version__, "rows": rows},
                       a.out_dir / "hold_stats.json")


if __name__ == "__main__":
    main(tyro.cli(Args))
