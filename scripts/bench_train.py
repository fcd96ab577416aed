"""Train-step throughput of a policy config: compute dtype × batch size, compile time, memory.

Per row (``--dtypes`` × ``--batches``) the exact step of ``scripts/train.py`` is built
(``train.loop.prepare_training``: AdamW + schedule, EMA, the flow-matching loss through the
adapter), compiled ahead of time (the compile is timed, and XLA's memory analysis of the
executable is read), then run on synthetic demo frames of the suite's shapes (random images,
states and actions; the suite's instruction tokens) for ``--warmup`` steps and ``--steps`` timed
ones, sampling each batch on device as training does. Steps per second are over the timed
steps, ended with ``block_until_ready``; the rows run one after another in one process, so the
ratios between rows come from one card under one load.

    python scripts/bench_train.py                                   # pi05_small, f32 vs bf16, B = 64/128/256
    python scripts/bench_train.py --model pi05_small_test --batches 8 --steps 5   # CPU smoke run

Writes ``bench_train.json`` and ``bench_train.md`` to ``--out-dir``. A benchmark, not a test
(``tests/test_train_loop.py`` checks the bf16 loss and grads against float32's).
"""

from __future__ import annotations

import dataclasses
import json
import platform
import time
from pathlib import Path

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    model: str = "pi05_small"
    dtypes: tuple[str, ...] = ("float32", "bfloat16")
    batches: tuple[int, ...] = (64, 128, 256)
    steps: int = 100  # timed steps per row
    warmup: int = 5  # untimed steps per row after the compile
    frames: int = 8192  # synthetic demo frames on device
    seed: int = 0
    out_dir: Path = Path("runs/bench_train")


def synthetic_frames(spec, n: int, episode_len: int, seed: int, token_table):
    """Random demo frames of ``spec`` (numpy): episodes of ``episode_len`` frames."""
    import numpy as np

    from tempofit_jax.train.data import make_frame_data

    r = np.random.default_rng(seed)
    images = {c: r.integers(0, 256, (n, spec.image_size, spec.image_size, 3), dtype=np.uint8) for c in spec.cameras}
    row = np.asarray(token_table)[0]
    tokens = np.tile(row, (n, 1)).astype(np.int32)
    return make_frame_data(images, r.uniform(-1, 1, (n, spec.state_dim)), r.uniform(-1, 1, (n, spec.action_dim)),
                           tokens, tokens != 0, np.arange(n) // episode_len, np.zeros(n, np.int64))


def bench_row(a: Args, dtype: str, batch: int, data, tokenizer, spec, norm) -> dict:
    import jax
    import numpy as np

    from tempofit_jax.train.configs import TrainConfig
    from tempofit_jax.train.loop import make_sampler, prepare_training
    from tempofit_jax.train.state import init_train_state

    # the schedule of a real run (its length does not change the step's cost)
    cfg = TrainConfig(model=a.model, batch_size=batch, steps=10_000, compute_dtype=dtype,
                      out_dir=str(a.out_dir / "scratch"))
    prep = prepare_training(cfg, tokenizer, spec, norm=norm)
    t0 = time.perf_counter()
    compiled = prep.compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    temp = getattr(mem, "temp_size_in_bytes", None) if mem is not None else None

    from tempofit_jax.models import pi0

    state = init_train_state(pi0.init_params(prep.model_config, jax.random.key(a.seed)), prep.tx)
    sample = make_sampler(batch, prep.model_config.action_horizon)
    rng = jax.random.key(a.seed + 1)
    for s in range(a.warmup):
        state, met = compiled(state, sample(data, rng, np.int32(s)), rng)
    jax.block_until_ready(met)
    t0 = time.perf_counter()
    for s in range(a.warmup, a.warmup + a.steps):
        state, met = compiled(state, sample(data, rng, np.int32(s)), rng)
    jax.block_until_ready((state, met))
    dt = time.perf_counter() - t0
    return {"dtype": dtype, "batch": batch, "compile_s": compile_s, "steps_per_s": a.steps / dt,
            "samples_per_s": a.steps * batch / dt, "ms_per_step": 1e3 * dt / a.steps,
            "temp_bytes": temp, "final_loss": float(met["loss"])}


def main(a: Args) -> list[dict]:
    import jax
    import numpy as np

    from tempofit_jax.train.configs import get_config
    from tempofit_jax.train.job import TrainArgs, make_envs
    from tempofit_jax.train.loop import FrameSpec
    from tempofit_jax.train.normalize import compute_norm_stats
    from tempofit_jax.train.text import SuiteTokenizer

    tokenizer = SuiteTokenizer.load(TrainArgs().tokenizer)
    env = make_envs(tokenizer, get_config(a.model), ("stove_toggle",))["stove_toggle"]
    spec = FrameSpec.of_env(env)
    host = synthetic_frames(spec, a.frames, 100, a.seed, env.token_table)
    norm = compute_norm_stats(np.asarray(host.state), np.asarray(host.actions))
    data = jax.device_put(host)
    rows = []
    for dtype in a.dtypes:
        for b in a.batches:
            row = bench_row(a, dtype, b, data, tokenizer, spec, norm)
            rows.append(row)
            print(f"{dtype:>8} B={b:<4} compile {row['compile_s']:6.1f} s  {row['steps_per_s']:7.2f} steps/s  "
                  f"{row['samples_per_s']:8.0f} samples/s  temp {(row['temp_bytes'] or 0) / 2**20:8.1f} MiB", flush=True)
            _write(a, rows)
    return rows


def _write(a: Args, rows: list[dict]) -> None:
    import jax

    a.out_dir.mkdir(parents=True, exist_ok=True)
    dev = jax.devices()[0]
    meta = {"model": a.model, "steps": a.steps, "warmup": a.warmup, "frames": a.frames, "backend": jax.default_backend(),
            "device": getattr(dev, "device_kind", str(dev)), "jax": jax.__version__, "host": platform.node()}
    base = {r["batch"]: r for r in rows if r["dtype"] == "float32"}
    lines = [f"train step, {a.model} on {meta['device']} ({meta['backend']}, jax {meta['jax']}), {a.steps} timed steps",
             "", "| dtype | batch | compile (s) | steps/s | samples/s | vs float32 | XLA temp (MiB) |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        ref = base.get(r["batch"])
        ratio = f"{r['samples_per_s'] / ref['samples_per_s']:.2f}×" if ref else "–"
        temp = f"{r['temp_bytes'] / 2**20:.1f}" if r["temp_bytes"] is not None else "–"
        lines.append(f"| {r['dtype']} | {r['batch']} | {r['compile_s']:.1f} | {r['steps_per_s']:.2f} | "
                     f"{r['samples_per_s']:.0f} | {ratio} | {temp} |")
    tmp = a.out_dir / "bench_train.json.tmp"
    tmp.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    tmp.replace(a.out_dir / "bench_train.json")
    (a.out_dir / "bench_train.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    args = tyro.cli(Args)
    main(args)
    print((args.out_dir / "bench_train.md").read_text())
