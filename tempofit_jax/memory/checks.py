"""Static (trace-time) input validation for the memory functions.

Every check runs on shapes and dtypes only, so it costs nothing inside ``jit`` and fails at trace
time with a message that names the field, what was expected and what was given.
"""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp
import numpy as np


def check_array(name: str, x, shape: Sequence[int | None], dtype=None, *, kind: str | None = None):
    """Raises ``ValueError`` unless ``x`` has ``shape`` (``None`` = any size on that axis).

    Args:
      name: the field name used in the message, e.g. ``"write: k_new"``.
      x: an array (concrete or traced).
      shape: expected shape; ``None`` entries match any size.
      dtype: expected exact dtype, or None.
      kind: ``"float"``, ``"int"`` or ``"bool"``: expected dtype family, or None.
    """
    if not hasattr(x, "shape") or not hasattr(x, "dtype"):
        raise ValueError(f"{name}: expected an array of shape {_fmt(shape)}, got {type(x).__name__}")
    got = tuple(x.shape)
    want = tuple(shape)
    if len(got) != len(want) or any(w is not None and w != g for w, g in zip(want, got)):
        raise ValueError(f"{name}: expected shape {_fmt(want)}, got {got} (dtype {x.dtype})")
    if dtype is not None and jnp.dtype(x.dtype) != jnp.dtype(dtype):
        raise ValueError(f"{name}: expected dtype {jnp.dtype(dtype)}, got {x.dtype} (shape {got})")
    if kind is not None:
        ok = {
            "float": jnp.issubdtype(x.dtype, jnp.floating),
            "int": jnp.issubdtype(x.dtype, jnp.integer),
            "bool": jnp.dtype(x.dtype) == jnp.bool_,
        }[kind]
        if not ok:
            article = "an" if kind == "int" else "a"
            raise ValueError(f"{name}: expected {article} {kind} dtype, got {x.dtype} (shape {got})")


def _fmt(shape) -> str:
    return "(" + ", ".join("*" if s is None else str(int(s)) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def check_positive_int(name: str, value) -> int:
    """Returns ``value`` as int, or raises if it is not a positive Python/NumPy integer."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name}: expected a positive int, got {value!r}")
    return int(value)


def check_float_in(name: str, value, lo: float, hi: float) -> float:
    """Returns ``value`` as float, or raises if it is not a real number in [lo, hi] (NaN and
    bools are refused)."""
    ok = not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, float, np.integer, np.floating))
    if not ok or not lo <= float(value) <= hi:
        raise ValueError(f"{name}: expected a finite float in [{lo:g}, {hi:g}], got {value!r}")
    return float(value)
