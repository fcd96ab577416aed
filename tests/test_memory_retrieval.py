"""Retrieval (KK, QK), FGTB and ALiBi slopes against a float64 NumPy re-derivation of the
equations in shared/TEMPOFIT.md, plus the masking / independence / monotonicity invariants."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from tempofit_jax.memory import retrieval as R

B, S, C, SH, H = 2, 5, 3, 4, 8


# ------------------------------------------------------------------ float64 reference (TEMPOFIT.md)
def ref_slopes(n):
    return np.array([2.0 ** (-8.0 * i / n) for i in range(1, n + 1)])


def ref_retrieve(probes, k_hist, v_hist, mask, t, tau, *, beta, alpha_s, fgtb):
    """probes [B,S,N,H]; k_hist, v_hist [B,C,SH,K,H]; mask [B,C,SH]. Loops, float64.

    Query/probe head n uses KV head n // (N/K); the context of a KV head is the mean of its
    probes' contexts. Returns k_ctx, v_ctx [B,S,K,H] and the weights [B,N,S,C,SH]."""
    probes, k_hist, v_hist = (np.asarray(a, np.float64) for a in (probes, k_hist, v_hist))
    b_, s_, n_, h_ = probes.shape
    c_, sh_, k_ = k_hist.shape[1], k_hist.shape[2], k_hist.shape[3]
    g_ = n_ // k_
    m = ref_slopes(k_)
    w_all = np.zeros((b_, n_, s_, c_, sh_))
    k_ctx = np.zeros((b_, s_, k_, h_))
    v_ctx = np.zeros((b_, s_, k_, h_))
    for b in range(b_):
        for n in range(n_):
            kv = n // g_
            for s in range(s_):
                logits, idx = [], []
                for c in range(c_):
                    for u in range(sh_):
                        if not mask[b, c, u]:
                            continue
                        a = probes[b, s, n] @ k_hist[b, c, u, kv] / math.sqrt(h_)
                        if fgtb:
                            a += -beta * m[kv] * abs(int(t[b]) - int(tau[b, c])) * alpha_s
                        logits.append(a)
                        idx.append((c, u))
                if not idx:
                    continue
                logits = np.array(logits)
                w = np.exp(logits - logits.max())
                w /= w.sum()
                for wi, (c, u) in zip(w, idx):
                    w_all[b, n, s, c, u] = wi
                    k_ctx[b, s, kv] += wi * k_hist[b, c, u, kv] / g_
                    v_ctx[b, s, kv] += wi * v_hist[b, c, u, kv] / g_
    return k_ctx, v_ctx, w_all


# ------------------------------------------------------------------ jitted units (compiled once per shape)
@pytest.fixture(scope="module")
def fns():
    def kk(k, kh, vh, mask, t, tau, beta, alpha, fgtb, impl="dense"):
        bias = R.fgtb_bias(t, tau, R.alibi_slopes(k.shape[2]), beta, alpha) if fgtb else None
        return R.kk_retrieve(k, kh, vh, mask, bias, impl=impl)

    def qk(q, kh, vh, mask, t, tau, beta, alpha, fgtb, impl="dense"):
        bias = R.fgtb_bias(t, tau, R.alibi_slopes(kh.shape[3]), beta, alpha) if fgtb else None
        return R.qk_retrieve(q, kh, vh, mask, bias, impl=impl)

    def weights(k, kh, mask):
        return R.retrieval_weights(k[:, :, :, None], kh, mask)

    return {
        "kk": jax.jit(kk, static_argnames=("fgtb", "impl")),
        "qk": jax.jit(qk, static_argnames=("fgtb", "impl")),
        "w": jax.jit(weights),
    }


def make_inputs(seed, n_heads, kv_heads, p_valid=0.7):
    rng = np.random.default_rng(seed)
    probes = rng.normal(size=(B, S, n_heads, H)).astype(np.float32)
    k_hist = rng.normal(size=(B, C, SH, kv_heads, H)).astype(np.float32)
    v_hist = rng.normal(size=(B, C, SH, kv_heads, H)).astype(np.float32)
    mask = rng.random((B, C, SH)) < p_valid
    t = rng.integers(C, 3 * C, size=(B,)).astype(np.int32)
    tau = (t[:, None] - 1 - rng.permutation(C)[None, :]).astype(np.int32)
    return probes, k_hist, v_hist, mask, t, tau


# ------------------------------------------------------------------ slopes and bias
@pytest.mark.parametrize("n", [1, 2, 4, 8, 3])
def test_alibi_slopes(n):
    got = R.alibi_slopes(n)
    assert got.dtype == np.float32 and got.shape == (n,)
    np.testing.assert_allclose(got, ref_slopes(n), rtol=1e-7)
    assert got[-1] == np.float32(2.0**-8)
    if n == 8:
        np.testing.assert_allclose(got, [1 / 2 ** i for i in range(1, 9)], rtol=1e-7)


def test_fgtb_bias_matches_reference():
    t = np.array([5, 9], np.int32)
    tau = np.array([[4, 2, 0], [8, 3, 9]], np.int32)
    sl = R.alibi_slopes(2)
    got = np.asarray(R.fgtb_bias(jnp.asarray(t), jnp.asarray(tau), sl, 0.3, 17.0))
    assert got.shape == (2, 2, 3)
    for b in range(2):
        for h in range(2):
            for c in range(3):
                want = -0.3 * ref_slopes(2)[h] * abs(t[b] - tau[b, c]) * 17.0
                np.testing.assert_allclose(got[b, h, c], want, rtol=1e-6)


# ------------------------------------------------------------------ against the float64 reference
IMPLS = pytest.mark.parametrize("impl", ["dense", "online"])


@IMPLS
@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), fgtb=st.booleans(), beta=st.floats(0.0, 2.0), p=st.sampled_from([0.0, 0.3, 1.0]))
def test_kk_matches_reference(fns, impl, seed, fgtb, beta, p):
    probes, kh, vh, mask, t, tau = make_inputs(seed, 2, 2, p)
    alpha = float(SH)
    k_ctx, v_ctx, has = fns["kk"](probes, kh, vh, mask, t, tau, beta, alpha, fgtb=fgtb, impl=impl)
    rk, rv, _ = ref_retrieve(probes, kh, vh, mask, t, tau, beta=beta, alpha_s=alpha, fgtb=fgtb)
    assert k_ctx.shape == v_ctx.shape == (B, S, 2, H) and k_ctx.dtype == jnp.float32
    np.testing.assert_allclose(k_ctx, rk, rtol=2e-5, atol=2e-6)
    np.testing.assert_allclose(v_ctx, rv, rtol=2e-5, atol=2e-6)
    np.testing.assert_array_equal(has, mask.any(axis=(1, 2)))


@IMPLS
@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), fgtb=st.booleans())
def test_qk_matches_reference_grouped_heads(fns, impl, seed, fgtb):
    # 6 query heads over 2 KV heads (G = 3): query head n -> KV head n // 3
    probes, kh, vh, mask, t, tau = make_inputs(seed, 6, 2)
    k_ctx, v_ctx, has = fns["qk"](probes, kh, vh, mask, t, tau, 0.5, float(SH), fgtb=fgtb, impl=impl)
    rk, rv, _ = ref_retrieve(probes, kh, vh, mask, t, tau, beta=0.5, alpha_s=float(SH), fgtb=fgtb)
    np.testing.assert_allclose(k_ctx, rk, rtol=2e-5, atol=2e-6)
    np.testing.assert_allclose(v_ctx, rv, rtol=2e-5, atol=2e-6)


def test_qk_mqa_is_mean_of_per_head_kk(fns):
    """MQA (K = 1): QK context = mean over the N query heads of a KK retrieval with each head."""
    probes, kh, vh, mask, t, tau = make_inputs(3, 4, 1)
    k_ctx, v_ctx, _ = fns["qk"](probes, kh, vh, mask, t, tau, 0.5, float(SH), fgtb=True)
    per_head = [fns["kk"](probes[:, :, n : n + 1], kh, vh, mask, t, tau, 0.5, float(SH), fgtb=True) for n in range(4)]
    np.testing.assert_allclose(k_ctx, np.mean([p[0] for p in per_head], axis=0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(v_ctx, np.mean([p[1] for p in per_head], axis=0), rtol=1e-5, atol=1e-6)


def test_qk_equals_kk_when_queries_are_keys(fns):
    probes, kh, vh, mask, t, tau = make_inputs(4, 1, 1)
    a = fns["qk"](probes, kh, vh, mask, t, tau, 0.5, float(SH), fgtb=True)
    b = fns["kk"](probes, kh, vh, mask, t, tau, 0.5, float(SH), fgtb=True)
    np.testing.assert_allclose(a[0], b[0], rtol=1e-6)
    np.testing.assert_allclose(a[1], b[1], rtol=1e-6)


# ------------------------------------------------------------------ invariants
@IMPLS
@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_masked_tokens_get_exactly_zero_weight(fns, impl, seed):
    probes, kh, vh, mask, t, tau = make_inputs(seed, 1, 1, 0.5)
    w = np.asarray(fns["w"](probes, kh, mask))  # [B,1,1,S,C,SH]
    assert np.all(w[:, 0, 0][np.broadcast_to(~mask[:, None], (B, S, C, SH))] == 0.0)
    sums = w.sum(axis=(-2, -1))[:, 0, 0]
    for b in range(B):
        np.testing.assert_allclose(sums[b], 1.0 if mask[b].any() else 0.0, rtol=1e-6)
    # changing the content of masked tokens changes nothing, bit for bit
    rng = np.random.default_rng(seed + 1)
    kh2, vh2 = kh.copy(), vh.copy()
    kh2[~mask] = 1e3 * rng.normal(size=kh2[~mask].shape)
    vh2[~mask] = 1e3 * rng.normal(size=vh2[~mask].shape)
    a = fns["kk"](probes, kh, vh, mask, t, tau, 0.5, float(SH), fgtb=True, impl=impl)
    b = fns["kk"](probes, kh2, vh2, mask, t, tau, 0.5, float(SH), fgtb=True, impl=impl)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


@IMPLS
def test_other_episodes_get_no_weight(fns, impl):
    probes, kh, vh, mask, t, tau = make_inputs(7, 1, 1)
    base = fns["kk"](probes, kh, vh, mask, t, tau, 0.5, float(SH), fgtb=True, impl=impl)
    kh2, vh2, mask2, tau2 = kh.copy(), vh.copy(), mask.copy(), tau.copy()
    kh2[1] += 5.0
    vh2[1] *= -3.0
    mask2[1] = ~mask2[1]
    tau2[1] -= 1
    out = fns["kk"](probes, kh2, vh2, mask2, t, tau2, 0.5, float(SH), fgtb=True, impl=impl)
    np.testing.assert_array_equal(out[0][0], base[0][0])
    np.testing.assert_array_equal(out[1][0], base[1][0])
    assert not np.array_equal(out[1][1], base[1][1])


@IMPLS
def test_empty_history_gives_zero_context(fns, impl):
    probes, kh, vh, mask, t, tau = make_inputs(8, 1, 1)
    mask[0] = False
    mask[1, 0] = False  # and an empty slot before valid ones: the online softmax's first step
    k_ctx, v_ctx, has = fns["kk"](probes, kh, vh, mask, t, tau, 0.5, float(SH), fgtb=True, impl=impl)
    assert not bool(has[0]) and bool(has[1])
    assert np.all(np.asarray(k_ctx[0]) == 0) and np.all(np.asarray(v_ctx[0]) == 0)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), beta=st.floats(0.01, 1.0), t0=st.integers(C, 50))
def test_fgtb_weight_falls_monotonically_with_gap(fns, seed, beta, t0):
    """Equal content in every slot: the slot weight strictly decreases with the frame gap."""
    rng = np.random.default_rng(seed)
    probes = rng.normal(size=(B, S, 1, H)).astype(np.float32)
    one = rng.normal(size=(B, 1, SH, 1, H)).astype(np.float32)
    kh = np.repeat(one, C, axis=1)
    mask = np.ones((B, C, SH), bool)
    t = np.full((B,), t0, np.int32)
    tau = np.stack([t0 - 1 - rng.permutation(C) for _ in range(B)]).astype(np.int32)
    bias = R.fgtb_bias(jnp.asarray(t), jnp.asarray(tau), R.alibi_slopes(1), beta, float(SH))
    w = np.asarray(R.retrieval_weights(jnp.asarray(probes[:, :, :, None]), jnp.asarray(kh), jnp.asarray(mask), bias))
    slot_w = w[:, 0, 0].sum(axis=-1)  # [B,S,C]
    for b in range(B):
        order = np.argsort(t0 - tau[b])  # increasing gap
        assert np.all(np.diff(slot_w[b][:, order], axis=-1) < 0)
    # without FGTB equal content gets equal weight
    w0 = np.asarray(R.retrieval_weights(jnp.asarray(probes[:, :, :, None]), jnp.asarray(kh), jnp.asarray(mask)))
    s0 = w0[:, 0, 0].sum(axis=-1)
    np.testing.assert_allclose(s0, np.full_like(s0, 1.0 / C), rtol=1e-5)


def test_bad_input_errors_name_the_field():
    probes, kh, vh, mask, t, tau = make_inputs(0, 3, 2)
    with pytest.raises(ValueError, match="qk_retrieve: q has 3 query heads, not a multiple of the 2 KV heads"):
        R.qk_retrieve(probes, kh, vh, mask)
    with pytest.raises(ValueError, match=r"kk_retrieve: hist_mask: expected shape \(2, 3, 4\), got \(2, 3, 3\)"):
        R.kk_retrieve(probes[:, :, :2], kh, vh, mask[:, :, :3])
    with pytest.raises(ValueError, match=r"kk_retrieve: v_hist: expected shape"):
        R.kk_retrieve(probes[:, :, :2], kh, vh[:, :2], mask)
    with pytest.raises(ValueError, match=r"fgtb_bias: tau: expected an int dtype"):
        R.fgtb_bias(jnp.asarray(t), jnp.asarray(tau, jnp.float32), R.alibi_slopes(2), 0.1, 1.0)
    with pytest.raises(ValueError, match=r"alibi_slopes: n_heads: expected a positive int, got 0"):
        R.alibi_slopes(0)
    with pytest.raises(ValueError, match=r"retrieval: impl must be 'dense' or 'online', got 'flash'"):
        R.kk_retrieve(probes[:, :, :2], kh, vh, mask, impl="flash")
    from tempofit_jax.config import TempoFitConfig

    with pytest.raises(ValueError, match=r"TempoFitConfig.retrieval_impl must be 'dense' or 'online'"):
        TempoFitConfig(retrieval_impl="flash")
