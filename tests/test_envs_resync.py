"""``Task.resync`` on hand-built states (no simulation): bin tasks, stove, buttons, pads, cups. Where
a learner left the scene, the plan continues from the waypoint the state calls for, and a plan
position that agrees with the state is kept. (That the expert's own episodes are a fixed point is checked on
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
    cubes[i] = [x, y, z_hand - B.CUBE_GRASP_DEPTH]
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

    assert TASKS["two_drawers"]().resync({}, 7, 2) == (7, 2)  # no phase inference (yet)


def _sync_task(task, info, idx, count=3):
    i, c = task.resync(info, jnp.int32(idx), jnp.int32(count))
    return int(i), int(c)


def test_stove_phases():
    from tempofit_jax.envs.tasks import stove

    t = stove.StoveToggle()
    pot_table = [0.0, 0.12, stove.POT_HALF[2]]
    base = lambda pot, hand, grip, on: {"objects": jnp.asarray([pot], jnp.float32),
                                        "hand": jnp.asarray(hand, jnp.float32),
                                        "grip": jnp.float32(grip), "stove_on": jnp.bool_(on)}
    off = base(pot_table, HOME, B.OPEN, False)
    assert [_sync_task(t, off, i) for i in (0, 1)] == [(0, 3), (1, 3)]
    assert all(_sync_task(t, off, i) == (0, 0) for i in (2, 3, 4, 7, 10))  # off: press first
    on_home = base(pot_table, HOME, B.OPEN, True)
    assert [_sync_task(t, on_home, i)[0] for i in (2, 3, 4, 5, 6)] == [2, 3, 4, 5, 6]
    assert _sync_task(t, on_home, 0) == (4, 0) and _sync_task(t, on_home, 8) == (4, 0)
    at_switch = base(pot_table, (*stove.SWITCH, 0.09), B.CLOSED, True)  # pressed just now
    assert _sync_task(t, at_switch, 1) == (1, 3) and _sync_task(t, at_switch, 0) == (2, 0)
    lifted = [0.0, 0.12, B.SAFE_Z - stove.POT_GRASP_DEPTH]
    held = base(lifted, (0.0, 0.12, B.SAFE_Z), B.CLOSED, True)
    assert _sync_task(t, held, 4) == (7, 0) and _sync_task(t, held, 6) == (7, 0)
    assert [_sync_task(t, held, i)[0] for i in (7, 8, 9, 10)] == [7, 8, 9, 10]
    closing = base(pot_table, (0.0, 0.12, B.GRASP_Z + 0.01), B.CLOSED, True)
    assert _sync_task(t, closing, 6) == (6, 3) and _sync_task(t, closing, 5) == (6, 0)
    on_burner = base([*stove.BURNER, stove.POT_HALF[2]], (*stove.BURNER, 0.1), B.OPEN, True)
    assert _sync_task(t, on_burner, 10) == (10, 3) and _sync_task(t, on_burner, 11) == (11, 3)
    assert _sync_task(t, on_burner, 9) == (10, 0)


def test_button_phases():
    from tempofit_jax.envs.tasks import buttons

    t = buttons.ButtonSequence()
    order = jnp.asarray([2, 0, 1], jnp.int32)
    info = lambda p, hand: {"order": order, "progress": jnp.int32(p), "hand": jnp.asarray(hand, jnp.float32)}
    assert [_sync_task(t, info(0, HOME), i)[0] for i in (0, 1, 2, 5, 9)] == [0, 1, 0, 0, 0]
    at_blue = (*buttons.POSITIONS[2], 0.09)
    # button 2 (first of the order) pressed: descent/rise/home of segment 0 and segment 1's start agree
    assert [_sync_task(t, info(1, at_blue), i)[0] for i in (1, 2, 3, 4, 5)] == [1, 2, 3, 4, 5]
    assert _sync_task(t, info(1, at_blue), 0) == (2, 0)  # the expert missed the press: rise
    assert _sync_task(t, info(1, HOME), 0) == (3, 0)  # ... or, away from it, go home
    assert _sync_task(t, info(2, HOME), 1) == (7, 0) and _sync_task(t, info(2, HOME), 9) == (9, 3)


def test_pad_phases():
    from tempofit_jax.envs.tasks import pads

    t = pads.ReturnToPad()
    start = jnp.int32(1)
    pad = [*pads.PADS[1], S.CUBE_HALF]
    info = lambda cube, hand, grip, pressed: {
        "objects": jnp.asarray([cube], jnp.float32), "hand": jnp.asarray(hand, jnp.float32),
        "grip": jnp.float32(grip), "button_count": jnp.asarray([int(pressed)], jnp.int32),
        "start_pad": start}
    s0 = info(pad, HOME, B.OPEN, False)
    assert [_sync_task(t, s0, i)[0] for i in (0, 1, 2, 3, 8, 12)] == [0, 1, 2, 0, 0, 0]
    carried = [*pads.PADS[1], B.SAFE_Z - B.CUBE_GRASP_DEPTH]
    held = info(carried, (*pads.PADS[1], B.SAFE_Z), B.CLOSED, False)
    assert _sync_task(t, held, 1) == (3, 0) and _sync_task(t, held, 5) == (5, 3)
    tray = [*pads.TRAY, S.CUBE_HALF]
    at_tray = info(tray, (*pads.TRAY, 0.1), B.OPEN, False)
    assert _sync_task(t, at_tray, 6) == (6, 3) and _sync_task(t, at_tray, 2) == (7, 0)
    away = info(tray, HOME, B.OPEN, False)
    assert _sync_task(t, away, 2) == (8, 0) and _sync_task(t, away, 9) == (9, 3)
    after = info(tray, (*pads.BUTTON, 0.09), B.CLOSED, True)
    assert _sync_task(t, after, 9) == (9, 3) and _sync_task(t, after, 8) == (10, 0)
    assert _sync_task(t, info(tray, HOME, B.OPEN, True), 3) == (11, 0)
    held2 = info(carried, (*pads.PADS[1], B.SAFE_Z), B.CLOSED, True)
    assert _sync_task(t, held2, 12) == (14, 0) and _sync_task(t, held2, 16) == (16, 3)
    back = info(pad, (*pads.PADS[1], 0.1), B.OPEN, True)
    assert _sync_task(t, back, 17) == (17, 3) and _sync_task(t, back, 5) == (11, 0)


def test_cup_phases():
    from tempofit_jax.envs.tasks import cups

    t = cups.CupShellGame()
    cube = [*cups.SLOTS[1], S.CUBE_HALF]
    others = [[*cups.SLOTS[0], 0.0], [*cups.SLOTS[2], 0.0]]
    info = lambda cup2, hand, grip, covered, c=cube: {
        "objects": jnp.asarray([c, *others, cup2], jnp.float32), "hand": jnp.asarray(hand, jnp.float32),
        "grip": jnp.float32(grip), "covered": jnp.bool_(covered)}
    parked = [*cups.PARK, 0.0]
    start = info(parked, HOME, B.OPEN, False)
    assert [_sync_task(t, start, i)[0] for i in (0, 1, 2, 5, 12)] == [0, 1, 2, 0, 0]
    carried = [*cups.PARK, B.SAFE_Z - cups.CUP_GRASP_Z]
    held = info(carried, (*cups.PARK, B.SAFE_Z), B.CLOSED, False)
    assert _sync_task(t, held, 0) == (3, 0) and _sync_task(t, held, 4) == (4, 3)
    over = [*cube[:2], 0.0]  # cup2 standing over the cube
    home = info(over, HOME, B.OPEN, True)
    assert [_sync_task(t, home, i)[0] for i in (6, 8, 10)] == [6, 8, 10]
    assert _sync_task(t, home, 3) == (8, 0) and _sync_task(t, home, 14) == (9, 0)
    assert _sync_task(t, info(over, (*cube[:2], 0.15), B.OPEN, True), 3) == (7, 0)
    gripping = info(over, (*cube[:2], cups.CUP_GRASP_Z), B.CLOSED, True)
    assert _sync_task(t, gripping, 11) == (11, 3) and _sync_task(t, gripping, 9) == (11, 0)
    lifted = [*cube[:2], B.SAFE_Z - cups.CUP_GRASP_Z]
    away = info(lifted, (*cube[:2], B.SAFE_Z), B.CLOSED, True)
    assert _sync_task(t, away, 9) == (12, 0) and _sync_task(t, away, 13) == (13, 3)
    uncovered = info(parked, HOME, B.OPEN, True)
    assert _sync_task(t, uncovered, 17) == (17, 3) and _sync_task(t, uncovered, 10) == (17, 0)
    cube_up = [*cube[:2], B.SAFE_Z - (B.GRASP_Z - S.CUBE_HALF)]
    cube_held = info(parked, (*cube[:2], B.SAFE_Z), B.CLOSED, True, cube_up)
    assert _sync_task(t, cube_held, 17) == (20, 0) and _sync_task(t, cube_held, 22) == (22, 3)
    on_plate = info(parked, (*cups.PLATE, 0.1), B.OPEN, True, [*cups.PLATE, S.CUBE_HALF])
    assert _sync_task(t, on_plate, 24) == (24, 3)
