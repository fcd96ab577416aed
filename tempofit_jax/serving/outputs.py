"""Model action chunk -> the action dict sent back to the client.

``map_actions(chunk [AH, AD], robot, norm) -> {"actions": float32 [AH, robot.action_dim]}``: the
chunk is cut to the robot's first ``action_dim`` dims (as openpi's ``LiberoOutputs``/``AlohaOutputs``)
and, when norm stats are given, unnormalized to robot units.
"""

from __future__ import annotations

import numpy as np

from tempofit_jax.serving import normalize as _norm
from tempofit_jax.serving.spec import RobotSpec


def map_actions(chunk: np.ndarray, robot: RobotSpec, norm: _norm.NormStats | None, model_dim: int) -> dict:
    """chunk: [AH, AD] float -> {"actions": float32 [AH, robot.action_dim]}."""
    if chunk.ndim != 2 or chunk.shape[1] < robot.action_dim:
        raise ValueError(f"action chunk: expected [AH, >= {robot.action_dim}], got {chunk.shape}")
    a = np.asarray(chunk[:, : robot.action_dim], dtype=np.float32)
    if norm is not None:
        a = _norm.unnormalize(a, norm.actions, norm.mode, model_dim)
    return {"actions": a}
