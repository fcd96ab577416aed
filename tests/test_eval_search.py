"""The layer / β / C search logic against an evaluator with a known optimum (no simulation)."""

from __future__ import annotations

import dataclasses
import types

import numpy as np

from tempofit_jax.config import TempoFitConfig, default_memory_layers
from tempofit_jax.eval.harness import TEST_SEED, VAL_SEED, EvalConfig
import pytest

from tempofit_jax.eval.results import TaskResult, pooled_subgoal_frac
from tempofit_jax.eval.search import (CONFIRM_SEED, beta_candidates, check_gate, confirm_seeds, layer_windows,
                                     paired_gain, search)
from tempofit_jax.eval.wilson import sign_test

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
    # every width also gets the window that ends at the top layer, also off the stride's grid
    assert (9, 10, 11) in w and (10, 11) in w and (8, 9, 10) in w
    assert [c for c in layer_windows(DEPTH, widths=(3,)) if len(c) == 3 and c != default_memory_layers(DEPTH)] == \
        [(0, 1, 2), (2, 3, 4), (4, 5, 6), (6, 7, 8), (8, 9, 10), (9, 10, 11)]
    assert layer_windows(3, widths=(4,)) == [default_memory_layers(3), (0,), (1, 2)]  # no window wider than the model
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
                                                   key=["layers", "load", "beta", "span"].index)
    # the landscape ignores the side: the load stage tries values only and keys only, and the
    # paper's loading keeps the ties
    assert [t.config.load for t in res.trials if t.stage == "load"] == ["v", "k"] and res.chosen.load == "kv"
    js = res.to_json()
    assert js["chosen"]["layers"] == [4, 5] or js["chosen"]["layers"] == (4, 5)
    assert js["score"] == score
    # a success meets all 3 subgoals, a failure none here: the graded score is the success rate
    assert all(t["subgoal_frac"] == pytest.approx(t["rate"]) for t in js["trials"])


def test_the_beta_stage_from_a_base_without_fgtb_tries_every_beta():
    """A base with FGTB off (the bundle's measured memory) still gets a β stage: each β turns the
    bias on, β 0 is the base itself; with FGTB on the rows are the paper's β sweep as before."""
    off = TempoFitConfig(layers=(9, 10, 11), fgtb=False)
    rows = beta_candidates(off, (0.0, 0.05, 0.25))
    assert rows == [off, dataclasses.replace(off, fgtb=True, beta=0.05), dataclasses.replace(off, fgtb=True, beta=0.25)]
    on = TempoFitConfig(layers=(3, 4, 5))
    assert beta_candidates(on, (0.0, 0.05, 0.25)) == [on, dataclasses.replace(on, beta=0.0), dataclasses.replace(on, beta=0.05)]
    # end to end: the landscape peaks at β 0.5, the search starts with FGTB off and finds it
    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))
    res = search(bundle, EvalConfig(tasks=("stove_toggle",), episodes=2), envs={}, evaluate_fn=_fake_evaluate([]),
                 base=TempoFitConfig(layers=(4, 5), capacity=16, fgtb=False), betas=(0.0, 0.25, 0.5, 1.0),
                 capacities=(16,), write_strides=(1,), loads=("kv",))
    betas = [(t.config.fgtb, t.config.beta) for t in res.trials if t.stage == "beta"]  # new rows only
    assert betas == [(True, 0.25), (True, 0.5), (True, 1.0)]  # β 0 is the incumbent (no FGTB) itself
    assert (res.chosen.fgtb, res.chosen.beta) == (True, 0.5)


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
    assert len(calls) == 4 and all(p for _, p, _ in calls)  # layers, load, beta, span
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
    assert len(one_calls) == 4 and len({s for _, _, s in one_calls}) == 1
    assert res.chosen == one.chosen and (res.chosen.layers, res.chosen.beta, res.chosen.capacity) == BEST
    assert [(t.stage, t.config, t.rate, t.subgoal_frac) for t in res.trials] == \
        [(t.stage, t.config, t.rate, t.subgoal_frac) for t in one.trials]  # same order too
    n_windows = len(layer_windows(DEPTH))
    assert len(calls) == n_windows + 3  # one per window, then one each for the load, β and the span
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


def _per_episode_evaluate(outcomes, n_sub=3):
    """Each config's episodes: ``outcomes(c)`` -> per-episode subgoal counts (n_sub = success)."""
    def evaluate_fn(bundle, variants, cfg, *, envs=None, runners=None):
        out = {}
        for name, c in variants.items():
            g = outcomes(c)
            out[name] = {t: TaskResult(t, tuple(x == n_sub for x in g), tuple([50] * len(g)), tuple(g), n_sub)
                         for t in cfg.tasks}
        return out
    return evaluate_fn


def test_the_gate_moves_a_stage_only_on_paired_evidence():
    """A window that leads the start by 2 of 20 episodes (+2 / -0, p = 0.5) is chosen by the
    argmax and refused by the gate; one that leads by 12 (+12 / -0) passes it, also after the
    Bonferroni split over the stage's challengers; every trial keeps its per-episode scores."""
    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))
    cfg = EvalConfig(tasks=("stove_toggle",), episodes=20)
    start = tuple(1 for _ in range(20))

    def outcomes(lead_layers, lead):
        def f(c):
            if c.resolved_layers(DEPTH) == lead_layers:
                return tuple([3] * lead + [1] * (20 - lead))
            return start
        return f

    kw = dict(envs={}, betas=(0.5,), capacities=(8,), write_strides=(1,))
    small = _per_episode_evaluate(outcomes((0, 1), 2))
    assert search(bundle, cfg, evaluate_fn=small, **kw).chosen.layers == (0, 1)
    gated = search(bundle, cfg, evaluate_fn=small, gate=0.1, **kw)
    assert gated.chosen.layers == default_memory_layers(DEPTH) and gated.gate == 0.1
    lay = [t for t in gated.trials if t.stage == "layers"]
    w, l, p = paired_gain(next(t for t in lay if t.config.layers == (0, 1)), lay[0])
    assert (w, l) == (2, 0) and p == pytest.approx(0.5)
    m = len(lay) - 1  # the challengers of the layer stage
    big = search(bundle, cfg, evaluate_fn=_per_episode_evaluate(outcomes((0, 1), 12)), gate=0.1, **kw)
    assert big.chosen.layers == (0, 1) and sign_test(12, 0) <= 0.1 / m
    # a lead the argmax takes but the Bonferroni split refuses: +5 / -0, p = 0.0625 > 0.1 / m
    assert sign_test(5, 0) > 0.1 / m
    mid = _per_episode_evaluate(outcomes((0, 1), 5))
    assert search(bundle, cfg, evaluate_fn=mid, gate=0.1, **kw).chosen.layers == default_memory_layers(DEPTH)
    assert search(bundle, cfg, evaluate_fn=mid, **kw).chosen.layers == (0, 1)
    # per-episode scores: the fraction of subgoals met, in episode order; success 1 / 0
    t0 = lay[0]
    assert t0.per_episode == tuple(g / 3 for g in start) and len(t0.per_episode) == t0.n == 20
    js = gated.to_json()
    assert js["gate"] == 0.1 and js["trials"][0]["per_episode"] == list(t0.per_episode)
    by_success = search(bundle, cfg, evaluate_fn=small, score="success", **kw)
    assert next(t for t in by_success.trials if t.config.layers == (0, 1)).per_episode == \
        tuple([1.0] * 2 + [0.0] * 18)


def _seeded_evaluate(outcomes, calls):
    """Each config's 20 episodes: ``outcomes(c, seed)`` -> per-episode subgoal counts of 3 (3 =
    success); ``calls`` gets (seed, configs, pack, superset) of every evaluation."""
    def evaluate_fn(bundle, variants, cfg, *, envs=None, runners=None, pack=False, superset=None):
        calls.append((cfg.seed, tuple(variants.values()), pack, superset))
        return {name: {t: TaskResult(t, tuple(x == 3 for x in g), tuple([50] * len(g)), tuple(g), 3)
                       for t in cfg.tasks}
                for name, c in variants.items() for g in [outcomes(c, cfg.seed)]}
    return evaluate_fn


@pytest.mark.parametrize("pack", [False, True])
def test_confirmation_tests_the_stage_s_best_once_on_fresh_episodes(pack):
    """With confirm, the stage's best is tested against the incumbent on a fresh confirmation
    set, at p <= α with no split: a real lead the Bonferroni split refuses (+7 / -0, p = 0.016)
    is taken; a lead that was the validation episodes' noise (gone on fresh ones) is refused,
    where the split alone would take it (+12 / -0). Never on the test seed."""
    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))
    cfg = EvalConfig(tasks=("stove_toggle",), episodes=20, seed=CONFIRM_SEED)  # a test seed in the way
    start = tuple([3] * 6 + [1] * 14)
    lead_layers = (0, 1)

    def outcomes(lead_val, lead_fresh):  # successes of the lead window on validation / fresh seeds
        def f(c, seed):
            if c.resolved_layers(DEPTH) != lead_layers:
                return start
            lead = lead_val if seed == VAL_SEED else lead_fresh
            return tuple([3] * (6 + lead) + [1] * (14 - lead))
        return f

    kw = dict(envs={}, betas=(0.5,), capacities=(8,), write_strides=(1,), loads=("kv",), score="success",
              pack=pack)
    m = len(layer_windows(DEPTH))  # the layer stage's challengers
    assert sign_test(7, 0) > 0.1 / m and sign_test(7, 0) <= 0.1 < sign_test(3, 0)

    # a real lead of +7 everywhere: the split refuses it, the confirmation takes it
    real = outcomes(7, 7)
    assert search(bundle, cfg, evaluate_fn=_seeded_evaluate(real, []), gate=0.1, **kw).chosen.layers == \
        default_memory_layers(DEPTH)
    calls = []
    res = search(bundle, cfg, evaluate_fn=_seeded_evaluate(real, calls), gate=0.1, confirm=True, **kw)
    assert res.chosen.layers == lead_layers and res.confirm
    # one confirmation, of exactly the incumbent and the best, on a seed base that is neither the
    # validation nor the test seed (CONFIRM_SEED is the test seed here, so the next one)
    confirm_calls = [c for c in calls if c[0] != VAL_SEED]
    assert [seed for seed, *_ in confirm_calls] == [CONFIRM_SEED + 1] * (1 if pack else 2)
    confirmed_cfgs = [c for _, cs, _, _ in confirm_calls for c in cs]
    assert [c.resolved_layers(DEPTH) for c in confirmed_cfgs] == [default_memory_layers(DEPTH), lead_layers]
    if pack:  # on the search's one superset, as the stage's rows
        assert len({sup for *_, sup in calls}) == 1 and all(p for *_, p, _ in calls)
    ct = [t for t in res.trials if t.stage == "layers:confirm"]
    assert [t.seed for t in ct] == [CONFIRM_SEED + 1] * 2 and paired_gain(ct[1], ct[0])[:2] == (7, 0)
    # the windows (the start is the first) and the β stage's one row; confirmation re-runs not counted
    assert res.candidates == len({t.config for t in res.trials if t.stage != "layers:confirm"}) == m + 1
    js = res.to_json()
    assert js["confirm"] is True and [t.get("seed") for t in js["trials"] if t["stage"] == "layers:confirm"] == \
        [CONFIRM_SEED + 1] * 2 and all("seed" not in t for t in js["trials"] if t["stage"] == "layers")

    # a lead of +12 on the validation episodes only: the split takes it, the confirmation refuses
    noise = outcomes(12, 0)
    assert sign_test(12, 0) <= 0.1 / m
    assert search(bundle, cfg, evaluate_fn=_seeded_evaluate(noise, []), gate=0.1, **kw).chosen.layers == lead_layers
    refused = search(bundle, cfg, evaluate_fn=_seeded_evaluate(noise, []), gate=0.1, confirm=True, **kw)
    assert refused.chosen.layers == default_memory_layers(DEPTH)
    # a fresh lead too small for α (+3 / -0, p = 0.25) is refused as well
    assert search(bundle, cfg, evaluate_fn=_seeded_evaluate(outcomes(12, 3), []), gate=0.1, confirm=True,
                  **kw).chosen.layers == default_memory_layers(DEPTH)
    # nothing to confirm where the incumbent stays best: no confirmation set is run
    calls = []
    flat = search(bundle, cfg, evaluate_fn=_seeded_evaluate(lambda c, s: start, calls), gate=0.1, confirm=True, **kw)
    assert flat.chosen.layers == default_memory_layers(DEPTH) and {s for s, *_ in calls} == {VAL_SEED}
    with pytest.raises(ValueError, match="confirm=True tests a stage's best candidate at the gate's level"):
        search(bundle, cfg, evaluate_fn=None, confirm=True, **kw)


def test_confirmation_seeds_skip_the_validation_and_test_seeds():
    assert confirm_seeds(3, avoid=()) == [CONFIRM_SEED, CONFIRM_SEED + 1, CONFIRM_SEED + 2]
    assert confirm_seeds(2, avoid=(CONFIRM_SEED, CONFIRM_SEED + 2)) == [CONFIRM_SEED + 1, CONFIRM_SEED + 3]
    assert VAL_SEED not in confirm_seeds(4, avoid=()) and TEST_SEED not in confirm_seeds(4, avoid=())


def test_the_layer_stage_starts_from_the_start_s_own_layers():
    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))
    cfg = EvalConfig(tasks=("stove_toggle",), episodes=4)
    flat = _per_episode_evaluate(lambda c: (1, 1, 2, 0))
    base = TempoFitConfig(layers=(7, 9))  # not a window
    res = search(bundle, cfg, evaluate_fn=flat, base=base, envs={}, betas=(0.5,), capacities=(8,),
                 write_strides=(1,))
    assert res.trials[0].config.layers == (7, 9) and res.chosen.layers == (7, 9)  # it wins the flat ties


@pytest.mark.parametrize("bad", [0, 1, 1.5, -0.1, True, "0.1"])
def test_bad_gates_are_refused(bad):
    with pytest.raises(ValueError, match="gate must be None or a number in"):
        check_gate(bad, "search")
    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))
    with pytest.raises(ValueError, match=r"search: gate must be None"):
        search(bundle, EvalConfig(tasks=("stove_toggle",), episodes=2), envs={}, evaluate_fn=None, gate=bad)


def test_paired_gain_needs_the_same_episodes():
    from tempofit_jax.eval.search import Trial
    a = Trial("layers", TempoFitConfig(), 0.5, 10, 2, 0.5, (1.0, 0.0))
    b = Trial("layers", TempoFitConfig(capacity=4), 0.5, 10, 3, 0.5, (1.0, 0.0, 0.5))
    with pytest.raises(ValueError, match="per-episode scores of the same episodes, got 2 and 3"):
        paired_gain(a, b)


def test_the_load_stage_finds_a_side_and_passes_the_gate_only_on_paired_evidence():
    """A landscape where the values-only loading at the top layers leads: the load stage (after
    the layer stage) finds it, the gate takes it only on enough paired episodes, ``loads=("kv",)``
    skips the stage, a concatenation base has no side to choose, bad sides are refused."""
    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))
    cfg = EvalConfig(tasks=("stove_toggle",), episodes=20)

    def outcomes(lead):
        def f(c):  # the top layers lead a little under every side; values only there by `lead`
            top = c.resolved_layers(DEPTH) == (9, 10, 11)
            extra = (1 if top else 0) + (lead if top and c.load == "v" else 0)
            return tuple([3] * extra + [1] * (20 - extra))
        return f

    kw = dict(envs={}, betas=(0.5,), capacities=(8,), write_strides=(1,), layer_candidates=[(0, 1, 2), (9, 10, 11)])
    small = _per_episode_evaluate(outcomes(2))
    res = search(bundle, cfg, evaluate_fn=small, **kw)
    assert (res.chosen.layers, res.chosen.load) == ((9, 10, 11), "v")
    stages = [t.stage for t in res.trials]
    assert stages.index("load") > max(i for i, s in enumerate(stages) if s == "layers")
    assert [t.config.load for t in res.trials if t.stage == "load"] == ["v", "k"]
    assert all(t.config.load == "v" for t in res.trials if t.stage in ("beta", "span"))
    assert res.to_json()["chosen"]["load"] == "v"
    # gated, from the top layers: values only lead the paper's loading by +2 / -0 (p = 0.5), refused;
    # by +11 / -0 they pass, also after the split over the stage's two challengers (v, k)
    top = TempoFitConfig(layers=(9, 10, 11))
    gated = search(bundle, cfg, evaluate_fn=small, gate=0.1, base=top, **kw)
    assert (gated.chosen.layers, gated.chosen.load) == ((9, 10, 11), "kv")
    lo = {t.config.load: t for t in gated.trials if t.config.layers == (9, 10, 11) and t.stage in ("layers", "load")}
    assert paired_gain(lo["v"], lo["kv"])[:2] == (2, 0)
    assert sign_test(11, 0) <= 0.1 / 2
    big = search(bundle, cfg, evaluate_fn=_per_episode_evaluate(outcomes(11)), gate=0.1, base=top, **kw)
    assert (big.chosen.layers, big.chosen.load) == ((9, 10, 11), "v")
    paper = search(bundle, cfg, evaluate_fn=small, loads=("kv",), **kw)
    assert "load" not in {t.stage for t in paper.trials} and paper.chosen.load == "kv"
    concat = search(bundle, cfg, evaluate_fn=small, base=TempoFitConfig(injection="concat"), **kw)
    assert "load" not in {t.stage for t in concat.trials} and concat.chosen.load == "kv"
    for bad in (("q",), ("v", "v"), ("kv", 1)):
        with pytest.raises(ValueError, match=r"search: loads must be distinct values among \('kv', 'v', 'k'\)"):
            search(bundle, cfg, evaluate_fn=None, loads=bad, **kw)  # refused before evaluating


def test_the_joint_layer_and_load_stage_finds_what_the_coordinate_search_misses():
    """Values-only loading helps at the top layers only, where keys and values loading hurts:
    the coordinate search keeps the default window (its layer stage runs under keys and values)
    and then finds no better side there; ``joint_load`` tries every window with every side and
    finds the top window with values only. One config per (window, side), the gate's split over
    all of them, and no separate load stage."""
    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))
    cfg = EvalConfig(tasks=("stove_toggle",), episodes=20)
    top, low = (9, 10, 11), (0, 1, 2)

    def f(c):
        lay = c.resolved_layers(DEPTH)
        lead = {(top, "v"): 14, (top, "kv"): -1, (top, "k"): -1}.get((lay, c.load), 0)
        if lead < 0:  # one episode worse than every other config's
            return tuple([0] + [1] * 19)
        return tuple([3] * lead + [1] * (20 - lead))

    kw = dict(envs={}, betas=(0.5,), capacities=(8,), write_strides=(1,), layer_candidates=[low, top],
              evaluate_fn=_per_episode_evaluate(f))
    coord = search(bundle, cfg, **kw)
    assert (coord.chosen.layers, coord.chosen.load) == (default_memory_layers(DEPTH), "kv")
    joint = search(bundle, cfg, joint_load=True, **kw)
    assert (joint.chosen.layers, joint.chosen.load) == (top, "v")
    lay = [t for t in joint.trials if t.stage == "layers"]
    assert "load" not in {t.stage for t in joint.trials}
    assert {(t.config.layers, t.config.load) for t in lay} == \
        {(default_memory_layers(DEPTH), "kv")} | {(l, d) for l in (low, top) for d in ("kv", "v", "k")}
    assert len(lay) == len({t.config for t in lay}) == 7
    # gated: +14 / -0 passes even split over the 6 challengers; +3 / -0 would not
    assert search(bundle, cfg, joint_load=True, gate=0.1, **kw).chosen.load == "v"
    assert sign_test(14, 0) <= 0.1 / 6 < sign_test(3, 0)
    concat = search(bundle, cfg, joint_load=True, base=TempoFitConfig(injection="concat"), **kw)
    assert {t.config.load for t in concat.trials} == {"kv"}


def test_the_decision_score_chooses_the_memory_s_readout_and_needs_recorded_decisions():
    """Layers (9, 10, 11) choose right at the memory decision most often but execute no better; (2, 3)
    meet the most subgoals without a better choice. The decision score must pick the first, the
    graded score the second; each trial's right share and per-episode scores are recomputed here
    from the landscape, independently of the search."""
    rights = {(9, 10, 11): 70, (2, 3): 40}
    extra = {(2, 3): 1}

    def landscape(c):
        lay = c.resolved_layers(DEPTH)
        return rights.get(lay, 50), extra.get(lay, 0)

    def evaluate_fn(bundle, variants, cfg, *, envs=None, runners=None):
        out = {}
        for name, c in variants.items():
            r, g = landscape(c)
            out[name] = {t: TaskResult(t, (False,) * 100, (50,) * 100, (1 + g,) * 100, 3, (),
                                       (1,) * r + (-1,) * (90 - r) + (0,) * 10) for t in cfg.tasks}
        return out

    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))
    cfg = EvalConfig(tasks=("stove_toggle", "cup_shell_game"), episodes=4)
    kw = dict(envs={}, evaluate_fn=evaluate_fn, layer_candidates=[(2, 3), (9, 10, 11), (6, 7)], betas=(),
              capacities=(), loads=())
    by_decision = search(bundle, cfg, score="decision", **kw)
    by_subgoals = search(bundle, cfg, score="subgoals", **kw)
    assert by_decision.chosen.layers == (9, 10, 11) and by_subgoals.chosen.layers == (2, 3)
    for t in by_decision.trials:
        r, _ = landscape(t.config)
        assert t.right_frac == pytest.approx(r / 100)
        assert t.per_episode == (1.0,) * r + (0.0,) * (100 - r) + (1.0,) * r + (0.0,) * (100 - r)
    assert by_decision.to_json()["score"] == "decision"
    assert by_decision.to_json()["trials"][0]["right_frac"] == pytest.approx(0.5)
    # gated: 20 more right per task than the start's 50, on the same episodes: 40 wins and no
    # loss over both tasks, which passes the gate
    wins, losses, p = paired_gain(next(t for t in by_decision.trials if t.config.layers == (9, 10, 11)),
                                  by_decision.trials[0])
    assert (wins, losses) == (40, 0) and p == pytest.approx(sign_test(40, 0))
    assert search(bundle, cfg, score="decision", gate=0.05, **kw).chosen.layers == (9, 10, 11)

    def undecided(bundle, variants, cfg, *, envs=None, runners=None):
        return {n: {t: TaskResult(t, (True, False), (10, 10), (3, 1), 3) for t in cfg.tasks} for n in variants}

    with pytest.raises(ValueError, match=r"score='decision'.*\['stove_toggle', 'cup_shell_game'\]"):
        search(bundle, cfg, envs={}, evaluate_fn=undecided, score="decision")
    # the other scores do not need decisions; the right share is then not recorded
    assert search(bundle, cfg, envs={}, evaluate_fn=undecided, betas=(), capacities=()).trials[0].right_frac is None
