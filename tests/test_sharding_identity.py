"""1 device vs 8 (forced host) CPU devices: the same seeded rollouts, the same episodes.

The eval harness's TempoFit rollout (a tiny random-weight π0.5 through ``eval.harness.policy_fns``
on the ``stove_toggle`` MJX physics with a cheap stand-in camera, 8 episodes, 3 policy calls so
the memory is read) runs unsharded on one device and through ``make_sharded_rollout`` over an
8-device mesh. Then ``shard_policy`` on a (data=4, fsdp=2) mesh with FSDP-split params replays
the observations the one-device rollout recorded and must choose its actions. Asserted:
identical successes, lengths and recorded frames, final physics state and actions equal to
1e-5, one episode per device, the FSDP layout rule, one compile for three steps.

``XLA_FLAGS=--xla_force_host_platform_device_count=8`` must be set before JAX starts, so the
work runs in a subprocess (this file's ``__main__``), bounded in time.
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
TIMEOUT_S = 420


def _numpy_params(cfg, seed):
    """Random params in the model's tree drawn with NumPy (no threefry init compile)."""
    import jax
    import jax.numpy as jnp

    from tempofit_jax.models import pi0

    rng = np.random.default_rng(seed)

    def leaf(path, sds):
        last = str(getattr(path[-1], "key", path[-1]))
        x = rng.normal(size=sds.shape)
        if last == "scale":
            x = 1.0 + 0.1 * x
        elif last == "bias":
            x = 0.1 * x
        elif len(sds.shape) >= 2 and last != "input_embedding":
            x = x / np.sqrt(sds.shape[-2])
        return jnp.asarray(x, sds.dtype)

    return jax.tree_util.tree_map_with_path(leaf, pi0.param_shapes(cfg))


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


def _child(out_path):
    """Runs under 8 forced host devices; writes a JSON of comparisons to ``out_path``."""
    import jax
    import jax.numpy as jnp

    from tempofit_jax import sharding as sh
    from tempofit_jax.config import TempoFitConfig
    from tempofit_jax.envs.rollout import make_rollout
    from tempofit_jax.envs import make_env
    from tempofit_jax.eval.adapter import task_tokenizer
    from tempofit_jax.eval.bundle import make_bundle
    from tempofit_jax.eval.harness import policy_fns
    from tempofit_jax.models import pi0
    from tempofit_jax.train.configs import PI05_SMALL_TEST
    from tempofit_jax.train.normalize import compute_norm_stats
    from tempofit_jax.train.text import SuiteTokenizer

    assert len(jax.devices()) == N_DEV, jax.devices()
    t0 = time.time()
    b = N_DEV
    r = np.random.default_rng(0)
    norm = compute_norm_stats(r.normal(size=(100, 4)) * 0.1, r.uniform(-1, 1, (100, 4)))
    bundle = make_bundle(_numpy_params(PI05_SMALL_TEST, 0), PI05_SMALL_TEST, norm, SuiteTokenizer.load())
    tok = task_tokenizer(bundle.tokenizer.encode, bundle.tokenizer.bos_id, bundle.model.max_token_len,
                         discrete_state=bundle.model.discrete_state_input)
    # the ray-cast renderer compiles for minutes on a loaded CPU: a stand-in camera
    env = make_env(bundle.env_config("stove_toggle", max_steps=6, substeps=4), tokenizer=tok,
                   renderer_factory=lambda mj, cams, h, w, **_: _cheap_render(h))
    tf = TempoFitConfig(capacity=4)
    policy, policy_fn, reset_fn = policy_fns(bundle, tf, 2)
    k = 2  # control steps per policy call: 3 calls, the last two read the memory
    kw = dict(replan_every=k, reset_fn=reset_fn, max_steps=3 * k, record=True, privileged=True)
    k_env, k_pol = jax.random.key(7), jax.random.key(8)
    wipe = jnp.zeros((b,), bool)
    out = {}

    # --- one device (an unsharded jit runs on device 0)
    ref_run = make_rollout(env, policy_fn, b, **kw)
    ref = jax.device_get(ref_run((bundle.params, policy.init_state(b, k_pol), wipe), k_env))

    # --- 8 devices
    mesh = sh.make_mesh(N_DEV)
    pstate0 = policy.init_state(b, k_pol)
    ss = (sh.param_shardings(bundle.params, mesh), sh.episode_shardings(pstate0, mesh, b),
          sh.episode_sharding(mesh, 1))
    run = sh.make_sharded_rollout(env, policy_fn, b, mesh, ss, **kw)
    ps = sh.shard((bundle.params, pstate0, wipe), ss)
    res = run(ps, k_env)
    jax.block_until_ready(res.success)
    out["success_shards"] = [list(s.data.shape) for s in res.success.addressable_shards]
    out["success_devices"] = len(res.success.sharding.device_set)
    out["mem_k_shard"] = list(res.policy_state[1].memory.k.addressable_shards[0].data.shape)
    res = jax.device_get(res)
    out["success_equal"] = bool(np.array_equal(ref.success, res.success))
    out["length_equal"] = bool(np.array_equal(ref.length, res.length))
    out["length"] = np.asarray(res.length).tolist()
    out["frames_equal"] = all(np.array_equal(ref.frames[c], res.frames[c]) for c in ref.frames)
    out["qpos_maxdiff"] = float(np.abs(ref.final_state.data.qpos - res.final_state.data.qpos).max())
    out["actions_maxdiff"] = float(np.abs(ref.actions - res.actions).max())
    out["actions_spread"] = float(np.abs(ref.actions[:, 1:] - ref.actions[:, :1]).max())
    out["memory_k_maxdiff"] = float(np.abs(ref.policy_state[1].memory.k - res.policy_state[1].memory.k).max())
    out["rollout_s"] = time.time() - t0

    # --- the policy step alone, params FSDP-split over a (4, 2) mesh, replaying the observations
    # the one-device rollout recorded: it must choose that rollout's actions
    mesh2 = sh.make_mesh(N_DEV, fsdp=2)
    sp = sh.shard_policy(policy, bundle.params, mesh2, b, min_fsdp_size=256)
    n_split = sum(s.spec != () and any(a is not None for a in s.spec)
                  for s in jax.tree.leaves(sp.params_shardings, is_leaf=lambda x: isinstance(x, sh.NamedSharding)))
    out["fsdp_split_leaves"] = int(n_split)
    out["fsdp_layout"] = [[list(x.shape), [a if a is None else str(a) for a in s.spec]]
                          for x, s in zip(jax.tree.leaves(bundle.params), jax.tree.leaves(
                              sp.params_shardings, is_leaf=lambda x: isinstance(x, sh.NamedSharding)))]
    params2 = sh.shard(bundle.params, sp.params_shardings)
    st = sp.init_state(k_pol)
    diffs = []
    for call in range(3):
        t = call * k
        instr = ref.info["instruction"][t]
        obs = {"images": {c: v[t] for c, v in ref.frames.items()}, "proprio": ref.proprio[t],
               "tokens": env.token_table[instr], "token_mask": env.mask_table[instr]}
        a_sh, st = sp.step(params2, st, bundle.adapter.env_observation(obs))
        chunk = np.asarray(bundle.adapter.actions_to_env(jax.device_get(a_sh)))[:, :k]  # [B,k,4]
        diffs.append(float(np.abs(chunk - np.swapaxes(ref.actions[t:t + k], 0, 1)).max()))
    out["step_maxdiff"] = max(diffs)
    out["step_compiles"] = sp.step._cache_size()
    out["step_out_devices"] = len(a_sh.sharding.device_set)
    out["total_s"] = time.time() - t0
    tmp = out_path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(out, f)
    os.replace(tmp, out_path)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("shard") / "report.json")
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={N_DEV}").strip()
    env["JAX_PLATFORMS"] = "cpu"
    proc = subprocess.run([sys.executable, __file__, path], env=env, capture_output=True, text=True,
                          timeout=TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr[-4000:]
    with open(path) as f:
        return json.load(f)


def test_sharded_rollout_gives_the_same_episodes(report):
    assert report["success_equal"] and report["length_equal"] and report["frames_equal"]
    assert report["length"] == [6] * N_DEV
    assert report["qpos_maxdiff"] <= 1e-5
    assert report["actions_maxdiff"] <= 1e-5
    assert report["actions_spread"] > 1e-3  # the episodes really differ (not a constant policy)
    assert report["memory_k_maxdiff"] <= 1e-4


def test_sharded_rollout_splits_the_episodes(report):
    assert report["success_devices"] == N_DEV
    assert report["success_shards"] == [[1]] * N_DEV
    assert report["mem_k_shard"][1] == 1  # KVMemory k [M,B,C,S,K,H]: one episode per device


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


def test_fsdp_policy_step_matches_one_device(report):
    assert report["fsdp_split_leaves"] > 0
    for shape, spec in report["fsdp_layout"]:
        axis = _expected_fsdp_axis(shape)
        got = [i for i, a in enumerate(spec) if a is not None]
        assert got == ([] if axis is None else [axis]), (shape, spec)
        assert all(spec[i] == "fsdp" for i in got)
    assert report["step_maxdiff"] <= 1e-5
    assert report["step_compiles"] == 1  # three calls, one compile
    assert report["step_out_devices"] == N_DEV


if __name__ == "__main__":
    _child(sys.argv[1])
