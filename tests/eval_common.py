"""Shared by the evaluation-harness test modules: one tiny random-weight policy bundle on the
real ``stove_toggle`` env (32 px, 10 control steps = 2 policy calls), two episodes. The
fixtures are module-scoped: each test module that imports them builds (and compiles) its own."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from tempofit_jax.config import TempoFitConfig
from tempofit_jax.eval.bundle import make_bundle
from tempofit_jax.eval.harness import EvalConfig, RunnerCache
from tempofit_jax.models.pi0 import init_params
from tempofit_jax.train.configs import PI05_SMALL_TEST
from tempofit_jax.train.normalize import compute_norm_stats
from tempofit_jax.train.text import SuiteTokenizer

TASK = "stove_toggle"
CFG = EvalConfig(tasks=(TASK,), episodes=2, batch=2, max_steps=10, num_flow_steps=2, replan_every=5)
TF = TempoFitConfig()  # the paper default: for depth 4, layer 1, C = 8 (also the CLI's "tempofit" row)


def _tiny_bundle(rng):
    norm = compute_norm_stats(rng.normal(size=(100, 4)) * 0.1, rng.uniform(-1, 1, (100, 4)))
    params = init_params(PI05_SMALL_TEST, jax.random.key(0))
    return make_bundle(params, PI05_SMALL_TEST, norm, SuiteTokenizer.load())


@pytest.fixture(scope="module")
def bundle():
    return _tiny_bundle(np.random.default_rng(0))


def tiny_bundle_and_episodes(lengths, prompt: str):
    """The tiny random-weight bundle and random episodes of ``lengths`` frames (uint8 images,
    states and actions in [-1, 1], the ``prompt``'s tokens), as device ``FrameData``: input for
    the replaying probes (``eval.alias_probe``, ``eval.choice_probe``)."""
    import jax.numpy as jnp

    from tempofit_jax.train.data import make_frame_data

    rng = np.random.default_rng(0)
    b = _tiny_bundle(rng)
    m = PI05_SMALL_TEST
    n = sum(lengths)
    tok = np.asarray(b.tokenizer.encode(prompt))[:m.max_token_len]
    tokens = np.zeros((n, m.max_token_len), np.int32)
    tokens[:, :tok.size] = tok
    mask = np.zeros_like(tokens, bool)
    mask[:, :tok.size] = True
    size = m.siglip.image_size
    data = make_frame_data(
        {c: rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8) for c in m.camera_names},
        state=rng.uniform(-1, 1, (n, 4)).astype(np.float32), actions=rng.uniform(-1, 1, (n, 4)).astype(np.float32),
        tokens=tokens, token_mask=mask, episode_id=np.repeat(np.arange(len(lengths)), lengths),
        task=np.zeros(n, np.int32))
    return b, jax.tree.map(jnp.asarray, data)


@pytest.fixture(scope="module")
def env(bundle):
    return bundle.make_env(TASK)


@pytest.fixture(scope="module")
def cache():
    return RunnerCache()


def _recorded_actions(runner, wipe, seed=CFG.seed):
    """Actions [T,B,4] of the seeded batch (the recording rollout of ``runner``)."""
    from tempofit_jax.eval.harness import episode_keys

    (k_env, k_pol), = episode_keys(seed, TASK, 1)
    ps = (runner.bundle.params, runner.policy.init_state(2, k_pol), jax.numpy.full((2,), wipe))
    r = runner._run_fn(True)(ps, k_env)
    return np.asarray(r.actions), np.asarray(r.frames["base"])


