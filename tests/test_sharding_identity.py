"""1 device vs 8 (forced host) CPU devices: the same seeded rollouts, the same episodes.

The eval harness's TempoFit rollout (a tiny random-weight π0.5 through ``eval.harness.policy_fns``
on the ``stove_toggle`` MJX physics with a cheap stand-in camera, 8 episodes, 3 policy calls so
the memory is read) runs unsharded in a process with one device and through
``make_sharded_rollout`` in a process with 8 forced host devices. There, ``shard_policy`` on a
(data=4, fsdp=2) mesh with FSDP-split params replays the recorded observations and must choose
the rollout's actions. Asserted: identical successes, lengths and recorded frames, final physics
state and actions equal to 1e-5, one episode per device, the FSDP layout rule, one compile for
three steps.

``XLA_FLAGS=--xla_force_host_platform_device_count=N`` must be set before JAX starts, so both
runs are subprocesses (this file's ``__main__``), started together and bounded in time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

N_DEV = 8
B = N_DEV  # one episode per device
K = 2  # control steps per policy call: 3 calls, the last two read the memory
TIMEOUT_S = 420


def _numpy_params(cfg, seed):
    """Random params in the model's tree drawn with NumPy (no threefry init compile)."""
    from tempofit_jax.models import pi0

    return pi0.init_params_numpy(cfg, seed)


def _cheap_render(size):
    """A stand-in camera (compiles in seconds): pixels from the bodies' positions on a 5 mm
    grid, so episodes and steps look different while float noise far below a bin (physics on
    1 vs 8 devices agrees to ~1e-7 m) does not change a pixel. data -> uint8 [2, size, size, 3]."""
    import jax.numpy as jnp

    def render(data):
        q = jnp.round(data.xpos.reshape(-1) * 200.0).astype(jnp.int32)  # [nbody * 3] bins
        code = jnp.sum(q * (jnp.arange(q.shape[0], dtype=jnp.int32) % 7 + 1))
        grid = jnp.arange(size * size * 3, dtype=jnp.int32).reshape(size, size, 3)
        img = (grid * 5 + code * 11) % 256
        return jnp.stack([img, 255 - img]).astype(jnp.uint8)

    return render


def _setup():
    """The bundle, env and harness policy functions both processes build identically."""
    from tempofit_jax.config import TempoFitConfig
    from tempofit_jax.envs import make_env
    from tempofit_jax.eval.adapter import task_tokenizer
    from tempofit_jax.eval.bundle import make_bundle
    from tempofit_jax.eval.harness import policy_fns
    from tempofit_jax.train.configs import PI05_SMALL_TEST
    from tempofit_jax.train.normalize import compute_norm_stats
    from tempofit_jax.train.text import SuiteTokenizer

    r = np.random.default_rng(0)
    norm = compute_norm_stats(r.normal(size=(100, 4)) * 0.1, r.uniform(-1, 1, (100, 4)))
    bundle = make_bundle(_numpy_params(PI05_SMALL_TEST, 0), PI05_SMALL_TEST, norm, SuiteTokenizer.load())
    tok = task_tokenizer(bundle.tokenizer.encode, bundle.tokenizer.bos_id, bundle.model.max_token_len,
                         discrete_state=bundle.model.discrete_state_input)
    # the ray-cast renderer compiles for minutes on a loaded CPU: a stand-in camera
    env = make_env(bundle.env_config("stove_toggle", max_steps=3 * K, substeps=4), tokenizer=tok,
                   renderer_factory=lambda mj, cams, h, w, **_: _cheap_render(h))
    policy, policy_fn, reset_fn = policy_fns(bundle, TempoFitConfig(capacity=4), 2)
    kw = dict(replan_every=K, reset_fn=reset_fn, max_steps=3 * K, record=True, privileged=True)
    return bundle, env, policy, policy_fn, kw


def _arrays(res) -> dict:
    """What the parent compares: host arrays of a RolloutResult."""
    out = {"success": res.success, "length": res.length, "actions": res.actions,
           "qpos": res.final_state.data.qpos, "memory_k": res.policy_state[1].memory.k}
    out.update({f"frames_{c}": v for c, v in res.frames.items()})
    return {k: np.asarray(v) for k, v in out.items()}


def _save(out_dir, name, arrays, meta):
    np.savez(os.path.join(out_dir, name + ".tmp.npz"), **arrays)
    os.replace(os.path.join(out_dir, name + ".tmp.npz"), os.path.join(out_dir, name + ".npz"))
    with open(os.path.join(out_dir, name + ".json.tmp"), "w") as f:
        json.dump(meta, f)
    os.replace(os.path.join(out_dir, name + ".json.tmp"), os.path.join(out_dir, name + ".json"))


def _child_one_device(out_dir):
    """The plain (unsharded) harness rollout in a process that has exactly one device."""
    import jax
    import jax.numpy as jnp

    from tempofit_jax.envs.rollout import make_rollout

    assert len(jax.devices()) == 1, jax.devices()
    t0 = time.time()
    bundle, env, policy, policy_fn, kw = _setup()
    run = make_rollout(env, policy_fn, B, **kw)
    res = jax.device_get(run((bundle.params, policy.init_state(B, jax.random.key(8)), jnp.zeros((B,), bool)),
                             jax.random.key(7)))
    _save(out_dir, "one", _arrays(res), {"seconds": time.time() - t0})


def _child_sharded(out_dir):
    """The same rollout over 8 devices, then the FSDP policy step replaying its observations."""
    import jax
    import jax.numpy as jnp

    from tempofit_jax import sharding as sh

    assert len(jax.devices()) == N_DEV, jax.devices()
    t0 = time.time()
    bundle, env, policy, policy_fn, kw = _setup()
    out = {}
    mesh = sh.make_mesh(N_DEV)
    pstate0 = policy.init_state(B, jax.random.key(8))
    ss = (sh.param_shardings(bundle.params, mesh), sh.episode_shardings(pstate0, mesh, B),
          sh.episode_sharding(mesh, 1))
    run = sh.make_sharded_rollout(env, policy_fn, B, mesh, ss, **kw)
    res = run(sh.shard((bundle.params, pstate0, jnp.zeros((B,), bool)), ss), jax.random.key(7))
    jax.block_until_ready(res.success)
    out["success_shards"] = [list(s.data.shape) for s in res.success.addressable_shards]
    out["success_devices"] = len(res.success.sharding.device_set)
    out["mem_k_shard"] = list(res.policy_state[1].memory.k.addressable_shards[0].data.shape)
    res = jax.device_get(res)
    out["rollout_s"] = time.time() - t0

    # the policy step alone, params FSDP-split over a (4, 2) mesh, replaying the observations
    # this rollout recorded: it must choose the rollout's actions
    sp = sh.shard_policy(policy, bundle.params, sh.make_mesh(N_DEV, fsdp=2), B, min_fsdp_size=256)
    leaves = jax.tree.leaves(sp.params_shardings, is_leaf=lambda x: isinstance(x, sh.NamedSharding))
    out["fsdp_layout"] = [[list(x.shape), [a if a is None else str(a) for a in s.spec]]
                          for x, s in zip(jax.tree.leaves(bundle.params), leaves)]
    params2 = sh.shard(bundle.params, sp.params_shardings)
    st = sp.init_state(jax.random.key(8))
    diffs = []
    for call in range(3):
        t = call * K
        instr = res.info["instruction"][t]
        obs = {"images": {c: v[t] for c, v in res.frames.items()}, "proprio": res.proprio[t],
               "tokens": env.token_table[instr], "token_mask": env.mask_table[instr]}
        a_sh, st = sp.step(params2, st, bundle.adapter.env_observation(obs))
        chunk = np.asarray(bundle.adapter.actions_to_env(jax.device_get(a_sh)))[:, :K]  # [B,K,4]
        diffs.append(float(np.abs(chunk - np.swapaxes(res.actions[t:t + K], 0, 1)).max()))
    out["step_maxdiff"] = max(diffs)
    out["step_compiles"] = sp.step._cache_size()
    out["step_out_devices"] = len(a_sh.sharding.device_set)
    out["seconds"] = time.time() - t0
    _save(out_dir, "eight", _arrays(res), out)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """Runs both processes concurrently (one device / 8 forced host devices); returns
    (one-device arrays, 8-device arrays, 8-device measurements)."""
    out_dir = str(tmp_path_factory.mktemp("shard"))
    procs = []
    for mode, n in (("one", 1), ("eight", N_DEV)):
        env = dict(os.environ, JAX_PLATFORMS="cpu")
        flags = [f for f in env.get("XLA_FLAGS", "").split() if "force_host_platform_device_count" not in f]
        env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={n}"])
        procs.append(subprocess.Popen([sys.executable, __file__, mode, out_dir], env=env, text=True,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE))
    for p in procs:
        try:
            _, err = p.communicate(timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        assert p.returncode == 0, err[-4000:]
    load = lambda n: dict(np.load(os.path.join(out_dir, n + ".npz")))  # noqa: E731
    with open(os.path.join(out_dir, "eight.json")) as f:
        meta = json.load(f)
    return load("one"), load("eight"), meta


def test_sharded_rollout_gives_the_same_episodes(report):
    one, eight, _ = report
    np.testing.assert_array_equal(one["success"], eight["success"])
    np.testing.assert_array_equal(one["length"], eight["length"])
    assert eight["length"].tolist() == [3 * K] * B
    for cam in ("base", "wrist"):
        np.testing.assert_array_equal(one[f"frames_{cam}"], eight[f"frames_{cam}"])
    np.testing.assert_allclose(eight["qpos"], one["qpos"], atol=1e-5)
    np.testing.assert_allclose(eight["actions"], one["actions"], atol=1e-5)
    assert np.abs(one["actions"][:, 1:] - one["actions"][:, :1]).max() > 1e-3  # episodes really differ
    np.testing.assert_allclose(eight["memory_k"], one["memory_k"], atol=1e-4)


def test_sharded_rollout_splits_the_episodes(report):
    _, _, meta = report
    assert meta["success_devices"] == N_DEV
    assert meta["success_shards"] == [[1]] * N_DEV
    assert meta["mem_k_shard"][1] == 1  # KVMemory k [M,B,C,S,K,H]: one episode per device


def _expected_fsdp_axis(shape, f=2, min_size=256):
    """Independent rule: leaves of >= min_size elements split on their largest axis divisible
    by f (the last one on ties); others replicated."""
    if int(np.prod(shape)) < min_size:
        return None
    best = None
    for i, d in enumerate(shape):
        if d % f == 0 and (best is None or d >= shape[best]):
            best = i
    return best


def test_fsdp_policy_step_matches_the_rollout(report):
    _, _, meta = report
    assert sum(any(a is not None for a in spec) for _, spec in meta["fsdp_layout"]) > 0
    for shape, spec in meta["fsdp_layout"]:
        axis = _expected_fsdp_axis(shape)
        got = [i for i, a in enumerate(spec) if a is not None]
        assert got == ([] if axis is None else [axis]), (shape, spec)
        assert all(spec[i] == "fsdp" for i in got)
    assert meta["step_maxdiff"] <= 1e-5
    assert meta["step_compiles"] == 1  # three calls, one compile
    assert meta["step_out_devices"] == N_DEV


if __name__ == "__main__":
    {"one": _child_one_device, "eight": _child_sharded}[sys.argv[1]](sys.argv[2])
