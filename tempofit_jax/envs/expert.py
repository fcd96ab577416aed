"""Scripted experts as rollout policies: waypoint following from privileged state.

``make_expert(env, horizon, advance)`` returns ``(policy_fn, reset_fn)`` with
``policy_fn(state, obs_batch) -> (actions [B, horizon, 4], state)``. The expert reads
``obs_batch["info"]`` (privileged; ``rollout(..., privileged=True)`` adds it), recomputes its
waypoint plan from the current object positions, and simulates its own target integrator
``horizon`` steps ahead (straight lines between waypoints, the largest axis at full speed);
its state (waypoint index, hold counter and settled-view counter, int32 [B], and the hand and
fingers it last saw, float32 [B, 5]) advances by the ``advance`` steps that the rollout executes (= ``replan_every``).

Holds. At a waypoint with ``hold > 0`` (a grasp closing, a release, a press at the bottom, the
hand at home) the expert waits. ``holds="count"`` waits a fixed number of control steps after
its target arrived, a counter that no frame shows: in the expert's own episodes of the control
task more than half of its waits come after the hand and fingers have settled, and most of
its restarts happen from a settled, unchanging view (``scripts/probe_holds.py``).
``holds="visible"`` ends a hold as soon as the state shows the waypoint's work done: the last
executed gripper command is the waypoint's, and the hand and both fingers moved less than
``SETTLE_TOL`` in the last control step (the hand at its target or against what it presses,
the fingers fully open, fully closed or against what they grasp: a view a single frame shows).
The counter remains only as a fallback (``fallback_hold``) for a state that never settles.
``holds="visible+m"`` (1 <= m <= ``MAX_MARGIN``) waits ``m`` control steps more after the first
settled view: a margin a policy that leaves a step or two early still holds on (blind again, but
``m`` steps instead of the count's up to ten). Visible holds need the expert to re-plan every
control step (``advance == horizon == 1``): the later steps of a longer plan could not see the
state.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.envs import scene as S
from tempofit_jax.envs.rollout import Guide

REACH_TOL = 1e-5
HOLDS = ("count", "visible", "visible+m")
MAX_MARGIN = 16
SETTLE_TOL = 1e-3  # m per control step: hand and fingers at rest (5 % of a full-speed step)


def parse_holds(holds: str, where: str = "holds") -> tuple[str, int]:
    """``"count"`` -> ("count", 0), ``"visible"`` -> ("visible", 0), ``"visible+m"`` ->
    ("visible", m) for 1 <= m <= ``MAX_MARGIN``; anything else is refused."""
    if holds in ("count", "visible"):
        return holds, 0
    if isinstance(holds, str) and holds.startswith("visible+") and holds[8:].isdigit():
        m = int(holds[8:])
        if 1 <= m <= MAX_MARGIN and holds[8:] == str(m):
            return "visible", m
    raise ValueError(f"{where}: holds must be one of {HOLDS} (m an integer in 1..{MAX_MARGIN}), "
                     f"got {holds!r}")


def check_holds(holds: str, replan_every: int, where: str) -> None:
    """Refuse an unknown hold mode, or visible holds with a plan longer than one step (the
    expert reads the state before every action it ends a hold on)."""
    mode, _ = parse_holds(holds, where)
    if mode == "visible" and replan_every != 1:
        raise ValueError(f"{where}: holds={holds!r} reads the state before every action, so it needs "
                         f"re-planning every control step (horizon == advance == replan_every == 1), "
                         f"got {replan_every}")


def fallback_hold(hold):
    """Control steps after which a visible hold ends even if the state never settled."""
    return 4 * hold + 8


def expert_state(batch_size: int) -> dict:
    """Initial expert state: {"idx", "count", "calm"} int32 [B] (waypoint, steps at it, settled
    views in a row at a visible hold) and {"prev"} float32 [B, 5] (hand xyz and fingers seen at
    the last call; zeros = nothing seen yet)."""
    z = jnp.zeros((batch_size,), jnp.int32)
    return {"idx": z, "count": z, "calm": z, "prev": jnp.zeros((batch_size, 5), jnp.float32)}


def seen(info) -> jax.Array:
    """float32 [5]: the hand position and the two finger offsets in ``info``."""
    return jnp.concatenate([info["hand"], info["fingers"]]).astype(jnp.float32)


def settled(info, prev, grip_cmd) -> jax.Array:
    """The hold's work is done: the last executed gripper command is ``grip_cmd`` and hand and
    fingers moved less than ``SETTLE_TOL`` since ``prev`` (``seen`` one control step earlier).
    (Asking the hand to be at the waypoint as well loses episodes: a drawer pushed by a
    perturbation moves its handle off the planned waypoint, and the hold then runs to its
    fallback; measured with ``scripts/probe_holds.py --perturb``.)"""
    still = jnp.max(jnp.abs(seen(info) - prev)) < SETTLE_TOL
    return still & (jnp.sign(info["grip"]) == jnp.sign(grip_cmd))


def _plan_one(task, max_delta, horizon, advance, resync, info, idx, count, holds="count", prev=None,
              calm=None):
    mode, margin = parse_holds(holds)
    calm = jnp.zeros_like(idx) if calm is None else calm
    if resync:
        idx0 = idx
        idx, count = task.resync(info, idx, count)
        calm = jnp.where(idx == idx0, calm, 0)
    pos, grip, hold = task.waypoints(info)
    n = pos.shape[0]
    if mode == "visible":
        # a hold whose work the state shows done ends before this step's action: the expert
        # leaves the waypoint from the first settled view (``margin`` views later with one)
        j0 = jnp.minimum(idx, n - 1)
        at_hold = (idx < n) & (hold[j0] > 0) & (count >= 1)
        calm = jnp.where(at_hold & settled(info, prev, grip[j0]), calm + 1, 0)
        done_now = calm > margin
        idx = jnp.where(done_now, idx + 1, idx)
        count = jnp.where(done_now, 0, count)
        calm = jnp.where(done_now, 0, calm)
        wait = jnp.where(hold > 0, fallback_hold(hold), 0)
    else:
        calm = jnp.zeros_like(calm)
        wait = hold
    idx_held = idx
    lo, hi = jnp.asarray(S.HAND_LOW, jnp.float32), jnp.asarray(S.HAND_HIGH, jnp.float32)

    def tick(carry, _):
        target, idx, count = carry
        done = idx >= n
        j = jnp.minimum(idx, n - 1)
        v = (pos[j] - target) / max_delta  # straight line at full speed on the major axis
        delta = v / jnp.maximum(1.0, jnp.max(jnp.abs(v)))
        delta = jnp.where(done, 0.0, delta)
        g = jnp.where(done, -1.0, grip[j])
        new_target = jnp.clip(target + delta * max_delta, lo, hi)
        reached = jnp.max(jnp.abs(pos[j] - new_target)) < REACH_TOL
        count = jnp.where(reached & ~done, count + 1, count)
        adv = reached & (count > wait[j]) & ~done
        idx = jnp.where(adv, idx + 1, idx)
        count = jnp.where(adv, 0, count)
        action = jnp.concatenate([delta, g[None]])
        return (new_target, idx, count), (action, idx, count)

    _, (actions, idxs, counts) = jax.lax.scan(tick, (info["target"], idx, count), None,
                                              length=horizon)
    idx_out = idxs[advance - 1]
    return actions, idx_out, counts[advance - 1], jnp.where(idx_out == idx_held, calm, 0)


def make_expert(env, horizon: int = 5, advance: int | None = None, resync: bool = False,
                holds: str = "count"):
    """The task's scripted expert as a rollout policy. Returns (policy_fn, reset_fn).

    ``resync``: before each plan, move the expert's plan position to where the state says it
    is (``Task.resync``; for labelling states a learner drove to). A no-op on the expert's own
    episodes; tasks without phase inference keep their index.
    ``holds``: ``"count"`` (fixed waits), ``"visible"`` (waits that end when the state has
    settled; needs ``horizon == advance == 1``) or ``"visible+m"`` (``m`` steps after that), see
    the module docstring."""
    advance = horizon if advance is None else advance
    if not 1 <= advance <= horizon:
        raise ValueError(f"make_expert: need 1 <= advance <= horizon, got {advance}, {horizon}")
    check_holds(holds, horizon, "make_expert")
    task, max_delta = env.task, env.config.max_delta

    def policy_fn(state, obs):
        if "info" not in obs:
            raise ValueError("expert policy needs obs['info'] (call rollout(..., privileged=True))")
        actions, idx, count, calm = jax.vmap(
            lambda inf, i, c, p, k: _plan_one(task, max_delta, horizon, advance, resync, inf, i, c,
                                              holds, p, k)
        )(obs["info"], state["idx"], state["count"], state["prev"], state["calm"])
        return actions, {"idx": idx, "count": count, "calm": calm,
                         "prev": jax.vmap(seen)(obs["info"])}

    def reset_fn(state, done_mask):
        return jax.tree.map(lambda x: jnp.where(done_mask.reshape((-1,) + (1,) * (x.ndim - 1)), 0, x),
                            state)

    return policy_fn, reset_fn


def hold_statistics(info: dict, actions, valid, *, move_tol: float = 1e-6,
                    settle_tol: float = SETTLE_TOL) -> dict:
    """Host-side: how the expert waits in recorded episodes, and whether a frame could tell.

    ``info``: the privileged info leaves [T, B, ...] of the states the actions answered
    (``rollout(..., privileged=True, record=True)``; ``hand`` [T, B, 3], ``fingers`` [T, B, 2],
    ``grip`` [T, B]); ``actions`` [T, B, 4]; ``valid`` bool [T, B] (the step was taken).

    A step is a *wait* when its action changes nothing: no translation (every |d| <= ``move_tol``)
    and the gripper command the state already has. Its view is *at rest* when hand and fingers
    moved less than ``settle_tol`` (every coordinate) since the step before (never at t = 0). A
    wait at rest is one whose frame shows the motion finished, so only a clock can say when it
    ends; a *restart from rest* is a move after a wait, made from a view that was at rest at the
    wait too (the frame it moves from is the one it waited at). Shares are of the valid steps.
    """
    a = np.asarray(actions, np.float64)
    valid = np.asarray(valid, bool)
    seen_ = np.concatenate([np.asarray(info["hand"], np.float64), np.asarray(info["fingers"], np.float64)], -1)
    grip = np.asarray(info["grip"], np.float64)
    wait = (np.max(np.abs(a[..., :3]), -1) <= move_tol) & (np.sign(a[..., 3]) == np.sign(grip)) & valid
    rest = np.zeros_like(valid)
    rest[1:] = np.max(np.abs(seen_[1:] - seen_[:-1]), -1) < settle_tol
    rest &= valid
    move = valid & ~wait
    restart = np.zeros_like(valid)
    restart[1:] = move[1:] & wait[:-1]
    blind = np.zeros_like(valid)
    blind[1:] = restart[1:] & rest[1:] & rest[:-1]
    longest = 0
    for b in range(valid.shape[1]):
        run = 0
        for w in wait[:, b]:
            run = run + 1 if w else 0
            longest = max(longest, run)
    n = max(int(valid.sum()), 1)
    return {"steps": int(valid.sum()), "wait": float(wait.sum() / n),
            "wait_at_rest": float((wait & rest).sum() / n), "restarts": int(restart.sum()),
            "restarts_from_rest": int(blind.sum()), "longest_wait": int(longest)}


def make_guide(env, holds: str = "count"):
    """The task's scripted expert as an ``envs.rollout.Guide`` that hands each episode over at
    the task's memory decision: from the first step its plan stands at
    ``Task.decision_waypoint`` (the first stage done, ``Task.decision_subgoal`` subgoals met,
    the view no longer telling what comes next). It re-plans every control step; ``holds`` as
    in :func:`make_expert` (pass the hold mode of the demos the policy learned from)."""
    w = env.task.decision_waypoint
    if w is None:
        raise ValueError(f"make_guide: task {env.config.task!r} has no memory decision "
                         f"(Task.decision_waypoint is None)")
    fn, _ = make_expert(env, horizon=1, advance=1, holds=holds)
    return Guide(policy_fn=fn, init_fn=expert_state, ready_fn=lambda state: state["idx"] >= w)
