"""Checkpoint converters: openpi (orbax, both layouts), big_vision PaliGemma npz,
openpi-PyTorch / LeRobot safetensors and our own format, all to and from our param dict.

Submodules are imported lazily (``paths`` needs no JAX / orbax).
"""

from __future__ import annotations

import importlib

_LAZY = {
    "load_openpi_params": "tempofit_jax.convert.openpi",
    "save_openpi_params": "tempofit_jax.convert.openpi",
    "ConversionError": "tempofit_jax.convert.tree",
    "validate_params": "tempofit_jax.convert.tree",
    "convert": "tempofit_jax.convert.pipeline",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'tempofit_jax.convert' has no attribute {name!r}")
