"""Run policy variants over N seeded episodes per task, the same seeds for every variant.

Seeds: episode batch ``j`` of task ``i`` (index in ``TASK_NAMES``) resets its envs from
``fold_in(fold_in(key(seed), i), j)`` and draws its policy noise from a key derived from the
same one, for every variant, so variants differ only in the policy. Test and validation sets
use different ``seed`` s (``EvalConfig.seed`` vs ``EvalConfig.val_seed``), hence disjoint
episodes.

Compiles: one rollout per (enabled variant, task) (the env and the memory shapes differ); its
batches reuse it. The memoryless variant reuses an enabled residual variant's compiled rollout
with the memory *wiped before every policy call* (``PolicyState`` reset with an all-True mask):
with an empty memory TempoFit's prefix pass is the memoryless one (the hook returns K/V
unchanged, a tested invariant), so this is the memoryless policy without a second compile
(``tests/test_eval_harness.py`` checks it against ``make_policy(MEMORYLESS)``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np

from tempofit_jax import sharding
from tempofit_jax.config import MEMORYLESS, TempoFitConfig
from tempofit_jax.envs.config import EVAL_REPLAN_EVERY, TASK_NAMES
from tempofit_jax.envs.expert import make_guide, parse_holds
from tempofit_jax.envs.rollout import HoldCommit, TemporalEnsemble, check_ensemble, make_rollout
from tempofit_jax.eval.results import Results, TaskResult
from tempofit_jax.eval.variants import FrameStacking, is_memoryless
from tempofit_jax.memory.knobs import can_share, knobs_for, superset_config
from tempofit_jax.policy import check_noise_scale, make_policy

TEST_SEED = 10_000
VAL_SEED = 20_000


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Which episodes an evaluation runs.

    Attributes:
      tasks: suite tasks to evaluate.
      episodes: N seeded episodes per task (and variant).
      batch: episodes simulated in parallel (a divisor is not needed: the last batch is cut).
      seed: base seed of the episodes (test set); disjoint from the demo seeds (train uses 0).
      replan_every: control steps executed per policy call (one "frame" of memory per call);
        default ``envs.config.EVAL_REPLAN_EVERY``, the suite's protocol.
      max_steps: control-step budget per episode (None = the task's default).
      num_flow_steps: Euler steps of the flow sampler.
      noise_scale: the flow sampler's initial-noise scale (1 = openpi's; 0 = deterministic).
      temporal_ensemble: None, or ACT's temporal-ensembling coefficient (``envs.rollout.
        TemporalEnsemble``): execute the weighted mean of the overlapping chunks' predictions
        for each step (needs ``replan_every=1``).
      hold_commit: 0 (off), or the control steps an episode executes from a chunk that starts
        with a hold before it re-plans (``envs.rollout.HoldCommit``; a multiple of
        ``replan_every`` larger than it, at most the action horizon). Not with
        ``temporal_ensemble``.
      hold_tol: the translation norm below which a chunk's first action is a hold.
      devices: None = one device (unsharded); n = split each batch's episodes over the first n
        of ``jax.devices()`` (``tempofit_jax.sharding``; ``batch`` must be a multiple of n).
        The same seeds give the same episodes on any n.
      fsdp: params split over this many of those devices (1 = replicated).
      per_episode_seeds: seed every episode on its own (:func:`packed_episode_keys`: reset key
        and flow-noise stream per episode id) instead of per batch; outcomes then do not depend
        on the batch size or on which episodes share a batch. Packed evaluation needs it (and
        sets it), so that packed and unpacked variants meet the same episodes.
      handover: the scripted expert drives each episode up to the task's memory decision
        (``Task.decision_waypoint``: the first stage done, what comes next no longer in view)
        while the policy is called on every frame as usual (its memory sees them all) and its
        chunks are dropped; from there the policy acts (``envs.rollout.Guide``). Every variant
        meets the decision in the same state with the same past, so success measures what the
        memory does there. Not with ``temporal_ensemble`` or ``hold_commit``.
      guide_holds: the expert's hold mode while it drives (``envs.expert``; the bundle's demos').
    """

    tasks: tuple[str, ...] = TASK_NAMES
    episodes: int = 20
    batch: int = 20
    seed: int = TEST_SEED
    replan_every: int = EVAL_REPLAN_EVERY
    max_steps: int | None = None
    num_flow_steps: int = 10
    noise_scale: float = 1.0
    temporal_ensemble: float | None = None
    hold_commit: int = 0
    hold_tol: float = 0.15
    devices: int | None = None
    fsdp: int = 1
    per_episode_seeds: bool = False
    handover: bool = False
    guide_holds: str = "count"

    def __post_init__(self):
        bad = [t for t in self.tasks if t not in TASK_NAMES]
        if bad or not self.tasks:
            raise ValueError(f"EvalConfig.tasks: unknown {bad} (known {TASK_NAMES})")
        if self.episodes < 1 or self.batch < 1 or self.replan_every < 1:
            raise ValueError(f"EvalConfig: episodes, batch, replan_every must be >= 1, got "
                             f"{self.episodes}, {self.batch}, {self.replan_every}")
        check_noise_scale("EvalConfig.noise_scale", self.noise_scale)
        check_ensemble(self.ensemble(), self.replan_every, f"EvalConfig.temporal_ensemble={self.temporal_ensemble}")
        if isinstance(self.hold_commit, bool) or not isinstance(self.hold_commit, int) or self.hold_commit < 0:
            raise ValueError(f"EvalConfig.hold_commit must be an int >= 0 (0 = off), got {self.hold_commit!r}")
        if self.hold_commit:
            self.commit().check(self.replan_every)
            if self.temporal_ensemble is not None:
                raise ValueError("EvalConfig: hold_commit and temporal_ensemble both decide the executed "
                                 "actions; use one")
        if not isinstance(self.handover, bool):
            raise ValueError(f"EvalConfig.handover must be a bool, got {self.handover!r}")
        parse_holds(self.guide_holds, "EvalConfig.guide_holds")
        if self.handover and (self.hold_commit or self.temporal_ensemble is not None):
            raise ValueError(f"EvalConfig: handover (the expert leads to the memory decision) does not combine "
                             f"with hold_commit={self.hold_commit} or temporal_ensemble={self.temporal_ensemble}")

    def ensemble(self) -> TemporalEnsemble | None:
        return None if self.temporal_ensemble is None else TemporalEnsemble(self.temporal_ensemble)

    def commit(self) -> HoldCommit | None:
        return HoldCommit(self.hold_commit, self.hold_tol) if self.hold_commit else None

    def step_limits(self, envs: dict) -> dict[str, int]:
        """Task -> the control steps an episode of this config may take on ``envs[task]`` (the
        env's limit, or a shorter rollout budget ``max_steps``): what results' ``meta["max_steps"]``
        records."""
        return {t: int(min(envs[t].max_steps, self.max_steps or envs[t].max_steps)) for t in self.tasks}

    def rollout_kwargs(self, env=None) -> dict:
        """The ``make_rollout`` keywords of this config (re-planning, step budget, ensembling,
        hold commitment, and with ``handover`` the expert's lead to ``env``'s memory decision)."""
        if self.handover and env is None:
            raise ValueError("EvalConfig.rollout_kwargs: handover needs the env (its task's expert leads)")
        return dict(replan_every=self.replan_every, max_steps=self.max_steps, ensemble=self.ensemble(),
                    hold_commit=self.commit(), guide=make_guide(env, self.guide_holds) if self.handover else None)


def check_replan_every(replan_every: int, bundle, where: str) -> None:
    """``replan_every`` must lie in [1, the bundle's action horizon] (a chunk holds that many)."""
    horizon = bundle.model.action_horizon
    if not 1 <= replan_every <= horizon:
        raise ValueError(f"{where}.replan_every must be in [1, {horizon}] (the policy's action horizon), "
                         f"got {replan_every}")


def check_hold_commit(hold_commit: int, bundle, where: str) -> None:
    """A hold commitment (``hold_commit`` > 0) spans at most the bundle's action horizon."""
    horizon = bundle.model.action_horizon
    if hold_commit > horizon:
        raise ValueError(f"{where}.hold_commit must be at most {horizon} (the policy's action horizon: a "
                         f"commitment runs one chunk), got {hold_commit}")


def check_count(value, field: str) -> None:
    """Refuse a count (episodes, threads) that is not an int >= 1, naming the field."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{field} must be an int >= 1, got {value!r}")


def policy_fns(bundle, tempofit: TempoFitConfig, num_steps: int, noise_scale: float = 1.0):
    """(policy, policy_fn, reset_fn) for ``envs.rollout``. ``tempofit`` may also be a
    :class:`~tempofit_jax.eval.variants.FrameStacking` (the frame-stacking baseline).

    The rollout's policy state is ``(params, PolicyState, wipe bool [B])``: params stay a
    traced argument (not a jit constant); episodes with ``wipe`` set have their memory cleared
    after every chunk, i.e. they run memoryless.
    """
    if isinstance(tempofit, FrameStacking):
        policy = make_policy(bundle.model, MEMORYLESS, num_steps=num_steps, frame_stack=tempofit.k,
                             noise_scale=noise_scale)
    else:
        policy = make_policy(bundle.model, tempofit, num_steps=num_steps, noise_scale=noise_scale)
    adapter = bundle.adapter

    def policy_fn(ps, obs_batch):
        params, pstate, wipe = ps
        actions, pstate = policy.step_fn(params, pstate, adapter.env_observation(obs_batch),
                                         obs_batch.get("acting"))
        return adapter.actions_to_env(actions), (params, pstate, wipe)

    def reset_fn(ps, done):
        params, pstate, wipe = ps
        return params, policy.reset_fn(pstate, done | wipe), wipe

    return policy, policy_fn, reset_fn


def episode_outcomes(r) -> dict[str, np.ndarray]:
    """The per-episode outcome columns of a ``RolloutResult`` on the host: success, length,
    subgoals, decision, and handover where a guide led (rows = the rollout's episodes)."""
    m = r.final_state.metrics
    cols = {"success": r.success, "length": r.length, "subgoals": m["subgoals"], "decision": m["decision"]}
    if r.handover is not None:
        cols["handover"] = r.handover
    return {k: sharding.to_host(v) for k, v in cols.items()}


def task_result(env, cols: dict) -> TaskResult:
    """The ``TaskResult`` of ``env``'s task from outcome columns (:func:`episode_outcomes`, rows =
    the episodes in seed order)."""
    ints = lambda k: tuple(int(x) for x in cols.get(k, ()))
    return TaskResult(env.config.task, tuple(bool(x) for x in cols["success"]), ints("length"), ints("subgoals"),
                      env.n_subgoals, ints("handover"), ints("decision"))


def episode_keys(seed: int, task: str, n_batches: int):
    """Per batch: (env key, policy key), identical for every variant."""
    base = jax.random.fold_in(jax.random.key(seed), TASK_NAMES.index(task))
    keys = []
    for j in range(n_batches):
        k = jax.random.fold_in(base, j)
        keys.append((k, jax.random.fold_in(k, 1_000_003)))
    return keys


class TaskRunner:
    """Compiled rollouts of one policy config on one env; runs the N seeded episodes.

    ``run(wipe=False)`` evaluates the config itself, ``run(wipe=True)`` its memoryless twin
    (see the module docstring).
    """

    def __init__(self, bundle, env, tempofit: TempoFitConfig, cfg: EvalConfig):
        self.bundle, self.env, self.tempofit, self.cfg = bundle, env, tempofit, cfg
        self.b = min(cfg.batch, cfg.episodes)
        self.n_batches = math.ceil(cfg.episodes / self.b)
        self.policy, self.policy_fn, self.reset_fn = policy_fns(bundle, tempofit, cfg.num_flow_steps, cfg.noise_scale)
        self._runs = {}
        self.mesh = None if cfg.devices is None else sharding.make_mesh(cfg.devices, fsdp=cfg.fsdp)
        if self.mesh is not None:
            sharding.check_divisible("EvalConfig.batch", self.b, self.mesh)
            if cfg.per_episode_seeds:
                raise ValueError("EvalConfig: per_episode_seeds (packed evaluation) is not supported with "
                                 "devices yet; use devices=None or per-batch seeds")

    def _run_fn(self, record: bool):
        if record not in self._runs:
            kw = dict(self.cfg.rollout_kwargs(self.env), reset_fn=self.reset_fn, record=record)
            if self.mesh is None:
                self._runs[record] = make_rollout(self.env, self.policy_fn, self.b, **kw)
            else:
                state = jax.eval_shape(lambda k: self.policy.init_state(self.b, k), jax.random.key(0))
                shardings = (sharding.param_shardings(self.bundle.params, self.mesh),
                             sharding.episode_shardings(state, self.mesh, self.b),
                             sharding.episode_sharding(self.mesh, 1))
                self._runs[record] = sharding.make_sharded_rollout(self.env, self.policy_fn, self.b, self.mesh,
                                                                   shardings, **kw)
        return self._runs[record]

    def compile(self, record: bool = False) -> None:
        """Compile the rollout ahead of time (``jit(...).lower(...).compile()``) so that several
        runners can compile at once (:func:`precompile`); later runs reuse the executable."""
        fn = self._run_fn(record)
        if not hasattr(fn, "lower"):  # already an executable (or not a jit object)
            return
        k_env, k_pol, eps = self._batches(0)[0]
        ps = (self.bundle.params, self.policy.init_state(self.b, k_pol, episode_id=eps), jax.numpy.zeros((self.b,), bool))
        self._runs[record] = fn.lower(ps, k_env).compile()

    def _batches(self, seed: int) -> list:
        """Per batch: (env key(s), policy key, episode ids or None) -- per-batch keys, or with
        ``per_episode_seeds`` the [b] reset keys and ids of its episodes (padding rows repeat
        episode 0)."""
        cfg, b = self.cfg, self.b
        if not cfg.per_episode_seeds:
            return [(k_env, k_pol, None) for k_env, k_pol in episode_keys(seed, self.env.config.task, self.n_batches)]
        all_env, k_pol = packed_episode_keys(seed, self.env.config.task, cfg.episodes)
        out = []
        for j in range(self.n_batches):
            eps = np.arange(j * b, (j + 1) * b)
            eps = np.where(eps < cfg.episodes, eps, 0).astype(np.int32)
            out.append((all_env[eps], k_pol, eps))
        return out

    def _run_batch(self, batch, wipe: bool, record: bool):
        """(RolloutResult, outcome columns) of one batch of :meth:`_batches` (``wipe``: every
        row's memory wiped, i.e. memoryless)."""
        k_env, k_pol, eps = batch
        ps = (self.bundle.params, self.policy.init_state(self.b, k_pol, episode_id=eps),
              jax.numpy.full((self.b,), bool(wipe)))
        r = self._run_fn(record)(ps, k_env)
        return r, episode_outcomes(r)

    @staticmethod
    def _frames_of(host_frames: dict, outcomes: dict, i: int) -> dict:
        """{cam: uint8 [T, H, W, 3]} of batch row ``i`` up to its episode's end."""
        return {c: v[:max(1, int(outcomes["length"][i])), i] for c, v in host_frames.items()}

    def replay(self, episode: int, *, wipe: bool = False, seed: int | None = None):
        """(solved, length, frames) of one episode, running only the batch that holds it: what
        :meth:`run` with ``record_episode=episode`` gives for it (the same batch keys, the same
        compiled rollout), without the other batches (a GIF of one scene out of many)."""
        cfg, b = self.cfg, self.b
        if isinstance(episode, bool) or not isinstance(episode, (int, np.integer)) or not 0 <= episode < cfg.episodes:
            raise ValueError(f"TaskRunner.replay: episode must be an int in [0, {cfg.episodes}), got {episode!r}")
        seed = cfg.seed if seed is None else seed
        r, out = self._run_batch(self._batches(seed)[episode // b], wipe, True)
        i = episode % b
        frames = self._frames_of({c: sharding.to_host(v) for c, v in r.frames.items()}, out, i)
        return bool(out["success"][i]), int(out["length"][i]), frames

    def run(self, *, wipe: bool = False, record_episode: int | None = None, seed: int | None = None,
            record_all: bool = False):
        """Returns (TaskResult, frames): frames (with ``record_episode`` = e) is
        {cam: uint8 [T, H, W, 3]} of episode e up to its end; with ``record_all`` a list of such
        dicts, one per episode (every batch runs the recording rollout, so a caller that wants
        the frames of an episode it picks from the outcomes needs no second run); else None.
        ``seed`` overrides ``cfg.seed`` (the compiled rollout does not depend on it)."""
        cfg, b = self.cfg, self.b
        seed = cfg.seed if seed is None else seed
        if record_episode is not None and record_all:
            raise ValueError("TaskRunner.run: pass record_episode or record_all, not both")
        if record_episode is not None and not 0 <= record_episode < cfg.episodes:
            raise ValueError(f"record_episode must be in [0, {cfg.episodes}), got {record_episode}")
        outs, frames = [], ([] if record_all else None)
        for j, batch in enumerate(self._batches(seed)):
            record = record_all or (record_episode is not None and j == record_episode // b)
            r, out = self._run_batch(batch, wipe, record)
            outs.append(out)
            if record:
                host = {c: sharding.to_host(v) for c, v in r.frames.items()}
                rows = range(b) if record_all else (record_episode % b,)
                got = [self._frames_of(host, out, i) for i in rows]
                if record_all:
                    frames.extend(got)
                else:
                    frames = got[0]
        if record_all:
            frames = frames[: cfg.episodes]
        cols = {k: np.concatenate([o[k] for o in outs])[: cfg.episodes] for k in outs[0]}
        return task_result(self.env, cols), frames


def packed_episode_keys(seed: int, task: str, episodes: int):
    """(env reset keys [episodes], policy key) of a packed evaluation: episode ``e`` of a task is
    reset from ``fold_in(task key, e)`` whatever batch row it lands in, and every row's flow
    noise comes from the one policy key folded with its episode id (``PolicyState.episode_id``),
    so every variant meets the same scenes and the same noise."""
    base = jax.random.fold_in(jax.random.key(seed), TASK_NAMES.index(task))
    env_keys = jax.vmap(lambda e: jax.random.fold_in(base, e))(jax.numpy.arange(episodes))
    return env_keys, jax.random.fold_in(base, 2**31 - 1)


class PackedTaskRunner:
    """One compiled rollout of a **superset** TempoFit policy on one env, running many variants
    at once: the (variant, episode) rows are packed into batches of ``cfg.batch`` and each row
    acts as its variant through ``MemoryKnobs`` (:mod:`tempofit_jax.memory.knobs`). A row's
    outcome depends only on (seed, task, episode, variant), not on the packing (tested)."""

    def __init__(self, bundle, env, superset: TempoFitConfig, cfg: EvalConfig):
        if cfg.devices is not None:
            raise ValueError("PackedTaskRunner: packed evaluation runs on one device (use pack=False with devices)")
        if not cfg.per_episode_seeds:
            raise ValueError("PackedTaskRunner: needs EvalConfig.per_episode_seeds=True")
        self.bundle, self.env, self.superset, self.cfg = bundle, env, superset, cfg
        self.b = cfg.batch
        self.policy, self.policy_fn, self.reset_fn = policy_fns(bundle, superset, cfg.num_flow_steps, cfg.noise_scale)
        self.depth = bundle.model.depth
        self._run = make_rollout(env, self.policy_fn, self.b, reset_fn=self.reset_fn, **cfg.rollout_kwargs(env))

    def _args(self, rows, env_keys, k_pol):
        """Rollout arguments of one batch of (config, episode) rows (padded to ``b``)."""
        pad = rows + [rows[0]] * (self.b - len(rows))
        knobs = knobs_for(self.superset, [c for c, _ in pad], self.depth)
        eps = np.array([e for _, e in pad], np.int32)
        state = self.policy.init_state(self.b, k_pol, knobs=knobs, episode_id=eps)
        return (self.bundle.params, state, jax.numpy.zeros((self.b,), bool)), env_keys[eps]

    def compile(self) -> None:
        if not hasattr(self._run, "lower"):
            return
        keys, k_pol = packed_episode_keys(0, self.env.config.task, 1)
        ps, k = self._args([(MEMORYLESS, 0)], keys, k_pol)
        self._run = self._run.lower(ps, k).compile()

    def rollout(self, rows, *, seed: int | None = None):
        """The raw ``RolloutResult`` of one batch of at most ``b`` (config, episode) rows
        (padding rows repeat the first; their outputs come after ``len(rows)``)."""
        if not 1 <= len(rows) <= self.b:
            raise ValueError(f"PackedTaskRunner.rollout: 1..{self.b} rows, got {len(rows)}")
        seed = self.cfg.seed if seed is None else seed
        env_keys, k_pol = packed_episode_keys(seed, self.env.config.task, max(e for _, e in rows) + 1)
        return self._run(*self._args(list(rows), env_keys, k_pol))

    def run(self, variants: dict, *, seed: int | None = None, episodes: int | None = None, progress=None,
            workers: int = 1, on_prefix: Callable[[dict, int], None] | None = None) -> dict:
        """name -> TaskResult for ``variants`` (TempoFitConfigs the superset can represent;
        memoryless included), ``episodes`` (default ``cfg.episodes``) seeded episodes each. The
        compiled rollout does not depend on the episode count, so any count reuses it.
        ``workers > 1``: up to that many batches run at once in threads (the same executable on
        the same inputs, so the same outcomes; a small batch leaves a multi-core CPU's XLA
        kernels short of work, ``scripts/bench_eval.py``).

        The rows run episode-major (episode 0 of every variant, then episode 1, ...), so after
        each batch the first n episodes are done for every variant: ``on_prefix(prefix, n)``
        gets name -> TaskResult of those n episodes whenever a batch raises n (in order; the
        last call is the whole result). A run cut short thus keeps complete pairs."""
        cfg = self.cfg
        seed = cfg.seed if seed is None else seed
        episodes = cfg.episodes if episodes is None else episodes
        check_count(episodes, "PackedTaskRunner.run: episodes")
        check_count(workers, "PackedTaskRunner.run: workers")
        names = list(variants)
        rows = [(n, e) for e in range(episodes) for n in names]
        env_keys, k_pol = packed_episode_keys(seed, self.env.config.task, episodes)
        chunks = [rows[i:i + self.b] for i in range(0, len(rows), self.b)]

        def one(chunk):
            return episode_outcomes(self._run(*self._args([(variants[n], e) for n, e in chunk], env_keys, k_pol)))

        def collect(n):
            keys = row_out[rows[0]].keys()
            return {v: task_result(self.env, {k: [row_out[(v, e)][k] for e in range(n)] for k in keys})
                    for v in names}

        row_out = {}  # (variant, episode) -> {column: value}
        complete = 0  # episodes done for every variant
        with ThreadPoolExecutor(max_workers=max(1, min(workers, len(chunks)))) as pool:
            done = 0
            for chunk, cols in zip(chunks, pool.map(one, chunks)):  # in order
                for j, row in enumerate(chunk):
                    row_out[row] = {k: v[j] for k, v in cols.items()}
                done += len(chunk)
                if progress is not None:
                    progress(done, len(rows))
                if on_prefix is not None and done // len(names) > complete:
                    complete = done // len(names)
                    on_prefix(collect(complete), complete)
        return collect(episodes)


def split_packable(variants: dict, depth: int, superset: TempoFitConfig | None = None):
    """(superset or None, names that run packed on it, names that need their own rollout).

    Packed: memoryless and every enabled TempoFitConfig that shares the compile of the first
    enabled one (or of ``superset``); frame stacking and other retrieval / injection families
    keep their own rollouts."""
    enabled = [c for c in variants.values() if isinstance(c, TempoFitConfig) and c.enabled]
    ref = superset if superset is not None else (enabled[0] if enabled else None)
    if ref is None:
        return None, [], list(variants)
    packed = [n for n, c in variants.items()
              if isinstance(c, TempoFitConfig) and (not c.enabled or can_share(ref, c))]
    rest = [n for n in variants if n not in packed]
    if not packed:
        return None, [], rest
    sup = superset if superset is not None else superset_config([variants[n] for n in packed], depth)
    return sup, packed, rest


class RunnerCache:
    """Explicit cache of ``TaskRunner`` s (compiled rollouts) keyed by (the bundle's params and
    adapter, env, config, eval config without its seed), so callers that evaluate the same pairs
    again (search on validation seeds then test seeds, the GIF, tests) do not recompile; pass
    the seed to ``TaskRunner.run``. Two bundles that differ only in what a rollout does not read
    (the recorded ``memory.json``) share their rollouts. Pass one around; nothing is cached
    globally. A cached runner holds its bundle, so the ids in the keys stay its own."""

    def __init__(self):
        self._runners: dict = {}

    @staticmethod
    def _bundle_key(bundle) -> tuple:
        return id(bundle.params), id(bundle.adapter), bundle.model

    def get(self, bundle, env, tempofit: TempoFitConfig, cfg: EvalConfig) -> "TaskRunner":
        key = (self._bundle_key(bundle), id(env), tempofit, dataclasses.replace(cfg, seed=0))
        if key not in self._runners:
            self._runners[key] = TaskRunner(bundle, env, tempofit, cfg)
        return self._runners[key]

    def get_packed(self, bundle, env, superset: TempoFitConfig, cfg: EvalConfig) -> PackedTaskRunner:
        # the episode count is an argument of PackedTaskRunner.run, not part of the compile
        key = ("packed", self._bundle_key(bundle), id(env), superset, dataclasses.replace(cfg, seed=0, episodes=1))
        if key not in self._runners:
            self._runners[key] = PackedTaskRunner(bundle, env, superset, cfg)
        return self._runners[key]

    def __len__(self) -> int:
        return len(self._runners)


def _host_for_memoryless(variants: dict[str, TempoFitConfig]) -> TempoFitConfig | None:
    """An enabled residual-injection variant whose compiled rollout can run memoryless too."""
    for c in variants.values():
        if isinstance(c, TempoFitConfig) and c.enabled and c.injection in ("residual_norm", "residual"):
            return c
    return None


def precompile(runners: list[TaskRunner], workers: int, *, record: bool = False) -> None:
    """Compile the rollouts of ``runners`` in ``workers`` threads at once (XLA compiles outside
    the GIL, so on a many-core host N rollouts compile in about the time of the slowest).
    ``record``: compile the recording rollouts (``TaskRunner.run(record_all=True)``) instead;
    packed runners have none and refuse it. Sharded runners are left to compile on first use."""
    todo = [r for r in runners if getattr(r, "mesh", None) is None]
    if record and any(isinstance(r, PackedTaskRunner) for r in todo):
        raise ValueError("precompile: record=True needs TaskRunners (a packed rollout does not record)")
    compile_one = (lambda r: r.compile(record=True)) if record else (lambda r: r.compile())
    if workers <= 1 or len(todo) <= 1:
        for r in todo:
            compile_one(r)
        return
    with ThreadPoolExecutor(max_workers=workers) as pool:
        list(pool.map(compile_one, todo))


def evaluate(bundle, variants: dict[str, TempoFitConfig], cfg: EvalConfig, *, envs: dict | None = None,
             progress: Callable[[str], None] | None = None, share_memoryless: bool = True,
             runners: RunnerCache | None = None, compile_workers: int = 1, pack: bool = False,
             superset: TempoFitConfig | None = None,
             on_task: Callable[[Results], None] | None = None,
             on_batch: Callable[[Results, dict[str, int]], None] | None = None,
             compile_scope: str = "all", run_workers: int = 1,
             per_task: dict[str, dict[str, TempoFitConfig]] | None = None) -> Results:
    """Every variant on every task of ``cfg``. ``envs``: task -> Env (made from the bundle if
    None). ``progress(label)`` is called after each (variant, task). ``share_memoryless``: run
    memoryless variants on an enabled variant's compiled rollout with wiped memory.
    ``runners``: a cache of compiled rollouts to reuse (and fill). ``compile_workers > 1``:
    compile every (variant, task) rollout up front in that many threads (:func:`precompile`);
    ``compile_scope="task"`` compiles them in one wave per task, just before that task runs
    (bounds the compiler's peak host memory to one task's rollouts: all Table IV rows over the
    seven tasks at once need more than 23 GB of host memory, one task's about 5 GB).

    ``pack``: run memoryless and every TempoFit variant that shares one compile (same retrieval,
    injection family, store) as rows of **one** superset rollout per task (``MemoryKnobs``;
    ``superset`` overrides the one derived from the variants, e.g. to share it with a search).
    Packed episodes are seeded per episode (:func:`packed_episode_keys`), so their outcomes
    differ from the unpacked harness's (per-batch seeds) but are the same for every variant,
    batch size and packing (on a CPU: a GPU picks its kernels by the batch shape, so another
    batch size there is another program with other roundings, session 40). The other variants
    run unpacked.

    ``on_task(partial)``: called after each task with the results of the tasks done so far
    (e.g. to write them, so that a run cut short keeps what it measured). ``on_batch(partial,
    episodes_done)``: called after each packed batch that completes more episodes of every
    packed variant, with the tasks done so far plus the running task's first n episodes of
    its packed variants, and ``episodes_done`` = {running task: n}. ``run_workers``: the
    packed batches of a task run up to that many at once in threads (same outcomes;
    :meth:`PackedTaskRunner.run`).

    ``per_task``: {task: {variant: config}}: on that task the variant runs that config instead
    of ``variants[variant]`` (e.g. a search's choice per task: ``evaluate.py
    --search-per-task``); packed, it is a row of the task's superset rollout like any other."""
    check_count(run_workers, "evaluate: run_workers")
    envs = {t: bundle.make_env(t) for t in cfg.tasks} if envs is None else envs
    runners = RunnerCache() if runners is None else runners
    if pack:
        cfg = dataclasses.replace(cfg, per_episode_seeds=True)
    per_task = {} if per_task is None else per_task
    bad = {t: sorted(set(o) - set(variants)) for t, o in per_task.items()
           if t not in cfg.tasks or set(o) - set(variants)}
    if bad:
        raise ValueError(f"evaluate: per_task must map tasks of the run {list(cfg.tasks)} to variants of "
                         f"the run {list(variants)}; got tasks / unknown variants {bad}")
    for t, o in per_task.items():
        for n, c in o.items():
            if not isinstance(c, TempoFitConfig):
                raise ValueError(f"evaluate: per_task[{t!r}][{n!r}] must be a TempoFitConfig, got {type(c).__name__}")
    if compile_scope not in ("all", "task"):
        raise ValueError(f"evaluate: compile_scope must be 'all' or 'task', got {compile_scope!r}")

    def plan(task):
        """The task's variants (with its overrides), superset, packed names, own rollouts and host."""
        vt = {**variants, **per_task.get(task, {})}
        sup, packed_names, rest = (split_packable(vt, bundle.model.depth, superset) if pack
                                   else (None, [], list(vt)))
        static = {n: vt[n] for n in rest}
        host = _host_for_memoryless(static) if share_memoryless else None
        return vt, sup, packed_names, static, host

    def task_runners(task) -> list:
        _, sup, _, static, host = plan(task)
        need = [runners.get_packed(bundle, envs[task], sup, cfg)] if sup is not None else []
        for tf in static.values():
            r = runners.get(bundle, envs[task], host if (is_memoryless(tf) and host is not None) else tf, cfg)
            if r not in need:
                need.append(r)
        return need

    if compile_workers > 1 and compile_scope == "all":
        precompile([r for task in cfg.tasks for r in task_runners(task)], compile_workers)
    out: Results = {name: {} for name in variants}
    for task in cfg.tasks:
        if compile_workers > 1 and compile_scope == "task":
            precompile(task_runners(task), compile_workers)
        vt, sup, packed_names, static, host = plan(task)

        def runner(c):
            return runners.get(bundle, envs[task], c, cfg)

        if sup is not None:
            def prefix_done(prefix, n, task=task):
                part = {name: {**out[name], **({task: prefix[name]} if name in prefix else {})} for name in variants}
                on_batch({name: per for name, per in part.items() if per}, {task: n})

            res = runners.get_packed(bundle, envs[task], sup, cfg).run({n: vt[n] for n in packed_names},
                                                                       seed=cfg.seed, episodes=cfg.episodes,
                                                                       workers=run_workers,
                                                                       on_prefix=None if on_batch is None else prefix_done)
            for name in packed_names:
                out[name][task] = res[name]
                if progress is not None:
                    progress(f"{name}/{task}")
        for name, tf in static.items():
            if is_memoryless(tf) and host is not None:
                out[name][task], _ = runner(host).run(wipe=True, seed=cfg.seed)
            else:
                out[name][task], _ = runner(tf).run(seed=cfg.seed)
            if progress is not None:
                progress(f"{name}/{task}")
        if on_task is not None:
            on_task({name: dict(out[name]) for name in variants})
    return {name: {t: out[name][t] for t in cfg.tasks} for name in variants}


def record_episode(bundle, env, tempofit: TempoFitConfig, cfg: EvalConfig, episode: int, *,
                   runner: TaskRunner | None = None, wipe: bool = False):
    """(frames {cam: uint8 [T,H,W,3]}, TaskResult) of one seeded episode of one variant; pass
    the ``runner`` of an enabled config and ``wipe=True`` to record its memoryless twin."""
    if runner is None:
        runner = TaskRunner(bundle, env, tempofit, cfg)
    res, frames = runner.run(wipe=wipe, record_episode=episode)
    return frames, res
