"""Expert rollouts exported as a GIF and a contact-sheet PNG per task (for the README).

Uses the renderer engineer's ``envs.video`` writers (atomic, imageio). One episode per task:
both cameras side by side, every ``stride``-th control step, cut at the episode's end.
"""

from __future__ import annotations

import os

import jax
import numpy as np

from tempofit_jax.envs import CAMERAS, EnvConfig, make_env
from tempofit_jax.envs import video
from tempofit_jax.envs.expert import expert_state, make_expert
from tempofit_jax.envs.rollout import make_rollout


def episode_clip(result, episode: int = 0, stride: int = 2) -> np.ndarray:
    """uint8 [T', H, n_cams*W, 3]: cameras tiled, frames up to the episode's length (+1)."""
    r = jax.device_get(result)
    n = min(int(r.length[episode]) + 1, r.frames[CAMERAS[0]].shape[0])
    cams = np.stack([np.asarray(r.frames[c])[:n, episode] for c in CAMERAS], axis=1)
    return video.tile_cameras(cams[::stride], pad=2)


def export_task_media(task: str, out_dir: str, *, image_size: int = 96, seed: int = 0,
                      stride: int = 2, fps: float = 10.0) -> dict:
    """Roll out the expert once on ``task``; write ``<task>.gif`` and ``<task>_sheet.png``."""
    env = make_env(EnvConfig(task=task, image_size=image_size))
    pf, rf = make_expert(env, 5)
    run = make_rollout(env, pf, 1, reset_fn=rf, privileged=True, record=True)
    res = run(expert_state(1), jax.random.key(seed))
    clip = episode_clip(res, 0, stride)
    os.makedirs(out_dir, exist_ok=True)
    gif = os.path.join(out_dir, f"{task}.gif")
    video.save_gif(clip, gif, fps=fps)
    sheet_frames = clip[np.linspace(0, len(clip) - 1, 12).round().astype(int)]
    video.contact_sheet(sheet_frames, 4, os.path.join(out_dir, f"{task}_sheet.png"))
    return {"task": task, "gif": gif, "success": bool(np.asarray(res.success)[0]),
            "frames": int(len(clip)), "bytes": os.path.getsize(gif)}
