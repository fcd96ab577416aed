"""The loss log (one JSON line per logged step) and its plot."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from tempofit_jax.convert.atomic import atomic_path


def append_log(path: str | os.PathLike, step: int, metrics: dict) -> None:
    """Append ``{"step": step, **metrics}`` (floats) as one line to ``path``."""
    row = {"step": int(step), **{k: float(v) for k, v in metrics.items()}}
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


def read_log(path: str | os.PathLike, *, after_step: int | None = None) -> list[dict]:
    """Rows of the log; with ``after_step``, rows whose step > after_step are dropped (resume)."""
    p = Path(path)
    if not p.exists():
        return []
    rows = [json.loads(l) for l in p.read_text().splitlines() if l.strip()]
    if after_step is not None:
        rows = [r for r in rows if r["step"] <= after_step]
    return rows


def truncate_log(path: str | os.PathLike, last_step: int) -> None:
    """Keep only rows with step <= last_step (a resumed run re-logs what it redoes)."""
    rows = read_log(path, after_step=last_step)
    with atomic_path(path, force=True) as tmp:
        tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))


def smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average of ``y`` [N] over ``window`` points (shorter at the start)."""
    y = np.asarray(y, np.float64)
    if window <= 1 or y.size == 0:
        return y
    c = np.cumsum(np.concatenate([[0.0], y]))
    idx = np.arange(1, y.size + 1)
    lo = np.maximum(0, idx - window)
    return (c[idx] - c[lo]) / (idx - lo)


def plot_curves(rows: list[dict], path: str | os.PathLike, *, title: str = "training loss") -> None:
    """Loss (raw + smoothed, log scale) and learning rate against step, written as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        raise ValueError("plot_curves: no logged rows to plot")
    step = np.array([r["step"] for r in rows])
    loss = np.array([r["loss"] for r in rows])
    fig, ax = plt.subplots(1, 2 if "lr" in rows[0] else 1, figsize=(10, 3.6), squeeze=False)
    a = ax[0, 0]
    a.plot(step, loss, alpha=0.3, lw=0.8, label="loss")
    a.plot(step, smooth(loss, max(1, len(loss) // 50)), lw=1.5, label="smoothed")
    a.set_yscale("log")
    a.set_xlabel("step")
    a.set_ylabel("flow-matching loss")
    a.set_title(title)
    a.legend()
    if "lr" in rows[0]:
        ax[0, 1].plot(step, [r["lr"] for r in rows])
        ax[0, 1].set_xlabel("step")
        ax[0, 1].set_ylabel("learning rate")
    fig.tight_layout()
    with atomic_path(path, force=True) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
