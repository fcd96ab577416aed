"""The parameter dtypes a converter may write, by name."""

from __future__ import annotations

from typing import Literal

import ml_dtypes
import numpy as np

DTypeName = Literal["float32", "bfloat16"]
DTYPES: dict[str, np.dtype] = {"float32": np.dtype(np.float32), "bfloat16": np.dtype(ml_dtypes.bfloat16)}


def resolve_dtype(name: str | None) -> np.dtype | None:
    """``"float32"`` / ``"bfloat16"`` -> NumPy dtype; ``None`` keeps the source dtype."""
    if name is None:
        return None
    if name not in DTYPES:
        raise ValueError(f"dtype: expected one of {sorted(DTYPES)}, got {name!r}")
    return DTYPES[name]


def cast_leaf(x: np.ndarray, dtype: np.dtype | None, *, path: str) -> np.ndarray:
    """Cast one floating leaf to ``dtype`` (None: unchanged). Non-float leaves are an error."""
    arr = np.asarray(x)
    if arr.dtype.kind != "f" and arr.dtype != DTYPES["bfloat16"]:
        raise TypeError(f"{path}: expected a floating-point parameter, found dtype {arr.dtype}")
    if dtype is None or arr.dtype == dtype:
        return arr
    return arr.astype(dtype)
