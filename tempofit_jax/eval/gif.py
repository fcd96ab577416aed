"""Side-by-side GIF of the same seeded episode under two (or more) variants."""

from __future__ import annotations

import os

import numpy as np

from tempofit_jax.envs.video import save_gif, tile_cameras


def compare_frames(clips: dict[str, dict[str, np.ndarray]], *, pad: int = 2) -> np.ndarray:
    """label -> {cam: uint8 [T_i, H, W, 3]} -> uint8 [T_max, H', W', 3]: each label's cameras
    tiled with the label on top, labels stacked vertically; a shorter clip holds its last frame."""
    if not clips:
        raise ValueError("compare_frames: no clips")
    tiles = []
    for label, cams in clips.items():
        arr = np.stack([np.asarray(v) for v in cams.values()], axis=1)  # [T, n_cams, H, W, 3]
        tiles.append(tile_cameras(arr, label, pad=pad))
    t_max = max(t.shape[0] for t in tiles)
    width = max(t.shape[2] for t in tiles)
    rows = []
    for t in tiles:
        t = np.concatenate([t, np.repeat(t[-1:], t_max - t.shape[0], axis=0)], axis=0)
        if t.shape[2] < width:
            t = np.pad(t, ((0, 0), (0, 0), (0, width - t.shape[2]), (0, 0)))
        rows.append(t)
    return np.concatenate(rows, axis=1)


def write_comparison_gif(clips: dict[str, dict[str, np.ndarray]], path: str | os.PathLike,
                         *, fps: float = 10.0, scale: int = 2):
    """Write :func:`compare_frames` (upscaled ``scale`` x by pixel repetition) as a GIF."""
    frames = compare_frames(clips)
    if scale > 1:
        frames = frames.repeat(scale, axis=1).repeat(scale, axis=2)
    return save_gif(frames, path, fps=fps)


def first_disagreement(a_success, b_success, a_decision=(), b_decision=()) -> int | None:
    """Index of the first episode that variant a fails and variant b solves (None if none).

    With both runs' per-episode memory decisions (``TaskResult.decision``: 1 right, -1 wrong,
    0 none) the first such episode where b chose right at the decision and a wrong comes first:
    the episode that shows what the memory is for, rather than one b won after choosing wrong
    too. Without one, the first episode a fails and b solves. Refused: arrays of other lengths.
    """
    n = len(a_success)
    for name, x in (("b_success", b_success), ("a_decision", a_decision), ("b_decision", b_decision)):
        if len(x) not in ((n, 0) if "decision" in name else (n,)):
            raise ValueError(f"first_disagreement: {name} has {len(x)} episodes, a_success {n}")
    won = [i for i, (sa, sb) in enumerate(zip(a_success, b_success)) if not sa and sb]
    if a_decision and b_decision:
        for i in won:
            if b_decision[i] == 1 and a_decision[i] == -1:
                return i
    return won[0] if won else None
