"""Multi-expert Gemma decoder (openpi / big_vision layout) as pure functions over plain dicts.

Params are openpi's ``PaliGemma/llm`` subtree: ``embedder/input_embedding [V,D0]``,
``layers/...`` stacked on axis 0 (depth L), ``final_norm`` / ``final_norm_1``. Expert ``i``'s
weights carry the suffix ``_i`` (none for expert 0): ``attn/q_einsum_1/w``, ``mlp_1/...``.

Axis names: B batch, T query tokens, S key tokens, D width, N query heads, K kv heads,
G = N/K, H head dim, L depth, E extra (hook) keys.

Numerics follow openpi: RMSNorm statistics, RoPE, attention logits and softmax in float32;
everything else in the compute dtype of the activations (float32 or bfloat16); weights are cast
to the activation dtype at use. The layer loop is unrolled in Python (same code path with and
without a memory hook); the hook, if any, sees pre-RoPE q/k/v of the prefix-only pass.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.config import GemmaConfig

Array = jax.Array
F32 = jnp.float32
BIG_NEG = -2.3819763e38  # masked-logit value used by openpi / gemma
RMS_EPS = 1e-6
ROPE_MAX_WAVELENGTH = 10_000


class HookResult(NamedTuple):
    """What a :class:`KVHook` returns for one layer (see docs/INTERFACES.md)."""

    k: Array                                # [B,S,K,H] pre-RoPE keys used in place of the projection
    v: Array                                # [B,S,K,H]
    extra_k: Array | None = None            # [B,E,K,H] pre-RoPE extra attended keys (concat variant)
    extra_v: Array | None = None            # [B,E,K,H]
    extra_positions: Array | None = None    # [B,E] int32 RoPE positions of the extra keys
    extra_mask: Array | None = None         # [B,E] bool validity of the extra keys
    aux: Any = None                         # returned to the caller in hook_aux[layer]


class KVHook(Protocol):
    """Memory hook called at ``layers`` in the prefix-only pass.

    ``__call__(layer, q [B,S,N,H], k [B,S,K,H], v [B,S,K,H], mask [B,S] bool, positions [B,S] int32)``
    with pre-RoPE, unscaled q and pre-RoPE k/v projections; returns a :class:`HookResult`.
    The returned k/v get RoPE at ``positions`` and go into the prefix cache; extra keys get RoPE
    at ``extra_positions``, are attended (where ``extra_mask``) by the valid prefix tokens of
    that layer only, and are not cached. Shapes/dtypes are checked at trace time.
    """

    layers: tuple[int, ...]

    def __call__(self, layer: int, q: Array, k: Array, v: Array,
                 mask: Array, positions: Array) -> HookResult: ...


def expert_name(base: str, i: int) -> str:
    """openpi naming: expert 0 has no suffix, expert i>0 gets ``_i``."""
    return base if i == 0 else f"{base}_{i}"


# ------------------------------------------------------------------------------------------
# Norms, RoPE, embedding
# ------------------------------------------------------------------------------------------

def _normalize(x: Array) -> Array:
    """``x * rsqrt(mean(x^2) + eps)`` with the statistics in float32; returns float32 [...,D]."""
    var = jnp.mean(jnp.square(x.astype(F32)), axis=-1, keepdims=True)
    return x * jnp.reciprocal(jnp.sqrt(var + RMS_EPS))


def rms_norm(x: Array, scale: Array) -> Array:
    """Gemma RMSNorm: ``normalize(x) * (1 + scale)`` in float32, returned in x's dtype. x [...,D], scale [D]."""
    return (_normalize(x) * (1 + scale.astype(F32))).astype(x.dtype)


def dense(x: Array, p: dict, dtype) -> Array:
    """``x @ kernel + bias`` with inputs and weights cast to ``dtype`` (flax ``nn.Dense(dtype=...)``)."""
    y = jnp.dot(x.astype(dtype), p["kernel"].astype(dtype))
    return y + p["bias"].astype(dtype)


def ada_rms_norm(x: Array, cond: Array, p: dict) -> tuple[Array, Array]:
    """Adaptive RMSNorm (π0.5 action expert).

    Args:
      x: [B,T,D] activations; cond: [B,C] condition; p: ``{"Dense_0": {"kernel": [C,3D], "bias": [3D]}}``.
    Returns:
      (``normalize(x) * (1 + scale) + shift`` in x's dtype [B,T,D], gate [B,1,D] in x's dtype), where
      ``Dense_0(cond)`` (computed in x's dtype) splits into scale, shift, gate.
    """
    modulation = dense(cond, p["Dense_0"], x.dtype)
    scale, shift, gate = jnp.split(modulation[:, None, :], 3, axis=-1)
    return (_normalize(x) * (1 + scale) + shift).astype(x.dtype), gate


def _norm(x: Array, p: dict, cond: Array | None) -> tuple[Array, Array | None]:
    if cond is None:
        if "scale" not in p:
            raise ValueError("norm params have no 'scale' (adaRMS params given but no adarms condition)")
        return rms_norm(x, p["scale"]), None
    if "Dense_0" not in p:
        raise ValueError("an adarms condition was given for an expert whose norms are plain RMSNorm")
    return ada_rms_norm(x, cond, p)


def apply_rope(x: Array, positions: Array, max_wavelength: int = ROPE_MAX_WAVELENGTH) -> Array:
    """Half-split RoPE in float32. x [B,T,N,H], positions [B,T] int -> [B,T,N,H] in x's dtype."""
    h = x.shape[-1]
    freq_exponents = (2.0 / h) * jnp.arange(h // 2, dtype=F32)
    timescale = max_wavelength ** freq_exponents
    radians = positions[..., None] / timescale[None, None, :]
    radians = radians[..., None, :].astype(F32)
    sin, cos = jnp.sin(radians), jnp.cos(radians)
    x1, x2 = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1).astype(x.dtype)


def embed_tokens(llm: dict, tokens: Array, dtype) -> Array:
    """Token embedding ``table[tokens] * sqrt(D)``. tokens [B,T] int -> [B,T,D] in ``dtype``."""
    table = llm["embedder"]["input_embedding"]
    x = table[(tokens,)]
    x = x * jnp.sqrt(table.shape[1]).astype(x.dtype)
    return x.astype(dtype)


# ------------------------------------------------------------------------------------------
# Attention and MLP of one layer
# ------------------------------------------------------------------------------------------

def _project(attn: dict, i: int, x: Array, cfg: GemmaConfig) -> tuple[Array, Array, Array]:
    """q [B,T,N,H], k/v [B,T,K,H] of expert i (pre-RoPE), in x's dtype."""
    dt = x.dtype
    if cfg.num_kv_heads == cfg.num_heads:
        w = attn[expert_name("qkv_einsum", i)]["w"].astype(dt)
        return tuple(jnp.einsum("BSD,3KDH->3BSKH", x, w))
    q = jnp.einsum("BTD,NDH->BTNH", x, attn[expert_name("q_einsum", i)]["w"].astype(dt))
    k, v = jnp.einsum("BSD,2KDH->2BSKH", x, attn[expert_name("kv_einsum", i)]["w"].astype(dt))
    return q, k, v


def _check_hook_array(layer: int, name: str, got: Array, shape: tuple, dtype) -> None:
    if got is None or tuple(got.shape) != tuple(shape) or got.dtype != dtype:
        desc = "None" if got is None else f"{tuple(got.shape)} {got.dtype}"
        raise ValueError(f"kv_hook at layer {layer}: HookResult.{name} must be {tuple(shape)} "
                         f"{jnp.dtype(dtype).name}, got {desc}")


def _apply_hook(hook, layer, q, k, v, mask, positions):
    """Run the hook; validate; return (k, v, extras or None, aux)."""
    res = hook(layer, q, k, v, mask, positions)
    if not isinstance(res, HookResult):
        raise TypeError(f"kv_hook at layer {layer} must return a HookResult, got {type(res).__name__}")
    _check_hook_array(layer, "k", res.k, k.shape, k.dtype)
    _check_hook_array(layer, "v", res.v, v.shape, v.dtype)
    extra_fields = (res.extra_k, res.extra_v, res.extra_positions, res.extra_mask)
    if all(e is None for e in extra_fields):
        return res.k, res.v, None, res.aux
    if any(e is None for e in extra_fields):
        raise ValueError(f"kv_hook at layer {layer}: extra_k, extra_v, extra_positions and extra_mask "
                         "must be given together")
    b, _, kh, h = k.shape
    e = res.extra_k.shape[1] if res.extra_k.ndim == 4 else -1
    _check_hook_array(layer, "extra_k", res.extra_k, (b, e, kh, h), k.dtype)
    _check_hook_array(layer, "extra_v", res.extra_v, (b, e, kh, h), v.dtype)
    _check_hook_array(layer, "extra_positions", res.extra_positions, (b, e), jnp.int32)
    _check_hook_array(layer, "extra_mask", res.extra_mask, (b, e), jnp.bool_)
    return res.k, res.v, (res.extra_k, res.extra_v, res.extra_positions, res.extra_mask), res.aux


def attention(attn: dict, configs: Sequence[GemmaConfig], xs: Sequence[Array | None], positions: Array,
              attn_mask: Array, kv_cache: tuple[Array, Array] | None, *, layer: int = 0,
              kv_hook: KVHook | None = None, token_mask: Array | None = None):
    """Shared self-attention of the experts present in ``xs``.

    Args:
      xs: per expert [B,T_i,D_i] or None; tokens are concatenated in expert order (T = sum T_i).
      positions: [B,T] int32. attn_mask: [B,T,S] bool with S = P + T (cache) or T.
      kv_cache: (k [B,P,K,H] with RoPE, v [B,P,K,H]) of earlier tokens, or None.
      kv_hook / token_mask [B,T]: memory hook (only when the hook is active at ``layer``).
    Returns:
      (per-expert outputs [B,T_i,D_i] or None, (k [B,T,K,H] RoPE'd, v [B,T,K,H]) of the new
      tokens, hook aux or None).
    """
    cfg0 = configs[0]
    dtype = next(x.dtype for x in xs if x is not None)
    qkvs = [_project(attn, i, x, cfg) for i, (x, cfg) in enumerate(zip(xs, configs)) if x is not None]
    q, k, v = (jnp.concatenate(y, axis=1) for y in zip(*qkvs))

    extras, aux = None, None
    if kv_hook is not None:
        k, v, extras, aux = _apply_hook(kv_hook, layer, q, k, v, token_mask, positions)
        # Keep XLA from fusing the hook's select into RoPE / attention: fused, the unchanged
        # tokens can round differently (1 ulp, seen with jax 0.12.1 on CPU) and an empty memory
        # would no longer give the memoryless computation bit for bit (DESIGN.md).
        k, v = jax.lax.optimization_barrier((k, v))

    q = apply_rope(q, positions)
    q = q * cfg0.head_dim ** -0.5
    k = apply_rope(k, positions)
    new_kv = (k, v)

    if kv_cache is not None:
        k = jnp.concatenate([kv_cache[0].astype(dtype), k], axis=1)
        v = jnp.concatenate([kv_cache[1].astype(dtype), v], axis=1)
    if extras is not None:
        ek, ev, epos, emask = extras
        k = jnp.concatenate([k, apply_rope(ek, epos)], axis=1)
        v = jnp.concatenate([v, ev], axis=1)
        extra_attn = emask[:, None, :] & token_mask[:, :, None]
        attn_mask = jnp.concatenate([attn_mask, extra_attn], axis=-1)

    b, t = q.shape[:2]
    if attn_mask.shape != (b, t, k.shape[1]):
        raise ValueError(f"attention mask has shape {attn_mask.shape}, expected {(b, t, k.shape[1])} "
                         f"for {t} queries and {k.shape[1]} keys")
    q = q.reshape(b, t, cfg0.num_kv_heads, cfg0.num_heads // cfg0.num_kv_heads, cfg0.head_dim)
    logits = jnp.einsum("BTKGH,BSKH->BKGTS", q, k, preferred_element_type=F32)
    logits = jnp.where(attn_mask[:, None, None, :, :], logits, BIG_NEG)
    probs = jax.nn.softmax(logits, axis=-1).astype(dtype)
    enc = jnp.einsum("BKGTS,BSKH->BTKGH", probs, v).reshape(b, t, cfg0.num_heads, cfg0.head_dim)

    out, start = [], 0
    for i, x in enumerate(xs):
        if x is None:
            out.append(None)
            continue
        end = start + x.shape[1]
        w = attn[expert_name("attn_vec_einsum", i)]["w"].astype(dtype)
        out.append(jnp.einsum("BTNH,NHD->BTD", enc[:, start:end], w))
        start = end
    return out, new_kv, aux


def feed_forward(p: dict, x: Array) -> Array:
    """Gated GELU (tanh) MLP. x [B,T,D]; gating_einsum [2,D,F], linear [F,D] -> [B,T,D]."""
    w = p["gating_einsum"].astype(x.dtype)
    act = jax.nn.gelu(jnp.dot(x, w[0]), approximate=True) * jnp.dot(x, w[1])
    return jnp.dot(act, p["linear"].astype(x.dtype))


def _gated_residual(x, y, gate):
    return x + y if gate is None else x + y * gate


def block(lp: dict, configs, xs, positions, attn_mask, adarms_cond, kv_cache, *, layer=0,
          kv_hook=None, token_mask=None):
    """One decoder layer for all present experts. lp: this layer's params (depth axis removed)."""
    pre, gates = [], []
    for i, x in enumerate(xs):
        y, g = (None, None) if x is None else _norm(x, lp[expert_name("pre_attention_norm", i)], adarms_cond[i])
        pre.append(y)
        gates.append(g)
    post, new_kv, aux = attention(lp["attn"], configs, pre, positions, attn_mask, kv_cache,
                                  layer=layer, kv_hook=kv_hook, token_mask=token_mask)
    xs = [None if x is None else _gated_residual(x, y, g) for x, y, g in zip(xs, post, gates)]
    out = []
    for i, x in enumerate(xs):
        if x is None:
            out.append(None)
            continue
        y, g = _norm(x, lp[expert_name("pre_ffw_norm", i)], adarms_cond[i])
        y = feed_forward(lp[expert_name("mlp", i)], y)
        out.append(_gated_residual(x, y, g))
    return out, new_kv, aux


def decoder(llm: dict, configs: Sequence[GemmaConfig], xs: Sequence[Array | None], positions: Array,
            attn_mask: Array, adarms_cond: Sequence[Array | None] | None = None, *, dtype=F32,
            kv_cache: tuple[Array, Array] | None = None, kv_hook: KVHook | None = None,
            token_mask: Array | None = None):
    """The multi-expert decoder.

    Args:
      llm: ``PaliGemma/llm`` params. configs: one GemmaConfig per expert.
      xs: per expert [B,T_i,D_i] token embeddings or None (expert not run).
      positions: [B,T] int32 RoPE positions of the present tokens (concatenated in expert order).
      attn_mask: [B,T,P+T] (with ``kv_cache``) or [B,T,T] bool.
      adarms_cond: per expert [B,D_i] adaRMS condition or None (plain RMSNorm).
      dtype: compute dtype (inputs are cast to it).
      kv_cache: (k [L,B,P,K,H] RoPE'd, v [L,B,P,K,H]) of the prefix, or None.
      kv_hook: memory hook, only for the prefix-only pass (xs = [x, None], no kv_cache);
        ``token_mask`` [B,T] bool (prefix validity) is then required.
    Returns:
      (final-normed outputs per expert [B,T_i,D_i] or None, (k [L,B,T,K,H], v [L,B,T,K,H]) of the
      present tokens, ``{layer: aux}`` of the hook).
    """
    depth = configs[0].depth
    if adarms_cond is None:
        adarms_cond = [None] * len(configs)
    if kv_hook is not None:
        if kv_cache is not None or any(x is not None for x in xs[1:]):
            raise ValueError("kv_hook is only allowed in the prefix-only pass (no kv_cache, expert 0 only)")
        if token_mask is None:
            raise ValueError("kv_hook needs token_mask [B,T] (the prefix validity)")
        hook_layers = tuple(kv_hook.layers)
        bad = [l for l in hook_layers if not (isinstance(l, (int, np.integer)) and 0 <= l < depth)]
        if bad:
            raise ValueError(f"kv_hook.layers {hook_layers} has entries {bad} outside [0, {depth})")
    else:
        hook_layers = ()
    xs = [None if x is None else x.astype(dtype) for x in xs]
    ks, vs, aux_all = [], [], {}
    for layer in range(depth):
        lp = jax.tree.map(lambda a, l=layer: a[l], llm["layers"])
        cache_l = None if kv_cache is None else (kv_cache[0][layer], kv_cache[1][layer])
        hook = kv_hook if layer in hook_layers else None
        xs, (k, v), aux = block(lp, configs, xs, positions, attn_mask, adarms_cond, cache_l,
                                layer=layer, kv_hook=hook, token_mask=token_mask)
        ks.append(k)
        vs.append(v)
        if hook is not None:
            aux_all[layer] = aux
    outs = [None if x is None else _norm(x, llm[expert_name("final_norm", i)], adarms_cond[i])[0]
            for i, x in enumerate(xs)]
    return outs, (jnp.stack(ks), jnp.stack(vs)), aux_all


# ------------------------------------------------------------------------------------------
# Parameter init (openpi's tree; values non-degenerate random, see init_decoder_params)
# ------------------------------------------------------------------------------------------

def _normal(rng, shape, fan_in: int | None, std: float = 1.0):
    s = std if fan_in is None else std / np.sqrt(fan_in)
    return (s * jax.random.normal(rng, shape, F32)).astype(F32)


def init_decoder_params(rng, configs: Sequence[GemmaConfig], use_adarms: Sequence[bool],
                        vocab_size: int) -> dict:
    """``PaliGemma/llm`` params with openpi's names and shapes (layers stacked on axis 0).

    Values: weights N(0, 1/fan_in); norm scales and adaRMS biases 0.1·N(0,1); adaRMS kernels
    N(0,1)/fan_in. (openpi zero-initialises adaRMS and norm scales, which makes the condition
    inert; ours is random so every input matters in tests.) adaRMS condition width = expert width.
    """
    depth = configs[0].depth
    keys = iter(jax.random.split(rng, 64))
    out: dict = {"embedder": {"input_embedding": _normal(next(keys), (vocab_size, configs[0].width), None)}}
    layers: dict = {"attn": {}}
    for i, c in enumerate(configs):
        d, n, kh, h = c.width, c.num_heads, c.num_kv_heads, c.head_dim
        attn = layers["attn"]
        if kh == n:
            attn[expert_name("qkv_einsum", i)] = {"w": _normal(next(keys), (depth, 3, n, d, h), d)}
        else:
            attn[expert_name("q_einsum", i)] = {"w": _normal(next(keys), (depth, n, d, h), d)}
            attn[expert_name("kv_einsum", i)] = {"w": _normal(next(keys), (depth, 2, kh, d, h), d)}
        attn[expert_name("attn_vec_einsum", i)] = {"w": _normal(next(keys), (depth, n, h, d), n * h)}
        layers[expert_name("mlp", i)] = {
            "gating_einsum": _normal(next(keys), (depth, 2, d, c.mlp_dim), d),
            "linear": _normal(next(keys), (depth, c.mlp_dim, d), c.mlp_dim),
        }
        for norm in ("pre_attention_norm", "pre_ffw_norm"):
            layers[expert_name(norm, i)] = _init_norm(next(keys), (depth,), d, use_adarms[i])
        out[expert_name("final_norm", i)] = _init_norm(next(keys), (), d, use_adarms[i])
    out["layers"] = layers
    return out


def _init_norm(rng, lead: tuple, width: int, adarms: bool) -> dict:
    k1, k2 = jax.random.split(rng)
    if not adarms:
        return {"scale": _normal(k1, lead + (width,), None, 0.1)}
    return {"Dense_0": {"kernel": _normal(k1, lead + (width, 3 * width), width, 1.0 / np.sqrt(width)),
                        "bias": _normal(k2, lead + (3 * width,), None, 0.1)}}
