"""Flat views of nested param dicts and their validation against an expected tree.

A *flat* tree maps ``"a/b/c"`` path strings to leaves. ``validate_params`` compares a nested
(or flat) tree of arrays with an expected tree of anything that has ``.shape`` and ``.dtype``
(``jax.ShapeDtypeStruct`` from ``jax.eval_shape(init_params...)``, NumPy arrays, ...), so it does
not depend on the model code.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

SEP = "/"


class ConversionError(ValueError):
    """A checkpoint does not have the expected layout (the message names the path)."""


def flatten(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested dict -> ``{"a/b/c": leaf}`` (insertion order kept). Keys must be str without '/'."""
    out: dict[str, Any] = {}
    for key, val in tree.items():
        if not isinstance(key, str) or SEP in key or not key:
            raise ConversionError(f"param tree key {key!r} at {prefix or '<root>'!r}: expected a "
                                  f"non-empty str without {SEP!r}")
        path = f"{prefix}{SEP}{key}" if prefix else key
        if isinstance(val, Mapping):
            if not val:
                raise ConversionError(f"param tree has an empty dict at {path!r}")
            out.update(flatten(val, path))
        else:
            out[path] = val
    return out


def unflatten(flat: Mapping[str, Any]) -> dict[str, Any]:
    """``{"a/b/c": leaf}`` -> nested dict. A path that is both a leaf and a prefix is an error."""
    out: dict[str, Any] = {}
    for path, val in flat.items():
        parts = path.split(SEP)
        node = out
        for i, part in enumerate(parts[:-1]):
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConversionError(f"path {path!r}: {SEP.join(parts[:i + 1])!r} is both a leaf and a dict")
            node = nxt
        if parts[-1] in node:
            raise ConversionError(f"path {path!r} occurs twice or is both a leaf and a dict")
        node[parts[-1]] = val
    return out


def iter_leaves(tree: Mapping[str, Any]) -> Iterator[tuple[str, Any]]:
    """(path, leaf) pairs of a nested dict, depth first."""
    yield from flatten(tree).items()


def as_flat(tree: Mapping[str, Any]) -> dict[str, Any]:
    """A flat ``{"a/b/c": leaf}`` view of a nested dict, or the dict itself if already flat
    (no value is a mapping)."""
    if all(not isinstance(v, Mapping) for v in tree.values()):
        return dict(tree)
    return flatten(tree)


def _dtype_name(dtype: Any) -> str:
    return np.dtype(dtype).name


def validate_params(params: Mapping[str, Any], expected: Mapping[str, Any], *, what: str = "params",
                    check_dtype: bool = True) -> None:
    """Raise ConversionError unless ``params`` has exactly the paths, shapes (and dtypes) of ``expected``.

    Args:
      params: nested (or flat '/'-joined) dict of arrays.
      expected: nested (or flat) dict whose leaves have ``.shape`` and ``.dtype``.
      what: a name for ``params`` used in the messages (e.g. the source file).
      check_dtype: also compare dtypes.

    The message lists every missing path (with its expected shape), every unexpected path
    (with its found shape) and every shape/dtype mismatch (path, expected, found).
    """
    got, want = as_flat(params), as_flat(expected)
    problems: list[str] = []
    for path in want.keys() - got.keys():
        problems.append(f"missing key {path!r} (expected shape {tuple(want[path].shape)} "
                        f"{_dtype_name(want[path].dtype)})")
    for path in got.keys() - want.keys():
        shape = tuple(np.shape(got[path]))
        problems.append(f"unexpected key {path!r} (found shape {shape})")
    for path in sorted(want.keys() & got.keys()):
        w, g = want[path], got[path]
        if not hasattr(g, "shape") or not hasattr(g, "dtype"):
            problems.append(f"{path!r}: expected an array, found {type(g).__name__}")
            continue
        if tuple(g.shape) != tuple(w.shape):
            problems.append(f"wrong shape at {path!r}: expected {tuple(w.shape)}, found {tuple(g.shape)}")
        elif check_dtype and np.dtype(g.dtype) != np.dtype(w.dtype):
            problems.append(f"wrong dtype at {path!r}: expected {_dtype_name(w.dtype)}, "
                            f"found {_dtype_name(g.dtype)}")
    if problems:
        problems.sort()
        shown = problems[:20] + ([f"... and {len(problems) - 20} more"] if len(problems) > 20 else [])
        raise ConversionError(f"{what} does not match the expected param tree "
                              f"({len(problems)} problem(s)):\n  " + "\n  ".join(shown))


def read_param_listing(path) -> dict[str, Any]:
    """A fixture's ``params_tree.txt`` (``path<TAB>shape<TAB>dtype`` lines, ``#`` comments) as a
    flat expected tree ``{path: jax.ShapeDtypeStruct}``."""
    import ast
    from pathlib import Path

    import jax

    out: dict[str, Any] = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        try:
            name, shape, dtype = line.split("\t")
            out[name] = jax.ShapeDtypeStruct(tuple(ast.literal_eval(shape)), np.dtype(dtype))
        except (ValueError, SyntaxError, TypeError) as e:
            raise ConversionError(f"{path}:{n}: expected 'path<TAB>shape<TAB>dtype', got {line!r}") from e
    return out
