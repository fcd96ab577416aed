"""The layer / β / C search logic against an evaluator with a known optimum (no simulation)."""

from __future__ import annotations

import dataclasses
import types

import numpy as np

from tempofit_jax.config import TempoFitConfig, default_memory_layers
from tempofit_jax.eval.harness import TEST_SEED, VAL_SEED, EvalConfig
from tempofit_jax.eval.results import TaskResult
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


def _fake_evaluate(seen):
    def evaluate_fn(bundle, variants, cfg, *, envs=None, runners=None):
        seen.append(cfg.seed)
        out = {}
        for name, c in variants.items():
            k = int(round(100 * _score(c)))
            out[name] = {t: TaskResult(t, tuple([True] * k + [False] * (100 - k)), tuple([50] * 100))
                         for t in cfg.tasks}
        return out
    return evaluate_fn


def test_layer_windows():
    w = layer_windows(DEPTH)
    assert w[0] == default_memory_layers(DEPTH)
    assert (4, 5) in w and (8, 9, 10, 11) in w and tuple(range(6)) in w and tuple(range(6, 12)) in w
    assert len(w) == len(set(w)) and all(0 <= l < DEPTH for c in w for l in c)


def test_search_finds_the_optimum_on_validation_seeds_only():
    seen = []
    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))
    cfg = EvalConfig(tasks=("stove_toggle", "two_in_bin_open"), episodes=4, seed=TEST_SEED)
    res = search(bundle, cfg, envs={}, evaluate_fn=_fake_evaluate(seen), betas=(0.1, 0.25, 0.5, 1.0),
                 capacities=(4, 8, 16, 32))
    assert (res.chosen.layers, res.chosen.beta, res.chosen.capacity) == BEST
    assert set(seen) == {VAL_SEED}  # the test seeds are never evaluated by the search
    # every config is evaluated once; stages in order
    assert len({t.config for t in res.trials}) == len(res.trials) == len(seen)
    assert [t.stage for t in res.trials] == sorted((t.stage for t in res.trials),
                                                   key=["layers", "beta", "capacity"].index)
    js = res.to_json()
    assert js["chosen"]["layers"] == [4, 5] or js["chosen"]["layers"] == (4, 5)


def test_ties_keep_the_default():
    bundle = types.SimpleNamespace(model=types.SimpleNamespace(depth=DEPTH))

    def flat(bundle, variants, cfg, *, envs=None, runners=None):
        return {n: {t: TaskResult(t, (True, False), (10, 10)) for t in cfg.tasks} for n in variants}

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
    assert len(calls) == 3 and all(p for _, p, _ in calls)  # layers, beta, capacity
    sups = {s for _, _, s in calls}
    assert len(sups) == 1
    sup = sups.pop()
    assert sup.layers == tuple(range(DEPTH)) and sup.capacity == 32
    assert sum(n for n, _, _ in calls) == len(res.trials)  # every candidate once
