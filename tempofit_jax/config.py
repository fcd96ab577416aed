"""Configs as data: frozen dataclasses and a registry of named configs.

Sections:
  * TempoFit (memory) config                      -- ``TempoFitConfig``
  * Model configs (SigLIP / Gemma / Pi0) and their registry -- below it
"""

from __future__ import annotations

import dataclasses
from typing import Literal

# ---------------------------------------------------------------------------------------------
# TempoFit
# ---------------------------------------------------------------------------------------------

Retrieval = Literal["kk", "qk"]
Injection = Literal["residual_norm", "residual", "concat"]
Store = Literal["raw", "fused"]


def default_memory_layers(depth: int) -> tuple[int, ...]:
    """The default "intermediate" layer subset for a decoder of ``depth`` layers.

    The paper does not list its layers; its ablation says memory in the *upper* half hurts most
    (π0.5, LIBERO-Long: layers 9-17 -> 59.8 %), all layers hurt (74.2 %), the whole lower half
    hurts mildly (89.4 %), and a few intermediate layers help (96.6 %). Upper layers shape the
    prefix cache that the action expert reads directly, so a perturbation there reaches the
    actions almost unfiltered; the first layers are still close to per-token perception. We
    therefore take the upper part of the lower half, ``[round(depth/4), depth//2)``: layers 4-8
    for π0.5's 18 layers, 3-5 for a 12-layer model.
    """
    if depth < 2:
        raise ValueError(f"default_memory_layers: depth must be >= 2, got {depth}")
    lo = max(0, round(depth / 4))
    hi = max(lo + 1, depth // 2)
    return tuple(range(lo, hi))


@dataclasses.dataclass(frozen=True)
class TempoFitConfig:
    """Every switch of the TempoFit method and its ablations (see ``shared/TEMPOFIT.md``).

    Attributes:
      enabled: False gives the memoryless policy (no memory state is kept at all).
      layers: decoder layer indices that carry memory. ``None`` = ``default_memory_layers(depth)``
        of the model the config is used with (resolve with :meth:`resolved_layers`).
      capacity: C, number of past frames (policy calls) held per episode (FIFO).
      beta: FGTB decay strength β. Default 0.25: with one KV head the ALiBi slope is 2^-8 and
        α_S = S (≈ 1000 prefix tokens at full size), so one frame of gap costs ≈ 0.25·1000/256
        ≈ 1 logit (weight ratio e^-1 per frame): recent frames dominate but a frame 4-8 steps
        back is still reachable when its content matches much better. β is swept in the eval.
      alpha_s: α_S, maps frame gaps to token scale. ``None`` = S, the prefix length.
      retrieval: ``"kk"`` current keys query history keys (the paper); ``"qk"`` current queries.
      fgtb: add the Frame-Gap Temporal Bias to the retrieval logits.
      injection: ``"residual_norm"`` (K+K_ctx rescaled to ‖K‖ per token, the paper),
        ``"residual"`` (no rescaling), ``"concat"`` (retrieved context appended as extra
        attended tokens in that layer's prefix attention).
      epsilon: ε of the norm-preserving rescale, ``max(‖K~‖, ε)``.
      store: ``"raw"`` stores the frame's own pre-RoPE projections (the paper), ``"fused"`` the
        injected K~/V~ (a recurrent variant: history then carries earlier history).
    """

    enabled: bool = True
    layers: tuple[int, ...] | None = None
    capacity: int = 8
    beta: float = 0.25
    alpha_s: float | None = None
    retrieval: Retrieval = "kk"
    fgtb: bool = True
    injection: Injection = "residual_norm"
    epsilon: float = 1e-6
    store: Store = "raw"

    def __post_init__(self):
        if self.capacity < 1:
            raise ValueError(f"TempoFitConfig.capacity must be >= 1, got {self.capacity}")
        if self.retrieval not in ("kk", "qk"):
            raise ValueError(f"TempoFitConfig.retrieval must be 'kk' or 'qk', got {self.retrieval!r}")
        if self.injection not in ("residual_norm", "residual", "concat"):
            raise ValueError(
                "TempoFitConfig.injection must be 'residual_norm', 'residual' or 'concat', "
                f"got {self.injection!r}"
            )
        if self.store not in ("raw", "fused"):
            raise ValueError(f"TempoFitConfig.store must be 'raw' or 'fused', got {self.store!r}")
        if self.beta < 0:
            raise ValueError(f"TempoFitConfig.beta must be >= 0, got {self.beta}")
        if self.epsilon <= 0:
            raise ValueError(f"TempoFitConfig.epsilon must be > 0, got {self.epsilon}")
        if self.layers is not None:
            if not isinstance(self.layers, tuple) or not all(isinstance(l, int) for l in self.layers):
                raise ValueError(f"TempoFitConfig.layers must be a tuple of ints, got {self.layers!r}")
            if len(set(self.layers)) != len(self.layers) or tuple(sorted(self.layers)) != self.layers:
                raise ValueError(
                    f"TempoFitConfig.layers must be sorted and unique, got {self.layers!r}"
                )

    def resolved_layers(self, depth: int) -> tuple[int, ...]:
        """The memory layers for a decoder of ``depth`` layers, validated against it."""
        layers = default_memory_layers(depth) if self.layers is None else self.layers
        bad = [l for l in layers if not 0 <= l < depth]
        if bad:
            raise ValueError(
                f"TempoFitConfig.layers {layers} has indices {bad} outside [0, {depth}) "
                f"for a decoder of depth {depth}"
            )
        if not layers:
            raise ValueError("TempoFitConfig.layers is empty; use enabled=False for no memory")
        return tuple(layers)

    def resolved_alpha_s(self, prefix_len: int) -> float:
        return float(prefix_len if self.alpha_s is None else self.alpha_s)


MEMORYLESS = TempoFitConfig(enabled=False)


# ---------------------------------------------------------------------------------------------
# Model configs (SigLIP / Gemma / Pi0) -- see below
# ---------------------------------------------------------------------------------------------
