"""Task 2, button sequence (sequencing): press three coloured buttons in the order the
instruction gives, returning home between presses. Buttons spring back (no visible state).

Instruction: one of the 6 orders. Success: the three presses in order. Failure: any press of a
button other than the next one in the order.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.envs import scene as S
from tempofit_jax.envs.tasks import base as B

COLORS = ("red", "green", "blue")
RGBA = ((0.85, 0.15, 0.12, 1), (0.15, 0.7, 0.2, 1), (0.15, 0.3, 0.85, 1))
POSITIONS = np.array([(-0.15, 0.12), (0.0, 0.17), (0.15, 0.12)], np.float32)
ORDERS = np.array(list(itertools.permutations(range(3))), np.int32)  # [6, 3]


class ButtonSequence(B.Task):
    name = "button_sequence"
    default_max_steps = 140

    def build_scene(self, cfg):
        sc = B.new_scene(self.name, cfg)
        for i, c in enumerate(COLORS):
            S.button(sc, f"button_{c}", POSITIONS[i], RGBA[i])
        return sc

    def instructions(self, cfg):
        return tuple(
            "press the {} button, then the {} button, then the {} button".format(
                *(COLORS[i] for i in order))
            for order in ORDERS
        )

    def sample(self, rng, view, cfg, qpos0):
        k = jax.random.randint(rng, (), 0, len(ORDERS))
        info = {"instruction": k.astype(jnp.int32), "order": jnp.asarray(ORDERS)[k],
                "progress": jnp.int32(0)}
        return qpos0, info

    def update(self, info, cfg):
        info, events = B.press_update(info, "button", jnp.asarray(POSITIONS))
        nxt = info["order"][jnp.minimum(info["progress"], 2)]
        correct = events[nxt]
        wrong = jnp.any(events & (jnp.arange(3) != nxt))
        info["progress"] = info["progress"] + correct.astype(jnp.int32)
        info["success"] = info["progress"] >= 3
        info["failure"] = wrong & (info["progress"] < 3) | info.get("failure", False)
        return info

    n_subgoals = 3
    # memory decision: one button pressed, the hand home; springing buttons show no progress
    decision_waypoint = 4
    decision_subgoal = 1

    def decision(self, info):
        """right: the second button of the order pressed; wrong: any other press."""
        return info["progress"] >= 2, info["failure"]

    def decision_options(self, info):
        """the three buttons; right: the second of the order."""
        return jnp.asarray(POSITIONS), jnp.ones((3,), bool), info["order"][1].astype(jnp.int32)

    def subgoals(self, info):
        """the first, second and third button of the order pressed (the third is success)."""
        return info["progress"] >= jnp.arange(1, 4)

    def waypoints(self, info):
        p = B.Plan()
        pos = jnp.asarray(POSITIONS)
        for j in range(3):
            p.press(pos[info["order"][j]]).home(hold=3)  # 4j ... 4j + 3
        return p.stack()

    def resync(self, info, idx, count):
        """With ``progress`` = p buttons of the order pressed: the approach and descent onto
        button p agree, and so do the descent, rise and trip home after button p - 1 (the press
        registers on the way down). Otherwise: before any press, start at the first button (0);
        after one, rise from the button just pressed (4(p-1) + 2) if the hand is still at it, else
        go home (4(p-1) + 3), then on to the next."""
        p = info["progress"]
        seg, local = idx // 4, idx % 4
        ok = ((seg == p) & (local <= 1)) | ((seg == p - 1) & (local >= 1))
        last = jnp.asarray(POSITIONS)[info["order"][jnp.clip(p - 1, 0, 2)]]
        to = jnp.where(p == 0, 0, 4 * (p - 1) + jnp.where(B.near_xy(info, last), 2, 3))
        return B.keep_or(idx, count, ok, to)
