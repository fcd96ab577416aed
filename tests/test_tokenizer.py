"""PaliGemma prompt tokenizer: formats, state bins vs a float64 re-derivation and openpi's own
digitized states, padding / mask, over-long prompts, bad input, the trainer."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import sentencepiece as spm
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from tempofit_jax.convert.paths import fixture_dir
from tempofit_jax.models.tokenizer import (PaligemmaTokenizer, clean_text, discretize_state, pi05_prompt,
                                           train_sentencepiece)

TEXTS = ["pick up the red block and put it in the bowl", "open the top drawer", "press the button twice",
         "Task: stack the cups, State: 12 200 3 77;\nAction: ", "put both bowls on the plate"]


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("spm") / "tiny.model"
    size = train_sentencepiece(TEXTS, 128, path)
    assert 0 < size <= 128
    return path


@pytest.fixture(scope="module")
def sp(model_path):
    return spm.SentencePieceProcessor(model_file=str(model_path))


def _ref_bins(x) -> np.ndarray:
    """Independent exact re-derivation of openpi's 256 bins of width 2/256 over [-1, 1]:
    bin = floor((x + 1) * 128) in exact rational arithmetic, -1 below -1, at most 255."""
    out = []
    for v in np.asarray(x, np.float64).reshape(-1).tolist():
        q = (Fraction(v) + 1) * 128
        out.append(-1 if q < 0 else min(math.floor(q), 255))
    return np.asarray(out, np.int64).reshape(np.shape(x))


def test_trainer_special_ids_and_coverage(model_path, sp):
    assert (sp.pad_id(), sp.eos_id(), sp.bos_id(), sp.unk_id()) == (0, 1, 2, 3)
    assert sp.piece_to_id("\n") == 4
    text = "Task: 0 1 2 3 4 5 6 7 8 9, go; now: (yes)!\nAction: "
    ids = sp.encode(text)
    assert sp.unk_id() not in ids and sp.decode(ids) == text
    assert not [p for p in model_path.parent.iterdir() if p.name != model_path.name]  # no temp files left


def test_pi0_format(model_path, sp):
    tok = PaligemmaTokenizer(model_path, 32, discrete_state_input=False)
    raw = "  open_the top\ndrawer "
    tokens, mask = tok.tokenize([raw, "press the button twice"])
    assert tokens.dtype == np.int32 and mask.dtype == np.bool_ and tokens.shape == mask.shape == (2, 32)
    want = [sp.bos_id()] + sp.encode("open the top drawer") + sp.encode("\n")
    n = len(want)
    assert tokens[0, :n].tolist() == want
    assert mask[0, :n].all() and not mask[0, n:].any() and (tokens[0, n:] == 0).all()
    assert sp.decode(tokens[0, 1:n].tolist()) == "open the top drawer\n"


def test_cleaning_rules():
    assert clean_text("  a_b\nc_d  ") == "a b c d"
    assert clean_text(" Open_Drawer ", lowercase=True) == "open drawer"
    assert clean_text("Keep Case") == "Keep Case"  # openpi's PaligemmaTokenizer does not lowercase


def test_pi05_format(model_path, sp):
    tok = PaligemmaTokenizer(model_path, 96, discrete_state_input=True)
    states = np.array([[-1.0, -0.999, 0.0, 0.5, 0.99999, 1.0], [0.25, -0.25, 0.1, -0.1, 0.7, -0.7]], np.float32)
    tokens, mask = tok.tokenize(["stack_the cups", "open the top drawer"], states)
    for i, text in enumerate(["stack the cups", "open the top drawer"]):
        bins = " ".join(str(b) for b in _ref_bins(states[i]))
        want_str = f"Task: {text}, State: {bins};\nAction: "
        ids = tokens[i][mask[i]].tolist()
        assert ids[0] == sp.bos_id()
        assert ids[1:] == sp.encode(want_str)
        assert sp.decode(ids[1:]) == want_str
    assert pi05_prompt("a_b", np.array([0.0])) == "Task: a b, State: 128;\nAction: "


@settings(max_examples=200, deadline=None)
@given(arrays(np.float64, st.integers(1, 40), elements=st.floats(-1.5, 1.5, allow_nan=False)))
def test_discretize_matches_reference(x):
    np.testing.assert_array_equal(discretize_state(x), _ref_bins(x))


def test_discretize_bin_edges():
    k = np.arange(257)
    edges = -1.0 + k / 128.0  # exact in binary: each edge starts bin k (256 -> clipped to 255)
    np.testing.assert_array_equal(discretize_state(edges), np.minimum(k, 255))
    np.testing.assert_array_equal(discretize_state(np.nextafter(edges[1:], -np.inf)), k[:-1])
    assert discretize_state(np.array([-1.0000001, 3.0])).tolist() == [-1, 255]


@pytest.mark.parametrize("name", ["pi05", "pi05_asym"])
def test_discretize_matches_openpi_fixture(name):
    with np.load(fixture_dir(name) / "reference.npz") as ref:
        np.testing.assert_array_equal(discretize_state(ref["state"]), ref["discretized_state"])


def test_overlong_prompt(model_path, sp):
    text = "pick up the red block and put it in the bowl"
    n = len(sp.encode(text)) + 2
    tok = PaligemmaTokenizer(model_path, n - 1, discrete_state_input=False)
    with pytest.raises(ValueError, match=r"prompts\[1\]: .* exceed max_token_len"):
        tok.tokenize(["open", text])
    cut = PaligemmaTokenizer(model_path, n - 1, discrete_state_input=False, truncate=True)
    with pytest.warns(UserWarning, match="truncating"):
        tokens, mask = cut.tokenize([text])
    full = [sp.bos_id()] + sp.encode(text) + sp.encode("\n")
    assert tokens[0].tolist() == full[: n - 1] and mask.all()
    exact = PaligemmaTokenizer(model_path, n, discrete_state_input=False)
    tokens, mask = exact.tokenize([text])  # exactly max_token_len fits
    assert tokens[0].tolist() == full and mask.all()


def test_bad_inputs(model_path, tmp_path):
    pi05 = PaligemmaTokenizer(model_path, 64, discrete_state_input=True)
    pi0 = PaligemmaTokenizer(model_path, 64, discrete_state_input=False)
    with pytest.raises(ValueError, match="states: required"):
        pi05.tokenize(["a"])
    with pytest.raises(ValueError, match=r"states: expected shape \[B=2, state_dim\], got \(3, 4\)"):
        pi05.tokenize(["a", "b"], np.zeros((3, 4)))
    with pytest.raises(ValueError, match="NaN"):
        pi05.tokenize(["a"], np.array([[0.0, np.nan]]))
    with pytest.raises(TypeError, match="floating-point"):
        pi05.tokenize(["a"], np.array([[1, 2]]))
    with pytest.raises(ValueError, match="π0 reads the state"):
        pi0.tokenize(["a"], np.zeros((1, 3)))
    with pytest.raises(TypeError, match="list of str"):
        pi0.tokenize("open the drawer")
    with pytest.raises(TypeError, match="expected str"):
        pi0.tokenize([3])
    with pytest.raises(FileNotFoundError, match="paligemma_tokenizer.model"):
        PaligemmaTokenizer(tmp_path / "missing.model", 8, discrete_state_input=False)
    (tmp_path / "junk.model").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a SentencePiece model"):
        PaligemmaTokenizer(tmp_path / "junk.model", 8, discrete_state_input=False)
    with pytest.raises(ValueError, match="max_token_len"):
        PaligemmaTokenizer(model_path, 0, discrete_state_input=False)


def test_from_config(model_path, sp):
    from tempofit_jax.config import get_model_config

    cfg = get_model_config("pi05_tiny", max_token_len=80)
    tok = PaligemmaTokenizer.from_config(model_path, cfg)
    assert tok.max_token_len == 80 and tok.discrete_state_input == cfg.discrete_state_input
    tokens, _ = tok.tokenize(["open the top drawer"], np.zeros((1, cfg.action_dim), np.float32))
    assert tokens.shape == (1, 80) and tokens.max() < cfg.vocab_size
    with pytest.raises(ValueError, match=r"has \d+ pieces but the model's embedding table has vocab_size=16"):
        PaligemmaTokenizer.from_config(model_path, cfg.replace(vocab_size=16))
