"""Checkpoints: the resumable train state (orbax ``CheckpointManager``) and the shipped params.

Layout of a run directory::

    <run>/checkpoints/<step>/state     TrainState (params, EMA, optimizer state, step), float32
    <run>/params                        the exported EMA params, bfloat16, openpi's released
                                        layout (``{"params": tree}``, what openpi's
                                        ``restore_params`` and ``convert.load_openpi_params`` read)

orbax writes each step to a temporary directory and renames it when complete, so an
interrupted save never leaves a step that :func:`restore_latest` would pick up.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from tempofit_jax.convert.openpi import load_openpi_params, save_openpi_params
from tempofit_jax.train.state import TrainState


def checkpoint_manager(run_dir: str | os.PathLike, *, max_to_keep: int = 2) -> ocp.CheckpointManager:
    """A manager over ``<run_dir>/checkpoints`` (created if missing)."""
    d = Path(run_dir).absolute() / "checkpoints"
    return ocp.CheckpointManager(
        d, item_names=("state",),
        options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
    )


def save_state(mngr: ocp.CheckpointManager, state: TrainState) -> int:
    """Save ``state`` under its step (blocking); returns the step."""
    step = int(jax.device_get(state.step))
    mngr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state)), force=True)
    mngr.wait_until_finished()
    return step


def restore_latest(mngr: ocp.CheckpointManager, like: TrainState) -> TrainState | None:
    """The newest saved state, restored with the structure/shapes/dtypes of ``like``; None if none.

    A checkpoint whose tree does not match ``like`` (another model config) raises orbax's error.
    """
    step = mngr.latest_step()
    if step is None:
        return None
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
    out = mngr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
    return out["state"]


def export_params(params: dict, path: str | os.PathLike, *, dtype=jnp.bfloat16, force: bool = True) -> Path:
    """Write ``params`` cast to ``dtype`` (default bfloat16) in openpi's released layout."""
    cast = jax.tree.map(lambda x: np.asarray(jnp.asarray(x, dtype)), jax.device_get(params))
    return save_openpi_params(cast, path, force=force)


def load_params(path: str | os.PathLike, *, dtype: str | None = "float32") -> dict:
    """Read exported params back (cast to ``dtype``; ``None`` keeps the stored dtype)."""
    return load_openpi_params(path, dtype=dtype)


def dir_size_bytes(path: str | os.PathLike) -> int:
    """Total size of the files under ``path``."""
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())
