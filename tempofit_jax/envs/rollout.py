"""Batched closed-loop rollouts: ``lax.scan`` over policy calls (and, inside, over the control
steps of one action chunk), ``vmap`` over episodes.

The policy is any ``policy_fn(policy_state, obs_batch) -> (action_chunk [B, AH, action_dim],
policy_state)``: the scripted expert, a memoryless policy, TempoFit or frame stacking. Every
``replan_every`` control steps the policy is called and the first ``replan_every`` actions of
its chunk are executed (openpi's LIBERO client uses 5). Finished episodes stop acting (zero
action, frozen env state) and, after each chunk, ``reset_fn(policy_state, done_mask [B])`` is
called with the mask of all finished episodes.

``perturb`` (an :class:`ActionPerturbation`) makes DART-style demonstrations: at random steps a
short burst replaces the executed translation with a random one, while the recorded ``actions``
stay what the policy (the expert) asked for. A policy trained on such data has seen its own kind
of drift and the expert's correction of it (Laskey et al., DART, 2017).

``takeover`` (a :class:`Takeover`) lets another policy (a trained learner) drive each episode's
first steps while the rollout's policy (the expert) is still asked every step: the recorded
``actions`` are the expert's answers to the states the learner led to, and from a per-episode
switch step on the expert acts itself. Kept only where the expert then succeeds, such episodes
are demonstrations of recovering from the learner's own mistakes (DAgger-style data, Ross et
al., 2011, with the expert's takeover deciding which labels are trusted).

``ensemble`` (a :class:`TemporalEnsemble`) is ACT's temporal ensembling (Zhao et al., 2023): the
policy is called every step and the executed action is a weighted mean of every chunk's
prediction for that step, the oldest weighted most. It is a training-free use of the policy's
own past in action space, a baseline beside TempoFit's memory of K/V.

``hold_commit`` (a :class:`HoldCommit`) executes a chunk that starts with a hold (the arm at
rest, e.g. while the gripper closes) for longer than ``replan_every`` steps: the policy is still
called every ``replan_every`` steps (its memory sees every call), but such an episode ignores its
new chunks until the committed steps are done. A policy trained on demos whose holds last a
counted number of steps cannot tell from a still frame how long it has waited; re-planning every
few steps from the same still frame re-samples the wait, committing executes the wait that one
chunk predicted. Training-free and memoryless, like the re-planning interval itself. The
policy sees ``obs_batch["acting"]`` (bool [B]): False where the episode will drop this call's
chunk, so a memory can leave those frames out (``TempoFitConfig.write_on="act"``).

``guide`` (a :class:`Guide`) is the reverse of a takeover, for evaluation: a scripted expert
drives each episode up to the task's memory decision while the rollout's policy is called as
usual on every frame (its memory sees them all) and its chunks are dropped; from the first step
the guide is ready on, the policy acts. Every variant then meets the decision in the same state,
with the same past on screen, so the episode's outcome measures what its memory does there,
not whether the policy got that far by itself.
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from tempofit_jax.memory.checks import check_float_in


class ActionPerturbation(NamedTuple):
    """Bursts of random translation injected into the executed actions.

    At each control step an episode not already in a burst starts one with probability ``prob``;
    a burst lasts a uniform 1 ... ``max_len`` steps, during which the executed ``(dx, dy, dz)`` is
    a fixed direction drawn uniformly from [-scale, scale]^3. With probability ``grip_close`` a
    burst also closes the gripper where the policy commands it open (the executed command is
    the open command mirrored, |grip|): a grasp closed on nothing, so that demos recorded this
    way show the expert's answer to an empty closed gripper (open it, approach again). A closed
    command is kept: an object dropped on the way is a state the scripted experts do not recover
    from. Between bursts the policy's own actions are executed unchanged, so an expert that
    reaches waypoints exactly still does. ``grip_close = 0`` draws exactly the bursts it drew
    before the field existed.
    """

    prob: float = 0.05
    max_len: int = 4
    scale: float = 1.0
    grip_close: float = 0.0

    def check(self) -> None:
        if not 0.0 <= self.prob <= 1.0:
            raise ValueError(f"ActionPerturbation.prob must be in [0, 1], got {self.prob}")
        if self.max_len < 1:
            raise ValueError(f"ActionPerturbation.max_len must be >= 1, got {self.max_len}")
        if not 0.0 < self.scale <= 1.0:
            raise ValueError(f"ActionPerturbation.scale must be in (0, 1], got {self.scale}")
        if not 0.0 <= self.grip_close <= 1.0:
            raise ValueError(f"ActionPerturbation.grip_close must be in [0, 1], got {self.grip_close}")


_PERTURB_SALT = 0x7E57
_TAKEOVER_SALT = 0x7A4E


class Takeover(NamedTuple):
    """A learner drives every episode until its switch step, then the rollout's policy acts.

    ``policy_fn(driver_state, obs_batch) -> (chunk [B, AH >= replan_every, A], driver_state)``
    is called every ``replan_every`` control steps and the chunk's actions are executed in turn
    (as in an evaluation with that re-planning period). Each episode's switch step is drawn
    uniformly from ``0 ... max_switch`` with a key derived from its reset key (reproducible,
    independent of its row in the batch); 0 is a plain expert episode. ``hold_commit`` (a
    :class:`HoldCommit`): the learner drives as an evaluation with that commitment would (its
    observations then carry ``"acting"``), so the states it leads to are the protocol's.
    """

    policy_fn: Callable
    replan_every: int = 5
    max_switch: int = 100
    hold_commit: "HoldCommit | None" = None

    def check(self) -> None:
        if not callable(self.policy_fn):
            raise ValueError(f"Takeover.policy_fn must be callable, got {type(self.policy_fn).__name__}")
        if self.replan_every < 1:
            raise ValueError(f"Takeover.replan_every must be >= 1, got {self.replan_every}")
        if self.max_switch < 0:
            raise ValueError(f"Takeover.max_switch must be >= 0, got {self.max_switch}")
        if self.hold_commit is not None:
            if not isinstance(self.hold_commit, HoldCommit):
                raise ValueError(f"Takeover.hold_commit must be a HoldCommit or None, got "
                                 f"{type(self.hold_commit).__name__}")
            self.hold_commit.check(self.replan_every)


class Guide(NamedTuple):
    """An expert drives every episode until it is ready to hand over, then the policy acts.

    ``policy_fn(guide_state, obs_batch) -> (chunk [B, AH >= 1, A], guide_state)`` is called
    every control step with privileged observations (``obs["info"]``) and its first action is
    executed while the episode is guided; ``init_fn(B)`` is its initial state and
    ``ready_fn(guide_state) -> bool [B]`` says, before each step, which episodes it would hand
    over now. Handing over latches: from the first step an episode is ready on, its actions are
    the policy's for the rest of the episode (``RolloutResult.handover`` records that step,
    -1 where it never came). ``envs.expert.make_guide`` builds the one that hands over at the
    task's memory decision (``Task.decision_waypoint``).
    """

    policy_fn: Callable
    init_fn: Callable
    ready_fn: Callable

    def check(self) -> None:
        for name in ("policy_fn", "init_fn", "ready_fn"):
            if not callable(getattr(self, name)):
                raise ValueError(f"Guide.{name} must be callable, got {type(getattr(self, name)).__name__}")


class TemporalEnsemble(NamedTuple):
    """ACT's temporal ensembling of overlapping action chunks (needs ``replan_every=1``).

    At control step t every chunk predicted at a step s with t - AH < s <= t holds an action for
    t; the executed action is their mean with weights ``exp(-coeff * i)``, i = 0 for the oldest
    prediction (ACT's and LeRobot's convention; coeff 0 = the plain mean, a large coeff = the
    oldest prediction alone). The buffer starts empty with the rollout, i.e. at every episode's
    first step; finished episodes execute nothing, as without ensembling.
    """

    coeff: float = 0.01

    def check(self) -> None:
        check_float_in("TemporalEnsemble.coeff", self.coeff, 0.0, 1e3)


class HoldCommit(NamedTuple):
    """Commit to a chunk that starts with a hold for ``steps`` control steps.

    A chunk taken at a policy call starts with a hold when its first action's translation
    (dx, dy, dz) has a norm below ``tol`` (env units; actions lie in [-1, 1]). The episode then
    executes that chunk's first ``steps`` actions, ``replan_every`` per call, before it takes a
    new chunk again; chunks predicted in between are dropped for it (the policy is still called,
    for every episode). ``steps`` must be a multiple of ``replan_every`` and larger than it, and at
    most the chunk horizon (checked when the rollout is built and traced).
    """

    steps: int = 10
    tol: float = 0.15

    def check(self, replan_every: int) -> None:
        if not isinstance(self.steps, int) or isinstance(self.steps, bool):
            raise ValueError(f"HoldCommit.steps must be an int, got {type(self.steps).__name__} {self.steps!r}")
        if self.steps <= replan_every or self.steps % replan_every:
            raise ValueError(f"HoldCommit.steps must be a multiple of replan_every={replan_every} larger than it "
                             f"(a commit spans whole policy calls), got {self.steps}")
        check_float_in("HoldCommit.tol", self.tol, 0.0, 2.0)


def hold_commit_init(n_episodes: int, horizon: int, adim: int):
    """No commitment: (queued actions [B, AH, A], committed steps left [B])."""
    return jnp.zeros((n_episodes, horizon, adim), jnp.float32), jnp.zeros((n_episodes,), jnp.int32)


def hold_commit_step(hc: HoldCommit, k: int, hz, chunk):
    """One policy call under :class:`HoldCommit`: returns (the chunk to execute from now [B, AH,
    A], the state for the next call). An episode with at least ``k`` committed steps left runs
    its queue; any other takes ``chunk`` and commits to it when it starts with a hold."""
    queue, left = hz
    chunk = chunk.astype(jnp.float32)
    committed = left >= k
    use = jnp.where(committed[:, None, None], queue, chunk)
    starts_still = jnp.linalg.norm(chunk[:, 0, :3], axis=-1) < hc.tol
    left = jnp.where(committed, left - k, jnp.where(starts_still, hc.steps - k, 0)).astype(jnp.int32)
    queue = jnp.concatenate([use[:, k:], jnp.repeat(use[:, -1:], k, axis=1)], axis=1)
    return use, (queue, left)


def check_ensemble(ensemble: TemporalEnsemble | None, replan_every: int, where: str) -> None:
    """An ensemble's coefficient, and its one executed action per policy call (``replan_every=1``);
    raises ValueError naming ``where`` otherwise (the rollout, or a config that builds one)."""
    if ensemble is None:
        return
    ensemble.check()
    if replan_every != 1:
        raise ValueError(f"{where} needs replan_every=1 (temporal ensembling executes one ensembled "
                         f"action per policy call), got replan_every={replan_every}")


def ensemble_init(n_episodes: int, horizon: int, adim: int):
    """An empty ensemble buffer: (weighted sums [B, AH, A], weight sums [B, AH], counts [B, AH])
    for the next AH steps (index 0 = the step about to be executed)."""
    return (jnp.zeros((n_episodes, horizon, adim), jnp.float32), jnp.zeros((n_episodes, horizon), jnp.float32),
            jnp.zeros((n_episodes, horizon), jnp.int32))


def ensemble_step(coeff: float, buf, chunk):
    """Adds ``chunk`` [B, AH, A] (predicted now for the next AH steps) to ``buf``; returns
    (the action to execute now [B, A], the buffer shifted by one step)."""
    acc, wsum, count = buf
    w = jnp.exp(-jnp.float32(coeff) * count.astype(jnp.float32))
    acc = acc + w[..., None] * chunk.astype(jnp.float32)
    wsum = wsum + w
    action = acc[:, 0] / wsum[:, :1]
    shift = lambda x: jnp.concatenate([x[:, 1:], jnp.zeros_like(x[:, :1])], axis=1)
    return action, (shift(acc), shift(wsum), shift(count + 1))


def switch_steps(keys, max_switch: int):
    """The per-episode switch steps of a :class:`Takeover` from the episodes' reset keys [B]."""
    return jax.vmap(lambda k: jax.random.randint(jax.random.fold_in(k, _TAKEOVER_SALT), (), 0,
                                                 max_switch + 1))(keys)


def check_demo_perturbation(perturb: ActionPerturbation | None, replan_every: int, where: str) -> None:
    """Perturbed *demos* (recorded labels = the expert's actions) need the expert to re-plan
    every step: a k-step plan's later actions do not answer the states a burst moved it to.
    Raises ValueError naming ``where`` otherwise; also checks the perturbation's fields."""
    if perturb is None:
        return
    perturb.check()
    if replan_every != 1:
        raise ValueError(f"{where}: a perturbation needs replan_every=1 (got {replan_every}): "
                         "a k-step plan's later actions do not answer the perturbed states")


def _perturb_step(p: ActionPerturbation, keys, t, a, left, direction):
    """One step of the burst process for B episodes: keys [B] (per episode), t int32 [B] each
    episode's step, a [B, A] the policy's actions, left int32 [B] burst steps left, direction
    [B, 4] (the translation, then 1 where the burst closes the gripper, else 0).
    Returns (executed actions, left', direction')."""
    kt = jax.vmap(jax.random.fold_in)(keys, t)
    draw = jax.vmap(lambda k: jax.random.split(k, 3))(kt)
    start = (left == 0) & jax.vmap(lambda k: jax.random.bernoulli(k, p.prob))(draw[:, 0])
    length = jax.vmap(lambda k: jax.random.randint(k, (), 1, p.max_len + 1))(draw[:, 1])
    new_dir = jax.vmap(lambda k: jax.random.uniform(k, (3,), minval=-p.scale, maxval=p.scale))(draw[:, 2])
    # the close's draw comes from its own stream, so grip_close=0 leaves the bursts as they were
    close = jax.vmap(lambda k: jax.random.bernoulli(jax.random.fold_in(k, 3), p.grip_close))(kt)
    new_dir = jnp.concatenate([new_dir, close.astype(jnp.float32)[:, None]], -1)
    left = jnp.where(start, length, left)
    direction = jnp.where(start[:, None], new_dir, direction)
    active = left > 0
    executed = a.at[:, :3].set(jnp.where(active[:, None], direction[:, :3], a[:, :3]))
    executed = executed.at[:, 3].set(jnp.where(active & (direction[:, 3] > 0), jnp.abs(a[:, 3]), a[:, 3]))
    return executed, jnp.maximum(left - 1, 0), direction


class RolloutResult(NamedTuple):
    """success: bool [B]; length: int32 [B] control steps until done (or max_steps);
    final_state: batched EnvState; policy_state: the policy's final state;
    frames: None or {camera: uint8 [T, B, H, W, 3]} (T = n_calls * replan_every, step 0 = the
    observation before each executed action); actions: None or float32 [T, B, action_dim];
    done: None or bool [T, B] (done *before* each step); proprio: None or float32 [T, B, P]
    (the proprio observed before each step); info: None or the privileged info before each
    step, leaves [T, B, ...] (recorded when both ``record`` and ``privileged``); executed: None
    or float32 [T, B, action_dim] the actions applied (differs from ``actions`` only under
    ``perturb``, ``takeover`` or ``guide``); driven: None or bool [T, B] the steps a takeover's
    learner (or a guide) drove (recorded with ``takeover`` or ``guide``); handover: None or
    int32 [B] the control step from which a ``guide`` left the episode to the policy (-1 = it
    never did)."""

    success: jax.Array
    length: jax.Array
    final_state: Any
    policy_state: Any
    frames: Any = None
    actions: Any = None
    done: Any = None
    proprio: Any = None
    info: Any = None
    executed: Any = None
    driven: Any = None
    handover: Any = None


def make_rollout(env, policy_fn: Callable, n_episodes: int, *, replan_every: int = 5,
                 reset_fn: Callable | None = None, max_steps: int | None = None,
                 privileged: bool = False, record: bool = False, jit: bool = True,
                 perturb: ActionPerturbation | None = None, takeover: Takeover | None = None,
                 ensemble: TemporalEnsemble | None = None, hold_commit: HoldCommit | None = None,
                 guide: Guide | None = None):
    """Build ``run(policy_state, rng) -> RolloutResult`` (jitted once; call it many times).

    ``rng``: one key (split into the B episodes' reset keys) or a [B] array of reset keys.

    Args:
      env: an ``Env``. n_episodes: B.
      replan_every: control steps executed per policy call (k).
      reset_fn: optional ``(policy_state, done_mask [B]) -> policy_state``.
      max_steps: control-step budget (default ``env.max_steps``), rounded up to a multiple of k.
      privileged: add ``obs_batch["info"]`` (privileged task state) for the scripted expert.
      record: also return per-step frames, actions and done masks (for datasets / videos).
      perturb: optional :class:`ActionPerturbation` of the executed actions (the episodes'
        perturbation keys are derived from their reset keys, so they are reproducible and
        independent of the batch they run in).
      takeover: optional :class:`Takeover`: its learner drives each episode up to the episode's
        switch step while ``policy_fn`` (called every step: needs ``replan_every=1``) gives the
        recorded actions; ``policy_state`` is then the pair ``(policy_state, driver_state)``.
      ensemble: optional :class:`TemporalEnsemble` (needs ``replan_every=1``; not with
        ``takeover``): execute the weighted mean of the overlapping chunks' predictions.
      hold_commit: optional :class:`HoldCommit` (not with ``ensemble`` or ``takeover``; a
        takeover's learner has its own, ``Takeover.hold_commit``): execute a chunk that starts
        with a hold for ``hold_commit.steps`` steps before re-planning.
      guide: optional :class:`Guide` (not with ``perturb``, ``takeover``, ``ensemble`` or
        ``hold_commit``): it drives each episode until it hands over; the policy is called as
        usual throughout and acts from then on.
    """
    if replan_every < 1:
        raise ValueError(f"rollout: replan_every must be >= 1, got {replan_every}")
    if n_episodes < 1:
        raise ValueError(f"rollout: n_episodes must be >= 1, got {n_episodes}")
    if perturb is not None:
        perturb.check()
    if takeover is not None:
        takeover.check()
        if replan_every != 1:
            raise ValueError(f"rollout: a takeover needs replan_every=1 (got {replan_every}): the "
                             "recorded actions must answer every state the learner reaches")
    check_ensemble(ensemble, replan_every, "rollout: temporal ensembling")
    if ensemble is not None and takeover is not None:
        raise ValueError("rollout: temporal ensembling does not combine with a takeover (the learner "
                         "drives its own chunks)")
    if hold_commit is not None:
        hold_commit.check(replan_every)
        if ensemble is not None or takeover is not None:
            raise ValueError("rollout: hold_commit does not combine with temporal ensembling or a takeover "
                             "(both decide the executed actions themselves; a takeover's learner commits "
                             "with Takeover.hold_commit)")
    if guide is not None:
        if not isinstance(guide, Guide):
            raise ValueError(f"rollout: guide must be a Guide or None, got {type(guide).__name__}")
        guide.check()
        other = [n for n, v in (("perturb", perturb), ("takeover", takeover), ("ensemble", ensemble),
                                ("hold_commit", hold_commit)) if v is not None]
        if other:
            raise ValueError(f"rollout: a guide does not combine with {', '.join(other)} (the guide decides "
                             "the executed actions until it hands over; the policy's chunks then run plainly)")
    max_steps = env.max_steps if max_steps is None else int(max_steps)
    if not 1 <= max_steps <= env.max_steps:
        raise ValueError(
            f"rollout: max_steps must be in [1, env.max_steps={env.max_steps}] (the env ends every "
            f"episode at its own limit), got {max_steps}; for a longer budget build the env with "
            f"EnvConfig(max_steps={max_steps})"
        )
    n_calls = math.ceil(max_steps / replan_every)
    adim = env.action_dim
    reset_b = jax.vmap(env.reset)
    step_b = jax.vmap(env.step)

    def observe(states):
        obs = dict(states.obs)
        if privileged:
            obs["info"] = states.info
        return obs

    def drive(dz, ds, obs, done, labels):
        """The takeover's step: refresh the learner's chunk every k steps (under its own hold
        commitment, if any), execute its action where the episode is before its switch step,
        else the labels."""
        i, buf, switch, dhz = dz
        k, hc = takeover.replan_every, takeover.hold_commit

        def refresh(ds, buf, dhz):
            dobs = obs if hc is None else dict(obs, acting=dhz[1] < k)
            c, ds = takeover.policy_fn(ds, dobs)
            if c.ndim != 3 or c.shape[0] != n_episodes or c.shape[1] < k or c.shape[2] != adim:
                raise ValueError(f"rollout: Takeover.policy_fn must return an action chunk of shape "
                                 f"[B={n_episodes}, AH >= {k}, {adim}], got {c.shape}")
            if hc is not None:
                if c.shape[1] < hc.steps:
                    raise ValueError(f"rollout: Takeover.hold_commit.steps={hc.steps} > the learner's chunk "
                                     f"horizon {c.shape[1]}")
                c, dhz = hold_commit_step(hc, k, dhz, c)
            return ds, c[:, :k].astype(jnp.float32), dhz

        ds, buf, dhz = jax.lax.cond(i % k == 0, refresh, lambda ds, buf, dhz: (ds, buf, dhz), ds, buf, dhz)
        driven = (i < switch) & ~done
        base = jnp.where(driven[:, None, None], buf[:, i % k][:, None], labels)
        return (i + 1, buf, switch, dhz), ds, base, driven

    def call(carry, _):
        states, ps, pz, dz, ez, hz = carry
        if takeover is not None:
            ps, ds = ps
        obs = observe(states)
        if hold_commit is not None:  # False where this call's chunk will be dropped
            obs["acting"] = hz[1] < replan_every
        chunk, ps = policy_fn(ps, obs)
        if chunk.ndim != 3 or chunk.shape[0] != n_episodes or chunk.shape[2] != adim:
            raise ValueError(
                f"rollout: policy_fn must return an action chunk of shape [B={n_episodes}, AH, "
                f"{adim}], got {chunk.shape}"
            )
        if chunk.shape[1] < replan_every:
            raise ValueError(
                f"rollout: action chunk horizon {chunk.shape[1]} < replan_every={replan_every}"
            )
        if hold_commit is not None:
            if chunk.shape[1] < hold_commit.steps:
                raise ValueError(f"rollout: HoldCommit.steps={hold_commit.steps} > the action chunk horizon "
                                 f"{chunk.shape[1]}")
            chunk, hz = hold_commit_step(hold_commit, replan_every, hz, chunk)

        labels = chunk[:, :replan_every].astype(jnp.float32)
        if ensemble is not None:
            action, ez = ensemble_step(ensemble.coeff, ez, chunk)
            labels = action[:, None]
        base, driven = labels, jnp.zeros((n_episodes,), bool)
        if takeover is not None:
            dz, ds, base, driven = drive(dz, ds, obs, states.done, labels)
            ps = (ps, ds)

        def tick(carry, a_ex):
            states, pz = carry
            a, ex = a_ex
            if guide is not None:  # the guide plans on every state and leads until it is ready
                gs, handover = pz
                ready = jnp.asarray(guide.ready_fn(gs), bool)
                c, gs = guide.policy_fn(gs, dict(states.obs, info=states.info))
                if c.ndim != 3 or c.shape[0] != n_episodes or c.shape[2] != adim:
                    raise ValueError(f"rollout: Guide.policy_fn must return an action chunk of shape "
                                     f"[B={n_episodes}, AH >= 1, {adim}], got {c.shape}")
                if ready.shape != (n_episodes,):
                    raise ValueError(f"rollout: Guide.ready_fn must return bool [B={n_episodes}], got "
                                     f"shape {ready.shape}")
                handover = jnp.where((handover < 0) & ready & ~states.done, states.info["step"], handover)
                ex = jnp.where((handover < 0)[:, None], c[:, 0].astype(jnp.float32), ex)
                pz = (gs, handover)
            a = jnp.where(states.done[:, None], 0.0, a)
            ex = jnp.where(states.done[:, None], 0.0, ex)
            if perturb is not None:
                keys, left, direction = pz
                ex, left, direction = _perturb_step(perturb, keys, states.info["step"], ex, left, direction)
                ex = jnp.where(states.done[:, None], 0.0, ex)
                pz = (keys, left, direction)
            out = None
            if record:
                dr = driven if guide is None else (pz[1] < 0) & ~states.done
                out = (states.obs["images"], states.obs["proprio"], a, states.done,
                       states.info if privileged else None, ex, dr)
            return (step_b(states, ex), pz), out

        (states, pz), out = jax.lax.scan(tick, (states, pz),
                                         (jnp.swapaxes(labels, 0, 1), jnp.swapaxes(base, 0, 1)))
        if reset_fn is not None:
            if takeover is not None:
                ps = (reset_fn(ps[0], states.done), ps[1])
            else:
                ps = reset_fn(ps, states.done)
        return (states, ps, pz, dz, ez, hz), out

    def run(policy_state, rng):
        # one key (split into the episodes' reset keys) or the B reset keys themselves
        typed = jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key)
        per_row = rng.ndim == (1 if typed else 2)  # legacy uint32 keys carry a trailing (2,)
        if per_row and rng.shape[0] != n_episodes:
            raise ValueError(f"rollout: got {rng.shape[0]} reset keys for {n_episodes} episodes")
        keys = rng if per_row else jax.random.split(rng, n_episodes)
        states = reset_b(keys)

        def commit_init(fn, state):
            """An empty commitment for ``fn``'s chunks (its horizon from its output shape; the
            observations of a committing policy carry the acting mask)."""
            obs = dict(observe(states), acting=jnp.ones((n_episodes,), bool))
            return hold_commit_init(n_episodes, jax.eval_shape(fn, state, obs)[0].shape[1], adim)
        pz = None
        if guide is not None:  # (guide state, handover step [B]; -1 = still guided)
            pz = (guide.init_fn(n_episodes), jnp.full((n_episodes,), -1, jnp.int32))
        if perturb is not None:
            pkeys = jax.vmap(lambda k: jax.random.fold_in(k, _PERTURB_SALT))(keys)
            pz = (pkeys, jnp.zeros((n_episodes,), jnp.int32), jnp.zeros((n_episodes, 4), jnp.float32))
        dz = None
        if takeover is not None:
            buf = jnp.zeros((n_episodes, takeover.replan_every, adim), jnp.float32)
            dhz = None if takeover.hold_commit is None else commit_init(takeover.policy_fn, policy_state[1])
            dz = (jnp.zeros((), jnp.int32), buf, switch_steps(keys, takeover.max_switch), dhz)
        ez = None
        if ensemble is not None:  # the chunk horizon, from the policy's output shape
            horizon = jax.eval_shape(policy_fn, policy_state, observe(states))[0].shape[1]
            ez = ensemble_init(n_episodes, horizon, adim)
        hz = None if hold_commit is None else commit_init(policy_fn, policy_state)
        (states, ps, pz_end, _, _, _), out = jax.lax.scan(call, (states, policy_state, pz, dz, ez, hz),
                                                          None, length=n_calls)
        frames = actions = dones = proprio = info = executed = driven = None
        if record:
            imgs, prop, acts, dn, inf, ex, dr = out
            flat = lambda x: x.reshape((n_calls * replan_every,) + x.shape[2:])
            frames, info = jax.tree.map(flat, imgs), jax.tree.map(flat, inf)
            actions, dones, proprio, executed = flat(acts), flat(dn), flat(prop), flat(ex)
            driven = flat(dr) if (takeover is not None or guide is not None) else None
        length = jnp.where(states.done, states.metrics["length"], states.info["step"])
        handover = None if guide is None else pz_end[1]
        return RolloutResult(states.metrics["success"], length, states, ps, frames, actions, dones,
                             proprio, info, executed, driven, handover)

    return jax.jit(run) if jit else run


def rollout(policy_fn, policy_state, env, rng, n_episodes, *, replan_every: int = 5,
            reset_fn=None, max_steps=None, privileged=False, record=False,
            perturb=None, takeover=None, ensemble=None, hold_commit=None, guide=None) -> RolloutResult:
    """One-shot ``make_rollout(...)(policy_state, rng)`` (compiles each call: prefer
    ``make_rollout`` in loops)."""
    run = make_rollout(env, policy_fn, n_episodes, replan_every=replan_every, reset_fn=reset_fn,
                       max_steps=max_steps, privileged=privileged, record=record, perturb=perturb,
                       takeover=takeover, ensemble=ensemble, hold_commit=hold_commit, guide=guide)
    return run(policy_state, rng)
