"""big_vision PaliGemma npz: archives written here with np.savez in big_vision's key format
(scanned and unscanned, float32 and |V2 bfloat16) read into the PaliGemma part of our params,
and ours -> npz."""

from __future__ import annotations

import re

import ml_dtypes
import numpy as np
import pytest

from tempofit_jax.convert.bigvision import load_bigvision_npz, save_bigvision_npz
from tempofit_jax.convert.openpi import load_openpi_params
from tempofit_jax.convert.paths import fixture_dir
from tempofit_jax.convert.tree import ConversionError, flatten


@pytest.fixture(scope="module")
def full():
    return flatten(load_openpi_params(fixture_dir("pi05_asym") / "params"))


def _expert_or_head(path: str) -> bool:
    """Independent rule: PaliGemma = img/* and the non-'_1' llm leaves; the rest is π0's."""
    if not path.startswith("PaliGemma/"):
        return True
    return path.startswith("PaliGemma/llm/") and "_1/" in path + "/"


@pytest.fixture(scope="module")
def paligemma(full):
    return {k: v for k, v in full.items() if not _expert_or_head(k)}


def _bv_key(path: str) -> str:
    return "params/" + path[len("PaliGemma/"):]


def test_reads_scanned_npz(paligemma, tmp_path):
    np.savez(tmp_path / "pg.npz", **{_bv_key(k): v for k, v in paligemma.items()})
    got = flatten(load_bigvision_npz(tmp_path / "pg.npz"))
    assert got.keys() == paligemma.keys()
    for k, v in paligemma.items():
        np.testing.assert_array_equal(got[k], v, err_msg=k)


def test_reads_unrooted_unscanned_bf16_npz(paligemma, tmp_path):
    arrays = {}
    for k, v in paligemma.items():
        name = k[len("PaliGemma/"):]
        m = re.match(r"^(img/Transformer/encoderblock|llm/layers)/(.+)$", name)
        v16 = v.astype(ml_dtypes.bfloat16)
        if m:
            for i in range(v.shape[0]):
                arrays[f"{m.group(1)}_{i}/{m.group(2)}"] = v16[i]
        else:
            arrays[name] = v16
    np.savez(tmp_path / "pg16.npz", **arrays)
    with np.load(tmp_path / "pg16.npz") as z:
        assert z[next(iter(arrays))].dtype.kind == "V"  # how NumPy stores bfloat16
    got = flatten(load_bigvision_npz(tmp_path / "pg16.npz"))
    assert got.keys() == paligemma.keys()
    for k, v in paligemma.items():
        assert got[k].dtype == np.dtype(ml_dtypes.bfloat16)
        np.testing.assert_array_equal(got[k].view(np.uint16), v.astype(ml_dtypes.bfloat16).view(np.uint16))
    f32 = flatten(load_bigvision_npz(tmp_path / "pg16.npz", dtype="float32"))
    assert {v.dtype for v in f32.values()} == {np.dtype(np.float32)}


def test_writes_npz(full, paligemma, tmp_path):
    dst, left_out = save_bigvision_npz(full, tmp_path / "out.npz")
    assert set(left_out) == {k for k in full if _expert_or_head(k)}
    with np.load(dst) as z:
        assert set(z.files) == {_bv_key(k) for k in paligemma}
        for k, v in paligemma.items():
            np.testing.assert_array_equal(z[_bv_key(k)], v, err_msg=k)
    save_bigvision_npz(full, tmp_path / "out16.npz", dtype="bfloat16")
    back = flatten(load_bigvision_npz(tmp_path / "out16.npz"))
    for k, v in paligemma.items():
        np.testing.assert_array_equal(back[k].view(np.uint16), v.astype(ml_dtypes.bfloat16).view(np.uint16))


def test_bad_archives(paligemma, tmp_path):
    arrays = {_bv_key(k): v for k, v in paligemma.items()}
    np.savez(tmp_path / "extra.npz", **arrays, **{"params/txt/head/kernel": np.zeros((2, 2), np.float32)})
    with pytest.raises(ConversionError, match=r"outside img/ and llm/.*txt/head/kernel"):
        load_bigvision_npz(tmp_path / "extra.npz")
    gap = {k: v for k, v in arrays.items() if not k.startswith("params/img/Transformer/encoderblock/")}
    gap["params/img/Transformer/encoderblock_0/LayerNorm_0/scale"] = np.ones(3, np.float32)
    gap["params/img/Transformer/encoderblock_2/LayerNorm_0/scale"] = np.ones(3, np.float32)
    np.savez(tmp_path / "gap.npz", **gap)
    with pytest.raises(ConversionError, match=r"indices \[0, 2\]"):
        load_bigvision_npz(tmp_path / "gap.npz")
    np.savez(tmp_path / "ints.npz", **{**arrays, "params/img/head/bias": np.zeros(3, np.int32)})
    with pytest.raises(TypeError, match="params/img/head/bias: expected a floating-point parameter, found dtype int32"):
        load_bigvision_npz(tmp_path / "ints.npz")
    raw = (tmp_path / "extra.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ConversionError, match="truncated or corrupted"):
        load_bigvision_npz(tmp_path / "cut.npz")
