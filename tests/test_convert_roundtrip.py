"""Conversion pipeline round trips on the openpi fixtures, through every on-disk format."""

from __future__ import annotations

import json

import ml_dtypes
import numpy as np
import orbax.checkpoint as ocp
import pytest

from tempofit_jax.convert.bigvision import save_bigvision_npz
from tempofit_jax.convert.openpi import load_openpi_params
from tempofit_jax.convert.ours import META_FILE, load_ours
from tempofit_jax.convert.paths import fixture_dir
from tempofit_jax.convert.pipeline import convert, detect_format
from tempofit_jax.convert.tree import flatten, read_param_listing


def _flat(path):
    return flatten(load_openpi_params(path))


def _assert_same(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.parametrize("name", ["pi0", "pi05_asym"])
def test_openpi_ours_openpi_ours_exact(name, tmp_path):
    src = fixture_dir(name) / "params"
    expected = read_param_listing(fixture_dir(name) / "params_tree.txt")
    ref = _flat(src)
    r1 = convert(src, tmp_path / "ours1", dst_format="ours", expected=expected)
    assert (r1.src_format, r1.num_leaves, r1.num_params) == ("openpi", len(ref), sum(v.size for v in ref.values()))
    meta = json.loads((tmp_path / "ours1" / META_FILE).read_text())
    assert meta["dtype"] == "float32" and meta["subset"] == "full" and meta["num_leaves"] == len(ref)
    convert(tmp_path / "ours1", tmp_path / "openpi", dst_format="openpi", expected=expected)
    assert detect_format(tmp_path / "openpi") == "openpi"
    convert(tmp_path / "openpi", tmp_path / "ours2", dst_format="ours", expected=expected)
    for p in (tmp_path / "ours1", tmp_path / "ours2"):
        _assert_same(flatten(load_ours(p)[0]), ref)
    _assert_same(_flat(tmp_path / "openpi"), ref)


def test_ours_safetensors_ours_exact(tmp_path):
    name = "pi05_asym"
    expected = read_param_listing(fixture_dir(name) / "params_tree.txt")
    convert(fixture_dir(name) / "params", tmp_path / "ours", dst_format="ours")
    convert(tmp_path / "ours", tmp_path / "m.safetensors", expected=expected)
    assert detect_format(tmp_path / "m.safetensors") == "safetensors"
    convert(tmp_path / "m.safetensors", tmp_path / "ours2", dst_format="ours", expected=expected)
    _assert_same(flatten(load_ours(tmp_path / "ours2")[0]), flatten(load_ours(tmp_path / "ours")[0]))


def test_nnx_layout_written_and_read(tmp_path):
    ref = _flat(fixture_dir("pi0") / "params")
    convert(fixture_dir("pi0") / "params_nnx_state", tmp_path / "pure", dst_format="openpi")
    _assert_same(_flat(tmp_path / "pure"), ref)
    convert(tmp_path / "pure", tmp_path / "nnx", dst_format="openpi-nnx")
    assert detect_format(tmp_path / "nnx") == "openpi-nnx"
    tree = ocp.PyTreeCheckpointer().metadata(tmp_path / "nnx").item_metadata.tree
    assert all(k.endswith("/value") for k in flatten(tree["params"]))
    _assert_same(_flat(tmp_path / "nnx"), ref)


def test_bfloat16_through_ours(tmp_path):
    ref = _flat(fixture_dir("pi05") / "params")
    r = convert(fixture_dir("pi05") / "params", tmp_path / "bf16", dst_format="ours", dtype="bfloat16")
    assert r.dtype == "bfloat16"
    params, meta = load_ours(tmp_path / "bf16")
    assert meta["dtype"] == "bfloat16"
    for k, v in flatten(params).items():
        np.testing.assert_array_equal(v.view(np.uint16), ref[k].astype(ml_dtypes.bfloat16).view(np.uint16))
    convert(tmp_path / "bf16", tmp_path / "f32", dst_format="openpi", dtype="float32")
    for k, v in _flat(tmp_path / "f32").items():
        np.testing.assert_array_equal(v, ref[k].astype(ml_dtypes.bfloat16).astype(np.float32))


def test_npz_to_paligemma_part_of_ours(tmp_path):
    name = "pi0_asym"
    ref = _flat(fixture_dir(name) / "params")
    save_bigvision_npz(ref, tmp_path / "pg.npz")
    assert detect_format(tmp_path / "pg.npz") == "bigvision-npz"
    r = convert(tmp_path / "pg.npz", tmp_path / "pg", dst_format="ours",
                expected=read_param_listing(fixture_dir(name) / "params_tree.txt"))
    assert r.subset == "paligemma"
    params, meta = load_ours(tmp_path / "pg")
    assert meta["subset"] == "paligemma"
    got = flatten(params)
    assert got and all(k.startswith(("PaliGemma/img/", "PaliGemma/llm/")) for k in got)
    assert not any("_1/" in k + "/" for k in got if k.startswith("PaliGemma/llm/"))
    for k, v in got.items():
        np.testing.assert_array_equal(v, ref[k], err_msg=k)
