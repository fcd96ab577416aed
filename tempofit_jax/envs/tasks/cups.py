"""Task 3, cup shell game (occlusion): the cube lies on one of three slots, the other two are
covered by identical cups; cover the cube with the spare cup, go home, then lift the cup that
hides the cube, put it aside and move the cube to the plate.

Objects: ``cube``, ``cup0..2`` (cup2 starts at the parking spot). Success: the cube rests on
the plate, released.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.envs import scene as S
from tempofit_jax.envs.tasks import base as B

SLOTS = np.array([(-0.12, 0.14), (0.0, 0.14), (0.12, 0.14)], np.float32)
PARK = np.array([0.2, -0.03], np.float32)
PLATE = np.array([-0.2, -0.03], np.float32)
CUP_HALF = 0.036  # outer half width
CUP_H = 0.062  # height of the walls + lid
KNOB_HALF = (0.012, 0.012, 0.014)
KNOB_Z = CUP_H + KNOB_HALF[2]
CUP_GRASP_Z = S.hand_z_for_finger_centre(KNOB_Z + 0.016)  # fingertips at the lid
CUP_RGBA = (0.7, 0.55, 0.3, 1)


def cup_geoms(name):
    t = 0.004
    g = [S.visual_box(f"{name}_lid", (0, 0, CUP_H - t), (CUP_HALF, CUP_HALF, t), CUP_RGBA)]
    h = (CUP_H - t) / 2
    for k, (x, y, hx, hy) in enumerate([(CUP_HALF - t, 0, t, CUP_HALF), (-CUP_HALF + t, 0, t, CUP_HALF),
                                        (0, CUP_HALF - t, CUP_HALF, t), (0, -CUP_HALF + t, CUP_HALF, t)]):
        g.append(S.visual_box(f"{name}_wall{k}", (x, y, h), (hx, hy, h), CUP_RGBA))
    g.append(S.collide_box(f"{name}_knob", (0, 0, KNOB_Z), KNOB_HALF, (0.4, 0.3, 0.15, 1), 2, 1))
    return g


class CupShellGame(B.Task):
    name = "cup_shell_game"
    default_max_steps = 260

    def build_scene(self, cfg):
        sc = B.new_scene(self.name, cfg)
        sc.static_cylinder("plate", (*PLATE, 0.002), 0.05, 0.002, (0.92, 0.92, 0.95, 1))
        sc.static_cylinder("park_mark", (*PARK, 0.001), 0.045, 0.001, (0.45, 0.37, 0.28, 1))
        sc.slide_body("cube", [S.cube_geom("cube", (0.85, 0.2, 0.15, 1))], z_range=(S.CUBE_HALF, 0.4))
        for i in range(3):
            sc.slide_body(f"cup{i}", cup_geoms(f"cup{i}"), z_range=(0.0, 0.4))
        return sc

    def object_names(self, cfg):
        return ("cube", "cup0", "cup1", "cup2")

    def instructions(self, cfg):
        return ("cover the cube with the free cup, then find the cube again and put it on the "
                "plate",)

    def sample(self, rng, view, cfg, qpos0):
        k1, k2 = jax.random.split(rng)
        slot = jax.random.randint(k1, (), 0, 3)
        slots = jnp.asarray(SLOTS) + B.jitter(k2, (3, 2), cfg)
        others = jnp.asarray([[1, 2], [0, 2], [0, 1]], jnp.int32)[slot]
        cube = jnp.append(slots[slot], S.CUBE_HALF)
        cups = jnp.stack([jnp.append(slots[others[0]], 0.0), jnp.append(slots[others[1]], 0.0),
                          jnp.append(jnp.asarray(PARK), 0.0)])
        pos = jnp.concatenate([cube[None], cups])
        info = {"instruction": jnp.int32(0), "cube_slot": slot.astype(jnp.int32),
                "covered": jnp.bool_(False)}
        return view.set_objects(qpos0, pos), info

    def update(self, info, cfg):
        cube, cups = info["objects"][0], info["objects"][1:]
        over = jnp.linalg.norm(cups[:, :2] - cube[None, :2], axis=-1) < 0.015
        info["covered"] = info["covered"] | jnp.any(over & (cups[:, 2] < 0.005))
        on_plate = B.resting_at(cube, jnp.asarray(PLATE), 0.035)
        info["success"] = info["covered"] & on_plate & B.released(info)
        info["failure"] = jnp.bool_(False)
        return info

    n_subgoals = 3
    # memory decision: the cube covered, the hand home; identical cups hide which covers it
    decision_waypoint = 9
    decision_subgoal = 1

    def decision(self, info):
        """right: the cup over the cube lifted (or the cube itself); wrong: another cup lifted."""
        cube, cups = info["objects"][0], info["objects"][1:]
        lifted = cups[:, 2] > 0.02
        over = jnp.linalg.norm(cups[:, :2] - cube[None, :2], axis=-1) < 0.015
        return jnp.any(lifted & over) | (cube[2] > S.CUBE_HALF + 0.02), jnp.any(lifted & ~over)

    def decision_options(self, info):
        """the three cups; right: the one standing over the cube."""
        cube, cups = info["objects"][0], info["objects"][1:]
        right = jnp.argmin(jnp.linalg.norm(cups[:, :2] - cube[None, :2], axis=-1))
        return cups[:, :2], jnp.ones((3,), bool), right.astype(jnp.int32)

    def subgoals(self, info):
        """the cube covered by a cup; the cube lifted after that (found again); success."""
        lifted = info["objects"][0, 2] > S.CUBE_HALF + 0.02
        return jnp.stack([info["covered"], info["covered"] & lifted, info["success"]])

    def waypoints(self, info):
        objs = info["objects"]
        cube = objs[0]
        p = B.Plan()
        # cover: the spare cup is cup2 (starts at the parking spot); waypoints 0 ... 8
        p.pick(objs[3, :2], z=CUP_GRASP_Z).place(cube[:2], z=CUP_GRASP_Z + 0.004).home(hold=4)
        # uncover: the cup that now stands over the cube is cup2 again (privileged); 9 ... 16
        p.pick(objs[3, :2], z=CUP_GRASP_Z).place(PARK, z=CUP_GRASP_Z + 0.004)
        p.pick(cube[:2]).place(PLATE).home()  # 17 ... 20, 21 ... 24, 25
        return p.stack()

    def resync(self, info, idx, count):
        """Not yet covered: a grasped cup2 is carried over the cube (from its lift, 3), else cup2
        is picked (0). Covered, cup2 still over the cube: after the cover, rise (7) or go home
        (8), then pick cup2 up again (up to its close, 11). Covered, cup2 away from the cube: a
        grasped cup2 goes on to the parking spot (from its lift, 12); a grasped cube to the
        plate (from its lift, 20); otherwise the cube is picked (17). Positions that agree are
        kept, the last cup or cube release among them."""
        cube, cup = info["objects"][0], info["objects"][3]
        cup_held = B.holding(info, cup, CUP_GRASP_Z)
        cube_held = B.holding(info, cube, B.CUBE_GRASP_DEPTH)
        covering = (jnp.linalg.norm(cup[:2] - cube[:2]) < 0.015) & (cup[2] < 0.005)
        cup_lifted = cup[2] > B.LIFTED
        cube_lifted = cube[2] > S.CUBE_HALF + B.LIFTED
        at_plate = jnp.linalg.norm(cube[:2] - jnp.asarray(PLATE)) < 0.035
        between = lambda lo, hi: (idx >= lo) & (idx <= hi)
        ok_open = jnp.where(cup_held, between(3, 6) | ((idx == 2) & ~cup_lifted), between(0, 2))
        to_open = jnp.where(cup_held, 3, 0)
        ok_cov = jnp.where(cup_held, jnp.isin(idx, jnp.asarray([5, 6, 11, 12])), between(6, 11))
        to_cov = jnp.where(cup_held, 11, jnp.where(idx > 11, 9, jnp.where(B.near_xy(info, cube[:2]), 7, 8)))
        ok_away = jnp.where(cup_held, between(11, 15),
                            jnp.where(cube_held, between(20, 23) | ((idx == 19) & ~cube_lifted),
                                      between(15, 19) | ((idx >= 23) & at_plate)))
        to_away = jnp.where(cup_held, 12, jnp.where(cube_held, 20, 17))
        covered = info["covered"]
        ok = jnp.where(~covered, ok_open, jnp.where(covering, ok_cov, ok_away))
        to = jnp.where(~covered, to_open, jnp.where(covering, to_cov, to_away))
        return B.keep_or(idx, count, ok, to)
