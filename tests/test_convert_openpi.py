"""openpi orbax checkpoints: both layouts read, written back, checked against the fixtures' listings."""

from __future__ import annotations

import ast

import jax
import ml_dtypes
import numpy as np
import orbax.checkpoint as ocp
import pytest

from tempofit_jax.convert.openpi import (load_openpi_params, openpi_layout, openpi_param_shapes,
                                          save_openpi_params)
from tempofit_jax.convert.paths import fixture_dir, shared_dir
from tempofit_jax.convert.tree import flatten, unflatten

FIXTURES = ["pi0", "pi05", "pi0_asym", "pi05_asym"]


def _listing(name: str) -> dict[str, tuple[tuple[int, ...], str]]:
    """params_tree.txt of a fixture: path -> (shape, dtype), an independent record of the tree."""
    out = {}
    for line in (fixture_dir(name) / "params_tree.txt").read_text().splitlines():
        if not line or line.startswith("#"):
            continue
        path, shape, dtype = line.split("\t")
        out[path] = (tuple(ast.literal_eval(shape)), dtype)
    return out


@pytest.fixture(scope="module")
def pi0_flat():
    return flatten(load_openpi_params(fixture_dir("pi0") / "params"))


@pytest.mark.parametrize("name", FIXTURES)
def test_load_matches_listing(name):
    flat = flatten(load_openpi_params(fixture_dir(name) / "params"))
    listing = _listing(name)
    assert set(flat) == set(listing)
    for path, (shape, dtype) in listing.items():
        assert flat[path].shape == shape, path
        assert flat[path].dtype == np.dtype(dtype), path
        assert isinstance(flat[path], np.ndarray)
    shapes = openpi_param_shapes(fixture_dir(name) / "params")
    assert {k: v[0] for k, v in shapes.items()} == {k: v[0] for k, v in listing.items()}


def test_layout_detection():
    assert openpi_layout(fixture_dir("pi0") / "params") == "openpi"
    assert openpi_layout(fixture_dir("pi0") / "params_nnx_state") == "openpi-nnx"


def test_nnx_layout_same_values_as_pure(pi0_flat):
    nnx = flatten(load_openpi_params(fixture_dir("pi0") / "params_nnx_state"))
    assert set(nnx) == set(pi0_flat)
    assert not any(k.endswith("/value") for k in nnx)
    for k, v in pi0_flat.items():
        np.testing.assert_array_equal(nnx[k], v, err_msg=k)


def test_step_dir_accepted(tmp_path, pi0_flat):
    save_openpi_params(unflatten(pi0_flat), tmp_path / "step" / "params")
    again = flatten(load_openpi_params(tmp_path / "step"))
    for k, v in pi0_flat.items():
        np.testing.assert_array_equal(again[k], v, err_msg=k)


def test_bfloat16_cast_on_read(pi0_flat):
    bf = flatten(load_openpi_params(fixture_dir("pi0") / "params", dtype="bfloat16"))
    for k, v in pi0_flat.items():
        assert bf[k].dtype == np.dtype(ml_dtypes.bfloat16)
        # independent reference: ml_dtypes' round-to-nearest-even cast of the float32 value
        np.testing.assert_array_equal(bf[k].view(np.uint16), v.astype(ml_dtypes.bfloat16).view(np.uint16))


def _openpi_style_restore(path):
    """openpi's model.restore_params, restated: one restore of metadata['params'] as np.ndarray,
    then drop a trailing 'value' from every path when all paths have it."""
    ckptr = ocp.PyTreeCheckpointer()
    meta = ckptr.metadata(path).item_metadata.tree
    item = {"params": meta["params"]}
    args = jax.tree.map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), item)
    flat = flatten(ckptr.restore(path, args=ocp.args.PyTreeRestore(item=item, restore_args=args))["params"])
    if all(k.endswith("/value") for k in flat):
        flat = {k[: -len("/value")]: v for k, v in flat.items()}
    return flat


@pytest.mark.parametrize("layout", ["openpi", "openpi-nnx"])
def test_written_checkpoints_restore_like_openpi(layout, pi0_flat, tmp_path):
    save_openpi_params(unflatten(pi0_flat), tmp_path / "params", layout=layout)
    back = _openpi_style_restore(tmp_path / "params")
    assert back.keys() == pi0_flat.keys()
    for k, v in pi0_flat.items():
        np.testing.assert_array_equal(back[k], v, err_msg=k)


def test_shared_dir_env_override(tmp_path, monkeypatch):
    (tmp_path / "fixtures" / "openpi" / "mine").mkdir(parents=True)
    monkeypatch.setenv("TEMPOFIT_SHARED", str(tmp_path))
    assert shared_dir() == tmp_path.resolve()
    assert fixture_dir("mine") == tmp_path.resolve() / "fixtures" / "openpi" / "mine"
    with pytest.raises(FileNotFoundError, match=r"fixture 'nope' not found .*\['mine'\]"):
        fixture_dir("nope")
    monkeypatch.setenv("TEMPOFIT_SHARED", str(tmp_path / "absent"))
    with pytest.raises(FileNotFoundError, match="set TEMPOFIT_SHARED"):
        shared_dir()


@pytest.mark.parametrize("fixture", ["params", "params_nnx_state"])
def test_grouped_partial_restores_same_values(fixture, pi0_flat):
    groups = []
    small = flatten(load_openpi_params(fixture_dir("pi0") / fixture, max_batch_bytes=64 * 1024,
                                       progress=lambda it: groups.extend(it) or groups))
    biggest = max(v.nbytes for v in pi0_flat.values())
    assert len(groups) > 5 and sum(len(g) for g in groups) == len(pi0_flat)
    for g in groups:  # every group fits the budget, or is one leaf too big for it
        nbytes = sum(pi0_flat[k.removesuffix("/value")].nbytes for k in g)
        assert nbytes <= 64 * 1024 or (len(g) == 1 and nbytes <= biggest)
    assert small.keys() == pi0_flat.keys()
    for k, v in pi0_flat.items():
        np.testing.assert_array_equal(small[k], v, err_msg=k)


def test_relative_paths_read_and_write(pi0_flat, tmp_path, monkeypatch):
    """orbax needs absolute paths; a user's relative path (the README's command) must still work."""
    monkeypatch.chdir(fixture_dir("pi0").parent)
    flat = flatten(load_openpi_params("pi0/params"))
    assert flat.keys() == pi0_flat.keys()
    assert all(np.array_equal(flat[k], pi0_flat[k]) for k in flat)
    monkeypatch.chdir(tmp_path)
    save_openpi_params(unflatten(flat), "rel_out")
    back = flatten(load_openpi_params("rel_out"))
    assert all(np.array_equal(back[k], pi0_flat[k]) for k in flat)


def test_writer_works_with_older_orbax_handler_signatures(pi0_flat, tmp_path, monkeypatch):
    """Regression (the GPU machine's orbax): a NumpyHandler without ``deepcopy_host_arrays`` and a
    PyTreeCheckpointHandler without ``use_compression`` must still write a readable checkpoint."""
    import tempofit_jax.convert.openpi as op

    real_numpy, real_tree, seen = ocp.type_handlers.NumpyHandler, ocp.PyTreeCheckpointHandler, []

    def old_numpy_handler(metadata_key=None):  # the constructor as older orbax has it
        seen.append("numpy")
        return real_numpy(metadata_key=metadata_key)

    def old_tree_handler(type_handler_registry=None):
        seen.append("tree")
        return real_tree(type_handler_registry=type_handler_registry)

    monkeypatch.setattr(op.ocp.type_handlers, "NumpyHandler", old_numpy_handler)
    monkeypatch.setattr(op.ocp, "PyTreeCheckpointHandler", old_tree_handler)
    small = dict(list(pi0_flat.items())[:3])
    dst = save_openpi_params(unflatten(small), tmp_path / "old_orbax")
    back = flatten(load_openpi_params(dst))
    assert set(back) == set(small) and seen == ["numpy", "tree"]
    for k in small:
        np.testing.assert_array_equal(np.asarray(back[k]), np.asarray(small[k]))
