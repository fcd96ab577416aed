"""Params for the server: a checkpoint in any format the converters read, validated against the
model config, or freshly initialized weights (smoke tests, benchmarks).

  load_params(path, config, dtype=None) -> params       ours / openpi / openpi-nnx / safetensors
  init_random_params(config, seed) -> params
  build_server(policy, params, model_config, robot, encode, ...) -> PolicyServer (compiled, warm)
"""

from __future__ import annotations

import dataclasses
import os

import jax

from tempofit_jax.serving.engine import BatchEngine
from tempofit_jax.serving.inputs import PromptEncoder
from tempofit_jax.serving.normalize import NormStats
from tempofit_jax.serving.server import PolicyServer, ServerConfig
from tempofit_jax.serving.spec import ModelIO, RobotSpec


def load_params(path: str | os.PathLike, config, *, dtype: str | None = None) -> dict:
    """Read a full π0 / π0.5 checkpoint (format autodetected) and check it fits ``config``.

    Raises ``ConversionError`` naming missing / unexpected / mis-shaped paths.
    """
    from tempofit_jax.convert.pipeline import detect_format, expected_tree, read_params
    from tempofit_jax.convert.tree import ConversionError, validate_params

    fmt = detect_format(path)
    params, subset = read_params(path, fmt, dtype=dtype)
    if subset != "full":
        raise ConversionError(f"{path}: a {fmt} checkpoint of subset {subset!r} has no action expert; "
                              "the server needs a full policy checkpoint")
    validate_params(params, expected_tree(config), what=str(path), check_dtype=False)
    return params


def init_random_params(config, seed: int) -> dict:
    """Random float32 weights with the exact param tree of ``config`` (smoke tests, benchmarks).

    Drawn with NumPy from the abstract tree (``pi0.param_shapes``): matrices N(0,1)/sqrt(fan_in)
    (fan_in = second-to-last axis), vectors 0.1*N(0,1). The model's own ``init_params`` gives
    the same tree but dispatches (or, jitted, compiles) hundreds of small RNG ops, which takes
    minutes on a small CPU.
    """
    import numpy as np

    from tempofit_jax.models import pi0

    rng = np.random.default_rng(seed)

    def draw(leaf):
        shape = tuple(leaf.shape)
        x = rng.standard_normal(shape, dtype=np.float32)
        if len(shape) >= 2:
            return x / np.float32(np.sqrt(shape[-2]))
        return np.float32(0.1) * x

    return jax.tree.map(draw, pi0.param_shapes(config))


def skip_absent_cameras(config, robot: RobotSpec, tempofit):
    """(config, robot, tempofit) without the model cameras the robot does not have.

    openpi feeds such a camera (LIBERO's right wrist) as a zero image with mask False; its
    tokens change nothing (``Pi0Config.without_cameras``), so the prefix drops them: one SigLIP
    pass and ``tokens_per_camera`` prefix tokens less per step, the same actions. TempoFit's
    α_S, when left at its default (the prefix length), is pinned to the full prefix length so
    the Frame-Gap Temporal Bias keeps its scale. Without absent cameras the inputs come back."""
    absent = tuple(c for c, k in robot.cameras if k is None)
    if not absent:
        return config, robot, tempofit
    if tempofit.enabled and tempofit.alpha_s is None:
        tempofit = dataclasses.replace(tempofit, alpha_s=float(config.prefix_len))
    kept = tuple((c, k) for c, k in robot.cameras if k is not None)
    return config.without_cameras(absent), dataclasses.replace(robot, cameras=kept), tempofit


def build_server(
    policy,
    params,
    model_config,
    robot: RobotSpec,
    encode: PromptEncoder,
    *,
    max_sessions: int = 4,
    seed: int = 0,
    norm: NormStats | None = None,
    metadata: dict | None = None,
    config: ServerConfig = ServerConfig(),
    buckets: tuple[int, ...] | None = None,
) -> PolicyServer:
    """A ready server: the batched engine is built and every bucket compiled (warm-up) here."""
    params = jax.device_put(params)
    engine = BatchEngine(policy, params, ModelIO.from_pi0_config(model_config), max_sessions,
                         jax.random.key(seed), buckets=buckets)
    engine.warmup()
    return PolicyServer(engine, robot, encode, norm=norm, metadata=metadata, config=config)
