"""The policy server end to end on loopback, with a tiny exactly-checkable policy.

The "ledger" policy below has the documented Policy API (init_state / step / reset) and a
TempoFit-like per-row ring memory whose batch axis is NOT the first one (like KVMemory's keys), plus
a shared PRNG key leaf. Its action chunk is a closed-form function of the current observation and
of the features of the previous (up to C) observations of the same episode, so a float64 NumPy
re-derivation per session (``Reference``) checks exactly: session isolation, episode resets
(new connection, ``reset``, ``episode_id``), that bad messages leave memory untouched, that
sessions not in a batch do not advance, bounded memory (ring of C), batching and one compile.
Clients: the real ``openpi_client`` (metadata, ``ActionChunkBroker`` loop) and raw websockets.
"""

from __future__ import annotations

import json
import threading
import time
import urllib.request

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import websockets.sync.client as wsc
from openpi_client import action_chunk_broker, msgpack_numpy, websocket_client_policy

from tempofit_jax.serving import codec
from tempofit_jax.serving.engine import BatchEngine
from tempofit_jax.serving.server import PolicyServer, ServerConfig, ServerThread
from tempofit_jax.serving.spec import LIBERO, ModelIO

# openpi-client 0.1.2 calls websockets' connect() without a context manager (fine, but warns)
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used as a context manager")

H = W = 8
AD, AH, T, C = 9, 6, 24, 3
MODEL = ModelIO(("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"), (H, W), AD, AH, T)
SCALE = 0.5


# ---------------------------------------------------------------------------------------------
# the ledger policy (test double with the Policy API) and its float64 reference
# ---------------------------------------------------------------------------------------------
@flax.struct.dataclass
class Obs:
    images: dict
    image_masks: dict
    state: jax.Array
    tokenized_prompt: jax.Array
    tokenized_prompt_mask: jax.Array


@flax.struct.dataclass
class LedgerState:
    hist: jax.Array  # [C, B] features of past frames (batch axis 1)
    valid: jax.Array  # [B, C]
    t: jax.Array  # [B] steps into the episode
    rng: jax.Array  # shared key, split every step


class LedgerPolicy:
    def init_state(self, batch_size, rng):
        return LedgerState(
            jnp.zeros((C, batch_size)), jnp.zeros((batch_size, C), bool), jnp.zeros(batch_size, jnp.int32), rng
        )

    def step(self, params, state, obs):
        b = obs.state.shape[0]
        tok = jnp.sum(jnp.where(obs.tokenized_prompt_mask, obs.tokenized_prompt, 0), axis=1)
        wrist = jnp.where(obs.image_masks["left_wrist_0_rgb"], obs.images["left_wrist_0_rgb"].mean((1, 2, 3)), 0.0)
        f = obs.images["base_0_rgb"].mean((1, 2, 3)) + 0.1 * wrist + 1e-3 * tok
        past = jnp.sum(jnp.where(state.valid.T, state.hist, 0.0), axis=0)
        h = jnp.arange(AH, dtype=jnp.float32)
        actions = params["scale"] * (
            obs.state[:, None, :] + past[:, None, None] + h[None, :, None] * state.t[:, None, None]
        )
        slot = state.t % C
        rows = jnp.arange(b)
        new = LedgerState(
            state.hist.at[slot, rows].set(f),
            state.valid.at[rows, slot].set(True),
            state.t + 1,
            jax.random.split(state.rng)[0],
        )
        return actions, new

    def reset(self, state, done):
        return LedgerState(
            jnp.where(done[None, :], 0.0, state.hist),
            jnp.where(done[:, None], False, state.valid),
            jnp.where(done, 0, state.t),
            state.rng,
        )


def encode(prompt: str, state: np.ndarray):
    """Byte-level prompt encoder for the test model: [1, byte+3 ...], padded; errors if too long."""
    ids = [1] + [b + 3 for b in prompt.encode()]
    if len(ids) > T:
        raise ValueError(f"prompt is {len(ids)} tokens, more than max_token_len {T}")
    tok = np.zeros(T, np.int32)
    tok[: len(ids)] = ids
    return tok, np.arange(T) < len(ids)


class Reference:
    """float64 re-derivation of the ledger policy for one session."""

    def __init__(self):
        self.feats: list[float] = []

    def new_episode(self):
        self.feats = []

    def step(self, obs: dict) -> np.ndarray:
        base = obs["observation/image"].astype(np.float64) / 255 * 2 - 1
        wrist = obs["observation/wrist_image"].astype(np.float64) / 255 * 2 - 1
        tok = sum([1] + [b + 3 for b in obs["prompt"].encode()])
        f = base.mean() + 0.1 * wrist.mean() + 1e-3 * tok
        state = np.zeros(AD)
        state[: LIBERO.state_dim] = obs["observation/state"]
        t = len(self.feats)
        past = sum(self.feats[-C:]) if self.feats else 0.0
        a = SCALE * (state[None, :] + past + np.arange(AH)[:, None] * t)
        self.feats.append(f)
        return a[:, : LIBERO.action_dim]


def make_obs(rng: np.random.Generator, prompt="pick up the cup", **extra) -> dict:
    obs = {
        "observation/image": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
        "observation/state": rng.uniform(-1, 1, LIBERO.state_dim).astype(np.float32),
        "prompt": prompt,
    }
    obs.update(extra)
    return obs


def check(actions, want):
    assert actions.shape == (AH, LIBERO.action_dim) and actions.dtype == np.float32
    np.testing.assert_allclose(actions, want, rtol=1e-5, atol=1e-5)


def make_server(capacity, **cfg):
    engine = BatchEngine(
        LedgerPolicy(), {"scale": jnp.float32(SCALE)}, MODEL, capacity, jax.random.key(0),
        make_observation=Obs,
    )
    engine.warmup()
    return PolicyServer(engine, LIBERO, encode, metadata={"policy": "ledger"}, config=ServerConfig(**cfg))


@pytest.fixture(scope="module")
def server():
    srv = make_server(4, window_ms=40.0, idle_timeout_s=60.0)
    with ServerThread(srv) as th:
        yield srv, th.port


class Raw:
    """A raw websocket client (bounded waits)."""

    def __init__(self, port):
        self.ws = wsc.connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None, open_timeout=10)
        self.metadata = codec.unpack(self.ws.recv(timeout=10))

    def send(self, payload):
        self.ws.send(payload)
        return self.ws.recv(timeout=30)

    def infer(self, obs):
        r = self.send(msgpack_numpy.packb(obs))
        assert isinstance(r, bytes), r
        return msgpack_numpy.unpackb(r)

    def close(self):
        self.ws.close()


# ---------------------------------------------------------------------------------------------
def test_stock_client_metadata_and_chunk_broker_loop(server):
    srv, port = server
    client = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port)
    md = client.get_server_metadata()
    assert md["robot"] == "libero" and md["policy"] == "ledger" and md["action_horizon"] == AH
    assert md["control_keys"] == ["episode_id", "reset"] and isinstance(md["session_id"], str)
    broker = action_chunk_broker.ActionChunkBroker(client, action_horizon=5)  # replan every 5 steps
    ref, rng = Reference(), np.random.default_rng(0)
    for episode in range(2):
        broker.reset()  # sends nothing: the episode boundary travels as "reset"
        chunk = None
        for step in range(12):
            obs = make_obs(rng, reset=(step == 0))
            if step == 0:
                ref.new_episode()
            if step % 5 == 0:
                chunk = ref.step(obs)
            out = broker.infer(obs)
            assert out["actions"].shape == (LIBERO.action_dim,)
            np.testing.assert_allclose(out["actions"], chunk[step % 5], rtol=1e-5, atol=1e-5)
            assert set(out["server_timing"]) >= {"infer_ms", "queue_ms", "step_ms", "batch_size"}
            if step >= 5 or episode > 0:  # every answer after the connection's first
                assert "prev_total_ms" in out["server_timing"]
    client._ws.close()


def test_sessions_are_isolated_and_batched(server):
    srv, port = server
    n, steps = 3, 6
    barrier = threading.Barrier(n, timeout=30)
    errors, results = [], {}

    def worker(i):
        try:
            c = Raw(port)
            ref, rng = Reference(), np.random.default_rng(100 + i)
            ok = 0
            for _ in range(steps):
                obs = make_obs(rng, prompt=f"task {i}")
                want = ref.step(obs)
                barrier.wait()
                check(c.infer(obs)["actions"], want)
                ok += 1
            results[i] = ok
            c.close()
        except Exception as e:  # noqa: BLE001
            errors.append(e)
            barrier.abort()

    before = dict(srv.batcher.batch_sizes)
    threads = [threading.Thread(target=worker, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors, errors
    assert results == {i: steps for i in range(n)}
    grown = {k: v - before.get(k, 0) for k, v in srv.batcher.batch_sizes.items()}
    assert any(k >= 2 and v > 0 for k, v in grown.items()), grown  # arrivals together share a call


def test_episode_boundaries_on_one_connection_and_new_connection(server):
    _, port = server
    rng = np.random.default_rng(1)
    c, ref = Raw(port), Reference()
    for _ in range(4):  # memory fills past C: the ring keeps only the last C frames
        obs = make_obs(rng)
        check(c.infer(obs)["actions"], ref.step(obs))
    obs = make_obs(rng, reset=True)
    ref.new_episode()
    out = c.infer(obs)
    assert out["episode_start"] is True
    check(out["actions"], ref.step(obs))
    for eid in ["a", "a", "b", "b", 7]:
        obs = make_obs(rng, episode_id=eid)
        if eid != getattr(ref, "eid", None):
            ref.new_episode()
            ref.eid = eid
        check(c.infer(obs)["actions"], ref.step(obs))
    c.close()
    c2, ref2 = Raw(port), Reference()  # a new connection (same slot reused) starts fresh
    obs = make_obs(rng)
    check(c2.infer(obs)["actions"], ref2.step(obs))
    c2.close()


BAD = [
    (b"\xc1\xff\x00", "not valid msgpack"),
    ("hello", "text frame"),
    (msgpack_numpy.packb([1, 2]), "must be a dict"),
]


def _bad_obs(rng):
    def drop(k):
        o = make_obs(rng)
        del o[k]
        return o

    def put(**kw):
        o = make_obs(rng)
        o.update(kw)
        return o

    nan_state = np.full(LIBERO.state_dim, np.nan, np.float32)
    return [
        (drop("observation/wrist_image"), "missing camera 'observation/wrist_image'"),
        (put(**{"observation/image": np.zeros((H + 1, W, 3), np.uint8)}), f"expected image shape ({H}, {W}, 3)"),
        (put(**{"observation/image": np.zeros((H, W, 3), np.int16)}), "expected dtype uint8"),
        (put(**{"observation/image": np.full((H, W, 3), 2.0, np.float32)}), "must lie in [0, 1]"),
        (put(**{"observation/state": nan_state}), "NaN or inf"),
        (put(**{"observation/state": np.zeros(LIBERO.state_dim + 1, np.float32)}), "expected shape (8,)"),
        (put(**{"observation/state": np.zeros(LIBERO.state_dim, np.int64)}), "expected dtype float32"),
        (put(prompt="x" * 40), "more than max_token_len"),
        (put(prompt=np.zeros(3)), "expected str"),
        (put(extra_field=1), "unknown observation keys ['extra_field']"),
        (put(reset="yes"), "'reset': expected bool"),
        (drop("observation/state"), "missing state"),
    ]


def test_bad_input_gets_error_and_session_survives(server):
    srv, port = server
    rng = np.random.default_rng(2)
    c, ref = Raw(port), Reference()
    other, oref = Raw(port), Reference()
    obs = make_obs(rng)
    check(c.infer(obs)["actions"], ref.step(obs))
    cases = [(p, m) for p, m in BAD] + [(msgpack_numpy.packb(o), m) for o, m in _bad_obs(rng)]
    for payload, needle in cases:
        reply = c.send(payload)
        assert isinstance(reply, str) and needle in reply, (needle, reply)
        o2 = make_obs(rng)  # the other session is untouched meanwhile
        check(other.infer(o2)["actions"], oref.step(o2))
    obs = make_obs(rng)  # the bad messages did not touch this session's memory
    check(c.infer(obs)["actions"], ref.step(obs))
    # the stock client raises the error string
    client = websocket_client_policy.WebsocketClientPolicy("127.0.0.1", port)
    with pytest.raises(RuntimeError, match="missing camera"):
        client.infer(_bad_obs(rng)[0][0])
    client._ws.close()
    c.close()
    other.close()
    assert srv.engine.compiled_count() == len(srv.engine.buckets)  # nothing recompiled after warm-up


def test_healthz(server):
    srv, port = server
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10) as r:
        assert r.status == 200
        body = json.loads(r.read())
    assert body["status"] == "ok" and body["max_sessions"] == 4


def test_capacity_and_idle_timeout():
    srv = make_server(2, window_ms=1.0, idle_timeout_s=0.6)
    with ServerThread(srv) as th:
        a, b = Raw(th.port), Raw(th.port)
        with pytest.raises(Exception) as ei:  # third connection: closed with 1013 before metadata
            Raw(th.port)
        assert "1013" in str(ei.value) or "capacity" in str(ei.value)
        rng = np.random.default_rng(3)
        ref = Reference()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:  # keep a busy, let b go idle
            obs = make_obs(rng)
            check(a.infer(obs)["actions"], ref.step(obs))
            time.sleep(0.1)
            if len(srv.sessions) == 1:
                break
        assert len(srv.sessions) == 1  # b was dropped for idling, a kept
        with pytest.raises(Exception):
            b.ws.recv(timeout=5)  # b's connection was closed by the server
        c = Raw(th.port)  # the freed slot is usable again
        c.close()
        a.close()
