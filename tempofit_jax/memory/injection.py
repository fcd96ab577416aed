"""TempoFit injection: residual loading (with optional norm preservation) and concatenation.

Shapes: B episodes, S current prefix tokens, K KV heads, H head dim. ``apply [B, S] bool``
marks the tokens that receive history: valid current tokens of episodes that have at least one
valid history token (:func:`injection_mask`). Everywhere else the current K/V are returned
*unchanged* (selected with ``jnp.where``, never recomputed), so an empty memory gives the
memoryless computation bit for bit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from tempofit_jax.memory.checks import check_array

Array = jax.Array


def injection_mask(token_mask: Array, has_history: Array) -> Array:
    """[B, S] bool: current token is valid and its episode has history (``[B,S]`` & ``[B]``)."""
    check_array("injection_mask: token_mask", token_mask, (None, None), jnp.bool_)
    check_array("injection_mask: has_history", has_history, token_mask.shape[:1], jnp.bool_)
    return token_mask & has_history[:, None]


def residual_load(
    x: Array, ctx: Array, apply: Array, *, preserve_norm: bool = True, epsilon: float = 1e-6,
    gain: float | Array = 1.0,
) -> Array:
    """``x~ = x + γ·ctx``, optionally rescaled per token and head to the original L2 norm.

    With ``preserve_norm``: ``x~ ← x~ · ‖x‖ / max(‖x~‖, ε)``, norms over the head dim H, so
    each (token, head) vector of the result has the norm of the current one.

    Args:
      x: [B, S, K, H] current pre-RoPE keys or values.
      ctx: [B, S, K, H] retrieved context (``k_ctx`` or ``v_ctx``).
      apply: [B, S] bool, where to inject; elsewhere ``x`` is returned untouched.
      preserve_norm: rescale to ``‖x‖`` (the paper's norm-preserving residual loading): a
        bool, or a bool [B] array choosing per episode (the ``MemoryKnobs`` sweep).
      epsilon: ε of ``max(‖x~‖, ε)``.
      gain: γ >= 0 (``TempoFitConfig.gain``; 1 = the paper, 0 = placebo): a float, or a
        float32 [B] array, one γ per episode (the ``MemoryKnobs`` sweep). Where γ = 0 the
        rescale factor is 1 by construction, so the result is ``x`` bit for bit on any backend.

    Returns:
      [B, S, K, H] in the dtype of ``x``.
    """
    check_array("residual_load: x", x, (None, None, None, None), kind="float")
    check_array("residual_load: ctx", ctx, x.shape, kind="float")
    check_array("residual_load: apply", apply, x.shape[:2], jnp.bool_)
    xf = x.astype(jnp.float32)
    if getattr(gain, "ndim", 0) >= 1:
        check_array("residual_load: gain", gain, x.shape[:1], jnp.float32)
        gain = gain[:, None, None, None]
    elif not isinstance(gain, jax.Array):
        gain = float(gain)
        if not gain >= 0:  # also refuses NaN
            raise ValueError(f"residual_load: gain must be >= 0, got {gain}")
    fused = xf + gain * ctx.astype(jnp.float32)
    per_episode = getattr(preserve_norm, "ndim", 0) >= 1
    if not per_episode:
        preserve_norm = bool(preserve_norm)
    else:
        check_array("residual_load: preserve_norm", preserve_norm, x.shape[:1], jnp.bool_)
    if per_episode or preserve_norm:
        n_x = jnp.linalg.norm(xf, axis=-1, keepdims=True)
        n_f = jnp.linalg.norm(fused, axis=-1, keepdims=True)
        scale = n_x / jnp.maximum(n_f, jnp.float32(epsilon))
        # γ = 0: fused is x itself, and its scale is 1 by construction, not by two reductions
        # of the same values rounding alike (which XLA does not promise across fusions: on the
        # GPU they did not, session 36's placebo)
        scale = jnp.where(jnp.asarray(gain) == 0, jnp.float32(1.0), scale)
        normed = fused * scale
        fused = jnp.where(preserve_norm[:, None, None, None], normed, fused) if per_episode else normed
    return jnp.where(apply[:, :, None, None], fused.astype(x.dtype), x)


def concat_context(
    k_ctx: Array, v_ctx: Array, positions: Array, apply: Array
) -> tuple[Array, Array, Array, Array]:
    """Concatenation variant: the retrieved context as extra attended tokens.

    Each current token s contributes one extra key/value pair ``(k_ctx[s], v_ctx[s])`` placed
    at its own RoPE position ``positions[s]`` (so E = S), valid where ``apply[s]``. The current
    K/V stay unchanged; the model appends these to the layer's attended keys.

    Args:
      k_ctx, v_ctx: [B, S, K, H]; positions: [B, S] int; apply: [B, S] bool.

    Returns:
      ``(extra_k [B,S,K,H], extra_v [B,S,K,H], extra_positions [B,S] int32, extra_mask [B,S] bool)``.
    """
    check_array("concat_context: k_ctx", k_ctx, (None, None, None, None), kind="float")
    check_array("concat_context: v_ctx", v_ctx, k_ctx.shape, kind="float")
    check_array("concat_context: positions", positions, k_ctx.shape[:2], kind="int")
    check_array("concat_context: apply", apply, k_ctx.shape[:2], jnp.bool_)
    zero = jnp.zeros((), k_ctx.dtype)
    sel = apply[:, :, None, None]
    return (
        jnp.where(sel, k_ctx, zero),
        jnp.where(sel, v_ctx, zero),
        positions.astype(jnp.int32),
        apply,
    )
