"""Env <-> model adapter: images, state, the packed π0.5 prompt, actions; against host re-derivations."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sentencepiece as spm

from tempofit_jax.eval.adapter import (Adapter, StatePromptTable, discretize_state, pack_pieces,
                                       task_tokenizer)
from tempofit_jax.models.pi0 import validate_observation
from tempofit_jax.models.tokenizer import PaligemmaTokenizer, pi05_prompt, train_sentencepiece
from tempofit_jax.models.tokenizer import discretize_state as np_discretize
from tempofit_jax.train.configs import PI05_SMALL_TEST
from tempofit_jax.train.normalize import compute_norm_stats, normalize

P = 72
TEXTS = ["put the pot on it", "press red, then blue", "x"]


@pytest.fixture(scope="module")
def sp_path(tmp_path_factory):
    rng = np.random.default_rng(0)
    corpus = [pi05_prompt(t, rng.uniform(-1, 1, 4)) for t in TEXTS for _ in range(20)]
    path = tmp_path_factory.mktemp("tok") / "t.model"
    train_sentencepiece(corpus, 256, path)
    return path


@pytest.fixture(scope="module")
def adapter(sp_path):
    rng = np.random.default_rng(0)
    # wide state stats so normalized states fall outside [-1, 1] too (bins -1 and 255)
    norm = compute_norm_stats(rng.normal(size=(200, 4)) * 0.1, rng.uniform(-0.8, 0.8, (200, 4)))
    sp = spm.SentencePieceProcessor(model_file=str(sp_path))
    # a char-level test vocabulary needs a longer prompt than the suite's tokenizer
    return Adapter(PI05_SMALL_TEST.replace(max_token_len=P), norm, prompt=StatePromptTable.from_encoder(sp.encode))


def _batch(adapter, sp_path, b=3):
    rng = np.random.default_rng(1)
    sp = spm.SentencePieceProcessor(model_file=str(sp_path))
    tok = task_tokenizer(sp.encode, sp.bos_id(), 32)
    texts = TEXTS[:b]
    pairs = [tok(t) for t in texts]
    size = adapter.model.siglip.image_size
    return {
        "images": {c: rng.integers(0, 256, (b, size, size, 3), dtype=np.uint8) for c in ("base", "wrist")},
        "proprio": rng.normal(size=(b, 4)).astype(np.float32) * 0.1,
        "tokens": np.stack([p[0] for p in pairs]), "token_mask": np.stack([p[1] for p in pairs]),
        "texts": texts,
    }


def test_digitize_matches_tokenizer_module():
    x = np.linspace(-1.2, 1.2, 301).astype(np.float32)
    np.testing.assert_array_equal(np.asarray(discretize_state(jnp.asarray(x))), np_discretize(x))


def test_prompt_equals_paligemma_tokenizer(adapter, sp_path):
    """The jit-packed prompt is token for token the host tokenizer's π0.5 prompt."""
    b = _batch(adapter, sp_path)
    ref_tok = PaligemmaTokenizer(sp_path, P, discrete_state_input=True)
    f = jax.jit(adapter.observation)
    for scale in (0.1, 30.0):  # in range, and far outside [-1, 1] (bins -1 / 255)
        proprio = b["proprio"] * scale
        obs = f(b["images"], proprio, b["tokens"], b["token_mask"])
        validate_observation(adapter.model, obs)
        state = np.asarray(normalize(proprio, adapter.norm.state, adapter.norm.mode))
        want_tok, want_mask = ref_tok.tokenize(b["texts"], state)
        np.testing.assert_array_equal(np.asarray(obs.tokenized_prompt), want_tok)
        np.testing.assert_array_equal(np.asarray(obs.tokenized_prompt_mask), want_mask)


def test_images_state_and_actions(adapter, sp_path):
    b = _batch(adapter, sp_path)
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


def test_bad_inputs_are_named(adapter, sp_path):
    b = _batch(adapter, sp_path)
    with pytest.raises(ValueError, match=r"images\['base'\] must be uint8 \[B,32,32,3\]"):
        adapter.observation({**b["images"], "base": b["images"]["base"][:, :16]}, b["proprio"],
                            b["tokens"], b["token_mask"])
    with pytest.raises(ValueError, match="lacks 'tokens'"):
        adapter.env_observation({"images": b["images"], "proprio": b["proprio"]})
    long_mask = np.ones((1, 60), bool)
    with pytest.raises(ValueError, match=f"max_token_len={P}"):
        adapter.check_prompt_fits(long_mask)
    with pytest.raises(ValueError, match="token_len=4"):
        task_tokenizer(lambda t: list(range(len(t))), 2, 4)("a long instruction text")
