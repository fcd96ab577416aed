"""The batched policy step behind the server: ``capacity`` session rows, a few compiled calls.

Design (why rows of one batched state, not per-session states stacked on the host):

* The server holds ONE ``PolicyState`` of batch ``capacity`` (= the most concurrent sessions) made
  once by ``policy.init_state(capacity, rng)``, on the device. A session owns one row (a *slot*)
  for its lifetime. Memory per session is exactly one row of the fixed-shape ring buffer
  (bounded by ``TempoFitConfig.capacity`` frames) and the total is fixed at start-up: nothing
  grows as clients come and go.
* A call serves the k sessions that sent an observation together, padded up to a *bucket* size b
  (default powers of two up to ``capacity``; ``buckets=(capacity,)`` for a single one). Inside one
  jitted ``serve_step`` the k rows are gathered from the big state (``jnp.take`` along each leaf's
  batch axis), cleared where a new episode starts (``policy.reset``), stepped with
  ``policy.step`` at batch b, and scattered back (``.at[].set``, padding entries index past the
  end and are dropped). Rows of sessions not in the call are never touched. Shapes are static per
  bucket, so it compiles once per bucket (all at :meth:`BatchEngine.warmup`) and never again: a
  lone client pays for batch 1, not for ``capacity``.

The batch axis of each ``PolicyState`` leaf is not assumed (memory keys are ``[M, B, C, ...]``,
counters ``[B]``): :func:`find_batch_axes` finds it by comparing ``init_state`` shapes for two batch
sizes (abstractly, nothing is allocated). Leaves without a batch axis (the shared PRNG key) take
the new value.

  serve_step(params, state, obs [b rows], idx [b] int32, active [b], reset [b]) -> (actions [b,AH,AD], state)
"""

from __future__ import annotations

import time
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.serving.inputs import RowInput
from tempofit_jax.serving.spec import ModelIO

SHARED = -1  # batch-axis marker of a state leaf that has no batch axis


def find_batch_axes(init_state: Callable[[int], Any]) -> Any:
    """Pytree like the state: for each leaf the axis that grows with batch size, or SHARED."""
    s2 = jax.eval_shape(lambda: init_state(2))
    s3 = jax.eval_shape(lambda: init_state(3))

    def axis(a, b):
        if a.ndim != b.ndim:
            raise ValueError(f"PolicyState leaf changes rank with batch size: {a.shape} vs {b.shape}")
        diff = [i for i, (x, y) in enumerate(zip(a.shape, b.shape)) if x != y]
        if not diff:
            return SHARED
        if len(diff) > 1 or a.shape[diff[0]] != 2 or b.shape[diff[0]] != 3:
            raise ValueError(f"PolicyState leaf has no single batch axis: {a.shape} (B=2) vs {b.shape} (B=3)")
        return diff[0]

    return jax.tree.map(axis, s2, s3)


def gather_rows(state, batch_axes, idx):
    """The rows ``idx`` [b] of every batched leaf (indices clipped into range)."""
    return jax.tree.map(
        lambda ax, x: x if ax == SHARED else jnp.take(x, idx, axis=ax, mode="clip"), batch_axes, state
    )


def scatter_rows(state, batch_axes, idx, sub, keep):
    """``state`` with rows ``idx[keep]`` replaced by ``sub``'s rows; others untouched.

    SHARED leaves take ``sub``'s value.
    """

    def put(ax, x, n):
        if ax == SHARED:
            return n
        where = jnp.where(keep, idx, x.shape[ax])  # past the end: dropped
        return x.at[(slice(None),) * ax + (where,)].set(n, mode="drop")

    return jax.tree.map(put, batch_axes, state, sub)


def make_serve_step(policy, batch_axes) -> Callable:
    """The jitted step over the rows ``idx``; donates the big state (argument 1)."""

    def serve_step(params, state, obs, idx, active, reset):
        sub = gather_rows(state, batch_axes, idx)
        sub = policy.reset(sub, reset & active)
        actions, sub = policy.step(params, sub, obs)
        return actions, scatter_rows(state, batch_axes, idx, sub, active)

    return jax.jit(serve_step, donate_argnums=(1,))


def default_buckets(capacity: int) -> tuple[int, ...]:
    """1, 2, 4, ... below ``capacity``, then ``capacity``."""
    out, b = [], 1
    while b < capacity:
        out.append(b)
        b *= 2
    return tuple(out) + (capacity,)


def default_make_observation(images, image_masks, state, tokens, token_mask):
    from tempofit_jax.models.pi0 import Observation

    return Observation(
        images=images,
        image_masks=image_masks,
        state=state,
        tokenized_prompt=tokens,
        tokenized_prompt_mask=token_mask,
    )


def padding_row(model: ModelIO) -> RowInput:
    """A valid, finite observation for rows without a request (its results are discarded)."""
    h, w = model.image_hw
    mask = np.zeros(model.max_token_len, bool)
    mask[0] = True
    return RowInput(
        images={c: np.zeros((h, w, 3), np.float32) for c in model.cameras},
        image_masks={c: True for c in model.cameras},
        state=np.zeros(model.action_dim, np.float32),
        tokens=np.zeros(model.max_token_len, np.int32),
        token_mask=mask,
    )


class BatchEngine:
    """Owns the batched ``PolicyState`` (``capacity`` rows) and runs the compiled step.

    Not thread-safe: call :meth:`run` from one thread at a time (the batcher's worker).
    """

    def __init__(
        self,
        policy,
        params,
        model: ModelIO,
        capacity: int,
        rng: jax.Array,
        make_observation: Callable = default_make_observation,
        buckets: tuple[int, ...] | None = None,
    ):
        if capacity < 1:
            raise ValueError(f"BatchEngine: capacity must be >= 1, got {capacity}")
        buckets = default_buckets(capacity) if buckets is None else tuple(sorted(set(buckets)))
        if not buckets or buckets[0] < 1 or buckets[-1] != capacity:
            raise ValueError(f"BatchEngine: buckets must be >= 1 and end at capacity {capacity}, got {buckets}")
        self.buckets = buckets
        self.model = model
        self.capacity = capacity
        self._params = params
        self._make_obs = make_observation
        self._pad = padding_row(model)
        self.batch_axes = find_batch_axes(lambda n: policy.init_state(n, rng))
        self._step = make_serve_step(policy, self.batch_axes)
        self._state = policy.init_state(capacity, rng)
        self.calls = 0

    def bucket(self, k: int) -> int:
        """The compiled batch size that serves k requests."""
        return next(b for b in self.buckets if b >= k)

    def _batch(self, rows: Mapping[int, tuple[RowInput, bool]]):
        bad = [s for s in rows if not 0 <= s < self.capacity]
        if bad:
            raise ValueError(f"BatchEngine.run: slots {bad} outside [0, {self.capacity})")
        b = self.bucket(len(rows))
        slots = sorted(rows)
        full = [rows[s][0] for s in slots] + [self._pad] * (b - len(slots))
        obs = self._make_obs(
            {c: jnp.asarray(np.stack([r.images[c] for r in full])) for c in self.model.cameras},
            {c: jnp.asarray(np.array([r.image_masks[c] for r in full], bool)) for c in self.model.cameras},
            jnp.asarray(np.stack([r.state for r in full])),
            jnp.asarray(np.stack([r.tokens for r in full])),
            jnp.asarray(np.stack([r.token_mask for r in full])),
        )
        idx = np.full(b, self.capacity, np.int32)
        idx[: len(slots)] = slots
        active = np.arange(b) < len(slots)
        reset = np.zeros(b, bool)
        reset[: len(slots)] = [rows[s][1] for s in slots]
        return slots, obs, jnp.asarray(idx), jnp.asarray(active), jnp.asarray(reset)

    def run(self, rows: Mapping[int, tuple[RowInput, bool]]) -> tuple[dict[int, np.ndarray], float]:
        """rows: slot -> (input, starts_new_episode). Returns (slot -> actions [AH, AD], step ms)."""
        slots, obs, idx, active, reset = self._batch(rows)
        t0 = time.perf_counter()
        actions, self._state = self._step(self._params, self._state, obs, idx, active, reset)
        actions = np.asarray(jax.device_get(actions))
        ms = (time.perf_counter() - t0) * 1e3
        self.calls += 1
        return {s: actions[i] for i, s in enumerate(slots)}, ms

    def row_state(self, slot: int):
        """A host copy of one session's state row (batch axis kept, size 1). Call while idle."""
        if not 0 <= slot < self.capacity:
            raise ValueError(f"BatchEngine.row_state: slot {slot} outside [0, {self.capacity})")

        def take(ax, x):
            return x if ax == SHARED else np.take(np.asarray(x), [slot], axis=ax)

        return jax.tree.map(take, self.batch_axes, self._state)

    def warmup(self) -> float:
        """Compile every bucket, running each once on padding rows only (all inactive: the state
        is unchanged). Returns ms."""
        t0 = time.perf_counter()
        for b in self.buckets:
            slots, obs, idx, active, reset = self._batch({})
            obs = jax.tree.map(lambda x: jnp.repeat(x[:1], b, axis=0), obs)
            idx, active, reset = (jnp.full(b, self.capacity, jnp.int32), jnp.zeros(b, bool), jnp.zeros(b, bool))
            actions, self._state = self._step(self._params, self._state, obs, idx, active, reset)
            jax.block_until_ready(actions)
        return (time.perf_counter() - t0) * 1e3

    def compiled_count(self) -> int:
        """Compilations of the step so far (= len(buckets) after warm-up; must stay so)."""
        return self._step._cache_size()
