"""Input validation, cast_params, and the numeric building blocks against float64 NumPy."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax.config import get_model_config
from tempofit_jax.models import gemma, pi0, siglip

from test_models_hook import make_obs

CONFIG = get_model_config("pi0_tiny")


@pytest.fixture(scope="module")
def params():
    return pi0.init_params(CONFIG, jax.random.key(3))


def _with_image(obs, cam, img):
    return dataclasses.replace(obs, images={**obs.images, cam: img})


def test_valid_observation_passes():
    pi0.validate_observation(CONFIG, make_obs(CONFIG))


def test_wrong_image_size_names_camera_expected_and_got():
    obs = _with_image(make_obs(CONFIG), "left_wrist_0_rgb", jnp.zeros((2, 40, 32, 3)))
    with pytest.raises(ValueError, match=r"images\['left_wrist_0_rgb'\].*32x32.*\(2, 40, 32, 3\)"):
        pi0.validate_observation(CONFIG, obs)


def test_image_size_error_also_inside_jit(params):
    obs = _with_image(make_obs(CONFIG), "base_0_rgb", jnp.zeros((2, 64, 64, 3)))
    with pytest.raises(ValueError, match=r"images\['base_0_rgb'\]"):
        jax.eval_shape(lambda p, o: pi0.prefix_pass(p, CONFIG, o), params, obs)


def test_image_range_and_dtype_errors():
    obs = make_obs(CONFIG)
    img = obs.images["base_0_rgb"]
    with pytest.raises(ValueError, match=r"images\['base_0_rgb'\].*\[-1,1\].*range \[.*, 1\.5\]"):
        pi0.validate_observation(CONFIG, _with_image(obs, "base_0_rgb", img.at[0, 0, 0, 0].set(1.5)))
    with pytest.raises(ValueError, match=r"NaN"):
        pi0.validate_observation(CONFIG, _with_image(obs, "base_0_rgb", img.at[0, 0, 0, 0].set(jnp.nan)))
    with pytest.raises(ValueError, match=r"images\['base_0_rgb'\].*float32 or bfloat16.*uint8"):
        pi0.validate_observation(CONFIG, _with_image(obs, "base_0_rgb", jnp.zeros(img.shape, jnp.uint8)))
    pi0.validate_observation(CONFIG, _with_image(obs, "base_0_rgb", img.astype(jnp.bfloat16)))


def test_camera_set_and_mask_errors():
    obs = make_obs(CONFIG)
    images = dict(obs.images)
    del images["right_wrist_0_rgb"]
    with pytest.raises(ValueError, match=r"missing \['right_wrist_0_rgb'\]"):
        pi0.validate_observation(CONFIG, dataclasses.replace(obs, images=images))
    masks = {**obs.image_masks, "base_0_rgb": jnp.ones((2,), jnp.int32)}
    with pytest.raises(ValueError, match=r"image_masks\['base_0_rgb'\].*bool"):
        pi0.validate_observation(CONFIG, dataclasses.replace(obs, image_masks=masks))


def test_prompt_errors():
    obs = make_obs(CONFIG)
    t = CONFIG.max_token_len
    long = dataclasses.replace(obs, tokenized_prompt=jnp.zeros((2, t + 1), jnp.int32),
                               tokenized_prompt_mask=jnp.ones((2, t + 1), bool))
    with pytest.raises(ValueError, match=rf"longer than max_token_len.*\(2, {t + 1}\)"):
        pi0.validate_observation(CONFIG, long)
    short = dataclasses.replace(obs, tokenized_prompt=obs.tokenized_prompt[:, :-1],
                                tokenized_prompt_mask=obs.tokenized_prompt_mask[:, :-1])
    with pytest.raises(ValueError, match="pad to max_token_len"):
        pi0.validate_observation(CONFIG, short)
    with pytest.raises(ValueError, match=r"ids in \[0, vocab_size=128\)"):
        pi0.validate_observation(CONFIG, dataclasses.replace(obs, tokenized_prompt=obs.tokenized_prompt.at[0, 1].set(128)))
    with pytest.raises(ValueError, match=r"state: expected \[B,4\]"):
        pi0.validate_observation(CONFIG, dataclasses.replace(obs, state=jnp.zeros((2, 5))))


def test_cast_params(params):
    cast = pi0.cast_params(params, "bfloat16")
    flat, flat_c = jax.tree_util.tree_leaves_with_path(params), jax.tree_util.tree_leaves_with_path(cast)
    assert [p for p, _ in flat] == [p for p, _ in flat_c]
    for (_, a), (_, b) in zip(flat, flat_c):
        assert b.dtype == jnp.bfloat16 and b.shape == a.shape
        # round-to-nearest bf16: relative error at most 2^-8
        np.testing.assert_array_less(np.abs(np.asarray(b, np.float64) - np.asarray(a, np.float64)),
                                     np.abs(np.asarray(a, np.float64)) * 2.0 ** -8 + 1e-30)
    back = pi0.cast_params(cast, jnp.float32)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(back))
    with pytest.raises(ValueError, match="float32 or bfloat16"):
        pi0.cast_params(params, "float16")
    mixed = {"a": jnp.ones(2), "n": jnp.arange(3)}
    assert pi0.cast_params(mixed, "bfloat16")["n"].dtype == jnp.int32


def test_bf16_params_and_compute_close_to_float32(params):
    """bf16 weights + bf16 activations: cache in bf16, actions within bf16 accuracy of float32."""
    obs = make_obs(CONFIG)
    noise = jax.random.normal(jax.random.key(4), (2, CONFIG.action_horizon, CONFIG.action_dim))
    cfg16 = CONFIG.replace(dtype="bfloat16")
    run = jax.jit(lambda p, o, n, c16: pi0.prefix_pass(p, cfg16 if c16 else CONFIG, o)[0].k, static_argnums=3)
    k32, k16 = run(params, obs, noise, False), run(pi0.cast_params(params, "bfloat16"), obs, noise, True)
    assert k32.dtype == jnp.float32 and k16.dtype == jnp.bfloat16
    rel = np.linalg.norm(np.asarray(k16, np.float64) - np.asarray(k32, np.float64)) / np.linalg.norm(np.asarray(k32))
    assert 1e-4 < rel < 0.05


# ---- building blocks vs float64 NumPy -------------------------------------------------------

RNG = np.random.default_rng(7)


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def test_rms_and_ada_rms_norm():
    x = RNG.normal(size=(2, 5, 8)).astype(np.float32)
    scale = RNG.normal(size=(8,)).astype(np.float32)
    xn = x / np.sqrt(np.mean(np.float64(x) ** 2, -1, keepdims=True) + 1e-6)
    assert _rel(gemma.rms_norm(jnp.asarray(x), jnp.asarray(scale)), xn * (1 + scale)) < 1e-6
    cond = RNG.normal(size=(2, 4)).astype(np.float32)
    p = {"Dense_0": {"kernel": RNG.normal(size=(4, 24)).astype(np.float32), "bias": RNG.normal(size=(24,)).astype(np.float32)}}
    y, gate = gemma.ada_rms_norm(jnp.asarray(x), jnp.asarray(cond), p)
    mod = np.float64(cond) @ p["Dense_0"]["kernel"] + p["Dense_0"]["bias"]
    sc, sh, g = np.split(mod[:, None, :], 3, axis=-1)
    assert _rel(y, xn * (1 + sc) + sh) < 1e-6 and _rel(gate, g) < 1e-6
    assert y.shape == (2, 5, 8) and gate.shape == (2, 1, 8)


def test_rope_half_split():
    x = RNG.normal(size=(2, 6, 3, 8)).astype(np.float32)
    pos = np.array([[0, 1, 2, 3, 4, 5], [-1, 0, 0, 1, 7, 100]], np.int32)
    inv = 10_000.0 ** (-np.arange(4) * 2 / 8)
    ang = pos[..., None, None] * inv
    x1, x2 = x[..., :4], x[..., 4:]
    want = np.concatenate([x1 * np.cos(ang) - x2 * np.sin(ang), x2 * np.cos(ang) + x1 * np.sin(ang)], -1)
    assert _rel(gemma.apply_rope(jnp.asarray(x), jnp.asarray(pos)), want) < 1e-5
    # RoPE preserves the norm of every (token, head) vector.
    np.testing.assert_allclose(np.linalg.norm(np.asarray(gemma.apply_rope(jnp.asarray(x), jnp.asarray(pos))), axis=-1),
                               np.linalg.norm(x, axis=-1), rtol=1e-5)


def test_make_attn_mask_prefix_lm():
    valid = np.array([[1, 1, 0, 1, 1, 1]], bool)
    ar = np.array([0, 0, 0, 1, 1, 0], bool)
    got = np.asarray(pi0.make_attn_mask(jnp.asarray(valid), jnp.asarray(ar)))[0]
    blocks = np.cumsum(ar)
    want = (blocks[None, :] <= blocks[:, None]) & valid[0][None, :] & valid[0][:, None]
    np.testing.assert_array_equal(got, want)
    assert got[0, :2].all() and not got[0, 2] and not got[0, 3] and not got[3, 4] and got[4, 5] and got[5, 3]


def test_posemb_sincos():
    t = np.array([0.0, 0.3, 1.0], np.float32)
    dim = 8
    period = 4e-3 * (4.0 / 4e-3) ** np.linspace(0, 1, dim // 2)
    ang = np.float64(t)[:, None] * (2 * np.pi / period)[None, :]
    want = np.concatenate([np.sin(ang), np.cos(ang)], -1)
    # float32 angles reach 2*pi/4e-3 = 1571 rad, where one ulp is 1.2e-4: that bounds sin/cos errors.
    got = np.asarray(pi0.posemb_sincos(jnp.asarray(t), dim, 4e-3, 4.0))
    np.testing.assert_allclose(got, want, atol=4 * 1571 * 2.0 ** -23)
    np.testing.assert_allclose(got[:, [3, 7]], want[:, [3, 7]], atol=1e-6)   # the longest period: exact


def test_siglip_layer_norm():
    x = RNG.normal(size=(2, 3, 16)).astype(np.float32) * 3 + 1
    p = {"scale": RNG.normal(size=(16,)).astype(np.float32), "bias": RNG.normal(size=(16,)).astype(np.float32)}
    xf = np.float64(x)
    want = (xf - xf.mean(-1, keepdims=True)) / np.sqrt(xf.var(-1, keepdims=True) + 1e-6) * p["scale"] + p["bias"]
    assert _rel(siglip.layer_norm(jnp.asarray(x), p, jnp.float32), want) < 1e-5
