"""Task 1, stove toggle (subtle change): press a switch with no visible state, return home,
then put the pot on the burner. The home frame after the press equals the start frame.

Objects: ``pot`` (graspable box). Fixtures: switch (button) and burner (flat disc).
Success: the stove is on (odd number of presses) and the pot rests on the burner, released.
Failure: the pot rests on the burner while the stove is off.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.envs import scene as S
from tempofit_jax.envs.tasks import base as B

SWITCH = np.array([-0.18, 0.02], np.float32)
BURNER = np.array([0.14, 0.17], np.float32)
POT_SLOTS = B.table_slots((-0.08, 0.0, 0.08), (0.08, 0.16))
POT_HALF = (0.035, 0.025, 0.025)
POT_GRASP_DEPTH = B.GRASP_Z + 0.01 - POT_HALF[2]  # a grasped pot's centre below the hand origin


class StoveToggle(B.Task):
    name = "stove_toggle"
    default_max_steps = 130

    def build_scene(self, cfg):
        sc = B.new_scene(self.name, cfg)
        S.button(sc, "switch", SWITCH, (0.75, 0.75, 0.72, 1))
        sc.static_cylinder("burner", (*BURNER, 0.002), 0.055, 0.002, (0.15, 0.15, 0.15, 1))
        sc.static_cylinder("burner_ring", (*BURNER, 0.0045), 0.035, 0.0005, (0.35, 0.1, 0.08, 1))
        sc.slide_body("pot", [
            S.collide_box("pot", (0, 0, 0), POT_HALF, (0.25, 0.3, 0.45, 1), 2, 5),
            S.visual_box("pot_knob", (0, 0, POT_HALF[2] + 0.006), (0.008, 0.008, 0.006),
                         (0.1, 0.1, 0.1, 1)),
        ], z_range=(POT_HALF[2], 0.4))
        return sc

    def object_names(self, cfg):
        return ("pot",)

    def instructions(self, cfg):
        return ("turn on the stove, then put the pot on the burner",)

    def sample(self, rng, view, cfg, qpos0):
        k1, k2 = jax.random.split(rng)
        slot = jax.random.randint(k1, (), 0, len(POT_SLOTS))
        xy = jnp.asarray(POT_SLOTS)[slot] + B.jitter(k2, (2,), cfg)
        pot = jnp.append(xy, POT_HALF[2])[None]
        info = {"instruction": jnp.int32(0), "pot_start": pot[0]}
        return view.set_objects(qpos0, pot), info

    def update(self, info, cfg):
        info, _ = B.press_update(info, "switch", jnp.asarray(SWITCH)[None])
        on = (info["switch_count"][0] % 2) == 1
        pot = info["objects"][0]
        on_burner = B.resting_at(pot, jnp.asarray(BURNER), 0.03, POT_HALF[2])
        info["stove_on"] = on
        info["success"] = on & on_burner & B.released(info)
        info["failure"] = ~on & on_burner & B.released(info)
        return info

    n_subgoals = 3
    # memory decision: the switch pressed, the hand home; that frame equals the start frame
    decision_waypoint = 4
    decision_subgoal = 1

    def decision(self, info):
        """right: the pot lifted with the stove on; wrong: the switch pressed again (off)."""
        lifted = info["objects"][0, 2] > POT_HALF[2] + 0.02
        return info["stove_on"] & lifted, ~info["stove_on"]

    def decision_options(self, info):
        """the pot (right) or the switch again (wrong)."""
        xy = jnp.stack([info["objects"][0, :2], jnp.asarray(SWITCH)])
        return xy, jnp.ones((2,), bool), jnp.int32(0)

    def subgoals(self, info):
        """stove on; the pot lifted while it is on; success."""
        lifted = info["objects"][0, 2] > POT_HALF[2] + 0.02
        return jnp.stack([info["stove_on"], info["stove_on"] & lifted, info["success"]])

    def waypoints(self, info):
        p = B.Plan()
        p.press(SWITCH).home(hold=4)  # 0 ... 3
        pot = info["objects"][0]
        p.pick(pot[:2], z=B.GRASP_Z + 0.01)  # 4 ... 7
        p.place(BURNER, z=B.GRASP_Z + 0.012).home()  # 8 ... 11, 12
        return p.stack()

    def resync(self, info, idx, count):
        """Stove off: press the switch (from 0; the descent onto it agrees). Stove on: a grasped
        pot is carried to the burner (from the lift, 7); a pot let go on the burner finishes its
        release (10, 11); otherwise the pot is picked (from 4), after rising from a switch
        pressed just now (2) and the trip home (3), which agree."""
        pot = info["objects"][0]
        on = info["stove_on"]
        held = B.holding(info, pot, POT_GRASP_DEPTH)
        lifted = pot[2] > POT_HALF[2] + B.LIFTED
        at_burner = jnp.linalg.norm(pot[:2] - jnp.asarray(BURNER)) < 0.03
        at_switch = B.near_xy(info, SWITCH)
        ok_off = idx <= 1
        ok_held = ((idx >= 7) & (idx <= 10)) | ((idx == 6) & ~lifted)
        ok_free = jnp.where(at_burner & (idx >= 10), True,
                            ((idx >= 2) & (idx <= 6)) | ((idx == 1) & at_switch))
        ok = jnp.where(~on, ok_off, jnp.where(held, ok_held, ok_free))
        to_free = jnp.where(at_burner & (idx >= 8), 10, jnp.where(at_switch & (idx <= 1), 2, 4))
        to = jnp.where(~on, 0, jnp.where(held, jnp.where(lifted | (idx != 5), 7, 6), to_free))
        return B.keep_or(idx, count, ok, to)
