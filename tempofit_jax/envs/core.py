"""The environment: ``reset(rng) -> EnvState``, ``step(state, action) -> EnvState`` (single
episode, pure, jit-able and vmappable; MuJoCo Playground style).

Action ``[4]`` float32 in [-1, 1]: ``(dx, dy, dz)`` scaled by ``EnvConfig.max_delta`` metres per
control step (added to the hand's position target), then ``grip`` (-1 open ... +1 closed).
Observation (see ``docs/INTERFACES.md``)::

    obs["images"]["base" | "wrist"]   uint8 [H, W, 3]
    obs["proprio"]                    float32 [4]   hand xyz (m), finger opening (m)
    obs["instruction"]                int32 []      index into ``env.instructions``
    obs["task_id"]                    int32 []      index into ``TASK_NAMES``
    obs["tokens"], obs["token_mask"]  int32 [T], bool [T]   only when a tokenizer is given

No time, phase or counter is observed; those live in ``EnvState.info`` (privileged).
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from tempofit_jax.envs import scene as S
from tempofit_jax.envs.config import TASK_NAMES, EnvConfig
from tempofit_jax.envs.tasks.base import SimView, Task

ACTION_DIM = 4
PROPRIO_DIM = 4
CAMERAS = ("base", "wrist")

Tokenizer = Callable[[str], tuple[np.ndarray, np.ndarray]]


@flax.struct.dataclass
class EnvState:
    """One episode's state (add a leading batch axis under vmap).

    data: ``mjx.Data``; obs: see module docstring; reward: float32 [] (1 on the success step);
    done: bool []; metrics: {"success": bool [], "length": int32 [], "subgoals": int32 [],
    "decision": int32 [] (the memory decision, ``Task.decision``: 1 right, -1 wrong, 0 none yet)};
    info: privileged task state ({"step", "target", "grip", "objects", ...}).
    """

    data: Any
    obs: dict
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


def box_downsample(images: jax.Array, k: int) -> jax.Array:
    """uint8 [..., k*H, k*W, C] -> uint8 [..., H, W, C]: each pixel the rounded mean of its
    k x k block (the supersampled renderer's resolve step)."""
    *lead, hk, wk, c = images.shape
    if hk % k or wk % k:
        raise ValueError(f"box_downsample: image {hk}x{wk} is not a multiple of k={k}")
    x = images.reshape(*lead, hk // k, k, wk // k, k, c).astype(jnp.float32)
    return jnp.round(x.mean(axis=(-4, -2))).astype(jnp.uint8)


def _tokenize_table(tokenizer: Tokenizer, texts: Sequence[str], length: int):
    toks, masks = [], []
    for text in texts:
        t, m = tokenizer(text)
        t, m = np.asarray(t), np.asarray(m)
        if t.shape != (length,) or m.shape != (length,):
            raise ValueError(
                f"tokenizer output for {text!r}: expected tokens and mask of shape ({length},) "
                f"(EnvConfig.token_len), got {t.shape} and {m.shape}"
            )
        if not np.issubdtype(t.dtype, np.integer):
            raise ValueError(f"tokenizer tokens must be integers, got dtype {t.dtype}")
        toks.append(t.astype(np.int32))
        masks.append(m.astype(bool))
    return jnp.asarray(np.stack(toks)), jnp.asarray(np.stack(masks))


class Env:
    """A task of the suite bound to its compiled MJX model and renderer.

    Args:
      task: the ``Task`` object (see ``tempofit_jax.envs.tasks``).
      config: ``EnvConfig``.
      tokenizer: optional ``text -> (tokens int32 [T], mask bool [T])`` with T = token_len;
        every instruction of the task is tokenized once here (a table lookup in JAX).
      renderer_factory: ``(mj_model, cameras, height, width, *, shadows, pixel_chunk) -> render``
        with ``render(mjx_data) -> uint8 [n_cams, H, W, 3]``; default ``envs.render.make_renderer``.
    """

    def __init__(self, task: Task, config: EnvConfig, *, tokenizer: Tokenizer | None = None,
                 renderer_factory=None):
        self.task = task
        self.config = config
        self.xml = task.build_scene(config).xml()
        self.mj_model = mujoco.MjModel.from_xml_string(self.xml)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.view = SimView.from_model(self.mj_model, task.object_names(config),
                                       task.hinge_names(config))
        self.instructions: tuple[str, ...] = tuple(task.instructions(config))
        self.task_id = TASK_NAMES.index(config.task)
        self.max_steps = int(config.max_steps or task.default_max_steps)
        self.token_table = self.mask_table = None  # [n_instructions, T] int32 / bool
        if tokenizer is not None:
            self.token_table, self.mask_table = _tokenize_table(
                tokenizer, self.instructions, config.token_len)
        if renderer_factory is None:
            from tempofit_jax.envs.render import make_renderer as renderer_factory
        k = config.supersample
        render = renderer_factory(
            self.mj_model, CAMERAS, config.image_size * k, config.image_size * k,
            shadows=config.shadows, pixel_chunk=config.pixel_chunk,
        )
        self._render = render if k == 1 else (lambda data: box_downsample(render(data), k))
        self._qpos0 = jnp.asarray(self.mj_model.qpos0, jnp.float32)

    # -- shapes -----------------------------------------------------------------------------
    @property
    def action_dim(self) -> int:
        return ACTION_DIM

    @property
    def proprio_dim(self) -> int:
        return PROPRIO_DIM

    # -- internals ---------------------------------------------------------------------------
    def _observe(self, data, info) -> dict:
        imgs = self._render(data)
        obs = {
            "images": {cam: imgs[i] for i, cam in enumerate(CAMERAS)},
            "proprio": self.view.proprio(data.qpos),
            "instruction": info["instruction"],
            "task_id": jnp.int32(self.task_id),
        }
        if self.token_table is not None:
            obs["tokens"] = self.token_table[info["instruction"]]
            obs["token_mask"] = self.mask_table[info["instruction"]]
        return obs

    # -- API -------------------------------------------------------------------------------
    def reset(self, rng: jax.Array) -> EnvState:
        """rng: a PRNG key -> EnvState of a fresh episode."""
        qpos, info = self.task.sample(rng, self.view, self.config, self._qpos0)
        qpos = self.view.set_hand(qpos, jnp.asarray(S.HAND_HOME, jnp.float32), S.FINGER_OPEN)
        ctrl = jnp.concatenate([jnp.asarray(S.HAND_HOME, jnp.float32),
                                jnp.full((2,), S.FINGER_OPEN, jnp.float32)])
        data = mjx.make_data(self.mjx_model)
        data = data.replace(qpos=qpos, ctrl=ctrl)
        data = mjx.camlight(self.mjx_model, mjx.kinematics(self.mjx_model, data))  # poses to render
        info = dict(info)
        info["step"] = jnp.int32(0)
        info["target"] = jnp.asarray(S.HAND_HOME, jnp.float32)
        info["grip"] = jnp.float32(-1.0)
        info["success"] = jnp.bool_(False)
        info["failure"] = jnp.bool_(False)
        info.update(self.view.read(data.qpos))
        info = self.task.update(info, self.config)
        info["subgoals"] = self._advance_subgoals(jnp.int32(0), info)
        info["decision"] = self._latch_decision(jnp.int32(0), info)
        metrics = {"success": jnp.bool_(False), "length": jnp.int32(0), "subgoals": info["subgoals"],
                   "decision": info["decision"]}
        return EnvState(data=data, obs=self._observe(data, info), reward=jnp.float32(0.0),
                        done=jnp.bool_(False), metrics=metrics, info=info)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """One control step. action: float [4] in [-1, 1] (clipped). A finished episode
        (``state.done``) is returned unchanged."""
        action = jnp.asarray(action)
        if action.shape != (ACTION_DIM,):
            raise ValueError(
                f"Env.step: action must have shape ({ACTION_DIM},) (dx, dy, dz, grip) for one "
                f"episode (vmap for batches), got shape {action.shape}"
            )
        if not jnp.issubdtype(action.dtype, jnp.floating):
            raise ValueError(f"Env.step: action must be floating point, got dtype {action.dtype}")
        a = jnp.clip(action.astype(jnp.float32), -1.0, 1.0)
        info = dict(state.info)
        target = jnp.clip(info["target"] + a[:3] * self.config.max_delta,
                          jnp.asarray(S.HAND_LOW, jnp.float32), jnp.asarray(S.HAND_HIGH, jnp.float32))
        finger = S.FINGER_OPEN + (S.FINGER_CLOSED - S.FINGER_OPEN) * (a[3] + 1.0) / 2.0
        ctrl = jnp.concatenate([target, jnp.stack([finger, finger])])
        data = state.data.replace(ctrl=ctrl)

        def substep(d, _):
            return mjx.step(self.mjx_model, d), None

        data, _ = jax.lax.scan(substep, data, None, length=self.config.substeps)
        info["step"] = info["step"] + 1
        info["target"] = target
        info["grip"] = a[3]
        info.update(self.view.read(data.qpos))
        info = self.task.update(info, self.config)
        info["subgoals"] = self._advance_subgoals(state.info["subgoals"], info)
        info["decision"] = self._latch_decision(state.info["decision"], info)
        success = info["success"]
        done = success | info["failure"] | (info["step"] >= self.max_steps)
        metrics = {"success": success, "length": info["step"], "subgoals": info["subgoals"],
                   "decision": info["decision"]}
        new = EnvState(data=data, obs=self._observe(data, info),
                       reward=success.astype(jnp.float32), done=done, metrics=metrics, info=info)
        return jax.tree.map(lambda old, nw: jnp.where(state.done, old, nw), state, new)

    @property
    def n_subgoals(self) -> int:
        return int(self.task.n_subgoals)

    def _latch_decision(self, decided, info) -> jax.Array:
        """int32 []: the memory decision (``Task.decision``) the episode committed to first,
        once it met ``Task.decision_subgoal`` subgoals: 1 right, -1 wrong, 0 not yet (always 0
        for a task without a decision)."""
        if self.task.decision_waypoint is None:
            return jnp.zeros((), jnp.int32)
        right, wrong = self.task.decision(info)
        now = jnp.where(right, 1, jnp.where(wrong, -1, 0))
        open_ = (decided == 0) & (info["subgoals"] >= self.task.decision_subgoal)
        return jnp.where(open_, now, decided).astype(jnp.int32)

    def _advance_subgoals(self, done, info) -> jax.Array:
        """int32 []: how many of the task's ordered subgoals have been met, in order, so far
        (a subgoal counts at the first step its condition holds after the previous one's)."""
        cond = self.task.subgoals(info)
        if cond.shape != (self.n_subgoals,):
            raise ValueError(f"{self.task.name}.subgoals: expected bool [{self.n_subgoals}], got {cond.shape}")
        for k in range(self.n_subgoals):
            done = jnp.where((done == k) & cond[k], k + 1, done)
        return done.astype(jnp.int32)

    def render(self, data) -> jax.Array:
        """mjx data with current poses -> uint8 [n_cams, H, W, 3] (cameras ``CAMERAS``)."""
        return self._render(data)

    def render_qpos(self, data, qpos) -> jax.Array:
        """Render ``data`` with its ``qpos`` replaced (kinematics only; for probing scenes)."""
        d = data.replace(qpos=qpos)
        return self._render(mjx.camlight(self.mjx_model, mjx.kinematics(self.mjx_model, d)))

    def instruction_text(self, ids) -> list[str]:
        """Host-side: instruction ids (any shape) -> list of texts (flattened)."""
        return [self.instructions[int(i)] for i in np.asarray(ids).reshape(-1)]
