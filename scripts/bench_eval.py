"""Closed-loop evaluation throughput: rollouts one after the other vs several at once in threads.

A rollout of a small policy on a small batch leaves XLA's CPU kernels short of work for every
core, so independent rollouts (a task's variants, or the batches of a packed evaluation) can
run at once in threads (JAX releases the GIL while an executable runs). Per row this compiles
one rollout of the bundled policy on ``--task``, then times ``--reps`` rounds of ``--runs``
rollouts, each round once in turn and once in ``--runs`` threads (interleaved, so that load hits
both alike), and checks that both give the same outcomes (they run the same executable on the
same inputs). Rows:

* ``pair``: the README main job's unit (``TaskRunner``, batch ``--pair-batch``): TempoFit and its
  memoryless twin (the same rollout with the memory wiped) on the same seeds.
* ``packed``: ``PackedTaskRunner`` batches (``--packed-batch`` rows each) of memoryless and
  TempoFit episodes, as ``scripts/evaluate.py`` runs them (``--runs`` batches).

    python scripts/bench_eval.py                                 # this host, JSON + table
    python scripts/bench_eval.py --rows pair --reps 3

Writes ``bench_eval.json`` and ``bench_eval.md`` to ``--out-dir``. A benchmark, not a test
(``tests/test_eval_harness.py`` checks that concurrent and sequential runs agree).
"""

from __future__ import annotations

import dataclasses
import os
import platform
import statistics
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Literal

import tyro


@dataclasses.dataclass(frozen=True)
class Args:
    policy: Path | None = None  # default: the bundled policy
    task: str = "two_in_bin_open"
    rows: tuple[Literal["pair", "packed"], ...] = ("pair", "packed")
    pair_batch: int = 4
    packed_batch: int = 24
    runs: int = 2  # rollouts per round (threads in the concurrent arm)
    reps: int = 2  # timed rounds per arm
    max_steps: int | None = None  # default: the task's step limit
    out_dir: Path = Path("runs/bench_eval")


def _jobs(a: Args, bundle, env, row: str):
    """(list of zero-argument callables, each one rollout returning comparable outcomes)."""
    from tempofit_jax.config import MEMORYLESS, TempoFitConfig
    from tempofit_jax.eval.harness import EvalConfig, PackedTaskRunner, TaskRunner

    tf = TempoFitConfig()
    if row == "pair":
        cfg = EvalConfig(tasks=(a.task,), episodes=a.pair_batch, batch=a.pair_batch, max_steps=a.max_steps)
        r = TaskRunner(bundle, env, tf, cfg)
        r.compile()
        # run i: TempoFit (even i) or its memoryless twin (odd i), on seed base 10000 + i // 2
        return [lambda i=i: r.run(wipe=bool(i % 2), seed=cfg.seed + i // 2)[0] for i in range(a.runs)]
    if row == "packed":
        cfg = EvalConfig(tasks=(a.task,), episodes=a.packed_batch, batch=a.packed_batch, max_steps=a.max_steps,
                         per_episode_seeds=True)
        r = PackedTaskRunner(bundle, env, tf, cfg)
        r.compile()
        variants = {"memoryless": MEMORYLESS, "tempofit": tf}
        # batch i: the packed rows of seed base 10000 + i (memoryless and TempoFit, half each)
        half = max(1, a.packed_batch // 2)
        return [lambda i=i: r.run(variants, seed=cfg.seed + i, episodes=half) for i in range(a.runs)]
    raise ValueError(f"Args.rows: expected 'pair' or 'packed', got {row!r}")


def main(a: Args) -> list[dict]:
    import jax

    from tempofit_jax.convert.atomic import atomic_path
    from tempofit_jax.eval.bundle import load_bundle
    from tempofit_jax.eval.demo import BUNDLED_POLICY
    from tempofit_jax.train.runinfo import write_json

    if a.runs < 2 or a.reps < 1:
        raise SystemExit(f"--runs must be >= 2 and --reps >= 1, got runs={a.runs}, reps={a.reps}")
    bundle = load_bundle(a.policy or BUNDLED_POLICY)
    env = bundle.make_env(a.task)
    out = []
    for row in a.rows:
        t0 = time.perf_counter()
        jobs = _jobs(a, bundle, env, row)
        compile_s = time.perf_counter() - t0
        ref = [j() for j in jobs]  # warm-up round (first-run allocations)
        seq_s, con_s, same = [], [], True
        for _ in range(a.reps):
            t = time.perf_counter()
            got = [j() for j in jobs]
            seq_s.append(time.perf_counter() - t)
            same &= got == ref
            t = time.perf_counter()
            with ThreadPoolExecutor(max_workers=len(jobs)) as pool:
                got = list(pool.map(lambda j: j(), jobs))
            con_s.append(time.perf_counter() - t)
            same &= got == ref
        seq, con = statistics.median(seq_s), statistics.median(con_s)
        rec = {"row": row, "task": a.task, "batch": a.pair_batch if row == "pair" else a.packed_batch,
               "runs": len(jobs), "reps": a.reps, "compile_s": compile_s, "sequential_s": seq_s,
               "concurrent_s": con_s, "sequential_median_s": seq, "concurrent_median_s": con,
               "ratio_concurrent_over_sequential": con / seq, "same_outcomes": bool(same)}
        out.append(rec)
        print(f"{row}: {len(jobs)} rollouts in turn {seq:.1f} s, at once {con:.1f} s "
              f"(x{con / seq:.2f}), same outcomes: {same}", flush=True)
    host = {"backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
            "cpu_count": os.cpu_count(), "platform": platform.platform(), "jax": jax.__version__}
    a.out_dir.mkdir(parents=True, exist_ok=True)
    write_json({"host": host, "args": dataclasses.asdict(a) | {"policy": str(a.policy), "out_dir": str(a.out_dir)},
                "rows": out}, a.out_dir / "bench_eval.json")
    lines = ["| row | batch | rollouts | in turn (s) | at once (s) | at once / in turn | same outcomes |",
             "|---|---|---|---|---|---|---|"]
    for r in out:
        lines.append(f"| {r['row']} | {r['batch']} | {r['runs']} | {r['sequential_median_s']:.1f} | "
                     f"{r['concurrent_median_s']:.1f} | {r['ratio_concurrent_over_sequential']:.2f} | "
                     f"{r['same_outcomes']} |")
    table = "\n".join(lines)
    with atomic_path(a.out_dir / "bench_eval.md", force=True) as tmp:
        tmp.write_text(table + "\n")
    print(table)
    return out


if __name__ == "__main__":
    main(tyro.cli(Args))
