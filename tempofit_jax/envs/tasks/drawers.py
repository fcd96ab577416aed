"""Task 5, two drawers (hidden inside): one of two drawers is open; put the cube in it, close
it, press the button, then reopen the same drawer and take the cube out to the plate.

Objects: ``cube``; hinges: ``drawer0``, ``drawer1`` (slide joints, 0 = closed, opening toward
the robot). Success: after the press the cube rests on the plate, released.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.envs import scene as S
from tempofit_jax.envs.tasks import base as B

CABINETS = np.array([(-0.11, 0.2), (0.11, 0.2)], np.float32)
IN_HALF = (0.05, 0.05)  # drawer interior half extents
WALL = 0.005
OPEN = 0.12  # drawer travel
FRONT_H = 0.065
TOP_Z = 0.072
HANDLE_HALF = (0.012, 0.008, 0.016)
HANDLE_DY = IN_HALF[1] + 2 * WALL + 0.03  # handle centre in front of the drawer centre
HANDLE_Z = 0.04
HANDLE_GRASP_Z = S.hand_z_for_finger_centre(HANDLE_Z + 0.01)
CUBE_START = np.array([0.0, -0.02], np.float32)
PLATE = np.array([-0.2, -0.06], np.float32)
BUTTON = np.array([0.2, -0.06], np.float32)
HALF = 0.0  # grip command for half-open fingers (finger offset 0.027 m)
BODY_RGBA = (0.55, 0.6, 0.65, 1)
DRAWER_RGBA = (0.75, 0.78, 0.8, 1)


def _cabinet(sc, i, xy):
    x, y = float(xy[0]), float(xy[1])
    hx, hy = IN_HALF[0] + 2 * WALL + 0.004, IN_HALF[1] + 2 * WALL
    sc.static_box(f"cab{i}_top", (x, y, TOP_Z), (hx, hy + 0.004, 0.005), BODY_RGBA)
    for s in (-1, 1):
        sc.static_box(f"cab{i}_side{s + 1}", (x + s * (hx - 0.002), y, TOP_Z / 2), (0.002, hy, TOP_Z / 2),
                      BODY_RGBA)
    sc.static_box(f"cab{i}_back", (x, y + hy, TOP_Z / 2), (hx, 0.002, TOP_Z / 2), BODY_RGBA)
    hxw, hyw = IN_HALF[0] + WALL, IN_HALF[1] + WALL
    geoms = [
        S.visual_box(f"drawer{i}_floor", (0, 0, 0.001), (hxw, hyw, 0.001), (0.5, 0.5, 0.52, 1)),
        S.collide_box(f"drawer{i}_front", (0, -hyw, FRONT_H / 2), (hxw + 0.004, WALL, FRONT_H / 2),
                      DRAWER_RGBA, 4, 0),
        S.collide_box(f"drawer{i}_back", (0, hyw, 0.025), (hxw, WALL, 0.025), DRAWER_RGBA, 4, 0),
        S.collide_box(f"drawer{i}_left", (-hxw, 0, 0.025), (WALL, hyw, 0.025), DRAWER_RGBA, 4, 0),
        S.collide_box(f"drawer{i}_right", (hxw, 0, 0.025), (WALL, hyw, 0.025), DRAWER_RGBA, 4, 0),
        S.visual_box(f"drawer{i}_bar", (0, -hyw - 0.015, HANDLE_Z), (0.004, 0.015, 0.004), (0.2, 0.2, 0.2, 1)),
        S.collide_box(f"drawer{i}_handle", (0, -HANDLE_DY, HANDLE_Z), HANDLE_HALF, (0.2, 0.2, 0.2, 1), 2, 1),
    ]
    sc.raw_body(
        f'<body name="drawer{i}" pos="{x} {y} 0">'
        f'<joint name="drawer{i}" type="slide" axis="0 -1 0" range="0 {OPEN}" damping="8"/>'
        '<inertial pos="0 0 0.02" mass="0.2" diaginertia="1e-4 1e-4 1e-4"/>'
        + "".join(geoms) + "</body>"
    )


class TwoDrawers(B.Task):
    name = "two_drawers"
    default_max_steps = 300

    def build_scene(self, cfg):
        sc = B.new_scene(self.name, cfg)
        for i, xy in enumerate(CABINETS):
            _cabinet(sc, i, xy)
        sc.static_cylinder("plate", (*PLATE, 0.002), 0.05, 0.002, (0.92, 0.92, 0.95, 1))
        S.button(sc, "button", BUTTON, (0.85, 0.75, 0.1, 1))
        sc.slide_body("cube", [S.cube_geom("cube", (0.85, 0.2, 0.15, 1))], z_range=(S.CUBE_HALF, 0.4))
        return sc

    def object_names(self, cfg):
        return ("cube",)

    def hinge_names(self, cfg):
        return ("drawer0", "drawer1")

    def instructions(self, cfg):
        return ("put the cube in the open drawer and close it, press the button, then take the "
                "cube out of that drawer and put it on the plate",)

    def sample(self, rng, view, cfg, qpos0):
        k1, k2 = jax.random.split(rng)
        d = jax.random.randint(k1, (), 0, 2)
        xy = jnp.asarray(CUBE_START) + B.jitter(k2, (2,), cfg)
        qpos = view.set_objects(qpos0, jnp.append(xy, S.CUBE_HALF)[None])
        qpos = view.set_hinges(qpos, jnp.where(jnp.arange(2) == d, OPEN, 0.0))
        info = {"instruction": jnp.int32(0), "drawer": d.astype(jnp.int32)}
        return qpos, info

    def update(self, info, cfg):
        info, _ = B.press_update(info, "button", jnp.asarray(BUTTON)[None])
        pressed = info["button_count"][0] > 0
        cube = info["objects"][0]
        info["success"] = pressed & B.resting_at(cube, jnp.asarray(PLATE), 0.035) & B.released(info)
        info["failure"] = jnp.bool_(False)
        return info

    n_subgoals = 4
    # memory decision: the button pressed; closed drawers hide which one holds the cube
    decision_waypoint = 17
    decision_subgoal = 3

    def decision(self, info):
        """right / wrong: the drawer holding the cube / the other one pulled open by 3 cm."""
        opened = info["hinges"] > 0.03
        mine = jnp.arange(2) == info["drawer"]
        return jnp.any(opened & mine), jnp.any(opened & ~mine)

    def decision_options(self, info):
        """the two drawers' handles (closed); right: the drawer holding the cube."""
        xy = jnp.asarray(CABINETS) - jnp.array([0.0, HANDLE_DY])
        return xy, jnp.ones((2,), bool), info["drawer"].astype(jnp.int32)

    def subgoals(self, info):
        """the cube released inside the open drawer; that drawer closed; the button pressed;
        success."""
        cube, d = info["objects"][0], info["drawer"]
        cab = jnp.asarray(CABINETS)[d]
        opening = info["hinges"][d]
        centre_y = cab[1] - opening  # the drawer's interior centre moves with it
        inside = ((jnp.abs(cube[0] - cab[0]) < IN_HALF[0]) & (jnp.abs(cube[1] - centre_y) < IN_HALF[1])
                  & (cube[2] < TOP_Z))
        closed = opening < 0.01
        pressed = info["button_count"][0] > 0
        return jnp.stack([inside & B.released(info), inside & closed, pressed, info["success"]])

    def waypoints(self, info):
        d = info["drawer"]
        cab = jnp.asarray(CABINETS)[d]
        handle = lambda o: cab + jnp.array([0.0, -HANDLE_DY - o])
        centre_open = cab - jnp.array([0.0, OPEN])
        cube = info["objects"][0]
        hz = HANDLE_GRASP_Z
        p = B.Plan()
        p.pick(cube[:2]).place(centre_open, z=B.GRASP_Z + 0.006)
        # close: grasp the handle where it is now, push to closed
        # (half-open fingers: the inner finger must stay clear of the cube behind the front)
        p.go(jnp.append(handle(OPEN), B.SAFE_Z), HALF)
        p.go(jnp.append(handle(OPEN), hz), HALF, 2).go(jnp.append(handle(OPEN), hz), B.CLOSED, 4)
        p.go(jnp.append(handle(-0.004), hz), B.CLOSED, 2).go(jnp.append(handle(-0.004), hz), HALF, 3)
        p.go(jnp.append(handle(0.0), 0.14), HALF)
        p.press(BUTTON)
        # reopen the same drawer
        p.go(jnp.append(handle(0.0), 0.14), HALF)
        p.go(jnp.append(handle(0.0), hz), HALF, 2).go(jnp.append(handle(0.0), hz), B.CLOSED, 4)
        p.go(jnp.append(handle(OPEN), hz), B.CLOSED, 2).go(jnp.append(handle(OPEN), hz), HALF, 3)
        p.go(jnp.append(handle(OPEN), B.SAFE_Z), B.OPEN)
        p.pick(cube[:2]).place(PLATE).home()
        return p.stack()
