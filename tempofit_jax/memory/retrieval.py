"""TempoFit retrieval: key-to-key (the paper) and query-to-key (ablation), with FGTB.

Notation (shared/TEMPOFIT.md): B episodes, S prefix tokens per frame, C memory slots, K KV
heads, N = K·G query heads, H head dim. For one memory layer the history is the C·S stored
tokens ``k_hist, v_hist [B, C, S, K, H]`` with validity ``hist_mask [B, C, S]``.

For current probe vectors ``p`` (keys for KK, queries for QK), per episode b, KV head h and
current token s:

    A[s, (c, u)] = p[s]·k_hist[c, u] / sqrt(H) + Bias[h, c]     (valid history tokens only)
    W[s, :]      = softmax over all valid (c, u)
    K_ctx[s]     = Σ W[s, (c, u)] k_hist[c, u],   V_ctx[s] = Σ W[s, (c, u)] v_hist[c, u]

Invalid history tokens (empty slots, padded prompt tokens, masked cameras, cleared episodes)
get weight exactly 0, not a small number. An episode with no valid history token gets W = 0
and K_ctx = V_ctx = 0, and ``has_history`` False so that injection leaves its K/V untouched.
All logits, softmax and read-out accumulate in float32.

Two implementations give the same result (up to float32 rounding): ``impl="dense"`` forms the
whole weight map ``[B, K, G, S, C, S_h]`` (what :func:`retrieval_weights` returns, e.g. for the
memory probe); ``impl="online"`` visits the C slots one at a time with a running max and sum
(the online softmax of flash attention), reads each slot's keys and values out as it goes and
divides by the sum at the end, so it never holds more than one slot's ``[B, K, G, S, S_h]`` logits: at
π0.5 size and B = 64 the dense map is 1.9 GB per memory layer, one slot's 240 MB.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.memory.checks import check_array, check_positive_int

Array = jax.Array


def alibi_slopes(n_heads: int) -> np.ndarray:
    """ALiBi head-wise slopes ``m_h = 2^(-8 h / n)`` for h = 1..n, float32 ``[n]``.

    This is the geometric schedule ``2^(-8/n), 2^(-16/n), …, 2^(-8)`` of Press et al. (2022),
    used as written for any n (for n = 1, Gemma's single KV head, m = 2^-8).
    """
    n = check_positive_int("alibi_slopes: n_heads", n_heads)
    return np.exp2(-8.0 * np.arange(1, n + 1, dtype=np.float64) / n).astype(np.float32)


def fgtb_bias(t: Array, tau: Array, slopes: Array, beta, alpha_s: float) -> Array:
    """Frame-Gap Temporal Bias ``-β · m_h · |t − τ| · α_S``.

    Args:
      t: [B] int, current frame index of each episode.
      tau: [B, C] int, frame index of each memory slot.
      slopes: [K] float, ALiBi slope per KV head (``alibi_slopes(K)``).
      beta: decay strength β >= 0: a float, or a float [B] array (one β per episode, the
        ``MemoryKnobs`` sweep; β = 0 gives a bias of exactly zero, i.e. no FGTB).
      alpha_s: α_S, maps frame gaps to token scale.

    Returns:
      [B, K, C] float32 bias, added to every logit of a slot's tokens.
    """
    b = t.shape[0] if getattr(t, "ndim", 0) == 1 else None
    check_array("fgtb_bias: t", t, (b,), kind="int")
    check_array("fgtb_bias: tau", tau, (b, None), kind="int")
    check_array("fgtb_bias: slopes", slopes, (None,))
    gap = jnp.abs(t[:, None] - tau).astype(jnp.float32)  # [B, C]
    m = jnp.asarray(slopes, jnp.float32)
    if getattr(beta, "ndim", 0) == 0:
        beta_b = jnp.full((gap.shape[0], 1, 1), jnp.float32(beta), jnp.float32)
    else:
        check_array("fgtb_bias: beta", beta, (gap.shape[0],), kind="float")
        beta_b = beta.astype(jnp.float32)[:, None, None]
    return -beta_b * jnp.float32(alpha_s) * m[None, :, None] * gap[:, None, :]


def retrieval_weights(probes: Array, k_hist: Array, hist_mask: Array, bias: Array | None = None) -> Array:
    """Softmax retrieval weights over the C·S history tokens.

    Args:
      probes: [B, S, K, G, H] current probe vectors grouped by KV head (G = 1 for KK).
      k_hist: [B, C, S_h, K, H] stored keys.
      hist_mask: [B, C, S_h] bool, history tokens that may be retrieved.
      bias: [B, K, C] float or None, added per slot (FGTB).

    Returns:
      [B, K, G, S, C, S_h] float32 weights; they sum to 1 over (C, S_h) where the episode has
      a valid history token and are exactly 0 elsewhere.
    """
    b, s, kh, g, h = probes.shape
    check_array("retrieval: k_hist", k_hist, (b, None, None, kh, h), kind="float")
    c, s_h = k_hist.shape[1:3]
    check_array("retrieval: hist_mask", hist_mask, (b, c, s_h), jnp.bool_)
    dt = jnp.result_type(probes.dtype, k_hist.dtype)
    logits = jnp.einsum(
        "bskgh,bcukh->bkgscu", probes.astype(dt), k_hist.astype(dt), preferred_element_type=jnp.float32
    ) * jnp.float32(1.0 / np.sqrt(h))
    if bias is not None:
        check_array("retrieval: bias", bias, (b, kh, c), kind="float")
        logits = logits + bias.astype(jnp.float32)[:, :, None, None, :, None]
    valid = hist_mask[:, None, None, None, :, :]
    logits = jnp.where(valid, logits, -jnp.inf)
    mx = jnp.max(logits, axis=(-2, -1), keepdims=True)
    mx = jnp.where(jnp.isfinite(mx), mx, 0.0)
    e = jnp.where(valid, jnp.exp(logits - mx), 0.0)
    den = jnp.sum(e, axis=(-2, -1), keepdims=True)
    return e / jnp.where(den > 0, den, 1.0)


def _read_out(w: Array, k_hist: Array, v_hist: Array, out_dtype) -> tuple[Array, Array]:
    """Weighted read-out, mean over the G probes of each KV head -> two [B, S, K, H]."""
    def read(x):
        ctx = jnp.einsum("bkgscu,bcukh->bskgh", w, x.astype(jnp.float32))
        return jnp.mean(ctx, axis=3).astype(out_dtype)

    return read(k_hist), read(v_hist)


def _online_read(probes: Array, k_hist: Array, v_hist: Array, hist_mask: Array, bias: Array | None,
                 out_dtype) -> tuple[Array, Array]:
    """The read-out of :func:`_read_out` (``retrieval_weights`` applied to the history, mean
    over the G probes) by an online softmax over the C slots; see the module docstring. The
    slots are indexed in place (no transposed copy of the history)."""
    b, s, kh, g, h = probes.shape
    c = k_hist.shape[1]
    dt = jnp.result_type(probes.dtype, k_hist.dtype)
    scale = jnp.float32(1.0 / np.sqrt(h))
    bias = jnp.zeros((b, kh, c), jnp.float32) if bias is None else bias.astype(jnp.float32)
    p_ = probes.astype(dt)
    slot_of = lambda x, i: jax.lax.dynamic_index_in_dim(x, i, axis=1, keepdims=False)

    def slot(i, carry):
        m, l, acc_k, acc_v = carry  # [B,K,G,S] twice, [B,K,G,S,H] twice
        logits = jnp.einsum("bskgh,bukh->bkgsu", p_, slot_of(k_hist, i).astype(dt),
                            preferred_element_type=jnp.float32) * scale
        logits = logits + jax.lax.dynamic_index_in_dim(bias, i, axis=2, keepdims=False)[:, :, None, None, None]
        valid = slot_of(hist_mask, i)[:, None, None, None, :]
        logits = jnp.where(valid, logits, -jnp.inf)
        m_new = jnp.maximum(m, jnp.max(logits, axis=-1))
        m_safe = jnp.where(jnp.isfinite(m_new), m_new, 0.0)
        alpha = jnp.where(jnp.isfinite(m), jnp.exp(m - m_safe), 0.0)
        e = jnp.where(valid, jnp.exp(logits - m_safe[..., None]), 0.0)
        read = lambda x: jnp.einsum("bkgsu,bukh->bkgsh", e, slot_of(x, i).astype(jnp.float32))
        return (m_new, l * alpha + jnp.sum(e, axis=-1),
                acc_k * alpha[..., None] + read(k_hist), acc_v * alpha[..., None] + read(v_hist))

    z = jnp.zeros((b, kh, g, s), jnp.float32)
    za = jnp.zeros((b, kh, g, s, h), jnp.float32)
    _, l, acc_k, acc_v = jax.lax.fori_loop(0, c, slot, (jnp.full_like(z, -jnp.inf), z, za, za))
    inv = 1.0 / jnp.where(l > 0, l, 1.0)[..., None]  # no valid token: acc = 0 -> context 0
    fin = lambda acc: jnp.moveaxis(jnp.mean(acc * inv, axis=2), 2, 1).astype(out_dtype)  # [B, S, K, H]
    return fin(acc_k), fin(acc_v)


def _retrieve(probes, k_hist, v_hist, hist_mask, bias, out_dtype, impl: str):
    if impl == "dense":
        return _read_out(retrieval_weights(probes, k_hist, hist_mask, bias), k_hist, v_hist, out_dtype)
    if impl == "online":
        if bias is not None:
            check_array("retrieval: bias", bias, (probes.shape[0], probes.shape[2], k_hist.shape[1]), kind="float")
        return _online_read(probes, k_hist, v_hist, hist_mask, bias, out_dtype)
    raise ValueError(f"retrieval: impl must be 'dense' or 'online', got {impl!r}")


def _check_hist(name, k_hist, v_hist, hist_mask, b, kh, h):
    check_array(f"{name}: k_hist", k_hist, (b, None, None, kh, h), kind="float")
    check_array(f"{name}: v_hist", v_hist, k_hist.shape, kind="float")
    check_array(f"{name}: hist_mask", hist_mask, k_hist.shape[:3], jnp.bool_)


def kk_retrieve(
    k: Array, k_hist: Array, v_hist: Array, hist_mask: Array, bias: Array | None = None, *,
    impl: str = "dense",
) -> tuple[Array, Array, Array]:
    """Key-to-key retrieval: the current keys query the history keys, per KV head.

    Args:
      k: [B, S, K, H] current pre-RoPE keys.
      k_hist, v_hist: [B, C, S_h, K, H] stored pre-RoPE keys / values.
      hist_mask: [B, C, S_h] bool, retrievable history tokens.
      bias: [B, K, C] FGTB or None.
      impl: ``"dense"`` or ``"online"`` (module docstring; same result).

    Returns:
      ``(k_ctx, v_ctx, has_history)``: [B, S, K, H] twice (dtype of ``k``), and [B] bool.
    """
    check_array("kk_retrieve: k", k, (None, None, None, None), kind="float")
    b, s, kh, h = k.shape
    _check_hist("kk_retrieve", k_hist, v_hist, hist_mask, b, kh, h)
    k_ctx, v_ctx = _retrieve(k[:, :, :, None, :], k_hist, v_hist, hist_mask, bias, k.dtype, impl)
    return k_ctx, v_ctx, jnp.any(hist_mask, axis=(1, 2))


def qk_retrieve(
    q: Array, k_hist: Array, v_hist: Array, hist_mask: Array, bias: Array | None = None, *,
    impl: str = "dense",
) -> tuple[Array, Array, Array]:
    """Query-to-key retrieval (ablation): the current queries query the history keys.

    Head mapping (Gemma's grouped-query layout, N = K·G): query head ``n`` belongs to KV head
    ``n // G`` (``q.reshape(B, S, K, G, H)``; for π0's MQA, K = 1 and all N heads share it).
    Each query head retrieves separately -- its own softmax over the history, with the FGTB
    slope of its KV head -- and the context of a KV head is the **mean over its G query
    heads' contexts** (equivalently, the mean of their weight maps applied to the history).

    Args:
      q: [B, S, N, H] current pre-RoPE, unscaled queries.
      k_hist, v_hist: [B, C, S_h, K, H]; hist_mask: [B, C, S_h] bool; bias: [B, K, C] or None.
      impl: ``"dense"`` or ``"online"`` (module docstring; same result).

    Returns:
      ``(k_ctx, v_ctx, has_history)``: [B, S, K, H] twice (dtype of ``q``), and [B] bool.
    """
    check_array("qk_retrieve: q", q, (None, None, None, None), kind="float")
    b, s, n, h = q.shape
    check_array("qk_retrieve: k_hist", k_hist, (b, None, None, None, h), kind="float")
    kh = k_hist.shape[3]
    if n % kh:
        raise ValueError(
            f"qk_retrieve: q has {n} query heads, not a multiple of the {kh} KV heads of k_hist"
        )
    _check_hist("qk_retrieve", k_hist, v_hist, hist_mask, b, kh, h)
    k_ctx, v_ctx = _retrieve(q.reshape(b, s, kh, n // kh, h), k_hist, v_hist, hist_mask, bias, q.dtype, impl)
    return k_ctx, v_ctx, jnp.any(hist_mask, axis=(1, 2))
