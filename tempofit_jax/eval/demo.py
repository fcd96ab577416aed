"""The README's default job: the bundled policy with and without TempoFit on the suite.

``python -m tempofit_jax.eval.demo`` (or ``tempofit_jax.eval.demo.main()``): a few seeded
episodes per task on the CPU, memoryless against TempoFit with the bundle's measured memory
(its ``memory.json``; the paper's default where it has none, or with ``--memory paper``), a
progress bar, the per-task table printed, and in
``--out-dir``: ``table.md``, ``results.json``, ``success.png`` and ``episode.gif`` (one
episode that the memoryless policy fails and TempoFit solves, same seed; if there is none, the
first episode of the first ambiguous task). ``--episodes 50 --batch 50`` on a GPU is the
larger run.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Literal

from tempofit_jax.config import MEMORYLESS, TempoFitConfig
from tempofit_jax.envs.config import EVAL_REPLAN_EVERY, TASK_NAMES
from tempofit_jax.eval.harness import EvalConfig, TEST_SEED, RunnerCache, check_hold_commit, check_replan_every, precompile
from tempofit_jax.eval.bundle_memory import MEMORY_FILE
from tempofit_jax.eval.gif import first_disagreement, write_comparison_gif
from tempofit_jax.eval.report import bar_plot, markdown_table, write_json
from tempofit_jax.eval.variants import describe
from tempofit_jax.train.runinfo import run_environment

BUNDLED_POLICY = Path(__file__).resolve().parents[1] / "assets" / "pi05_small"
CONTROL_TASK = "two_in_bin_open"


@dataclasses.dataclass(frozen=True)
class DemoArgs:
    """Evaluate the bundled policy with and without TempoFit.

    Attributes:
      policy: a policy bundle directory (``scripts/train.py`` output).
      memory: which TempoFit setting the TempoFit column runs: ``bundle`` the one measured for
        the policy (its ``memory.json``, ``eval.bundle_memory``; an error where there is none),
        ``paper`` the paper's default (``TempoFitConfig()``), ``auto`` (default) the bundle's
        where it has one, else the paper's. The run prints and records which.
      out_dir: where the table, JSON, plot and GIF go.
      tasks: suite tasks.
      episodes: seeded episodes per task (the same for both variants).
      batch: episodes simulated in parallel.
      seed: episode seed base.
      replan_every: control steps executed per policy call (``envs.config.EVAL_REPLAN_EVERY``).
      hold_commit: 0 (off) or N: a chunk that starts with a hold runs N steps before the episode
        re-plans (``EvalConfig.hold_commit``, ``envs.rollout.HoldCommit``).
      gif: write the comparison GIF.
      progress: show a progress bar.
      compile_workers: threads compiling the per-task rollouts up front (0 = one per CPU core).
      compile_cache: a directory for JAX's persistent compilation cache (None: off); a repeated
        run loads the compiled rollouts from it instead of compiling them again.
      concurrent_variants: run a task's two variants at once, in two threads (the same compiled
        rollout and inputs, so the same outcomes as one after the other). On a 2-core CPU a batch
        of 4 episodes leaves XLA's kernels short of work for both cores: two runs together took
        0.70x the time of the two in turn (``scripts/bench_eval.py``, ``docs/benchmarks.md``).
    """

    policy: Path = BUNDLED_POLICY
    memory: Literal["auto", "bundle", "paper"] = "auto"
    out_dir: Path = Path("demo_out")
    tasks: tuple[str, ...] = TASK_NAMES
    episodes: int = 4
    batch: int = 4
    seed: int = TEST_SEED
    replan_every: int = EVAL_REPLAN_EVERY
    hold_commit: int = 0
    gif: bool = True
    progress: bool = True
    compile_workers: int = 0
    compile_cache: Path | None = None
    concurrent_variants: bool = True


def demo_memory(bundle, choice: str) -> tuple[TempoFitConfig, str]:
    """(the TempoFit setting of the demo's TempoFit column, where it came from) for
    ``DemoArgs.memory`` = ``choice``."""
    if choice == "paper" or (choice == "auto" and bundle.memory is None):
        return TempoFitConfig(), "paper"
    if choice in ("auto", "bundle"):
        return bundle.require_memory("DemoArgs.memory='bundle'"), "bundle"
    raise ValueError(f"DemoArgs.memory must be 'auto', 'bundle' or 'paper', got {choice!r}")


def measured_note(bundle, source: str) -> str | None:
    """The line the main job prints under its table when its TempoFit column is the bundle's
    measured memory with an ``evidence`` line: what that setting gave at scale, so that a table
    of a few episodes per task is read beside it. None otherwise."""
    if source != "bundle" or not (bundle.memory_evidence or bundle.memory_tasks):
        return None
    text = "This table has few episodes per task."
    if bundle.memory_evidence:
        text += f" The bundle's {MEMORY_FILE} records what its memory measured at scale: {bundle.memory_evidence}"
    for t, e in bundle.memory_tasks.items():
        text += (f" On {t} it runs {describe(e.config or MEMORYLESS, bundle.model.depth)} instead "
                 f"({MEMORY_FILE} tasks.{t}): {e.evidence}")
    return text


def demo_task_memory(bundle, source: str, tasks) -> dict:
    """{task: its TempoFit column's own setting}: the bundle's per-task ``memory.json`` entries
    among ``tasks``, when the column is the bundle's memory (``source``); else {}."""
    return {t: bundle.memory_for(t, "DemoArgs.memory") for t in tasks if t in bundle.memory_tasks} \
        if source == "bundle" else {}


def run_demo(bundle, args: DemoArgs, *, tempofit: TempoFitConfig | None = None, envs=None, echo=print,
             eval_config: EvalConfig | None = None, runners: RunnerCache | None = None):
    """Evaluate memoryless vs TempoFit; write the outputs; return the Results.

    ``tempofit`` overrides ``args.memory`` (:func:`demo_memory`).
    ``eval_config`` overrides the one built from ``args`` (tests use short episodes);
    ``runners`` reuses compiled rollouts. The per-task rollouts are compiled up front in
    ``args.compile_workers`` threads (0 = one per CPU core)."""
    compile_workers = args.compile_workers or (os.cpu_count() or 1)
    from tqdm.auto import tqdm

    if tempofit is None:
        tempofit, source = demo_memory(bundle, args.memory)
    else:
        source = "given"
    if not tempofit.enabled or tempofit.injection == "concat":
        raise ValueError("run_demo: tempofit must be an enabled residual-injection config")
    if eval_config is None:
        check_replan_every(args.replan_every, bundle, "DemoArgs")
        check_hold_commit(args.hold_commit, bundle, "DemoArgs")
    cfg = eval_config or EvalConfig(tasks=tuple(args.tasks), episodes=args.episodes, batch=args.batch,
                                    seed=args.seed, replan_every=args.replan_every, hold_commit=args.hold_commit)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    envs = {} if envs is None else envs
    depth = bundle.model.depth
    own = demo_task_memory(bundle, source, cfg.tasks)
    echo(f"TempoFit column: {describe(tempofit, depth)} "
         + {"bundle": f"(the bundle's measured memory, {bundle.path}/{MEMORY_FILE})",
            "paper": "(the paper's default setting)", "given": "(given by the caller)"}[source]
         + "".join(f"; on {t} {describe(c, depth)} ({MEMORY_FILE} tasks.{t})" for t, c in own.items()))
    results = {"memoryless": {}, "tempofit": {}}
    runners = RunnerCache() if runners is None else runners
    by_task = {}
    for task in cfg.tasks:
        envs[task] = envs.get(task) or bundle.make_env(task)
        c = own.get(task, tempofit)  # a memoryless entry: the column runs the memoryless twin
        by_task[task] = runners.get(bundle, envs[task], c if c.enabled else tempofit, cfg)  # one compile: both
    # With the GIF on, every task runs its recording rollout: the GIF's episode is picked from
    # the outcomes, and its frames come from the evaluation itself (no third compile, no rerun).
    if compile_workers > 1:
        echo(f"compiling {len(by_task)} rollouts in {compile_workers} threads ...")
        precompile(list(by_task.values()), compile_workers, record=args.gif)
    amb = [t for t in cfg.tasks if t != CONTROL_TASK] or list(cfg.tasks)
    pick, fallback = None, None  # (task, episode, {label: frames}) of the GIF
    lab = lambda name, res, e: f"{name} {'OK' if res.success[e] else 'FAIL'}"
    bar = tqdm(total=2 * len(cfg.tasks), desc="evaluate", disable=not args.progress)
    with ThreadPoolExecutor(max_workers=2 if args.concurrent_variants else 1) as pool:
        for task in cfg.tasks:
            r = by_task[task]
            off = not own.get(task, tempofit).enabled  # memoryless on this task: one run serves both columns
            runs = ([] if off else [pool.submit(r.run, seed=cfg.seed, record_all=args.gif)]) + [
                pool.submit(r.run, wipe=True, seed=cfg.seed, record_all=args.gif)]
            results["memoryless"][task], ml = runs[-1].result()
            results["tempofit"][task], tf = (results["memoryless"][task], ml) if off else runs[0].result()
            bar.update(2)
            bar.set_postfix(task=task)
            del runs
            if args.gif and pick is None:
                res_ml, res_tf = results["memoryless"][task], results["tempofit"][task]
                e = first_disagreement(res_ml.success, res_tf.success, res_ml.decision, res_tf.decision)
                if e is not None:
                    pick = (task, e, {lab("memoryless", res_ml, e): ml[e], lab("tempofit", res_tf, e): tf[e]})
                elif task == amb[0]:
                    fallback = (task, 0, {lab("memoryless", res_ml, 0): ml[0], lab("tempofit", res_tf, 0): tf[0]})
            del tf, ml
    bar.close()
    limits = cfg.step_limits(envs)
    table = markdown_table(results, limits=limits)
    echo(table)
    note = measured_note(bundle, source)
    if note is not None:
        echo(note)
    (out / "table.md").write_text(table if note is None else f"{table}\n{note}\n")
    meta = {"policy": str(args.policy), "episodes_per_task": cfg.episodes, "seed": cfg.seed,
            "tempofit": dataclasses.asdict(tempofit), "tempofit_source": source,
            "tempofit_evidence": bundle.memory_evidence if source == "bundle" else None,
            "tempofit_per_task": {t: dataclasses.asdict(c) for t, c in own.items()},
            "memoryless": dataclasses.asdict(MEMORYLESS),
            "control_task": CONTROL_TASK, "eval_config": dataclasses.asdict(cfg), "max_steps": limits,
            "environment": run_environment()}
    write_json(results, out / "results.json", meta=meta)
    bar_plot(results, out / "success.png", title="memoryless vs TempoFit")
    if args.gif:
        task, e, clips = pick or fallback
        write_comparison_gif(clips, out / "episode.gif")
        echo(f"GIF: {out / 'episode.gif'} ({task}, episode {e})")
    return results


def main(argv=None):
    """CLI entry point (tyro)."""
    import tyro

    from tempofit_jax.compile_cache import enable_compile_cache
    from tempofit_jax.eval.bundle import load_bundle

    args = tyro.cli(DemoArgs, args=sys.argv[1:] if argv is None else argv)
    enable_compile_cache(args.compile_cache, field="DemoArgs.compile_cache")
    if not (Path(args.policy) / "params").exists():
        raise SystemExit(f"no trained policy at {args.policy}: train one with scripts/train.py "
                         f"and copy its output there (see docs/RESULTS.md)")
    return run_demo(load_bundle(args.policy), args)


if __name__ == "__main__":
    main()
