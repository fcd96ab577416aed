"""Packed evaluation and the frame-stacking variant of the harness (split from
``test_eval_harness.py`` so the two compile-heavy modules run on different test workers).

The frame-stacking test comes last: its memoryless reference is the same program that
``test_eval_harness.py`` compiles first on the other worker, so by then it is a persistent
compilation-cache hit instead of a second compile of it at the same moment."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from eval_common import CFG, TASK, TF, _recorded_actions, bundle, cache, env  # noqa: F401 (fixtures)
from tempofit_jax.config import MEMORYLESS, TempoFitConfig
from tempofit_jax.eval.harness import evaluate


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
    from tempofit_jax.eval.harness import precompile
    with pytest.raises(ValueError, match="record=True needs TaskRunners"):  # a packed rollout does not record
        precompile([pr], 1, record=True)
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
    # the batches at once in threads (8 rows, batch 4: two batches): the same outcomes, progress in order
    seen = []
    assert pr.run(variants, workers=2, progress=lambda done, total: seen.append((done, total))) == direct
    assert seen == [(4, 8), (8, 8)]
    # episode-major rows: three variants in batches of 4 finish episode 0 of all three after the
    # first batch, episode 1 after the second; each prefix is the full run's first n episodes
    three = {n: variants[n] for n in ("memoryless", "tempofit", "C4")}
    prefixes = []
    full3 = pr.run(three, on_prefix=lambda part, n: prefixes.append((n, part)))
    assert full3 == {n: direct[n] for n in three} and [n for n, _ in prefixes] == [1, 2]
    for n, part in prefixes:
        assert part == {v: direct[v].head(n) for v in three}
    with pytest.raises(ValueError, match=r"head: n must be an int in \[1, 2\], got 3"):
        direct["memoryless"].head(3)
    # evaluate's on_batch: the tasks done so far plus the running task's packed prefix
    got = []
    evaluate(bundle, three, dc.replace(CFG, batch=4), envs={TASK: env}, pack=True, superset=sup, runners=cache,
             on_batch=lambda part, done: got.append((done, part)))
    assert len(cache) == n_compiled
    assert [d for d, _ in got] == [{TASK: 1}, {TASK: 2}]
    assert all(part == {v: {TASK: direct[v].head(d[TASK])} for v in three} for d, part in got)
    threaded = evaluate(bundle, variants, dc.replace(CFG, batch=4), envs={TASK: env}, pack=True, runners=cache,
                        run_workers=3)
    assert {n: r[TASK] for n, r in threaded.items()} == direct and len(cache) == n_compiled
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match=rf"PackedTaskRunner.run: workers must be an int >= 1, got {bad!r}"):
            pr.run(variants, workers=bad)
    with pytest.raises(ValueError, match="evaluate: run_workers must be an int >= 1, got 0"):
        evaluate(bundle, variants, CFG, envs={TASK: env}, pack=True, runners=cache, run_workers=0)
    # fewer episodes: the same compile, and episode e is the same episode (a prefix of the results)
    one = evaluate(bundle, variants, dc.replace(CFG, batch=4, episodes=1), envs={TASK: env}, pack=True, runners=cache)
    assert len(cache) == n_compiled
    for n in variants:
        a, b = one[n][TASK], direct[n]
        assert (a.success, a.length, a.subgoals) == (b.success[:1], b.length[:1], b.subgoals[:1])
    with pytest.raises(ValueError, match="episodes must be an int >= 1, got 0"):
        pr.run(variants, episodes=0)
    # per_task: on the task the row "x" runs C4's config instead of its own, as a row of the same
    # rollout: C4's outcomes; the other rows are untouched
    two = {"memoryless": MEMORYLESS, "x": TF}
    over = evaluate(bundle, two, dc.replace(CFG, batch=4), envs={TASK: env}, pack=True, superset=sup,
                    runners=cache, per_task={TASK: {"x": variants["C4"]}})
    assert len(cache) == n_compiled
    assert over["x"][TASK] == direct["C4"] and over["memoryless"][TASK] == direct["memoryless"]
    for bad, match in (({"two_drawers": {"x": TF}}, r"per_task must map tasks of the run \['stove_toggle'\]"),
                       ({TASK: {"y": TF}}, r"unknown variants \{'stove_toggle': \['y'\]\}"),
                       ({TASK: {"x": "C4"}}, r"per_task\['stove_toggle'\]\['x'\] must be a TempoFitConfig, got str")):
        with pytest.raises(ValueError, match=match):
            evaluate(bundle, two, CFG, envs={TASK: env}, pack=True, runners=cache, per_task=bad)


def test_cli_search_packs_every_candidate_into_one_rollout_and_reports_its_choice(bundle, env, cache, tmp_path):
    """``--search`` through the CLI: every candidate and the test-seed rows run on one compiled
    superset; each trial is its config's result on the validation seeds; the choice is the best
    trial of each stage by the graded score (recomputed here from ``search.json``)."""
    import dataclasses as dc
    import json

    from tempofit_jax.eval.cli import EvaluateArgs
    from tempofit_jax.eval.cli import run as cli_run
    from tempofit_jax.eval.harness import VAL_SEED
    from tempofit_jax.eval.results import pooled_subgoal_frac
    from tempofit_jax.eval.search import search_superset

    args = EvaluateArgs(out_dir=tmp_path / "s", variants=("memoryless", "tempofit"), tasks=(TASK,), episodes=2,
                        batch=2, max_steps=10, num_flow_steps=2, replan_every=CFG.replan_every, progress=False,
                        search=True, search_widths=(2,), search_betas=(0.0,), search_capacities=(4,),
                        search_write_every=(1, 2), search_loads=("kv", "v"), custom=("c4b0:capacity=4,beta=0", "w2:capacity=4,write_every=2"),
                        search_episodes=1, search_base="capacity=4,write_every=2", deterministic=False)
    for bad, match in (({"custom": ("tempofit:capacity=4",)}, "the name 'tempofit' .* is already a row"),
                       ({"custom": ("deep:layers=2-9",)}, r"indices \[4, 5, 6, 7, 8, 9\] outside \[0, 4\)"),
                       ({"search_base": "capacity=four"}, "search_base .*capacity expects an integer, got 'four'"),
                       ({"search_base": "enabled=false"}, "search_base.*turns TempoFit off"),
                       ({"search_base": "layers=3-5"}, r"outside \[0, 4\)"),
                       ({"search_episodes": 0}, "search_episodes must be an int >= 1"),
                       ({"search_write_every": (1, 0)}, "write_strides must be ints >= 1"),
                       ({"search_loads": ("v", "v")}, r"search_loads: loads must be distinct values"),
                       ({"search_gate": 1.5}, r"search_gate: gate must be None or a number in \(0, 1\), got 1.5"),
                       ({"search_confirm": True}, r"search_confirm tests .* needs --search and --search-gate ALPHA "
                                                  r"\(got search=True, search_gate=None\)"),
                       ({"search_superset": "all"}, r"search_superset must be one of \('one', 'layers'\), got 'all'"),
                       ({"gif": True, "gif_variant": "hi32v"}, r"gif_variant='hi32v'; the row\(s\) \['hi32v'\] are not"),
                       ({"gif": True, "variants": ("tempofit",)}, r"the row\(s\) \['memoryless'\] are not in this run"),
                       ({"gif": True, "gif_variant": "memoryless"}, "gif_variant='memoryless' has no memory"),
                       ({"gif": True, "variants": ("memoryless", "framestack_2"), "gif_variant": "framestack_2"},
                        "is frame stacking")):
        with pytest.raises(ValueError, match=match):  # refused before anything compiles or is written
            cli_run(dc.replace(args, out_dir=tmp_path / "bad", **bad), bundle=bundle, envs={TASK: env},
                    echo=print, runners=cache)
    assert not (tmp_path / "bad").exists()
    n_before = len(cache)
    printed = []
    res, sr = cli_run(args, bundle=bundle, envs={TASK: env}, echo=printed.append, runners=cache)
    assert len(cache) == n_before + 1  # one superset rollout for the search and the test rows (strides too)
    assert list(res) == ["memoryless", "tempofit", "c4b0", "w2", "searched"] and "score: subgoals" in printed[0]
    meta = json.loads((tmp_path / "s" / "results.json").read_text())["meta"]["variants"]["c4b0"]
    assert (meta["capacity"], meta["beta"], meta["layers"]) == (4, 0.0, None)
    assert "- `c4b0`: L=1 C=4 β=0 kk residual_norm" in printed[0]
    js = json.loads((tmp_path / "s" / "search.json").read_text())
    # started from C = 4, k = 2: 3 windows, values only, 1 β, then the span (4, 1) ((4, 2) is the
    # start, evaluated)
    assert js["score"] == "subgoals" and len(js["trials"]) == len(sr.trials) == 6
    assert [t["config"]["load"] for t in js["trials"] if t["stage"] == "load"] == ["v"]
    assert (js["base"]["capacity"], js["base"]["write_every"]) == (4, 2)
    assert all(t["config"]["write_every"] == 2 for t in js["trials"] if t["stage"] != "span")
    assert [(t["config"]["capacity"], t["config"]["write_every"]) for t in js["trials"] if t["stage"] == "span"] \
        == [(4, 1)]
    assert all(t["episodes"] == 1 for t in js["trials"])  # --search-episodes 1; the test rows have 2
    assert all(len(r[TASK].success) == 2 for r in res.values())
    assert "on 1 episodes per task" in printed[0]
    key = lambda t: (t["subgoal_frac"], t["rate"], -t["mean_length"])
    chosen = None
    for stage in ("layers", "load", "beta", "span"):
        cands = [t for t in js["trials"] if t["stage"] == stage]
        if chosen is not None:  # the previous choice competes too (it was evaluated in an earlier stage)
            cands = [t for t in js["trials"] if t["config"] == chosen] + cands
        best = max(key(t) for t in cands)
        chosen = next(t for t in cands if key(t) == best)["config"]  # the first of equals
    assert json.loads(json.dumps(dc.asdict(sr.chosen))) == chosen
    # each trial is its config evaluated on the validation seeds (same superset: nothing compiles)
    sup = search_superset(TempoFitConfig(), bundle.model.depth, (4, 8))
    val_cfg = dc.replace(CFG, seed=VAL_SEED, per_episode_seeds=True, batch=2, episodes=1)
    val = evaluate(bundle, {f"t{i}": t.config for i, t in enumerate(sr.trials)}, val_cfg, envs={TASK: env},
                   pack=True, superset=sup, runners=cache)
    assert len(cache) == n_before + 1
    for i, t in enumerate(sr.trials):
        r = val[f"t{i}"][TASK]
        assert (r.rate, r.mean_length, pooled_subgoal_frac({TASK: r})) == (t.rate, t.mean_length, t.subgoal_frac)
        assert len(r.decision) == 1 and t.right_frac == float(r.decision[0] == 1)  # the stove records its decision
    # the score is the CLI's to choose; the other one reruns the search on the same compile
    printed.clear()
    _, sr2 = cli_run(dc.replace(args, out_dir=tmp_path / "s2", search_score="success"), bundle=bundle,
                     envs={TASK: env}, echo=printed.append, runners=cache)
    assert sr2.score == "success" and "score: success" in printed[0] and len(cache) == n_before + 1
    assert json.loads((tmp_path / "s2" / "search.json").read_text())["score"] == "success"
    # the decision score, on the same compile: the gate pairs the right choices themselves
    _, sr5 = cli_run(dc.replace(args, out_dir=tmp_path / "s5", search_score="decision"), bundle=bundle,
                     envs={TASK: env}, echo=print, runners=cache)
    assert sr5.score == "decision" and len(cache) == n_before + 1
    assert all(t.per_episode == (t.right_frac,) for t in sr5.trials)
    # per task: on a run of one task the task's own search is the joint one, trial for trial, and
    # its choice runs as the searched row (on the same compile)
    printed.clear()
    res3, sr3 = cli_run(dc.replace(args, out_dir=tmp_path / "s3", search_per_task=True), bundle=bundle,
                        envs={TASK: env}, echo=printed.append, runners=cache)
    assert list(sr3) == [TASK] and len(cache) == n_before + 1
    assert sr3[TASK].chosen == sr.chosen and [(t.config, t.per_episode) for t in sr3[TASK].trials] == \
        [(t.config, t.per_episode) for t in sr.trials]
    assert res3["searched"][TASK] == res["searched"][TASK]
    js3 = json.loads((tmp_path / "s3" / "search.json").read_text())
    assert list(js3) == ["per_task"] and js3["per_task"][TASK]["chosen"] == json.loads(json.dumps(dc.asdict(sr.chosen)))
    meta3 = json.loads((tmp_path / "s3" / "results.json").read_text())["meta"]["variants"]["searched"]
    assert meta3["per_task"][TASK] == js3["per_task"][TASK]["chosen"]
    assert f"Search on `{TASK}`" in printed[0] and "each task with its own choice" in printed[0]
    # the joint layer x load stage: every window with both sides, no load stage, on the same compile
    _, sr4 = cli_run(dc.replace(args, out_dir=tmp_path / "s4", search_joint_load=True), bundle=bundle,
                     envs={TASK: env}, echo=print, runners=cache)
    lay4 = [t.config for t in sr4.trials if t.stage == "layers"]
    assert len(cache) == n_before + 1 and "load" not in {t.stage for t in sr4.trials}
    assert {c.load for c in lay4} == {"kv", "v"} and len(lay4) == 3 * 2  # 3 windows x 2 sides (the start is one)
    with pytest.raises(ValueError, match="search_per_task chooses a config per task in the search; pass --search"):
        cli_run(dc.replace(args, out_dir=tmp_path / "bad2", search=False, search_per_task=True), bundle=bundle,
                envs={TASK: env}, echo=print, runners=cache)
    assert not (tmp_path / "bad2").exists()  # refused before anything is written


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
    res = evaluate(bundle, {"fs2": FrameStacking(2)}, CFG, envs={TASK: env}, runners=cache)
    assert res["fs2"][TASK] == fs_runner.run(seed=CFG.seed)[0]  # its own rollout (not a wiped twin)
    assert "frame stacking" in describe(FrameStacking(2), 4)
    with pytest.raises(ValueError, match="k must be >= 2"):
        FrameStacking(1)
