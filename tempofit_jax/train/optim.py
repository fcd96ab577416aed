"""The optimizer: AdamW with linear warm-up then cosine decay, after global-norm clipping."""

from __future__ import annotations

import dataclasses

import optax


@dataclasses.dataclass(frozen=True)
class OptimConfig:
    """AdamW with warm-up + cosine decay, after global-norm clipping.

    Attributes:
      peak_lr: learning rate reached at the end of warm-up.
      warmup_steps: linear ramp 0 -> peak_lr over these steps.
      decay_steps: total schedule length (warm-up included); cosine from peak_lr to end_lr.
        ``None`` = the run's total steps (passed to :func:`lr_schedule` / :func:`make_optimizer`).
      end_lr: final learning rate.
      weight_decay: AdamW decoupled weight decay.
      b1, b2, eps: Adam moments.
      clip_norm: gradients are rescaled to at most this global L2 norm.
    """

    peak_lr: float = 3e-4
    warmup_steps: int = 200
    decay_steps: int | None = None
    end_lr: float = 3e-5
    weight_decay: float = 1e-4
    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    clip_norm: float = 1.0

    def __post_init__(self):
        if self.warmup_steps < 0:
            raise ValueError(f"OptimConfig.warmup_steps must be >= 0, got {self.warmup_steps}")
        if self.decay_steps is not None:
            self.total(self.decay_steps)
        if self.peak_lr <= 0 or self.end_lr < 0 or self.clip_norm <= 0:
            raise ValueError(
                f"OptimConfig: peak_lr > 0, end_lr >= 0, clip_norm > 0 required, got "
                f"{self.peak_lr}, {self.end_lr}, {self.clip_norm}"
            )


    def total(self, total_steps: int | None) -> int:
        """The schedule length: ``decay_steps`` or else ``total_steps``; must exceed warm-up."""
        n = self.decay_steps if self.decay_steps is not None else total_steps
        if n is None or n <= self.warmup_steps:
            raise ValueError(
                f"OptimConfig: schedule length (decay_steps={self.decay_steps}, run steps={total_steps}) "
                f"must be > warmup_steps={self.warmup_steps}"
            )
        return int(n)


def lr_schedule(cfg: OptimConfig, total_steps: int | None = None) -> optax.Schedule:
    """step -> learning rate: 0 at step 0, peak at ``warmup_steps``, ``end_lr`` at the end."""
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0, peak_value=cfg.peak_lr, warmup_steps=cfg.warmup_steps,
        decay_steps=cfg.total(total_steps), end_value=cfg.end_lr,
    )


def make_optimizer(cfg: OptimConfig, total_steps: int | None = None) -> optax.GradientTransformation:
    """clip_by_global_norm -> AdamW(schedule). Weight decay applies to matrices (ndim >= 2) only."""
    return optax.chain(
        optax.clip_by_global_norm(cfg.clip_norm),
        optax.adamw(
            lr_schedule(cfg, total_steps), b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay,
            mask=lambda params: _matrix_mask(params),
        ),
    )


def _matrix_mask(params):
    import jax

    return jax.tree.map(lambda p: p.ndim >= 2, params)
