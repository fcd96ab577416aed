"""Novelty-gated memory writes (``TempoFitConfig.write_novelty``).

References: a float64 NumPy re-derivation of ``memory.state.novelty``; for the policy, the frames
a FIFO must hold when some observations repeat the one before exactly; for the knobs, each row's
own static compile (the pattern of ``test_memory_knobs.py``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax.config import MEMORYLESS, TempoFitConfig
from tempofit_jax.eval.variants import describe, parse_variant_spec
from tempofit_jax.memory import state as mstate
from tempofit_jax.memory.knobs import knobs_for, superset_config
from tempofit_jax.models import pi0
from tempofit_jax.policy import make_policy
from tempofit_jax.train.configs import PI05_SMALL_TEST as CFG

DEPTH = CFG.depth
# calls 1 and 2 repeat call 0's observation, call 4 repeats call 3's: a copy of the newest
# stored frame is not stored under a novelty gate
SOURCE = [0, 0, 0, 1, 1, 2]
STEPS = len(SOURCE)


def novelty_ref(k, tau, slot_valid, token_valid, k_new, token_mask, layer):
    """float64: 1 - mean cosine over the heads and the tokens valid in both frames, at the
    memory-layer row ``layer[e]`` of each episode."""
    m, b, c, s, kh, h = k.shape
    out = np.full(b, np.inf)
    for e in range(b):
        if not slot_valid[e].any():
            continue
        j = int(np.argmax(np.where(slot_valid[e], tau[e], -1)))
        both = token_mask[e] & token_valid[e, j]
        if not both.any():
            continue
        cur, last = k_new[layer[e], e].astype(np.float64), k[layer[e], e, j].astype(np.float64)
        cos = (cur * last).sum(-1) / np.maximum(np.linalg.norm(cur, axis=-1) * np.linalg.norm(last, axis=-1), 1e-12)
        out[e] = 1.0 - cos[both].mean()
    return out


def test_novelty_matches_a_float64_rederivation():
    r = np.random.default_rng(0)
    m, b, c, s, kh, h = 2, 4, 3, 5, 2, 8
    mem = mstate.init(m, b, c, s, kh, h)
    for t in range(4):  # 4 writes into 3 slots: the ring wraps, so the newest slot is not the last
        kv = jnp.asarray(r.normal(size=(m, b, s, kh, h)), jnp.float32)
        mask = jnp.asarray(r.uniform(size=(b, s)) < 0.8)
        mem = mstate.write(mem, kv, kv, mask, every=jnp.array([1, 1, 2, 1], jnp.int32))
    mem = mstate.reset(mem, jnp.array([False, False, False, True]))  # episode 3: nothing stored
    k_new = r.normal(size=(m, b, s, kh, h)).astype(np.float32)
    k_new[:, 1] = np.asarray(mem.k)[:, 1, int(np.argmax(np.asarray(mem.tau)[1]))]  # a copy: 0
    mask = r.uniform(size=(b, s)) < 0.8
    ref = lambda layer: novelty_ref(np.asarray(mem.k), np.asarray(mem.tau), np.asarray(mem.slot_valid),
                                    np.asarray(mem.token_valid), k_new, mask, layer)
    got = np.asarray(mstate.novelty(mem, jnp.asarray(k_new), jnp.asarray(mask)))  # row 0
    want = ref([0] * b)
    assert np.isinf(got[3]) and np.isinf(want[3])
    np.testing.assert_allclose(got[:3], want[:3], rtol=1e-5, atol=1e-6)
    assert abs(got[1]) < 1e-6 and got[0] > 0.5  # independent random keys: cos ~ 0
    layer = np.array([1, 0, 1, 0], np.int32)  # a row per episode (the knobs' lowest layer on)
    got = np.asarray(mstate.novelty(mem, jnp.asarray(k_new), jnp.asarray(mask), jnp.asarray(layer)))
    np.testing.assert_allclose(got[:3], ref(layer)[:3], rtol=1e-5, atol=1e-6)
    assert abs(got[0] - want[0]) > 1e-3  # another layer's keys, another distance
    with pytest.raises(ValueError, match=r"memory.novelty: k_new: expected shape \(2, 4, 5, 2, 8\)"):
        mstate.novelty(mem, jnp.zeros((2, 4, 5, 2, 4)), jnp.asarray(mask))
    with pytest.raises(ValueError, match=r"memory.novelty: token_mask: expected dtype bool"):
        mstate.novelty(mem, jnp.asarray(k_new), jnp.ones((b, s), jnp.float32))
    with pytest.raises(ValueError, match=r"memory.novelty: layer: expected shape \(4,\)"):
        mstate.novelty(mem, jnp.asarray(k_new), jnp.asarray(mask), jnp.zeros((3,), jnp.int32))


def test_config_spec_and_description():
    with pytest.raises(ValueError, match=r"TempoFitConfig.write_novelty must be a number in \[0, 2\].*got 3"):
        TempoFitConfig(write_novelty=3)
    with pytest.raises(ValueError, match=r"write_novelty must be a number in \[0, 2\].*got True"):
        TempoFitConfig(write_novelty=True)
    name, cfg = parse_variant_spec("keyframes:write_novelty=0.05,capacity=4")
    assert name == "keyframes" and cfg.write_novelty == 0.05 and cfg.capacity == 4
    assert describe(cfg, DEPTH).endswith("write if novel ≥ 0.05")
    assert "novel" not in describe(TempoFitConfig(), DEPTH)


def observations(b: int):
    """STEPS observations following ``SOURCE``; every row sees the same content."""
    r = np.random.default_rng(1)
    n = CFG.siglip.image_size
    tokens = np.tile(r.integers(3, CFG.vocab_size, (1, CFG.max_token_len)), (b, 1)).astype(np.int32)
    tmask = np.tile(np.arange(CFG.max_token_len)[None] < 20, (b, 1))
    distinct = []
    for _ in range(max(SOURCE) + 1):
        distinct.append(pi0.Observation(
            images={c: jnp.asarray(np.tile(r.uniform(-1, 1, (1, n, n, 3)), (b, 1, 1, 1)), jnp.float32)
                    for c in CFG.camera_names},
            image_masks={c: jnp.ones((b,), bool) for c in CFG.camera_names},
            state=jnp.asarray(np.tile(r.uniform(-1, 1, (1, CFG.action_dim)), (b, 1)), jnp.float32),
            tokenized_prompt=jnp.asarray(tokens), tokenized_prompt_mask=jnp.asarray(tmask)))
    return [distinct[i] for i in SOURCE]


def run(policy, params, obs_seq, b, **state_kw):
    state = policy.init_state(b, jax.random.key(7), episode_id=np.zeros(b, np.int32), **state_kw)
    acts = []
    for obs in obs_seq:
        a, state = policy.step(params, state, obs)
        acts.append(np.asarray(a))
    return np.stack(acts, 1), state


BASE = TempoFitConfig(layers=(1, 2), capacity=4, beta=0.3)
ROWS = {
    "gate": dataclasses.replace(BASE, write_novelty=0.01),
    "gate_C1_W2": dataclasses.replace(BASE, write_novelty=0.01, capacity=1, write_every=2),
    "never_again_L2": dataclasses.replace(BASE, layers=(2,), write_novelty=2.0),  # only cos = -1 passes
    "every_call": BASE,
    "memoryless": MEMORYLESS,
}


def stored_taus(cfg: TempoFitConfig) -> list[int]:
    """The calls a FIFO of ``cfg.capacity`` holds at the end: a call is stored when its stride
    allows and (under a gate) its observation is not the newest stored one's."""
    kept, last = [], None
    for t, src in enumerate(SOURCE):
        if t % cfg.write_every:
            continue
        if cfg.write_novelty > 0 and last is not None and (src == last or cfg.write_novelty >= 2.0):
            continue
        kept.append(t)
        last = src
    return kept[-cfg.capacity:]


@pytest.fixture(scope="module")
def params():
    return jax.tree.map(jnp.asarray, pi0.init_params_numpy(CFG, 0))


@pytest.fixture(scope="module")
def packed(params):
    sup = superset_config(ROWS.values(), DEPTH)
    assert sup.write_novelty == 2.0  # the rows' largest: the compiled policy computes the novelty
    knobs = knobs_for(sup, list(ROWS.values()), DEPTH)
    np.testing.assert_allclose(np.asarray(knobs.write_novelty), [0.01, 0.01, 2.0, 0.0, 0.0])
    policy = make_policy(CFG, sup, num_steps=2)
    acts, state = run(policy, params, observations(len(ROWS)), len(ROWS), knobs=knobs)
    assert policy.trace_count == 1
    return acts, state


@pytest.mark.parametrize("name", list(ROWS))
def test_gated_rows_act_as_their_own_variant_and_store_what_a_gate_must(name, packed, params):
    cfg = ROWS[name]
    static, state = run(make_policy(CFG, cfg, num_steps=2), params, observations(1), 1)
    b = list(ROWS).index(name)
    np.testing.assert_allclose(packed[0][b], static[0], rtol=1e-5, atol=1e-5)
    if cfg.enabled:
        mem = state.memory
        valid = np.asarray(mem.slot_valid[0])
        assert sorted(np.asarray(mem.tau[0])[valid].tolist()) == stored_taus(cfg)
        assert int(mem.t[0]) == STEPS  # every call is counted, stored or not


def test_the_gate_changes_what_is_retrieved(packed):
    gate, every = (packed[0][list(ROWS).index(n)] for n in ("gate", "every_call"))
    # call 1: both hold frame 0 only; call 2: the gate still holds frame 0 alone, the FIFO 0 and 1
    np.testing.assert_allclose(gate[:2], every[:2], rtol=1e-5, atol=1e-6)
    assert np.abs(gate[2] - every[2]).max() > 1e-4


def test_a_superset_without_the_gate_refuses_a_gated_row():
    sup = superset_config([BASE], DEPTH)
    with pytest.raises(ValueError, match=r"knobs_for: row 0 gates its writes on novelty.*does not compute it"):
        knobs_for(sup, [ROWS["gate"]], DEPTH)
