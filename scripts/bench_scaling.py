#!/usr/bin/env python
"""Scaling benchmark: evaluation episodes per second on 1, 2, 4, 8 devices (as many as present).

Weak scaling: every device runs ``--episodes-per-device`` episodes, so n devices run n times
the batch; efficiency(n) = (episodes/s on n) / (n x episodes/s on 1).

  * default (small policy): full closed-loop rollouts of the eval harness (a random-weight
    ``pi05_small`` π0.5 with TempoFit C=8, or ``--policy`` bundle, on ``--task``), sharded over
    the episode axis with ``tempofit_jax.sharding.make_sharded_rollout``.
  * ``--full-size``: π0.5 (``pi05_libero``, bf16 random weights) with TempoFit C=8;
    ``policy_step`` over synthetic observations, sharded with ``shard_policy`` (params
    replicated, or ``--fsdp F`` to split them); episodes/s = B / (calls per episode x step time)
    with ``--calls-per-episode`` policy calls per episode (LIBERO: 220 steps / 5 = 44). GPU only.

    python scripts/bench_scaling.py --out-dir "$OUT/scaling"                 # on a multi-GPU host
    python scripts/bench_scaling.py --full-size --out-dir "$OUT/scaling_full"
    # CPU smoke run: 4 forced host "devices" SHARE the machine's cores (no real speed-up)
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python scripts/bench_scaling.py \\
        --config pi05_small_test --episodes-per-device 1 --max-steps 4 --repeats 1
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python scripts/bench_scaling.py --full-size \\
        --full-config pi05_tiny --devices 1 2 --episodes-per-device 1 --calls 2 --repeats 1

Writes ``bench_scaling.json`` and ``bench_scaling.md`` (atomically) to ``--out-dir``, with the
device kind, jax version and host; prints the table. Compile time is excluded (one warm-up run
per device count).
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
    full_size: bool = False  # π0.5 pi05_libero policy_step instead of the small policy's rollouts
    full_config: str = "pi05_libero"  # --full-size model config (a *_tiny one for a CPU smoke run)
    config: str = "pi05_small"  # small-policy model config (train.configs.get_config) when no --policy
    policy: Path | None = None  # a trained policy bundle (scripts/train.py run dir) instead of random weights
    task: str = "stove_toggle"  # suite task of the small-policy rollouts
    devices: tuple[int, ...] = (1, 2, 4, 8)  # device counts (those above jax.device_count() are skipped)
    episodes_per_device: int = 8
    max_steps: int | None = None  # control steps per episode (None: the task's default)
    replan_every: int = 5
    num_flow_steps: int = 10
    capacity: int = 8  # TempoFit C
    fsdp: int = 1  # --full-size: params split over this many devices (must divide each count)
    calls_per_episode: int = 44  # --full-size: policy calls per episode (LIBERO 220 / 5)
    calls: int = 10  # --full-size: timed policy_step calls per repeat
    repeats: int = 3  # timed repeats per device count (median reported)
    seed: int = 0
    out_dir: Path = Path("runs/bench_scaling")


def _write_atomic(path: Path, text: str) -> None:
    from tempofit_jax.convert.atomic import atomic_path

    with atomic_path(path, force=True) as tmp:
        tmp.write_text(text)


def _small_bundle(args: Args):
    import jax
    import numpy as np

    from tempofit_jax.eval.bundle import load_bundle, make_bundle
    from tempofit_jax.models.pi0 import init_params
    from tempofit_jax.train.configs import get_config
    from tempofit_jax.train.normalize import compute_norm_stats
    from tempofit_jax.train.text import SuiteTokenizer

    if args.policy is not None:
        return load_bundle(args.policy)
    cfg = get_config(args.config)
    r = np.random.default_rng(args.seed)
    norm = compute_norm_stats(r.normal(size=(100, 4)) * 0.1, r.uniform(-1, 1, (100, 4)))
    return make_bundle(init_params(cfg, jax.random.key(args.seed)), cfg, norm, SuiteTokenizer.load())


def bench_small(args: Args, counts: list[int]) -> list[dict]:
    """Rollout episodes/s of the eval harness's TempoFit policy per device count."""
    import jax

    from tempofit_jax import sharding as sh
    from tempofit_jax.config import TempoFitConfig
    from tempofit_jax.eval.harness import policy_fns

    bundle = _small_bundle(args)
    env = bundle.make_env(args.task, **({} if args.max_steps is None else {"max_steps": args.max_steps}))
    policy, policy_fn, reset_fn = policy_fns(bundle, TempoFitConfig(capacity=args.capacity), args.num_flow_steps)
    rows = []
    for n in counts:
        mesh = sh.make_mesh(n)
        b = n * args.episodes_per_device
        pstate = policy.init_state(b, jax.random.key(args.seed))
        ss = (sh.param_shardings(bundle.params, mesh), sh.episode_shardings(pstate, mesh, b),
              sh.episode_sharding(mesh, 1))
        run = sh.make_sharded_rollout(env, policy_fn, b, mesh, ss, reset_fn=reset_fn, replan_every=args.replan_every,
                                      max_steps=args.max_steps)  # no donation: the state holds the params
        wipe = jax.numpy.zeros((b,), bool)

        def once(i):
            ps = sh.shard((bundle.params, policy.init_state(b, jax.random.key(args.seed + i)), wipe), ss)
            t = time.perf_counter()
            res = run(ps, jax.random.key(1000 + i))
            jax.block_until_ready(res.success)
            return time.perf_counter() - t, res

        t_compile, _ = once(0)
        times = [once(1 + i)[0] for i in range(args.repeats)]
        med = statistics.median(times)
        rows.append({"devices": n, "episodes": b, "seconds": med, "episodes_per_s": b / med,
                     "first_call_s": t_compile, "times_s": times})
    return rows


def _synthetic_obs(cfg, b: int, seed: int):
    import jax.numpy as jnp
    import numpy as np

    from tempofit_jax.models.pi0 import Observation

    r = np.random.default_rng(seed)
    n = cfg.siglip.image_size
    return Observation(
        images={c: jnp.asarray(r.uniform(-1, 1, (b, n, n, 3)), jnp.float32) for c in cfg.camera_names},
        image_masks={c: jnp.ones((b,), bool) for c in cfg.camera_names},
        state=jnp.asarray(r.uniform(-1, 1, (b, cfg.action_dim)), jnp.float32),
        tokenized_prompt=jnp.asarray(r.integers(3, cfg.vocab_size, (b, cfg.max_token_len)), jnp.int32),
        tokenized_prompt_mask=jnp.asarray(np.arange(cfg.max_token_len)[None] < 48).repeat(b, 0),
    )


def bench_full(args: Args, counts: list[int]) -> list[dict]:
    """pi05_libero + TempoFit C policy_step episodes/s per device count."""
    import jax
    import jax.numpy as jnp

    from tempofit_jax import sharding as sh
    from tempofit_jax.config import TempoFitConfig, get_model_config
    from tempofit_jax.models.pi0 import init_params
    from tempofit_jax.policy import make_policy

    cfg = get_model_config(args.full_config, dtype="bfloat16")
    policy = make_policy(cfg, TempoFitConfig(capacity=args.capacity), num_steps=args.num_flow_steps)
    shapes = jax.eval_shape(lambda k: init_params(cfg, k), jax.random.key(0))
    rows = []
    for n in counts:
        mesh = sh.make_mesh(n, fsdp=args.fsdp)
        b = n * args.episodes_per_device
        sp = sh.shard_policy(policy, shapes, mesh, b)
        params = jax.jit(lambda k: jax.tree.map(lambda x: x.astype(jnp.bfloat16), init_params(cfg, k)),
                         out_shardings=sp.params_shardings)(jax.random.key(args.seed))
        obs = sh.shard(_synthetic_obs(cfg, b, args.seed), sh.observation_shardings(_synthetic_obs(cfg, b, 0), mesh, b))
        state = sp.init_state(jax.random.key(args.seed))
        t = time.perf_counter()
        for _ in range(args.capacity + 1):  # compile, then fill the memory
            a, state = sp.step(params, state, obs)
        jax.block_until_ready(a)
        t_first = time.perf_counter() - t
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            for _ in range(args.calls):
                a, state = sp.step(params, state, obs)
            jax.block_until_ready(a)
            times.append((time.perf_counter() - t) / args.calls)
        step_s = statistics.median(times)
        rows.append({"devices": n, "episodes": b, "step_s": step_s,
                     "episodes_per_s": b / (args.calls_per_episode * step_s), "first_calls_s": t_first,
                     "times_s": times})
        del params, state
    return rows


def main(args: Args) -> dict:
    import jax

    from tempofit_jax.sharding import initialize_distributed

    plan = initialize_distributed()
    avail = jax.device_count()
    counts = [n for n in args.devices if n <= avail]
    if not counts:
        raise ValueError(f"--devices {args.devices}: none <= jax.device_count() = {avail}")
    rows = bench_full(args, counts) if args.full_size else bench_small(args, counts)
    base = rows[0]["episodes_per_s"] / rows[0]["devices"]
    for r in rows:
        r["efficiency"] = r["episodes_per_s"] / (r["devices"] * base)
    dev = jax.devices()[0]
    name = (f"full-size {args.full_config} + TempoFit C={args.capacity} policy_step" if args.full_size
            else f"small-policy rollouts ({args.task}, TempoFit C={args.capacity})")
    meta = {"benchmark": name,
            "device_kind": dev.device_kind, "platform": dev.platform, "device_count": avail,
            "process_count": jax.process_count(), "distributed": plan.source, "jax": jax.__version__,
            "host": platform.node(), "args": {k: str(v) for k, v in dataclasses.asdict(args).items()}}
    if dev.platform == "cpu":
        meta["note"] = ("CPU 'devices' (--xla_force_host_platform_device_count) share the host's cores: "
                        "a smoke run of the sharded code path, not a scaling measurement")
    lines = [f"# {meta['benchmark']}: {dev.device_kind} ({dev.platform}), jax {jax.__version__}", "",
             "| devices | episodes | episodes/s | efficiency |", "|---:|---:|---:|---:|"]
    lines += [f"| {r['devices']} | {r['episodes']} | {r['episodes_per_s']:.3f} | {100 * r['efficiency']:.0f}% |"
              for r in rows]
    if "note" in meta:
        lines += ["", meta["note"]]
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(args.out_dir)
    _write_atomic(out / "bench_scaling.md", text)
    _write_atomic(out / "bench_scaling.json", json.dumps({"meta": meta, "rows": rows}, indent=1))
    return {"meta": meta, "rows": rows}


if __name__ == "__main__":
    main(tyro.cli(Args))
