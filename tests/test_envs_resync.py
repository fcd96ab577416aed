"""``Task.resync`` of the bin tasks on hand-built states (no simulation): where a learner left
the scene, the plan continues from the waypoint the state calls for, and a plan position that
agrees with the state is kept. (That the expert's own episodes are a fixed point is checked on
recorded episodes in tests/test_envs_experts.py.)"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax.envs import scene as S
from tempofit_jax.envs.tasks import base as B
from tempofit_jax.envs.tasks import bin as binmod

TASK = binmod.PutTwoInBin(opaque=True)
TABLE = [(-0.17, 0.03), (-0.06, 0.03), (0.05, 0.15), (0.0, -2.5)]  # cubes 0-2 on the table, 3 parked
BIN_IN = (float(binmod.BIN[0]) + 0.01, float(binmod.BIN[1]) - 0.01)


def _info(cubes_xyz, hand, grip):
    return {"objects": jnp.asarray(cubes_xyz, jnp.float32), "hand": jnp.asarray(hand, jnp.float32),
            "grip": jnp.float32(grip)}


def _table():
    return [[x, y, S.CUBE_HALF] for x, y in TABLE]


def _held(cubes, i, z_hand):
    """Cube i between the fingers of a hand at height z_hand."""
    x, y = cubes[i][:2]
    cubes[i] = [x, y, z_hand - binmod.GRASP_DEPTH]
    return cubes, (x, y, z_hand)


def _sync(info, idx, count=3):
    i, c = TASK.resync(info, jnp.int32(idx), jnp.int32(count))
    return int(i), int(c)


HOME = S.HAND_HOME


def test_start_state_keeps_the_approach_and_restarts_anything_else():
    info = _info(_table(), HOME, B.OPEN)
    for idx in (0, 1, 2):  # approach, descend, close cube 0: agrees
        assert _sync(info, idx) == (idx, 3)
    for idx in (3, 4, 5, 6, 8, 12, 13, 15):  # a lift, carry, release, cube 1 or press: restart
        assert _sync(info, idx) == (0, 0), idx


def test_a_grasped_cube_is_carried_on():
    cubes, hand = _held(_table(), 0, B.SAFE_Z)  # lifted to carrying height
    info = _info(cubes, hand, B.CLOSED)
    for idx in (0, 1, 2):  # the expert's stale approach / close: go on from the lift
        assert _sync(info, idx) == (3, 0), idx
    for idx in (3, 4, 5):
        assert _sync(info, idx) == (idx, 3)
    assert _sync(info, 6) == (3, 0) and _sync(info, 12) == (3, 0)
    # still on the table, fingers closing: the close hold is kept
    cubes, hand = _held(_table(), 0, B.GRASP_Z)
    assert _sync(_info(cubes, hand, B.CLOSED), 2) == (2, 3)
    # the same pose with the gripper open is not a grasp
    assert _sync(_info(cubes, hand, B.OPEN), 4) == (0, 0)
    # cube 1 grasped first while cube 0 is still on the table: carry cube 1
    cubes, hand = _held(_table(), 1, B.SAFE_Z)
    info = _info(cubes, hand, B.CLOSED)
    assert _sync(info, 0) == (9, 0) and _sync(info, 10) == (10, 3)


def test_cubes_over_the_bin_are_done():
    cubes = _table()
    cubes[0] = [*BIN_IN, S.CUBE_HALF]
    info = _info(cubes, (BIN_IN[0], BIN_IN[1], B.SAFE_Z), B.OPEN)
    assert _sync(info, 5) == (5, 3)  # its release hold goes on
    for idx in (0, 2, 3, 4):
        assert _sync(info, idx) == (6, 0), idx
    assert _sync(info, 7) == (7, 3) and _sync(info, 13) == (6, 0)
    cubes[1] = [BIN_IN[0] - 0.02, BIN_IN[1], 0.15]  # falling into the bin, let go
    info = _info(cubes, (BIN_IN[0], BIN_IN[1], B.SAFE_Z), B.OPEN)
    assert _sync(info, 11) == (11, 3)
    for idx in (0, 6, 8, 10):
        assert _sync(info, idx) == (12, 0), idx
    for idx in (12, 13, 14, 15, 16):  # the press, home, and the finished plan
        assert _sync(info, idx) == (idx, 3)


def test_a_dropped_cube_is_picked_again():
    cubes = _table()
    cubes[0] = [0.0, 0.1, S.CUBE_HALF]  # fell off the fingers on the way
    info = _info(cubes, (0.0, 0.1, B.SAFE_Z), B.CLOSED)
    for idx in (3, 4, 5):
        assert _sync(info, idx) == (0, 0), idx


def test_resync_is_the_default_identity_elsewhere():
    from tempofit_jax.envs.tasks import TASKS

    for name, cls in TASKS.items():
        if name.startswith("two_in_bin"):
            continue
        assert cls().resync({}, 7, 2) == (7, 2), name
