"""policy_step with a tiny π0.5: empty memory = memoryless bit for bit, the memory acts, one
compile for C+5 steps, FIFO contents, episode independence, reset of marked episodes only,
donation, and the frame-stacking baseline."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax.config import MEMORYLESS, TempoFitConfig, get_model_config
from tempofit_jax.models import pi0
from tempofit_jax.policy import FrameStack, frame_stack_config, make_policy, stacked_camera_name

CFG = get_model_config("pi05_tiny")
B, C = 2, 3
NUM_STEPS = 2
TEMPO = TempoFitConfig(layers=(0, 1), capacity=C)


def make_obs(seed, *, vary_episode=None, base_seed=0):
    """Observation [B=2]; episode 0 has its right wrist camera masked (as LIBERO) and 5 of 8
    prompt tokens. With ``vary_episode=e`` only episode e's content comes from ``seed``."""
    def draw(s):
        r = np.random.default_rng(s)
        n = CFG.siglip.image_size
        return (
            {c: r.uniform(-1, 1, (B, n, n, 3)).astype(np.float32) for c in CFG.camera_names},
            r.uniform(-1, 1, (B, CFG.action_dim)).astype(np.float32),
            r.integers(3, CFG.vocab_size, (B, CFG.max_token_len)).astype(np.int32),
        )

    images, state, tokens = draw(seed if vary_episode is None else base_seed)
    if vary_episode is not None:
        i2, s2, t2 = draw(seed)
        e = vary_episode
        for c in images:
            images[c][e] = i2[c][e]
        state[e], tokens[e] = s2[e], t2[e]
    masks = {c: np.array([c != "right_wrist_0_rgb", True]) for c in CFG.camera_names}
    tmask = np.arange(CFG.max_token_len)[None, :] < np.array([[5], [8]])
    return pi0.Observation(
        images={c: jnp.asarray(v) for c, v in images.items()},
        image_masks={c: jnp.asarray(v) for c, v in masks.items()},
        state=jnp.asarray(state),
        tokenized_prompt=jnp.asarray(tokens),
        tokenized_prompt_mask=jnp.asarray(tmask),
    )


def expected_prefix_mask(obs):
    """[B,P]: camera masks repeated per image token, then the prompt mask (DESIGN.md order)."""
    n = CFG.tokens_per_camera
    cams = [np.repeat(np.asarray(obs.image_masks[c])[:, None], n, axis=1) for c in CFG.camera_names]
    return np.concatenate(cams + [np.asarray(obs.tokenized_prompt_mask)], axis=1)


def numpy_params(cfg, seed):
    """Random params drawn with NumPy (no threefry init compile)."""
    return pi0.init_params_numpy(cfg, seed)


@pytest.fixture(scope="module")
def params():
    return numpy_params(CFG, 0)


@pytest.fixture(scope="module")
def policies():
    return {
        "memoryless": make_policy(CFG, MEMORYLESS, num_steps=NUM_STEPS),
        "tempofit": make_policy(CFG, TEMPO, num_steps=NUM_STEPS),
        "stack": make_policy(CFG, MEMORYLESS, num_steps=NUM_STEPS, frame_stack=3),
    }


def run(policy, params, observations, seed=1, state=None):
    state = policy.init_state(B, jax.random.key(seed)) if state is None else state
    actions = []
    for o in observations:
        a, state = policy.step(params, state, o)
        actions.append(np.asarray(a))
    return actions, state


def test_empty_memory_is_memoryless_bit_for_bit_then_memory_acts(policies, params):
    obs = [make_obs(10), make_obs(11), make_obs(12)]
    a_mem, _ = run(policies["memoryless"], params, obs)
    a_tf, state = run(policies["tempofit"], params, obs)
    assert a_tf[0].shape == (B, CFG.action_horizon, CFG.action_dim)
    np.testing.assert_array_equal(a_tf[0], a_mem[0])  # empty memory: exactly the memoryless step
    for t in (1, 2):  # non-empty memory: the hook really acts
        assert not np.allclose(a_tf[t], a_mem[t], atol=1e-4)
    # what was written: frames 0..2 in slots 0..2, each with that frame's prefix mask
    mem = state.memory
    assert mem.k.shape == (2, B, C, CFG.prefix_len, 1, CFG.paligemma.head_dim)
    np.testing.assert_array_equal(mem.t, [3, 3])
    np.testing.assert_array_equal(mem.tau, [[0, 1, 2]] * B)
    assert np.asarray(mem.slot_valid).all()
    for slot in range(C):
        np.testing.assert_array_equal(mem.token_valid[:, slot], expected_prefix_mask(obs[slot]))


def test_memoryless_matches_model_sampler_with_state_noise(policies, params):
    """The step's noise is drawn from split(state.rng)[1]; the carried key is split(...)[0]."""
    o = make_obs(20)
    key = jax.random.key(5)
    pol = policies["memoryless"]
    a, state = pol.step(params, pol.init_state(B, key), o)
    assert not key.is_deleted()  # the state owns a copy of the key it donates
    carry, sub = jax.random.split(key)
    np.testing.assert_array_equal(jax.random.key_data(state.rng), jax.random.key_data(carry))
    noise = jax.random.normal(sub, (B, CFG.action_horizon, CFG.action_dim), jnp.float32)
    cache, _, _ = jax.jit(lambda p, o: pi0.prefix_pass(p, CFG, o))(params, o)
    ref = pi0.sample_from_cache(params, CFG, cache, noise, num_steps=NUM_STEPS)
    np.testing.assert_allclose(a, ref, rtol=1e-5, atol=1e-5)
    a2, _ = pol.step(params, state, o)  # same obs, next key: new noise
    assert not np.allclose(a, a2)


@pytest.mark.parametrize("scale", [0.0, 0.5])
def test_noise_scale_scales_the_sampler_start(params, scale):
    """noise_scale s: the sampler starts from s times the step's noise; s = 0 is deterministic
    (two keys give the same actions, the flow integrated from the origin)."""
    o = make_obs(21)
    pol = make_policy(CFG, MEMORYLESS, num_steps=NUM_STEPS, noise_scale=scale)
    key = jax.random.key(6)
    a, _ = pol.step(params, pol.init_state(B, key), o)
    noise = jax.random.normal(jax.random.split(key)[1], (B, CFG.action_horizon, CFG.action_dim), jnp.float32)
    cache, _, _ = jax.jit(lambda p, o: pi0.prefix_pass(p, CFG, o))(params, o)
    ref = pi0.sample_from_cache(params, CFG, cache, scale * noise, num_steps=NUM_STEPS)
    np.testing.assert_allclose(a, ref, rtol=1e-5, atol=1e-5)
    full = pi0.sample_from_cache(params, CFG, cache, noise, num_steps=NUM_STEPS)
    assert not np.allclose(a, full, atol=1e-3)  # the scale is really applied
    a_other, _ = pol.step(params, pol.init_state(B, jax.random.key(7)), o)
    assert np.allclose(a, a_other, atol=1e-6) == (scale == 0.0)


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), True, "x"])
def test_bad_noise_scale_is_refused_by_name(bad):
    with pytest.raises(ValueError, match="make_policy: noise_scale: expected a"):
        make_policy(CFG, MEMORYLESS, noise_scale=bad)


def test_C_plus_5_steps_one_compile_and_fifo(policies, params):
    pol = policies["tempofit"]
    state = pol.init_state(B, jax.random.key(2))
    _, state = pol.step(params, state, make_obs(0))
    traces = pol.trace_count
    for t in range(1, C + 6):
        _, state = pol.step(params, state, make_obs(t))
    assert pol.trace_count == traces  # no retrace as the memory fills and wraps
    mem = state.memory
    n = C + 6
    np.testing.assert_array_equal(mem.t, [n, n])
    for b in range(B):
        taus = np.asarray(mem.tau[b])
        assert sorted(taus.tolist()) == list(range(n - C, n))
        np.testing.assert_array_equal(taus % C, np.arange(C))  # ring slot = tau mod C


def test_donation_updates_state_in_place(policies, params):
    pol = policies["tempofit"]
    state = pol.init_state(B, jax.random.key(3))
    _, new = pol.step(params, state, make_obs(0))
    assert state.memory.k.is_deleted() and state.memory.v.is_deleted()
    assert not new.memory.k.is_deleted()


def test_episodes_are_independent(policies, params):
    """Episode 0's actions (with a non-empty memory) do not depend on episode 1's inputs."""
    pol = policies["tempofit"]
    base = [make_obs(30 + t) for t in range(3)]
    other = [make_obs(60 + t, vary_episode=1, base_seed=30 + t) for t in range(3)]
    a, _ = run(pol, params, base)
    b, _ = run(pol, params, other)
    for t in range(3):
        np.testing.assert_array_equal(a[t][0], b[t][0])
        assert not np.allclose(a[t][1], b[t][1])


def test_reset_clears_only_marked_episodes(policies, params):
    pol, mless = policies["tempofit"], policies["memoryless"]
    obs = [make_obs(40 + t) for t in range(4)]
    _, state = run(pol, params, obs[:3])
    mem_before = jax.tree.map(np.asarray, state.memory)
    state = pol.reset(state, jnp.array([True, False]))
    mem = state.memory
    assert not np.asarray(mem.slot_valid[0]).any() and int(mem.t[0]) == 0
    for name in ("k", "v"):
        np.testing.assert_array_equal(getattr(mem, name)[:, 1], getattr(mem_before, name)[:, 1])
    for name in ("tau", "slot_valid", "token_valid", "t"):
        np.testing.assert_array_equal(getattr(mem, name)[1], getattr(mem_before, name)[1])
    a_tf, state = pol.step(params, state, obs[3])
    a_ml, _ = run(mless, params, obs)  # same key sequence: same noise at every step
    np.testing.assert_array_equal(np.asarray(a_tf)[0], a_ml[3][0])  # cleared: memoryless again
    assert not np.allclose(np.asarray(a_tf)[1], a_ml[3][1], atol=1e-4)  # kept its history
    np.testing.assert_array_equal(state.memory.t, [1, 4])


def test_frame_stacking_baseline(policies, params):
    pol, mless = policies["stack"], policies["memoryless"]
    assert pol.prefix_config.camera_names == CFG.camera_names + tuple(
        stacked_camera_name(c, lag) for lag in (1, 2) for c in CFG.camera_names)
    assert pol.prefix_config.prefix_len == 9 * CFG.tokens_per_camera + CFG.max_token_len
    obs = [make_obs(50 + t) for t in range(3)]
    a_fs, state = run(pol, params, obs)
    a_ml, _ = run(mless, params, obs)
    # no past frame seen yet: every stacked camera is masked -> the memoryless result (to rounding)
    np.testing.assert_allclose(a_fs[0], a_ml[0], rtol=1e-5, atol=1e-5)
    assert not np.allclose(a_fs[1], a_ml[1], atol=1e-4)
    fr = state.frames
    assert isinstance(fr, FrameStack)
    for c in CFG.camera_names:
        np.testing.assert_array_equal(fr.images[c][:, 0], obs[2].images[c])  # t-1
        np.testing.assert_array_equal(fr.images[c][:, 1], obs[1].images[c])  # t-2
        np.testing.assert_array_equal(fr.masks[c], np.stack([obs[2].image_masks[c], obs[1].image_masks[c]], 1))
    state = pol.reset(state, jnp.array([False, True]))
    assert not any(np.asarray(m[1]).any() for m in state.frames.masks.values())
    np.testing.assert_array_equal(state.frames.masks["base_0_rgb"][0], [True, True])


def test_bad_input_is_a_clear_error(policies, params):
    pol = policies["tempofit"]
    state = pol.init_state(3, jax.random.key(0))
    with pytest.raises(ValueError, match="obs.tokenized_prompt has batch 2 but the PolicyState was made for batch_size 3"):
        pol.step(params, state, make_obs(0))
    with pytest.raises(ValueError, match="init_state: rng must be a typed PRNG key"):
        pol.init_state(2, 7)
    with pytest.raises(ValueError, match=r"Policy.reset: done_mask: expected shape \(3,\), got \(2,\)"):
        pol.reset(state, jnp.array([True, False]))
    with pytest.raises(ValueError, match="frame_stack_config: k: expected a positive int, got 0"):
        frame_stack_config(CFG, 0)


def test_dropping_an_always_masked_camera_changes_no_action(policies, params):
    """``Pi0Config.without_cameras``: a camera masked in every row (here the middle one, so the
    tokens after it move) can leave the prefix; TempoFit's actions over C+1 steps (the ring wraps)
    and the memory's valid K/V are unchanged, once α_S (default: the prefix length) is pinned."""
    drop = "left_wrist_0_rgb"
    tempo = dataclasses.replace(TEMPO, alpha_s=float(CFG.prefix_len))
    small = make_policy(CFG.without_cameras(drop), tempo, num_steps=NUM_STEPS)
    assert small.model_config.prefix_len == CFG.prefix_len - CFG.tokens_per_camera
    obs_full, obs_small = [], []
    for s in range(C + 1):
        o = make_obs(20 + s)
        o = o.replace(image_masks={**o.image_masks, drop: jnp.zeros((B,), bool)})
        obs_full.append(o)
        obs_small.append(o.replace(images={c: v for c, v in o.images.items() if c != drop},
                                   image_masks={c: v for c, v in o.image_masks.items() if c != drop}))
    a_full, st_full = run(make_policy(CFG, tempo, num_steps=NUM_STEPS), params, obs_full)
    a_small, st_small = run(small, params, obs_small)
    for t in range(C + 1):
        rel = np.linalg.norm(a_small[t] - a_full[t]) / np.linalg.norm(a_full[t])
        assert rel <= 1e-5, (t, rel)
    n = CFG.tokens_per_camera
    i = CFG.camera_names.index(drop)
    keep = np.r_[0:i * n, (i + 1) * n:CFG.prefix_len]
    full, sm = st_full.memory, st_small.memory
    assert not np.asarray(full.token_valid)[:, :, i * n:(i + 1) * n].any()
    np.testing.assert_array_equal(np.asarray(full.token_valid)[:, :, keep], sm.token_valid)
    valid = np.asarray(sm.token_valid)[None, :, :, :, None, None]
    for got, want in ((sm.k, full.k), (sm.v, full.v)):
        want = np.asarray(want)[:, :, :, keep]
        got, want = np.where(valid, got, 0), np.where(valid, want, 0)
        assert np.linalg.norm(got - want) <= 1e-5 * np.linalg.norm(want)
    with pytest.raises(ValueError, match=r"without_cameras: cameras must be distinct names of .*got \['wrist'\]"):
        CFG.without_cameras("wrist")
    with pytest.raises(ValueError, match="leaves no camera"):
        CFG.without_cameras(CFG.camera_names)


def test_unrolled_sampler_gives_the_scan_actions(policies, params):
    """``sampler_unroll=True`` inlines the flow steps: the same actions as the scan (float32
    reassociation only) and the same memory writes."""
    unrolled = make_policy(CFG, TEMPO, num_steps=NUM_STEPS, sampler_unroll=True)
    obs = [make_obs(30), make_obs(31)]
    a_scan, st_scan = run(policies["tempofit"], params, obs)
    a_unr, st_unr = run(unrolled, params, obs)
    for a, b in zip(a_unr, a_scan):
        assert np.linalg.norm(a - b) <= 1e-6 * np.linalg.norm(b)
    np.testing.assert_array_equal(np.asarray(st_unr.memory.k), np.asarray(st_scan.memory.k))
    cache = pi0.prefix_pass(params, CFG, obs[0])[0]
    noise = jnp.zeros((B, CFG.action_horizon, CFG.action_dim))
    with pytest.raises(ValueError, match=r"unroll must be True/False or an int >= 1, got 0"):
        pi0.sample_from_cache(params, CFG, cache, noise, unroll=0)


def test_online_retrieval_gives_the_dense_actions(policies, params):
    """``retrieval_impl="online"`` (one slot's logits at a time) over C+1 steps, the ring
    wrapping: the same actions and the same stored memory as the dense retrieval within 1e-5
    relative (float32 rounding only: keys of later layers see the earlier layers' injections)."""
    online = make_policy(CFG, dataclasses.replace(TEMPO, retrieval_impl="online"), num_steps=NUM_STEPS)
    obs = [make_obs(40 + i) for i in range(C + 1)]
    a_dense, st_dense = run(policies["tempofit"], params, obs)
    a_on, st_on = run(online, params, obs)
    for a, b in zip(a_on, a_dense):
        assert np.linalg.norm(a - b) <= 1e-5 * np.linalg.norm(b)
    for x, y in ((st_on.memory.k, st_dense.memory.k), (st_on.memory.v, st_dense.memory.v)):
        x, y = np.asarray(x), np.asarray(y)
        assert np.linalg.norm(x - y) <= 1e-5 * np.linalg.norm(y)
    assert not np.allclose(a_dense[-1], run(policies["memoryless"], params, obs)[0][-1])  # memory acted


def test_bit_for_bit_at_default_xla_optimization():
    """The two cross-program invariants above (empty memory, and a reset episode, act exactly as
    the memoryless policy) at XLA's default optimization, in a fresh process: the suite compiles
    at LLVM level 0 (``conftest.py``), which can hide the 1-ulp rounding differences between two
    differently fused programs that these checks exist to catch."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, TEMPOFIT_TEST_XLA_OPT_LEVEL="default")
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split() if "xla_backend_optimization_level" not in f)
    tests = [f"{__file__}::{name}" for name in ("test_empty_memory_is_memoryless_bit_for_bit_then_memory_acts",
                                                "test_reset_clears_only_marked_episodes")]
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *tests],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "2 passed" in r.stdout, r.stdout[-4000:] + r.stderr[-2000:]
