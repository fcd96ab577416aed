"""Bad input: missing / extra keys, wrong shapes and dtypes, damaged checkpoints, existing
destinations, and failures mid-write (no destination, no temporary left behind)."""

from __future__ import annotations

import json
import shutil

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from safetensors.numpy import load_file, save_file

from tempofit_jax.convert import pytorch
from tempofit_jax.convert.atomic import DestinationExistsError
from tempofit_jax.convert.openpi import load_openpi_params
from tempofit_jax.convert.ours import META_FILE, load_ours, save_ours
from tempofit_jax.convert.paths import fixture_dir
from tempofit_jax.convert.pipeline import convert
from tempofit_jax.convert.pytorch import load_torch_params, save_torch_params
from tempofit_jax.convert.tree import ConversionError, flatten, read_param_listing, unflatten, validate_params

NAME = "pi0"
Q = "PaliGemma/llm/layers/attn/q_einsum/w"


@pytest.fixture(scope="module")
def flat():
    return flatten(load_openpi_params(fixture_dir(NAME) / "params"))


@pytest.fixture(scope="module")
def expected():
    return read_param_listing(fixture_dir(NAME) / "params_tree.txt")


def _leftovers(directory):
    return [p.name for p in directory.iterdir() if ".tmp-" in p.name or ".old-" in p.name]


def test_validate_names_path_expected_found(flat, expected):
    validate_params(flat, expected)
    missing = {k: v for k, v in flat.items() if k != Q}
    with pytest.raises(ConversionError, match=r"missing key 'PaliGemma/llm/layers/attn/q_einsum/w' \(expected shape "
                                              r"\(4, 8, 64, 16\) float32\)"):
        validate_params(missing, expected)
    with pytest.raises(ConversionError, match=r"unexpected key 'extra/kernel' \(found shape \(2, 3\)\)"):
        validate_params({**flat, "extra/kernel": np.zeros((2, 3), np.float32)}, expected)
    with pytest.raises(ConversionError, match=r"wrong shape at 'PaliGemma/llm/layers/attn/q_einsum/w': expected "
                                              r"\(4, 8, 64, 16\), found \(4, 8, 64, 8\)"):
        validate_params({**flat, Q: flat[Q][..., :8]}, expected)
    with pytest.raises(ConversionError, match=r"wrong dtype at 'PaliGemma/llm/layers/attn/q_einsum/w': expected "
                                              r"float32, found float16"):
        validate_params({**flat, Q: flat[Q].astype(np.float16)}, expected)
    nested = jax.tree.map(lambda s: s, unflatten(expected))
    validate_params(unflatten(flat), nested)  # nested trees work as well


def test_pipeline_rejects_bad_trees(flat, expected, tmp_path):
    save_ours(unflatten({k: v for k, v in flat.items() if k != Q}), tmp_path / "missing")
    with pytest.raises(ConversionError, match="missing key 'PaliGemma/llm/layers/attn/q_einsum/w'"):
        convert(tmp_path / "missing", tmp_path / "out", dst_format="openpi", expected=expected)
    save_ours(unflatten({**flat, "state_proj/extra": np.zeros(3, np.float32)}), tmp_path / "extra")
    with pytest.raises(ConversionError, match=r"unexpected key 'state_proj/extra' \(found shape \(3,\)\)"):
        convert(tmp_path / "extra", tmp_path / "out", dst_format="openpi", expected=expected)
    bad = dict(flat)
    bad["state_proj/kernel"] = np.zeros((9, 64), np.float32)
    save_ours(unflatten(bad), tmp_path / "shape")
    with pytest.raises(ConversionError, match=r"wrong shape at 'state_proj/kernel': expected \(8, 64\), found \(9, 64\)"):
        convert(tmp_path / "shape", tmp_path / "out", dst_format="openpi", expected=expected)
    assert not (tmp_path / "out").exists() and not _leftovers(tmp_path)


def test_wrong_dtypes(flat, tmp_path):
    ints = {**flat, "state_proj/bias": np.arange(64, dtype=np.int32)}
    with pytest.raises(TypeError, match="state_proj/bias: expected a floating-point parameter, found dtype int32"):
        save_torch_params(ints, tmp_path / "i.safetensors", dtype="float32")
    save_torch_params(flat, tmp_path / "ok.safetensors")
    sd = load_file(str(tmp_path / "ok.safetensors"))
    sd["state_proj.bias"] = np.arange(64, dtype=np.int32)
    save_file(sd, str(tmp_path / "int.safetensors"))
    with pytest.raises(TypeError, match="state_proj.bias: expected a floating-point parameter, found dtype int32"):
        load_torch_params(tmp_path / "int.safetensors", dims=pytorch.TorchDims(16, 16, 3))
    del sd["state_proj.bias"]
    save_file(sd, str(tmp_path / "missing.safetensors"))
    with pytest.raises(ConversionError, match=r"missing keys \['state_proj.bias'\]"):
        load_torch_params(tmp_path / "missing.safetensors", dims=pytorch.TorchDims(16, 16, 3))
    sd["state_proj.bias"] = np.zeros(64, np.float32)
    sd["extra_head.weight"] = np.zeros((2, 2), np.float32)
    save_file(sd, str(tmp_path / "extra.safetensors"))
    with pytest.raises(ConversionError, match=r"unexpected keys \['extra_head.weight'\]"):
        load_torch_params(tmp_path / "extra.safetensors", dims=pytorch.TorchDims(16, 16, 3))
    sd.pop("extra_head.weight")
    key = "paligemma_with_expert.paligemma.model.language_model.layers.2.mlp.down_proj.weight"
    sd[key] = sd[key][:, :100]
    save_file(sd, str(tmp_path / "shape.safetensors"))
    with pytest.raises(ConversionError, match=r"layers.2.mlp.down_proj.weight has shape \(64, 100\), expected "
                                              r"\(64, 128\)"):
        load_torch_params(tmp_path / "shape.safetensors", dims=pytorch.TorchDims(16, 16, 3))
    mixed = {**flat, "state_proj/bias": flat["state_proj/bias"].astype(np.float16)}
    with pytest.raises(ConversionError, match=r"single dtype.*\['float16', 'float32'\]"):
        save_ours(unflatten(mixed), tmp_path / "mixed")
    with pytest.raises(ValueError, match="dtype: expected one of"):
        convert(fixture_dir(NAME) / "params", tmp_path / "x", dst_format="ours", dtype="float16")


def test_damaged_orbax_checkpoint(tmp_path):
    src = fixture_dir(NAME) / "params"
    no_meta = shutil.copytree(src, tmp_path / "no_meta")
    (no_meta / "_METADATA").unlink()
    with pytest.raises(ConversionError, match="no _METADATA file"):
        load_openpi_params(no_meta)
    cut = shutil.copytree(src, tmp_path / "cut")
    for f in cut.rglob("*"):
        if f.is_file() and f.parent.name == "d":
            f.write_bytes(f.read_bytes()[:100])
    with pytest.raises(ConversionError, match="truncated or corrupted"):
        load_openpi_params(cut)
    no_manifest = shutil.copytree(src, tmp_path / "no_manifest")
    for f in no_manifest.rglob("manifest.ocdbt"):
        f.unlink()
    with pytest.raises(ConversionError, match="truncated or corrupted"):
        load_openpi_params(no_manifest)
    bad_meta = shutil.copytree(src, tmp_path / "bad_meta")
    (bad_meta / "_METADATA").write_text("{not json")
    with pytest.raises(ConversionError, match="metadata of .*bad_meta"):
        load_openpi_params(bad_meta)


def test_damaged_ours_and_safetensors(flat, tmp_path):
    save_ours(unflatten(flat), tmp_path / "ours")
    meta = json.loads((tmp_path / "ours" / META_FILE).read_text())
    (tmp_path / "ours" / META_FILE).write_text(json.dumps({**meta, "num_params": meta["num_params"] + 1}))
    with pytest.raises(ConversionError, match="do not match tempofit_checkpoint.json"):
        load_ours(tmp_path / "ours")
    (tmp_path / "ours" / META_FILE).write_text(json.dumps({**meta, "dtype": "float16"}))
    with pytest.raises(ConversionError, match="dtype must be one of"):
        load_ours(tmp_path / "ours")
    save_torch_params(flat, tmp_path / "m.safetensors")
    raw = (tmp_path / "m.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(raw[: len(raw) - 100])
    with pytest.raises(ConversionError, match="truncated or corrupted"):
        load_torch_params(tmp_path / "cut.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"\x00" * 64)
    with pytest.raises(ConversionError, match="not a readable safetensors file"):
        load_torch_params(tmp_path / "junk.safetensors")


def test_existing_destination(flat, tmp_path):
    dst = tmp_path / "dst"
    dst.mkdir()
    (dst / "keep.txt").write_text("old")
    with pytest.raises(DestinationExistsError, match="pass force=True"):
        convert(fixture_dir(NAME) / "params", dst, dst_format="ours")
    assert (dst / "keep.txt").read_text() == "old"
    convert(fixture_dir(NAME) / "params", dst, dst_format="ours", force=True)
    assert not (dst / "keep.txt").exists() and (dst / META_FILE).is_file()
    assert not _leftovers(tmp_path)


def test_failure_mid_write_leaves_nothing(flat, tmp_path, monkeypatch):
    calls = {"n": 0}
    real = pytorch.Op.fwd

    def failing(self, x):
        calls["n"] += 1
        if calls["n"] == 20:
            raise RuntimeError("disk full (simulated)")
        return real(self, x)

    monkeypatch.setattr(pytorch.Op, "fwd", failing)
    with pytest.raises(RuntimeError, match="simulated"):
        convert(fixture_dir(NAME) / "params", tmp_path / "m.safetensors")
    assert not (tmp_path / "m.safetensors").exists() and not _leftovers(tmp_path)
    monkeypatch.undo()

    def failing_save(self, *a, **k):
        raise OSError("interrupted (simulated)")

    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "keep.txt").write_text("old")
    monkeypatch.setattr(ocp.Checkpointer, "save", failing_save)
    with pytest.raises(OSError, match="simulated"):
        convert(fixture_dir(NAME) / "params", tmp_path / "old", dst_format="ours", force=True)
    assert (tmp_path / "old" / "keep.txt").read_text() == "old" and not _leftovers(tmp_path)


def test_orbax_save_makes_no_host_copy(tmp_path):
    """Our orbax saves must not duplicate the params in memory (orbax deep-copies host arrays by
    default; a 3B float32 model would need twice 13 GB). NumPy allocations are traced."""
    import tracemalloc

    from tempofit_jax.convert.openpi import save_openpi_params

    params = {f"layer{i}": {"w": np.ones(2**20, np.float32)} for i in range(8)}  # 32 MiB
    tracemalloc.start()
    try:
        save_openpi_params(params, tmp_path / "p")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 4 * 2**20, f"save allocated {peak / 2**20:.1f} MiB of NumPy memory for 32 MiB of params"
    back = flatten(load_openpi_params(tmp_path / "p"))
    assert back.keys() == {f"layer{i}/w" for i in range(8)} and all((v == 1).all() for v in back.values())
