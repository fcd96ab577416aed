"""big_vision PaliGemma ``.npz`` checkpoints <-> the PaliGemma part of our params.

big_vision saves a checkpoint as one ``np.savez`` archive whose keys are the '/'-joined tree
paths (``utils.tree_flatten_with_names``), e.g. ``params/img/Transformer/encoderblock/
MlpBlock_0/Dense_0/kernel`` and ``params/llm/layers/attn/q_einsum/w``. Released PaliGemma
checkpoints hold scanned models, so the SigLIP blocks (``img/Transformer/encoderblock``) and the
Gemma layers (``llm/layers``) are stacked on axis 0, the same layout as openpi's (whose
``PaliGemmaWeightLoader`` reads them as ``unflatten(npz, sep="/")["params"]``). NumPy has no
bfloat16, so big_vision stores it as 2-byte void (``|V2``) and views it back on load
(``utils.recover_dtype``); we do the same. Unscanned archives (``encoderblock_<i>``,
``layers_<i>``) are stacked when read.

The archive holds only PaliGemma (SigLIP + Gemma expert 0): reading gives
``{"PaliGemma": {"img": ..., "llm": ...}}``; writing keeps exactly those leaves of our params
and reports the ones it leaves out (the action expert ``*_1`` and the projections).
"""

from __future__ import annotations

import os
import re
import zipfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np

from tempofit_jax.convert.atomic import atomic_path
from tempofit_jax.convert.dtypes import cast_leaf, resolve_dtype
from tempofit_jax.convert.tree import ConversionError, as_flat, unflatten

ROOT = "params"
_PARTS = ("img", "llm")
_UNSCANNED = re.compile(r"^(img/Transformer/encoderblock|llm/layers)_(\d+)/(.+)$")
_EXPERT_COMPONENT = re.compile(r"_\d+$")


def is_paligemma_leaf(path: str) -> bool:
    """True for a flat path of ours that belongs to PaliGemma (not to the action expert)."""
    parts = path.split("/")
    if parts[0] != "PaliGemma" or len(parts) < 2 or parts[1] not in _PARTS:
        return False
    return not (parts[1] == "llm" and any(_EXPERT_COMPONENT.search(p) for p in parts[2:]))


def _recover_dtype(arr: np.ndarray, key: str) -> np.ndarray:
    if arr.dtype.kind == "V":
        if arr.dtype.itemsize != 2:
            raise ConversionError(f"{key}: void dtype of itemsize {arr.dtype.itemsize}; only 2-byte "
                                  "(bfloat16, big_vision convention) is understood")
        return arr.view(ml_dtypes.bfloat16)
    return arr


def load_bigvision_npz(path: str | os.PathLike, *, dtype: str | None = None,
                       progress: Callable[[Iterable], Iterable] = lambda x: x) -> dict[str, Any]:
    """Read a big_vision PaliGemma npz as ``{"PaliGemma": {"img": ..., "llm": ...}}`` (NumPy).

    Keys may carry the ``params/`` root or not. Any key outside ``img/`` and ``llm/`` is an error.
    Peak memory: the output plus one array (the archive is read key by key).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"big_vision npz {path} does not exist")
    target = resolve_dtype(dtype)
    try:
        npz = np.load(path, allow_pickle=False)
    except Exception as e:
        raise ConversionError(f"{path}: not a readable npz archive (truncated or corrupted?): {e}") from e
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise ConversionError(f"{path}: a single .npy array, not an npz archive of named params")
    with npz:
        keys = list(npz.files)
        if not keys:
            raise ConversionError(f"{path}: the archive is empty")
        rooted = all(k.startswith(ROOT + "/") for k in keys)
        names = {(k[len(ROOT) + 1:] if rooted else k): k for k in keys}
        bad = sorted(n for n in names if n.split("/", 1)[0] not in _PARTS)
        if bad:
            raise ConversionError(f"{path}: unexpected keys outside img/ and llm/ (after the optional "
                                  f"{ROOT}/ root): {bad[:10]}")
        flat: dict[str, np.ndarray] = {}
        stacks: dict[str, dict[int, str]] = {}
        for name in names:
            m = _UNSCANNED.match(name)
            if m:
                stacks.setdefault(f"{m.group(1)}/{m.group(3)}", {})[int(m.group(2))] = name
        plain = [n for n in names if not _UNSCANNED.match(n)]

        def read(name: str) -> np.ndarray:
            try:
                arr = npz[names[name]]
            except Exception as e:
                raise ConversionError(f"{path}: cannot read {names[name]!r} (truncated or corrupted?): {e}") from e
            return cast_leaf(_recover_dtype(arr, names[name]), target, path=names[name])

        for name in progress(plain):
            flat[name] = read(name)
        for stacked, members in progress(list(stacks.items())):
            if stacked in flat:
                raise ConversionError(f"{path}: both scanned {stacked!r} and unscanned per-layer keys")
            if sorted(members) != list(range(len(members))):
                raise ConversionError(f"{path}: per-layer keys of {stacked!r} have indices {sorted(members)}")
            first = read(members[0])
            buf = np.empty((len(members),) + first.shape, first.dtype)
            buf[0] = first
            for i in range(1, len(members)):
                arr = read(members[i])
                if arr.shape != first.shape or arr.dtype != first.dtype:
                    raise ConversionError(f"{path}: {names[members[i]]!r} is {arr.shape} {arr.dtype}, layer 0 is "
                                          f"{first.shape} {first.dtype}")
                buf[i] = arr
            flat[stacked] = buf
    return {"PaliGemma": unflatten(flat)}


def save_bigvision_npz(params: dict[str, Any], path: str | os.PathLike, *, dtype: str | None = None,
                       force: bool = False, progress: Callable[[Iterable], Iterable] = lambda x: x
                       ) -> tuple[Path, list[str]]:
    """Write the PaliGemma leaves of ``params`` as a big_vision npz (``params/img/...``, scanned).

    Returns ``(path, left_out)``: the flat paths of ours that the format cannot hold. bfloat16 is
    stored as ``|V2`` (big_vision's convention). Written array by array into a temporary file
    beside ``path`` and renamed at the end.
    """
    flat = as_flat(params)
    keep = [k for k in flat if is_paligemma_leaf(k)]
    if not keep:
        raise ConversionError("params have no PaliGemma/img or PaliGemma/llm leaves to write")
    left_out = [k for k in flat if not is_paligemma_leaf(k)]
    target = resolve_dtype(dtype)
    dst = Path(path)
    with atomic_path(dst, force=force) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for k in progress(keep):
                arr = np.ascontiguousarray(cast_leaf(np.asarray(flat[k]), target, path=k))
                name = ROOT + "/" + k[len("PaliGemma/"):] + ".npy"
                with zf.open(name, "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, arr, allow_pickle=False)
                del arr
    return dst, left_out
