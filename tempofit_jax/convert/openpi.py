"""openpi orbax checkpoints <-> our params (a nested dict, openpi's pure-dict layout).

Two on-disk layouts are read, told apart from the checkpoint metadata:
  * ``openpi``: released ``.../params`` checkpoints, ``{"params": pure_dict}``;
  * ``openpi-nnx``: training checkpoints saved from an ``nnx.State``, where every key path ends
    in an extra ``value`` entry (``params/.../w/value``).
``save_openpi_params`` writes the released layout, which openpi's ``restore_params`` reads.
"""

from __future__ import annotations

import inspect

import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Literal

import numpy as np
import orbax.checkpoint as ocp

from tempofit_jax.convert.atomic import atomic_path
from tempofit_jax.convert.dtypes import cast_leaf, resolve_dtype
from tempofit_jax.convert.tree import ConversionError, as_flat, flatten, unflatten

OpenpiLayout = Literal["openpi", "openpi-nnx"]
_ROOT = "params"
_NNX_SUFFIX = "value"


def resolve_checkpoint_dir(path: str | os.PathLike) -> Path:
    """The orbax directory for ``path``: ``path`` itself, or ``path/params`` (an openpi step dir).

    Always absolute: orbax silently fails to read the metadata of a relative path."""
    path = Path(path).expanduser().absolute()
    if not path.exists():
        raise FileNotFoundError(f"openpi checkpoint {path} does not exist")
    if (path / "_METADATA").is_file():
        return path
    if (path / _ROOT / "_METADATA").is_file():
        return path / _ROOT
    raise ConversionError(f"{path} is not an orbax PyTree checkpoint: no _METADATA file in it "
                          f"or in {path / _ROOT} (truncated or not a checkpoint?)")


def _metadata_tree(ckpt_dir: Path) -> dict[str, Any]:
    try:
        meta = ocp.PyTreeCheckpointer().metadata(ckpt_dir)
        tree = getattr(meta, "item_metadata", meta)
        tree = getattr(tree, "tree", tree)
        if not isinstance(tree, dict) and hasattr(tree, "keys"):
            tree = {k: tree[k] for k in tree.keys()}
    except Exception as e:  # orbax raises assorted errors for damaged metadata
        raise ConversionError(f"cannot read the orbax metadata of {ckpt_dir}: {type(e).__name__}: {e}") from e
    if tree is None:
        raise ConversionError(f"orbax could not read the tree metadata of {ckpt_dir} "
                              "(truncated or corrupted checkpoint?)")
    if not isinstance(tree, dict) or _ROOT not in tree:
        keys = sorted(tree) if isinstance(tree, dict) else type(tree).__name__
        raise ConversionError(f"{ckpt_dir}: expected top-level item {_ROOT!r} in the checkpoint, found {keys}")
    return tree


def _layout_of(flat_keys: list[str], where: Path) -> OpenpiLayout:
    ends = [k.rsplit("/", 1)[-1] == _NNX_SUFFIX for k in flat_keys]
    if all(ends):
        return "openpi-nnx"
    if any(ends):
        bad = [k for k, e in zip(flat_keys, ends) if e][:3]
        raise ConversionError(f"{where}: some but not all paths end in {_NNX_SUFFIX!r} (e.g. {bad}); "
                              "neither the pure-dict nor the nnx.State layout")
    return "openpi"


def openpi_layout(path: str | os.PathLike) -> OpenpiLayout:
    """Which of the two openpi layouts the checkpoint at ``path`` uses (from metadata only)."""
    ckpt_dir = resolve_checkpoint_dir(path)
    return _layout_of(list(flatten(_metadata_tree(ckpt_dir)[_ROOT])), ckpt_dir)


def openpi_param_shapes(path: str | os.PathLike) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """Flat ``{path: (shape, dtype)}`` of the params (no root, no ``value`` suffix) without reading data."""
    ckpt_dir = resolve_checkpoint_dir(path)
    flat = flatten(_metadata_tree(ckpt_dir)[_ROOT])
    strip = _layout_of(list(flat), ckpt_dir) == "openpi-nnx"
    return {(k.rsplit("/", 1)[0] if strip else k): (tuple(m.shape), np.dtype(m.dtype)) for k, m in flat.items()}


DEFAULT_BATCH_BYTES = 256 * 2**20


def _batches(flat_meta: dict[str, Any], max_bytes: int) -> list[list[str]]:
    """Group leaves (in order) into restore calls of at most ``max_bytes`` (a bigger leaf alone)."""
    out: list[list[str]] = []
    size = 0
    for key, m in flat_meta.items():
        nbytes = int(np.prod(m.shape, dtype=np.int64)) * np.dtype(m.dtype).itemsize
        if not out or size + nbytes > max_bytes:
            out.append([])
            size = 0
        out[-1].append(key)
        size += nbytes
    return out


def load_openpi_params(path: str | os.PathLike, *, dtype: str | None = None, max_batch_bytes: int = DEFAULT_BATCH_BYTES,
                       progress: Callable[[Iterable], Iterable] = lambda x: x) -> dict[str, Any]:
    """Read an openpi orbax checkpoint (either layout, autodetected) as our nested param dict.

    Args:
      path: the orbax directory (``.../params``) or its parent step directory.
      dtype: ``"float32"`` / ``"bfloat16"`` to cast while reading, or None to keep the stored dtype.
      max_batch_bytes: leaves are restored in groups of at most this many stored bytes.
      progress: a wrapper for the iteration over groups (e.g. tqdm).

    Returns:
      nested dict of ``np.ndarray`` without the ``params`` root and without the nnx ``value``
      suffix, e.g. ``out["PaliGemma"]["llm"]["layers"]["attn"]["q_einsum"]["w"]`` ``[L,N,D,H]``.

    Peak memory: the output params plus the stored (compressed) bytes of the group being read
    (a leaf larger than ``max_batch_bytes`` is read alone), never two copies of the model.
    """
    ckpt_dir = resolve_checkpoint_dir(path)
    flat_meta = flatten(_metadata_tree(ckpt_dir)[_ROOT])
    layout = _layout_of(list(flat_meta), ckpt_dir)
    target = resolve_dtype(dtype)
    checkpointer = ocp.PyTreeCheckpointer()
    out: dict[str, Any] = {}
    for group in progress(_batches(flat_meta, max_batch_bytes)):
        item = {_ROOT: unflatten({k: flat_meta[k] for k in group})}
        args = {_ROOT: unflatten({k: ocp.RestoreArgs(restore_type=np.ndarray, dtype=target) for k in group})}
        try:
            restored = flatten(checkpointer.restore(ckpt_dir, args=ocp.args.PyTreeRestore(
                item=item, restore_args=args, partial_restore=len(group) < len(flat_meta)))[_ROOT])
        except Exception as e:  # tensorstore / orbax errors for missing or corrupt array data
            raise ConversionError(f"cannot read the arrays {group[:3]} of openpi checkpoint {ckpt_dir} "
                                  f"(truncated or corrupted?): {type(e).__name__}: {e}") from e
        for key in group:
            arr = restored.pop(key)
            name = key.rsplit("/", 1)[0] if layout == "openpi-nnx" else key
            if tuple(np.shape(arr)) != tuple(flat_meta[key].shape):
                raise ConversionError(f"{ckpt_dir}: array {key!r} has shape {np.shape(arr)}, "
                                      f"its metadata says {tuple(flat_meta[key].shape)}")
            out[name] = cast_leaf(arr, target, path=name)
        del restored
    return unflatten(out)


def save_openpi_params(params: dict[str, Any], path: str | os.PathLike, *, layout: OpenpiLayout = "openpi",
                       force: bool = False) -> Path:
    """Write ``params`` as an openpi orbax PyTree checkpoint ``{"params": params}``.

    ``layout="openpi"`` is the released pure-dict layout; ``"openpi-nnx"`` appends the ``value``
    entry to every path, as openpi's training ``save_state`` does. openpi's
    ``restore_params(path)`` reads both. Written to a temporary directory beside ``path`` and
    renamed at the end; refuses an existing ``path`` unless ``force``.
    """
    if layout not in ("openpi", "openpi-nnx"):
        raise ValueError(f"layout: expected 'openpi' or 'openpi-nnx', got {layout!r}")
    dst = Path(path).expanduser().absolute()
    suffix = "/" + _NNX_SUFFIX if layout == "openpi-nnx" else ""
    leaves = {k + suffix: np.asarray(v) for k, v in as_flat(params).items()}
    with atomic_path(dst, force=force) as tmp:
        _saver().save(tmp, args=ocp.args.PyTreeSave({_ROOT: unflatten(leaves)}))
    return dst


def _saver() -> ocp.Checkpointer:
    """A synchronous PyTree checkpointer whose save adds no copy of the params: NumPy leaves are
    not deep-copied first (orbax's default) and arrays are stored uncompressed (tensorstore
    would hold a compressed copy of every array in flight; float weights barely compress).
    openpi's ``restore_params`` reads the result like any orbax checkpoint."""
    handler_kwargs = {}
    if "deepcopy_host_arrays" in inspect.signature(ocp.type_handlers.NumpyHandler).parameters:
        handler_kwargs["deepcopy_host_arrays"] = False  # orbax >= 0.11.x; older ones never copy
    registry = ocp.type_handlers.create_type_handler_registry(
        (np.ndarray, ocp.type_handlers.NumpyHandler(**handler_kwargs)))
    handler_kwargs = {"type_handler_registry": registry}
    if "use_compression" in inspect.signature(ocp.PyTreeCheckpointHandler).parameters:
        handler_kwargs["use_compression"] = False
    return ocp.Checkpointer(ocp.PyTreeCheckpointHandler(**handler_kwargs))
