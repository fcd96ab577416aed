"""Checkpoint converters: openpi (orbax, both layouts), big_vision PaliGemma npz,
openpi-PyTorch / LeRobot safetensors and our own format, all to and from our param dict."""

from tempofit_jax.convert.openpi import load_openpi_params, save_openpi_params
from tempofit_jax.convert.tree import ConversionError, validate_params

__all__ = ["ConversionError", "load_openpi_params", "save_openpi_params", "validate_params"]
