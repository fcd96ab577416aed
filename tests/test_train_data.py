"""Frame data (episode boundaries, action chunks) and normalization statistics."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from tempofit_jax.serving.normalize import load_norm_stats as serving_load
from tempofit_jax.serving.normalize import normalize as serving_normalize
from tempofit_jax.train.data import concat_frames, gather_frames, make_frame_data, sample_frames
from tempofit_jax.train.normalize import (compute_norm_stats, load_norm_stats, normalize, save_norm_stats,
                                          unnormalize)


def _frames(lengths=(3, 5, 2)):
    n = sum(lengths)
    ep = np.repeat(np.arange(len(lengths)), lengths)
    acts = np.stack([np.arange(n), -np.arange(n)], 1).astype(np.float32)
    return make_frame_data(
        {"base": np.arange(n, dtype=np.uint8)[:, None, None, None].repeat(4, 1).repeat(4, 2).repeat(3, 3)},
        state=np.ones((n, 3), np.float32) * np.arange(n)[:, None], actions=acts,
        tokens=np.tile(np.arange(6, dtype=np.int32), (n, 1)), token_mask=np.ones((n, 6), bool),
        episode_id=ep, task=ep,
    )


def test_chunks_stop_at_episode_end():
    d = _frames()
    b = gather_frames(d, np.array([0, 2, 3, 9]), horizon=4)
    # frame 0 of episode 0 (frames 0..2): 0,1,2,2 ; frame 2: 2,2,2,2 ; frame 3 (ep 1: 3..7): 3..6 ; 9: 9,9,9,9
    np.testing.assert_array_equal(np.asarray(b["actions"][:, :, 0]),
                                  [[0, 1, 2, 2], [2, 2, 2, 2], [3, 4, 5, 6], [9, 9, 9, 9]])
    np.testing.assert_array_equal(np.asarray(b["images"]["base"][:, 0, 0, 0]), [0, 2, 3, 9])
    np.testing.assert_array_equal(np.asarray(b["state"][:, 0]), [0, 2, 3, 9])
    np.testing.assert_array_equal(np.asarray(b["task"]), [0, 0, 1, 2])


def test_sample_is_jittable_and_in_range():
    d = jax.device_put(_frames())
    f = jax.jit(sample_frames, static_argnums=(2, 3))
    b = f(d, jax.random.key(0), 64, 3)
    assert b["actions"].shape == (64, 3, 2) and b["images"]["base"].shape == (64, 4, 4, 3)
    # a chunk's first action is its frame's action; all chunk steps belong to that frame's episode
    first = np.asarray(b["actions"][:, 0, 0]).astype(int)
    np.testing.assert_array_equal(first, np.asarray(b["state"][:, 0]).astype(int))
    ends = np.array([3, 3, 3, 8, 8, 8, 8, 8, 10, 10])[first]
    assert np.all(np.asarray(b["actions"][:, :, 0]) < ends[:, None])


def test_frame_data_rejects_bad_input():
    n = 4
    good = dict(images={"base": np.zeros((n, 4, 4, 3), np.uint8)}, state=np.zeros((n, 2), np.float32),
                actions=np.zeros((n, 2), np.float32), tokens=np.zeros((n, 3), np.int32),
                token_mask=np.ones((n, 3), bool), episode_id=np.array([0, 0, 1, 1]), task=np.zeros(n, int))
    with pytest.raises(ValueError, match="actions"):
        make_frame_data(**{**good, "actions": np.zeros((n - 1, 2), np.float32)})
    with pytest.raises(ValueError, match=r"images\['base'\]"):
        make_frame_data(**{**good, "images": {"base": np.zeros((n, 4, 4, 3), np.float32)}})
    with pytest.raises(ValueError, match="not contiguous"):
        make_frame_data(**{**good, "episode_id": np.array([0, 1, 0, 1])})


def test_concat_frames_keeps_episodes_whole():
    """Two parts concatenated equal the frames built from the raw arrays at once (episode ids made
    distinct), and a chunk at the end of part 0 never reads into part 1."""
    rng = np.random.default_rng(0)

    def raw(n, ep):
        return dict(images={"base": rng.integers(0, 255, (n, 4, 4, 3), dtype=np.uint8),
                            "wrist": rng.integers(0, 255, (n, 4, 4, 3), dtype=np.uint8)},
                    state=rng.normal(size=(n, 3)).astype(np.float32), actions=rng.normal(size=(n, 2)).astype(np.float32),
                    tokens=rng.integers(0, 9, (n, 5)).astype(np.int32), token_mask=rng.random((n, 5)) < 0.5,
                    episode_id=np.asarray(ep), task=rng.integers(0, 3, n))

    a, b = raw(5, [0, 0, 0, 1, 1]), raw(4, [0, 0, 1, 1])  # both parts number their episodes from 0
    got = concat_frames([make_frame_data(**a), make_frame_data(**b)])
    both = {k: ({c: np.concatenate([a[k][c], b[k][c]]) for c in a[k]} if k == "images" else np.concatenate([a[k], b[k]]))
            for k in a}
    both["episode_id"] = np.concatenate([a["episode_id"], b["episode_id"] + 10])
    want = make_frame_data(**both)
    for x, y in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        assert np.asarray(x).dtype == np.asarray(y).dtype
    np.testing.assert_array_equal(np.asarray(got.episode_end), [3, 3, 3, 5, 5, 7, 7, 9, 9])
    chunk = gather_frames(got, np.array([4]), horizon=4)["actions"][0]
    np.testing.assert_array_equal(np.asarray(chunk), np.repeat(a["actions"][4:5], 4, 0))

    with pytest.raises(ValueError, match="part 1 holds"):
        concat_frames([make_frame_data(**a), make_frame_data(**{**b, "state": np.zeros((4, 2), np.float32)})])
    with pytest.raises(ValueError, match="part 1 holds"):
        concat_frames([make_frame_data(**a), make_frame_data(**{**b, "images": {"base": b["images"]["base"]}})])
    with pytest.raises(ValueError, match="no FrameData"):
        concat_frames([])


@pytest.mark.parametrize("mode", ["quantile", "zscore"])
def test_norm_stats_round_trip_and_serving_compat(tmp_path, mode):
    rng = np.random.default_rng(0)
    states = rng.normal(size=(500, 4)) * [1, 2, 3, 0.01]
    actions = rng.uniform(-1, 1, size=(500, 4))
    stats = compute_norm_stats(states, actions, mode)
    np.testing.assert_allclose(stats.actions.q01, np.quantile(actions, 0.01, axis=0))
    np.testing.assert_allclose(stats.state.std, states.std(0))
    save_norm_stats(stats, tmp_path / "norm_stats.json")
    back = load_norm_stats(tmp_path / "norm_stats.json")
    assert back.mode == mode
    np.testing.assert_array_equal(back.actions.q99, stats.actions.q99)
    y = np.asarray(normalize(actions, back.actions, mode))
    if mode == "quantile":
        frac = np.mean((y >= -1) & (y <= 1), axis=0)
        assert np.all(frac > 0.97)
    else:
        np.testing.assert_allclose(y.mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(unnormalize(y, back.actions, mode)), actions, atol=1e-5)
    # the policy server reads the same file and computes the same thing
    srv = serving_load(str(tmp_path / "norm_stats.json"), mode)
    np.testing.assert_allclose(serving_normalize(actions[0], srv.actions, mode, 4), y[0], atol=1e-6)
    with pytest.raises(ValueError, match="last dim must be 4"):
        normalize(np.zeros((2, 3)), back.actions, mode)
