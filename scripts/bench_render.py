"""Benchmark the pure-JAX camera renderer (not a test).

Images/s of `envs.render.make_renderer` on a task scene of the suite, vmapped over a batch of
B episodes (each in a slightly different pose), for every B in --batches and H = W in --sizes:
one jitted call per configuration, timed after a warm-up call (median of --reps, with
`block_until_ready`). Prints a table and writes JSON to --out.

    python scripts/bench_render.py --batches 16 64 --sizes 64 128 --out bench_render.json
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import tyro
from mujoco import mjx

from tempofit_jax.envs import CAMERAS, EnvConfig, make_env
from tempofit_jax.envs.render import make_renderer


@dataclasses.dataclass
class Args:
    task: str = "two_drawers"           # scene whose model is rendered
    batches: tuple[int, ...] = (16, 64)
    sizes: tuple[int, ...] = (64, 128)
    shadows: bool = False
    pixel_chunk: int = 4096
    reps: int = 3
    seed: int = 0
    out: str = "bench_render.json"


def _batch(m: mujoco.MjModel, b: int, seed: int):
    """B mjx.Data of the model, qpos jittered around qpos0, stacked on axis 0."""
    rng = np.random.default_rng(seed)
    ds = []
    for _ in range(b):
        d = mujoco.MjData(m)
        d.qpos[:] = m.qpos0 + rng.normal(0.0, 0.01, m.nq)
        mujoco.mj_forward(m, d)
        ds.append(mjx.put_data(m, d))
    return jax.tree.map(lambda *x: jnp.stack(x), *ds)


def _time(fn, x, reps: int) -> tuple[float, float]:
    """Median (wall, process CPU) seconds per call; CPU time is the steadier figure on a
    shared host (it counts all of XLA's threads, not other processes)."""
    jax.block_until_ready(fn(x))                    # compile + warm-up
    wall, cpu = [], []
    for _ in range(reps):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(x))
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return float(np.median(wall)), float(np.median(cpu))


def main(args: Args) -> dict:
    env = make_env(EnvConfig(task=args.task), renderer_factory=lambda *a, **k: None)
    m = env.mj_model
    rows = []
    for size in args.sizes:
        render = make_renderer(m, CAMERAS, size, size, shadows=args.shadows,
                               pixel_chunk=args.pixel_chunk)
        fn = jax.jit(jax.vmap(render))
        for b in args.batches:
            sec, cpu = _time(fn, _batch(m, b, args.seed), args.reps)
            n_img = b * len(CAMERAS)
            rows.append({"size": size, "batch": b, "n_cams": len(CAMERAS), "sec_per_call": sec,
                         "images_per_s": n_img / sec, "ms_per_image": 1e3 * sec / n_img,
                         "cpu_sec_per_call": cpu, "cpu_ms_per_image": 1e3 * cpu / n_img})
    dev = jax.devices()[0]
    result = {"task": args.task, "ngeom": int(m.ngeom), "shadows": args.shadows,
              "pixel_chunk": args.pixel_chunk, "reps": args.reps,
              "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
              "host": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
              "jax": jax.__version__, "rows": rows}
    print(f"renderer on {result['device']} ({args.task}, {m.ngeom} geoms, cameras {CAMERAS}, "
          f"shadows={args.shadows}, pixel_chunk={args.pixel_chunk})")
    print(f"{'H=W':>5} {'B':>5} {'s/call':>9} {'images/s':>10} {'ms/image':>9} "
          f"{'cpu ms/image':>13}")
    for r in rows:
        print(f"{r['size']:>5} {r['batch']:>5} {r['sec_per_call']:>9.3f} "
              f"{r['images_per_s']:>10.1f} {r['ms_per_image']:>9.2f} "
              f"{r['cpu_ms_per_image']:>13.2f}")
    if args.out:
        from tempofit_jax.convert.atomic import atomic_path

        with atomic_path(args.out, force=True) as tmp:
            tmp.write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
