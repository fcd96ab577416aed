"""init_params gives exactly openpi's param tree: fixtures' params_tree.txt and the real-size listings."""

from __future__ import annotations

import ast
import dataclasses
import os
from pathlib import Path

import jax
import numpy as np
import pytest

from tempofit_jax.config import (GEMMA_2B, GEMMA_300M, GEMMA_DUMMY, MODEL_CONFIGS, SO400M_14, Pi0Config,
                                 get_model_config)
from tempofit_jax.models import pi0


def _shared() -> Path:
    env = os.environ.get("TEMPOFIT_SHARED")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared"


OPENPI = _shared() / "fixtures" / "openpi"
FIXTURES = ["pi0", "pi05", "pi0_asym", "pi05_asym"]


def _listing(path: Path) -> tuple[dict[str, tuple[tuple[int, ...], str]], int | None]:
    """path -> (shape, dtype) from a params_tree.txt-style listing, and the stated total."""
    out, total = {}, None
    for line in path.read_text().splitlines():
        if line.startswith("# total"):
            total = int(line.split()[-1])
        if not line or line.startswith("#"):
            continue
        name, shape, dtype = line.split("\t")
        out[name] = (tuple(ast.literal_eval(shape)), dtype)
    return out, total


def _ours(config: Pi0Config) -> dict[str, tuple[tuple[int, ...], str]]:
    shapes = pi0.param_shapes(config)
    flat = jax.tree_util.tree_flatten_with_path(shapes)[0]
    return {"/".join(k.key for k in path): (tuple(x.shape), np.dtype(x.dtype).name) for path, x in flat}


def _assert_same(ours, want, total):
    assert sorted(set(want) - set(ours)) == [], "missing in ours"
    assert sorted(set(ours) - set(want)) == [], "unexpected in ours"
    bad = {k: (ours[k], want[k]) for k in want if ours[k] != want[k]}
    assert bad == {}
    if total is not None:
        assert sum(int(np.prod(s)) for s, _ in ours.values()) == total


@pytest.mark.parametrize("name", FIXTURES)
def test_tree_matches_fixture_listing(name):
    config = Pi0Config.from_fixture(OPENPI / name / "config.json")
    want, total = _listing(OPENPI / name / "params_tree.txt")
    _assert_same(_ours(config), want, total)


def _dummy_unpatched(pi05: bool) -> Pi0Config:
    return Pi0Config(pi05=pi05, paligemma=GEMMA_DUMMY, action_expert=GEMMA_DUMMY, siglip=SO400M_14)


@pytest.mark.parametrize("listing, config", [
    ("pi0_gemma_2b+gemma_300m+So400m14.txt", get_model_config("pi0")),
    ("pi05_gemma_2b+gemma_300m+So400m14.txt", get_model_config("pi05")),
    ("pi0_dummy+dummy+So400m14_unpatched.txt", _dummy_unpatched(False)),
    ("pi05_dummy+dummy+So400m14_unpatched.txt", _dummy_unpatched(True)),
])
def test_tree_matches_real_size_listing(listing, config):
    want, total = _listing(OPENPI / "param_trees" / listing)
    _assert_same(_ours(config), want, total)


def test_pi05_libero_tree_equals_pi05():
    # The horizon and token length do not change any parameter shape.
    assert _ours(get_model_config("pi05_libero")) == _ours(get_model_config("pi05"))


def test_registry_real_dims():
    for name, ah, t, pi05 in (("pi0", 50, 48, False), ("pi05", 50, 200, True), ("pi05_libero", 10, 200, True)):
        c = MODEL_CONFIGS[name]
        assert (c.action_horizon, c.max_token_len, c.pi05, c.action_dim) == (ah, t, pi05, 32)
        assert (c.paligemma, c.action_expert, c.siglip) == (GEMMA_2B, GEMMA_300M, SO400M_14)
        assert c.prefix_len == 3 * 256 + t and c.suffix_len == ah + (0 if pi05 else 1)
    with pytest.raises(KeyError, match="unknown model config 'nope'"):
        get_model_config("nope")
    assert get_model_config("pi05", dtype="bfloat16").dtype == "bfloat16"


def test_from_fixture_reads_dims():
    c = Pi0Config.from_fixture(OPENPI / "pi0_asym" / "config.json")
    assert (c.paligemma.width, c.action_expert.width, c.action_expert.mlp_dim) == (96, 48, 80)
    assert (c.siglip.width, c.siglip.num_heads, c.siglip.patch_size, c.siglip.image_size) == (64, 4, 14, 224)
    assert (c.vocab_size, c.max_token_len, c.action_horizon, c.prefix_len, c.suffix_len) == (1024, 16, 10, 784, 11)


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="action_expert.depth"):
        Pi0Config(pi05=True, paligemma=GEMMA_2B, action_expert=dataclasses.replace(GEMMA_300M, depth=3))
    with pytest.raises(ValueError, match="Pi0Config.dtype"):
        get_model_config("pi0", dtype="float16")
    with pytest.raises(ValueError, match="image_size"):
        dataclasses.replace(SO400M_14, image_size=100)


def test_init_params_numpy_has_the_tree_and_statistics():
    """The NumPy init gives init_params' exact tree (paths, shapes, dtypes), deterministic per
    seed, with norm scales around 1 and fan-in scaled kernels."""
    cfg = MODEL_CONFIGS["pi05_tiny"]
    a, b = pi0.init_params_numpy(cfg, 3), pi0.init_params_numpy(cfg, 3)
    want = pi0.param_shapes(cfg)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(want)
    for x, s in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(want)):
        assert x.shape == s.shape and x.dtype == s.dtype
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))
    scale = np.asarray(a["PaliGemma"]["llm"]["final_norm"]["scale"])
    assert abs(scale.mean() - 1.0) < 0.1
    w = np.asarray(a["PaliGemma"]["llm"]["layers"]["mlp"]["linear"])  # [L, mlp, width]
    assert abs(w.std() * np.sqrt(w.shape[-2]) - 1.0) < 0.1
    c = pi0.init_params_numpy(cfg, 4)
    assert not np.array_equal(np.asarray(c["action_in_proj"]["kernel"]), np.asarray(a["action_in_proj"]["kernel"]))
