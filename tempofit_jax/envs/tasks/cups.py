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

    def subgoals(self, info):
        """the cube covered by a cup; the cube lifted after that (found again); success."""
        lifted = info["objects"][0, 2] > S.CUBE_HALF + 0.02
        return jnp.stack([info["covered"], info["covered"] & lifted, info["success"]])

    def waypoints(self, info):
        objs = info["objects"]
        cube = objs[0]
        p = B.Plan()
        # cover: the spare cup is cup2 (starts at the parking spot)
        p.pick(objs[3, :2], z=CUP_GRASP_Z).place(cube[:2], z=CUP_GRASP_Z + 0.004).home(hold=4)
        # uncover: the cup that now stands over the cube is cup2 again (privileged)
        p.pick(objs[3, :2], z=CUP_GRASP_Z).place(PARK, z=CUP_GRASP_Z + 0.004)
        p.pick(cube[:2]).place(PLATE).home()
        return p.stack()
