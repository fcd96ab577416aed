"""The memory hook of the prefix pass: pass-through is bit-identical, edits propagate, inputs are right."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax.config import get_model_config
from tempofit_jax.models import pi0
from tempofit_jax.models.gemma import HookResult

CONFIG = get_model_config("pi05_tiny")   # 2 layers, asymmetric experts, 3 cameras x 16 tokens + 8


def make_obs(config, seed=0, batch=2):
    rng = np.random.default_rng(seed)
    s = config.siglip.image_size
    images = {c: jnp.asarray(rng.uniform(-1, 1, (batch, s, s, 3)), jnp.float32) for c in config.camera_names}
    masks = {c: jnp.ones((batch,), bool) for c in config.camera_names}
    masks[config.camera_names[-1]] = jnp.asarray([False] + [True] * (batch - 1))
    t = config.max_token_len
    lens = np.array([t - 3, t][:batch])
    tok_mask = np.arange(t)[None, :] < lens[:, None]
    toks = np.where(tok_mask, rng.integers(3, config.vocab_size, (batch, t)), 0).astype(np.int32)
    toks[:, 0] = 2
    return pi0.Observation(images=images, image_masks=masks,
                           state=jnp.asarray(rng.uniform(-1, 1, (batch, config.action_dim)), jnp.float32),
                           tokenized_prompt=jnp.asarray(toks), tokenized_prompt_mask=jnp.asarray(tok_mask))


@dataclasses.dataclass(frozen=True)
class PassThrough:
    layers: tuple[int, ...]

    def __call__(self, layer, q, k, v, mask, positions):
        return HookResult(k=k, v=v, aux={"q": q, "k": k, "v": v, "mask": mask, "positions": positions})


@dataclasses.dataclass(frozen=True)
class ScaleK:
    layers: tuple[int, ...]
    factor: float = 1.5

    def __call__(self, layer, q, k, v, mask, positions):
        return HookResult(k=k * self.factor, v=v)


@dataclasses.dataclass(frozen=True)
class Extra:
    """Appends E extra keys/values (the first E tokens' k/v, shifted); validity ``valid`` is traced."""
    layers: tuple[int, ...]
    valid: jax.Array
    n: int = 4

    def __call__(self, layer, q, k, v, mask, positions):
        b = k.shape[0]
        return HookResult(k=k, v=v, extra_k=k[:, :self.n] + 0.5, extra_v=v[:, :self.n] - 0.5,
                          extra_positions=jnp.zeros((b, self.n), jnp.int32),
                          extra_mask=jnp.broadcast_to(self.valid, (b, self.n)))


@dataclasses.dataclass(frozen=True)
class BadShape:
    layers: tuple[int, ...]

    def __call__(self, layer, q, k, v, mask, positions):
        return HookResult(k=k[:, 1:], v=v)


@pytest.fixture(scope="module")
def setup():
    params = pi0.init_params(CONFIG, jax.random.key(1))
    obs = make_obs(CONFIG)
    noise = jax.random.normal(jax.random.key(2), (2, CONFIG.action_horizon, CONFIG.action_dim))
    sample = jax.jit(lambda p, c, n: pi0.sample_from_cache(p, CONFIG, c, n))

    done = {}

    def run(hook):  # one compile per distinct hook in this module
        if hook not in done:
            cache, out, aux = jax.jit(lambda p, o: pi0.prefix_pass(p, CONFIG, o, kv_hook=hook))(params, obs)
            done[hook] = (cache, out, aux, sample(params, cache, noise))
        return done[hook]

    extra = jax.jit(lambda p, o, valid: pi0.prefix_pass(p, CONFIG, o, kv_hook=Extra(layers=(0,), valid=valid)))

    def run_extra(valid: bool):
        cache, out, aux = extra(params, obs, jnp.asarray(valid))
        return cache, out, aux, sample(params, cache, noise)

    return params, obs, run, run(None), run_extra


def _bits_equal(a, b):
    return np.array_equal(np.asarray(a).view(np.uint32), np.asarray(b).view(np.uint32))


def test_pass_through_hook_is_bit_identical(setup):
    _, _, run, (cache0, out0, aux0, act0), _ = setup
    cache, out, aux, act = run(PassThrough(layers=(0, 1)))
    assert aux0 == {} and sorted(aux) == [0, 1]
    for a, b in ((cache.k, cache0.k), (cache.v, cache0.v), (out, out0), (act, act0)):
        assert _bits_equal(a, b)


def test_hook_inputs_match_float64_reference(setup):
    """Layer 0's q/k/v are the pre-RoPE projections of RMSNorm(prefix tokens); mask / positions too."""
    params, obs, run, _, _ = setup
    _, _, aux, _ = run(PassThrough(layers=(0, 1)))
    tokens, mask, _ = jax.jit(lambda p, o: pi0.embed_prefix(p, CONFIG, o))(params, obs)
    x = np.asarray(tokens, np.float64)
    layers = params["PaliGemma"]["llm"]["layers"]
    scale = np.asarray(layers["pre_attention_norm"]["scale"][0], np.float64)
    xn = x / np.sqrt(np.mean(x * x, axis=-1, keepdims=True) + 1e-6) * (1 + scale)
    q = np.einsum("btd,ndh->btnh", xn, np.asarray(layers["attn"]["q_einsum"]["w"][0], np.float64))
    kv = np.einsum("btd,ckdh->cbtkh", xn, np.asarray(layers["attn"]["kv_einsum"]["w"][0], np.float64))
    got = aux[0]
    for name, want in (("q", q), ("k", kv[0]), ("v", kv[1])):
        g = np.asarray(got[name], np.float64)
        assert g.shape == want.shape
        assert np.linalg.norm(g - want) <= 1e-5 * np.linalg.norm(want), name
    np.testing.assert_array_equal(np.asarray(got["mask"]), np.asarray(mask))
    np.testing.assert_array_equal(np.asarray(got["positions"]), np.cumsum(np.asarray(mask), axis=1) - 1)


def test_changing_one_layer_k_changes_output(setup):
    _, _, run, (cache0, out0, _, act0), _ = setup
    cache, out, _, act = run(ScaleK(layers=(1,)))
    # Layer 0 is untouched; layer 1's cached keys are the scaled ones (RoPE is linear in k).
    assert _bits_equal(cache.k[0], cache0.k[0]) and _bits_equal(cache.v[1], cache0.v[1])
    np.testing.assert_allclose(np.asarray(cache.k[1]), 1.5 * np.asarray(cache0.k[1]), rtol=1e-5, atol=1e-6)
    valid = np.asarray(cache0.mask)
    assert np.abs(np.asarray(out) - np.asarray(out0))[valid].max() > 1e-3
    assert np.abs(np.asarray(act) - np.asarray(act0)).max() > 1e-4


def test_masked_extra_keys_change_nothing_valid_ones_do(setup):
    _, _, _, (cache0, out0, _, act0), run_extra = setup
    cache, out, _, act = run_extra(False)
    assert cache.k.shape == cache0.k.shape       # extras are not stored in the cache
    valid = np.asarray(cache0.mask)
    np.testing.assert_allclose(np.asarray(out)[valid], np.asarray(out0)[valid], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(act), np.asarray(act0), rtol=1e-6, atol=1e-6)
    cache, out, _, act = run_extra(True)
    assert _bits_equal(cache.k[0], cache0.k[0])  # layer 0's own keys unchanged, its output is not
    assert np.abs(np.asarray(out) - np.asarray(out0))[valid].max() > 1e-3
    assert np.abs(np.asarray(act) - np.asarray(act0)).max() > 1e-4


def test_bad_hooks_are_errors(setup):
    params, obs, _, _, _ = setup
    # Errors are raised while tracing (eval_shape: nothing is compiled or run).
    with pytest.raises(ValueError, match=r"HookResult.k must be \(2, 56, 1, 16\)"):
        jax.eval_shape(lambda p, o: pi0.prefix_pass(p, CONFIG, o, kv_hook=BadShape(layers=(0,))), params, obs)
    with pytest.raises(ValueError, match=r"outside \[0, 2\)"):
        jax.eval_shape(lambda p, o: pi0.prefix_pass(p, CONFIG, o, kv_hook=PassThrough(layers=(2,))), params, obs)
