"""Client observation dict -> one validated model input row (NumPy, unbatched).

``parse_observation(raw, robot, model, encode, norm)`` checks every field and returns a
:class:`RowInput` plus the control values (``episode_id``, ``reset``). Any problem raises
:class:`InputError` whose message names the field, what was expected and what was given; nothing
is broadcast, cast across kinds, resized or truncated.

Images: uint8 ``[H,W,3]`` (or channels-first ``[3,H,W]``, as ALOHA sends) mapped to float32
``x/255*2-1``; or float32/float64 in [0, 1] (openpi's float convention) mapped to ``x*2-1``.
H, W must equal the model's image size. State: float ``[state_dim]``, finite; normalized (if norm
stats are given) then zero-padded to the model's action dim. Prompt: ``str``, tokenized by
``encode(prompt, state) -> (tokens [T] int32, mask [T] bool)`` with the normalized, *unpadded*
state (π0.5 writes it into the prompt, as openpi tokenizes before padding); the encoder raises
ValueError on over-long prompts.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import numpy as np

from tempofit_jax.serving import normalize as _norm
from tempofit_jax.serving.spec import KeyPath, ModelIO, RobotSpec

PromptEncoder = Callable[[str, np.ndarray], tuple[np.ndarray, np.ndarray]]


class InputError(ValueError):
    """A client observation that cannot be mapped to model inputs."""


@dataclasses.dataclass(frozen=True)
class RowInput:
    """One example of model input (no batch axis).

    images: camera -> float32 [H,W,3] in [-1,1]; image_masks: camera -> bool;
    state: float32 [AD]; tokens: int32 [T]; token_mask: bool [T].
    """

    images: dict[str, np.ndarray]
    image_masks: dict[str, bool]
    state: np.ndarray
    tokens: np.ndarray
    token_mask: np.ndarray


@dataclasses.dataclass(frozen=True)
class Control:
    episode_id: str | int | None
    reset: bool


def _name(path: KeyPath) -> str:
    return "/".join(path)


def _leaf_paths(d: dict, prefix: KeyPath = ()) -> list[KeyPath]:
    out = []
    for k, v in d.items():
        if not isinstance(k, str):
            raise InputError(f"observation keys must be strings, got key {k!r} under {_name(prefix) or '<root>'!r}")
        p = prefix + (k,)
        if isinstance(v, dict):
            out.extend(_leaf_paths(v, p))
        else:
            out.append(p)
    return out


def _get(raw: dict, path: KeyPath) -> Any:
    node = raw
    for k in path:
        if not isinstance(node, dict) or k not in node:
            raise KeyError(path)
        node = node[k]
    return node


def _image(x: Any, field: str, hw: tuple[int, int]) -> np.ndarray:
    h, w = hw
    if not isinstance(x, np.ndarray):
        raise InputError(f"{field!r}: expected a numpy array of shape ({h}, {w}, 3), got {type(x).__name__}")
    if x.shape == (3, h, w) and x.shape != (h, w, 3):
        x = np.transpose(x, (1, 2, 0))
    if x.shape != (h, w, 3):
        raise InputError(
            f"{field!r}: expected image shape ({h}, {w}, 3) (or (3, {h}, {w})), got {x.shape}"
        )
    if x.dtype == np.uint8:
        return (x.astype(np.float32) / 255.0 * 2.0 - 1.0).astype(np.float32)
    if x.dtype in (np.float32, np.float64):
        if not np.all(np.isfinite(x)):
            raise InputError(f"{field!r}: image contains NaN or inf")
        lo, hi = float(x.min()), float(x.max())
        if lo < 0.0 or hi > 1.0:
            raise InputError(f"{field!r}: float images must lie in [0, 1], got values in [{lo:g}, {hi:g}]")
        return (x.astype(np.float32) * 2.0 - 1.0).astype(np.float32)
    raise InputError(f"{field!r}: expected dtype uint8, float32 or float64, got {x.dtype}")


def _state(x: Any, field: str, dim: int) -> np.ndarray:
    if not isinstance(x, np.ndarray):
        raise InputError(f"{field!r}: expected a numpy float array of shape ({dim},), got {type(x).__name__}")
    if x.dtype not in (np.float32, np.float64):
        raise InputError(f"{field!r}: expected dtype float32 or float64, got {x.dtype}")
    if x.shape != (dim,):
        raise InputError(f"{field!r}: expected shape ({dim},), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise InputError(f"{field!r}: state contains NaN or inf at indices {np.flatnonzero(~np.isfinite(x)).tolist()}")
    return x.astype(np.float32)


def _control(raw: dict) -> Control:
    eid = raw.get("episode_id")
    if isinstance(eid, np.generic):
        eid = eid.item()
    if eid is not None and (isinstance(eid, bool) or not isinstance(eid, (str, int))):
        raise InputError(f"'episode_id': expected str or int, got {type(eid).__name__}")
    reset = raw.get("reset", False)
    if isinstance(reset, np.ndarray) and reset.shape == () and reset.dtype == np.bool_:
        reset = bool(reset)
    if isinstance(reset, np.bool_):
        reset = bool(reset)
    if not isinstance(reset, bool):
        raise InputError(f"'reset': expected bool, got {type(reset).__name__} {reset!r}")
    return Control(eid, reset)


def parse_observation(
    raw: Any,
    robot: RobotSpec,
    model: ModelIO,
    encode: PromptEncoder,
    norm: _norm.NormStats | None = None,
) -> tuple[RowInput, Control]:
    """Validate and map one client observation. Raises :class:`InputError`."""
    if not isinstance(raw, dict):
        raise InputError(f"observation must be a dict (msgpack map), got {type(raw).__name__}")
    known = set(robot.input_paths())
    unknown = [p for p in _leaf_paths(raw) if p not in known]
    if unknown:
        raise InputError(
            f"unknown observation keys {[_name(p) for p in unknown]}; accepted: "
            f"{sorted(_name(p) for p in known)}"
        )
    control = _control(raw)

    images, masks = {}, {}
    h, w = model.image_hw
    for cam in model.cameras:
        path = dict(robot.cameras)[cam]
        if path is None:
            images[cam] = np.zeros((h, w, 3), np.float32)
            masks[cam] = False
            continue
        try:
            x = _get(raw, path)
        except KeyError:
            raise InputError(f"missing camera {_name(path)!r} (model camera {cam!r})") from None
        images[cam] = _image(x, _name(path), model.image_hw)
        masks[cam] = True

    try:
        s = _get(raw, robot.state_key)
    except KeyError:
        raise InputError(f"missing state {_name(robot.state_key)!r}") from None
    state = _state(s, _name(robot.state_key), robot.state_dim)
    if norm is not None:
        state = _norm.normalize(state, norm.state, norm.mode, model.action_dim)
    padded = np.concatenate([state, np.zeros(model.action_dim - robot.state_dim, np.float32)])

    try:
        prompt = _get(raw, robot.prompt_key)
    except KeyError:
        if robot.default_prompt is None:
            raise InputError(f"missing prompt {_name(robot.prompt_key)!r}") from None
        prompt = robot.default_prompt
    if not isinstance(prompt, str):
        raise InputError(f"{_name(robot.prompt_key)!r}: expected str, got {type(prompt).__name__}")
    try:
        tokens, tmask = encode(prompt, state)  # π0.5 puts the (normalized, unpadded) state in the prompt
    except ValueError as e:
        raise InputError(f"{_name(robot.prompt_key)!r}: {e}") from None
    t = model.max_token_len
    if tokens.shape != (t,) or tmask.shape != (t,):
        raise InputError(f"prompt encoder returned shapes {tokens.shape}, {tmask.shape}; expected ({t},)")
    v = model.vocab_size
    if v is not None and tokens.size and (tokens.min() < 0 or tokens.max() >= v):
        raise InputError(
            f"{_name(robot.prompt_key)!r}: prompt encoder gave token ids in [{tokens.min()}, {tokens.max()}], "
            f"outside the vocabulary [0, {v})"
        )
    return RowInput(images, masks, padded, tokens.astype(np.int32), tmask.astype(bool)), control

