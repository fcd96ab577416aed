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

    def subgoals(self, info):
        """the cube put on the tray; the button pressed; success (the cube back on its pad)."""
        on_tray = B.resting_at(info["objects"][0], jnp.asarray(TRAY), 0.04) & B.released(info)
        pressed = info["button_count"][0] > 0
        return jnp.stack([on_tray, pressed, info["success"]])

    def waypoints(self, info):
        cube = info["objects"][0]
        p = B.Plan()
        p.pick(cube[:2]).place(TRAY).press(BUTTON)
        p.pick(cube[:2]).place(jnp.asarray(PADS)[info["start_pad"]]).home()
        return p.stack()
