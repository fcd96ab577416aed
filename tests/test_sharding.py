"""In-process checks of ``tempofit_jax.sharding`` (one CPU device here; the 8-device identity
runs in ``test_sharding_identity.py``): multi-host decision table, mesh validation, episode
layouts of PolicyState / KVMemory / env-style trees, and errors that name the field."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tempofit_jax import sharding as sh
from tempofit_jax.config import TempoFitConfig, get_model_config
from tempofit_jax.policy import make_policy

EP = sh.EPISODE_AXES


# ------------------------------------------------------------------ multi-host decision


@pytest.mark.parametrize("environ, expect", [
    ({}, None),
    ({"SLURM_NTASKS": "1"}, None),
    ({"SLURM_NTASKS": "4"}, {}),
    ({"OMPI_COMM_WORLD_SIZE": "2"}, {}),
    ({"JAX_COORDINATOR_ADDRESS": "h0:1234", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"},
     {"coordinator_address": "h0:1234", "num_processes": 2, "process_id": 1}),
    ({"JAX_COORDINATOR_ADDRESS": "h0:1234", "JAX_NUM_PROCESSES": "1", "JAX_PROCESS_ID": "0"}, None),
])
def test_distributed_plan_from_environment(environ, expect):
    assert sh.distributed_plan(environ=environ).kwargs == expect


def test_explicit_arguments_win_and_initialize_is_called_only_when_multi_host():
    calls = []
    plan = sh.initialize_distributed("c:1", 3, 2, environ={"SLURM_NTASKS": "8"}, initialize=lambda **k: calls.append(k))
    assert plan.source == "arguments" and calls == [{"coordinator_address": "c:1", "num_processes": 3, "process_id": 2}]
    plan = sh.initialize_distributed(environ={}, initialize=lambda **k: calls.append(k))
    assert plan.kwargs is None and len(calls) == 1  # single process: a no-op
    sh.initialize_distributed(environ={"SLURM_NTASKS": "2"}, initialize=lambda **k: calls.append(k))
    assert calls[-1] == {}  # auto-detection by jax.distributed.initialize()


@pytest.mark.parametrize("kw, environ, needle", [
    ({"coordinator_address": "c:1"}, {}, "missing ['num_processes', 'process_id']"),
    ({"coordinator_address": "c:1", "num_processes": 2, "process_id": 2}, {}, "0 <= process_id < num_processes"),
    ({}, {"JAX_COORDINATOR_ADDRESS": "c:1", "JAX_NUM_PROCESSES": "two", "JAX_PROCESS_ID": "0"}, "JAX_NUM_PROCESSES"),
    ({}, {"JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "0"}, "missing ['coordinator_address']"),
    ({}, {"SLURM_NTASKS": "x"}, "SLURM_NTASKS"),
])
def test_distributed_plan_errors_name_the_value(kw, environ, needle):
    with pytest.raises(ValueError) as e:
        sh.distributed_plan(**kw, environ=environ)
    assert needle in str(e.value)


# ------------------------------------------------------------------ mesh


def test_mesh_shape_and_errors():
    m = sh.make_mesh()
    assert m.axis_names == (sh.DATA, sh.FSDP) and m.size == len(jax.devices()) and m.shape[sh.FSDP] == 1
    assert sh.make_mesh(1).devices.tolist() == [[jax.devices()[0]]]
    with pytest.raises(ValueError, match=r"devices must be in \[1, "):
        sh.make_mesh(len(jax.devices()) + 1)
    with pytest.raises(ValueError, match="fsdp must be a positive int dividing the device count 1"):
        sh.make_mesh(1, fsdp=2)
    with pytest.raises(ValueError, match="empty"):
        sh.make_mesh([])


# ------------------------------------------------------------------ layouts


@pytest.fixture(scope="module")
def mesh():
    return sh.make_mesh(1)


def _spec(s):
    return tuple(s.spec)


def test_policy_state_layout(mesh):
    cfg = get_model_config("pi05_tiny")
    for frame_stack, tf in ((1, TempoFitConfig(capacity=3)), (3, TempoFitConfig(enabled=False))):
        policy = make_policy(cfg, tf, frame_stack=frame_stack)
        b = 4
        state = jax.eval_shape(lambda k: policy.init_state(b, k), jax.random.key(0))
        shard = sh.episode_shardings(state, mesh, b)
        assert _spec(shard.rng) == ()  # the one PRNG key of the batch is replicated
        if state.memory is not None:
            m = shard.memory
            assert _spec(m.k) == (None, EP, None, None, None, None) == _spec(m.v)  # [M,B,C,S,K,H]
            assert _spec(m.tau) == (EP, None) and _spec(m.t) == (EP,) and _spec(m.token_valid) == (EP, None, None)
        if state.frames is not None:
            for c in cfg.camera_names:
                assert _spec(shard.frames.images[c]) == (EP, None, None, None, None)
                assert _spec(shard.frames.masks[c]) == (EP, None)
        # the layout is usable: placing a real state keeps its values
        real = policy.init_state(b, jax.random.key(0))
        placed = sh.shard(real, shard)
        for x, y in zip(jax.tree.leaves(real), jax.tree.leaves(placed)):
            if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
                x, y = jax.random.key_data(x), jax.random.key_data(y)
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_env_tree_layout_and_bad_leaf_named(mesh):
    tree = {"obs": {"images": {"base": jnp.zeros((2, 8, 8, 3), jnp.uint8)}, "proprio": jnp.zeros((2, 4))},
            "done": jnp.zeros((2,), bool), "step_size": jnp.float32(0.1)}
    s = sh.episode_shardings(tree, mesh, 2)
    assert _spec(s["obs"]["images"]["base"]) == (EP, None, None, None) and _spec(s["step_size"]) == ()
    rec = sh.episode_shardings({"frames": jnp.zeros((6, 2, 3))}, mesh, 2, axis=1)
    assert _spec(rec["frames"]) == (None, EP, None)
    with pytest.raises(ValueError) as e:
        sh.episode_shardings({"obs": {"proprio": jnp.zeros((3, 4))}}, mesh, 2)
    msg = str(e.value)
    assert "['obs']['proprio']" in msg and "(3, 4)" in msg and "B=2" in msg


def test_param_shardings_replicated_without_fsdp_axis(mesh):
    params = {"w": jnp.zeros((512, 256)), "b": jnp.zeros((3,))}
    s = sh.param_shardings(params, mesh, min_size=1)
    assert _spec(s["w"]) == () and _spec(s["b"]) == ()


def test_batch_must_divide_the_mesh():
    m = sh.make_mesh(1)
    sh.check_divisible("x", 5, m)  # one device: any batch
    fake = type("M", (), {"size": 4, "shape": {"data": 4, "fsdp": 1}})()
    msg = r"episode batch \(6\) must be a multiple of the number of devices in the mesh \(4"
    with pytest.raises(ValueError, match=msg):
        sh.check_divisible("make_sharded_rollout", 6, fake)
