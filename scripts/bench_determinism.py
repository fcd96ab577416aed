#!/usr/bin/env python
"""Does an evaluation repeat, and what does ``--deterministic`` cost? The same
``scripts/evaluate.py`` command run ``--reps`` times with ``--no-deterministic`` (XLA autotunes
its kernels and may sum with atomics: arm ``autotuned``) and ``--reps`` times with
``--deterministic`` (evaluate.py's default), interleaved, each in its own process (XLA reads its
flags once per process),
then every run's rows compared episode by episode (``tempofit_jax/eval/repeat.py``): within each
arm (does the same command repeat?) and across the arms (does the switch change the outcomes?).

    # on a GPU: the cups' closed loop from the handover (session 38's non-repeat); the evaluate
    # arguments follow a bare ``--`` (or ``"--eval-args=..."``, with the ``=``)
    python scripts/bench_determinism.py --reps 2 -- --tasks cup_shell_game --handover \\
        --max-steps-scale 2 --episodes 96 --batch 96 --seed 170000 --variants memoryless

Prints a table (wall seconds per run, the ratio of the arms' medians, identical episodes per
comparison) and writes ``bench_determinism.json`` and ``.md`` to ``--out-dir``; each run's
``results.json`` stays under ``--out-dir/<arm>_<rep>`` (``--keep-all``: its other outputs too).
Wall time includes the process start and the compile: that is what a user pays per run. A
benchmark, not a test.
"""

from __future__ import annotations

import dataclasses
import itertools
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

import tyro

ROOT = Path(__file__).resolve().parents[1]
ARMS = ("autotuned", "deterministic")  # evaluate.py --no-deterministic / --deterministic


@dataclasses.dataclass(frozen=True)
class Args:
    """eval_args: the evaluate.py arguments both arms share (no --out-dir, no --deterministic);
    reps: runs per arm; variant: the row compared (every row of the runs is, when None);
    out_dir: where the table, the JSON and the runs go; timeout: seconds per run; keep_all: keep
    each run's table, plot and partial results too (default: its ``results.json`` only, so a
    device call returns few files)."""

    eval_args: str = "--tasks stove_toggle --episodes 2 --batch 2 --max-steps 40 --variants memoryless tempofit"
    reps: int = 2
    variant: str | None = None
    out_dir: Path = Path("runs/bench_determinism")
    timeout: int = 1200
    keep_all: bool = False


def main(a: Args) -> dict:
    from tempofit_jax.convert.atomic import atomic_path
    from tempofit_jax.eval.merge import read_results
    from tempofit_jax.eval.repeat import repeat_check
    from tempofit_jax.train.runinfo import write_json

    extra = shlex.split(a.eval_args)
    bad = [x for x in extra if x.split("=")[0] in ("--out-dir", "--out_dir", "--deterministic", "--no-deterministic")]
    if bad:
        raise ValueError(f"bench_determinism: --eval-args must not set {bad} (the benchmark sets them per run)")
    if a.reps < 1:
        raise ValueError(f"bench_determinism: --reps must be >= 1, got {a.reps}")
    a.out_dir.mkdir(parents=True, exist_ok=True)
    runs = []
    for rep, arm in itertools.product(range(a.reps), ARMS):  # interleaved
        out = a.out_dir / f"{arm}_{rep}"
        cmd = [sys.executable, str(ROOT / "scripts" / "evaluate.py"), *extra, "--no-progress", "--out-dir", str(out)]
        cmd += ["--deterministic"] if arm == "deterministic" else ["--no-deterministic"]
        t0 = time.perf_counter()
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=a.timeout)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            raise RuntimeError(f"bench_determinism: {arm} run {rep} failed (exit {p.returncode}):\n{p.stderr[-3000:]}")
        if not a.keep_all:
            for f in out.iterdir():
                if f.is_file() and f.name != "results.json":
                    f.unlink()
        runs.append({"arm": arm, "rep": rep, "wall_s": wall, "results": str(out / "results.json")})
        print(f"{arm} {rep}: {wall:.1f} s", flush=True)
    loaded = {(r["arm"], r["rep"]): read_results(r["results"]) for r in runs}
    env = loaded[("deterministic", 0)][1].get("environment", {})
    variants = [a.variant] if a.variant else list(loaded[(ARMS[0], 0)][0])
    pairs = [(x, y) for x, y in itertools.combinations(sorted(loaded), 2)
             if x[0] == y[0] or x[1] == y[1]]  # within an arm, and across the arms at one rep
    comps = []
    for x, y in pairs:
        for v in variants:
            chk = repeat_check(loaded[x], loaded[y], variant=v)
            for t in chk["tasks"]:
                comps.append({"base": f"{x[0]}_{x[1]}", "other": f"{y[0]}_{y[1]}", "variant": v, "task": t["task"],
                              "n": t["n"], "identical": t["identical"],
                              "decision_changed": None if "decision_cross" not in t else
                              sum(c for k, c in t["decision_cross"].items() if k.split("->")[0] != k.split("->")[1])})
    med = {arm: statistics.median(r["wall_s"] for r in runs if r["arm"] == arm) for arm in ARMS}
    dev = ", ".join(env.get("device_kind", [])) or "?"
    lines = [f"# evaluate.py autotuned and with --deterministic: {dev} ({env.get('backend', '?')}, "
             f"jax {env.get('jax', '?')})", "", f"`evaluate.py {a.eval_args}`", "",
             "| run | wall (s) |", "|---|---|"]
    lines += [f"| {r['arm']} {r['rep']} | {r['wall_s']:.1f} |" for r in runs]
    lines += ["", f"Median wall, deterministic / autotuned: {med['deterministic'] / med['autotuned']:.3f} "
                  f"({med['deterministic']:.1f} s / {med['autotuned']:.1f} s; process start and compile included)", "",
              "| base | other | variant | task | episodes | identical | decision class changed |",
              "|---|---|---|---|---|---|---|"]
    lines += [f"| {c['base']} | {c['other']} | {c['variant']} | {c['task']} | {c['n']} | {c['identical']} | "
              f"{'–' if c['decision_changed'] is None else c['decision_changed']} |" for c in comps]
    text = "\n".join(lines) + "\n"
    print(text)
    out = {"eval_args": a.eval_args, "reps": a.reps, "environment": env, "runs": runs,
           "median_wall_s": med, "ratio_deterministic_over_autotuned": med["deterministic"] / med["autotuned"],
           "comparisons": comps}
    write_json(out, a.out_dir / "bench_determinism.json")
    with atomic_path(a.out_dir / "bench_determinism.md", force=True) as tmp:
        tmp.write_text(text)
    return out


def parse(argv: list[str]) -> Args:
    """``argv`` with the evaluate.py arguments after a bare ``--`` (they start with ``--``, which
    the option parser would read as its own flags), else in ``--eval-args=...``; not both."""
    if "--" in argv:
        i = argv.index("--")
        own, rest = argv[:i], argv[i + 1:]
        if any(x.split("=")[0] in ("--eval-args", "--eval_args") for x in own):
            raise ValueError("bench_determinism: give the evaluate.py arguments after '--' or in --eval-args, not both")
        if not rest:
            raise ValueError("bench_determinism: no evaluate.py arguments after '--'")
        return dataclasses.replace(tyro.cli(Args, args=own), eval_args=shlex.join(rest))
    return tyro.cli(Args, args=argv)


if __name__ == "__main__":
    main(parse(sys.argv[1:]))
