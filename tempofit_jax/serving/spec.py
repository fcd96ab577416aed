"""What a client sends and gets back: the robot-side observation layout and the model-side shapes.

``RobotSpec`` says where each model camera, the state and the prompt live in the client's observation
dict (a key path: ``("observation/image",)`` for LIBERO's flat keys, ``("images", "cam_high")`` for
ALOHA's nested ones) and how many action dims the robot takes. ``ModelIO`` holds the shapes the model
expects (camera order, image size, state/action dims, horizon, prompt length). Both are plain data.

Presets follow openpi's ``LiberoInputs`` / ``AlohaInputs`` key conventions:

  LIBERO: ``observation/image`` -> base_0_rgb, ``observation/wrist_image`` -> left_wrist_0_rgb,
          right_wrist_0_rgb absent (zeros, mask False); ``observation/state`` [8]; ``prompt``;
          7 action dims back.
  ALOHA:  ``images/cam_high`` -> base_0_rgb, ``images/cam_left_wrist`` -> left_wrist_0_rgb,
          ``images/cam_right_wrist`` -> right_wrist_0_rgb (``images/cam_low`` accepted and ignored);
          ``state`` [14]; ``prompt``; 14 action dims back.

Control keys (never model inputs, see ``tempofit_jax/serving/README.md``): ``episode_id`` and
``reset`` (:data:`CONTROL_KEYS`).
"""

from __future__ import annotations

import dataclasses

KeyPath = tuple[str, ...]

#: Observation keys read by the server itself, not by the model:
#:   "episode_id": str | int. When it differs from the previous observation's id on the same
#:                 connection, this observation starts a new episode (memory cleared first).
#:   "reset":      bool. True: this observation starts a new episode (memory cleared first).
CONTROL_KEYS = ("episode_id", "reset")


@dataclasses.dataclass(frozen=True)
class RobotSpec:
    """The client's observation/action layout.

    Attributes:
      name: preset name, reported in the server metadata.
      cameras: ``(model_camera, key_path | None)`` pairs; ``None`` = the robot has no such camera
        (zero image, mask False). Every model camera must be listed.
      state_key: key path of the state vector ``[state_dim]``.
      state_dim: length of the robot state (padded with zeros to the model's action dim).
      action_dim: how many action dims the robot takes (the model's chunk is cut to it).
      prompt_key: key path of the prompt string.
      default_prompt: used when the client sends no prompt; ``None`` makes the prompt required.
      ignored_keys: key paths that may be present and are ignored (anything else unknown is an error).
    """

    name: str
    cameras: tuple[tuple[str, KeyPath | None], ...]
    state_key: KeyPath
    state_dim: int
    action_dim: int
    prompt_key: KeyPath = ("prompt",)
    default_prompt: str | None = None
    ignored_keys: tuple[KeyPath, ...] = ()

    def __post_init__(self):
        if self.state_dim < 1 or self.action_dim < 1:
            raise ValueError(
                f"RobotSpec {self.name!r}: state_dim and action_dim must be >= 1, "
                f"got {self.state_dim}, {self.action_dim}"
            )
        names = [c for c, _ in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"RobotSpec {self.name!r}: duplicate model camera in {names}")
        if all(k is None for _, k in self.cameras):
            raise ValueError(f"RobotSpec {self.name!r}: at least one camera must come from the robot")

    def input_paths(self) -> tuple[KeyPath, ...]:
        """Every key path the server reads (cameras, state, prompt, ignored, control keys)."""
        cams = tuple(k for _, k in self.cameras if k is not None)
        control = tuple((k,) for k in CONTROL_KEYS)
        return cams + (self.state_key, self.prompt_key) + self.ignored_keys + control

    def metadata(self) -> dict:
        return {
            "robot": self.name,
            "cameras": {c: ("/".join(k) if k is not None else None) for c, k in self.cameras},
            "state_key": "/".join(self.state_key),
            "state_dim": self.state_dim,
            "action_dim": self.action_dim,
            "prompt_key": "/".join(self.prompt_key),
            "control_keys": list(CONTROL_KEYS),
        }


@dataclasses.dataclass(frozen=True)
class ModelIO:
    """Shapes on the model side of the mapping.

    Attributes:
      cameras: model camera names in the model's order.
      image_hw: (H, W) of every camera image.
      action_dim: model action (and state) dim AD.
      action_horizon: AH, actions per chunk.
      max_token_len: T, prompt token slots.
      vocab_size: token ids must lie in [0, vocab_size) (None: not checked).
    """

    cameras: tuple[str, ...]
    image_hw: tuple[int, int]
    action_dim: int
    action_horizon: int
    max_token_len: int
    vocab_size: int | None = None

    @classmethod
    def from_pi0_config(cls, config) -> "ModelIO":
        """The shapes of a ``tempofit_jax.config.Pi0Config`` (square SigLIP images)."""
        size = config.siglip.image_size
        return cls(tuple(config.camera_names), (size, size), config.action_dim, config.action_horizon,
                   config.max_token_len, config.vocab_size)


def check_compatible(robot: RobotSpec, model: ModelIO) -> None:
    """Raise ValueError when the robot spec cannot feed the model."""
    rc = tuple(c for c, _ in robot.cameras)
    if set(rc) != set(model.cameras):
        raise ValueError(
            f"RobotSpec {robot.name!r} maps cameras {sorted(rc)} but the model takes {list(model.cameras)}"
        )
    if robot.state_dim > model.action_dim:
        raise ValueError(
            f"RobotSpec {robot.name!r}: state_dim {robot.state_dim} > model action_dim {model.action_dim}"
        )
    if robot.action_dim > model.action_dim:
        raise ValueError(
            f"RobotSpec {robot.name!r}: action_dim {robot.action_dim} > model action_dim {model.action_dim}"
        )


OPENPI_CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")

LIBERO = RobotSpec(
    name="libero",
    cameras=(
        ("base_0_rgb", ("observation/image",)),
        ("left_wrist_0_rgb", ("observation/wrist_image",)),
        ("right_wrist_0_rgb", None),
    ),
    state_key=("observation/state",),
    state_dim=8,
    action_dim=7,
)

ALOHA = RobotSpec(
    name="aloha",
    cameras=(
        ("base_0_rgb", ("images", "cam_high")),
        ("left_wrist_0_rgb", ("images", "cam_left_wrist")),
        ("right_wrist_0_rgb", ("images", "cam_right_wrist")),
    ),
    state_key=("state",),
    state_dim=14,
    action_dim=14,
    ignored_keys=(("images", "cam_low"),),
)

ROBOTS = {"libero": LIBERO, "aloha": ALOHA}


def libero_like(name: str, model_cameras: tuple[str, ...], state_dim: int, action_dim: int) -> RobotSpec:
    """LIBERO's flat keys for a model with 1-3 cameras (e.g. a policy bundle trained on our suite):
    the model's cameras in order take ``observation/image``, ``observation/wrist_image``,
    ``observation/wrist_image_2``."""
    keys = ("observation/image", "observation/wrist_image", "observation/wrist_image_2")
    if not 1 <= len(model_cameras) <= len(keys):
        raise ValueError(f"libero_like: expected 1-{len(keys)} model cameras, got {model_cameras}")
    return RobotSpec(
        name=name,
        cameras=tuple((c, (k,)) for c, k in zip(model_cameras, keys)),
        state_key=("observation/state",),
        state_dim=state_dim,
        action_dim=action_dim,
    )
