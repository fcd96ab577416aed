"""The evaluation harness on the real suite envs with a tiny random-weight policy.

One env (stove_toggle, 32 px, 10 control steps = 2 policy calls), two episodes, three compiled
rollouts shared through one ``RunnerCache``. Checks: the memoryless twin (TempoFit rollout with
wiped memory) acts exactly like ``make_policy(MEMORYLESS)``; TempoFit with history acts
differently after the first call; the same seeds give the same episodes and other seeds other
ones; the demo and the evaluate CLI write their outputs.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from tempofit_jax.config import MEMORYLESS, TempoFitConfig
from tempofit_jax.eval.bundle import make_bundle
from tempofit_jax.eval.cli import EvaluateArgs
from tempofit_jax.eval.cli import run as cli_run
from tempofit_jax.eval.demo import DemoArgs, run_demo
from tempofit_jax.eval.harness import EvalConfig, RunnerCache, evaluate
from tempofit_jax.models.pi0 import init_params
from tempofit_jax.train.configs import PI05_SMALL_TEST
from tempofit_jax.train.normalize import compute_norm_stats
from tempofit_jax.train.text import SuiteTokenizer

TASK = "stove_toggle"
CFG = EvalConfig(tasks=(TASK,), episodes=2, batch=2, max_steps=10, num_flow_steps=2)
TF = TempoFitConfig()  # the paper default: for depth 4, layer 1, C = 8 (also the CLI's "tempofit" row)


@pytest.fixture(scope="module")
def bundle():
    rng = np.random.default_rng(0)
    norm = compute_norm_stats(rng.normal(size=(100, 4)) * 0.1, rng.uniform(-1, 1, (100, 4)))
    params = init_params(PI05_SMALL_TEST, jax.random.key(0))
    return make_bundle(params, PI05_SMALL_TEST, norm, SuiteTokenizer.load())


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


def test_wiped_memory_is_the_memoryless_policy(bundle, env, cache):
    ml, frames_ml = _recorded_actions(cache.get(bundle, env, MEMORYLESS, CFG), False)
    tf_runner = cache.get(bundle, env, TF, CFG)
    wiped, _ = _recorded_actions(tf_runner, True)
    full, _ = _recorded_actions(tf_runner, False)
    np.testing.assert_allclose(wiped, ml, atol=1e-5)
    k = CFG.replan_every  # first chunk: empty memory, identical; then history changes the actions
    np.testing.assert_allclose(full[:k], ml[:k], atol=1e-5)
    assert np.abs(full[k:] - ml[k:]).max() > 1e-4
    assert np.all(np.abs(ml) <= 1.0)
    _, frames_other = _recorded_actions(tf_runner, True, seed=CFG.seed + 1)
    assert np.abs(frames_other[0].astype(int) - frames_ml[0].astype(int)).max() > 0  # other seeds, other scenes


def test_same_seeds_same_episodes_and_recording(bundle, env, cache):
    r = cache.get(bundle, env, TF, CFG)
    a, _ = r.run(seed=CFG.seed)
    b, frames = r.run(seed=CFG.seed, record_episode=1)
    assert a == b and a.n == 2 and all(1 <= l <= 10 for l in a.length)
    assert set(frames) == {"base", "wrist"}
    assert frames["base"].shape == (a.length[1], 32, 32, 3) and frames["base"].dtype == np.uint8


def test_evaluate_demo_and_cli(bundle, env, cache, tmp_path):
    n_compiled = len(cache)
    res = evaluate(bundle, {"memoryless": MEMORYLESS, "tf": TF}, CFG, envs={TASK: env}, runners=cache)
    assert list(res) == ["memoryless", "tf"] and res["tf"][TASK].n == 2
    args = DemoArgs(out_dir=tmp_path / "demo", tasks=(TASK,), episodes=2, batch=2, progress=False)
    out = run_demo(bundle, args, tempofit=TF, envs={TASK: env}, echo=lambda s: None, eval_config=CFG,
                   runners=cache)
    assert out["memoryless"][TASK] == res["memoryless"][TASK] and out["tempofit"][TASK] == res["tf"][TASK]
    for f in ("table.md", "results.json", "success.png", "episode.gif"):
        assert (tmp_path / "demo" / f).stat().st_size > 0
    assert json.loads((tmp_path / "demo" / "results.json").read_text())["meta"]["episodes_per_task"] == 2
    printed = []
    cli_args = EvaluateArgs(out_dir=tmp_path / "cli", variants=("memoryless", "tempofit"), tasks=(TASK,),
                            episodes=2, batch=2, max_steps=10, num_flow_steps=2, progress=False, pack=False)
    # the CLI's rows are the same configs: no new compile, the same outcomes
    cli_res, _ = cli_run(cli_args, bundle=bundle, envs={TASK: env}, echo=printed.append, runners=cache)
    assert "| stove_toggle |" in printed[0] and (tmp_path / "cli" / "success.png").exists()
    assert cli_res["memoryless"][TASK] == res["memoryless"][TASK] and cli_res["tempofit"][TASK] == res["tf"][TASK]
    assert "Markovian control" not in printed[0]  # the control task was not run
    assert len(cache) == n_compiled


def test_precompiled_rollouts_give_the_same_results(bundle, env, cache):
    """Compiling the (variant, task) rollouts up front, in threads, changes nothing but when
    they compile: same successes and lengths as the lazily compiled ones, and the executables
    are reused (no second compile through the cache)."""
    variants = {"memoryless": MEMORYLESS, "tempofit": TF}
    lazy = evaluate(bundle, variants, CFG, envs={TASK: env}, runners=cache)  # compiled on first use
    pre_cache = RunnerCache()
    partial = []
    pre = evaluate(bundle, variants, CFG, envs={TASK: env}, runners=pre_cache, compile_workers=2,
                   on_task=partial.append)
    assert pre == lazy and partial == [pre]  # one task: one partial report, the whole result
    assert len(pre_cache) == 1  # memoryless shares the tempofit rollout
    for r in pre_cache._runners.values():
        assert not hasattr(r._runs[False], "lower")  # an executable, not a jit wrapper


def test_frame_stacking_variant(bundle, env, cache):
    """``FrameStacking(k)`` runs the frozen policy on its last k frames: at the first call the
    past frames are masked, so it acts as the memoryless policy (to rounding: the masked camera
    tokens only change reduction lengths); from the second call on it sees frame t-1 and acts
    differently. It gets its own rollout, never the memoryless twin of a TempoFit one."""
    from tempofit_jax.eval.variants import FrameStacking, describe

    ml, _ = _recorded_actions(cache.get(bundle, env, MEMORYLESS, CFG), False)
    fs_runner = cache.get(bundle, env, FrameStacking(2), CFG)
    assert fs_runner.policy.frame_stack == 2 and not fs_runner.policy.tempofit.enabled
    fs, _ = _recorded_actions(fs_runner, False)
    k = CFG.replan_every
    np.testing.assert_allclose(fs[:k], ml[:k], atol=1e-4)
    assert np.abs(fs[k:] - ml[k:]).max() > 1e-3
    res = evaluate(bundle, {"memoryless": MEMORYLESS, "tf": TF, "fs2": FrameStacking(2)}, CFG,
                   envs={TASK: env}, runners=cache)
    assert res["fs2"][TASK] == fs_runner.run(seed=CFG.seed)[0]
    assert "frame stacking" in describe(FrameStacking(2), 4)
    with pytest.raises(ValueError, match="k must be >= 2"):
        FrameStacking(1)


def test_packed_rows_match_their_variant_run_alone(bundle, env, cache):
    """A packed batch (variants as rows of one superset rollout) reproduces each variant's own
    rollout with per-episode seeds: same env trajectory for the same episode, whatever the
    neighbours or the row order; ``evaluate(pack=True)`` runs on that one rollout."""
    import dataclasses as dc

    from tempofit_jax.eval.harness import packed_episode_keys, split_packable

    variants = {"memoryless": MEMORYLESS, "tempofit": TF, "C4": TempoFitConfig(capacity=4),
                "beta0": TempoFitConfig(beta=0.0)}
    sup, packed, rest = split_packable({**variants, "qk": TempoFitConfig(retrieval="qk")}, bundle.model.depth)
    assert packed == list(variants) and rest == ["qk"] and sup.capacity == 8
    cfg = dc.replace(CFG, per_episode_seeds=True, batch=4)
    pr = cache.get_packed(bundle, env, sup, cfg)
    qpos = np.asarray(pr.rollout([(MEMORYLESS, 0), (TF, 1), (variants["C4"], 0), (MEMORYLESS, 1)]).final_state.data.qpos)
    swapped = np.asarray(pr.rollout([(TF, 1), (MEMORYLESS, 0)]).final_state.data.qpos)  # padded, reordered
    np.testing.assert_allclose(swapped[0], qpos[1], atol=1e-6)
    np.testing.assert_allclose(swapped[1], qpos[0], atol=1e-6)
    # the tempofit rollout alone, per-episode seeds; its memoryless twin (wiped memory) too
    tr = cache.get(bundle, env, TF, dc.replace(CFG, per_episode_seeds=True))
    keys, k_pol = packed_episode_keys(CFG.seed, TASK, 2)
    alone = {}
    for name, wipe in (("memoryless", True), ("tempofit", False)):
        ps = (bundle.params, tr.policy.init_state(2, k_pol, episode_id=np.arange(2)), jax.numpy.full((2,), wipe))
        alone[name] = np.asarray(tr._run_fn(False)(ps, keys).final_state.data.qpos)
    np.testing.assert_allclose(qpos[0], alone["memoryless"][0], atol=1e-5)
    np.testing.assert_allclose(qpos[3], alone["memoryless"][1], atol=1e-5)
    np.testing.assert_allclose(qpos[1], alone["tempofit"][1], atol=1e-5)
    assert np.abs(alone["tempofit"][1] - alone["memoryless"][1]).max() > 1e-4  # the variants differ
    n_compiled = len(cache)
    res = evaluate(bundle, variants, dc.replace(CFG, batch=4), envs={TASK: env}, pack=True, runners=cache)
    direct = pr.run(variants)
    assert len(cache) == n_compiled and {n: r[TASK] for n, r in res.items()} == direct
