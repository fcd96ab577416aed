"""The layer / β / C search logic against an evaluator with a known optimum (no simulation)."""

from __future__ import annotations

import dataclasses
import types

import numpy as np

from tempofit_jax.config import TempoFitConfig, default_memory_layers
from tempofit_jax.eval.harness import TEST_SEED, VAL_SEED, EvalConfig
import pytest

from tempofit_jax.eval.results import TaskResult, pooled_subgoal_frac
from tempofit_jax.eval.search import layer_windows, search

DEPTH = 12
BEST = ((4, 5), 0.5, 16)


def _score(c: TempoFitConfig) -> float:
    """A smooth landscape with its maximum at BEST (layers, β, C)."""
    lay = c.resolved_layers(DEPTH)
    s = 1.0 - 0.1 * abs(np.mean(lay) - 4.5) - 0.05 * abs(len(lay) - 2)
    s -= 0.2 * abs(np.log2(c.beta + 1e-3) - np.log2(0.5))
    s -= 0.03 * abs(np.log2(c.capacity) - 4)
    return float(np.clip(s, 0, 1))


def _fake_evaluate(seen, graded=None):
    """k of 100 episodes succeed (k from ``_score``); each success meets all 3 subgoals and each
    failure ``graded(c)`` of them (default 0: the subgoal score then ranks as success does)."""
    def evaluate_fn(bundle, variants, cfg, *, envs=None, runners=None):
        seen.append(cfg.seed)
        out = {}
        for name, c in variants.items():
            k = int(round(100 * _score(c)))
            g = 0 if graded is None else graded(c)
            out[name] = {t: TaskResult(t, tuple([True] * k + [False] * (100 - k)), tuple([50] * 100),
                                       tuple([3] * k + [g] * (100 - k)), 3)
                         for t in cfg.tasks}
        return out
    return evaluate_fn


def test_layer_windows():
    w = layer_windows(DEPTH)
    assert w[0] == default_memory_layers(DEPTH)
    assert (4, 5) in w and (8, 9, 10, 11) in w and tuple(range(6)) in w and tuple(range(6, 12)) in w
    assert len(w) == len(set(w)) and all(0 <= l < DEPTH for c in w for l in c)


@pytest.mark.parametrize("score", ["subgoals", "success"])
def test_search_finds_the_optimum_on_validation_seeds_only(score):
    seen = []
    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))
    cfg = EvalConfig(tasks=("stove_toggle", "two_in_bin_open"), episodes=4, seed=TEST_SEED)
    res = search(bundle, cfg, envs={}, evaluate_fn=_fake_evaluate(seen), betas=(0.1, 0.25, 0.5, 1.0),
                 capacities=(4, 8, 16, 32), score=score)
    assert res.score == score
    assert (res.chosen.layers, res.chosen.beta, res.chosen.capacity) == BEST
    assert set(seen) == {VAL_SEED}  # the test seeds are never evaluated by the search
    # every config is evaluated once; stages in order
    assert len({t.config for t in res.trials}) == len(res.trials) == len(seen)
    assert [t.stage for t in res.trials] == sorted((t.stage for t in res.trials),
                                                   key=["layers", "beta", "span"].index)
    js = res.to_json()
    assert js["chosen"]["layers"] == [4, 5] or js["chosen"]["layers"] == (4, 5)
    assert js["score"] == score
    # a success meets all 3 subgoals, a failure none here: the graded score is the success rate
    assert all(t["subgoal_frac"] == pytest.approx(t["rate"]) for t in js["trials"])


def test_ties_keep_the_default():
    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))

    def flat(bundle, variants, cfg, *, envs=None, runners=None):
        return {n: {t: TaskResult(t, (True, False), (10, 10), (3, 1), 3) for t in cfg.tasks} for n in variants}

    base = TempoFitConfig()
    res = search(bundle, EvalConfig(tasks=("stove_toggle",), episodes=2), envs={}, evaluate_fn=flat)
    assert res.chosen == dataclasses.replace(base, layers=default_memory_layers(DEPTH))


def test_packed_search_evaluates_each_stage_once_on_one_superset():
    calls = []

    def evaluate_fn(bundle, variants, cfg, *, envs=None, runners=None, pack=False, superset=None):
        calls.append((len(variants), pack, superset))
        return _fake_evaluate([])(bundle, variants, cfg, envs=envs, runners=runners)

    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))
    res = search(bundle, EvalConfig(tasks=("stove_toggle",), episodes=2), envs={}, evaluate_fn=evaluate_fn,
                 betas=(0.1, 0.25, 0.5, 1.0), capacities=(4, 8, 16, 32), pack=True)
    assert (res.chosen.layers, res.chosen.beta, res.chosen.capacity) == BEST
    assert len(calls) == 3 and all(p for _, p, _ in calls)  # layers, beta, span
    sups = {s for _, _, s in calls}
    assert len(sups) == 1
    sup = sups.pop()
    assert sup.layers == tuple(range(DEPTH)) and sup.capacity == 32 and sup.write_every == 1
    # the span stage: every (C, k) of 4 capacities x the default strides (1, 2, 4) in one call,
    # but the default C = 8, k = 1 (already evaluated by the β stage)
    span = [t for t in res.trials if t.stage == "span"]
    assert {(t.config.capacity, t.config.write_every) for t in span} == {(c, k) for c in (4, 8, 16, 32)
                                                                         for k in (1, 2, 4)} - {(8, 1)}
    assert calls[-1][0] == len(span)
    assert sum(n for n, _, _ in calls) == len(res.trials)  # every candidate once


def test_packed_search_by_layer_set_runs_no_row_on_memory_it_does_not_use():
    """``superset_mode="layers"``: one superset per stage and layer set, each exactly its rows'
    layers and largest C; the same trials and choice as the one-superset search."""
    def packed(calls):
        def evaluate_fn(bundle, variants, cfg, *, envs=None, runners=None, pack=False, superset=None):
            calls.append((tuple(variants.values()), pack, superset))
            return _fake_evaluate([])(bundle, variants, cfg, envs=envs, runners=runners)
        return evaluate_fn

    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))
    kw = dict(envs={}, betas=(0.1, 0.25, 0.5, 1.0), capacities=(4, 8, 16, 32), pack=True)
    cfg = EvalConfig(tasks=("stove_toggle",), episodes=2)
    one_calls, calls = [], []
    one = search(bundle, cfg, evaluate_fn=packed(one_calls), **kw)
    res = search(bundle, cfg, evaluate_fn=packed(calls), superset_mode="layers", **kw)
    assert len(one_calls) == 3 and len({s for _, _, s in one_calls}) == 1
    assert res.chosen == one.chosen and (res.chosen.layers, res.chosen.beta, res.chosen.capacity) == BEST
    assert [(t.stage, t.config, t.rate, t.subgoal_frac) for t in res.trials] == \
        [(t.stage, t.config, t.rate, t.subgoal_frac) for t in one.trials]  # same order too
    n_windows = len(layer_windows(DEPTH))
    assert len(calls) == n_windows + 2  # one per window, then one each for β and the span
    for rows, pack, sup in calls:
        assert pack and len({r.resolved_layers(DEPTH) for r in rows}) == 1
        assert sup.resolved_layers(DEPTH) == rows[0].resolved_layers(DEPTH)
        assert sup.capacity == max(r.capacity for r in rows) and sup.write_every == 1
    assert [len(rows) for rows, _, _ in calls[:n_windows]] == [1] * n_windows
    assert calls[-1][2].capacity == 32 and calls[-1][2].layers == BEST[0]
    with pytest.raises(ValueError, match=r"superset_mode must be one of \('one', 'layers'\), got 'stage'"):
        search(bundle, cfg, evaluate_fn=None, superset_mode="stage", **kw)
    with pytest.raises(ValueError, match="a given superset is shared by the whole search"):
        search(bundle, cfg, evaluate_fn=None, superset_mode="layers", superset=calls[0][2], **kw)


def _far_layers(c: TempoFitConfig) -> int:
    """Subgoals a failed episode meets: 2 where memory starts at layer 8, else 0."""
    return 2 if min(c.resolved_layers(DEPTH)) == 8 else 0


def _rare_successes(c: TempoFitConfig) -> int:
    """Successes of 100 episodes: at most 40, peaked at BEST as ``_score`` is."""
    return int(round(40 * _score(c)))


def test_the_two_scores_choose_differently_where_their_landscapes_differ():
    """Rare successes peak at layers (4, 5); failures get furthest with memory from layer 8 on."""
    def evaluate_fn(bundle, variants, cfg, *, envs=None, runners=None):
        out = {}
        for name, c in variants.items():
            k = _rare_successes(c)
            out[name] = {t: TaskResult(t, tuple([True] * k + [False] * (100 - k)), tuple([50] * 100),
                                       tuple([3] * k + [_far_layers(c)] * (100 - k)), 3) for t in cfg.tasks}
        return out

    def graded(c):  # the graded score recomputed from the landscape, independently of the search
        k = _rare_successes(c)
        return (3 * k + _far_layers(c) * (100 - k)) / 300

    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))
    cfg = EvalConfig(tasks=("stove_toggle",), episodes=4)
    kw = dict(envs={}, evaluate_fn=evaluate_fn, betas=(0.5,), capacities=(16,),
              base=TempoFitConfig(beta=0.5, capacity=16))
    by_success = search(bundle, cfg, score="success", **kw)
    by_subgoals = search(bundle, cfg, score="subgoals", **kw)
    assert by_success.chosen.layers == (4, 5)
    layer_trials = [t for t in by_subgoals.trials if t.stage == "layers"]
    for t in layer_trials:
        assert t.subgoal_frac == pytest.approx(graded(t.config))
        assert t.rate == pytest.approx(_rare_successes(t.config) / 100)
    assert graded(by_subgoals.chosen) == pytest.approx(max(graded(t.config) for t in layer_trials))
    assert min(by_subgoals.chosen.layers) == 8 and graded(by_subgoals.chosen) > graded(by_success.chosen)


def test_subgoal_ties_go_to_success_then_shorter_episodes():
    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))
    cands = [(3, 4, 5), (0, 1), (6, 7)]

    def evaluate_fn(bundle, variants, cfg, *, envs=None, runners=None):
        out = {}
        for name, c in variants.items():
            # each meets 4 of 8 subgoals; (0, 1) and (6, 7) have a success, (6, 7) shorter episodes
            ok = c.layers != (3, 4, 5)
            n = 30 if c.layers == (6, 7) else 40
            out[name] = {t: TaskResult(t, (ok, False), (n, n), (4, 0) if ok else (1, 3), 4) for t in cfg.tasks}
        return out

    res = search(bundle, EvalConfig(tasks=("stove_toggle",), episodes=2), envs={}, evaluate_fn=evaluate_fn,
                 layer_candidates=cands, betas=(), capacities=())
    assert res.chosen.layers == (6, 7)
    assert {t.subgoal_frac for t in res.trials} == {0.5}


def test_subgoal_score_needs_recorded_subgoals():
    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))

    def ungraded(bundle, variants, cfg, *, envs=None, runners=None):
        return {n: {t: TaskResult(t, (True, False), (10, 10)) for t in cfg.tasks} for n in variants}

    cfg = EvalConfig(tasks=("stove_toggle",), episodes=2)
    with pytest.raises(ValueError, match=r"stove_toggle.*score='success'"):
        search(bundle, cfg, envs={}, evaluate_fn=ungraded)
    with pytest.raises(ValueError, match="score must be one of"):
        search(bundle, cfg, envs={}, evaluate_fn=ungraded, score="return")
    assert search(bundle, cfg, envs={}, evaluate_fn=ungraded, score="success").trials[0].subgoal_frac is None


def test_pooled_subgoal_frac_weighs_each_episode_alike():
    a = TaskResult("stove_toggle", (False, True, False), (5, 5, 5), (1, 3, 0), 3)
    b = TaskResult("two_drawers", (False,) * 5, (9,) * 5, (1, 2, 0, 4, 3), 4)
    fr = np.concatenate([np.array([1, 3, 0], np.float64) / 3, np.array([1, 2, 0, 4, 3], np.float64) / 4])
    assert pooled_subgoal_frac({"a": a, "b": b}) == pytest.approx(fr.mean(), abs=1e-12)
    assert pooled_subgoal_frac({"a": a, "b": b}, tasks=["b"]) == pytest.approx(10 / 20)
    assert pooled_subgoal_frac({"a": a, "c": TaskResult("x", (True,), (1,))}) is None


def test_the_span_stage_finds_a_span_that_needs_a_stride():
    """A landscape that peaks at a span C·k = 128 calls: only C = 32 with k = 4 reaches it."""
    def spanned(c):
        return int(round(100 * np.clip(_score(dataclasses.replace(c, capacity=16))
                                       - 0.05 * abs(np.log2(c.capacity * c.write_every) - 7), 0, 1)))

    def evaluate_fn(bundle, variants, cfg, *, envs=None, runners=None):
        return {n: {t: TaskResult(t, tuple([True] * spanned(c) + [False] * (100 - spanned(c))), (50,) * 100,
                                  tuple([3] * spanned(c) + [0] * (100 - spanned(c))), 3) for t in cfg.tasks}
                for n, c in variants.items()}

    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))
    cfg = EvalConfig(tasks=("two_in_bin",), episodes=2)
    res = search(bundle, cfg, envs={}, evaluate_fn=evaluate_fn, betas=(0.5,))
    assert (res.chosen.layers, res.chosen.beta, res.chosen.capacity, res.chosen.write_every) == ((4, 5), 0.5, 32, 4)
    assert res.to_json()["chosen"]["write_every"] == 4
    # the paper's C sweep alone (k = 1) gets only as far as C = 32 spans
    alone = search(bundle, cfg, envs={}, evaluate_fn=evaluate_fn, betas=(0.5,), write_strides=(1,))
    assert (alone.chosen.capacity, alone.chosen.write_every) == (32, 1)
    assert {t.config.write_every for t in alone.trials} == {1}
    for bad in ((0,), (2, -1), (True,), (1.5,)):
        with pytest.raises(ValueError, match="write_strides must be ints >= 1"):
            search(bundle, cfg, envs={}, evaluate_fn=None, write_strides=bad)  # refused before evaluating
