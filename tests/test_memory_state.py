"""KVMemory: init shapes, the FIFO ring keeps the newest C frames in order, reset clears only the
marked episodes, writing never changes a shape (no retrace), bad input is a clear error."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from tempofit_jax.memory import state as mstate

M, B, C, S, K, H = 2, 3, 4, 5, 1, 6


def frame(t_per_episode, valid_len):
    """K/V of one frame whose entries encode (episode, frame): k = 100*b + t, v = -k."""
    t = np.asarray(t_per_episode, np.float32)
    base = 100.0 * np.arange(B, dtype=np.float32) + t  # [B]
    k = np.broadcast_to(base[None, :, None, None, None], (M, B, S, K, H)).astype(np.float32)
    mask = np.arange(S)[None, :] < np.asarray(valid_len)[:, None]
    return jnp.asarray(k), jnp.asarray(-k), jnp.asarray(mask)


@pytest.fixture(scope="module")
def jit_write():
    n_traces = [0]

    def f(mem, k, v, m):
        n_traces[0] += 1
        return mstate.write(mem, k, v, m)

    return jax.jit(f), n_traces


def test_init_shapes_and_dtypes():
    mem = mstate.init(M, B, C, S, K, H, dtype=jnp.bfloat16)
    assert mem.k.shape == mem.v.shape == (M, B, C, S, K, H)
    assert mem.k.dtype == jnp.bfloat16
    assert mem.tau.shape == (B, C) and mem.tau.dtype == jnp.int32
    assert mem.slot_valid.shape == (B, C) and mem.slot_valid.dtype == jnp.bool_
    assert mem.token_valid.shape == (B, C, S) and mem.token_valid.dtype == jnp.bool_
    assert mem.t.shape == (B,) and mem.t.dtype == jnp.int32
    assert not mem.slot_valid.any() and not mem.token_mask().any() and not mem.t.any()
    assert (mem.n_layers, mem.batch_size, mem.capacity, mem.seq_len, mem.num_kv_heads, mem.head_dim) == (
        M, B, C, S, K, H)


@settings(max_examples=12, deadline=None)
@given(n_frames=st.integers(0, 3 * C + 1), lens=st.lists(st.integers(0, S), min_size=B, max_size=B))
def test_fifo_keeps_newest_C_frames_in_order(jit_write, n_frames, lens):
    write, _ = jit_write
    mem = mstate.init(M, B, C, S, K, H)
    for t in range(n_frames):
        k, v, m = frame([t] * B, [(l + t) % (S + 1) for l in lens])
        mem = write(mem, k, v, m)
    held = list(range(max(0, n_frames - C), n_frames))
    np.testing.assert_array_equal(mem.t, [n_frames] * B)
    for b in range(B):
        valid = np.asarray(mem.slot_valid[b])
        taus = np.asarray(mem.tau[b])[valid]
        assert sorted(taus.tolist()) == held
        order = np.argsort(taus)
        slots = np.nonzero(valid)[0][order]
        for slot, t in zip(slots, held):
            assert slot == t % C  # ring position
            np.testing.assert_array_equal(mem.k[:, b, slot], np.full((M, S, K, H), 100.0 * b + t))
            np.testing.assert_array_equal(mem.v[:, b, slot], np.full((M, S, K, H), -(100.0 * b + t)))
            want_mask = np.arange(S) < (lens[b] + t) % (S + 1)
            np.testing.assert_array_equal(mem.token_valid[b, slot], want_mask)
        np.testing.assert_array_equal(mem.token_mask()[b, ~valid], False)


@settings(max_examples=12, deadline=None)
@given(every=st.integers(2, 4), n_frames=st.integers(0, 4 * C + 3), reset_at=st.integers(0, 4 * C + 3))
def test_write_stride_keeps_the_newest_C_stored_frames(every, n_frames, reset_at):
    """Reference: the frames t ≡ 0 (mod k) of each episode, newest C of them, at slot (t//k) % C;
    a non-storing call leaves K/V, τ and validity bit for bit. Episode 1 restarts at
    ``reset_at``, so episodes store at different calls."""
    write = jax.jit(lambda mem, k, v, m: mstate.write(mem, k, v, m, every=every))
    mem = mstate.init(M, B, C, S, K, H)
    t_ep = np.zeros(B, int)
    for n in range(n_frames):
        if n == reset_at:
            mem = mstate.reset(mem, jnp.array([False, True, False]))
            t_ep[1] = 0
        k, v, m = frame(t_ep, [(t + b) % (S + 1) for b, t in enumerate(t_ep)])
        new = write(mem, k, v, m)
        for b in np.nonzero(t_ep % every)[0]:  # not a storing call: only t moves
            for name in ("k", "v"):
                np.testing.assert_array_equal(getattr(new, name)[:, b], getattr(mem, name)[:, b])
            for name in ("tau", "slot_valid", "token_valid"):
                np.testing.assert_array_equal(getattr(new, name)[b], getattr(mem, name)[b])
        mem, t_ep = new, t_ep + 1
    np.testing.assert_array_equal(mem.t, t_ep)
    for b in range(B):
        held = [t for t in range(t_ep[b]) if t % every == 0][-C:]
        valid = np.asarray(mem.slot_valid[b])
        assert sorted(np.asarray(mem.tau[b])[valid].tolist()) == held
        for t in held:
            slot = (t // every) % C
            assert bool(valid[slot]) and int(mem.tau[b, slot]) == t
            np.testing.assert_array_equal(mem.k[:, b, slot], np.full((M, S, K, H), 100.0 * b + t))
            np.testing.assert_array_equal(mem.v[:, b, slot], np.full((M, S, K, H), -(100.0 * b + t)))
            np.testing.assert_array_equal(mem.token_valid[b, slot], np.arange(S) < (t + b) % (S + 1))
        # the stored frames are exactly those within C·k calls of now (what the knobs mask by)
        assert held == [t for t in range(t_ep[b]) if t % every == 0 and t_ep[b] - t <= C * every]


@settings(max_examples=12, deadline=None)
@given(every=st.integers(1, 3), seed=st.integers(0, 10_000), reset_at=st.integers(0, 5 * C))
def test_write_keep_mask_keeps_the_newest_C_stored_frames(every, seed, reset_at):
    """``keep`` (bool [B]): a plain-Python list of each episode's stored frames (t ≡ 0
    mod k and kept), the newest C of them held with their own K/V; a frame not stored leaves the
    episode's memory bit for bit; ``newer_frames`` ranks the held frames newest first. Episode 1
    restarts at ``reset_at``; with every entry True the result equals ``keep=None`` bit for bit."""
    r = np.random.default_rng(seed)
    write = jax.jit(lambda mem, k, v, m, keep: mstate.write(mem, k, v, m, every=every, keep=keep))
    plain = jax.jit(lambda mem, k, v, m: mstate.write(mem, k, v, m, every=every))
    mem = all_kept = mstate.init(M, B, C, S, K, H)
    t_ep, stored = np.zeros(B, int), [[] for _ in range(B)]
    for n in range(5 * C + 2):
        if n == reset_at:
            mem = mstate.reset(mem, jnp.array([False, True, False]))
            all_kept = mstate.reset(all_kept, jnp.array([False, True, False]))
            t_ep[1], stored[1] = 0, []
        keep = r.random(B) < 0.5
        k, v, m = frame(t_ep, [(t + b) % (S + 1) for b, t in enumerate(t_ep)])
        new = write(mem, k, v, m, jnp.asarray(keep))
        for b in range(B):
            if keep[b] and t_ep[b] % every == 0:
                stored[b].append(int(t_ep[b]))
            else:  # not stored: only t moves
                for name in ("k", "v"):
                    np.testing.assert_array_equal(getattr(new, name)[:, b], getattr(mem, name)[:, b])
                for name in ("tau", "slot_valid", "token_valid"):
                    np.testing.assert_array_equal(getattr(new, name)[b], getattr(mem, name)[b])
        ref, got = plain(all_kept, k, v, m), write(all_kept, k, v, m, jnp.ones((B,), bool))
        for a, want in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
            np.testing.assert_array_equal(a, want)
        mem, all_kept, t_ep = new, ref, t_ep + 1
    np.testing.assert_array_equal(mem.t, t_ep)
    newer = np.asarray(mstate.newer_frames(mem))
    for b in range(B):
        held = stored[b][-C:]
        valid = np.asarray(mem.slot_valid[b])
        taus = np.asarray(mem.tau[b])
        assert sorted(taus[valid].tolist()) == held
        for slot in np.nonzero(valid)[0]:
            t = int(taus[slot])
            np.testing.assert_array_equal(mem.k[:, b, slot], np.full((M, S, K, H), 100.0 * b + t))
            np.testing.assert_array_equal(mem.token_valid[b, slot], np.arange(S) < (t + b) % (S + 1))
            assert newer[b, slot] == sum(u > t for u in held)  # 0 = the newest stored frame
    with pytest.raises(ValueError, match=r"memory.write: keep: expected shape \(3,\), got \(2,\)"):
        write(mem, k, v, m, jnp.ones((2,), bool))
    with pytest.raises(ValueError, match=r"memory.write: keep: expected dtype bool"):
        write(mem, k, v, m, jnp.ones((B,), jnp.int32))


def test_write_never_retraces(jit_write):
    write, n_traces = jit_write
    mem = mstate.init(M, B, C, S, K, H)
    k, v, m = frame([0] * B, [S] * B)
    mem = write(mem, k, v, m)
    before = n_traces[0]
    for t in range(C + 5):
        mem = write(mem, k, v, m)
        assert jax.tree.map(lambda x: x.shape, mem) == jax.tree.map(
            lambda x: x.shape, mstate.init(M, B, C, S, K, H))
    assert n_traces[0] == before


def test_write_episodes_at_different_steps(jit_write):
    write, _ = jit_write
    mem = mstate.init(M, B, C, S, K, H)
    for t in range(C + 2):
        mem = write(mem, *frame([t] * B, [S] * B))
    mem = mstate.reset(mem, jnp.array([False, True, False]))
    mem = write(mem, *frame([7] * B, [S] * B))
    np.testing.assert_array_equal(mem.t, [C + 3, 1, C + 3])
    # the reset episode wrote its frame 0 into slot 0, the others frame C+2 into slot (C+2)%C
    assert np.asarray(mem.slot_valid[1]).tolist() == [True] + [False] * (C - 1)
    assert int(mem.tau[1, 0]) == 0
    assert int(mem.tau[0, (C + 2) % C]) == C + 2


def test_reset_clears_only_marked(jit_write):
    write, _ = jit_write
    mem = mstate.init(M, B, C, S, K, H)
    for t in range(C + 1):
        mem = write(mem, *frame([t] * B, [S - 1] * B))
    done = jnp.array([True, False, True])
    fresh = mstate.init(M, B, C, S, K, H)
    for zero_kv in (False, True):
        out = mstate.reset(mem, done, zero_kv=zero_kv)
        for name in ("tau", "slot_valid", "token_valid", "t", "k", "v"):
            got, old, new = (np.asarray(getattr(x, name)) for x in (out, mem, fresh))
            ax = 1 if name in ("k", "v") else 0
            keep = np.take(got, [1], axis=ax)
            np.testing.assert_array_equal(keep, np.take(old, [1], axis=ax), err_msg=name)  # untouched
            cleared = np.take(got, [0, 2], axis=ax)
            if name in ("k", "v") and not zero_kv:
                np.testing.assert_array_equal(cleared, np.take(old, [0, 2], axis=ax))
            else:
                np.testing.assert_array_equal(cleared, np.take(new, [0, 2], axis=ax), err_msg=name)
        assert not np.asarray(out.token_mask()[np.array([0, 2])]).any()
    # nothing marked: bit-identical
    same = mstate.reset(mem, jnp.zeros((B,), bool))
    jax.tree.map(np.testing.assert_array_equal, same, mem)


def test_bad_input_errors_name_the_field():
    mem = mstate.init(M, B, C, S, K, H)
    k, v, m = frame([0] * B, [S] * B)
    with pytest.raises(ValueError, match=r"memory.write: k_new: expected shape \(2, 3, 5, 1, 6\), got \(2, 3, 4, 1, 6\)"):
        mstate.write(mem, k[:, :, :4], v, m)
    with pytest.raises(ValueError, match=r"memory.write: token_mask: expected dtype bool"):
        mstate.write(mem, k, v, m.astype(jnp.int32))
    with pytest.raises(ValueError, match=r"memory.reset: done_mask: expected shape \(3,\), got \(2,\)"):
        mstate.reset(mem, jnp.zeros((2,), bool))
    with pytest.raises(ValueError, match=r"memory.write: every: expected a positive int, got 0"):
        mstate.write(mem, k, v, m, every=0)
    with pytest.raises(ValueError, match=r"memory.init: capacity: expected a positive int, got 0"):
        mstate.init(M, B, 0, S, K, H)
    with pytest.raises(ValueError, match=r"memory.init: dtype must be a float dtype"):
        mstate.init(M, B, C, S, K, H, dtype=jnp.int32)
