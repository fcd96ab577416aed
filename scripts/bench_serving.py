"""Serving benchmark: latency and throughput for 1, 4 and 16 concurrent openpi clients.

One in-process server (random weights of --config, TempoFit on, ``max_sessions`` = the largest
client count, every bucket compiled before timing) on loopback; each client is a stock
``openpi_client.WebsocketClientPolicy`` in its own thread sending LIBERO-style observations
back to back. Reported per client count: median / p90 round-trip latency (client side), total
throughput (answers per second), the mean batch size the server formed and its median step
time. A direct ``policy.step`` at batch 1 (no server) is the reference cost of one call.

    python scripts/bench_serving.py                      # CPU smoke: pi0_tiny dims
    python scripts/bench_serving.py --config pi05_libero --calls 50 --out bench_serving.json   # GPU
"""

from __future__ import annotations

import dataclasses
import json
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import tyro

from tempofit_jax.config import TempoFitConfig, get_model_config


@dataclasses.dataclass(frozen=True)
class Args:
    config: str = "pi0_tiny"
    """Registered model config (random weights)."""
    action_dim: int | None = 8
    """Override the config's action dim (LIBERO needs >= 8; None keeps the config's)."""
    max_token_len: int | None = 32
    """Override the config's prompt length (None keeps the config's)."""
    clients: tuple[int, ...] = (1, 4, 16)
    calls: int = 12
    """Timed calls per client (after 2 warm-up calls)."""
    num_steps: int = 10
    window_ms: float = 5.0
    tempofit: TempoFitConfig = TempoFitConfig(capacity=4)
    dtype: str = "float32"
    out: str | None = None
    """Write the results as JSON here (atomically)."""
    seed: int = 0


def _atomic_write(path: str, text: str) -> None:
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".bench_serving.")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _prompt_encoder(cfg, workdir: Path):
    from tempofit_jax.models.tokenizer import train_sentencepiece
    from tempofit_jax.serving.prompts import load_encoder

    prompts = ["put the bowl on the plate", "open the drawer", "stack the blocks", "pick up the cup"]
    path = workdir / "bench_tokenizer.model"
    train_sentencepiece(prompts * 8, min(cfg.vocab_size, 256), path)
    return load_encoder(path, cfg), prompts


def _obs(rng, size, prompt):
    return {
        "observation/image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        "observation/state": rng.uniform(-1, 1, 8).astype(np.float32),
        "prompt": prompt,
    }


def _direct_ms(policy, params, cfg, encode, prompt, n=10) -> float:
    """Median ms of policy.step at batch 1 (the no-server reference)."""
    import jax
    import jax.numpy as jnp

    from tempofit_jax.models import pi0

    size = cfg.siglip.image_size
    tok, mask = encode(prompt, np.zeros(8, np.float32))
    obs = pi0.Observation(
        images={c: jnp.zeros((1, size, size, 3)) for c in cfg.camera_names},
        image_masks={c: jnp.ones((1,), bool) for c in cfg.camera_names},
        state=jnp.zeros((1, cfg.action_dim)),
        tokenized_prompt=jnp.asarray(tok)[None],
        tokenized_prompt_mask=jnp.asarray(mask)[None],
    )
    state = policy.init_state(1, jax.random.key(1))
    times = []
    for i in range(n + 2):
        t0 = time.perf_counter()
        actions, state = policy.step(params, state, obs)
        jax.block_until_ready(actions)
        if i >= 2:
            times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _run_clients(port, n, calls, size, prompts, seed):
    from openpi_client import websocket_client_policy

    lat: list[list[float]] = [[] for _ in range(n)]
    spans: list[tuple[float, float]] = []
    errors: list[BaseException] = []
    barrier = threading.Barrier(n, timeout=120)

    def worker(i):
        try:
            client = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port)
            rng = np.random.default_rng(seed + i)
            for _ in range(2):
                client.infer(_obs(rng, size, prompts[i % len(prompts)]))
            barrier.wait()
            start = time.perf_counter()
            for _ in range(calls):
                o = _obs(rng, size, prompts[i % len(prompts)])
                t0 = time.perf_counter()
                client.infer(o)
                lat[i].append((time.perf_counter() - t0) * 1e3)
            spans.append((start, time.perf_counter()))
            client._ws.close()
        except BaseException as e:  # noqa: BLE001
            errors.append(e)
            barrier.abort()

    threads = [threading.Thread(target=worker, args=(i,), daemon=True) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(600)
    if errors or any(t.is_alive() for t in threads):
        raise RuntimeError(f"benchmark clients failed: {errors[:3]}")
    return lat, max(e for _, e in spans) - min(s for s, _ in spans)  # timed calls only


def main(args: Args) -> dict:
    import jax

    from tempofit_jax.policy import make_policy
    from tempofit_jax.serving.loading import build_server, init_random_params
    from tempofit_jax.serving.server import ServerConfig, ServerThread
    from tempofit_jax.serving.spec import LIBERO

    overrides = {"dtype": args.dtype}
    if args.action_dim is not None:
        overrides["action_dim"] = args.action_dim
    if args.max_token_len is not None:
        overrides["max_token_len"] = args.max_token_len
    cfg = get_model_config(args.config, **overrides)
    size = cfg.siglip.image_size
    with tempfile.TemporaryDirectory() as tmp:
        encode, prompts = _prompt_encoder(cfg, Path(tmp))
    params = jax.device_put(init_random_params(cfg, args.seed))
    direct = _direct_ms(make_policy(cfg, args.tempofit, num_steps=args.num_steps), params, cfg, encode, prompts[0])
    policy = make_policy(cfg, args.tempofit, num_steps=args.num_steps)
    t0 = time.perf_counter()
    server = build_server(policy, params, cfg, LIBERO, encode, max_sessions=max(args.clients),
                          config=ServerConfig(window_ms=args.window_ms))
    compile_s = time.perf_counter() - t0
    rows = []
    with ServerThread(server) as th:
        for n in args.clients:
            before = dict(server.batcher.batch_sizes)
            lat, wall = _run_clients(th.port, n, args.calls, size, prompts, args.seed)
            grown = {k: v - before.get(k, 0) for k, v in server.batcher.batch_sizes.items()}
            calls = sum(grown.values())
            flat = sorted(x for per in lat for x in per)
            rows.append({
                "clients": n,
                "latency_ms_p50": statistics.median(flat),
                "latency_ms_p90": flat[int(0.9 * (len(flat) - 1))],
                "throughput_per_s": len(flat) / wall,
                "mean_batch": sum(k * v for k, v in grown.items()) / max(calls, 1),
                "answers": len(flat),
            })
    assert server.engine.compiled_count() == len(server.engine.buckets), "recompiled during the benchmark"
    result = {
        "device": str(jax.devices()[0]),
        "config": args.config,
        "action_dim": cfg.action_dim,
        "tempofit_capacity": args.tempofit.capacity if args.tempofit.enabled else 0,
        "num_steps": args.num_steps,
        "window_ms": args.window_ms,
        "buckets": list(server.engine.buckets),
        "compile_s": compile_s,
        "direct_step_ms_b1": direct,
        "rows": rows,
    }
    print(f"{result['device']}  {args.config}  TempoFit C={result['tempofit_capacity']}  "
          f"{args.num_steps} flow steps  direct policy.step B=1: {direct:.1f} ms  (compile {compile_s:.0f} s)")
    print("| clients | p50 ms | p90 ms | answers/s | mean batch |")
    print("|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['clients']} | {r['latency_ms_p50']:.1f} | {r['latency_ms_p90']:.1f} | "
              f"{r['throughput_per_s']:.1f} | {r['mean_batch']:.2f} |")
    if args.out:
        _atomic_write(args.out, json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main(tyro.cli(Args))
