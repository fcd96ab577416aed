"""Benchmark the MJX task suite (not a test).

* env-steps/s for physics alone and physics + rendering at B in --batches (jitted, vmapped,
  timed after one warm-up call), a table plus JSON;
* ``--expert-success``: the scripted expert's success rate over --episodes seeded episodes per
  task (the suite's acceptance criterion: >= 95 % over 256).

    python scripts/bench_envs.py --batches 16 64 256 --steps 20 --out bench_envs.json
    python scripts/bench_envs.py --expert-success --episodes 256 --out expert_success.json
"""

from __future__ import annotations

import dataclasses
import platform
import statistics
import time

import jax
import numpy as np
import tyro

from tempofit_jax.envs import TASK_NAMES, EnvConfig, make_env
from tempofit_jax.envs.expert import expert_state, make_expert
from tempofit_jax.envs.render import no_renderer
from tempofit_jax.envs.rollout import make_rollout
from tempofit_jax.train.runinfo import write_json


@dataclasses.dataclass
class Args:
    tasks: tuple[str, ...] = ()  # default: all tasks (--expert-success) / two_drawers (speed)
    batches: tuple[int, ...] = (16, 64, 256)
    steps: int = 20
    repeats: int = 3
    """timed runs per (batch, mode) after the warm-up; the median is reported."""
    image_size: int = 64
    supersample: int = 1
    """EnvConfig.supersample of the rendered rows (k x k rays per pixel)."""
    expert_success: bool = False
    episodes: int = 256
    batch_size: int = 64
    seed: int = 0
    out: str = ""


def _device() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', '')} ({platform.processor() or platform.machine()})"


def bench_steps(task: str, batch: int, steps: int, image_size: int, render: bool, repeats: int = 3,
                supersample: int = 1) -> float:
    """env-steps/s: the median of ``repeats`` timed runs of ``steps`` vmapped steps (after a warm-up)."""
    cfg = EnvConfig(task=task, image_size=image_size, supersample=supersample)
    env = make_env(cfg, renderer_factory=None if render else no_renderer)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))

    def many(state, actions):
        return jax.lax.scan(lambda s, a: (step(s, a), None), state, actions)[0]

    many = jax.jit(many)
    state = reset(jax.random.split(jax.random.key(0), batch))
    acts = jax.random.uniform(jax.random.key(1), (steps, batch, env.action_dim), minval=-1, maxval=1)
    jax.block_until_ready(many(state, acts))  # compile + warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(many(state, acts))
        times.append(time.perf_counter() - t)
    return batch * steps / statistics.median(times)


def expert_success(task: str, episodes: int, batch: int, seed: int, image_size: int) -> dict:
    # the expert reads privileged state only, so its statistics need no images
    env = make_env(EnvConfig(task=task, image_size=image_size), renderer_factory=no_renderer)
    b = min(batch, episodes)
    pf, rf = make_expert(env, 5)
    run = make_rollout(env, pf, b, reset_fn=rf, privileged=True)
    succ, lens = [], []
    for j in range((episodes + b - 1) // b):
        r = run(expert_state(b), jax.random.fold_in(jax.random.key(seed), j))
        succ.append(np.asarray(r.success))
        lens.append(np.asarray(r.length))
    s, ln = np.concatenate(succ)[:episodes], np.concatenate(lens)[:episodes]
    return {"task": task, "episodes": int(episodes), "success": float(s.mean()),
            "mean_length": float(ln[s].mean()) if s.any() else None, "max_steps": env.max_steps}


def main(args: Args) -> None:
    out = {"device": _device(), "jax": jax.__version__}
    if args.expert_success:
        rows = []
        for t in args.tasks or TASK_NAMES:
            t0 = time.perf_counter()
            rows.append(expert_success(t, args.episodes, args.batch_size, args.seed, args.image_size))
            rows[-1]["seconds"] = round(time.perf_counter() - t0, 1)
            print(f"{t:18s} success {rows[-1]['success']:.3f} over {args.episodes} "
                  f"(mean length {rows[-1]['mean_length']}, {rows[-1]['seconds']} s)", flush=True)
        out["expert_success"] = rows
    else:
        rows = []
        print(f"device: {out['device']}")
        print(f"{'task':16s} {'B':>5s} {'physics steps/s':>16s} {'+render steps/s':>16s}")
        for t in args.tasks or ("two_drawers",):
            for b in args.batches:
                phys = bench_steps(t, b, args.steps, args.image_size, render=False, repeats=args.repeats)
                rend = bench_steps(t, b, args.steps, args.image_size, render=True, repeats=args.repeats,
                                   supersample=args.supersample)
                rows.append({"task": t, "batch": b, "physics_steps_per_s": phys,
                             "render_steps_per_s": rend, "image_size": args.image_size,
                             "supersample": args.supersample,
                             "steps": args.steps, "repeats": args.repeats})
                print(f"{t:16s} {b:5d} {phys:16.1f} {rend:16.1f}", flush=True)
                out["throughput"] = rows
                if args.out:  # after every row: a run cut short keeps what it measured
                    write_json(out, args.out)
    if args.out:
        write_json(out, args.out)


if __name__ == "__main__":
    main(tyro.cli(Args))
