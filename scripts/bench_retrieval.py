"""The TempoFit retrieval of one memory layer at π0.5 size: dense vs online, memory and time.

``retrieval_impl="dense"`` forms the whole ``[S, C·S]`` weight map per KV head in float32;
``"online"`` visits the C slots with a running max and sum (``tempofit_jax/memory/retrieval.py``).
Per (B, C) and implementation this reports XLA's memory analysis of the compiled retrieval
(temporaries: what the weight map costs; compile only, nothing is allocated) and, where
``--time-max-batch`` allows, the median of ``--calls`` timed calls after a warm-up
(``block_until_ready``), the two implementations interleaved call by call so that load hits both
alike. Shapes: π0.5's prefix (``--tokens`` 968 = 3 cameras × 256 + 200 prompt tokens, of which
``--valid`` are retrievable), 1 KV head (Gemma-2B's MQA), head dim 256, bfloat16 keys and values.

    python scripts/bench_retrieval.py                                  # this backend, JSON + table
    python scripts/bench_retrieval.py --batches 1 8 --capacities 8 --time-max-batch 8

Writes ``bench_retrieval.json`` and ``bench_retrieval.md`` to ``--out-dir``. A benchmark, not a
test (``tests/test_memory_retrieval.py`` checks that both give the float64 reference's result).
"""

from __future__ import annotations

import dataclasses
import json
import platform
import statistics
import time
from pathlib import Path

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    batches: tuple[int, ...] = (1, 8, 32, 64)
    capacities: tuple[int, ...] = (8, 32)
    tokens: int = 968  # prefix tokens per frame (S)
    valid: int = 712  # retrievable tokens per frame (LIBERO: one camera masked, 60 prompt tokens)
    head_dim: int = 256
    kv_heads: int = 1
    dtype: str = "bfloat16"
    calls: int = 10  # timed calls per row (median)
    time_max_batch: int = 1  # time rows up to this batch (memory analysis for every row)
    seed: int = 0
    out_dir: Path = Path("runs/bench_retrieval")


def _fn(impl: str):
    import jax

    from tempofit_jax.memory import retrieval as R

    def f(k, k_hist, v_hist, mask, t, tau):
        bias = R.fgtb_bias(t, tau, R.alibi_slopes(k.shape[2]), 0.25, float(k.shape[1]))
        return R.kk_retrieve(k, k_hist, v_hist, mask, bias, impl=impl)[:2]

    return jax.jit(f)


def _inputs(a: Args, b: int, c: int, concrete: bool):
    import jax
    import jax.numpy as jnp
    import numpy as np

    dt = jnp.dtype(a.dtype)
    shapes = [((b, a.tokens, a.kv_heads, a.head_dim), dt), ((b, c, a.tokens, a.kv_heads, a.head_dim), dt),
              ((b, c, a.tokens, a.kv_heads, a.head_dim), dt), ((b, c, a.tokens), jnp.bool_),
              ((b,), jnp.int32), ((b, c), jnp.int32)]
    if not concrete:
        return [jax.ShapeDtypeStruct(s, d) for s, d in shapes]
    r = np.random.default_rng(a.seed)
    k = jnp.asarray(r.normal(size=shapes[0][0]), dt)
    kh = jnp.asarray(r.normal(size=shapes[1][0]), dt)
    vh = jnp.asarray(r.normal(size=shapes[2][0]), dt)
    mask = jnp.asarray(np.broadcast_to(np.arange(a.tokens) < a.valid, shapes[3][0]))
    t = jnp.full((b,), c, jnp.int32)
    tau = jnp.broadcast_to(jnp.arange(c, dtype=jnp.int32), (b, c))
    return [k, kh, vh, mask, t, tau]


def _row(a: Args, b: int, c: int) -> dict:
    import jax
    import numpy as np

    row = {"batch": b, "capacity": c}
    compiled = {}
    for impl in ("dense", "online"):
        exe = _fn(impl).lower(*_inputs(a, b, c, concrete=False)).compile()
        m = exe.memory_analysis()
        row[f"{impl}_temp_bytes"] = None if m is None else int(m.temp_size_in_bytes)
        compiled[impl] = exe
    if b <= a.time_max_batch:
        xs = _inputs(a, b, c, concrete=True)
        outs = {impl: jax.block_until_ready(compiled[impl](*xs)) for impl in compiled}  # warm-up
        d, o = (np.asarray(outs[i][0], np.float32) for i in ("dense", "online"))
        row["online_vs_dense_rel_diff"] = float(np.linalg.norm(o - d) / np.linalg.norm(d))
        times = {impl: [] for impl in compiled}
        for _ in range(a.calls):
            for impl, exe in compiled.items():
                t0 = time.perf_counter()
                jax.block_until_ready(exe(*xs))
                times[impl].append(1e3 * (time.perf_counter() - t0))
        for impl in compiled:
            row[f"{impl}_median_ms"] = statistics.median(times[impl])
        row["online_over_dense_time"] = row["online_median_ms"] / row["dense_median_ms"]
    return row


def _markdown(rows, device: str) -> str:
    mib = lambda x: "n/a" if x is None else f"{x / 2**20:,.0f}"
    lines = [f"Retrieval of one memory layer, {device}", "",
             "| B | C | dense temp MiB | online temp MiB | online / dense memory | dense ms | online ms | online / dense time |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ratio = (f"{r['online_temp_bytes'] / r['dense_temp_bytes']:.3f}"
                 if r["dense_temp_bytes"] and r["online_temp_bytes"] is not None else "n/a")
        t = (f"{r['dense_median_ms']:.2f} | {r['online_median_ms']:.2f} | {r['online_over_dense_time']:.3f}"
             if "dense_median_ms" in r else "– | – | –")
        lines.append(f"| {r['batch']} | {r['capacity']} | {mib(r['dense_temp_bytes'])} | "
                     f"{mib(r['online_temp_bytes'])} | {ratio} | {t} |")
    return "\n".join(lines) + "\n"


def main(a: Args) -> None:
    import jax

    from tempofit_jax.train.runinfo import write_json

    if a.valid > a.tokens or min(a.batches) < 1 or min(a.capacities) < 1 or a.calls < 1:
        raise ValueError(f"bench_retrieval: need 1 <= valid <= tokens, batches/capacities/calls >= 1; got {a}")
    dev = jax.devices()[0]
    device = f"{dev.platform}:{getattr(dev, 'device_kind', '')} ({platform.machine()})"
    rows = []
    a.out_dir.mkdir(parents=True, exist_ok=True)
    for c in a.capacities:
        for b in a.batches:
            rows.append(_row(a, b, c))
            print(json.dumps(rows[-1]), flush=True)
            out = {"device": device, "jax": jax.__version__, "args": {k: str(v) for k, v in vars(a).items()},
                   "rows": rows}
            write_json(out, a.out_dir / "bench_retrieval.json")
    text = _markdown(rows, device)
    (a.out_dir / "bench_retrieval.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main(tyro.cli(Args))
