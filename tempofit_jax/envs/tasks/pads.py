"""Task 4, return to pad (recall): the cube starts on one of three identical pads; move it to
the tray, press the button, then return it to the pad it came from.

Success: after the press, the cube rests on its start pad, released. Failure: after the press,
the cube rests on another pad.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.envs import scene as S
from tempofit_jax.envs.tasks import base as B

PADS = np.array([(-0.14, 0.15), (0.0, 0.15), (0.14, 0.15)], np.float32)
TRAY = np.array([-0.17, -0.04], np.float32)
BUTTON = np.array([0.17, -0.04], np.float32)


class ReturnToPad(B.Task):
    name = "return_to_pad"
    default_max_steps = 190

    def build_scene(self, cfg):
        sc = B.new_scene(self.name, cfg)
        for i, xy in enumerate(PADS):
            sc.static_box(f"pad{i}", (*xy, 0.0015), (0.035, 0.035, 0.0015), (0.35, 0.35, 0.38, 1))
        sc.static_box("tray", (*TRAY, 0.0015), (0.05, 0.04, 0.0015), (0.2, 0.45, 0.3, 1))
        for k, (dx, dy, hx, hy) in enumerate([(0.05, 0, 0.003, 0.04), (-0.05, 0, 0.003, 0.04),
                                              (0, 0.04, 0.05, 0.003), (0, -0.04, 0.05, 0.003)]):
            sc.static_box(f"tray_rim{k}", (TRAY[0] + dx, TRAY[1] + dy, 0.008), (hx, hy, 0.008),
                          (0.15, 0.35, 0.22, 1))
        S.button(sc, "button", BUTTON, (0.85, 0.75, 0.1, 1))
        sc.slide_body("cube", [S.cube_geom("cube", (0.85, 0.2, 0.15, 1))], z_range=(S.CUBE_HALF, 0.4))
        return sc

    def object_names(self, cfg):
        return ("cube",)

    def instructions(self, cfg):
        return ("move the cube to the tray, press the button, then put the cube back where it was",)

    def sample(self, rng, view, cfg, qpos0):
        k1, k2 = jax.random.split(rng)
        pad = jax.random.randint(k1, (), 0, 3)
        xy = jnp.asarray(PADS)[pad] + B.jitter(k2, (2,), cfg)
        info = {"instruction": jnp.int32(0), "start_pad": pad.astype(jnp.int32)}
        return view.set_objects(qpos0, jnp.append(xy, S.CUBE_HALF)[None]), info

    def update(self, info, cfg):
        info, _ = B.press_update(info, "button", jnp.asarray(BUTTON)[None])
        pressed = info["button_count"][0] > 0
        cube = info["objects"][0]
        on = jax.vmap(lambda xy: B.resting_at(cube, xy, 0.03))(jnp.asarray(PADS))
        home_pad = on[info["start_pad"]]
        info["success"] = pressed & home_pad & B.released(info)
        info["failure"] = pressed & jnp.any(on & (jnp.arange(3) != info["start_pad"])) & B.released(info)
        return info

    n_subgoals = 3
    # memory decision: the button pressed; the cube on the tray hides which pad it left
    decision_waypoint = 11
    decision_subgoal = 2

    def decision(self, info):
        """right / wrong: the cube carried over (within 3 cm of) its start pad / another pad, or
        resting there."""
        cube = info["objects"][0]
        held = B.holding(info, cube, B.CUBE_GRASP_DEPTH)
        over = jnp.linalg.norm(info["hand"][None, :2] - jnp.asarray(PADS), axis=-1) < 0.03
        start = jnp.arange(3) == info["start_pad"]
        return info["success"] | jnp.any(held & over & start), info["failure"] | jnp.any(held & over & ~start)

    def subgoals(self, info):
        """the cube put on the tray; the button pressed; success (the cube back on its pad)."""
        on_tray = B.resting_at(info["objects"][0], jnp.asarray(TRAY), 0.04) & B.released(info)
        pressed = info["button_count"][0] > 0
        return jnp.stack([on_tray, pressed, info["success"]])

    def waypoints(self, info):
        cube = info["objects"][0]
        p = B.Plan()
        p.pick(cube[:2]).place(TRAY).press(BUTTON)  # 0 ... 3, 4 ... 7, 8 ... 10
        p.pick(cube[:2]).place(jnp.asarray(PADS)[info["start_pad"]]).home()  # 11 ... 14, 15 ... 18, 19
        return p.stack()

    def resync(self, info, idx, count):
        """Before the press: a grasped cube goes to the tray (from the lift, 3); a cube on the
        tray is followed by the press (rising from the tray first, 7, if the hand is there, else
        8); otherwise the cube is picked (0). After it: a grasped cube goes to its pad (from
        the lift, 14); a cube let go on its pad finishes the release; otherwise it is picked
        again (11), rising from the button first (10) if the hand is still there. Positions
        that agree are kept (the close of a cube still on the table among them)."""
        cube = info["objects"][0]
        pressed = info["button_count"][0] > 0
        held = B.holding(info, cube, B.CUBE_GRASP_DEPTH)
        lifted = cube[2] > S.CUBE_HALF + B.LIFTED
        on_tray = jnp.linalg.norm(cube[:2] - jnp.asarray(TRAY)) < 0.04
        on_pad = jnp.linalg.norm(cube[:2] - jnp.asarray(PADS)[info["start_pad"]]) < 0.04
        between = lambda lo, hi: (idx >= lo) & (idx <= hi)
        ok_before = jnp.where(held, between(3, 6) | ((idx == 2) & ~lifted),
                              jnp.where(on_tray, between(6, 9), between(0, 2)))
        to_before = jnp.where(held, 3, jnp.where(on_tray, jnp.where(B.near_xy(info, TRAY), 7, 8), 0))
        ok_after = jnp.where(held, between(14, 17) | ((idx == 13) & ~lifted),
                             between(9, 13) | ((idx >= 17) & on_pad))
        to_after = jnp.where(held, 14, jnp.where(B.near_xy(info, BUTTON) & (idx <= 9), 10, 11))
        return B.keep_or(idx, count, jnp.where(pressed, ok_after, ok_before),
                         jnp.where(pressed, to_after, to_before))
