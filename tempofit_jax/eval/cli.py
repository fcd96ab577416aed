"""``scripts/evaluate.py``: variants x tasks x seeded episodes, optional search, reports."""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path
from typing import Literal

import numpy as np

from tempofit_jax.config import TempoFitConfig
from tempofit_jax.convert.atomic import DestinationExistsError, check_destination
from tempofit_jax.envs.config import EVAL_REPLAN_EVERY, TASK_NAMES
from tempofit_jax.envs.tasks import TASKS
from tempofit_jax.eval.demo import BUNDLED_POLICY, CONTROL_TASK
from tempofit_jax.eval.gif import first_disagreement, write_comparison_gif
from tempofit_jax.eval.harness import TEST_SEED, VAL_SEED, EvalConfig, RunnerCache, check_hold_commit, check_count, check_replan_every, evaluate
from tempofit_jax.eval.report import bar_plot, markdown_table, write_json
from tempofit_jax.eval.bundle_memory import (MEMORY_FILE, load_memory_record, measured_evidence, save_memory_config,
                                             set_task_memory)
from tempofit_jax.eval.scenes import scene_report
from tempofit_jax.eval.search import (LOADS, SUPERSET_MODES, WRITE_STRIDES, check_gate, check_loads,
                                     check_write_strides, layer_windows, search, search_superset)
from tempofit_jax.eval.variants import BETAS, CAPACITIES, FrameStacking, describe, parse_variant_spec, resolve_rows
from tempofit_jax.eval.results import paired_subgoals
from tempofit_jax.eval.wilson import format_p, intervals_overlap, sign_test
from tempofit_jax.determinism import enable_deterministic
from tempofit_jax.train.runinfo import run_environment
from tempofit_jax.train.runinfo import write_json as write_plain_json


@dataclasses.dataclass(frozen=True)
class EvaluateArgs:
    """Evaluate TempoFit variants of a trained policy on the MJX suite.

    Attributes:
      policy: policy bundle directory.
      out_dir: output directory.
      variants: names from the paper's Table IV rows (see ``eval.variants.paper_variants``) and
        the frame-stacking baselines ``framestack_2`` / ``framestack_4``, or ``all``; ``bundle``
        is the TempoFit setting measured for the policy, from its ``memory.json``
        (``eval.bundle_memory``; an error where the bundle has none; not part of ``all``); on a
        task with its own entry in the file (``tasks``) the row runs that entry.
      custom: extra TempoFit rows beyond the named ones, each ``NAME:field=value,...`` over the
        fields of ``TempoFitConfig`` on top of TempoFit full (``eval.variants.parse_variant_spec``),
        e.g. ``span64:capacity=32,write_every=2`` or ``mid:layers=4-7,beta=0.5``. They pack with
        the other KK / residual rows.
      tasks: suite tasks.
      episodes: seeded episodes per task and variant (the same seeds for every variant).
      batch: episodes simulated in parallel.
      seed: test-episode seed base.
      max_steps: control steps per episode (None = each task's default); the envs are built
        with this limit (envs passed to :func:`run` must allow at least as many).
      max_steps_scale: instead, each task's default limit times this factor (e.g. 2: a budget
        twice the task's, for policies slower than the expert). Not with ``max_steps``.
      num_flow_steps: flow-sampler Euler steps.
      noise_scale: scale of the flow sampler's initial noise (1 = openpi's sampler, the default;
        0 = deterministic actions; in between, a lower sampling temperature).
      temporal_ensemble: ACT's temporal-ensembling coefficient (None: off): the executed action
        is the mean of every overlapping chunk's prediction for the step, the i-th oldest
        weighted exp(-coeff * i). Needs ``--replan-every 1``.
      hold_commit: 0 (off) or N: an episode whose new chunk starts with a hold (first action's
        translation norm < ``hold_tol``) executes N steps of it before re-planning
        (``envs.rollout.HoldCommit``; N a multiple of ``replan_every`` above it, ≤ the horizon).
      hold_tol: see ``hold_commit``.
      handover: the task's scripted expert drives each episode up to its memory decision (the
        first stage done, e.g. the button pressed in ``return_to_pad``; ``Task.decision_waypoint``)
        while the policy is called on every frame (its memory sees them) and its chunks are
        dropped; then the policy acts (``envs.rollout.Guide``). Every variant meets the decision in
        the same state with the same past: success then measures the memory at the decision,
        not whether the policy reached it. Not with ``hold_commit`` or ``temporal_ensemble``.
      replan_every: control steps executed from each action chunk before the policy is called
        again (openpi's ``replan_steps``; 1 ≤ it ≤ the policy's action horizon). One policy call
        is one frame of TempoFit memory, so it also sets the frame gap in control steps.
      search: run the training-free layer / load / β / C search on validation seeds, then report
        its choice on the test seeds as the variant ``searched``.
      search_widths: layer-window widths the search tries.
      search_betas / search_capacities: β and C values the search tries.
      search_write_every: write strides k the search tries with every C (its span stage: C slots
        span C·k policy calls); ``1`` alone is the paper's C sweep.
      search_loads: what the loading may write into, tried with the chosen layers (its load
        stage): ``kv`` (keys and values, the paper), ``v`` (values only), ``k`` (keys only);
        ``kv`` alone skips the stage.
      search_joint_load: try every layer window with every load side in the layer stage (three
        times its rows) instead of choosing the side after the layers: the side can decide which
        window wins (the stove's 9-11 helps with values only).
      search_episodes: validation episodes per task and candidate (None: ``episodes``). Packed,
        a smaller search budget reuses the test rows' compiled rollout.
      search_base: the config the search starts from, as ``field=value,...`` over TempoFit
        full (the ``--custom`` syntax without the name), e.g. ``capacity=32,write_every=4`` to
        search layers and β at a long span, or ``bundle``: the bundle's measured memory
        (``memory.json``'s own setting; its per-task entries are not searched from). None:
        TempoFit full.
      search_score: what the search maximises on the validation episodes: ``subgoals`` (the
        mean fraction of ordered subgoals met; ties to success), ``success`` (pooled success) or
        ``decision`` (the share right at the memory decision; with ``--handover``, see
        ``eval.search``).
      search_superset: with ``pack``, which compiled supersets the search's rows run on: ``one``
        for the whole search and the test rows (all layers, the largest C: one compile per
        task, the choice on a GPU) or ``layers``, one per stage and layer set (no row pays for
        memory it does not use: the choice on a CPU; the test rows get their own superset).
      search_per_task: search each task on its own validation episodes, and run the ``searched``
        row with each task's own choice on the test seeds (``search.json``: ``{"per_task": {task:
        search}}``). A policy is deployed on one task at a time, and the memory that helps one
        task can cost another (session 41: the stove against the buttons). Without it, one config
        is chosen for all tasks together, as the paper does.
      search_gate: None (each stage takes its best candidate) or α in (0, 1): a stage changes the
        config only if its best candidate beats the incumbent paired on the validation episodes
        (more better than worse, sign test p ≤ α / challengers). The choice for small budgets.
      search_confirm: with ``search_gate``, test each stage's best candidate once against the
        incumbent on a fresh confirmation set (p ≤ α, no split over the challengers) instead of
        on the validation episodes it was chosen on (``eval.search``: two rows per stage).
      devices: split each batch's episodes over this many devices (None: one device); ``batch``
        must be a multiple of it. Multi-host: ``jax.distributed`` is initialized from the standard
        env vars (``tempofit_jax.sharding.initialize_distributed``).
      fsdp: split the params over this many of those devices (1: replicated).
      save_memory: a row of this run (or ``searched``) whose config to record as the policy's
        measured memory: ``memory.json`` in ``save_memory_dir`` (default: the policy bundle),
        written atomically after the run with an evidence line composed from its results
        (``eval.bundle_memory.measured_evidence``). Checked before anything runs: the row must
        have TempoFit memory, and an existing file is kept unless ``save_memory_force``.
      save_memory_dir / save_memory_force: see ``save_memory``.
      save_memory_task: record ``save_memory``'s row as this task's entry of the existing
        ``memory.json`` instead (its ``tasks``; ``bundle_memory.set_task_memory``): the row may
        then be ``memoryless`` too (null: memoryless on the task). The run must have the row
        ``bundle``, the setting the entry departs from: the evidence line pairs the row against
        it on this task. An entry there already needs ``save_memory_force``.
      split_by_scene: in a packed run, split every task that hides a discrete fact of its scene
        (``two_in_bin``'s cube count, the drawer, the cup, the pad, the button order:
        ``eval.scenes.SCENE_KEYS``) by that fact, each row paired against memoryless, in the
        table and in ``results.json`` (``meta.scenes``). A memory's effect can sit in one value
        alone: session 45's ``two_in_bin`` loss was all in its four-cube scenes.
      gif: write ``episode.gif``: memoryless above ``gif_variant`` on the first test episode that
        only ``gif_variant`` solved, preferring one where it chose right at the task's memory
        decision and memoryless wrong (per task in order; none written, and said so, when no task
        has one).
      gif_variant: the row the GIF shows against memoryless: ``tempofit`` (the default), a
        ``--custom`` name or ``searched``; both rows must be in the run. It is replayed alone.
        A packed row replayed alone runs another program, so the replay's outcome can differ from
        the row's (each clip's label says how its replay ended).
      progress: progress bar.
      compile_workers: threads compiling the (variant, task) rollouts up front (0 = one per CPU
        core; 1 = compile each on first use).
      compile_per_task: compile in one wave per task (just before it runs) instead of all
        (variant, task) rollouts at once: bounds the compiler's host memory to one task's
        rollouts (``--variants all`` over the seven tasks at once needs more than 23 GB).
      pack: run memoryless and every TempoFit variant of the KK / residual family (Table IV's
        layers, β, C, norm and FGTB rows, and every search candidate) as rows of one compiled
        superset rollout per task (``MemoryKnobs``); episodes are then seeded per episode.
        ``--no-pack``: one compiled rollout per (variant, task), per-batch seeds. Packing is
        single-device: with ``devices`` it is off.
      compile_cache: a directory for JAX's persistent compilation cache (None: off; enabled by
        ``scripts/evaluate.py`` before anything compiles): a repeated sweep loads its compiled
        rollouts instead of compiling them again.
      run_workers: with ``pack``, a task's packed batches run up to this many at once in threads
        (1: in turn). The same outcomes; on a 2-core CPU two batches of 24 at once took 0.70x the
        time of the two in turn (``scripts/bench_eval.py``, session 28). Each concurrent batch
        holds its own rollout buffers.
      deterministic: GPU: XLA's deterministic ops and no kernel autotuning
        (:mod:`tempofit_jax.determinism`), so the same command on the same card and software
        repeats its outcomes (on, by default: without it two processes of one H100 host gave
        the cups' memoryless row other outcomes in 36 of 96 episodes, and with it every row
        repeated in 96 of 96, for 1.05x the wall time; session 40). It must be set before
        anything computes (``scripts/evaluate.py`` does); in a process that has already
        computed, pass ``deterministic=False`` or export the flags first. One CPU machine
        repeats without it. ``results.json`` records it, with the versions and the device,
        under ``meta["environment"]``.
    """

    policy: Path = BUNDLED_POLICY
    out_dir: Path = Path("eval_out")
    variants: tuple[str, ...] = ("memoryless", "tempofit")
    custom: tuple[str, ...] = ()
    save_memory: str | None = None
    save_memory_dir: Path | None = None
    save_memory_force: bool = False
    save_memory_task: str | None = None
    tasks: tuple[str, ...] = TASK_NAMES
    episodes: int = 20
    batch: int = 20
    seed: int = TEST_SEED
    max_steps: int | None = None
    max_steps_scale: float | None = None
    num_flow_steps: int = 10
    noise_scale: float = 1.0
    temporal_ensemble: float | None = None
    hold_commit: int = 0
    hold_tol: float = 0.15
    handover: bool = False
    replan_every: int = EVAL_REPLAN_EVERY
    search: bool = False
    search_widths: tuple[int, ...] = (2, 3, 4)
    search_betas: tuple[float, ...] = BETAS
    search_capacities: tuple[int, ...] = CAPACITIES
    search_write_every: tuple[int, ...] = WRITE_STRIDES
    search_loads: tuple[Literal["kv", "v", "k"], ...] = LOADS
    search_episodes: int | None = None
    search_base: str | None = None
    search_score: Literal["subgoals", "success", "decision"] = "subgoals"
    search_superset: Literal["one", "layers"] = "one"
    search_gate: float | None = None
    search_per_task: bool = False
    search_joint_load: bool = False
    search_confirm: bool = False
    split_by_scene: bool = True
    gif: bool = False
    gif_variant: str = "tempofit"
    devices: int | None = None
    fsdp: int = 1
    progress: bool = True
    compile_workers: int = 1
    compile_per_task: bool = False
    pack: bool = True
    compile_cache: Path | None = None
    run_workers: int = 2
    deterministic: bool = True


def control_summary(results, a: str = "memoryless", b: str = "tempofit", task: str = CONTROL_TASK) -> str | None:
    """One line on the Markovian control task: does memory cost anything there?"""
    if a not in results or b not in results or task not in results[a]:
        return None
    ra, rb = results[a][task], results[b][task]
    verdict = ("no loss in success (intervals overlap)" if rb.rate >= ra.rate or intervals_overlap(ra.ci, rb.ci)
               else "memory HURTS success on the control task (intervals disjoint)")
    line = (f"Markovian control `{task}`: {a} {100 * ra.rate:.1f}% vs {b} {100 * rb.rate:.1f}% "
            f"({ra.n} episodes each): {verdict}")
    if ra.subgoals and rb.subgoals:
        more, fewer = paired_subgoals(ra, rb)
        p = sign_test(more, fewer)
        judged = ("memory costs progress there" if fewer > more and p < 0.05 else
                  "memory helps progress there" if more > fewer and p < 0.05 else "no significant difference")
        line += (f"; subgoals, paired: {b} ahead in {more}, behind in {fewer} episodes "
                 f"(sign test p = {format_p(p)}): {judged}")
    return line + "."


def handover_summary(results) -> str:
    """One line on an ``--handover`` run: where the expert left the episodes to the policy."""
    # the expert's lead is the same for every variant (same scenes, no policy action before it)
    parts = []
    for t, r in next(iter(results.values())).items():
        steps = [h for h in r.handover if h >= 0]
        parts.append(f"`{t}` {r.handed_over} of {r.n} at step {np.mean(steps) if steps else float('nan'):.0f} "
                     f"on average")
    return ("Handover: the expert led each episode to its task's memory decision and the policy acted "
            "from there (the same state and past for every variant): " + "; ".join(parts) + ".")


def step_limits(args: EvaluateArgs) -> dict[str, dict]:
    """task -> the ``EnvConfig`` override of its episode limit ({} = the task's default)."""
    if args.max_steps is not None and args.max_steps_scale is not None:
        raise ValueError(f"EvaluateArgs: give max_steps ({args.max_steps}) or max_steps_scale "
                         f"({args.max_steps_scale}), not both")
    if args.max_steps_scale is not None and not args.max_steps_scale > 0:
        raise ValueError(f"EvaluateArgs.max_steps_scale must be > 0, got {args.max_steps_scale}")
    if args.max_steps is not None:
        return {t: {"max_steps": int(args.max_steps)} for t in args.tasks}
    if args.max_steps_scale is not None:
        return {t: {"max_steps": max(1, round(args.max_steps_scale * TASKS[t]().default_max_steps))}
                for t in args.tasks}
    return {t: {} for t in args.tasks}


def run_per_task(bundle_per_task: dict, chosen_per_task: dict | None) -> dict:
    """``harness.evaluate``'s ``per_task``: the row ``bundle``'s ``memory.json`` entries and the
    per-task search's choices (the row ``searched``), task by task."""
    out = {t: dict(o) for t, o in bundle_per_task.items()}
    for t, c in (chosen_per_task or {}).items():
        out.setdefault(t, {})["searched"] = c
    return out


def run_variants(args: EvaluateArgs, bundle) -> dict:
    """name -> config of the run's rows, in order: ``args.variants`` (Table IV names, ``all``,
    ``bundle`` = the bundle's ``memory.json``), then ``args.custom``. Every name is checked and
    layers outside the decoder are refused, before anything compiles."""
    return resolve_rows(args.variants, args.custom, bundle.model.depth, bundle=bundle,
                        where="EvaluateArgs.variants", custom_where="EvaluateArgs.custom")


def check_save_memory(args: EvaluateArgs, bundle, variants: dict) -> Path | None:
    """Where ``args.save_memory`` will write ``memory.json`` (None: not asked), checked before
    anything runs: the row must be a TempoFit row of this run (``searched`` needs ``search``,
    one config for all tasks), the directory must exist, an existing file needs the force flag."""
    if args.save_memory is None:
        if args.save_memory_task is not None:
            raise ValueError(f"EvaluateArgs.save_memory_task={args.save_memory_task!r} names the task whose entry "
                             f"--save-memory ROW records; give --save-memory too")
        return None
    row = args.save_memory
    if args.save_memory_task is not None:
        return _check_save_task_memory(args, bundle, variants)
    if row == "searched":
        if not args.search or args.search_per_task:
            raise ValueError("EvaluateArgs.save_memory='searched' needs --search with one choice for all tasks "
                             "(not --search-per-task)")
    elif row not in variants:
        raise ValueError(f"EvaluateArgs.save_memory: {row!r} is not a row of this run (rows: {list(variants)})")
    else:
        c = variants[row]
        if not isinstance(c, TempoFitConfig) or not c.enabled:
            raise ValueError(f"EvaluateArgs.save_memory: row {row!r} has no TempoFit memory to record ({c!r})")
        entries = sorted(bundle.memory_overrides(args.tasks)) if row == "bundle" else []
        if entries:
            raise ValueError(f"EvaluateArgs.save_memory: row 'bundle' runs the memory.json entries of "
                             f"{entries} on those tasks, so it is not one setting to record; give a row that is")
    dst = _memory_dir(args, bundle)
    check_destination(dst / MEMORY_FILE, args.save_memory_force)
    return dst


def _memory_dir(args: EvaluateArgs, bundle) -> Path:
    """The directory ``--save-memory`` writes into: ``save_memory_dir``, else the bundle's."""
    dst = args.save_memory_dir if args.save_memory_dir is not None else bundle.path
    if dst is None or not Path(dst).is_dir():
        raise ValueError(f"EvaluateArgs.save_memory_dir: {dst!r} is not a directory (default: the policy bundle)")
    return Path(dst)


def _check_save_task_memory(args: EvaluateArgs, bundle, variants: dict) -> Path:
    row, task = args.save_memory, args.save_memory_task
    where = f"EvaluateArgs.save_memory_task={task!r}"
    if task not in args.tasks:
        raise ValueError(f"{where}: not a task of this run (tasks: {list(args.tasks)})")
    if "bundle" not in variants:
        raise ValueError(f"{where}: a task's entry departs from the bundle's memory, and its evidence pairs the "
                         f"row against it; add the row `bundle` (--variants ... bundle)")
    if row == "bundle":
        raise ValueError(f"{where}: the row `bundle` is the setting the entry departs from; give another row")
    if row == "searched":
        if not args.search:
            raise ValueError(f"{where}: --save-memory searched needs --search")
    elif row not in variants:
        raise ValueError(f"EvaluateArgs.save_memory: {row!r} is not a row of this run (rows: {list(variants)})")
    elif not isinstance(variants[row], TempoFitConfig):
        raise ValueError(f"{where}: row {row!r} is not a TempoFit setting ({variants[row]!r})")
    dst = _memory_dir(args, bundle)
    record = load_memory_record(dst, depth=bundle.model.depth)
    if record is None:
        raise ValueError(f"{where}: {dst / MEMORY_FILE} does not exist; a task's entry goes into the bundle's "
                         f"memory.json (default: the policy bundle's, or --save-memory-dir)")
    if task in record.tasks and not args.save_memory_force:
        raise DestinationExistsError(f"{where}: {dst / MEMORY_FILE} has an entry for {task!r} already; "
                                     f"pass --save-memory-force to replace it")
    return dst


def resolve_search_base(args: EvaluateArgs, bundle) -> TempoFitConfig | None:
    """The config the search starts from: None (TempoFit full), the bundle's ``memory.json``
    for ``bundle``, else ``field=value,...`` over TempoFit full; checked before anything compiles."""
    if args.search_base is None:
        return None
    if args.search_base == "bundle":
        return bundle.require_memory("EvaluateArgs.search_base 'bundle'")
    try:
        _, base = parse_variant_spec(f"search_base:{args.search_base}")
    except ValueError as e:
        raise ValueError(f"EvaluateArgs.search_base (field=value,... or 'bundle'): {e}") from None
    if not base.enabled:
        raise ValueError(f"EvaluateArgs.search_base: {args.search_base!r} turns TempoFit off; the search "
                         f"needs an enabled config to start from")
    base.resolved_layers(bundle.model.depth)
    return base


def run(args: EvaluateArgs, *, bundle=None, envs=None, echo=print, runners: RunnerCache | None = None):
    """Evaluate, search (optional), write the reports; returns (results, search result or None;
    with ``search_per_task`` {task: search result})."""
    from tqdm.auto import tqdm

    from tempofit_jax.eval.bundle import demo_holds, load_bundle

    enable_deterministic(args.deterministic, field="EvaluateArgs.deterministic")
    bundle = bundle or load_bundle(args.policy)
    depth = bundle.model.depth
    variants = run_variants(args, bundle)
    check_replan_every(args.replan_every, bundle, "EvaluateArgs")
    check_hold_commit(args.hold_commit, bundle, "EvaluateArgs")
    check_count(args.run_workers, "EvaluateArgs.run_workers")
    search_base = resolve_search_base(args, bundle)
    check_write_strides(args.search_write_every, "EvaluateArgs.search_write_every")
    check_loads(args.search_loads, "EvaluateArgs.search_loads")
    check_gate(args.search_gate, "EvaluateArgs.search_gate")
    if args.search_confirm and (not args.search or args.search_gate is None):
        raise ValueError(f"EvaluateArgs.search_confirm tests the search's choices at the gate's level on fresh "
                         f"episodes; it needs --search and --search-gate ALPHA (got search={args.search}, "
                         f"search_gate={args.search_gate})")
    if args.search_superset not in SUPERSET_MODES:
        raise ValueError(f"EvaluateArgs.search_superset must be one of {SUPERSET_MODES}, got {args.search_superset!r}")
    if args.search_episodes is not None and (isinstance(args.search_episodes, bool) or args.search_episodes < 1):
        raise ValueError(f"EvaluateArgs.search_episodes must be an int >= 1 (or None), got {args.search_episodes!r}")
    if args.search_per_task and not args.search:
        raise ValueError("EvaluateArgs.search_per_task chooses a config per task in the search; pass --search too")
    if args.gif:  # memoryless against a row with memory, both in this run
        rows = list(variants) + (["searched"] if args.search else [])
        missing = [n for n in dict.fromkeys(("memoryless", args.gif_variant)) if n not in rows]
        if missing:
            raise ValueError(f"EvaluateArgs.gif shows memoryless against gif_variant={args.gif_variant!r}; "
                             f"the row(s) {missing} are not in this run (rows: {rows})")
        row = variants.get(args.gif_variant)  # None: the searched row, which always has memory
        if isinstance(row, FrameStacking):
            raise ValueError(f"EvaluateArgs.gif_variant={args.gif_variant!r} is frame stacking; the GIF replays "
                             f"a TempoFit row against the same row with its memory wiped, so give a TempoFit row")
        if row is not None and not row.enabled:
            raise ValueError(f"EvaluateArgs.gif_variant={args.gif_variant!r} has no memory; give a row with memory "
                             f"(rows: {rows})")
    memory_dst = check_save_memory(args, bundle, variants)
    pack = args.pack and args.devices is None  # packed evaluation is single-device
    cfg = EvalConfig(tasks=tuple(args.tasks), episodes=args.episodes, batch=args.batch, seed=args.seed,
                     max_steps=args.max_steps, num_flow_steps=args.num_flow_steps, replan_every=args.replan_every,
                     noise_scale=args.noise_scale, temporal_ensemble=args.temporal_ensemble,
                     hold_commit=args.hold_commit, hold_tol=args.hold_tol, devices=args.devices, fsdp=args.fsdp,
                     per_episode_seeds=pack, handover=args.handover,
                     guide_holds=demo_holds(bundle.path) if args.handover and bundle.path is not None else "count")
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    limits = step_limits(args)
    if envs is None:
        envs = {t: bundle.make_env(t, **limit) for t, limit in limits.items()}
    elif args.max_steps_scale is not None:  # given envs must already have the scaled limits
        bad = {t: (envs[t].max_steps, lim["max_steps"]) for t, lim in limits.items()
               if envs[t].max_steps != lim["max_steps"]}
        if bad:
            raise ValueError(f"evaluate: max_steps_scale={args.max_steps_scale} asks for other episode "
                             f"limits than the given envs have, task: (env's, asked) {bad}")
    runners = RunnerCache() if runners is None else runners

    sup = None
    if pack and args.search and args.search_superset == "one":  # one superset for the search and the test rows
        caps = tuple(args.search_capacities) + tuple(c.capacity for c in variants.values()
                                                     if isinstance(c, TempoFitConfig) and c.enabled)
        start = search_base or TempoFitConfig()
        sup = search_superset(start, depth, caps + (start.capacity,))
    sr = None
    chosen_per_task = None  # {task: the search's choice there}, with search_per_task
    # the row `bundle` runs each task's memory.json entry where it has one
    bundle_per_task = bundle.memory_overrides(cfg.tasks) if "bundle" in variants else {}
    if args.search:
        sbar = tqdm(desc="search (validation seeds)", disable=not args.progress)
        scfg = cfg if args.search_episodes is None else dataclasses.replace(cfg, episodes=args.search_episodes)

        def search_on(tasks):
            return search(bundle, dataclasses.replace(scfg, tasks=tasks), base=search_base,
                          layer_candidates=layer_windows(depth, args.search_widths),
                          betas=args.search_betas, capacities=args.search_capacities,
                          write_strides=args.search_write_every, loads=args.search_loads,
                          envs={t: envs[t] for t in tasks}, runners=runners,
                          evaluate_fn=functools.partial(evaluate, run_workers=args.run_workers),
                          progress=lambda s: (sbar.update(1), sbar.set_postfix_str(s)), pack=pack, superset=sup,
                          score=args.search_score, superset_mode=args.search_superset, gate=args.search_gate,
                          joint_load=args.search_joint_load, confirm=args.search_confirm)

        if args.search_per_task:
            sr = {t: search_on((t,)) for t in cfg.tasks}
            write_plain_json({"per_task": {t: r.to_json() for t, r in sr.items()}}, out / "search.json")
            chosen_per_task = {t: r.chosen for t, r in sr.items()}
            variants = {**variants, "searched": sr[cfg.tasks[0]].chosen}  # each task runs its own (per_task)
        else:
            sr = search_on(cfg.tasks)
            write_plain_json(sr.to_json(), out / "search.json")
            variants = {**variants, "searched": sr.chosen}
        sbar.close()

    bar = tqdm(total=len(variants) * len(cfg.tasks), desc="evaluate (test seeds)", disable=not args.progress)
    workers = args.compile_workers or (os.cpu_count() or 1)
    # the control steps an episode may take, per task (the env's limit or a shorter rollout budget)
    limits_used = cfg.step_limits(envs)
    environment = run_environment()
    partial_meta = {"policy": str(args.policy), "episodes_per_task": cfg.episodes, "seed": cfg.seed,
                    "partial": True, "packed": pack, "max_steps": limits_used, "environment": environment}

    def write_partial(part, done=None):  # after each task; within a packed task, its first n episodes
        meta = partial_meta if done is None else {**partial_meta, "episodes_done": done}
        write_json(part, out / "results_partial.json", meta=meta)

    results = evaluate(bundle, variants, cfg, envs=envs, runners=runners, compile_workers=workers,
                       progress=lambda s: (bar.update(1), bar.set_postfix_str(s)), pack=pack, superset=sup,
                       on_task=write_partial, on_batch=write_partial,
                       compile_scope="task" if args.compile_per_task else "all", run_workers=args.run_workers,
                       per_task=run_per_task(bundle_per_task, chosen_per_task) or None)
    bar.close()

    lines = [markdown_table(results, limits=limits_used), "", "Variants:", ""]
    def per_task_row(n):  # the searched row of a per-task search runs each task's own choice
        return chosen_per_task is not None and n == "searched"

    def row_line(n, c):
        if per_task_row(n):
            return "per task: " + "; ".join(f"`{t}` {describe(x, depth)}" for t, x in chosen_per_task.items())
        if n == "bundle" and bundle_per_task:
            return describe(c, depth) + "; on " + "; ".join(
                f"`{t}` {describe(o['bundle'], depth)}" for t, o in bundle_per_task.items()) + f" ({MEMORY_FILE} tasks)"
        return describe(c, depth)

    lines += [f"- `{n}`: {row_line(n, c)}" for n, c in variants.items()]
    if cfg.handover:
        lines += ["", handover_summary(results)]
    ctrl = control_summary(results)
    if ctrl:
        lines += ["", ctrl]
    scenes = {}
    if args.split_by_scene and pack:  # the scenes are recomputed from the packed per-episode keys
        scene_text, scenes = scene_report(results, envs, cfg.seed, cfg.episodes, limits_used)
        if scene_text:
            lines += ["", scene_text]

    def search_line(r, where, n_tasks):
        return (f"Search{where} (validation seed base {VAL_SEED}, {r.candidates} configs tried on "
                f"{r.trials[0].n // n_tasks} episodes per task, "
                f"score: {r.score}{'' if r.gate is None else f', gate α = {r.gate:g}'}"
                f"{'' if not r.confirm else ', each change tested on fresh confirmation episodes'}) chose "
                f"{describe(r.chosen, depth)}")

    if isinstance(sr, dict):
        lines += [""] + [search_line(r, f" on `{t}`", 1) + ";" for t, r in sr.items()]
        lines += ["test-seed results are the `searched` column, each task with its own choice."]
    elif sr is not None:
        lines += ["", search_line(sr, "", len(cfg.tasks)) + "; test-seed results are the `searched` column."]
    text = "\n".join(lines) + "\n"
    echo(text)
    (out / "table.md").write_text(text)
    meta = {"policy": str(args.policy), "episodes_per_task": cfg.episodes, "seed": cfg.seed,
            "variants": {n: {"type": type(c).__name__, **dataclasses.asdict(c),
                             **({"per_task": {t: dataclasses.asdict(x) for t, x in chosen_per_task.items()}}
                                if per_task_row(n) else {}),
                             **({"per_task": {t: dataclasses.asdict(o["bundle"]) for t, o in bundle_per_task.items()}}
                                if n == "bundle" and bundle_per_task else {})}
                         for n, c in variants.items()},
            "eval_config": dataclasses.asdict(cfg), "packed": pack, "max_steps": limits_used,
            "environment": environment, **({"scenes": scenes} if scenes else {})}
    write_json(results, out / "results.json", meta=meta)
    bar_plot(results, out / "success.png")
    if memory_dst is not None and args.save_memory_task is not None:
        row, task = args.save_memory, args.save_memory_task
        c = chosen_per_task[task] if per_task_row(row) else variants[row]
        evidence = measured_evidence({n: {task: results[n][task]} for n in (row, "bundle")}, row, seed=cfg.seed,
                                     handover=cfg.handover, max_steps={task: limits_used[task]},
                                     environment=environment, base="bundle")
        path = set_task_memory(memory_dst, task, c if c.enabled else None, evidence, depth=depth,
                               force=args.save_memory_force)
        echo(f"memory: wrote {path} tasks.{task} (row `{row}`: {describe(c, depth)})")
    elif memory_dst is not None:
        row = args.save_memory
        evidence = measured_evidence(results, row, seed=cfg.seed, handover=cfg.handover, max_steps=limits_used,
                                     environment=environment)
        path = save_memory_config(memory_dst, variants[row], evidence, depth=depth, force=args.save_memory_force)
        echo(f"memory: wrote {path} (row `{row}`: {describe(variants[row], depth)})")

    if args.gif:
        g = args.gif_variant
        for task in cfg.tasks:
            ml_r, g_r = results["memoryless"][task], results[g][task]
            e = first_disagreement(ml_r.success, g_r.success, ml_r.decision, g_r.decision)
            if e is None:
                continue
            row = (chosen_per_task[task] if per_task_row(g) else
                   bundle_per_task[task]["bundle"] if g == "bundle" and task in bundle_per_task else variants[g])
            if not row.enabled:  # this task's memory.json entry is memoryless: nothing to show on it
                continue
            r = runners.get(bundle, envs[task], row, cfg)
            ok_ml, _, ml = r.replay(e, wipe=True, seed=cfg.seed)  # only the batch that holds e
            ok_tf, _, tf = r.replay(e, seed=cfg.seed)
            lab = lambda name, ok: f"{name} {'OK' if ok else 'FAIL'}"  # as replayed
            write_comparison_gif({lab("memoryless", ok_ml): ml, lab(g, ok_tf): tf}, out / "episode.gif")
            echo(f"GIF: {out / 'episode.gif'} ({task}, episode {e}, memoryless against `{g}`)")
            break
        else:  # asked for and not written: say so rather than leave the user looking for the file
            echo(f"GIF: none written: no test episode that only `{g}` solved against memoryless "
                 f"({args.episodes} per task of {', '.join(cfg.tasks)}; more episodes may give one)")
    return results, sr
