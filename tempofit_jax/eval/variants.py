"""The paper's ablation rows (Table IV) as named ``TempoFitConfig`` s for a decoder of ``depth``."""

from __future__ import annotations

import dataclasses

from tempofit_jax.config import MEMORYLESS, TempoFitConfig, default_memory_layers

BETAS = (0.0, 0.05, 0.1, 0.25, 0.5, 1.0)
FRAME_STACKS = (2, 4)
WRITE_STRIDES = (2, 4)


@dataclasses.dataclass(frozen=True)
class FrameStacking:
    """The frame-stacking baseline as an evaluation variant: the frozen policy sees its last
    ``k`` frames (``make_policy(frame_stack=k)``, TempoFit off). ``enabled`` is False (it keeps
    no TempoFit memory), but it is not the memoryless policy: the harness gives it its own
    compiled rollout."""

    k: int
    enabled: bool = dataclasses.field(default=False, init=False)

    def __post_init__(self):
        if self.k < 2:
            raise ValueError(f"FrameStacking.k must be >= 2 (k = 1 is the memoryless policy), got {self.k}")


def is_memoryless(cfg) -> bool:
    """The plain memoryless policy (not frame stacking)."""
    return isinstance(cfg, TempoFitConfig) and not cfg.enabled
CAPACITIES = (4, 8, 16, 32)


def paper_variants(depth: int, base: TempoFitConfig | None = None, *, betas=BETAS,
                   capacities=CAPACITIES) -> dict[str, TempoFitConfig]:
    """name -> config, in the paper's row order. ``base`` is "TempoFit full" (default settings).

    Rows: memoryless; tempofit (full); no_fgtb (KV memory only); qk (Q-to-K retrieval);
    concat (injection by concatenation); residual_no_norm; layers_all / layers_lower
    (first half) / layers_upper (second half) / layers_default; C4..C32; beta_<β>.
    """
    base = TempoFitConfig() if base is None else base
    if not base.enabled:
        raise ValueError("paper_variants: base must be an enabled TempoFitConfig")
    half = depth // 2
    rep = dataclasses.replace
    out = {
        "memoryless": MEMORYLESS,
        "tempofit": base,
        "no_fgtb": rep(base, fgtb=False),
        "qk": rep(base, retrieval="qk"),
        "concat": rep(base, injection="concat"),
        "residual_no_norm": rep(base, injection="residual"),
        "layers_all": rep(base, layers=tuple(range(depth))),
        "layers_lower": rep(base, layers=tuple(range(half))),
        "layers_upper": rep(base, layers=tuple(range(half, depth))),
        "layers_default": rep(base, layers=default_memory_layers(depth)),
    }
    for c in capacities:
        out[f"C{c}"] = rep(base, capacity=c)
    for b in betas:
        out[f"beta_{b:g}"] = rep(base, beta=b)
    return out


def all_variants(depth: int, base: TempoFitConfig | None = None, *, frame_stacks=FRAME_STACKS,
                 write_strides=WRITE_STRIDES) -> dict:
    """:func:`paper_variants`, the frame-stacking baselines ``framestack_<k>`` and, beyond the
    paper, ``write_every_<k>``: TempoFit full storing every k-th frame (C slots span C·k calls)."""
    base = TempoFitConfig() if base is None else base
    strides = {f"write_every_{k}": dataclasses.replace(base, write_every=k) for k in write_strides}
    return {**paper_variants(depth, base), **{f"framestack_{k}": FrameStacking(k) for k in frame_stacks},
            **strides}


def select(variants: dict[str, TempoFitConfig], names) -> dict[str, TempoFitConfig]:
    """The named subset, in the given order; an unknown name is an error listing the known ones."""
    names = list(names)
    bad = [n for n in names if n not in variants]
    if bad:
        raise ValueError(f"unknown variant(s) {bad}; known: {list(variants)}")
    return {n: variants[n] for n in names}


def describe(cfg, depth: int) -> str:
    """One line for tables: 'memoryless', 'frame stacking', or the switches of the variant."""
    if isinstance(cfg, FrameStacking):
        return f"frame stacking, last {cfg.k} frames (no TempoFit)"
    if not cfg.enabled:
        return "memoryless"
    layers = cfg.resolved_layers(depth)
    lay = f"{layers[0]}-{layers[-1]}" if layers == tuple(range(layers[0], layers[-1] + 1)) else ",".join(map(str, layers))
    return (f"L={lay} C={cfg.capacity} β={cfg.beta:g} {cfg.retrieval} "
            f"{cfg.injection}{'' if cfg.fgtb else ' no-FGTB'}"
            f"{'' if cfg.write_every == 1 else f' write every {cfg.write_every}'}")
