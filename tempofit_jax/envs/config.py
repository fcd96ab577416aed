"""Env configs as data (frozen dataclasses); re-exported by ``tempofit_jax.config``.

Every knob that changes cost or difficulty is a field: image resolution, control rate
(``physics_dt * substeps``), episode length, action bounds, distractors and the contact limits
that MJX allocates for.
"""

from __future__ import annotations

import dataclasses

TASK_NAMES = (
    "stove_toggle",
    "button_sequence",
    "cup_shell_game",
    "return_to_pad",
    "two_drawers",
    "two_in_bin",
    "two_in_bin_open",
)

# The suite's evaluation protocol: control steps executed from each action chunk before the policy
# is called again (openpi's ``replan_steps``). One policy call is one TempoFit memory frame, so C
# frames span C x this many control steps. 2, not openpi's LIBERO 5: on the bundled policy (stage
# 5, 24 episodes x 7 tasks, the same scenes) replanning every 5 / 2 / 1 steps met 0.170 / 0.293 /
# 0.330 of the subgoals memoryless (paired 5 -> 2: +58 / -15 episodes, p = 4e-7); 1 gains little
# more (+45 / -28, p = 0.06) at twice the policy calls (docs/RESULTS.md, "Replanning").
EVAL_REPLAN_EVERY = 2


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """One task instance's settings.

    Attributes:
      task: one of ``TASK_NAMES``.
      image_size: square render resolution H = W of both cameras ("base", "wrist").
      physics_dt: MuJoCo timestep in seconds.
      substeps: physics steps per control step (control rate = 1 / (physics_dt * substeps)).
      max_steps: episode length limit in control steps; ``None`` = the task's own default.
      max_delta: metres the hand target moves per control step at |action| = 1.
      n_distractors: inert coloured blocks scattered on the table (visual only).
      solver_iterations / ls_iterations: MJX constraint-solver budget per physics step.
      pixel_chunk: pixels per ``lax.map`` batch of the renderer (bounds memory).
      shadows: cast shadow rays in the renderer.
      token_len: fixed length T of tokenized instructions (used only with a tokenizer).
      position_jitter: uniform +- jitter (m) added to sampled object positions.
      supersample: k: each pixel is the mean of k x k rays (anti-aliasing, as MuJoCo's
        multisampled offscreen buffer; edges get sub-pixel shades), at k^2 the rendering cost.
        1 = one ray per pixel (what the bundled policy was trained on).
    """

    task: str = "stove_toggle"
    image_size: int = 64
    physics_dt: float = 0.005
    substeps: int = 10
    max_steps: int | None = None
    max_delta: float = 0.02
    n_distractors: int = 0
    solver_iterations: int = 4
    ls_iterations: int = 6
    pixel_chunk: int = 4096
    shadows: bool = False
    token_len: int = 32
    position_jitter: float = 0.01
    supersample: int = 1

    def __post_init__(self):
        if self.task not in TASK_NAMES:
            raise ValueError(f"EnvConfig.task must be one of {TASK_NAMES}, got {self.task!r}")
        if not 8 <= self.image_size <= 512:
            raise ValueError(f"EnvConfig.image_size must be in [8, 512], got {self.image_size}")
        if self.physics_dt <= 0 or self.substeps < 1:
            raise ValueError(
                f"EnvConfig.physics_dt must be > 0 and substeps >= 1, got "
                f"{self.physics_dt}, {self.substeps}"
            )
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"EnvConfig.max_steps must be >= 1 or None, got {self.max_steps}")
        if not 0 < self.max_delta <= 0.1:
            raise ValueError(f"EnvConfig.max_delta must be in (0, 0.1], got {self.max_delta}")
        if not 0 <= self.n_distractors <= 4:
            raise ValueError(f"EnvConfig.n_distractors must be in [0, 4], got {self.n_distractors}")
        if self.token_len < 1:
            raise ValueError(f"EnvConfig.token_len must be >= 1, got {self.token_len}")
        if not 1 <= self.supersample <= 4:
            raise ValueError(f"EnvConfig.supersample must be in [1, 4], got {self.supersample}")
        if not 0 <= self.position_jitter <= 0.02:
            raise ValueError(
                f"EnvConfig.position_jitter must be in [0, 0.02], got {self.position_jitter}"
            )

    @property
    def control_dt(self) -> float:
        return self.physics_dt * self.substeps
