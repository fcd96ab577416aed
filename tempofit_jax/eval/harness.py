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

import jax
import numpy as np

from tempofit_jax import sharding
from tempofit_jax.config import MEMORYLESS, TempoFitConfig
from tempofit_jax.envs.config import TASK_NAMES
from tempofit_jax.envs.rollout import make_rollout
from tempofit_jax.eval.results import Results, TaskResult
from tempofit_jax.eval.variants import FrameStacking, is_memoryless
from tempofit_jax.policy import make_policy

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
      replan_every: control steps executed per policy call (one "frame" of memory per call).
      max_steps: control-step budget per episode (None = the task's default).
      num_flow_steps: Euler steps of the flow sampler.
      devices: None = one device (unsharded); n = split each batch's episodes over the first n
        of ``jax.devices()`` (``tempofit_jax.sharding``; ``batch`` must be a multiple of n).
        The same seeds give the same episodes on any n.
      fsdp: params split over this many of those devices (1 = replicated).
    """

    tasks: tuple[str, ...] = TASK_NAMES
    episodes: int = 20
    batch: int = 20
    seed: int = TEST_SEED
    replan_every: int = 5
    max_steps: int | None = None
    num_flow_steps: int = 10
    devices: int | None = None
    fsdp: int = 1

    def __post_init__(self):
        bad = [t for t in self.tasks if t not in TASK_NAMES]
        if bad or not self.tasks:
            raise ValueError(f"EvalConfig.tasks: unknown {bad} (known {TASK_NAMES})")
        if self.episodes < 1 or self.batch < 1 or self.replan_every < 1:
            raise ValueError(f"EvalConfig: episodes, batch, replan_every must be >= 1, got "
                             f"{self.episodes}, {self.batch}, {self.replan_every}")


def policy_fns(bundle, tempofit: TempoFitConfig, num_steps: int):
    """(policy, policy_fn, reset_fn) for ``envs.rollout``. ``tempofit`` may also be a
    :class:`~tempofit_jax.eval.variants.FrameStacking` (the frame-stacking baseline).

    The rollout's policy state is ``(params, PolicyState, wipe bool [B])``: params stay a
    traced argument (not a jit constant); episodes with ``wipe`` set have their memory cleared
    after every chunk, i.e. they run memoryless.
    """
    if isinstance(tempofit, FrameStacking):
        policy = make_policy(bundle.model, MEMORYLESS, num_steps=num_steps, frame_stack=tempofit.k)
    else:
        policy = make_policy(bundle.model, tempofit, num_steps=num_steps)
    adapter = bundle.adapter

    def policy_fn(ps, obs_batch):
        params, pstate, wipe = ps
        actions, pstate = policy.step_fn(params, pstate, adapter.env_observation(obs_batch))
        return adapter.actions_to_env(actions), (params, pstate, wipe)

    def reset_fn(ps, done):
        params, pstate, wipe = ps
        return params, policy.reset_fn(pstate, done | wipe), wipe

    return policy, policy_fn, reset_fn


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
        self.policy, self.policy_fn, self.reset_fn = policy_fns(bundle, tempofit, cfg.num_flow_steps)
        self._runs = {}
        self.mesh = None if cfg.devices is None else sharding.make_mesh(cfg.devices, fsdp=cfg.fsdp)
        if self.mesh is not None:
            sharding.check_divisible("EvalConfig.batch", self.b, self.mesh)

    def _run_fn(self, record: bool):
        if record not in self._runs:
            kw = dict(replan_every=self.cfg.replan_every, reset_fn=self.reset_fn, max_steps=self.cfg.max_steps,
                      record=record)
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
        b = self.b
        ps = (self.bundle.params, self.policy.init_state(b, jax.random.key(0)), jax.numpy.zeros((b,), bool))
        self._runs[record] = fn.lower(ps, jax.random.key(0)).compile()

    def run(self, *, wipe: bool = False, record_episode: int | None = None, seed: int | None = None):
        """Returns (TaskResult, frames): frames (with ``record_episode`` = e) is
        {cam: uint8 [T, H, W, 3]} of episode e up to its end, else None. ``seed`` overrides
        ``cfg.seed`` (the compiled rollout does not depend on it)."""
        cfg, b = self.cfg, self.b
        seed = cfg.seed if seed is None else seed
        if record_episode is not None and not 0 <= record_episode < cfg.episodes:
            raise ValueError(f"record_episode must be in [0, {cfg.episodes}), got {record_episode}")
        succ, length, frames = [], [], None
        wipe_mask = jax.numpy.full((b,), bool(wipe))
        for j, (k_env, k_pol) in enumerate(episode_keys(seed, self.env.config.task, self.n_batches)):
            record = record_episode is not None and j == record_episode // b
            ps = (self.bundle.params, self.policy.init_state(b, k_pol), wipe_mask)
            r = self._run_fn(record)(ps, k_env)
            succ.append(sharding.to_host(r.success))
            length.append(sharding.to_host(r.length))
            if record:
                i = record_episode % b
                n = max(1, int(length[-1][i]))
                frames = {c: sharding.to_host(v)[:n, i] for c, v in r.frames.items()}
        s = np.concatenate(succ)[: cfg.episodes]
        l = np.concatenate(length)[: cfg.episodes]
        return TaskResult(self.env.config.task, tuple(bool(x) for x in s), tuple(int(x) for x in l)), frames


class RunnerCache:
    """Explicit cache of ``TaskRunner`` s (compiled rollouts) keyed by (bundle, env, config,
    eval config without its seed), so callers that evaluate the same pairs again (search on
    validation seeds then test seeds, the GIF, tests) do not recompile; pass the seed to
    ``TaskRunner.run``. Pass one around; nothing is cached globally."""

    def __init__(self):
        self._runners: dict = {}

    def get(self, bundle, env, tempofit: TempoFitConfig, cfg: EvalConfig) -> "TaskRunner":
        key = (id(bundle), id(env), tempofit, dataclasses.replace(cfg, seed=0))
        if key not in self._runners:
            self._runners[key] = TaskRunner(bundle, env, tempofit, cfg)
        return self._runners[key]

    def __len__(self) -> int:
        return len(self._runners)


def _host_for_memoryless(variants: dict[str, TempoFitConfig]) -> TempoFitConfig | None:
    """An enabled residual-injection variant whose compiled rollout can run memoryless too."""
    for c in variants.values():
        if isinstance(c, TempoFitConfig) and c.enabled and c.injection in ("residual_norm", "residual"):
            return c
    return None


def precompile(runners: list[TaskRunner], workers: int) -> None:
    """Compile the rollouts of ``runners`` in ``workers`` threads at once (XLA compiles outside
    the GIL, so on a many-core host N rollouts compile in about the time of the slowest).
    Sharded runners are left to compile on first use."""
    todo = [r for r in runners if r.mesh is None]
    if workers <= 1 or len(todo) <= 1:
        for r in todo:
            r.compile()
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=workers) as pool:
        list(pool.map(lambda r: r.compile(), todo))


def evaluate(bundle, variants: dict[str, TempoFitConfig], cfg: EvalConfig, *, envs: dict | None = None,
             progress: Callable[[str], None] | None = None, share_memoryless: bool = True,
             runners: RunnerCache | None = None, compile_workers: int = 1) -> Results:
    """Every variant on every task of ``cfg``. ``envs``: task -> Env (made from the bundle if
    None). ``progress(label)`` is called after each (variant, task). ``share_memoryless``: run
    memoryless variants on an enabled variant's compiled rollout with wiped memory.
    ``runners``: a cache of compiled rollouts to reuse (and fill). ``compile_workers > 1``:
    compile every (variant, task) rollout up front in that many threads (:func:`precompile`)."""
    envs = {t: bundle.make_env(t) for t in cfg.tasks} if envs is None else envs
    host = _host_for_memoryless(variants) if share_memoryless else None
    runners = RunnerCache() if runners is None else runners
    if compile_workers > 1:
        need = []
        for task in cfg.tasks:
            for tf in variants.values():
                r = runners.get(bundle, envs[task], host if (is_memoryless(tf) and host is not None) else tf, cfg)
                if r not in need:
                    need.append(r)
        precompile(need, compile_workers)
    out: Results = {name: {} for name in variants}
    for task in cfg.tasks:

        def runner(c):
            return runners.get(bundle, envs[task], c, cfg)

        for name, tf in variants.items():
            if is_memoryless(tf) and host is not None:
                out[name][task], _ = runner(host).run(wipe=True, seed=cfg.seed)
            else:
                out[name][task], _ = runner(tf).run(seed=cfg.seed)
            if progress is not None:
                progress(f"{name}/{task}")
    return {name: {t: out[name][t] for t in cfg.tasks} for name in variants}


def record_episode(bundle, env, tempofit: TempoFitConfig, cfg: EvalConfig, episode: int, *,
                   runner: TaskRunner | None = None, wipe: bool = False):
    """(frames {cam: uint8 [T,H,W,3]}, TaskResult) of one seeded episode of one variant; pass
    the ``runner`` of an enabled config and ``wipe=True`` to record its memoryless twin."""
    if runner is None:
        runner = TaskRunner(bundle, env, tempofit, cfg)
    res, frames = runner.run(wipe=wipe, record_episode=episode)
    return frames, res
