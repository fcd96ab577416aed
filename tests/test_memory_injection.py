"""Injection: residual loading (with / without norm preservation) and the concatenation variant,
against a float64 NumPy re-derivation of TEMPOFIT.md step 4, plus the per-token invariants."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from tempofit_jax.memory import injection as I

B, S, K, H = 2, 6, 2, 8
EPS = 1e-6


def ref_residual(x, ctx, apply, preserve_norm, eps, gain=1.0):
    """float64, per (b, s, head): K~ = K + γ_b K_ctx; K~ <- K~ * ||K|| / max(||K~||, eps), a
    factor that is 1 where γ_b = 0 (nothing injected: K~ is K, even where ||K|| < eps)."""
    x = np.asarray(x, np.float64)
    ctx = np.asarray(ctx, np.float64)
    gain = np.broadcast_to(np.asarray(gain, np.float64), (x.shape[0],))
    out = x.copy()
    for b in range(x.shape[0]):
        for s in range(x.shape[1]):
            if not apply[b, s]:
                continue
            for h in range(x.shape[2]):
                f = x[b, s, h] + gain[b] * ctx[b, s, h]
                if preserve_norm and gain[b] != 0:
                    f = f * np.linalg.norm(x[b, s, h]) / max(np.linalg.norm(f), eps)
                out[b, s, h] = f
    return out


@pytest.fixture(scope="module")
def load():
    return jax.jit(I.residual_load, static_argnames=("preserve_norm", "epsilon"))


def inputs(seed, p_apply=0.6):
    rng = np.random.default_rng(seed)
    x = (rng.normal(size=(B, S, K, H)) * rng.uniform(0.1, 10, size=(B, S, K, 1))).astype(np.float32)
    ctx = rng.normal(size=(B, S, K, H)).astype(np.float32) * 3
    apply = rng.random((B, S)) < p_apply
    return x, ctx, apply


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), preserve=st.booleans())
def test_residual_matches_reference(load, seed, preserve):
    x, ctx, apply = inputs(seed)
    got = load(x, ctx, apply, preserve_norm=preserve, epsilon=EPS)
    assert got.shape == x.shape and got.dtype == jnp.float32
    np.testing.assert_allclose(got, ref_residual(x, ctx, apply, preserve, EPS), rtol=1e-5, atol=1e-6)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_norm_preserved_per_token_and_untouched_elsewhere(load, seed):
    x, ctx, apply = inputs(seed)
    got = np.asarray(load(x, ctx, apply, preserve_norm=True, epsilon=EPS))
    n_got = np.linalg.norm(got.astype(np.float64), axis=-1)
    n_x = np.linalg.norm(x.astype(np.float64), axis=-1)
    np.testing.assert_allclose(n_got[apply], n_x[apply], rtol=1e-5)
    assert not np.allclose(got[apply], x[apply])  # it did inject
    np.testing.assert_array_equal(got[~apply], x[~apply])  # bit-identical where not applied


def test_nothing_applied_is_bit_identical(load):
    x, ctx, _ = inputs(1)
    for preserve in (True, False):
        out = load(x, ctx, np.zeros((B, S), bool), preserve_norm=preserve, epsilon=EPS)
        np.testing.assert_array_equal(out, x)


def test_plain_residual_is_exact_sum(load):
    x, ctx, apply = inputs(2, 1.0)
    out = load(x, ctx, apply, preserve_norm=False, epsilon=EPS)
    np.testing.assert_array_equal(out, x + ctx)


def test_epsilon_guards_cancellation(load):
    x, _, apply = inputs(3, 1.0)
    out = np.asarray(load(x, -x, apply, preserve_norm=True, epsilon=EPS))
    assert np.all(np.isfinite(out)) and np.all(out == 0.0)


def test_bfloat16_keeps_dtype_and_norm():
    x, ctx, apply = inputs(4, 1.0)
    xb = jnp.asarray(x, jnp.bfloat16)
    out = I.residual_load(xb, jnp.asarray(ctx, jnp.bfloat16), jnp.asarray(apply))
    assert out.dtype == jnp.bfloat16
    n_out = np.linalg.norm(np.asarray(out, np.float64), axis=-1)
    n_x = np.linalg.norm(np.asarray(xb, np.float64), axis=-1)
    np.testing.assert_allclose(n_out, n_x, rtol=2e-2)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), preserve=st.booleans(), g=st.floats(0.0, 4.0))
def test_gain_scales_the_context_scalar_and_per_episode(load, seed, preserve, g):
    x, ctx, apply = inputs(seed)
    got = load(x, ctx, apply, preserve_norm=preserve, epsilon=EPS, gain=jnp.float32(g))
    np.testing.assert_allclose(got, ref_residual(x, ctx, apply, preserve, EPS, np.float32(g)), rtol=1e-5, atol=1e-6)
    per_row = np.array([g, 1.0 - g / 4], np.float32)  # one γ per episode
    got = load(x, ctx, apply, preserve_norm=preserve, epsilon=EPS, gain=per_row)
    np.testing.assert_allclose(got, ref_residual(x, ctx, apply, preserve, EPS, per_row), rtol=1e-5, atol=1e-6)


def test_placebo_gain_returns_the_current_kv(load):
    """γ = 0: nothing injected; x + 0·ctx is x, and its rescale factor is 1 by construction,
    also for a token whose norm is below ε (where ‖x‖ / max(‖x‖, ε) itself is not 1)."""
    x, ctx, apply = inputs(6, 1.0)
    x[0, 1] *= 1e-8  # ‖x‖ < ε
    assert np.linalg.norm(x[0, 1], axis=-1).max() < EPS
    np.testing.assert_array_equal(load(x, ctx, apply, preserve_norm=False, epsilon=EPS, gain=0.0), x)
    got = np.asarray(load(x, ctx, apply, preserve_norm=True, epsilon=EPS, gain=np.zeros(B, np.float32)))
    np.testing.assert_array_equal(got, x)
    assert not np.allclose(np.asarray(load(x, ctx, apply, preserve_norm=True, epsilon=EPS)), x)  # γ = 1 injects


def test_injection_mask():
    tok = np.array([[True, True, False], [True, False, True]])
    has = np.array([False, True])
    np.testing.assert_array_equal(I.injection_mask(tok, has), [[False] * 3, [True, False, True]])


def test_concat_context():
    x, ctx, apply = inputs(5)
    pos = np.tile(np.arange(S, dtype=np.int32) + 3, (B, 1))
    ek, ev, ep, em = I.concat_context(jnp.asarray(ctx), jnp.asarray(2 * ctx), jnp.asarray(pos), jnp.asarray(apply))
    assert ek.shape == ev.shape == (B, S, K, H) and ep.shape == em.shape == (B, S)
    assert ep.dtype == jnp.int32 and em.dtype == jnp.bool_
    np.testing.assert_array_equal(em, apply)
    np.testing.assert_array_equal(ep, pos)
    np.testing.assert_array_equal(np.asarray(ek)[apply], ctx[apply])
    np.testing.assert_array_equal(np.asarray(ev)[apply], 2 * ctx[apply])
    assert np.all(np.asarray(ek)[~apply] == 0) and np.all(np.asarray(ev)[~apply] == 0)


def test_bad_input_errors_name_the_field():
    x, ctx, apply = inputs(0)
    with pytest.raises(ValueError, match=r"residual_load: ctx: expected shape \(2, 6, 2, 8\), got \(2, 6, 2, 4\)"):
        I.residual_load(x, ctx[..., :4], apply)
    with pytest.raises(ValueError, match=r"residual_load: apply: expected dtype bool, got float32"):
        I.residual_load(x, ctx, apply.astype(np.float32))
    with pytest.raises(ValueError, match=r"residual_load: gain: expected shape \(2,\), got \(3,\)"):
        I.residual_load(x, ctx, apply, gain=np.ones(3, np.float32))
    with pytest.raises(ValueError, match=r"residual_load: gain: expected dtype float32, got float64"):
        I.residual_load(x, ctx, apply, gain=np.ones(B))
    with pytest.raises(ValueError, match=r"residual_load: gain must be >= 0, got -0.5"):
        I.residual_load(x, ctx, apply, gain=-0.5)
    with pytest.raises(ValueError, match=r"concat_context: positions: expected an int dtype"):
        I.concat_context(ctx, ctx, np.zeros((B, S), np.float32), apply)
