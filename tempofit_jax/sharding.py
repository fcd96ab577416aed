"""Episode-parallel evaluation over many devices with JAX's own runtime (``jax.sharding``).

A :func:`make_mesh` mesh has two axes: ``"data"`` (episodes) and ``"fsdp"`` (parameter
shards, size 1 unless asked for). Episodes (the batch axis B) are split over *both* axes, so
every device simulates ``B / n_devices`` distinct episodes; params are replicated, or, with an
``fsdp`` axis > 1, their largest divisible axis is split over ``"fsdp"`` (XLA gathers them
where they are used). Batched rollouts need no communication at all: episode b's computation
only reads episode b's state (a tested invariant of the policy), so a rollout sharded over N
devices gives the same seeds, successes and lengths as on one device.

Layouts (which axis is the episode axis):
  * ``KVMemory.k / .v`` [M, B, C, S, K, H]: axis 1; its other fields: axis 0.
  * every other batched leaf (observations, env states, frame stacks, masks): axis 0.
  * 0-d leaves (a ``PolicyState``'s single PRNG key, scalars): replicated.

Multi-host: call :func:`initialize_distributed` once at program start (it calls
``jax.distributed.initialize`` when flags or the standard env vars say so; a no-op otherwise),
then build the mesh over ``jax.devices()`` (all hosts' devices); :func:`to_host` gathers a
sharded result on every process.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from tempofit_jax.memory.state import KVMemory

DATA = "data"
FSDP = "fsdp"
EPISODE_AXES = (DATA, FSDP)  # episodes are split over every device of the mesh

# --------------------------------------------------------------------------------- mesh


def make_mesh(devices: int | Sequence[Any] | None = None, *, fsdp: int = 1) -> Mesh:
    """A ``(data, fsdp)`` mesh.

    Args:
      devices: None (all of ``jax.devices()``), an int n (the first n of them) or a list of
        devices.
      fsdp: size of the parameter-sharding axis; must divide the number of devices.
    Returns: ``Mesh`` of shape ``(n // fsdp, fsdp)`` with axis names ``("data", "fsdp")``.
    """
    every = jax.devices()
    if devices is None:
        devs = list(every)
    elif isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        if not 1 <= int(devices) <= len(every):
            raise ValueError(f"make_mesh: devices must be in [1, {len(every)}] (jax.devices() has "
                             f"{len(every)} {every[0].platform} devices), got {devices}")
        devs = list(every[: int(devices)])
    else:
        devs = list(devices)
        if not devs:
            raise ValueError("make_mesh: devices is an empty list")
    if not isinstance(fsdp, (int, np.integer)) or isinstance(fsdp, bool) or fsdp < 1 or len(devs) % fsdp:
        raise ValueError(f"make_mesh: fsdp must be a positive int dividing the device count "
                         f"{len(devs)}, got {fsdp!r}")
    grid = np.asarray(devs, dtype=object).reshape(len(devs) // fsdp, fsdp)
    return Mesh(grid, (DATA, FSDP))


def replicated(mesh: Mesh) -> NamedSharding:
    """The same value on every device of ``mesh``."""
    return NamedSharding(mesh, P())


def episode_sharding(mesh: Mesh, ndim: int, axis: int = 0) -> NamedSharding:
    """An ``ndim``-d array split along ``axis`` over all devices (data x fsdp)."""
    if not 0 <= axis < ndim:
        raise ValueError(f"episode_sharding: axis {axis} out of range for a {ndim}-d array")
    spec = [None] * ndim
    spec[axis] = EPISODE_AXES
    return NamedSharding(mesh, P(*spec))


def check_divisible(name: str, batch_size: int, mesh: Mesh) -> None:
    """Episodes must split evenly over the mesh (nothing is padded or cut silently)."""
    if batch_size % mesh.size:
        raise ValueError(f"{name}: the episode batch ({batch_size}) must be a multiple of the number of "
                         f"devices in the mesh ({mesh.size}, shape {dict(mesh.shape)})")


# ----------------------------------------------------------------------- shardings of trees


def _path_str(path) -> str:
    return jax.tree_util.keystr(path) or "<root>"


def _leaf_episode_sharding(path, x, mesh: Mesh, batch_size: int, axis: int) -> NamedSharding:
    shape = tuple(getattr(x, "shape", ()))
    if len(shape) == 0:
        return replicated(mesh)
    if len(shape) <= axis or shape[axis] != batch_size:
        raise ValueError(f"episode_shardings: leaf {_path_str(path)} has shape {shape}; expected the "
                         f"episode axis {axis} of size B={batch_size} (or a 0-d value, replicated)")
    return episode_sharding(mesh, len(shape), axis)


def episode_shardings(tree, mesh: Mesh, batch_size: int, *, axis: int = 0):
    """Shardings for a batched pytree (``PolicyState``, env states, observation dicts, masks).

    ``KVMemory`` nodes get their own layout (k, v on axis 1; the rest on axis 0); other leaves
    with shape[axis] == B are split along ``axis``; 0-d leaves (the PolicyState's PRNG key) are
    replicated; any other leaf is an error naming its path. ``tree`` may hold arrays or
    ``jax.ShapeDtypeStruct`` s (``jax.eval_shape``).
    """
    check_divisible("episode_shardings", batch_size, mesh)

    def node(path, x):
        if isinstance(x, KVMemory):
            kv = lambda p, a: _leaf_episode_sharding(p, a, mesh, batch_size, 1)  # noqa: E731
            rest = lambda p, a: _leaf_episode_sharding(p, a, mesh, batch_size, 0)  # noqa: E731
            return x.replace(
                k=kv(path + (jax.tree_util.GetAttrKey("k"),), x.k),
                v=kv(path + (jax.tree_util.GetAttrKey("v"),), x.v),
                **{f: rest(path + (jax.tree_util.GetAttrKey(f),), getattr(x, f))
                   for f in ("tau", "slot_valid", "token_valid", "t")})
        return _leaf_episode_sharding(path, x, mesh, batch_size, axis)

    return jax.tree_util.tree_map_with_path(node, tree, is_leaf=lambda x: isinstance(x, KVMemory))


def param_shardings(params, mesh: Mesh, *, min_size: int = 1 << 16):
    """Shardings for a param tree: replicated, or FSDP-style when the mesh's ``fsdp`` axis > 1.

    With ``fsdp`` = F > 1, every leaf of at least ``min_size`` elements is split over ``"fsdp"``
    along its largest axis divisible by F (ties: the last such axis); smaller or indivisible
    leaves stay replicated. Returns a tree of ``NamedSharding`` matching ``params``.
    """
    f = mesh.shape[FSDP]

    def leaf(x):
        shape = tuple(x.shape)
        if f == 1 or math.prod(shape) < min_size:
            return replicated(mesh)
        cands = [i for i, d in enumerate(shape) if d % f == 0]
        if not cands:
            return replicated(mesh)
        best = max(cands, key=lambda i: (shape[i], i))
        spec = [None] * len(shape)
        spec[best] = FSDP
        return NamedSharding(mesh, P(*spec))

    return jax.tree.map(leaf, params)


def constrain(tree, shardings):
    """``with_sharding_constraint`` over a tree (inside jit): fixes XLA's layout choice."""
    return jax.lax.with_sharding_constraint(tree, shardings)


def shard(tree, shardings):
    """Place a host/device pytree on the mesh with the given shardings (``jax.device_put``).

    Multi-host: every process must pass the same values (seeded data is); prefer creating
    state inside a jit with ``out_shardings`` (:func:`sharded_init_state`)."""
    return jax.device_put(tree, shardings)


def to_host(x) -> np.ndarray:
    """A (possibly multi-host) sharded array as one NumPy array on every process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


# ---------------------------------------------------------------------- sharded policy step


@dataclasses.dataclass(frozen=True)
class ShardedPolicy:
    """A policy's step / init / reset compiled for a mesh (B episodes split over all devices).

    step(params, state, obs) -> (actions [B,AH,AD], state'): jitted once, donates ``state``;
    obs: host arrays / uncommitted arrays, or placed with ``shard(obs, observation_shardings(..))``;
    init_state(rng) -> PolicyState already sharded; reset(state, done_mask [B]) -> state.
    ``params_shardings`` / ``state_shardings`` are the layouts used (put params with
    ``shard(params, sp.params_shardings)`` once).
    """

    policy: Any
    mesh: Mesh
    batch_size: int
    params_shardings: Any
    state_shardings: Any
    step: Callable
    init_state: Callable
    reset: Callable


def observation_shardings(obs, mesh: Mesh, batch_size: int):
    """Shardings of a ``pi0.Observation`` (every leaf batch-first)."""
    return episode_shardings(obs, mesh, batch_size)


def shard_policy(policy, params, mesh: Mesh, batch_size: int, *, min_fsdp_size: int = 1 << 16) -> ShardedPolicy:
    """Compile ``policy`` (a ``tempofit_jax.policy.Policy``) for ``batch_size`` episodes on ``mesh``.

    params: the param tree (arrays or ShapeDtypeStructs; only shapes are read here).
    """
    check_divisible("shard_policy", batch_size, mesh)
    ps = param_shardings(params, mesh, min_size=min_fsdp_size)
    abstract = jax.eval_shape(lambda k: policy.init_state(batch_size, k), jax.random.key(0))
    ss = episode_shardings(abstract, mesh, batch_size)
    act = episode_sharding(mesh, 3)

    def step_fn(p, s, obs):
        obs = constrain(obs, observation_shardings(obs, mesh, batch_size))
        return policy.step_fn(p, s, obs)

    step = jax.jit(step_fn, in_shardings=(ps, ss, None), out_shardings=(act, ss), donate_argnums=(1,))
    init = jax.jit(lambda k: policy.init_state(batch_size, k), out_shardings=ss)
    reset = jax.jit(policy.reset_fn, in_shardings=(ss, episode_sharding(mesh, 1)), out_shardings=ss)
    return ShardedPolicy(policy, mesh, batch_size, ps, ss, step, init, reset)


# ---------------------------------------------------------------------- sharded rollouts


def make_sharded_rollout(env, policy_fn: Callable, n_episodes: int, mesh: Mesh, state_shardings, *,
                         reset_fn: Callable | None = None, donate_state: bool = False, **rollout_kw):
    """``envs.rollout.make_rollout`` with episodes split over ``mesh``.

    Args:
      env, policy_fn, n_episodes, reset_fn, **rollout_kw: as ``make_rollout`` (replan_every,
        max_steps, privileged, record).
      mesh: a :func:`make_mesh` mesh; ``n_episodes`` must be a multiple of its size.
      state_shardings: shardings of the rollout's policy state (e.g. ``(param_shardings(params),
        episode_shardings(pstate, mesh, B), episode_sharding(mesh, 1))`` for the eval harness's
        ``(params, PolicyState, wipe)``).
      donate_state: donate the policy-state argument (its buffers are reused for the output);
        every buffer in it is donated, so leave it off when the state holds params reused later.
    Returns: ``run(policy_state, rng) -> RolloutResult`` (jitted once; B-leading outputs split
    over the mesh, recorded ``[T, B, ...]`` outputs split along B; ``rng`` replicated). The
    policy's observations, action chunks and state are constrained to the episode layout inside
    the scan, so the env physics and rendering are split the same way.
    """
    from tempofit_jax.envs.rollout import make_rollout

    check_divisible("make_sharded_rollout", n_episodes, mesh)
    b = n_episodes
    chunk_sharding = episode_sharding(mesh, 3)

    def sharded_policy_fn(ps, obs):
        obs = constrain(obs, episode_shardings(obs, mesh, b))
        ps = constrain(ps, state_shardings)
        chunk, ps = policy_fn(ps, obs)
        return constrain(chunk, chunk_sharding), constrain(ps, state_shardings)

    sharded_reset = None
    if reset_fn is not None:
        def sharded_reset(ps, done):
            return constrain(reset_fn(constrain(ps, state_shardings), done), state_shardings)

    run = make_rollout(env, sharded_policy_fn, b, reset_fn=sharded_reset, jit=False, **rollout_kw)

    def out_shardings(result):
        def by_path(path, x):
            field = path[0].name if hasattr(path[0], "name") else str(path[0])
            if field == "policy_state":
                return None  # filled below
            axis = 1 if field in ("frames", "actions", "done", "proprio", "info", "executed", "driven") else 0
            return _leaf_episode_sharding(path, x, mesh, b, axis)

        res = jax.tree_util.tree_map_with_path(by_path, result._replace(policy_state=None))
        return res._replace(policy_state=state_shardings)

    compiled = {}

    def sharded_run(policy_state, rng):
        if "fn" not in compiled:  # the output layout needs the output structure: trace once
            shapes = jax.eval_shape(run, policy_state, rng)
            compiled["fn"] = jax.jit(run, in_shardings=(state_shardings, replicated(mesh)),
                                     out_shardings=out_shardings(shapes),
                                     donate_argnums=(0,) if donate_state else ())
        return compiled["fn"](policy_state, rng)

    sharded_run.jitted = compiled  # {"fn": the jitted rollout} after the first call (tests, HLO)
    return sharded_run


# ---------------------------------------------------------------------- multi-host


@dataclasses.dataclass(frozen=True)
class DistributedPlan:
    """What :func:`initialize_distributed` will do: ``kwargs`` for ``jax.distributed.initialize``
    (None = single process, do nothing) and where the decision came from."""

    kwargs: dict | None
    source: str


def distributed_plan(coordinator_address: str | None = None, num_processes: int | None = None,
                     process_id: int | None = None, *, environ: Mapping[str, str] | None = None
                     ) -> DistributedPlan:
    """Decide whether this run is multi-host (pure; reads ``environ``, default ``os.environ``).

    In order: explicit arguments (all three, num_processes > 1); the env vars
    ``JAX_COORDINATOR_ADDRESS`` + ``JAX_NUM_PROCESSES`` + ``JAX_PROCESS_ID``; a cluster JAX
    auto-detects (SLURM with ``SLURM_NTASKS`` > 1, Open MPI with ``OMPI_COMM_WORLD_SIZE`` > 1:
    ``jax.distributed.initialize()`` without arguments). Otherwise single process. A partial
    or inconsistent set is an error naming the missing/bad value.
    """
    env = os.environ if environ is None else environ
    given = {"coordinator_address": coordinator_address, "num_processes": num_processes, "process_id": process_id}
    if any(v is not None for v in given.values()):
        return _explicit_plan(given, "arguments")
    names = {"coordinator_address": "JAX_COORDINATOR_ADDRESS", "num_processes": "JAX_NUM_PROCESSES",
             "process_id": "JAX_PROCESS_ID"}
    if any(n in env for n in names.values()):
        vals = {}
        for k, n in names.items():
            raw = env.get(n)
            if raw is None or raw == "":
                vals[k] = None
            elif k == "coordinator_address":
                vals[k] = raw
            else:
                try:
                    vals[k] = int(raw)
                except ValueError:
                    raise ValueError(f"distributed_plan: env var {n} must be an integer, got {raw!r}") from None
        return _explicit_plan(vals, "env " + "/".join(names.values()))
    for var, cluster in (("SLURM_NTASKS", "SLURM"), ("OMPI_COMM_WORLD_SIZE", "Open MPI")):
        if var in env:
            try:
                n = int(env[var])
            except ValueError:
                raise ValueError(f"distributed_plan: env var {var} must be an integer, got {env[var]!r}") from None
            if n > 1:
                return DistributedPlan({}, f"{cluster} auto-detection ({var}={n})")
    return DistributedPlan(None, "single process")


def _explicit_plan(vals: dict, source: str) -> DistributedPlan:
    missing = [k for k, v in vals.items() if v is None]
    if missing:
        raise ValueError(f"distributed_plan ({source}): multi-host needs coordinator_address, num_processes and "
                         f"process_id; missing {missing}")
    n, pid = vals["num_processes"], vals["process_id"]
    if not isinstance(n, int) or n < 1 or not isinstance(pid, int) or not 0 <= pid < n:
        raise ValueError(f"distributed_plan ({source}): need num_processes >= 1 and 0 <= process_id < "
                         f"num_processes, got num_processes={n!r}, process_id={pid!r}")
    if n == 1:
        return DistributedPlan(None, f"single process ({source}: num_processes=1)")
    return DistributedPlan(dict(vals), source)


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None, *, environ: Mapping[str, str] | None = None,
                           initialize: Callable[..., Any] | None = None) -> DistributedPlan:
    """Call ``jax.distributed.initialize`` when :func:`distributed_plan` says multi-host; a no-op
    otherwise. Call it once, first thing, before any other JAX call (never at import).
    ``initialize`` overrides the function called (tests). Returns the plan that was applied."""
    plan = distributed_plan(coordinator_address, num_processes, process_id, environ=environ)
    if plan.kwargs is not None:
        (initialize or jax.distributed.initialize)(**plan.kwargs)
    return plan
