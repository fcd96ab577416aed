"""``TrainState``: everything a resumed run needs, as one immutable pytree."""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import optax


@flax.struct.dataclass
class TrainState:
    """step: int32 scalar (optimizer updates done); params / ema_params: the model's plain
    param dict (float32) and its exponential moving average; opt_state: optax state."""

    step: jax.Array
    params: dict
    ema_params: dict
    opt_state: optax.OptState


def init_train_state(params: dict, tx: optax.GradientTransformation) -> TrainState:
    """A fresh state at step 0; the EMA starts at the initial params (a copy, not an alias)."""
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        ema_params=jax.tree.map(jnp.copy, params),
        opt_state=tx.init(params),
    )


def ema_update(ema: dict, params: dict, decay: float) -> dict:
    """ema <- decay * ema + (1 - decay) * params, leaf by leaf."""
    return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, ema, params)
