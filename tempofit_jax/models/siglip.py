"""SigLIP ViT image encoder (big_vision / openpi ``siglip.Module``, ``pool_type="none"``).

Params are openpi's ``PaliGemma/img`` subtree: ``embedding`` (conv ``[p,p,3,W]`` + bias),
``pos_embedding [1,N,W]``, ``Transformer/encoderblock/...`` stacked on axis 0 (depth),
``Transformer/encoder_norm``, ``head`` (Dense W -> LM width D).

Numerics: patch embedding and position embedding in float32, then the compute dtype; LayerNorm
statistics in float32 (flax's fast variance ``E[x²]-E[x]²``); softmax in the compute dtype
(as flax's ``MultiHeadDotProductAttention``); GELU with the tanh approximation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.config import SigLIPConfig

Array = jax.Array
F32 = jnp.float32
LN_EPS = 1e-6


def layer_norm(x: Array, p: dict, dtype) -> Array:
    """flax ``nn.LayerNorm(dtype=dtype)``: float32 stats, ``(x-μ)·(rsqrt(σ²+ε)·scale) + bias``. x [...,W]."""
    xf = x.astype(F32)
    mu = jnp.mean(xf, axis=-1, keepdims=True)
    mu2 = jnp.mean(jnp.square(xf), axis=-1, keepdims=True)
    var = jnp.maximum(0.0, mu2 - jnp.square(mu))
    mul = jax.lax.rsqrt(var + LN_EPS) * p["scale"].astype(F32)
    y = (x - mu) * mul + p["bias"].astype(F32)
    return y.astype(dtype)


def _dense_general(x: Array, p: dict, eqn: str, dtype) -> Array:
    return jnp.einsum(eqn, x.astype(dtype), p["kernel"].astype(dtype)) + p["bias"].astype(dtype)


def self_attention(x: Array, p: dict, dtype) -> Array:
    """Multi-head self-attention, x [B,N,W] -> [B,N,W] (query/key/value/out DenseGeneral)."""
    q = _dense_general(x, p["query"], "BNW,WHD->BNHD", dtype)
    k = _dense_general(x, p["key"], "BNW,WHD->BNHD", dtype)
    v = _dense_general(x, p["value"], "BNW,WHD->BNHD", dtype)
    q = q / jnp.sqrt(q.shape[-1]).astype(dtype)
    w = jax.nn.softmax(jnp.einsum("BQHD,BKHD->BHQK", q, k), axis=-1).astype(dtype)
    o = jnp.einsum("BHQK,BKHD->BQHD", w, v)
    return _dense_general(o, p["out"], "BNHD,HDW->BNW", dtype)


def mlp(x: Array, p: dict, dtype) -> Array:
    """Dense -> GELU(tanh) -> Dense, x [B,N,W] -> [B,N,W]."""
    h = jax.nn.gelu(_dense_general(x, p["Dense_0"], "BNW,WF->BNF", dtype), approximate=True)
    return _dense_general(h, p["Dense_1"], "BNF,FW->BNW", dtype)


def encoder_block(x: Array, p: dict, dtype) -> Array:
    """Pre-LN transformer block (``encoderblock`` params of one layer)."""
    x = x + self_attention(layer_norm(x, p["LayerNorm_0"], dtype), p["MultiHeadDotProductAttention_0"], dtype)
    return x + mlp(layer_norm(x, p["LayerNorm_1"], dtype), p["MlpBlock_0"], dtype)


def encode(img: dict, cfg: SigLIPConfig, images: Array, *, dtype=F32) -> Array:
    """Image tokens. images [B,H,W,3] in [-1,1] (H = W = cfg.image_size) -> [B,N,D] in ``dtype``.

    N = (image_size / patch_size)², patches row-major; D is the ``head`` output width.
    """
    b, h, w, c = images.shape
    if (h, w, c) != (cfg.image_size, cfg.image_size, 3):
        raise ValueError(f"siglip.encode: images must be [B,{cfg.image_size},{cfg.image_size},3], "
                         f"got {tuple(images.shape)}")
    x = jax.lax.conv_general_dilated(
        images.astype(F32), img["embedding"]["kernel"].astype(F32),
        window_strides=(cfg.patch_size, cfg.patch_size), padding="VALID",
        dimension_numbers=("NHWC", "HWIO", "NHWC"))
    x = x + img["embedding"]["bias"].astype(F32)
    x = x.reshape(b, -1, cfg.width)
    x = (x + img["pos_embedding"].astype(F32)).astype(dtype)

    def body(carry, lp):
        return encoder_block(carry, lp, dtype), None

    x, _ = jax.lax.scan(body, x, img["Transformer"]["encoderblock"])
    x = layer_norm(x, img["Transformer"]["encoder_norm"], dtype)
    return jnp.dot(x, img["head"]["kernel"].astype(dtype)) + img["head"]["bias"].astype(dtype)


def init_siglip_params(rng, cfg: SigLIPConfig, out_width: int) -> dict:
    """``PaliGemma/img`` params with openpi's names and shapes; random non-degenerate values
    (weights N(0,1/fan_in), LN scales 1 + 0.1·N, biases 0.1·N; openpi zero-inits the head)."""
    w, f, nh, hd, p, d = cfg.width, cfg.mlp_dim, cfg.num_heads, cfg.head_dim, cfg.patch_size, cfg.depth
    keys = iter(jax.random.split(rng, 32))

    def normal(shape, fan_in=None, std=1.0):
        s = std if fan_in is None else std / np.sqrt(fan_in)
        return s * jax.random.normal(next(keys), shape, F32)

    def ln(lead):
        return {"scale": 1.0 + normal(lead + (w,), None, 0.1), "bias": normal(lead + (w,), None, 0.1)}

    def proj(shape_k, shape_b, fan_in):
        return {"kernel": normal(shape_k, fan_in), "bias": normal(shape_b, None, 0.1)}

    block = {
        "LayerNorm_0": ln((d,)),
        "LayerNorm_1": ln((d,)),
        "MlpBlock_0": {"Dense_0": proj((d, w, f), (d, f), w), "Dense_1": proj((d, f, w), (d, w), f)},
        "MultiHeadDotProductAttention_0": {
            **{name: proj((d, w, nh, hd), (d, nh, hd), w) for name in ("query", "key", "value")},
            "out": proj((d, nh, hd, w), (d, w), w),
        },
    }
    return {
        "embedding": proj((p, p, 3, w), (w,), p * p * 3),
        "pos_embedding": normal((1, cfg.num_patches, w), None, 1.0 / np.sqrt(w)),
        "Transformer": {"encoderblock": block, "encoder_norm": ln(())},
        "head": proj((w, out_width), (out_width,), w),
    }
