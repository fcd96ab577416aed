"""One conversion = detect the source format, read leaf by leaf (casting as it reads), validate
against the expected tree of a model config, write atomically to the destination format.

Formats: ``openpi`` (released orbax ``params/``), ``openpi-nnx`` (training ``nnx.State``
layout), ``bigvision-npz`` (PaliGemma part only), ``safetensors`` (openpi-PyTorch / LeRobot),
``ours`` (see ``convert/ours.py``).

Peak memory is one copy of the params in the *output* dtype plus one leaf in flight: orbax
checkpoints are restored in groups of <= 256 MiB (or one larger leaf) and cast as read;
safetensors files are memory-mapped and npz archives read key by key; the safetensors and npz
writers produce and drop one tensor at a time; orbax saves neither deep-copy nor compress (see
``openpi._saver``). For the 3.3B-parameter π0.5 that is ≈ 13.4 GB (float32) or ≈ 6.7 GB
(bfloat16) plus at most ≈ 2 x 4.8 GB while its largest leaf (the float32 ``mlp/gating_einsum``)
is decoded from a compressed checkpoint: never two float32 copies of the model. Measured on an
800 MB float32 tree of 16 leaves: openpi -> ours peaks at +858 MB RSS (+585 MB writing
bfloat16).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import zipfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from tempofit_jax.convert import bigvision, ours, pytorch
from tempofit_jax.convert.atomic import check_destination
from tempofit_jax.convert.dtypes import DTYPES
from tempofit_jax.convert.openpi import load_openpi_params, openpi_layout, save_openpi_params
from tempofit_jax.convert.safetensors_io import INDEX_FILE, SINGLE_FILE
from tempofit_jax.convert.tree import ConversionError, as_flat, flatten, validate_params

FORMATS = ("openpi", "openpi-nnx", "bigvision-npz", "safetensors", "ours")


def detect_format(path: str | os.PathLike) -> str:
    """The format of the checkpoint at ``path`` (from its files, not its name alone)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"source {path} does not exist")
    if path.is_dir():
        if ours.is_ours(path):
            return "ours"
        if (path / "_METADATA").is_file() or (path / "params" / "_METADATA").is_file():
            return openpi_layout(path)
        if (path / SINGLE_FILE).is_file() or (path / INDEX_FILE).is_file():
            return "safetensors"
        raise ConversionError(f"cannot tell the format of directory {path}: no {ours.META_FILE}, orbax _METADATA, "
                              f"{SINGLE_FILE} or {INDEX_FILE}; pass --src-format")
    if zipfile.is_zipfile(path):
        return "bigvision-npz"
    if path.suffix == ".safetensors":
        return "safetensors"
    raise ConversionError(f"cannot tell the format of file {path}: not an npz (zip) archive and not *.safetensors; "
                          "pass --src-format")


def infer_dst_format(dst: str | os.PathLike) -> str:
    """The destination format implied by a file name (``.npz`` / ``.safetensors``), else an error."""
    suffix = Path(dst).suffix
    if suffix == ".npz":
        return "bigvision-npz"
    if suffix == ".safetensors":
        return "safetensors"
    raise ConversionError(f"destination {dst}: pass --dst-format (one of {FORMATS}); only *.npz and "
                          "*.safetensors names imply a format")


def model_config(spec: str):
    """A ``Pi0Config`` from a registered config name or a fixture ``config.json`` (or its directory)."""
    from tempofit_jax import config as cfg_mod

    if spec in cfg_mod.MODEL_CONFIGS:
        return cfg_mod.get_model_config(spec)
    path = Path(spec)
    if path.exists():
        return cfg_mod.Pi0Config.from_fixture(path)
    raise ConversionError(f"--config {spec!r}: neither a registered config ({sorted(cfg_mod.MODEL_CONFIGS)}) "
                          "nor an existing config.json")


def expected_tree(config) -> dict[str, Any]:
    """Flat ``{path: jax.ShapeDtypeStruct}`` of the params of ``config`` (no memory allocated)."""
    import jax

    from tempofit_jax.models import pi0

    return flatten(jax.eval_shape(lambda: pi0.init_params(config, jax.random.key(0))))


@dataclasses.dataclass(frozen=True)
class ConversionReport:
    src: str
    dst: str
    src_format: str
    dst_format: str
    dtype: str
    subset: str
    num_leaves: int
    num_params: int
    left_out: tuple[str, ...]


def _bar(show: bool, desc: str) -> Callable[[Iterable], Iterable]:
    if not show:
        return lambda it: it
    from tqdm import tqdm

    return lambda it: tqdm(it, desc=desc, file=sys.stderr, leave=False)


def read_params(path: str | os.PathLike, fmt: str, *, dtype: str | None = None,
                dims: pytorch.TorchDims = pytorch.TorchDims(), show_progress: bool = False
                ) -> tuple[dict[str, Any], str]:
    """``(params, subset)`` from a checkpoint of format ``fmt``; subset is "full" or "paligemma"."""
    if fmt in ("openpi", "openpi-nnx"):
        found = openpi_layout(path)
        if found != fmt:
            raise ConversionError(f"{path}: --src-format {fmt} but the checkpoint has the {found} layout")
        return load_openpi_params(path, dtype=dtype, progress=_bar(show_progress, "read")), "full"
    if fmt == "ours":
        params, meta = ours.load_ours(path, dtype=dtype, progress=_bar(show_progress, "read"))
        return params, meta["subset"]
    if fmt == "safetensors":
        return pytorch.load_torch_params(path, dims=dims, dtype=dtype, progress=_bar(show_progress, "read")), "full"
    if fmt == "bigvision-npz":
        return bigvision.load_bigvision_npz(path, dtype=dtype, progress=_bar(show_progress, "read")), "paligemma"
    raise ConversionError(f"unknown source format {fmt!r}; known: {FORMATS}")


def write_params(params: dict[str, Any], path: str | os.PathLike, fmt: str, *, subset: str = "full",
                 config_name: str | None = None, key_prefix: str = "", force: bool = False,
                 show_progress: bool = False) -> list[str]:
    """Write ``params`` in format ``fmt``; returns the flat paths the format could not hold."""
    bar = _bar(show_progress, "write")
    if fmt in ("openpi", "openpi-nnx"):
        save_openpi_params(params, path, layout=fmt, force=force)
        return []
    if fmt == "ours":
        ours.save_ours(params, path, config=config_name, subset=subset, force=force)
        return []
    if fmt == "safetensors":
        if subset != "full":
            raise ConversionError(f"safetensors needs the full π0 model; these params hold only the {subset} part")
        pytorch.save_torch_params(params, path, key_prefix=key_prefix, force=force, progress=bar)
        return []
    if fmt == "bigvision-npz":
        return bigvision.save_bigvision_npz(params, path, force=force, progress=bar)[1]
    raise ConversionError(f"unknown destination format {fmt!r}; known: {FORMATS}")


def convert(src: str | os.PathLike, dst: str | os.PathLike, *, dst_format: str | None = None,
            src_format: str | None = None, dtype: str | None = None, config: str | None = None,
            expected: dict[str, Any] | None = None, force: bool = False, key_prefix: str = "",
            show_progress: bool = False, log: Callable[[str], None] = lambda s: None) -> ConversionReport:
    """Convert the checkpoint ``src`` into ``dst``.

    Args:
      src, dst: paths. ``dst`` must not exist unless ``force``; it appears only when complete.
      dst_format, src_format: one of FORMATS (``src_format`` autodetected when None,
        ``dst_format`` inferred from a ``.npz`` / ``.safetensors`` name).
      dtype: "float32" / "bfloat16", or None to keep the source dtype.
      config: registered config name or fixture config.json: the params are validated against
        its expected tree (paths and shapes) and it gives the head sizes safetensors needs.
      expected: an explicit expected tree (nested or flat, leaves with .shape) instead of config.
      key_prefix: safetensors destination only: "" (openpi) or "model." (LeRobot).
    """
    src, dst = Path(src), Path(dst)
    if dtype is not None and dtype not in DTYPES:
        raise ValueError(f"dtype: expected one of {sorted(DTYPES)} or None, got {dtype!r}")
    src_format = src_format or detect_format(src)
    dst_format = dst_format or infer_dst_format(dst)
    for name, fmt in (("src_format", src_format), ("dst_format", dst_format)):
        if fmt not in FORMATS:
            raise ValueError(f"{name}: expected one of {FORMATS}, got {fmt!r}")
    if not src.exists():
        raise FileNotFoundError(f"source {src} does not exist")
    if src.resolve() == dst.resolve():
        raise ConversionError(f"source and destination are the same path {src}")
    check_destination(dst, force)
    config_name = None
    dims = pytorch.TorchDims()
    if config is not None:
        cfg = model_config(config)
        config_name = config if not Path(config).exists() else None
        expected = expected if expected is not None else expected_tree(cfg)
        dims = pytorch.TorchDims.from_config(cfg)
    elif expected is not None and src_format == "safetensors":
        dims = pytorch.TorchDims.from_params(expected)
    log(f"reading {src} ({src_format})")
    params, subset = read_params(src, src_format, dtype=dtype, dims=dims, show_progress=show_progress)
    flat = as_flat(params)
    if expected is not None:
        want = as_flat(expected)
        if subset == "paligemma":
            want = {k: v for k, v in want.items() if bigvision.is_paligemma_leaf(k)}
        validate_params(flat, want, what=str(src), check_dtype=False)
        log(f"validated {len(flat)} tensors against the expected tree")
    dtypes = sorted({np.dtype(v.dtype).name for v in flat.values()})
    log(f"writing {dst} ({dst_format})")
    left_out = write_params(params, dst, dst_format, subset=subset, config_name=config_name, key_prefix=key_prefix,
                            force=force, show_progress=show_progress)
    return ConversionReport(src=str(src), dst=str(dst), src_format=src_format, dst_format=dst_format,
                            dtype=",".join(dtypes), subset=subset, num_leaves=len(flat),
                            num_params=int(sum(v.size for v in flat.values())), left_out=tuple(left_out))
