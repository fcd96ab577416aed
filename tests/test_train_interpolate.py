"""Weight-space interpolation of two policies (``train.interpolate``): the arithmetic against a
float64 NumPy re-derivation, the compatibility checks, and the atomic bundle write."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import ml_dtypes
import numpy as np
import pytest

from tempofit_jax.convert.atomic import DestinationExistsError
from tempofit_jax.convert.tree import as_flat
from tempofit_jax.eval.bundle import load_bundle
from tempofit_jax.models.pi0 import init_params
from tempofit_jax.train import checkpoint as ckpt
from tempofit_jax.train import interpolate as interp
from tempofit_jax.train.configs import PI05_SMALL_TEST
from tempofit_jax.train.normalize import compute_norm_stats, save_norm_stats
from tempofit_jax.train.runinfo import model_config_to_json, write_json
from tempofit_jax.train.text import SUITE_TOKENIZER

REPO = Path(__file__).resolve().parents[1]


def _tree(seed):
    rng = np.random.default_rng(seed)
    return {"enc": {"w": rng.normal(size=(3, 4)).astype(np.float32), "b": rng.normal(size=(4,)).astype(np.float32)},
            "head": {"w": rng.normal(size=(4, 2)).astype(np.float32)}}


def test_interpolate_params_matches_float64():
    a, b = _tree(0), _tree(1)
    for alpha in (0.0, 0.3, 0.5, 1.0):
        got = as_flat(interp.interpolate_params(a, b, alpha))
        fa, fb = as_flat(a), as_flat(b)
        assert set(got) == set(fa)
        for k in fa:
            want = (1 - alpha) * fa[k].astype(np.float64) + alpha * fb[k].astype(np.float64)
            assert got[k].dtype == np.float32 and got[k].shape == fa[k].shape
            np.testing.assert_allclose(got[k], want, rtol=1e-6, atol=1e-7)
    # the end points are the two policies exactly
    for k, v in as_flat(interp.interpolate_params(a, b, 0.0)).items():
        np.testing.assert_array_equal(v, as_flat(a)[k])
    for k, v in as_flat(interp.interpolate_params(a, b, 1.0)).items():
        np.testing.assert_array_equal(v, as_flat(b)[k])
    # bfloat16 leaves are read as floats
    a16 = jax.tree.map(lambda x: x.astype(ml_dtypes.bfloat16), a)
    got = as_flat(interp.interpolate_params(a16, b, 0.25))
    want = 0.75 * as_flat(a16)["enc/w"].astype(np.float64) + 0.25 * as_flat(b)["enc/w"]
    np.testing.assert_allclose(got["enc/w"], want, rtol=1e-6, atol=1e-7)
    # a bfloat16 result is the float32 mix rounded once more, leaf for leaf
    f32 = as_flat(interp.interpolate_params(a16, b, 0.25))
    bf = as_flat(interp.interpolate_params(a16, b, 0.25, dtype="bfloat16"))
    for k in f32:
        assert bf[k].dtype == ml_dtypes.bfloat16
        np.testing.assert_array_equal(bf[k].view(np.uint16), f32[k].astype(ml_dtypes.bfloat16).view(np.uint16))
    with pytest.raises(ValueError, match="dtype must be 'bfloat16' or 'float32', got 'float16'"):
        interp.interpolate_params(a, b, 0.5, dtype="float16")


@pytest.mark.parametrize("alpha", [-0.1, 1.5, float("nan"), float("inf"), True, "0.5", None])
def test_bad_alpha_is_named(alpha):
    with pytest.raises(ValueError, match=r"alpha must be a finite number in \[0, 1\].*got"):
        interp.interpolate_params(_tree(0), _tree(1), alpha)


def test_mismatched_trees_are_errors():
    a, b = _tree(0), _tree(1)
    b_missing = {"enc": dict(b["enc"]), "other": b["head"]}
    with pytest.raises(ValueError, match=r"only in the first \['head/w'\].*only in the second \['other/w'\]"):
        interp.interpolate_params(a, b_missing, 0.5)
    b_shape = {"enc": dict(b["enc"]), "head": {"w": np.zeros((4, 3), np.float32)}}
    with pytest.raises(ValueError, match=r"param 'head/w': shape \(4, 2\) in the first tree, \(4, 3\) in the second"):
        interp.interpolate_params(a, b_shape, 0.5)
    b_int = {"enc": dict(b["enc"]), "head": {"w": np.zeros((4, 2), np.int32)}}
    with pytest.raises(ValueError, match=r"param 'head/w': expected a floating dtype in the second tree, got int32"):
        interp.interpolate_params(a, b_int, 0.5)


def _write_bundle(path: Path, seed: int, *, norm_seed: int = 0, supersample: int = 1) -> dict:
    """A bundle in the layout ``train.loop.train`` writes; returns its float32 params (as stored)."""
    path.mkdir(parents=True)
    params = init_params(PI05_SMALL_TEST, jax.random.key(seed))
    ckpt.export_params(params, path / "params")
    rng = np.random.default_rng(norm_seed)
    save_norm_stats(compute_norm_stats(rng.normal(size=(50, 4)), rng.uniform(-1, 1, (50, 4))), path / "norm_stats.json")
    write_json(model_config_to_json(PI05_SMALL_TEST), path / "model_config.json")
    shutil.copyfile(SUITE_TOKENIZER, path / "tokenizer.model")
    write_json({"model": "pi05_small_test", "data": {"seed": seed, "supersample": supersample}},
               path / "train_config.json")
    return as_flat(ckpt.load_params(path / "params", dtype="float32"))


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    root = tmp_path_factory.mktemp("interp")
    pa, pb = _write_bundle(root / "a", 0), _write_bundle(root / "b", 1)
    return root, pa, pb


def test_interpolate_bundles_writes_a_loadable_bundle(bundles):
    root, pa, pb = bundles
    dst = interp.interpolate_bundles(root / "a", root / "b", 0.4, root / "mix", dtype="float32")
    got = as_flat(load_bundle(dst).params)
    for k in pa:
        want = 0.6 * pa[k].astype(np.float64) + 0.4 * pb[k].astype(np.float64)
        np.testing.assert_allclose(got[k], want, rtol=1e-6, atol=1e-7)
    info = json.loads((dst / "interpolate_info.json").read_text())
    assert info["alpha"] == 0.4 and info["first"] == str(root / "a") and info["second"] == str(root / "b")
    assert json.loads((dst / "train_config.json").read_text())["data"]["seed"] == 1  # the second's
    for name in ("model_config.json", "norm_stats.json", "tokenizer.model"):
        assert (dst / name).read_bytes() == (root / "a" / name).read_bytes()
    # bfloat16 export (the default): the stored values are the float32 mix rounded to bf16
    dst16 = interp.interpolate_bundles(root / "a", root / "b", 0.4, root / "mix16")
    got16 = as_flat(ckpt.load_params(dst16 / "params", dtype=None))
    k = next(iter(got16))
    assert got16[k].dtype == ml_dtypes.bfloat16
    np.testing.assert_array_equal(got16[k], got[k].astype(ml_dtypes.bfloat16))
    # an existing destination is kept unless force
    with pytest.raises(DestinationExistsError):
        interp.interpolate_bundles(root / "a", root / "b", 0.9, dst)
    assert json.loads((dst / "interpolate_info.json").read_text())["alpha"] == 0.4
    interp.interpolate_bundles(root / "a", root / "b", 0.9, dst, dtype="float32", force=True)
    assert json.loads((dst / "interpolate_info.json").read_text())["alpha"] == 0.9


def test_incompatible_bundles_are_refused_and_write_nothing(bundles, tmp_path):
    root, _, _ = bundles
    other_norm = tmp_path / "c"
    _write_bundle(other_norm, 2, norm_seed=5)
    with pytest.raises(ValueError, match="norm_stats.json differs"):
        interp.interpolate_bundles(root / "a", other_norm, 0.5, tmp_path / "out")
    other_render = tmp_path / "d"
    _write_bundle(other_render, 3, supersample=2)
    with pytest.raises(ValueError, match="rendered differently"):
        interp.interpolate_bundles(root / "a", other_render, 0.5, tmp_path / "out")
    no_tok = tmp_path / "e"
    shutil.copytree(root / "b", no_tok)
    (no_tok / "tokenizer.model").unlink()
    with pytest.raises(FileNotFoundError, match="missing tokenizer.model"):
        interp.interpolate_bundles(root / "a", no_tok, 0.5, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_a_failed_write_leaves_no_bundle(bundles, tmp_path, monkeypatch):
    root, _, _ = bundles

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(interp, "write_json", boom)
    with pytest.raises(OSError, match="disk full"):
        interp.interpolate_bundles(root / "a", root / "b", 0.5, tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


def test_cli(bundles, tmp_path):
    root, _, _ = bundles
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "interpolate_policies.py"), str(root / "a"),
                        str(root / "b"), "--alpha", "0.5", "--out", str(tmp_path / "cli")],
                       capture_output=True, text=True, cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "cli" / "interpolate_info.json").read_text())["alpha"] == 0.5
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "interpolate_policies.py"), str(root / "a"),
                        str(root / "b"), "--alpha", "2", "--out", str(tmp_path / "bad")],
                       capture_output=True, text=True, cwd=REPO, timeout=300)
    assert r.returncode != 0 and "alpha must be a finite number" in r.stderr
    assert not (tmp_path / "bad").exists()
