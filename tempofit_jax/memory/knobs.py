"""``MemoryKnobs``: per-episode TempoFit settings, so one compiled policy runs many variants.

A sweep over TempoFit settings (the paper's Table IV, a β sweep, a layer search) would compile
one policy -- and one rollout per task -- for every setting. Most settings change no shape: the
memory layers that inject, β, the number of past frames retrieved and norm preservation can be
*data*. ``MemoryKnobs`` holds them per episode (batch row); the compiled policy is a
**superset** ``TempoFitConfig`` (every layer any variant uses, the largest capacity), and each
row behaves exactly like its own variant:

  =================  =======================  ==============================================
  field              shape / dtype            row ``b`` behaves like ...
  =================  =======================  ==============================================
  ``layer_on``       bool [B, M]              ``layers`` = the superset layers ``i`` with
                                              ``layer_on[b, i]`` (others pass K/V through)
  ``beta``           float32 [B]              ``beta`` (0 = no FGTB: the bias is exactly 0)
  ``capacity``       int32 [B]                ``capacity``: only the row's newest ``capacity``
                                              stored frames are retrieved (what a FIFO of
                                              that size fed the same writes holds)
  ``write_every``    int32 [B]                ``write_every`` = k: the row stores frame t only
                                              when ``t % k == 0``, in slot ``(t // k) % C``
                                              of the superset's C >= ``capacity`` slots
  ``write_act``      bool [B]                 ``write_on`` = "act" (True): a frame whose chunk
                                              the rollout drops (``acting`` False) is not
                                              stored; "call" (False): every frame is
  ``preserve_norm``  bool [B]                 ``injection`` = residual_norm (True) / residual
  ``write_novelty``  float32 [B]              ``write_novelty`` = d: the row stores a frame only
                                              when ``memory.state.novelty`` >= d (0: always),
                                              at the row's lowest ``layer_on`` layer; computed
                                              only when the superset's own ``write_novelty``
                                              is > 0 (its rows' largest)
  ``gain``           float32 [B]              ``gain`` = γ of the residual loading (0: the
                                              placebo row, memoryless bit for bit)
  ``load_k``         bool [B]                 ``load`` includes the keys ("kv" or "k");
  ``load_v``         bool [B]                 ... the values ("kv" or "v"); the side a row
                                              leaves out loads with γ = 0 (its current K or V)
  =================  =======================  ==============================================

A row with no layer on is the memoryless policy (the prefix pass is bit-identical to it: the
hook returns K/V unchanged). What must stay static -- and so is shared by every row of one
compiled policy -- is the retrieval (KK / QK), the injection family (residual / concat),
``store``, ``alpha_s``, ``epsilon`` and ``retrieval_impl``; :func:`superset_config` groups
accordingly. (``write_every`` became a knob in session 17: a memory span is C·k, and a search or
a sweep over spans then costs one compile instead of one per stride.)

Why a stride (or a write mask) can be a knob: the superset ring of C_sup >= C slots holds the
newest C_sup frames the row stored, and retrieving only the newest C of them
(``state.newer_frames``) is what the row's own C-slot FIFO would hold. (Until session 24 the
window was ``t - τ <= C·k``, the same frames for a stride alone: C·k consecutive frames hold C
multiples of k; a write mask breaks that count, the rank does not.)
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.config import TempoFitConfig
from tempofit_jax.memory.checks import check_array

Array = jax.Array


@flax.struct.dataclass
class MemoryKnobs:
    """Per-episode TempoFit settings; see the module docstring."""

    layer_on: Array  # [B, M] bool
    beta: Array  # [B] float32
    capacity: Array  # [B] int32
    preserve_norm: Array  # [B] bool
    write_every: Array  # [B] int32, >= 1
    write_act: Array  # [B] bool
    write_novelty: Array  # [B] float32, 0 = every frame the stride and write_act allow
    gain: Array  # [B] float32, γ of the residual loading (1 = the paper)
    load_k: Array  # [B] bool, the residual loading writes into the keys
    load_v: Array  # [B] bool, ... into the values

    @property
    def batch_size(self) -> int:
        return self.beta.shape[0]

    def check(self, batch_size: int, n_layers: int) -> None:
        """Shapes and dtypes (trace-time; values are checked where the knobs are made)."""
        check_array("MemoryKnobs.layer_on", self.layer_on, (batch_size, n_layers), jnp.bool_)
        check_array("MemoryKnobs.beta", self.beta, (batch_size,), jnp.float32)
        check_array("MemoryKnobs.capacity", self.capacity, (batch_size,), jnp.int32)
        check_array("MemoryKnobs.preserve_norm", self.preserve_norm, (batch_size,), jnp.bool_)
        check_array("MemoryKnobs.write_every", self.write_every, (batch_size,), jnp.int32)
        check_array("MemoryKnobs.write_act", self.write_act, (batch_size,), jnp.bool_)
        check_array("MemoryKnobs.write_novelty", self.write_novelty, (batch_size,), jnp.float32)
        check_array("MemoryKnobs.gain", self.gain, (batch_size,), jnp.float32)
        check_array("MemoryKnobs.load_k", self.load_k, (batch_size,), jnp.bool_)
        check_array("MemoryKnobs.load_v", self.load_v, (batch_size,), jnp.bool_)


def _static_key(cfg: TempoFitConfig) -> tuple:
    """What one compiled superset shares: everything the knobs cannot vary."""
    family = "concat" if cfg.injection == "concat" else "residual"
    return (cfg.retrieval, family, cfg.store, cfg.alpha_s, cfg.epsilon, cfg.retrieval_impl)


def can_share(a: TempoFitConfig, b: TempoFitConfig) -> bool:
    """Whether two enabled configs can be rows of one compiled superset."""
    return _static_key(a) == _static_key(b)


def superset_config(configs, depth: int) -> TempoFitConfig:
    """The compiled config whose rows can act as each of ``configs`` (enabled ones; memoryless
    entries are skipped: any superset runs them). Raises if two cannot share one compile.

    Its own ``write_every`` is 1 and ``write_on`` "call"; with knobs every row writes at its own
    stride and on its own ``write_on``. Its ``write_novelty`` is the rows' largest: > 0 makes the
    compiled policy compute the novelty, and each row gates on its own threshold."""
    on = [c for c in configs if c.enabled]
    if not on:
        raise ValueError("superset_config: no enabled TempoFitConfig among the configs")
    for c in on[1:]:
        if not can_share(on[0], c):
            raise ValueError(
                f"superset_config: {c} cannot share a compiled policy with {on[0]} (retrieval, "
                f"injection family, store, alpha_s, epsilon and retrieval_impl must match)"
            )
    layers = sorted({l for c in on for l in c.resolved_layers(depth)})
    injection = "concat" if on[0].injection == "concat" else "residual_norm"
    return dataclasses.replace(on[0], layers=tuple(layers), capacity=max(c.capacity for c in on),
                               fgtb=True, injection=injection, beta=0.0, write_every=1,
                               write_on="call", write_novelty=max(c.write_novelty for c in on), gain=1.0,
                               load="kv")


def knobs_for(superset: TempoFitConfig, rows, depth: int) -> MemoryKnobs:
    """The knobs that make row ``b`` of a policy compiled with ``superset`` act as ``rows[b]``
    (a ``TempoFitConfig``; a disabled one = memoryless). Raises for a row the superset cannot
    represent (a layer it lacks, a larger capacity, another retrieval / injection family)."""
    sup_layers = superset.resolved_layers(depth)
    m, n = len(sup_layers), len(rows)
    layer_on = np.zeros((n, m), bool)
    beta = np.zeros((n,), np.float32)
    capacity = np.full((n,), superset.capacity, np.int32)
    preserve = np.ones((n,), bool)
    every = np.ones((n,), np.int32)
    act = np.zeros((n,), bool)
    novel = np.zeros((n,), np.float32)
    gain = np.ones((n,), np.float32)
    load_k = np.ones((n,), bool)
    load_v = np.ones((n,), bool)
    for b, c in enumerate(rows):
        if not c.enabled:
            continue
        if not can_share(superset, c):
            raise ValueError(f"knobs_for: row {b} ({c}) cannot run on the superset {superset}")
        layers = c.resolved_layers(depth)
        missing = [l for l in layers if l not in sup_layers]
        if missing or c.capacity > superset.capacity:
            raise ValueError(f"knobs_for: row {b} needs layers {missing} / capacity {c.capacity} beyond the "
                             f"superset's layers {sup_layers} / capacity {superset.capacity}")
        layer_on[b] = [l in layers for l in sup_layers]
        beta[b] = c.effective_beta
        capacity[b] = c.capacity
        preserve[b] = c.injection == "residual_norm"
        every[b] = c.write_every
        act[b] = c.write_on == "act"
        if c.write_novelty > 0 and not superset.write_novelty > 0:
            raise ValueError(f"knobs_for: row {b} gates its writes on novelty (write_novelty "
                             f"{c.write_novelty}) but the superset {superset} does not compute it "
                             "(its write_novelty is 0)")
        novel[b] = c.write_novelty
        gain[b] = c.gain
        load_k[b], load_v[b] = c.load_sides
    return MemoryKnobs(layer_on=jnp.asarray(layer_on), beta=jnp.asarray(beta),
                       capacity=jnp.asarray(capacity), preserve_norm=jnp.asarray(preserve),
                       write_every=jnp.asarray(every), write_act=jnp.asarray(act),
                       write_novelty=jnp.asarray(novel), gain=jnp.asarray(gain),
                       load_k=jnp.asarray(load_k), load_v=jnp.asarray(load_v))
