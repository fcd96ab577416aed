"""Task 6, put two in the bin (LIBERO-Long-like "put both ... in ..."): a random number of
identical cubes on the table and an opaque bin with a small hole in its lid; exactly two go in,
then press "done". ``two_in_bin_open`` is the Markovian control: a fixed count and an open,
low bin, so the scene always shows how many are in.

Objects: ``cube0..cube{MAX-1}``; unused cubes are parked off-table behind the base camera. The
used cubes occupy their (random) slots in slot order, and the expert takes them in that order.
Success: "done" pressed with exactly two cubes in the bin. Failure: "done" pressed with any
other count, or a third cube in the bin.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.envs import scene as S
from tempofit_jax.envs.tasks import base as B

MAX_CUBES = 4
SLOTS = B.table_slots((-0.17, -0.06, 0.05), (0.03, 0.15))  # [6, 2]
BIN = np.array([0.17, 0.13], np.float32)
BIN_HALF = 0.06
DONE = np.array([-0.19, -0.08], np.float32)
PARKED = np.array([0.0, -2.5], np.float32)
BIN_RGBA = (0.3, 0.3, 0.33, 1)


def on_table(objects) -> jax.Array:
    """bool [MAX_CUBES]: the cubes in play and not over the bin (parked cubes sit at y = -2.5; a
    cube over the bin is in it or falling in)."""
    over_bin = jnp.all(jnp.abs(objects[:, :2] - jnp.asarray(BIN)) < BIN_HALF, axis=-1)
    return (objects[:, 1] > -1.0) & ~over_bin


class PutTwoInBin(B.Task):
    """``opaque=True``: counts in ``counts`` (random), closed bin with a lid hole.
    ``opaque=False``: the control variant (fixed count, open low bin)."""

    default_max_steps = 170

    def __init__(self, opaque: bool = True, counts=(3, 4)):
        self.opaque = opaque
        self.counts = tuple(counts) if opaque else (3,)
        self.name = "two_in_bin" if opaque else "two_in_bin_open"
        if not all(2 <= c <= MAX_CUBES for c in self.counts):
            raise ValueError(f"PutTwoInBin: counts must lie in [2, {MAX_CUBES}], got {self.counts}")

    def build_scene(self, cfg):
        sc = B.new_scene(self.name, cfg)
        x, y = float(BIN[0]), float(BIN[1])
        hgt = 0.1 if self.opaque else 0.025
        t = 0.004
        for k, (dx, dy, hx, hy) in enumerate([(BIN_HALF, 0, t, BIN_HALF), (-BIN_HALF, 0, t, BIN_HALF),
                                              (0, BIN_HALF, BIN_HALF, t), (0, -BIN_HALF, BIN_HALF, t)]):
            sc.static_box(f"bin_wall{k}", (x + dx, y + dy, hgt / 2), (hx, hy, hgt / 2), BIN_RGBA)
        sc.static_box("bin_floor", (x, y, 0.001), (BIN_HALF, BIN_HALF, 0.001), (0.2, 0.2, 0.22, 1))
        if self.opaque:  # lid with a square hole of half width h
            h, z, w = 0.032, hgt, (BIN_HALF - 0.032) / 2
            for k, (dx, dy, hx, hy) in enumerate([(h + w, 0, w, BIN_HALF), (-h - w, 0, w, BIN_HALF),
                                                  (0, h + w, h, w), (0, -h - w, h, w)]):
                sc.static_box(f"bin_lid{k}", (x + dx, y + dy, z), (hx + t, hy + t, t), BIN_RGBA)
        S.button(sc, "done", DONE, (0.9, 0.9, 0.9, 1))
        for i in range(MAX_CUBES):
            sc.slide_body(f"cube{i}", [S.cube_geom(f"cube{i}", (0.85, 0.2, 0.15, 1))],
                          z_range=(S.CUBE_HALF, 0.4), xy_range=3.0)
        return sc

    def object_names(self, cfg):
        return tuple(f"cube{i}" for i in range(MAX_CUBES))

    def instructions(self, cfg):
        return ("put two cubes in the bin, then press the done button",)

    def sample(self, rng, view, cfg, qpos0):
        k1, k2, k3 = jax.random.split(rng, 3)
        n = jnp.asarray(self.counts, jnp.int32)[jax.random.randint(k1, (), 0, len(self.counts))]
        used = jnp.arange(MAX_CUBES) < n
        # the used cubes take their slots in slot order, so "cube 0, then cube 1" (the expert's
        # picks) is a rule the camera shows: the first occupied slot in SLOTS order (front row,
        # left to right, then the back row). In a random order the choice among identical cubes
        # would be invisible, and a single-frame policy could only average the expert's targets.
        idx = B.choose(k2, len(SLOTS), MAX_CUBES)
        idx = jnp.sort(jnp.where(used, idx, len(SLOTS) + idx)) % len(SLOTS)
        slots = jnp.asarray(SLOTS)[idx] + B.jitter(k3, (MAX_CUBES, 2), cfg)
        xy = jnp.where(used[:, None], slots, jnp.asarray(PARKED) + 0.1 * jnp.arange(MAX_CUBES)[:, None])
        pos = jnp.concatenate([xy, jnp.full((MAX_CUBES, 1), S.CUBE_HALF)], axis=1)
        info = {"instruction": jnp.int32(0), "n_cubes": n}
        return view.set_objects(qpos0, pos), info

    def in_bin(self, objects):
        return jnp.all(jnp.abs(objects[:, :2] - jnp.asarray(BIN)) < BIN_HALF - 0.01, axis=-1) & (
            objects[:, 2] < 0.05)

    def update(self, info, cfg):
        info, events = B.press_update(info, "done", jnp.asarray(DONE)[None])
        count = jnp.sum(self.in_bin(info["objects"]))
        info["in_bin"] = count.astype(jnp.int32)
        pressed = info["done_count"][0] > 0
        info["success"] = pressed & (count == 2)
        info["failure"] = (pressed & (count != 2)) | (count > 2)
        return info

    n_subgoals = 3
    # memory decision: two cubes dropped; the opaque bin hides how many are in (the control's does not)
    decision_waypoint = 12
    decision_subgoal = 2

    def decision(self, info):
        """right: "done" pressed at two; wrong: "done" at another count, or a cube lifted off the
        table again (a third one taken)."""
        objs = info["objects"]
        lifted = on_table(objs) & (objs[:, 2] > S.CUBE_HALF + 0.02)
        return info["success"], info["failure"] | jnp.any(lifted)

    def decision_options(self, info):
        """"done" (right) or one of the cubes still on the table (wrong; parked and binned
        cubes are invalid rows)."""
        objs = info["objects"]
        xy = jnp.concatenate([jnp.asarray(DONE)[None], objs[:, :2]])
        return xy, jnp.concatenate([jnp.ones((1,), bool), on_table(objs)]), jnp.int32(0)

    def subgoals(self, info):
        """one cube in the bin; two cubes in the bin; success ("done" pressed at two)."""
        return jnp.stack([info["in_bin"] >= 1, info["in_bin"] >= 2, info["success"]])

    def waypoints(self, info):
        objs = info["objects"]
        p = B.Plan()
        for i in range(2):  # cubes 0 and 1 are always on the table
            p.pick(objs[i, :2]).drop(BIN)  # waypoints 6i ... 6i+5 (pick: 4, drop: 2)
        p.press(DONE).home()  # 12 ... 15
        return p.stack()

    def grasped(self, info):
        """bool [2]: cube 0 / 1 is between the closed fingers (the last gripper command closed,
        the cube under the hand at grasp depth)."""
        return jax.vmap(lambda pos: B.holding(info, pos, B.CUBE_GRASP_DEPTH))(info["objects"][:2])

    def resync(self, info, idx, count):
        """Continue the plan from the state: a grasped cube (0 or 1) is carried to the bin
        (from its lift waypoint, 6i + 3, unless it is still on the table being closed on);
        otherwise the first of cubes 0, 1 not over the bin
        is picked (from 6i), or "done" is pressed (12) once both are. A plan position that
        already agrees is kept: the approach, descent and close of the cube next in turn, the
        lift, carry and release of the grasped one, the release hold of a cube just let go
        over the bin, the press once both are in."""
        grasped = self.grasped(info)
        over = jnp.all(jnp.abs(info["objects"][:2, :2] - jnp.asarray(BIN)) < BIN_HALF, axis=-1) & ~grasped
        first = jnp.where(~over[0], 0, jnp.where(~over[1], 1, 2))
        seg, local = idx // 6, idx % 6
        pressing = idx >= 12
        g = jnp.argmax(grasped)
        lifted = info["objects"][g, 2] > S.CUBE_HALF + B.LIFTED
        # the close (6i + 2) agrees only while the grasped cube is still on the table: once a
        # learner has lifted it, the plan goes on from the lift instead of back down
        ok_grasped = ~pressing & (seg == g) & ((local >= 3) | ((local == 2) & ~lifted))
        ok_free = jnp.where(pressing, first == 2,
                            jnp.where(over[jnp.minimum(seg, 1)], local == 5, (seg == first) & (local <= 2)))
        ok = jnp.where(grasped.any(), ok_grasped, ok_free)
        return B.keep_or(idx, count, ok, jnp.where(grasped.any(), 6 * g + 3, 6 * first))
