"""Weight-space interpolation of two policies of one architecture (WiSE-FT, Wortsman et al. 2022).

A fine-tune can gain on one task and lose on another. Averaging the weights of the base policy
``a`` and of its fine-tune ``b``, ``(1 - alpha) * a + alpha * b``, often keeps most of the gain
and loses less, at no training cost. The two must share an architecture, the normalisation
statistics and the tokenizer. A fine-tune made with ``TrainConfig.init_from`` shares all three.

:func:`interpolate_params` does the arithmetic on flat param dicts, in float64, one leaf at a
time. It checks that the two trees have the same keys and that each leaf has the same shape.
:func:`interpolate_bundles` reads two policy bundles (what ``train.loop.train`` writes),
checks that they are compatible, and writes the mixed bundle atomically. Its
``interpolate_info.json`` names the sources and ``alpha``.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from tempofit_jax.convert.atomic import atomic_path, check_destination
from tempofit_jax.convert.tree import as_flat, unflatten
from tempofit_jax.memory.checks import check_float_in
from tempofit_jax.train import checkpoint as ckpt
from tempofit_jax.train.runinfo import git_commit, write_json

# files that must be identical in both bundles (byte for byte, or as JSON where noted)
SHARED_JSON = ("model_config.json", "norm_stats.json")
SHARED_BYTES = ("tokenizer.model",)
# the data section of train_config.json that decides how evaluation renders (bundle.env_defaults)
SHARED_DATA_FIELDS = ("supersample",)


def check_alpha(alpha: float, *, field: str = "alpha") -> float:
    """``alpha`` as a float in [0, 1]; anything else is a ValueError naming ``field``."""
    try:
        return check_float_in(field, alpha, 0.0, 1.0)
    except ValueError as e:
        raise ValueError(f"{field} must be a finite number in [0, 1] (0 = the first policy, 1 = the second), "
                         f"got {alpha!r}") from e


def _export_dtype(dtype: str):
    """The numpy dtype of an export ``dtype`` name ("bfloat16" or "float32")."""
    if dtype not in ("bfloat16", "float32"):
        raise ValueError(f"dtype must be 'bfloat16' or 'float32', got {dtype!r}")
    return jnp.bfloat16 if dtype == "bfloat16" else np.float32


def interpolate_params(a: dict, b: dict, alpha: float, *, dtype="float32") -> dict:
    """``(1 - alpha) * a + alpha * b`` leaf by leaf, computed in float64, rounded to float32 and
    returned in ``dtype`` ("float32" or "bfloat16") in ``a``'s nesting. ``a`` and ``b`` must hold
    the same keys with the same shapes. Only one leaf is held in float64 at a time, so the peak
    host memory is the two inputs plus the output in ``dtype`` (a full-size π0.5 in bfloat16:
    ≈ 3 × 6 GB, where float32 copies of all three would need ≈ 3 × 12 GB)."""
    alpha = check_alpha(alpha)
    out_dtype = _export_dtype(dtype)
    fa, fb = as_flat(a), as_flat(b)
    only_a, only_b = sorted(set(fa) - set(fb)), sorted(set(fb) - set(fa))
    if only_a or only_b:
        raise ValueError(f"the two param trees differ: only in the first {only_a[:5]}"
                         f"{' ...' if len(only_a) > 5 else ''}, only in the second {only_b[:5]}"
                         f"{' ...' if len(only_b) > 5 else ''}")
    out = {}
    for k in fa:
        x, y = np.asarray(fa[k]), np.asarray(fb[k])
        if x.shape != y.shape:
            raise ValueError(f"param {k!r}: shape {x.shape} in the first tree, {y.shape} in the second")
        for name, v in (("first", x), ("second", y)):
            if not np.issubdtype(v.dtype, np.floating) and v.dtype.name != "bfloat16":
                raise ValueError(f"param {k!r}: expected a floating dtype in the {name} tree, got {v.dtype}")
        mixed = (1.0 - alpha) * x.astype(np.float64) + alpha * y.astype(np.float64)
        out[k] = mixed.astype(np.float32).astype(out_dtype)
        del mixed
    nested = any(isinstance(v, Mapping) for v in a.values())
    return unflatten(out) if nested else out


def _check_compatible(a: Path, b: Path) -> None:
    for name in SHARED_JSON + SHARED_BYTES + ("params",):
        for p in (a, b):
            if not (p / name).exists():
                raise FileNotFoundError(f"policy bundle {p}: missing {name}")
    for name in SHARED_JSON:
        ja, jb = (json.loads((p / name).read_text()) for p in (a, b))
        if ja != jb:
            diff = sorted(k for k in set(ja) | set(jb) if ja.get(k) != jb.get(k))
            raise ValueError(f"{name} differs between {a} and {b} (fields {diff}); interpolation needs one "
                             "architecture and one normalisation (a fine-tune made with TrainConfig.init_from)")
    for name in SHARED_BYTES:
        if (a / name).read_bytes() != (b / name).read_bytes():
            raise ValueError(f"{name} differs between {a} and {b}: the two policies tokenize prompts differently")
    data = []
    for p in (a, b):
        tc = p / "train_config.json"
        d = json.loads(tc.read_text()).get("data", {}) if tc.exists() else {}
        data.append({k: d.get(k, 1 if k == "supersample" else None) for k in SHARED_DATA_FIELDS})
    if data[0] != data[1]:
        raise ValueError(f"train_config.json: the two policies were trained on images rendered differently "
                         f"({data[0]} in {a}, {data[1]} in {b})")


def interpolate_bundles(a: str | os.PathLike, b: str | os.PathLike, alpha: float, dst: str | os.PathLike,
                        *, dtype: str = "bfloat16", force: bool = False) -> Path:
    """Write the bundle ``(1 - alpha) * a + alpha * b`` to ``dst`` (params exported in ``dtype``).

    ``model_config.json``, ``norm_stats.json`` and ``tokenizer.model`` must be identical in ``a``
    and ``b``, and so must the rendering settings in their ``train_config.json``. ``dst`` gets
    these files, ``b``'s ``train_config.json``, and ``interpolate_info.json``. An existing
    ``dst`` is an error unless ``force``; a failure leaves no partial ``dst``.
    """
    alpha = check_alpha(alpha)
    out_dtype = _export_dtype(dtype)  # refused before anything is read
    a, b, dst = Path(a), Path(b), Path(dst)
    check_destination(dst, force)
    _check_compatible(a, b)
    # the params in their stored dtype (bfloat16 for an exported bundle): no float32 copies
    mixed = interpolate_params(ckpt.load_params(a / "params", dtype=None),
                               ckpt.load_params(b / "params", dtype=None), alpha, dtype=dtype)
    with atomic_path(dst, force=force) as tmp:
        tmp.mkdir()
        ckpt.export_params(mixed, tmp / "params", dtype=out_dtype)
        for name in SHARED_JSON + SHARED_BYTES:
            shutil.copyfile(a / name, tmp / name)
        if (b / "train_config.json").exists():
            shutil.copyfile(b / "train_config.json", tmp / "train_config.json")
        write_json({"first": str(a), "second": str(b), "alpha": alpha,
                    "formula": "(1 - alpha) * first + alpha * second", "export_dtype": dtype,
                    "params_bytes": ckpt.dir_size_bytes(tmp / "params"), **git_commit()},
                   tmp / "interpolate_info.json")
    return dst
