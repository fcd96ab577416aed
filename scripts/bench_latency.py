"""Latency and peak memory of ``policy_step``: memoryless vs TempoFit vs frame stacking.

The paper's Table III redone with our implementation. Each configuration ("row") runs in its
own process (``XLA_PYTHON_CLIENT_PREALLOCATE=false``) so that ``peak_bytes_in_use`` is that
configuration's alone. A further process measures the split of the time (vision encoder, prefix
pass, one denoise step, memory retrieval + injection) and the ceilings of the card (a bf16
8192³ matmul, a large device-to-device copy).

    # full size on a GPU (random weights, bf16 compute, bf16 inference params)
    python scripts/bench_latency.py --config pi05_libero --out-dir runs/bench_latency
    # a quick CPU smoke run of the same code
    python scripts/bench_latency.py --config pi05_tiny --calls 5 --rows b1

Writes ``bench_latency.json`` and ``bench_latency.md`` to ``--out-dir`` and prints the table.
``scripts/plot_bench.py`` draws latency vs history length from the JSON.
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Literal

import tyro


@dataclasses.dataclass(frozen=True)
class Row:
    name: str
    kind: Literal["memoryless", "tempofit", "framestack"]
    batch: int = 1
    capacity: int = 0  # TempoFit C
    k: int = 1  # frame stacking history
    drop: bool = False  # the always-masked cameras left out of the prefix (Pi0Config.without_cameras)
    unroll: bool = False  # the flow sampler's steps inlined (make_policy(sampler_unroll=True))
    online: bool = False  # TempoFit's retrieval as an online softmax over the slots (retrieval_impl="online")

    @property
    def history(self) -> int:
        return {"memoryless": 1, "tempofit": self.capacity, "framestack": self.k}[self.kind]


def all_rows() -> list[Row]:
    rows = [Row("memoryless", "memoryless")]
    rows += [Row(f"tempofit_C{c}", "tempofit", capacity=c) for c in (4, 8, 16, 32)]
    rows += [Row(f"framestack_k{k}", "framestack", k=k) for k in (4, 8)]
    for b in (8, 32, 64):
        rows += [Row(f"memoryless_B{b}", "memoryless", batch=b), Row(f"tempofit_C8_B{b}", "tempofit", batch=b, capacity=8)]
    for b in (1, 8):
        sfx = "" if b == 1 else f"_B{b}"
        rows += [Row(f"memoryless_drop{sfx}", "memoryless", batch=b, drop=True),
                 Row(f"tempofit_C8_drop{sfx}", "tempofit", batch=b, capacity=8, drop=True)]
    rows += [Row("memoryless_unroll", "memoryless", unroll=True),
             Row("memoryless_drop_unroll", "memoryless", drop=True, unroll=True),
             Row("tempofit_C8_drop_unroll", "tempofit", capacity=8, drop=True, unroll=True)]
    rows += [Row(f"tempofit_C{c}_online", "tempofit", capacity=c, online=True) for c in (8, 32)]
    rows += [Row(f"tempofit_C8_B{b}_online", "tempofit", batch=b, capacity=8, online=True) for b in (8, 32, 64)]
    return rows


ROW_SETS = {
    "all": [r.name for r in all_rows()],
    "b1": ["memoryless", "tempofit_C4", "tempofit_C8", "tempofit_C16", "tempofit_C32", "framestack_k4", "framestack_k8"],
    "batched": [f"{k}_B{b}" for b in (8, 32, 64) for k in ("memoryless", "tempofit_C8")],
    "drop": ["memoryless", "memoryless_drop", "tempofit_C8", "tempofit_C8_drop"],
    "levers": ["memoryless", "memoryless_drop", "memoryless_unroll", "memoryless_drop_unroll",
               "tempofit_C8_drop", "tempofit_C8_drop_unroll"],
    "online": ["memoryless", "tempofit_C8", "tempofit_C8_online", "tempofit_C32", "tempofit_C32_online",
               "memoryless_B8", "tempofit_C8_B8", "tempofit_C8_B8_online", "memoryless_B32", "tempofit_C8_B32",
               "tempofit_C8_B32_online"],
}


@dataclasses.dataclass
class Args:
    config: str = "pi05_libero"
    """Registered model config (full size: pi05_libero)."""
    rows: str = "all"
    """Comma-separated row names, or a set: all | b1 | batched | drop | levers | online (rows with
    "_drop": the always-masked cameras left out of the prefix; "_unroll": the flow steps inlined;
    "_online": TempoFit's retrieval as an online softmax over the slots)."""
    calls: int = 50
    """Timed calls per row (after warm-up)."""
    warmup: int = 5
    """Warm-up calls (at least C+1 for TempoFit rows, so the memory is full while timing)."""
    valid_prompt_tokens: int = 60
    """Valid prompt tokens out of max_token_len (the rest is padding)."""
    masked_cameras: tuple[str, ...] = ("right_wrist_0_rgb",)
    """Cameras masked out in every example (LIBERO has no right wrist camera)."""
    compute_dtype: str = "bfloat16"
    params_dtype: str = "bfloat16"
    split: bool = True
    """Also measure the split of the time and the card's ceilings (own process)."""
    matmul_n: int = 8192
    """Size of the bf16 matmul ceiling (use e.g. 1024 on a CPU)."""
    copy_mib: int = 1024
    """Size of the device-to-device copy ceiling."""
    out_dir: Path = Path("runs/bench_latency")
    deterministic: bool = False
    """Run every child with XLA's deterministic ops and no autotuning (``tempofit_jax/determinism.py``,
    the default of ``scripts/evaluate.py``); off by default, as the anchors of ``ANCHORS.md`` were
    timed autotuned. Run the benchmark once each way to see what determinism costs a policy step."""
    child: str = ""
    """Internal: run one row (or "split") in this process and print its JSON."""


# ----------------------------------------------------------------------------------------------
# child process: one row
# ----------------------------------------------------------------------------------------------

def _setup(args: Args):
    import jax
    import jax.numpy as jnp

    from tempofit_jax.config import get_model_config
    from tempofit_jax.models import pi0

    cfg = get_model_config(args.config, dtype=args.compute_dtype)
    pdtype = jnp.bfloat16 if args.params_dtype == "bfloat16" else jnp.float32

    @jax.jit
    def init(rng):
        return pi0.cast_params(pi0.init_params(cfg, rng), pdtype)

    params = jax.block_until_ready(init(jax.random.key(0)))
    return cfg, params


def _observation(cfg, batch: int, args: Args, seed: int = 1):
    import jax
    import jax.numpy as jnp

    from tempofit_jax.models import pi0

    rng = jax.random.key(seed)
    size = cfg.siglip.image_size
    images, masks = {}, {}
    for cam in cfg.camera_names:
        rng, sub = jax.random.split(rng)
        images[cam] = jax.random.uniform(sub, (batch, size, size, 3), jnp.float32, -1.0, 1.0)
        masks[cam] = jnp.full((batch,), cam not in args.masked_cameras)
    t = cfg.max_token_len
    n_valid = min(args.valid_prompt_tokens, t)
    rng, sub = jax.random.split(rng)
    tokens = jax.random.randint(sub, (batch, t), 3, cfg.vocab_size, jnp.int32).at[:, 0].set(2)
    tmask = jnp.arange(t)[None, :] < n_valid
    tokens = jnp.where(tmask, tokens, 0)
    state = jax.random.uniform(rng, (batch, cfg.action_dim), jnp.float32, -1.0, 1.0)
    return pi0.Observation(images=images, image_masks=masks, state=state, tokenized_prompt=tokens,
                           tokenized_prompt_mask=jnp.broadcast_to(tmask, (batch, t)))


def _peak_bytes() -> int | None:
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def run_row(args: Args, row: Row) -> dict:
    import jax

    from tempofit_jax.config import TempoFitConfig
    from tempofit_jax.policy import make_policy

    cfg, params = _setup(args)
    # α_S pinned to the full prefix length: a dropped camera must not change the FGTB scale
    tf_kw = {"alpha_s": float(cfg.prefix_len)} if row.drop else {}
    if row.drop:
        cfg = cfg.without_cameras(args.masked_cameras)
    obs = _observation(cfg, row.batch, args)
    if row.kind == "tempofit":
        tf = TempoFitConfig(capacity=row.capacity, retrieval_impl="online" if row.online else "dense", **tf_kw)
    else:
        tf = TempoFitConfig(enabled=False)
    policy = make_policy(cfg, tf, num_steps=cfg.num_flow_steps, frame_stack=row.k if row.kind == "framestack" else 1,
                         sampler_unroll=True if row.unroll else 1)
    state = policy.init_state(row.batch, jax.random.key(2))

    t0 = time.perf_counter()
    actions, state = policy.step(params, state, obs)
    jax.block_until_ready((actions, state))
    first_call_s = time.perf_counter() - t0
    warm = max(args.warmup, row.history + 1)
    for _ in range(warm):
        actions, state = policy.step(params, state, obs)
    jax.block_until_ready((actions, state))
    times = []
    for _ in range(args.calls):
        t0 = time.perf_counter()
        actions, state = policy.step(params, state, obs)
        jax.block_until_ready((actions, state))
        times.append(time.perf_counter() - t0)
    ms = [1e3 * t for t in times]
    med = statistics.median(ms)
    return {
        "row": row.name, "kind": row.kind, "batch": row.batch, "history": row.history, "drop": row.drop, "unroll": row.unroll,
        "online": row.online,
        "prefix_len": cfg.prefix_len,
        "median_ms": med, "min_ms": min(ms), "max_ms": max(ms),
        "steps_per_s": row.batch * 1e3 / med,
        "first_call_s": first_call_s, "compile_s_est": first_call_s - med / 1e3,
        "peak_bytes": _peak_bytes(), "calls": args.calls, "warmup": warm,
        "trace_count": policy.trace_count,
        "finite": bool(jax.numpy.isfinite(actions).all()),
        "xla_flags": os.environ.get("XLA_FLAGS"),  # what this process's backend read
    }


def _time_fn(fn, *a, calls: int = 20) -> float:
    import jax

    jax.block_until_ready(fn(*a))
    jax.block_until_ready(fn(*a))
    ts = []
    for _ in range(calls):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*a))
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def run_split(args: Args) -> dict:
    """Time of the parts of one step at B=1, and the card's ceilings."""
    import jax
    import jax.numpy as jnp

    from tempofit_jax.config import TempoFitConfig
    from tempofit_jax.memory import state as mstate
    from tempofit_jax.memory.hook import TempoFitHook
    from tempofit_jax.models import pi0, siglip

    out: dict = {}
    # ceilings
    n = args.matmul_n
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.bfloat16)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.bfloat16)
    mm = jax.jit(lambda x, y: x @ y)
    ms = _time_fn(mm, a, b)
    out[f"matmul_bf16_{n}_tflops"] = 2 * n**3 / (ms * 1e-3) / 1e12
    del a, b
    big = jnp.ones((args.copy_mib << 18,), jnp.float32) * 1.5
    cp = jax.jit(lambda x: x + 1.0)
    ms = _time_fn(cp, big)
    out["copy_GBps_read_plus_write"] = 2 * big.nbytes / (ms * 1e-3) / 1e9
    del big

    cfg, params = _setup(args)
    obs = _observation(cfg, 1, args)
    dtype = jnp.bfloat16 if cfg.dtype == "bfloat16" else jnp.float32

    vision = jax.jit(lambda p, o: [siglip.encode(p["PaliGemma"]["img"], cfg.siglip, o.images[c], dtype=dtype)
                                   for c in cfg.camera_names])
    out["vision_ms"] = _time_fn(vision, params, obs)
    prefix = jax.jit(lambda p, o: pi0.prefix_pass(p, cfg, o)[0])
    out["prefix_pass_ms"] = _time_fn(prefix, params, obs)
    cache = prefix(params, obs)
    x_t = jax.random.normal(jax.random.key(3), (1, cfg.action_horizon, cfg.action_dim), jnp.float32)
    vel = jax.jit(lambda p, c, x, t: pi0.velocity(p, cfg, c, x, t))
    out["denoise_step_ms"] = _time_fn(vel, params, cache, x_t, jnp.full((1,), 0.5, jnp.float32))
    noise = x_t
    sample = jax.jit(lambda p, c, nz: pi0.sample_from_cache(p, cfg, c, nz, num_steps=cfg.num_flow_steps))
    out["sample_from_cache_ms"] = _time_fn(sample, params, cache, noise)

    # memory retrieval + injection alone, on a full memory, at every memory layer (B=1)
    g = cfg.paligemma
    for c in (8, 32):
        tf = TempoFitConfig(capacity=c)
        layers = tf.resolved_layers(cfg.depth)
        mem = mstate.init(len(layers), 1, c, cfg.prefix_len, g.num_kv_heads, g.head_dim, dtype)
        shape = (len(layers), 1, cfg.prefix_len, g.num_kv_heads, g.head_dim)
        kk = jax.random.normal(jax.random.key(4), shape, dtype)
        mask = jnp.ones((1, cfg.prefix_len), jnp.bool_)
        for _ in range(c):
            mem = mstate.write(mem, kk, kk, mask)
        q = jax.random.normal(jax.random.key(5), (1, cfg.prefix_len, g.num_heads, g.head_dim), dtype)
        pos = jnp.arange(cfg.prefix_len, dtype=jnp.int32)[None]

        def mem_ops(mem, q, kk, mask, pos, tf=tf, layers=layers):
            hook = TempoFitHook.create(tf, mem, cfg.depth)
            return [hook(l, q, kk[i], kk[i], mask, pos).k for i, l in enumerate(layers)]

        out[f"memory_ops_C{c}_ms"] = _time_fn(jax.jit(mem_ops), mem, q, kk, mask, pos)
    out["memory_layers"] = list(TempoFitConfig().resolved_layers(cfg.depth))
    return out


# ----------------------------------------------------------------------------------------------
# parent
# ----------------------------------------------------------------------------------------------

def _child(args: Args, what: str) -> dict:
    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false", PYTHONUNBUFFERED="1")
    if args.deterministic:  # the child reads XLA_FLAGS when its backend starts
        from tempofit_jax.determinism import merge_xla_flags

        env["XLA_FLAGS"] = merge_xla_flags(os.environ.get("XLA_FLAGS"), field="bench_latency --deterministic")
    cmd = [sys.executable, __file__, "--child", what, "--config", args.config, "--calls", str(args.calls),
           "--warmup", str(args.warmup), "--valid-prompt-tokens", str(args.valid_prompt_tokens),
           "--compute-dtype", args.compute_dtype, "--params-dtype", args.params_dtype,
           "--matmul-n", str(args.matmul_n), "--copy-mib", str(args.copy_mib),
           "--masked-cameras", *args.masked_cameras]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    lines = [l for l in proc.stdout.splitlines() if l.startswith("{")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or "")[-3000:]
        print(f"[bench_latency] {what} failed (rc={proc.returncode}):\n{tail}", file=sys.stderr)
        return {"row": what, "error": tail[-800:], "process_wall_s": wall}
    res = json.loads(lines[-1])
    res["process_wall_s"] = wall
    return res


def _environment() -> dict:
    import jax
    import jaxlib

    info = {"jax": jax.__version__, "jaxlib": jaxlib.__version__, "backend": jax.default_backend(),
            "device": str(jax.devices()[0].device_kind)}
    try:
        info["nvidia_smi"] = subprocess.run(
            ["nvidia-smi", "--query-gpu=name,memory.total,driver_version", "--format=csv,noheader"],
            capture_output=True, text=True, timeout=20).stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        info["nvidia_smi"] = None
    try:
        info["commit"] = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                        cwd=Path(__file__).resolve().parents[1]).stdout.strip() or None
    except OSError:
        info["commit"] = None
    return info


def _table(results: list[dict], base: dict | None) -> str:
    hdr = ("| row | B | history | median ms | min ms | max ms | ×memoryless | steps/s | peak MiB | ×peak | first call s |\n"
           "|---|---|---|---|---|---|---|---|---|---|---|")
    lines = [hdr]
    bases = {r["batch"]: r for r in results
             if r.get("kind") == "memoryless" and not r.get("drop") and not r.get("unroll") and "error" not in r}
    for r in results:
        if "error" in r:
            lines.append(f"| {r['row']} | failed: {r['error'].splitlines()[-1][:80] if r['error'] else ''} |")
            continue
        b = bases.get(r["batch"])
        ratio = r["median_ms"] / b["median_ms"] if b else float("nan")
        pk = r["peak_bytes"] / 2**20 if r.get("peak_bytes") else float("nan")
        pratio = (r["peak_bytes"] / b["peak_bytes"]) if b and b.get("peak_bytes") and r.get("peak_bytes") else float("nan")
        lines.append(f"| {r['row']} | {r['batch']} | {r['history']} | {r['median_ms']:.2f} | {r['min_ms']:.2f} | "
                     f"{r['max_ms']:.2f} | {ratio:.3f} | {r['steps_per_s']:.1f} | {pk:,.0f} | {pratio:.3f} | "
                     f"{r['first_call_s']:.1f} |")
    return "\n".join(lines)


def _write_text(path: Path, text: str) -> None:
    from tempofit_jax.convert.atomic import atomic_path

    with atomic_path(path, force=True) as tmp:
        tmp.write_text(text)


def _write_json(path: Path, obj) -> None:
    _write_text(path, json.dumps(obj, indent=2))


def main(args: Args) -> None:
    if args.child:
        if args.child == "split":
            print(json.dumps(run_split(args)))
        else:
            row = {r.name: r for r in all_rows()}[args.child]
            print(json.dumps(run_row(args, row)))
        return
    names = ROW_SETS.get(args.rows, [n.strip() for n in args.rows.split(",") if n.strip()])
    known = {r.name: r for r in all_rows()}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SystemExit(f"--rows: unknown rows {unknown}; known: {sorted(known)} or sets {sorted(ROW_SETS)}")
    env = _environment()
    args.out_dir.mkdir(parents=True, exist_ok=True)
    results = []

    def report(split=None):
        return {"config": args.config, "compute_dtype": args.compute_dtype, "params_dtype": args.params_dtype,
                "environment": env, "deterministic": args.deterministic, "rows": results, "split": split,
                "args": {k: str(v) for k, v in vars(args).items()}}

    for n in names:
        res = _child(args, n)
        results.append(res)
        msg = res.get("error", "").splitlines()[-1:] if "error" in res else f"{res['median_ms']:.2f} ms"
        print(f"[bench_latency] {n}: {msg}", flush=True)
        _write_json(args.out_dir / "bench_latency.json", report())  # partial results survive a time-out
    split = _child(args, "split") if args.split else None
    _write_json(args.out_dir / "bench_latency.json", report(split))
    table = _table(results, None)
    det = ", deterministic" if args.deterministic else ""
    md = [f"# policy_step latency: {args.config} ({env['device']}, jax {env['jax']}{det})", "", table, ""]
    if split:
        md += ["## split (B=1) and ceilings", "", "| quantity | value |", "|---|---|"]
        md += [f"| {k} | {v:.3f} |" if isinstance(v, float) else f"| {k} | {v} |" for k, v in split.items()]
    _write_text(args.out_dir / "bench_latency.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main(tyro.cli(Args))
