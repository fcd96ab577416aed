"""CPU benchmark of ``policy_step``: memoryless vs TempoFit (C = 4/8/16/32) vs frame stacking (k = 4/8).

All rows run in one process on the same random-weight model; after a warm-up that fills each
memory / frame stack, the calls of the compiled steps are *interleaved* (one call of every row per round), so a change
in machine load hits every row alike, and each row's median is reported as a ratio to the
memoryless median of the same run. Memory per row: the bytes of the policy state carried between
steps, and XLA's compiled-step memory analysis (arguments + outputs + temporaries − aliased).

    python scripts/bench_memory.py                       # pi05_tiny, B=1, 20 calls per row
    python scripts/bench_memory.py --config pi0_tiny --batch 4 --calls 40 --out-dir runs/bench_memory

Writes ``bench_memory.json`` and ``bench_memory.md`` (atomically) to ``--out-dir`` and prints the
table. A benchmark, not a test; the full-size GPU benchmark is ``scripts/bench_latency.py``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import statistics
import time
from pathlib import Path

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    config: str = "pi05_tiny"  # registered model config (tempofit_jax.config.MODEL_CONFIGS)
    batch: int = 1  # episodes per step
    calls: int = 20  # timed calls per row (median reported); at least 20
    warmup: int = 3  # extra untimed calls after the memory / frame stack is full
    num_steps: int = 10  # flow-sampler Euler steps
    capacities: tuple[int, ...] = (4, 8, 16, 32)  # TempoFit C
    stacks: tuple[int, ...] = (4, 8)  # frame stacking k
    seed: int = 0
    out_dir: Path = Path("runs/bench_memory")


def _write_atomic(path: Path, text: str) -> None:
    from tempofit_jax.convert.atomic import atomic_path

    with atomic_path(path, force=True) as tmp:
        tmp.write_text(text)


def _observation(cfg, batch: int, seed: int):
    import jax.numpy as jnp
    import numpy as np

    from tempofit_jax.models.pi0 import Observation

    r = np.random.default_rng(seed)
    n = cfg.siglip.image_size
    valid = max(1, cfg.max_token_len * 3 // 4)
    return Observation(
        images={c: jnp.asarray(r.uniform(-1, 1, (batch, n, n, 3)), jnp.float32) for c in cfg.camera_names},
        image_masks={c: jnp.full((batch,), i < 2) for i, c in enumerate(cfg.camera_names)},  # last camera masked
        state=jnp.asarray(r.uniform(-1, 1, (batch, cfg.action_dim)), jnp.float32),
        tokenized_prompt=jnp.asarray(r.integers(3, cfg.vocab_size, (batch, cfg.max_token_len)), jnp.int32),
        tokenized_prompt_mask=jnp.asarray(np.arange(cfg.max_token_len)[None] < valid).repeat(batch, 0),
    )


def _params(cfg, seed: int):
    """Random weights drawn with NumPy in the model's tree (no XLA compile of an init)."""
    from tempofit_jax.models import pi0

    return pi0.init_params_numpy(cfg, seed)


def _tree_bytes(tree) -> int:
    import jax

    return int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree) if hasattr(x, "dtype")
                   and not jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)))


def _compile(policy, params, state, obs):
    """The compiled (state-donating) step and XLA's memory analysis of it."""
    compiled = policy.step.lower(params, state, obs).compile()
    ma = compiled.memory_analysis()
    if ma is None:
        return compiled, {}
    fields = ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes", "alias_size_in_bytes")
    out = {f: int(getattr(ma, f, 0) or 0) for f in fields}
    out["peak_estimate_bytes"] = (out["argument_size_in_bytes"] + out["output_size_in_bytes"]
                                  + out["temp_size_in_bytes"] - out["alias_size_in_bytes"])
    return compiled, out


def main(args: Args) -> dict:
    import jax

    from tempofit_jax.config import MEMORYLESS, TempoFitConfig, get_model_config
    from tempofit_jax.policy import make_policy

    if args.calls < 20:
        raise ValueError(f"--calls must be >= 20 (median of at least 20 calls), got {args.calls}")
    cfg = get_model_config(args.config)
    params = _params(cfg, args.seed)
    obs = _observation(cfg, args.batch, args.seed + 1)

    rows = [("memoryless", "memoryless", 1, make_policy(cfg, MEMORYLESS, num_steps=args.num_steps))]
    rows += [(f"tempofit_C{c}", "tempofit", c, make_policy(cfg, TempoFitConfig(capacity=c), num_steps=args.num_steps))
             for c in args.capacities]
    rows += [(f"framestack_k{k}", "framestack", k, make_policy(cfg, MEMORYLESS, num_steps=args.num_steps, frame_stack=k))
             for k in args.stacks]

    live = {}
    results = {}
    for name, kind, history, policy in rows:
        state = policy.init_state(args.batch, jax.random.key(args.seed + 2))
        t0 = time.perf_counter()
        step, mem = _compile(policy, params, state, obs)
        compile_s = time.perf_counter() - t0
        for _ in range(history + args.warmup):  # fill the memory / frame stack, then warm up
            actions, state = step(params, state, obs)
        jax.block_until_ready((actions, state))
        live[name] = [step, state, policy]
        results[name] = {"row": name, "kind": kind, "history": history, "compile_s": compile_s,
                         "state_bytes": _tree_bytes(state), **mem, "times_ms": []}
        print(f"  compiled {name} in {compile_s:.1f} s", flush=True)

    for _ in range(args.calls):  # interleaved rounds
        for name, entry in live.items():
            step, state = entry[0], entry[1]
            t0 = time.perf_counter()
            actions, state = step(params, state, obs)
            jax.block_until_ready((actions, state))
            results[name]["times_ms"].append(1e3 * (time.perf_counter() - t0))
            entry[1] = state

    base = results["memoryless"]
    base_ms = statistics.median(base["times_ms"])
    for r in results.values():
        med = statistics.median(r["times_ms"])
        r["median_ms"] = med
        r["latency_ratio"] = med / base_ms
        if "peak_estimate_bytes" in r and base.get("peak_estimate_bytes"):
            r["peak_estimate_ratio"] = r["peak_estimate_bytes"] / base["peak_estimate_bytes"]
        policy = live[r["row"]][2]
        r["trace_count"] = policy.trace_count
        r["memory_layers"] = list(policy.layers)
        r["prefix_len"] = policy.prefix_config.prefix_len

    report = {
        "config": args.config, "batch": args.batch, "calls": args.calls, "num_steps": args.num_steps,
        "device": str(jax.devices()[0]), "jax": jax.__version__, "platform": platform.platform(),
        "cpu_count": os.cpu_count(), "rows": list(results.values()),
    }
    table = _table(report)
    print(table)
    _write_atomic(args.out_dir / "bench_memory.json", json.dumps(report, indent=2) + "\n")
    _write_atomic(args.out_dir / "bench_memory.md", table + "\n")
    return report


def _table(report: dict) -> str:
    lines = [
        f"policy_step on {report['device']} ({report['config']}, B={report['batch']}, "
        f"{report['num_steps']} flow steps, median of {report['calls']} interleaved calls)",
        "",
        "| row | history | prefix tokens | median ms | × memoryless | carried state KiB | XLA peak est. KiB | × memoryless |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in report["rows"]:
        peak = r.get("peak_estimate_bytes")
        lines.append(
            f"| {r['row']} | {r['history']} | {r['prefix_len']} | {r['median_ms']:.2f} | {r['latency_ratio']:.3f} | "
            f"{r['state_bytes'] / 1024:.1f} | "
            + (f"{peak / 1024:.1f} | {r.get('peak_estimate_ratio', float('nan')):.2f} |" if peak else "n/a | n/a |")
        )
    return "\n".join(lines)


if __name__ == "__main__":
    main(tyro.cli(Args))
