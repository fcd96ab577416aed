"""The task suite: one module per task (scene, sampling, success test, expert plan)."""

from tempofit_jax.envs.tasks.base import SimView, Task
from tempofit_jax.envs.tasks.bin import PutTwoInBin
from tempofit_jax.envs.tasks.buttons import ButtonSequence
from tempofit_jax.envs.tasks.cups import CupShellGame
from tempofit_jax.envs.tasks.drawers import TwoDrawers
from tempofit_jax.envs.tasks.pads import ReturnToPad
from tempofit_jax.envs.tasks.stove import StoveToggle

TASKS = {
    "stove_toggle": StoveToggle,
    "button_sequence": ButtonSequence,
    "cup_shell_game": CupShellGame,
    "return_to_pad": ReturnToPad,
    "two_drawers": TwoDrawers,
    "two_in_bin": lambda: PutTwoInBin(opaque=True),
    "two_in_bin_open": lambda: PutTwoInBin(opaque=False),
}

__all__ = ["TASKS", "SimView", "Task", "PutTwoInBin", "ButtonSequence", "CupShellGame",
           "TwoDrawers", "ReturnToPad", "StoveToggle"]
