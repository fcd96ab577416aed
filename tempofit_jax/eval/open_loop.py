"""Open-loop imitation check: does the policy reproduce the expert's actions on expert frames?

Closed-loop success mixes imitation error with compounding drift and with the tasks' memory
demands; this check isolates the first. On frames of fresh expert episodes (seeds the policy was
not trained on) it reports, per task:

* ``flow_loss``: the flow-matching loss of the params on those frames (the training objective,
  mean over ``noise_draws`` draws of noise and time);
* ``action_mae``: mean |sampled action - expert action| (env units) over the first
  ``replan_every`` actions of each chunk (the ones a rollout executes), per action dim;
* ``mean_action_mae``: the same for the constant predictor "the task's mean expert action",
  the scale a useful policy must beat.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.models import pi0
from tempofit_jax.train.data import FrameData, gather_frames
from tempofit_jax.train.step import pi0_loss_fn


def open_loop_report(bundle, data: FrameData, task_names, *, params=None, frames_per_task: int = 64,
                     replan_every: int = 5, noise_draws: int = 4, num_flow_steps: int = 10,
                     seed: int = 0) -> dict:
    """{task: {"frames", "flow_loss", "action_mae" [Da], "mean_action_mae" [Da]}} on up to
    ``frames_per_task`` evenly spaced frames of each task in ``data`` (``data.task`` indexes
    ``task_names``). ``params``: defaults to the bundle's."""
    params = bundle.params if params is None else params
    model, adapter = bundle.model, bundle.adapter
    horizon = model.action_horizon
    if not 1 <= replan_every <= horizon:
        raise ValueError(f"open_loop_report: replan_every must be in [1, {horizon}], got {replan_every}")
    loss_fn = jax.jit(pi0_loss_fn(model))

    @jax.jit
    def sample(p, key, obs):
        noise = jax.random.normal(key, (obs.state.shape[0], horizon, model.action_dim))
        return adapter.actions_to_env(pi0.sample_actions(p, model, obs, noise, num_steps=num_flow_steps))

    dev = jax.tree.map(jnp.asarray, data)
    task_of = np.asarray(data.task)
    all_actions = np.asarray(data.actions, np.float64)
    out = {}
    for ti, name in enumerate(task_names):
        rows = np.flatnonzero(task_of == ti)
        if rows.size == 0:
            continue
        idx = rows[np.linspace(0, rows.size - 1, min(frames_per_task, rows.size)).round().astype(int)]
        fr = gather_frames(dev, jnp.asarray(idx), horizon)
        batch = adapter.train_batch(fr)
        key = jax.random.fold_in(jax.random.key(seed), ti)
        losses = [float(loss_fn(params, jax.random.fold_in(key, i), batch)) for i in range(noise_draws)]
        act = np.asarray(sample(params, jax.random.fold_in(key, 10_000), batch["obs"]), np.float64)
        exp = np.asarray(fr["actions"], np.float64)
        mean_act = all_actions[rows].mean(0)
        k = slice(0, replan_every)
        out[name] = {
            "frames": int(idx.size),
            "flow_loss": float(np.mean(losses)),
            "action_mae": np.abs(act[:, k] - exp[:, k]).mean((0, 1)).tolist(),
            "mean_action_mae": np.abs(mean_act - exp[:, k]).mean((0, 1)).tolist(),
        }
    return out


def markdown(report: dict) -> str:
    """The report as a markdown table (MAE averaged over action dims)."""
    lines = ["| task | frames | flow loss | action MAE | MAE of the mean action |", "|---|---|---|---|---|"]
    for t, r in report.items():
        lines.append(f"| {t} | {r['frames']} | {r['flow_loss']:.4f} | {np.mean(r['action_mae']):.4f} | "
                     f"{np.mean(r['mean_action_mae']):.4f} |")
    return "\n".join(lines)
