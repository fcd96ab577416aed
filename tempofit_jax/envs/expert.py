"""Scripted experts as rollout policies: waypoint following from privileged state.

``make_expert(env, horizon, advance)`` returns ``(policy_fn, init_state)`` with
``policy_fn(state, obs_batch) -> (actions [B, horizon, 4], state)``. The expert reads
``obs_batch["info"]`` (privileged; ``rollout(..., privileged=True)`` adds it), recomputes its
waypoint plan from the current object positions, and simulates its own target integrator
``horizon`` steps ahead (straight lines between waypoints, the largest axis at full speed);
its state (waypoint index and hold counter, int32 [B]) advances by the
``advance`` steps that the rollout executes (= ``replan_every``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tempofit_jax.envs import scene as S

REACH_TOL = 1e-5


def expert_state(batch_size: int) -> dict:
    """Initial expert state: {"idx", "count"} int32 [B]."""
    return {"idx": jnp.zeros((batch_size,), jnp.int32), "count": jnp.zeros((batch_size,), jnp.int32)}


def _plan_one(task, max_delta, horizon, advance, resync, info, idx, count):
    if resync:
        idx, count = task.resync(info, idx, count)
    pos, grip, hold = task.waypoints(info)
    n = pos.shape[0]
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
        adv = reached & (count > hold[j]) & ~done
        idx = jnp.where(adv, idx + 1, idx)
        count = jnp.where(adv, 0, count)
        action = jnp.concatenate([delta, g[None]])
        return (new_target, idx, count), (action, idx, count)

    _, (actions, idxs, counts) = jax.lax.scan(tick, (info["target"], idx, count), None,
                                              length=horizon)
    return actions, idxs[advance - 1], counts[advance - 1]


def make_expert(env, horizon: int = 5, advance: int | None = None, resync: bool = False):
    """The task's scripted expert as a rollout policy. Returns (policy_fn, init_state_fn).

    ``resync``: before each plan, move the expert's plan position to where the state says it
    is (``Task.resync``; for labelling states a learner drove to). A no-op on the expert's own
    episodes; tasks without phase inference keep their index."""
    advance = horizon if advance is None else advance
    if not 1 <= advance <= horizon:
        raise ValueError(f"make_expert: need 1 <= advance <= horizon, got {advance}, {horizon}")
    task, max_delta = env.task, env.config.max_delta

    def policy_fn(state, obs):
        if "info" not in obs:
            raise ValueError("expert policy needs obs['info'] (call rollout(..., privileged=True))")
        actions, idx, count = jax.vmap(
            lambda inf, i, c: _plan_one(task, max_delta, horizon, advance, resync, inf, i, c)
        )(obs["info"], state["idx"], state["count"])
        return actions, {"idx": idx, "count": count}

    def reset_fn(state, done_mask):
        return jax.tree.map(lambda x: jnp.where(done_mask, 0, x), state)

    return policy_fn, reset_fn
