"""Shared by the expert tests: replay the expert's planner one step at a time on recorded states."""

import jax
import numpy as np

from tempofit_jax.envs.expert import _plan_one, expert_state, seen


def replay_expert_plan(env, res, holds: str = "count", plan_index: list | None = None) -> int:
    """Re-plan every recorded step of ``res`` (a privileged, recorded expert rollout of ``env``)
    with a one-step planner, threading the plan position and the view one step back, and
    assert that it reproduces every recorded action of the live episodes (up to float rounding
    of targets at a held waypoint). Returns how often ``Task.resync`` would have moved the plan
    position on the way (0: resync is a fixed point of the expert's own episodes).
    ``plan_index``: a list that receives, per replayed step, the plan position (waypoint index,
    int [B]) the expert stood at before that step's action."""
    task = env.task
    plan1 = lambda inf, i, c, p, k: _plan_one(task, env.config.max_delta, 1, 1, False, inf, i, c, holds, p, k)

    @jax.jit
    def step(info, idx, count, prev, calm):  # one dispatch per recorded step
        i2, c2 = jax.vmap(task.resync)(info, idx, count)
        a, idx2, count2, calm2 = jax.vmap(plan1)(info, idx, count, prev, calm)
        moved = (i2 != idx) | (c2 != count)
        return moved, a[:, 0], idx2, count2, calm2, jax.vmap(seen)(info)

    state = expert_state(res.actions.shape[1])
    idx, count, prev, calm = state["idx"], state["count"], state["prev"], state["calm"]
    moved = 0
    for t in range(res.actions.shape[0]):
        live = ~np.asarray(res.done[t])
        if not live.any():
            break
        info = jax.tree.map(lambda x: np.asarray(x[t]), res.info)
        if plan_index is not None:
            plan_index.append(np.asarray(idx))
        mv, a, idx, count, calm, prev = step(info, idx, count, prev, calm)
        moved += int(np.asarray(mv)[live].sum())
        np.testing.assert_allclose(np.asarray(a)[live], res.actions[t][live], atol=1e-3,
                                   err_msg=f"replayed plan differs at step {t}")
    return moved
