"""The batched policy step behind the server: ``capacity`` session rows, one compiled call.

Design (why rows of one batched state, not per-session states stacked per call):

* The server holds ONE ``PolicyState`` of batch ``capacity`` (= the most concurrent sessions) made
  once by ``policy.init_state(capacity, rng)``. A session owns one row (a *slot*) for its lifetime.
  Memory per session is therefore exactly one row of the fixed-shape ring buffer (bounded by
  ``TempoFitConfig.capacity`` frames), and the total is fixed at start-up: nothing grows as
  clients come and go, and there is no per-call stacking/unstacking of every session's memory.
* Every call runs ``serve_step`` on all ``capacity`` rows with static shapes, so it compiles once
  (at :meth:`BatchEngine.warmup`). Rows whose session sent nothing in this batch (idle or free
  slots) get a stale/padding observation; their outputs are discarded and their state rows are
  restored with a masked select, so they never advance.
* A row whose observation starts a new episode is cleared first with ``policy.reset(state, mask)``
  inside the same call.

The batch axis of each ``PolicyState`` leaf is not assumed (memory keys are ``[M, B, C, ...]``,
counters ``[B]``): :func:`find_batch_axes` finds it by comparing ``init_state`` shapes for two batch
sizes (abstractly, nothing is allocated). Leaves without a batch axis (e.g. one shared PRNG key)
take the new value.

  serve_step(params, state, obs, active [B] bool, reset [B] bool) -> (actions [B,AH,AD], state)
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


def select_rows(keep_new: jax.Array, new: jax.Array, old: jax.Array, axis: int) -> jax.Array:
    """Row-wise ``where(keep_new, new, old)`` along ``axis``; SHARED leaves take ``new``."""
    if axis == SHARED:
        return new
    shape = [1] * new.ndim
    shape[axis] = keep_new.shape[0]
    return jnp.where(keep_new.reshape(shape), new, old)


def make_serve_step(policy, batch_axes) -> Callable:
    """The jitted step over all rows; donates the state (argument 1)."""

    def serve_step(params, state, obs, active, reset):
        state = policy.reset(state, reset & active)
        actions, new_state = policy.step(params, state, obs)
        merged = jax.tree.map(lambda ax, n, o: select_rows(active, n, o, ax), batch_axes, new_state, state)
        return actions, merged

    return jax.jit(serve_step, donate_argnums=(1,))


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
    ):
        if capacity < 1:
            raise ValueError(f"BatchEngine: capacity must be >= 1, got {capacity}")
        self.model = model
        self.capacity = capacity
        self._params = params
        self._make_obs = make_observation
        self._pad = padding_row(model)
        self.batch_axes = find_batch_axes(lambda n: policy.init_state(n, rng))
        self._step = make_serve_step(policy, self.batch_axes)
        self._state = policy.init_state(capacity, rng)
        self.calls = 0

    def _batch(self, rows: Mapping[int, tuple[RowInput, bool]]):
        b = self.capacity
        bad = [s for s in rows if not 0 <= s < b]
        if bad:
            raise ValueError(f"BatchEngine.run: slots {bad} outside [0, {b})")
        full = [rows[s][0] if s in rows else self._pad for s in range(b)]
        obs = self._make_obs(
            {c: jnp.asarray(np.stack([r.images[c] for r in full])) for c in self.model.cameras},
            {c: jnp.asarray(np.array([r.image_masks[c] for r in full], bool)) for c in self.model.cameras},
            jnp.asarray(np.stack([r.state for r in full])),
            jnp.asarray(np.stack([r.tokens for r in full])),
            jnp.asarray(np.stack([r.token_mask for r in full])),
        )
        active = np.zeros(b, bool)
        reset = np.zeros(b, bool)
        for s, (_, r) in rows.items():
            active[s] = True
            reset[s] = r
        return obs, jnp.asarray(active), jnp.asarray(reset)

    def run(self, rows: Mapping[int, tuple[RowInput, bool]]) -> tuple[dict[int, np.ndarray], float]:
        """rows: slot -> (input, starts_new_episode). Returns (slot -> actions [AH, AD], step ms)."""
        obs, active, reset = self._batch(rows)
        t0 = time.perf_counter()
        actions, self._state = self._step(self._params, self._state, obs, active, reset)
        actions = np.asarray(jax.device_get(actions))
        ms = (time.perf_counter() - t0) * 1e3
        self.calls += 1
        return {s: actions[s] for s in rows}, ms

    def row_state(self, slot: int):
        """A host copy of one session's state row (batch axis kept, size 1). Call while idle."""
        if not 0 <= slot < self.capacity:
            raise ValueError(f"BatchEngine.row_state: slot {slot} outside [0, {self.capacity})")

        def take(ax, x):
            return x if ax == SHARED else np.take(np.asarray(x), [slot], axis=ax)

        return jax.tree.map(take, self.batch_axes, self._state)

    def warmup(self) -> float:
        """Compile (and run once on padding rows, all inactive: the state is unchanged). Returns ms."""
        t0 = time.perf_counter()
        self.run({})
        return (time.perf_counter() - t0) * 1e3

    def compiled_count(self) -> int:
        """Number of compilations of the step so far (1 after warm-up; must stay 1)."""
        return self._step._cache_size()
