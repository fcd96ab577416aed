"""The server with the real π0 policy + TempoFit memory (tiny dims), driven by openpi-client.

Reference: the documented Policy API called directly (``init_state(1) / step / reset``) on
observations built here from the raw client dicts (uint8 -> x/255*2-1, LIBERO camera mapping,
state zero-padded). The TempoFit memory written by the prefix pass does not depend on the flow
noise, so each session's memory row in the server must equal its own single-episode reference:
that checks the mapping, per-session isolation under concurrent batched calls, episode resets and
that nothing recompiles.
"""

from __future__ import annotations

import concurrent.futures
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from openpi_client import action_chunk_broker, websocket_client_policy

from tempofit_jax.config import TempoFitConfig, get_model_config
from tempofit_jax.models import pi0
from tempofit_jax.policy import make_policy
from tempofit_jax.serving.loading import build_server, init_random_params, skip_absent_cameras
from tempofit_jax.serving.server import ServerConfig, ServerThread
from tempofit_jax.serving.spec import ALOHA, LIBERO

pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")

CFG = get_model_config("pi0_tiny", action_dim=8, action_horizon=6, max_token_len=12)
SIZE = CFG.siglip.image_size
TF = TempoFitConfig(capacity=3)


def encode(prompt: str, state: np.ndarray):
    """Test prompt encoder for the 128-entry vocabulary: bos 2, then 3 + byte % 125, padded."""
    ids = [2] + [3 + b % 125 for b in prompt.encode()]
    if len(ids) > CFG.max_token_len:
        raise ValueError(f"prompt is {len(ids)} tokens, more than max_token_len {CFG.max_token_len}")
    tok = np.zeros(CFG.max_token_len, np.int32)
    tok[: len(ids)] = ids
    return tok, np.arange(CFG.max_token_len) < len(ids)


def libero_obs(rng, prompt="stack", **extra):
    o = {
        "observation/image": rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8),
        "observation/state": rng.uniform(-1, 1, 8).astype(np.float32),
        "prompt": prompt,
    }
    o.update(extra)
    return o


def to_model_obs(o) -> pi0.Observation:
    img = lambda x: jnp.asarray(x.astype(np.float64) / 255 * 2 - 1, jnp.float32)[None]
    tok, mask = encode(o["prompt"], None)
    state = np.zeros(CFG.action_dim, np.float32)
    state[:8] = o["observation/state"]
    return pi0.Observation(
        images={
            "base_0_rgb": img(o["observation/image"]),
            "left_wrist_0_rgb": img(o["observation/wrist_image"]),
            "right_wrist_0_rgb": jnp.zeros((1, SIZE, SIZE, 3), jnp.float32),
        },
        image_masks={
            "base_0_rgb": jnp.array([True]),
            "left_wrist_0_rgb": jnp.array([True]),
            "right_wrist_0_rgb": jnp.array([False]),
        },
        state=jnp.asarray(state)[None],
        tokenized_prompt=jnp.asarray(tok)[None],
        tokenized_prompt_mask=jnp.asarray(mask)[None],
    )


_POOL = concurrent.futures.ThreadPoolExecutor(4)


def bounded(fn, *args, timeout=90.0):
    """fn(*args) with a time bound (the stock client's recv has none)."""
    return _POOL.submit(fn, *args).result(timeout=timeout)


class Reference:
    """One episode stream through the Policy API directly (batch 1, its own Policy object)."""

    policy = make_policy(CFG, TF, num_steps=1)

    def __init__(self, params):
        self.params = params
        self.state = Reference.policy.init_state(1, jax.random.key(7))

    def new_episode(self):
        self.state = Reference.policy.reset(self.state, jnp.array([True]))

    def step(self, o):
        _, self.state = Reference.policy.step(self.params, self.state, to_model_obs(o))


def assert_memory_row_equal(engine, slot, ref: Reference):
    got, want = engine.row_state(slot).memory, ref.state.memory
    np.testing.assert_array_equal(np.asarray(got.t), np.asarray(want.t))
    np.testing.assert_array_equal(np.asarray(got.slot_valid), np.asarray(want.slot_valid))
    np.testing.assert_array_equal(np.asarray(got.tau), np.asarray(want.tau))
    np.testing.assert_array_equal(np.asarray(got.token_valid), np.asarray(want.token_valid))
    np.testing.assert_allclose(np.asarray(got.k), np.asarray(want.k), rtol=2e-4, atol=2e-5)
    np.testing.assert_allclose(np.asarray(got.v), np.asarray(want.v), rtol=2e-4, atol=2e-5)


@pytest.fixture(scope="module")
def setup():
    policy = make_policy(CFG, TF, num_steps=1)
    params = init_random_params(CFG, seed=0)
    srv = build_server(policy, params, CFG, LIBERO, encode, max_sessions=2,
                       metadata={"model": "pi0_tiny"}, config=ServerConfig(window_ms=100.0))
    with ServerThread(srv) as th:
        yield policy, params, srv, th.port


def test_libero_loop_with_chunk_broker_matches_direct_policy(setup):
    policy, params, srv, port = setup
    client = bounded(websocket_client_policy.WebsocketClientPolicy, "127.0.0.1", port)
    assert client.get_server_metadata()["action_horizon"] == CFG.action_horizon
    broker = action_chunk_broker.ActionChunkBroker(client, action_horizon=5)  # replan every 5 steps
    ref, rng = Reference(params), np.random.default_rng(0)
    slot = srv.sessions.sessions()[0].slot
    for episode in range(2):
        broker.reset()
        for step in range(11):  # 3 policy calls per episode
            obs = libero_obs(rng, reset=(step == 0))
            if step == 0 and episode > 0:
                ref.new_episode()
            if step % 5 == 0:
                ref.step(obs)
            out = bounded(broker.infer, obs)
            assert out["actions"].shape == (LIBERO.action_dim,) and out["actions"].dtype == np.float32
            assert np.all(np.isfinite(out["actions"]))
        assert_memory_row_equal(srv.engine, slot, ref)  # after 3 frames of a C=3 ring
    client._ws.close()


def test_concurrent_sessions_keep_their_own_memory(setup):
    policy, params, srv, port = setup
    n, steps = 2, 4
    barrier = threading.Barrier(n, timeout=60)
    errors, refs, slots = [], {}, {}

    def worker(i):
        try:
            client = bounded(websocket_client_policy.WebsocketClientPolicy, "127.0.0.1", port)
            sid = client.get_server_metadata()["session_id"]
            slots[i] = next(s.slot for s in srv.sessions.sessions() if s.sid == sid)
            ref, rng = Reference(params), np.random.default_rng(10 + i)
            for k in range(steps):
                eid = f"ep{i}-{k // 3}"  # session 1.. changes episode at k = 3
                obs = libero_obs(rng, prompt=f"task {i}", episode_id=eid)
                if k == 3:
                    ref.new_episode()
                ref.step(obs)
                barrier.wait()
                out = bounded(client.infer, obs)
                assert out["actions"].shape == (CFG.action_horizon, LIBERO.action_dim)
                assert out["episode_start"] == (k in (0, 3))
            refs[i] = ref
            barrier.wait()  # both done before either closes (memory still in its slot)
            assert_memory_row_equal(srv.engine, slots[i], ref)
            barrier.wait()
            client._ws.close()
        except Exception as e:  # noqa: BLE001
            errors.append(e)
            barrier.abort()

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    assert srv.batcher.batch_sizes.get(2, 0) > 0  # the two sessions shared engine calls
    n_b = len(srv.engine.buckets)  # (1, 2): compiled at warm-up, never again
    assert srv.engine.compiled_count() == n_b and policy.trace_count == n_b


def test_bad_image_size_is_reported_and_session_survives(setup):
    policy, params, srv, port = setup
    client = bounded(websocket_client_policy.WebsocketClientPolicy, "127.0.0.1", port)
    rng = np.random.default_rng(3)
    bad = libero_obs(rng, **{"observation/image": np.zeros((224, 224, 3), np.uint8)})
    with pytest.raises(RuntimeError, match=rf"expected image shape \({SIZE}, {SIZE}, 3\)"):
        bounded(client.infer, bad)
    out = bounded(client.infer, libero_obs(rng))
    assert out["actions"].shape == (CFG.action_horizon, LIBERO.action_dim)
    client._ws.close()


def test_skipping_the_absent_camera_serves_the_same_memory(setup):
    """``skip_absent_cameras``: LIBERO's missing right wrist leaves the prefix (α_S pinned); a
    session's memory equals the full-prefix reference's at the kept tokens, over 3 calls."""
    _, params, _, _ = setup
    cfg, robot, tf = skip_absent_cameras(CFG, LIBERO, TF)
    assert cfg.camera_names == ("base_0_rgb", "left_wrist_0_rgb") and tf.alpha_s == CFG.prefix_len
    assert [c for c, _ in robot.cameras] == list(cfg.camera_names)
    assert skip_absent_cameras(CFG, ALOHA, TF) == (CFG, ALOHA, TF)  # nothing absent: unchanged
    srv = build_server(make_policy(cfg, tf, num_steps=1), params, cfg, robot, encode, max_sessions=1,
                       config=ServerConfig(window_ms=1.0))
    with ServerThread(srv) as th:
        client = bounded(websocket_client_policy.WebsocketClientPolicy, "127.0.0.1", th.port)
        ref, rng = Reference(params), np.random.default_rng(5)
        for k in range(3):
            obs = libero_obs(rng, reset=(k == 0))
            ref.step(obs)
            out = bounded(client.infer, obs)
            assert out["actions"].shape == (CFG.action_horizon, LIBERO.action_dim)
        got, want = srv.engine.row_state(srv.sessions.sessions()[0].slot).memory, ref.state.memory
        keep = slice(0, 2 * CFG.tokens_per_camera)  # the two real cameras; then the prompt
        n_img = 3 * CFG.tokens_per_camera
        for a, b in ((got.k, want.k), (got.v, want.v)):
            a, b = np.asarray(a), np.asarray(b)
            b = np.concatenate([b[:, :, :, keep], b[:, :, :, n_img:]], axis=3)
            valid = np.asarray(got.token_valid)[None, :, :, :, None, None]
            np.testing.assert_allclose(np.where(valid, a, 0), np.where(valid, b, 0), rtol=2e-4, atol=2e-5)
        client._ws.close()
