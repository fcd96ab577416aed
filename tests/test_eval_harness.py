"""The evaluation harness on the real suite envs with a tiny random-weight policy.

One env (stove_toggle, 32 px, 10 control steps = 2 policy calls), two episodes, three compiled
rollouts shared through one ``RunnerCache``. Checks: the memoryless twin (TempoFit rollout with
wiped memory) acts exactly like ``make_policy(MEMORYLESS)``; TempoFit with history acts
differently after the first call; the same seeds give the same episodes and other seeds other
ones; the demo and the evaluate CLI write their outputs.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

from eval_common import CFG, TASK, TF, _recorded_actions, bundle, cache, env  # noqa: F401 (fixtures)
from tempofit_jax.config import MEMORYLESS, TempoFitConfig
from tempofit_jax.eval.cli import EvaluateArgs
from tempofit_jax.eval.cli import run as cli_run
from tempofit_jax.eval.demo import DemoArgs, run_demo
from tempofit_jax.eval.harness import EvalConfig, RunnerCache, evaluate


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
    # every episode's frames from one run: the same outcomes, episode e's frames as if recorded alone
    c, every = r.run(seed=CFG.seed, record_all=True)
    assert c == a and len(every) == a.n
    for e in range(a.n):
        alone = frames if e == 1 else r.run(seed=CFG.seed, record_episode=e)[1]
        assert set(every[e]) == set(alone)
        for cam in alone:
            np.testing.assert_array_equal(every[e][cam], alone[cam])
    with pytest.raises(ValueError, match="record_episode or record_all, not both"):
        r.run(seed=CFG.seed, record_episode=0, record_all=True)


def test_evaluate_demo_and_cli(bundle, env, cache, tmp_path, monkeypatch):
    res = evaluate(bundle, {"memoryless": MEMORYLESS, "tf": TF}, CFG, envs={TASK: env}, runners=cache)
    n_compiled = len(cache)  # the rollouts the demo and the CLI below must reuse
    assert list(res) == ["memoryless", "tf"] and res["tf"][TASK].n == 2
    args = DemoArgs(out_dir=tmp_path / "demo", tasks=(TASK,), episodes=2, batch=2, progress=False)
    import tempofit_jax.eval.demo as demo_mod
    from tempofit_jax.eval.harness import TaskRunner
    clips, calls = [], []
    real_run, real_gif = TaskRunner.run, demo_mod.write_comparison_gif
    import threading
    both_in_flight = threading.Barrier(2, timeout=300)  # broken unless a task's two runs overlap

    def counted_run(self, **kw):
        calls.append((threading.get_ident(), kw))
        if args_now.concurrent_variants:
            both_in_flight.wait()
        return real_run(self, **kw)

    monkeypatch.setattr(TaskRunner, "run", counted_run)
    monkeypatch.setattr(demo_mod, "write_comparison_gif", lambda c, path: clips.append(c) or real_gif(c, path))
    args_now = args
    out = run_demo(bundle, args, tempofit=TF, envs={TASK: env}, echo=lambda s: None, eval_config=CFG,
                   runners=cache)
    # one after the other (one thread): the same outcomes
    args_now = dataclasses.replace(args, out_dir=tmp_path / "demo_seq", concurrent_variants=False, gif=False)
    seq = run_demo(bundle, args_now, tempofit=TF, envs={TASK: env}, echo=lambda s: None, eval_config=CFG,
                   runners=cache)
    monkeypatch.undo()
    assert seq == out and len({t for t, _ in calls[2:]}) == 1 and len({t for t, _ in calls[:2]}) == 2
    assert not any(kw["record_all"] for _, kw in calls[2:])
    calls = [kw for _, kw in calls[:2]]
    assert out["memoryless"][TASK] == res["memoryless"][TASK] and out["tempofit"][TASK] == res["tf"][TASK]
    # the GIF's frames are the evaluation's own: two runs per task, none for the GIF; its clips are
    # the picked episode (the first that only TempoFit solves, else the first ambiguous task's
    # episode 0) as recorded alone
    from tempofit_jax.eval.gif import first_disagreement
    assert len(calls) == 2 and all(kw["record_all"] for kw in calls)
    ml_r, tf_r = out["memoryless"][TASK], out["tempofit"][TASK]
    e = first_disagreement(ml_r.success, tf_r.success, ml_r.decision, tf_r.decision) or 0
    r = cache.get(bundle, env, TF, CFG)
    (gif,) = clips
    for (label, got), wipe in zip(gif.items(), (True, False)):
        name = "memoryless" if wipe else "tempofit"
        assert label == f"{name} {'OK' if out[name][TASK].success[e] else 'FAIL'}"
        ref_res, ref = r.run(wipe=wipe, seed=CFG.seed, record_episode=e)
        for cam in ref:
            np.testing.assert_array_equal(got[cam], ref[cam])
        # replay: the same episode from its batch alone (the CLI's GIF), same outcome and frames
        ok, length, frames = r.replay(e, wipe=wipe, seed=CFG.seed)
        assert (ok, length) == (bool(ref_res.success[e]), int(ref_res.length[e])) and set(frames) == set(ref)
        for cam in ref:
            np.testing.assert_array_equal(frames[cam], ref[cam])
    for bad in (-1, CFG.episodes, 1.0, True):
        with pytest.raises(ValueError, match=r"TaskRunner.replay: episode must be an int in \[0, 2\)"):
            r.replay(bad)
    for f in ("table.md", "results.json", "success.png", "episode.gif"):
        assert (tmp_path / "demo" / f).stat().st_size > 0
    assert json.loads((tmp_path / "demo" / "results.json").read_text())["meta"]["episodes_per_task"] == 2
    printed = []
    cli_args = EvaluateArgs(out_dir=tmp_path / "cli", variants=("memoryless", "tempofit"), tasks=(TASK,),
                            episodes=2, batch=2, max_steps=10, num_flow_steps=2, replan_every=CFG.replan_every,
                            progress=False, pack=False, deterministic=False)  # this process has computed
    # the CLI's rows are the same configs: no new compile, the same outcomes
    (tmp_path / "mem").mkdir()  # --save-memory: the row's config and its measured evidence, after the run
    cli_res, _ = cli_run(dataclasses.replace(cli_args, gif=True, save_memory="tempofit", save_memory_dir=tmp_path / "mem"),
                         bundle=bundle, envs={TASK: env}, echo=printed.append, runners=cache)
    from tempofit_jax.eval.bundle_memory import load_memory_config
    assert load_memory_config(tmp_path / "mem") == TF
    evidence = json.loads((tmp_path / "mem" / "memory.json").read_text())["evidence"]
    k_tf, k_ml = sum(cli_res["tempofit"][TASK].success), sum(cli_res["memoryless"][TASK].success)
    assert f"row 'tempofit': {TASK} {k_tf}/2 vs memoryless {k_ml} (" in evidence and "from the start" in evidence
    assert any(p.startswith(f"memory: wrote {tmp_path / 'mem' / 'memory.json'}") for p in printed)
    assert "| stove_toggle |" in printed[0] and (tmp_path / "cli" / "success.png").exists()
    # --gif: the file when an episode only TempoFit solved, else a line that says none was written
    ml_r, tf_r = cli_res["memoryless"][TASK], cli_res["tempofit"][TASK]
    if first_disagreement(ml_r.success, tf_r.success, ml_r.decision, tf_r.decision) is None:
        assert not (tmp_path / "cli" / "episode.gif").exists()
        assert any(p.startswith("GIF: none written: no test episode that only `tempofit` solved") for p in printed)
    else:
        assert (tmp_path / "cli" / "episode.gif").stat().st_size > 0
    assert cli_res["memoryless"][TASK] == res["memoryless"][TASK] and cli_res["tempofit"][TASK] == res["tf"][TASK]
    assert "Markovian control" not in printed[0]  # the control task was not run
    meta = json.loads((tmp_path / "cli" / "results.json").read_text())["meta"]
    assert meta["max_steps"] == {TASK: 10} and meta["eval_config"]["replan_every"] == CFG.replan_every
    env_meta = meta["environment"]  # where it ran: what tells two runs' rounding apart
    assert (env_meta["jax"], env_meta["backend"], env_meta["device_count"]) == (
        jax.__version__, jax.default_backend(), len(jax.devices()))
    assert env_meta["deterministic"] is False and "commit" in env_meta
    with pytest.raises(RuntimeError, match=r"EvaluateArgs.deterministic: a JAX backend has already started"):
        cli_run(dataclasses.replace(cli_args, out_dir=tmp_path / "det", deterministic=True), bundle=bundle,
                envs={TASK: env}, echo=printed.append, runners=cache)
    assert not (tmp_path / "det").exists()  # refused before anything is written
    assert len(cache) == n_compiled
    horizon = bundle.model.action_horizon
    for bad in (0, horizon + 1):  # refused before anything compiles or is written
        with pytest.raises(ValueError, match=rf"replan_every must be in \[1, {horizon}\].*got {bad}"):
            cli_run(dataclasses.replace(cli_args, out_dir=tmp_path / "bad", replan_every=bad), bundle=bundle,
                    envs={TASK: env}, echo=printed.append, runners=cache)
    with pytest.raises(ValueError, match="EvaluateArgs.run_workers must be an int >= 1, got 0"):
        cli_run(dataclasses.replace(cli_args, out_dir=tmp_path / "bad", run_workers=0), bundle=bundle,
                envs={TASK: env}, echo=printed.append, runners=cache)
    with pytest.raises(ValueError, match=r"EvalConfig.noise_scale: expected a finite float in \[0, 1000\], got -1"):
        cli_run(dataclasses.replace(cli_args, out_dir=tmp_path / "bad", noise_scale=-1.0), bundle=bundle,
                envs={TASK: env}, echo=printed.append, runners=cache)
    with pytest.raises(ValueError, match="EvalConfig.temporal_ensemble=0.1 needs replan_every=1.*got replan_every=2"):
        cli_run(dataclasses.replace(cli_args, out_dir=tmp_path / "bad", temporal_ensemble=0.1, replan_every=2),
                bundle=bundle, envs={TASK: env}, echo=printed.append, runners=cache)
    assert not (tmp_path / "bad").exists()
    ens = EvalConfig(replan_every=1, temporal_ensemble=0.1).rollout_kwargs()["ensemble"]
    assert ens is not None and ens.coeff == 0.1 and EvalConfig().rollout_kwargs()["ensemble"] is None
    with pytest.raises(ValueError, match=rf"DemoArgs.replan_every must be in \[1, {horizon}\]"):
        run_demo(bundle, dataclasses.replace(args, out_dir=tmp_path / "bad", replan_every=horizon + 1),
                 envs={TASK: env}, echo=printed.append, runners=cache)
    assert not (tmp_path / "bad").exists() and len(cache) == n_compiled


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


def test_compile_per_task_waves(bundle, env, cache, monkeypatch):
    """``compile_scope="task"`` compiles one wave per task, right before that task runs, and
    gives the results of the all-at-once compile; a bad scope is refused."""
    from tempofit_jax.eval import harness

    variants = {"memoryless": MEMORYLESS, "tempofit": TF}
    cfg = harness.EvalConfig(tasks=(TASK, "button_sequence"), episodes=CFG.episodes, batch=CFG.batch,
                             max_steps=CFG.max_steps, num_flow_steps=CFG.num_flow_steps)
    envs = {TASK: env, "button_sequence": env}  # one compiled env serves both names
    waves, ran = [], []
    real_precompile, real_run = harness.precompile, harness.TaskRunner.run
    monkeypatch.setattr(harness, "precompile", lambda rs, w: (waves.append((len(ran), list(rs))),
                                                              real_precompile(rs, w)))
    monkeypatch.setattr(harness.TaskRunner, "run", lambda self, **kw: (ran.append(self), real_run(self, **kw))[1])
    per_task = evaluate(bundle, variants, cfg, envs=envs, runners=cache, compile_workers=2, compile_scope="task")
    # a wave before the first task's two runs (tempofit, its memoryless twin) and before the second's
    assert [w[0] for w in waves] == [0, 2] and len(ran) == 4
    assert all(len(rs) == 1 for _, rs in waves)  # memoryless shares the tempofit rollout
    waves.clear()
    at_once = evaluate(bundle, variants, cfg, envs=envs, runners=cache, compile_workers=2)
    assert len(waves) == 1 and at_once == per_task
    with pytest.raises(ValueError, match="compile_scope"):
        evaluate(bundle, variants, cfg, envs=envs, runners=cache, compile_scope="tasks")


def test_step_limits_build_longer_episodes(bundle, env):
    """``--max-steps`` / ``--max-steps-scale`` become the envs' own episode limits (a rollout
    budget beyond an env's limit would be cut at it); both at once, a bad scale, or given envs
    with other limits are refused."""
    from tempofit_jax.envs.tasks import TASKS
    from tempofit_jax.eval.cli import step_limits

    tasks = ("stove_toggle", "two_drawers")
    lim = step_limits(EvaluateArgs(tasks=tasks, max_steps_scale=1.5))
    assert lim == {t: {"max_steps": round(1.5 * TASKS[t]().default_max_steps)} for t in tasks}
    assert lim["two_drawers"] == {"max_steps": 450}
    assert step_limits(EvaluateArgs(tasks=tasks, max_steps=77)) == {t: {"max_steps": 77} for t in tasks}
    assert step_limits(EvaluateArgs(tasks=tasks)) == {t: {} for t in tasks}
    with pytest.raises(ValueError, match="not both"):
        step_limits(EvaluateArgs(tasks=tasks, max_steps=10, max_steps_scale=2.0))
    with pytest.raises(ValueError, match="max_steps_scale must be > 0"):
        step_limits(EvaluateArgs(tasks=tasks, max_steps_scale=0.0))
    assert bundle.make_env(TASK, **lim["stove_toggle"]).max_steps == 195
    with pytest.raises(ValueError, match=r"stove_toggle': \(130, 195\)"):
        cli_run(EvaluateArgs(tasks=(TASK,), max_steps_scale=1.5, episodes=1, batch=1, progress=False, deterministic=False),
                bundle=bundle, envs={TASK: env})


def test_one_replanning_protocol_everywhere():
    """The evaluation, the demo, the CLI and the learner-first demos replan at the suite's one
    protocol (``EVAL_REPLAN_EVERY``), so the learner drives the states it is evaluated in."""
    from tempofit_jax.envs.config import EVAL_REPLAN_EVERY
    from tempofit_jax.eval.harness import EvalConfig
    from tempofit_jax.train.configs import DataConfig

    assert (EvalConfig().replan_every == EvaluateArgs().replan_every == DemoArgs().replan_every
            == DataConfig().takeover_replan_every == EVAL_REPLAN_EVERY)


def test_agreement_run_labels_the_evaluations_own_episodes(bundle, env, cache):
    """``eval.agreement``: with the evaluation's reset and noise keys, the policy that drives is
    exactly the evaluation's rollout (no expert action is ever executed), and the labels are
    the expert's (at the reset state, its planner's first action); a run is reproducible."""
    from tempofit_jax.envs.expert import expert_state, make_expert
    from tempofit_jax.envs.tasks import TASKS
    from tempofit_jax.eval.agreement import make_agreement_run
    from tempofit_jax.eval.harness import episode_keys

    runner = cache.get(bundle, env, MEMORYLESS, CFG)
    (k_env, k_pol), = episode_keys(CFG.seed, TASK, 1)
    ps = (bundle.params, runner.policy.init_state(2, k_pol), jax.numpy.zeros((2,), bool))
    ref = jax.device_get(runner._run_fn(True)(ps, k_env))
    go = make_agreement_run(bundle, TASK, 2, replan_every=CFG.replan_every, num_flow_steps=CFG.num_flow_steps,
                            max_steps_scale=CFG.max_steps / TASKS[TASK]().default_max_steps)
    keys = jax.random.split(k_env, 2)  # how the rollout splits one key into the episodes' keys
    r = go(reset_keys=keys, policy_key=k_pol)
    assert r.policy.shape == r.expert.shape == (CFG.max_steps, 2, 4)
    np.testing.assert_array_equal(r.valid, ~np.asarray(ref.done))
    np.testing.assert_allclose(r.policy[r.valid], np.asarray(ref.actions)[r.valid], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(r.length, np.asarray(ref.length))
    efn, _ = make_expert(env, horizon=1, advance=1)
    states = jax.vmap(env.reset)(keys)
    first, _ = efn(expert_state(2), dict(states.obs, info=states.info))
    np.testing.assert_allclose(r.expert[0], np.asarray(first)[:, 0], rtol=0, atol=1e-6)
    assert set(np.unique(r.expert[..., 3][r.valid])) <= {-1.0, 1.0}
    assert np.abs(r.expert[..., :3][r.valid]).max() <= 1.0 + 1e-6
    assert not np.allclose(r.expert[r.valid], r.policy[r.valid])  # random weights: not the expert
    again = go(reset_keys=keys, policy_key=k_pol)
    np.testing.assert_array_equal(again.policy, r.policy)
    np.testing.assert_array_equal(again.expert, r.expert)
    with pytest.raises(ValueError, match="give seed, or"):
        go(7, reset_keys=keys, policy_key=k_pol)
    with pytest.raises(ValueError, match="go together"):
        go(reset_keys=keys)


def test_handover_leads_every_variant_to_the_memory_decision(bundle, env, cache):
    """``EvalConfig.handover``: the expert drives each episode to the task's memory decision
    (stove toggle: the switch pressed, the hand home again), then the policy acts. Packed
    memoryless and TempoFit rows meet it at the same step with the stove on; the step survives
    the JSON round trip."""
    from tempofit_jax.eval.cli import handover_summary
    from tempofit_jax.eval.results import TaskResult

    cfg = dataclasses.replace(CFG, max_steps=40, handover=True)
    res = evaluate(bundle, {"memoryless": MEMORYLESS, "tempofit": TF}, cfg, envs={TASK: env}, pack=True)
    ml, tf = res["memoryless"][TASK], res["tempofit"][TASK]
    assert ml.handover == tf.handover and ml.handed_over == 2
    assert all(20 <= h < 40 for h in ml.handover), ml.handover
    assert min(ml.subgoals) >= env.task.decision_subgoal and min(tf.subgoals) >= env.task.decision_subgoal
    assert len(ml.decision) == len(tf.decision) == 2  # recorded (a random policy rarely commits in 10 steps)
    plain, _ = cache.get(bundle, env, TF, CFG).run()  # the policy acting throughout records no handover
    assert plain.handover == () and plain.handed_over is None
    assert TaskResult.from_json(json.loads(json.dumps(tf.to_json()))) == tf
    assert f"`{TASK}` 2 of 2 at step" in handover_summary(res)


def test_bad_handover_configs_are_refused():
    with pytest.raises(ValueError, match="handover .* does not combine with hold_commit=10"):
        EvalConfig(handover=True, hold_commit=10, replan_every=2)
    with pytest.raises(ValueError, match="EvalConfig.guide_holds"):
        EvalConfig(handover=True, guide_holds="sometimes")
    with pytest.raises(ValueError, match="handover needs the env"):
        EvalConfig(handover=True).rollout_kwargs()
    with pytest.raises(ValueError, match="handover must be a bool"):
        EvalConfig(handover=1)


def test_a_tasks_memory_entry_runs_on_that_task(bundle, env, cache, tmp_path):
    """A bundle whose memory.json says memoryless on this task: the evaluate row `bundle` and
    the main job's TempoFit column run the memoryless policy there, on the compiled rollouts the
    bundle without the entry uses (the file changes no compile)."""
    from tempofit_jax.eval.bundle_memory import TaskMemory

    mb = dataclasses.replace(bundle, memory=TF, memory_evidence="own",
                             memory_tasks={TASK: TaskMemory(None, "memoryless here, measured")})
    res = evaluate(bundle, {"memoryless": MEMORYLESS, "tf": TF}, CFG, envs={TASK: env}, runners=cache)
    cache.get(bundle, env, MEMORYLESS, CFG)  # the memoryless rows alone run this one (the module's first test)
    n = len(cache)
    printed = []
    cli_args = EvaluateArgs(out_dir=tmp_path / "cli", variants=("memoryless", "bundle"), tasks=(TASK,),
                            episodes=2, batch=2, max_steps=10, num_flow_steps=2, replan_every=CFG.replan_every,
                            progress=False, pack=False, deterministic=False)
    got, _ = cli_run(cli_args, bundle=mb, envs={TASK: env}, echo=printed.append, runners=cache)
    assert got["bundle"][TASK] == got["memoryless"][TASK] == res["memoryless"][TASK]
    assert f"- `bundle`: L=1 C=8 β=0.25 kk residual_norm; on `{TASK}` memoryless (memory.json tasks)" in printed[0]
    meta = json.loads((tmp_path / "cli" / "results.json").read_text())["meta"]
    assert meta["variants"]["bundle"]["per_task"][TASK]["enabled"] is False
    assert meta["variants"]["bundle"]["capacity"] == TF.capacity
    args = DemoArgs(out_dir=tmp_path / "demo", tasks=(TASK,), episodes=2, batch=2, progress=False, gif=False,
                    memory="bundle")
    out = run_demo(mb, args, envs={TASK: env}, echo=printed.append, eval_config=CFG, runners=cache)
    assert out["tempofit"][TASK] == out["memoryless"][TASK] == res["memoryless"][TASK]
    assert any(p.startswith("TempoFit column: L=1 C=8") and p.endswith(f"; on {TASK} memoryless (memory.json "
                                                                        f"tasks.{TASK})") for p in printed)
    demo_meta = json.loads((tmp_path / "demo" / "results.json").read_text())["meta"]
    assert demo_meta["tempofit_per_task"][TASK]["enabled"] is False and demo_meta["tempofit_source"] == "bundle"
    assert "memoryless here, measured" in (tmp_path / "demo" / "table.md").read_text()
    # without the entry the same two runs give TempoFit's outcomes in its column
    plain = dataclasses.replace(mb, memory_tasks={})
    out2 = run_demo(plain, dataclasses.replace(args, out_dir=tmp_path / "demo2"), envs={TASK: env},
                    echo=printed.append, eval_config=CFG, runners=cache)
    assert out2["tempofit"][TASK] == res["tf"][TASK] and out2["memoryless"][TASK] == res["memoryless"][TASK]
    # --save-memory memoryless --save-memory-task: the entry, its evidence paired against `bundle`
    from tempofit_jax.eval.bundle_memory import load_memory_record, save_memory_config

    (tmp_path / "mem").mkdir()
    save_memory_config(tmp_path / "mem", TF, "own")
    got, _ = cli_run(dataclasses.replace(cli_args, out_dir=tmp_path / "cli2", save_memory="memoryless",
                                         save_memory_task=TASK, save_memory_dir=tmp_path / "mem"),
                     bundle=plain, envs={TASK: env}, echo=printed.append, runners=cache)
    assert got["bundle"][TASK] == res["tf"][TASK]
    rec = load_memory_record(tmp_path / "mem")
    assert rec.config == TF and rec.evidence == "own" and rec.tasks[TASK].config is None
    k_ml, k_b = sum(res["memoryless"][TASK].success), sum(res["tf"][TASK].success)
    assert rec.tasks[TASK].evidence.startswith(f"scripts/evaluate.py row 'memoryless': {TASK} {k_ml}/2 vs bundle {k_b} (")
    assert printed[-1].startswith(f"memory: wrote {tmp_path / 'mem' / 'memory.json'} tasks.{TASK} (row `memoryless`")
    assert len(cache) == n  # no new compile: the memory record is not part of a rollout
