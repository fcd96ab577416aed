"""``KVMemory``: the TempoFit layer-wise FIFO of past frames' pre-RoPE keys and values.

Shapes (fixed for the life of the memory, so nothing recompiles as it fills):

  ==============  ====================  =====================================================
  field           shape                 meaning
  ==============  ====================  =====================================================
  k, v            [M, B, C, S, K, H]    stored pre-RoPE K / V of the prefix tokens, one row
                                        per memory layer M (in ``TempoFitConfig.layers``
                                        order), episode B, slot C, prefix token S, KV head K,
                                        head dim H
  tau             [B, C] int32          frame index τ held by each slot
  slot_valid      [B, C] bool           slot holds a frame of the current episode
  token_valid     [B, C, S] bool        the prefix mask of that frame (padded prompt tokens
                                        and masked cameras are False and never retrieved)
  t               [B] int32             the episode's step counter: frames 0..t-1 were written
  ==============  ====================  =====================================================

Layout: layers lead so that one memory layer's history ``k[m]`` is a contiguous
``[B, C, S, K, H]`` block (what retrieval reads), and a write of one frame is one scatter of
``[M, B, S, K, H]`` at slot ``t % C`` per episode -- an update XLA performs in place when the
memory buffer is donated. ``C`` before ``S`` lets retrieval flatten ``(C, S)`` into the C·S
history tokens without a transpose.

The ring buffer: frame t goes to slot ``t % C``; once t >= C this overwrites the oldest frame
(FIFO eviction). The newest C frames are therefore always held, and their order is recoverable
from ``tau`` (nothing in retrieval depends on slot order).

With a write stride k (``TempoFitConfig.write_every``) only frames ``t ≡ 0 (mod k)`` are
stored, frame t going to slot ``(t // k) % C``; ``t`` still counts every frame seen. The
memory then holds the newest C *stored* frames, i.e. exactly the frames ``t_now − τ <= C·k``.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from tempofit_jax.memory.checks import check_array, check_positive_int

Array = jax.Array


@flax.struct.dataclass
class KVMemory:
    """Immutable TempoFit memory pytree; see the module docstring for shapes."""

    k: Array  # [M, B, C, S, K, H]
    v: Array  # [M, B, C, S, K, H]
    tau: Array  # [B, C] int32
    slot_valid: Array  # [B, C] bool
    token_valid: Array  # [B, C, S] bool
    t: Array  # [B] int32

    @property
    def n_layers(self) -> int:
        return self.k.shape[0]

    @property
    def batch_size(self) -> int:
        return self.k.shape[1]

    @property
    def capacity(self) -> int:
        return self.k.shape[2]

    @property
    def seq_len(self) -> int:
        return self.k.shape[3]

    @property
    def num_kv_heads(self) -> int:
        return self.k.shape[4]

    @property
    def head_dim(self) -> int:
        return self.k.shape[5]

    def token_mask(self) -> Array:
        """[B, C, S] bool: history tokens that may receive retrieval weight."""
        return self.token_valid & self.slot_valid[:, :, None]


def init(
    n_layers: int,
    batch_size: int,
    capacity: int,
    seq_len: int,
    num_kv_heads: int,
    head_dim: int,
    dtype=jnp.float32,
) -> KVMemory:
    """An empty memory: every slot invalid, every step counter 0, K/V zero."""
    dims = [
        check_positive_int(f"memory.init: {n}", d)
        for n, d in (
            ("n_layers", n_layers),
            ("batch_size", batch_size),
            ("capacity", capacity),
            ("seq_len", seq_len),
            ("num_kv_heads", num_kv_heads),
            ("head_dim", head_dim),
        )
    ]
    m, b, c, s, kh, h = dims
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"memory.init: dtype must be a float dtype, got {jnp.dtype(dtype)}")
    zeros = jnp.zeros((m, b, c, s, kh, h), dtype)
    return KVMemory(
        k=zeros,
        v=jnp.zeros_like(zeros),
        tau=jnp.zeros((b, c), jnp.int32),
        slot_valid=jnp.zeros((b, c), jnp.bool_),
        token_valid=jnp.zeros((b, c, s), jnp.bool_),
        t=jnp.zeros((b,), jnp.int32),
    )


def write(mem: KVMemory, k_new: Array, v_new: Array, token_mask: Array, *, every: int = 1,
          keep: Array | None = None) -> KVMemory:
    """Appends frame ``t`` of every episode (FIFO ring: slot ``t % C``), then ``t += 1``.

    Args:
      mem: the memory.
      k_new, v_new: [M, B, S, K, H] this frame's keys / values at the memory layers (pre-RoPE);
        cast to the memory dtype.
      token_mask: [B, S] bool, this frame's prefix mask.
      every: write stride k (``TempoFitConfig.write_every``): the frame is stored only
        in episodes whose ``t`` is a multiple of k, in slot ``(t // k) % C``; the others keep
        their memory bit for bit and only count the frame. A static int, or an int32 [B] array
        of per-episode strides (``MemoryKnobs.write_every``; values must be >= 1).
      keep: None, or bool [B]: an episode with False does not store this frame (whatever its
        stride says) and only counts it (``TempoFitConfig.write_on="act"``: a frame whose
        chunk a hold commitment drops). The frame then goes to the episode's oldest slot (an
        empty one first) instead of ``(t // k) % C``, so the memory still holds the newest C
        frames it stored; without masked-out writes that is the same slot.

    Returns:
      The memory with slot ``t % C`` (``(t // k) % C``) of each storing episode overwritten
      (evicting the oldest frame once C frames are held), ``tau`` of that slot set to t, the
      slot valid; t incremented in every episode.
    """
    m, b, c, s, kh, h = mem.k.shape
    check_array("memory.write: k_new", k_new, (m, b, s, kh, h), kind="float")
    check_array("memory.write: v_new", v_new, (m, b, s, kh, h), kind="float")
    check_array("memory.write: token_mask", token_mask, (b, s), jnp.bool_)
    if hasattr(every, "shape"):  # per-episode strides (knobs); their values are checked where made
        check_array("memory.write: every", every, (b,), jnp.int32)
        store = mem.t % every == 0  # [B]
    else:
        every = check_positive_int("memory.write: every", every)
        store = None if every == 1 else mem.t % every == 0  # [B]; None: every episode stores
    rows = jnp.arange(b)
    if keep is None:
        slot = (mem.t // every) % c  # [B]
    else:
        check_array("memory.write: keep", keep, (b,), jnp.bool_)
        store = keep if store is None else store & keep
        # the oldest slot, an empty one first: the ring order of the frames actually stored
        slot = jnp.argmin(jnp.where(mem.slot_valid, mem.tau, -1), axis=1).astype(jnp.int32)

    def put(buf, new, ep_axis=0):
        """``buf[..., rows, slot]`` (episode axis ``ep_axis``) := new, where the episode stores."""
        idx = (slice(None),) * ep_axis + (rows, slot)
        new = new.astype(buf.dtype)
        if store is not None:
            sel = store.reshape((1,) * ep_axis + (b,) + (1,) * (new.ndim - ep_axis - 1))
            new = jnp.where(sel, new, buf[idx])
        return buf.at[idx].set(new)

    return mem.replace(
        k=put(mem.k, k_new, ep_axis=1),  # [M, B, C, S, K, H]: the layer axis leads
        v=put(mem.v, v_new, ep_axis=1),
        tau=put(mem.tau, mem.t),
        slot_valid=put(mem.slot_valid, jnp.ones((b,), jnp.bool_)),
        token_valid=put(mem.token_valid, token_mask),
        t=mem.t + 1,
    )


def novelty(mem: KVMemory, k_new: Array, token_mask: Array, layer: Array | None = None) -> Array:
    """float32 [B]: how far this frame's keys are from the episode's newest stored frame
    (``TempoFitConfig.write_novelty``): ``1 − cos`` per prefix token and KV head between
    ``k_new`` [M, B, S, K, H] and the stored keys of the slot with the largest τ, at one memory
    layer, averaged over the heads and the tokens valid in both frames (``token_mask`` [B, S]
    and that slot's ``token_valid``). ``layer``: the memory-layer row per episode (int32 [B];
    None: row 0, the lowest memory layer). At the lowest layer that injects, no injection has
    touched the keys yet, so the novelty is a function of the two frames alone. Tokens sit at
    fixed places of the prefix (a camera patch, a prompt position), so a change anywhere in
    the view moves its own tokens' keys. ``+inf`` where the episode has no stored frame yet
    (nothing to be a copy of) or no token is valid in both."""
    m, b, c, s, kh, h = mem.k.shape
    check_array("memory.novelty: k_new", k_new, (m, b, s, kh, h), kind="float")
    check_array("memory.novelty: token_mask", token_mask, (b, s), jnp.bool_)
    rows = jnp.arange(b)
    if layer is None:
        layer = jnp.zeros((b,), jnp.int32)
    check_array("memory.novelty: layer", layer, (b,), jnp.int32)
    newest = jnp.argmax(jnp.where(mem.slot_valid, mem.tau, -1), axis=1)  # [B]
    last = mem.k[layer, rows, newest].astype(jnp.float32)  # [B, S, K, H]
    cur = k_new[layer, rows].astype(jnp.float32)
    norms = jnp.linalg.norm(cur, axis=-1) * jnp.linalg.norm(last, axis=-1)
    cos = jnp.sum(cur * last, -1) / jnp.maximum(norms, 1e-12)  # [B, S, K]
    both = token_mask & mem.token_valid[rows, newest]  # [B, S]
    n = jnp.sum(both, axis=1).astype(jnp.float32) * kh
    mean_cos = jnp.sum(cos * both[:, :, None], axis=(1, 2)) / jnp.maximum(n, 1.0)
    ok = jnp.any(mem.slot_valid, axis=1) & (n > 0)
    return jnp.where(ok, 1.0 - mean_cos, jnp.inf)


def newer_frames(mem: KVMemory) -> Array:
    """int32 [B, C]: how many valid frames of the episode are newer than the one in each slot
    (0 = its newest stored frame). ``newer_frames(mem) < c`` marks the newest ``c`` stored frames,
    what a FIFO of ``c`` slots fed the same writes would hold (``MemoryKnobs.capacity``)."""
    newer = (mem.tau[:, None, :] > mem.tau[:, :, None]) & mem.slot_valid[:, None, :]  # [B, C, C']
    return newer.sum(-1).astype(jnp.int32)


def reset(mem: KVMemory, done_mask: Array, *, zero_kv: bool = False) -> KVMemory:
    """Clears the episodes marked in ``done_mask`` [B] bool; the others are left bit-identical.

    A cleared episode has no valid slot, ``tau`` 0 and step counter 0, i.e. it equals a fresh
    ``init`` in everything retrieval reads. Its stale K/V stay in the buffer (they can never be
    retrieved: their slots are invalid, and retrieval gives invalid tokens exactly zero weight)
    unless ``zero_kv=True``, which also zeroes them at the cost of one pass over the buffer.
    """
    b = mem.batch_size
    check_array("memory.reset: done_mask", done_mask, (b,), jnp.bool_)
    keep = ~done_mask
    out = mem.replace(
        tau=jnp.where(keep[:, None], mem.tau, 0),
        slot_valid=mem.slot_valid & keep[:, None],
        token_valid=mem.token_valid & keep[:, None, None],
        t=jnp.where(keep, mem.t, 0),
    )
    if zero_kv:
        sel = keep[None, :, None, None, None, None]
        out = out.replace(k=jnp.where(sel, mem.k, 0), v=jnp.where(sel, mem.v, 0))
    return out
