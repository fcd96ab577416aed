"""Env <-> model adapter: images, state, the packed π0.5 prompt, actions; against host re-derivations."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax.eval.adapter import (Adapter, StatePromptTable, discretize_state, pack_pieces,
                                       task_tokenizer)
from tempofit_jax.models.pi0 import validate_observation
from tempofit_jax.train.configs import PI05_SMALL_TEST
from tempofit_jax.train.normalize import compute_norm_stats, normalize


def encode(text):
    """A deterministic stand-in text encoder (2 ids per char pair) for layout tests."""
    return [3 + (ord(c) * 7 + i) % 400 for i, c in enumerate(text)][: max(1, (len(text) + 1) // 2)]


BOS = 2


@pytest.fixture(scope="module")
def adapter():
    rng = np.random.default_rng(0)
    norm = compute_norm_stats(rng.normal(size=(200, 4)) * 0.1, rng.uniform(-0.8, 0.8, (200, 4)))
    return Adapter(PI05_SMALL_TEST, norm, prompt=StatePromptTable.from_encoder(encode))


def _batch(adapter, b=3):
    rng = np.random.default_rng(1)
    tok = task_tokenizer(encode, BOS, 24)
    texts = ["turn on the stove", "press red, then blue", "x"][:b]
    pairs = [tok(t) for t in texts]
    size = adapter.model.siglip.image_size
    return {
        "images": {c: rng.integers(0, 256, (b, size, size, 3), dtype=np.uint8) for c in ("base", "wrist")},
        "proprio": rng.normal(size=(b, 4)).astype(np.float32) * 0.1,
        "tokens": np.stack([p[0] for p in pairs]), "token_mask": np.stack([p[1] for p in pairs]),
        "texts": texts,
    }


def test_digitize_matches_openpi_rule():
    x = np.linspace(-1.2, 1.2, 301)
    want = np.clip(np.digitize(x, np.linspace(-1, 1, 257)[:-1]) - 1, 0, 255)
    np.testing.assert_array_equal(np.asarray(discretize_state(jnp.asarray(x))), want)


def test_prompt_equals_host_assembly(adapter):
    b = _batch(adapter)
    obs = adapter.observation(b["images"], b["proprio"], b["tokens"], b["token_mask"])
    validate_observation(adapter.model, obs)
    state = np.asarray(normalize(b["proprio"], adapter.norm.state, adapter.norm.mode))
    for i, text in enumerate(b["texts"]):
        bins = np.clip(np.digitize(state[i], np.linspace(-1, 1, 257)[:-1]) - 1, 0, 255)
        ids = [BOS] + encode(f"Task: {text}, State:")
        for d in bins:
            ids += encode(str(int(d)))
        ids += encode(";\nAction:")
        n = len(ids)
        np.testing.assert_array_equal(np.asarray(obs.tokenized_prompt[i, :n]), ids)
        assert np.all(np.asarray(obs.tokenized_prompt[i, n:]) == 0)
        np.testing.assert_array_equal(np.asarray(obs.tokenized_prompt_mask[i]), np.arange(48) < n)


def test_images_state_and_actions(adapter):
    b = _batch(adapter)
    obs = jax.jit(adapter.observation)(b["images"], b["proprio"], b["tokens"], b["token_mask"])
    np.testing.assert_allclose(np.asarray(obs.images["wrist"]),
                               b["images"]["wrist"].astype(np.float64) / 255 * 2 - 1, atol=1e-6)
    assert obs.state.shape == (3, 4) and bool(jnp.all(obs.image_masks["base"]))
    a = np.random.default_rng(2).uniform(-0.8, 0.8, (3, 10, 4)).astype(np.float32)
    back = np.asarray(adapter.actions_to_env(adapter.actions_to_model(a)))
    np.testing.assert_allclose(back, a, atol=1e-5)
    # a model chunk far outside the data range is clipped to the env's bounds
    assert np.abs(np.asarray(adapter.actions_to_env(jnp.full((1, 10, 4), 50.0)))).max() == 1.0


def test_pack_pieces_property():
    rng = np.random.default_rng(3)
    pieces, host = [], [[] for _ in range(4)]
    for _ in range(3):
        ids = rng.integers(1, 99, (4, 5)).astype(np.int32)
        n = rng.integers(0, 6, 4)
        pieces.append((jnp.asarray(ids), jnp.asarray(n, jnp.int32)))
        for r in range(4):
            host[r] += list(ids[r, : n[r]])
    tok, mask = pack_pieces(pieces, 16)
    for r in range(4):
        np.testing.assert_array_equal(np.asarray(tok[r, : len(host[r])]), host[r])
        assert int(mask[r].sum()) == len(host[r])


def test_bad_inputs_are_named(adapter):
    b = _batch(adapter)
    with pytest.raises(ValueError, match=r"images\['base'\] must be uint8 \[B,32,32,3\]"):
        adapter.observation({**b["images"], "base": b["images"]["base"][:, :16]}, b["proprio"],
                            b["tokens"], b["token_mask"])
    with pytest.raises(ValueError, match="lacks 'tokens'"):
        adapter.env_observation({"images": b["images"], "proprio": b["proprio"]})
    long_mask = np.ones((1, 60), bool)
    with pytest.raises(ValueError, match="max_token_len=48"):
        adapter.check_prompt_fits(long_mask)
    with pytest.raises(ValueError, match="token_len=4"):
        task_tokenizer(encode, BOS, 4)("a long instruction text")
