"""Streaming safetensors I/O: write tensor by tensor, read lazily (memory-mapped).

The file format (https://github.com/huggingface/safetensors): an 8-byte little-endian header
length N, N bytes of JSON ``{name: {"dtype", "shape", "data_offsets": [begin, end]},
"__metadata__": {str: str}}`` (padded with spaces to a multiple of 8), then the raw C-order
little-endian tensor bytes. Writing needs only the shapes up front, so the tensors can be
produced and freed one at a time; the reader uses the ``safetensors`` package's lazy
``safe_open`` and accepts a single file, a directory holding ``model.safetensors``, or a
sharded checkpoint with ``model.safetensors.index.json``.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np
from safetensors import safe_open

from tempofit_jax.convert.tree import ConversionError

_ST_DTYPES = {np.dtype(np.float32): "F32", np.dtype(ml_dtypes.bfloat16): "BF16", np.dtype(np.float16): "F16",
              np.dtype(np.float64): "F64", np.dtype(np.int32): "I32", np.dtype(np.int64): "I64"}
SINGLE_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"


def write_safetensors(path: Path, specs: list[tuple[str, tuple[int, ...], np.dtype]],
                      produce: Callable[[str], np.ndarray], *, metadata: dict[str, str] | None = None,
                      progress: Callable[[Iterable], Iterable] = lambda x: x) -> None:
    """Write a safetensors file, calling ``produce(name)`` for each tensor in ``specs`` order.

    Args:
      path: output file (written in place; wrap in ``atomic_path`` for atomicity).
      specs: ``(name, shape, dtype)`` for every tensor, in file order.
      produce: returns the tensor ``name``; it must have the declared shape and dtype. The array
        is written and dropped before the next one is produced.
      metadata: string-to-string ``__metadata__``.
      progress: a wrapper for the iteration (e.g. tqdm).
    """
    header: dict[str, Any] = {}
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    offset = 0
    for name, shape, dtype in specs:
        dtype = np.dtype(dtype)
        if dtype not in _ST_DTYPES:
            raise TypeError(f"{name}: dtype {dtype} cannot be stored in safetensors here")
        nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        header[name] = {"dtype": _ST_DTYPES[dtype], "shape": [int(s) for s in shape],
                        "data_offsets": [offset, offset + nbytes]}
        offset += nbytes
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(raw)))
        f.write(raw)
        for name, shape, dtype in progress(specs):
            arr = produce(name)
            if tuple(arr.shape) != tuple(shape) or arr.dtype != np.dtype(dtype):
                raise ConversionError(f"{name}: produced shape {arr.shape} {arr.dtype}, declared "
                                      f"{tuple(shape)} {np.dtype(dtype)}")
            arr = np.ascontiguousarray(arr)
            if arr.dtype.byteorder == ">":
                arr = arr.astype(arr.dtype.newbyteorder("<"))
            f.write(memoryview(arr.reshape(-1).view(np.uint8)))
            del arr
        f.flush()
        os.fsync(f.fileno())


class SafetensorsReader:
    """Lazy access to the tensors of one or more safetensors files (memory-mapped).

    ``reader.keys()`` lists the names; ``reader.get(name)`` reads one tensor as np.ndarray;
    ``reader.shape(name)`` / ``reader.dtype_name(name)`` read the header only.
    """

    def __init__(self, path: str | os.PathLike):
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"safetensors checkpoint {path} does not exist")
        if path.is_dir():
            if (path / INDEX_FILE).is_file():
                files = self._index(path / INDEX_FILE)
            elif (path / SINGLE_FILE).is_file():
                files = [path / SINGLE_FILE]
            else:
                raise ConversionError(f"{path}: no {SINGLE_FILE} or {INDEX_FILE} in this directory")
        else:
            files = [path]
        self.path = path
        self._handles: dict[str, Any] = {}
        self._where: dict[str, str] = {}
        self.metadata: dict[str, str] = {}
        for file in files:
            try:
                handle = safe_open(str(file), framework="np")
            except Exception as e:  # the Rust side raises SafetensorError for bad headers / truncation
                raise ConversionError(f"{file}: not a readable safetensors file (truncated or corrupted?): "
                                      f"{type(e).__name__}: {e}") from e
            self._handles[str(file)] = handle
            self.metadata.update(handle.metadata() or {})
            for key in handle.keys():
                if key in self._where:
                    raise ConversionError(f"{path}: tensor {key!r} occurs in more than one shard")
                self._where[key] = str(file)

    @staticmethod
    def _index(index_path: Path) -> list[Path]:
        try:
            weight_map = json.loads(index_path.read_text())["weight_map"]
        except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
            raise ConversionError(f"{index_path}: not a safetensors index (needs 'weight_map'): {e}") from e
        files = sorted({index_path.parent / f for f in weight_map.values()})
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise ConversionError(f"{index_path}: shard files missing: {missing}")
        return files

    def keys(self) -> list[str]:
        return list(self._where)

    def __contains__(self, key: str) -> bool:
        return key in self._where

    def shape(self, key: str) -> tuple[int, ...]:
        return tuple(self._handles[self._where[key]].get_slice(key).get_shape())

    def dtype_name(self, key: str) -> str:
        return self._handles[self._where[key]].get_slice(key).get_dtype()

    def get(self, key: str) -> np.ndarray:
        if key not in self._where:
            raise ConversionError(f"{self.path}: missing tensor {key!r}")
        try:
            return self._handles[self._where[key]].get_tensor(key)
        except Exception as e:
            raise ConversionError(f"{self.path}: cannot read tensor {key!r} (truncated or corrupted?): "
                                  f"{type(e).__name__}: {e}") from e

    def items(self) -> Iterator[tuple[str, np.ndarray]]:
        for key in self._where:
            yield key, self.get(key)
