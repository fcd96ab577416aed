"""Our own checkpoint format ("ours"): a directory

    <dst>/tempofit_checkpoint.json   {"format": "tempofit-params", "version": 1, "config": <name|null>,
                                      "dtype": "float32"|"bfloat16", "subset": "full"|"paligemma",
                                      "num_leaves": int, "num_params": int}
    <dst>/params/                    orbax PyTree checkpoint of {"params": <param dict>}

The ``params/`` directory is byte-for-byte the layout of openpi's released ``params``
checkpoints, so openpi's ``restore_params(<dst>/params)`` reads it too. The JSON records the
config the params were validated against, their (single) dtype, which part of the model they
cover and their size; ``load_ours`` checks all of it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from tempofit_jax.convert.atomic import atomic_path
from tempofit_jax.convert.dtypes import DTYPES
from tempofit_jax.convert.openpi import load_openpi_params, openpi_param_shapes, save_openpi_params
from tempofit_jax.convert.tree import ConversionError, as_flat

META_FILE = "tempofit_checkpoint.json"
PARAMS_DIR = "params"
FORMAT = "tempofit-params"
VERSION = 1
SUBSETS = ("full", "paligemma")


def is_ours(path: str | os.PathLike) -> bool:
    """True if ``path`` is a directory holding our metadata file."""
    return (Path(path) / META_FILE).is_file()


def _dtype_of(flat: dict[str, Any]) -> str:
    names = {np.dtype(v.dtype).name for v in flat.values()}
    if len(names) != 1 or next(iter(names)) not in DTYPES:
        raise ConversionError(f"ours checkpoints hold a single dtype out of {sorted(DTYPES)}; "
                              f"these params have {sorted(names)}")
    return names.pop()


def read_ours_meta(path: str | os.PathLike) -> dict[str, Any]:
    """The parsed and checked metadata JSON of an ours checkpoint."""
    meta_path = Path(path) / META_FILE
    if not meta_path.is_file():
        raise ConversionError(f"{path} is not an ours checkpoint: {META_FILE} is missing")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConversionError(f"{meta_path}: unreadable metadata ({e})") from e
    expected = {"format": str, "version": int, "dtype": str, "subset": str, "num_leaves": int, "num_params": int}
    for key, typ in expected.items():
        if not isinstance(meta.get(key), typ):
            raise ConversionError(f"{meta_path}: field {key!r} must be a {typ.__name__}, found {meta.get(key)!r}")
    if meta["format"] != FORMAT or meta["version"] != VERSION:
        raise ConversionError(f"{meta_path}: expected format {FORMAT!r} version {VERSION}, "
                              f"found {meta['format']!r} version {meta['version']}")
    if meta["dtype"] not in DTYPES:
        raise ConversionError(f"{meta_path}: dtype must be one of {sorted(DTYPES)}, found {meta['dtype']!r}")
    if meta["subset"] not in SUBSETS:
        raise ConversionError(f"{meta_path}: subset must be one of {SUBSETS}, found {meta['subset']!r}")
    if meta.get("config") is not None and not isinstance(meta["config"], str):
        raise ConversionError(f"{meta_path}: config must be a string or null, found {meta['config']!r}")
    return meta


def save_ours(params: dict[str, Any], path: str | os.PathLike, *, config: str | None = None,
              subset: str = "full", force: bool = False) -> Path:
    """Write ``params`` (nested dict, one float dtype) as an ours checkpoint directory, atomically."""
    if subset not in SUBSETS:
        raise ValueError(f"subset: expected one of {SUBSETS}, got {subset!r}")
    flat = as_flat(params)
    meta = {"format": FORMAT, "version": VERSION, "config": config, "dtype": _dtype_of(flat), "subset": subset,
            "num_leaves": len(flat), "num_params": int(sum(int(np.prod(v.shape)) for v in flat.values()))}
    dst = Path(path).expanduser().absolute()
    with atomic_path(dst, force=force) as tmp:
        tmp.mkdir()
        save_openpi_params(params, tmp / PARAMS_DIR)
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    return dst


def load_ours(path: str | os.PathLike, *, dtype: str | None = None,
              progress: Callable[[Iterable], Iterable] = lambda x: x) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read an ours checkpoint: ``(params nested dict of np.ndarray, metadata dict)``.

    The stored dtype, leaf count and parameter count must match the metadata; ``dtype`` casts
    while reading (the returned metadata then has the new dtype).
    """
    meta = read_ours_meta(path)
    shapes = openpi_param_shapes(Path(path).expanduser().absolute() / PARAMS_DIR)  # metadata only, no array data
    names = sorted({dt.name for _, dt in shapes.values()})
    n = int(sum(int(np.prod(shape)) for shape, _ in shapes.values()))
    if names != [meta["dtype"]] or len(shapes) != meta["num_leaves"] or n != meta["num_params"]:
        raise ConversionError(f"{path}: contents (dtypes {names}, {len(shapes)} leaves, {n} params) do not "
                              f"match {META_FILE} (dtype {meta['dtype']}, {meta['num_leaves']} leaves, "
                              f"{meta['num_params']} params)")
    params = load_openpi_params(Path(path) / PARAMS_DIR, dtype=dtype, progress=progress)
    return params, ({**meta, "dtype": dtype} if dtype is not None else meta)
