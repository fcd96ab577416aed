"""``Task.decision`` and the env's latch of it, on hand-made privileged states (no simulation):
each task's right and wrong commitments at the memory decision are told apart, and the latch
keeps the first commitment made once the first stage is done."""

from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax.envs import scene as S
from tempofit_jax.envs.core import Env
from tempofit_jax.envs.tasks import TASKS
from tempofit_jax.envs.tasks import base as B
from tempofit_jax.envs.tasks import bin as binmod
from tempofit_jax.envs.tasks import cups, pads, stove

F, T = jnp.bool_(False), jnp.bool_(True)


def _decide(task, **info):
    right, wrong = TASKS[task]().decision(info)
    return bool(right), bool(wrong)


def test_stove_right_is_the_pot_lifted_with_the_stove_on():
    pot = lambda z: jnp.array([[0.0, 0.1, z]])
    assert _decide("stove_toggle", objects=pot(stove.POT_HALF[2]), stove_on=T) == (False, False)
    assert _decide("stove_toggle", objects=pot(0.1), stove_on=T) == (True, False)
    assert _decide("stove_toggle", objects=pot(stove.POT_HALF[2]), stove_on=F) == (False, True)


def test_buttons_right_is_the_second_press():
    assert _decide("button_sequence", progress=jnp.int32(1), failure=F) == (False, False)
    assert _decide("button_sequence", progress=jnp.int32(2), failure=F) == (True, False)
    assert _decide("button_sequence", progress=jnp.int32(1), failure=T) == (False, True)


def test_cups_right_is_the_cup_over_the_cube():
    cube = np.array([cups.SLOTS[1][0], cups.SLOTS[1][1], S.CUBE_HALF])
    lifted = lambda i: jnp.asarray(np.stack([cube, *[np.append(cups.SLOTS[j], 0.1 if j == i else 0.0)
                                                     for j in range(3)]]))
    down = jnp.asarray(np.stack([cube, *[np.append(cups.SLOTS[j], 0.0) for j in range(3)]]))
    assert _decide("cup_shell_game", objects=down) == (False, False)
    assert _decide("cup_shell_game", objects=lifted(1)) == (True, False)  # the cup standing over the cube
    assert _decide("cup_shell_game", objects=lifted(0)) == (False, True)
    assert _decide("cup_shell_game", objects=lifted(2)) == (False, True)


@pytest.mark.parametrize("pad", [0, 2])
def test_pads_right_is_the_cube_carried_over_its_start_pad(pad):
    def at(xy, held=True):
        hand = jnp.array([xy[0], xy[1], 0.2])
        cube = hand - jnp.array([0.0, 0.0, B.CUBE_GRASP_DEPTH]) if held else jnp.array([*pads.TRAY, S.CUBE_HALF])
        return dict(objects=cube[None], hand=hand, grip=jnp.float32(1.0 if held else -1.0),
                    start_pad=jnp.int32(pad), success=F, failure=F)
    assert _decide("return_to_pad", **at(pads.TRAY)) == (False, False)
    assert _decide("return_to_pad", **at(pads.PADS[pad], held=False)) == (False, False)  # the hand alone
    assert _decide("return_to_pad", **at(pads.PADS[pad])) == (True, False)
    assert _decide("return_to_pad", **at(pads.PADS[1])) == (False, True)


def test_drawers_right_is_the_drawer_with_the_cube():
    assert _decide("two_drawers", hinges=jnp.array([0.0, 0.01]), drawer=jnp.int32(1)) == (False, False)
    assert _decide("two_drawers", hinges=jnp.array([0.0, 0.05]), drawer=jnp.int32(1)) == (True, False)
    assert _decide("two_drawers", hinges=jnp.array([0.05, 0.0]), drawer=jnp.int32(1)) == (False, True)


@pytest.mark.parametrize("task", ["two_in_bin", "two_in_bin_open"])
def test_bin_wrong_is_a_third_cube_taken(task):
    inb = np.array([*binmod.BIN, S.CUBE_HALF])
    falling = np.array([*binmod.BIN, 0.12])
    table = lambda z: np.array([*binmod.SLOTS[0], z])
    parked = np.array([*binmod.PARKED, S.CUBE_HALF])
    objs = lambda *rows: jnp.asarray(np.stack(rows), jnp.float32)
    kw = dict(success=F, failure=F)
    assert _decide(task, objects=objs(inb, inb, table(S.CUBE_HALF), parked), **kw) == (False, False)
    assert _decide(task, objects=objs(inb, falling, table(S.CUBE_HALF), parked), **kw) == (False, False)
    assert _decide(task, objects=objs(inb, inb, table(0.1), parked), **kw) == (False, True)
    assert _decide(task, objects=objs(inb, inb, table(S.CUBE_HALF), parked), success=T, failure=F) == (True, False)


def test_the_env_latches_the_first_commitment_after_the_first_stage():
    task = SimpleNamespace(decision_waypoint=4, decision_subgoal=1,
                           decision=lambda info: (info["r"], info["w"]))
    env = SimpleNamespace(task=task)
    latch = lambda d, g, r, w: int(Env._latch_decision(env, jnp.int32(d), dict(subgoals=jnp.int32(g), r=r, w=w)))
    assert latch(0, 0, T, F) == 0 and latch(0, 0, F, T) == 0  # before the first stage: nothing counts
    assert latch(0, 1, F, F) == 0
    assert latch(0, 1, T, F) == 1 and latch(0, 2, F, T) == -1
    assert latch(1, 2, F, T) == 1 and latch(-1, 2, T, F) == -1  # the first commitment stays
    none = SimpleNamespace(task=SimpleNamespace(decision_waypoint=None))
    assert int(Env._latch_decision(none, jnp.int32(0), {"subgoals": jnp.int32(3)})) == 0
