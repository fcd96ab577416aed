"""Shared task machinery: state views on ``qpos``, the ``Task`` interface, press detection,
slot sampling and the waypoint builder the scripted experts use.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from tempofit_jax.envs import scene as S
from tempofit_jax.envs.config import EnvConfig

SAFE_Z = 0.22  # hand height for carrying things across the table
GRASP_Z = S.HAND_LOW[2]  # hand height that grasps a table-level cube (fingertips 5 mm up)
CUBE_GRASP_DEPTH = GRASP_Z - S.CUBE_HALF  # a grasped cube's centre below the hand origin
LIFTED = 0.01  # an object this far above its resting height is off the table
OPEN, CLOSED = -1.0, 1.0


@dataclasses.dataclass(frozen=True)
class SimView:
    """Index maps from the compiled model into ``qpos``.

    objects: bodies with x/y/z slide joints (``Scene.slide_body``); their qpos triple is the
    absolute position. hinges: single-dof joints (drawers), read as scalars.
    """

    hand_adr: int
    finger_adr: tuple[int, int]
    object_adr: tuple[int, ...]
    hinge_adr: tuple[int, ...]

    @staticmethod
    def from_model(m: mujoco.MjModel, objects: Sequence[str], hinges: Sequence[str]) -> "SimView":
        def adr(joint):
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)
            if jid < 0:
                raise ValueError(f"scene has no joint named {joint!r}")
            return int(m.jnt_qposadr[jid])

        return SimView(
            hand_adr=adr("hand_x"),
            finger_adr=(adr("finger_l"), adr("finger_r")),
            object_adr=tuple(adr(f"{o}_x") for o in objects),
            hinge_adr=tuple(adr(h) for h in hinges),
        )

    def read(self, qpos) -> dict:
        """qpos [nq] -> {"hand": [3], "fingers": [2], "objects": [n_obj, 3], "hinges": [n_h]}."""
        obj = jnp.stack([qpos[a:a + 3] for a in self.object_adr]) if self.object_adr else (
            jnp.zeros((0, 3), qpos.dtype))
        hin = jnp.stack([qpos[a] for a in self.hinge_adr]) if self.hinge_adr else (
            jnp.zeros((0,), qpos.dtype))
        return {
            "hand": qpos[self.hand_adr:self.hand_adr + 3],
            "fingers": jnp.stack([qpos[a] for a in self.finger_adr]),
            "objects": obj,
            "hinges": hin,
        }

    def proprio(self, qpos) -> jax.Array:
        """float32 [4]: hand xyz and mean finger offset from the hand axis (m)."""
        f = (qpos[self.finger_adr[0]] + qpos[self.finger_adr[1]]) / 2
        return jnp.concatenate([qpos[self.hand_adr:self.hand_adr + 3], f[None]]).astype(jnp.float32)

    def set_hand(self, qpos, pos, finger):
        qpos = qpos.at[self.hand_adr:self.hand_adr + 3].set(pos)
        return qpos.at[jnp.asarray(self.finger_adr)].set(finger)

    def set_objects(self, qpos, positions):
        """positions [n_obj, 3] -> qpos with every object placed."""
        for i, a in enumerate(self.object_adr):
            qpos = qpos.at[a:a + 3].set(positions[i])
        return qpos

    def set_hinges(self, qpos, values):
        for i, a in enumerate(self.hinge_adr):
            qpos = qpos.at[a].set(values[i])
        return qpos


class Task:
    """Interface of one task (subclasses fill it in; all methods are pure).

    ``sample`` returns ``(qpos [nq], info)`` where ``info`` holds at least ``instruction``
    (int32 []) plus the task's privileged fields; ``update(info, cfg)`` is called after every
    control step with fresh ``hand / fingers / objects / hinges`` in ``info`` and must set
    ``success`` and ``failure``; ``waypoints(info)`` gives the expert's plan
    ``(pos [W,3], grip [W], hold [W] int32)``.
    """

    name: str = ""
    default_max_steps: int = 200

    def build_scene(self, cfg: EnvConfig) -> S.Scene:
        raise NotImplementedError

    def object_names(self, cfg: EnvConfig) -> tuple[str, ...]:
        return ()

    def hinge_names(self, cfg: EnvConfig) -> tuple[str, ...]:
        return ()

    def instructions(self, cfg: EnvConfig) -> tuple[str, ...]:
        raise NotImplementedError

    def sample(self, rng, view: SimView, cfg: EnvConfig, qpos0):
        raise NotImplementedError

    def update(self, info: dict, cfg: EnvConfig) -> dict:
        raise NotImplementedError

    def waypoints(self, info: dict):
        raise NotImplementedError

    def resync(self, info: dict, idx, count):
        """The expert's plan position ``(waypoint index, hold count)`` made consistent with the
        state in ``info``, for states the expert did not drive to itself (a learner's, see
        ``envs.rollout.Takeover``). The expert advances its index only when it reaches a
        waypoint, so after a learner skipped one (grasped without the full hold, lifted
        early, dropped a cube) it would keep steering back to it. A task that overrides this
        maps every state to the waypoint its plan would continue from; the default keeps the
        index (no phase inference). Must leave the expert's own episodes unchanged."""
        return idx, count

    # ordered subgoals (graded progress, CALVIN-style "how far did it get"); the last is success
    n_subgoals: int = 1

    # The memory decision (``envs.rollout.Guide``, ``eval --handover``): the expert's plan
    # position (waypoint index) from which the rest of the task depends on something no frame
    # shows any more; by then the expert has met ``decision_subgoal`` of the ordered subgoals and
    # not the next one. None: the task has no such point.
    decision_waypoint: int | None = None
    decision_subgoal: int = 0

    def decision(self, info: dict) -> tuple[jax.Array, jax.Array]:
        """(right, wrong) bool []: whether the state shows the episode committed to the right /
        a wrong way on at the memory decision (e.g. the cube carried over its start pad / over
        another pad). The env latches the first of them seen once ``decision_subgoal``
        subgoals are met (``info["decision"]``: 1 right, -1 wrong, 0 not yet), so an episode
        that fails at the manipulation after choosing still tells what its memory chose."""
        return info["success"], info["failure"]

    def decision_options(self, info: dict):
        """Where the hand can head from the memory decision, for ``eval.choice_probe``: ``(xy
        float [M, 2], valid bool [M], right int32 [])``, the table positions of the M things the
        next move can go for (padded rows invalid) and which one is right. ``None``: the first
        move after the decision is the same whichever way the task then goes (the choice shows
        only later), so a planned move cannot tell it."""
        return None

    def subgoals(self, info: dict) -> jax.Array:
        """bool [n_subgoals]: which of the task's ordered subgoal conditions hold at this step.
        The env counts how many were met in order (``info["subgoals"]``); the last condition
        must be the task's success."""
        return info["success"][None]


def new_scene(name: str, cfg: EnvConfig) -> S.Scene:
    scene = S.Scene(name, cfg.physics_dt, cfg.solver_iterations, cfg.ls_iterations)
    spots = ((-0.27, 0.27), (0.27, 0.27), (-0.27, -0.2), (0.27, -0.2))
    colors = ((0.9, 0.6, 0.1, 1), (0.5, 0.2, 0.6, 1), (0.1, 0.6, 0.6, 1), (0.6, 0.6, 0.1, 1))
    for i in range(cfg.n_distractors):
        scene.static_box(f"distractor{i}", (*spots[i], 0.015), (0.015, 0.015, 0.015), colors[i])
    return scene


# --- privileged-state helpers ------------------------------------------------------------

def fingertip_z(info) -> jax.Array:
    return info["hand"][2] - S.FINGERTIP_BELOW_HAND


def press_update(info, key: str, centers) -> tuple[dict, jax.Array]:
    """Edge-triggered presses of buttons at ``centers`` [n, 2].

    A button is held while the fingertips are below ``BUTTON_PRESS_FINGERTIP_Z`` with the hand
    axis within ``BUTTON_RADIUS`` of its centre; a press is the step it becomes held.
    Updates ``info[key + "_held"]`` (bool [n]) and ``info[key + "_count"]`` (int32 [n]);
    returns (info, events bool [n]).
    """
    d = jnp.linalg.norm(info["hand"][None, :2] - centers, axis=-1)
    held = (d < S.BUTTON_RADIUS) & (fingertip_z(info) < S.BUTTON_PRESS_FINGERTIP_Z)
    prev = info.get(key + "_held", jnp.zeros_like(held))
    events = held & ~prev
    info = dict(info)
    info[key + "_held"] = held
    info[key + "_count"] = info.get(key + "_count", jnp.zeros(held.shape, jnp.int32)) + events
    return info, events


def resting_at(pos, xy, tol, z_rest=S.CUBE_HALF, z_tol=0.006) -> jax.Array:
    """pos [3] sits on the table within ``tol`` of ``xy`` [2]."""
    return (jnp.linalg.norm(pos[:2] - xy) < tol) & (pos[2] < z_rest + z_tol)


def holding(info, pos, depth, xy_tol: float = 0.025, z_tol: float = 0.025) -> jax.Array:
    """The object at ``pos`` [3] is between closed fingers: the last gripper command closed, the
    object under the hand axis within ``xy_tol`` and its centre ``depth`` below the hand origin
    within ``z_tol`` (the depth at which the expert grasps it)."""
    under = jnp.linalg.norm(pos[:2] - info["hand"][:2]) < xy_tol
    return under & (jnp.abs(info["hand"][2] - pos[2] - depth) < z_tol) & (info["grip"] > 0)


def near_xy(info, xy, tol: float = 0.03) -> jax.Array:
    """The hand axis is within ``tol`` of ``xy`` [2]."""
    return jnp.linalg.norm(info["hand"][:2] - jnp.asarray(xy)) < tol


def keep_or(idx, count, ok, to):
    """``Task.resync``'s answer: the plan position if it agrees with the state (``ok``), else
    waypoint ``to`` with a fresh hold count."""
    return jnp.where(ok, idx, to).astype(jnp.asarray(idx).dtype), jnp.where(ok, count, 0).astype(
        jnp.asarray(count).dtype)


def released(info) -> jax.Array:
    """Gripper commanded open and fingers apart."""
    return (info["grip"] < 0) & (jnp.min(info["fingers"]) > 0.03)


def choose(rng, n: int, k: int):
    """k distinct indices of range(n), random order (int32 [k])."""
    return jax.random.permutation(rng, n)[:k].astype(jnp.int32)


def jitter(rng, shape, cfg: EnvConfig):
    return jax.random.uniform(rng, shape, minval=-cfg.position_jitter, maxval=cfg.position_jitter)


# --- waypoint builder ---------------------------------------------------------------------

class Plan:
    """Accumulates expert waypoints ``(pos [3], grip, hold)``; ``stack()`` -> arrays."""

    def __init__(self):
        self.pos, self.grip, self.hold = [], [], []

    def go(self, xyz, grip, hold=0):
        self.pos.append(jnp.asarray(xyz, jnp.float32).reshape(3))
        self.grip.append(jnp.float32(grip))
        self.hold.append(jnp.int32(hold))
        return self

    def home(self, hold=3):
        return self.go(jnp.asarray(S.HAND_HOME), OPEN, hold)

    def pick(self, xy, z=GRASP_Z, safe=SAFE_Z):
        xy = jnp.asarray(xy, jnp.float32)
        self.go(jnp.append(xy, safe), OPEN)
        self.go(jnp.append(xy, z), OPEN, 2)
        self.go(jnp.append(xy, z), CLOSED, 5)
        return self.go(jnp.append(xy, safe), CLOSED, 1)

    def place(self, xy, z=GRASP_Z + 0.004, safe=SAFE_Z):
        xy = jnp.asarray(xy, jnp.float32)
        self.go(jnp.append(xy, safe), CLOSED, 1)
        self.go(jnp.append(xy, z), CLOSED, 2)
        self.go(jnp.append(xy, z), OPEN, 4)
        return self.go(jnp.append(xy, safe), OPEN)

    def drop(self, xy, safe=SAFE_Z):
        """Open above ``xy`` at carrying height and let the object fall."""
        xy = jnp.asarray(xy, jnp.float32)
        self.go(jnp.append(xy, safe), CLOSED, 2)
        return self.go(jnp.append(xy, safe), OPEN, 6)

    def press(self, xy, top=0.13):
        xy = jnp.asarray(xy, jnp.float32)
        self.go(jnp.append(xy, top), CLOSED)
        self.go(jnp.append(xy, S.HAND_LOW[2]), CLOSED, 2)
        return self.go(jnp.append(xy, top), CLOSED)

    def stack(self):
        return jnp.stack(self.pos), jnp.stack(self.grip), jnp.stack(self.hold)


def table_slots(xs: Sequence[float], ys: Sequence[float]) -> np.ndarray:
    return np.array([(x, y) for y in ys for x in xs], np.float32)
