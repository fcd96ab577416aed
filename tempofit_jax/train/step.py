"""The jitted train step: loss + grads, clipped AdamW update, EMA update.

``loss_fn(params, rng, batch) -> scalar`` is whatever model loss the run trains; for π0.5 it is
the mean of ``pi0.compute_loss`` over batch and horizon (:func:`pi0_loss_fn`).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax

from tempofit_jax.train.state import TrainState, ema_update

LossFn = Callable[[dict, jax.Array, dict], jax.Array]


def pi0_loss_fn(model_config) -> LossFn:
    """Flow-matching loss of the π0 / π0.5 model: mean over [B, AH] of ``compute_loss``.

    batch: {"obs": Observation, "actions": [B, AH, AD] normalized, padded}.
    """
    from tempofit_jax.models import pi0

    def loss_fn(params, rng, batch):
        return jnp.mean(pi0.compute_loss(params, model_config, rng, batch["obs"], batch["actions"]))

    return loss_fn


def ema_decay_at(step, ema_decay: float, warmup: bool):
    """The EMA decay used at ``step`` (0-based): ``min(decay, (1 + t) / (10 + t))`` with warm-up."""
    if not warmup:
        return jnp.asarray(ema_decay, jnp.float32)
    t = jnp.asarray(step, jnp.float32)
    return jnp.minimum(jnp.float32(ema_decay), (1.0 + t) / (10.0 + t))


def make_train_step(loss_fn: LossFn, tx: optax.GradientTransformation, ema_decay: float, lr_schedule=None, *,
                    ema_warmup: bool = False):
    """Return ``step(state, batch, rng) -> (state', metrics)``, jitted, donating ``state``.

    The step's RNG is ``fold_in(rng, state.step)``, so a resumed run draws the same noise as an
    uninterrupted one. metrics: loss, grad_norm (before clipping), param_norm, lr (all scalars).
    """
    if not 0.0 <= ema_decay < 1.0:
        raise ValueError(f"make_train_step: ema_decay must be in [0, 1), got {ema_decay}")

    def step(state: TrainState, batch, rng):
        key = jax.random.fold_in(rng, state.step)
        loss, grads = jax.value_and_grad(loss_fn)(state.params, key, batch)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        new = state.replace(
            step=state.step + 1, params=params, opt_state=opt_state,
            ema_params=ema_update(state.ema_params, params, ema_decay_at(state.step, ema_decay, ema_warmup)),
        )
        metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), "param_norm": optax.tree.norm(params)}
        if lr_schedule is not None:
            metrics["lr"] = jnp.asarray(lr_schedule(state.step), jnp.float32)
        return new, metrics

    return jax.jit(step, donate_argnums=(0,))
