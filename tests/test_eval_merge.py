"""Merging evaluation outputs: cells join, disagreements and seed mismatches are refused."""

from __future__ import annotations

import pytest

from tempofit_jax.eval.merge import merge_results, read_results
from tempofit_jax.eval.report import write_json
from tempofit_jax.eval.results import TaskResult


def _r(task, succ):
    return TaskResult(task, tuple(succ), tuple(10 + i for i in range(len(succ))))


def test_merge_joins_tasks_in_suite_order_and_roundtrips(tmp_path):
    a = {"memoryless": {"two_drawers": _r("two_drawers", [1, 0])}, "tempofit": {"two_drawers": _r("two_drawers", [1, 1])}}
    b = {"memoryless": {"stove_toggle": _r("stove_toggle", [0, 0])}, "tempofit": {"stove_toggle": _r("stove_toggle", [1, 0])}}
    write_json(a, tmp_path / "a.json", meta={"seed": 7})
    write_json(b, tmp_path / "b.json", meta={"seed": 7})
    out, meta = merge_results([read_results(tmp_path / "a.json"), read_results(tmp_path / "b.json")],
                              variant_order=("tempofit", "memoryless"))
    assert list(out) == ["tempofit", "memoryless"]
    assert list(out["tempofit"]) == ["stove_toggle", "two_drawers"]  # TASK_NAMES order
    assert out["memoryless"]["two_drawers"] == a["memoryless"]["two_drawers"]
    assert meta["seed"] == 7 and meta["parts"] == 2 and meta["episodes_per_task"] == [2]


def test_merge_refuses_disagreement_missing_cells_and_other_seeds():
    a = ({"tempofit": {"stove_toggle": _r("stove_toggle", [1, 0])}}, {"seed": 1})
    same = ({"tempofit": {"stove_toggle": _r("stove_toggle", [1, 0])}}, {"seed": 1})
    assert merge_results([a, same])[0]["tempofit"]["stove_toggle"].successes == 1  # identical cell: fine
    other = ({"tempofit": {"stove_toggle": _r("stove_toggle", [1, 1])}}, {"seed": 1})
    with pytest.raises(ValueError, match=r"\(tempofit, stove_toggle\) differs"):
        merge_results([a, other])
    with pytest.raises(ValueError, match="different episode seed bases"):
        merge_results([a, ({"tempofit": {"two_drawers": _r("two_drawers", [1])}}, {"seed": 2})])
    hole = ({"memoryless": {"two_drawers": _r("two_drawers", [1])}}, {"seed": 1})
    with pytest.raises(ValueError, match="cells missing"):
        merge_results([a, hole])
    with pytest.raises(ValueError, match="nothing to merge"):
        merge_results([])


def _g(task, goals, n_sub=3):
    return TaskResult(task, tuple(g == n_sub for g in goals), tuple(5 for _ in goals), tuple(goals), n_sub)


def _brute_sign_p(w, l):
    """Two-sided sign test by enumerating every +/- assignment of the w + l untied pairs."""
    import itertools

    n, k = w + l, min(w, l)
    if n == 0:
        return 1.0
    extreme = sum(1 for bits in itertools.product((0, 1), repeat=n) if min(sum(bits), n - sum(bits)) <= k)
    return min(1.0, extreme / 2 ** n)


def test_compare_runs_pairs_episodes(tmp_path):
    """Per task, the paired split counts the episodes where the other run met more / fewer
    subgoals; the pooled row sums them; p is the exact two-sided sign test (by enumeration)."""
    import numpy as np

    from tempofit_jax.eval.merge import compare_runs, comparison_table

    rng = np.random.default_rng(0)
    ga, gb = rng.integers(0, 4, (2, 9)), rng.integers(0, 4, (2, 9))
    base = {"memoryless": {"stove_toggle": _g("stove_toggle", ga[0]), "two_drawers": _g("two_drawers", ga[1])}}
    other = {"memoryless": {"two_drawers": _g("two_drawers", gb[1]), "stove_toggle": _g("stove_toggle", gb[0])},
             "tempofit": {"stove_toggle": _g("stove_toggle", gb[1])}}
    meta = {"seed": 10000, "packed": True}
    write_json(base, tmp_path / "a.json", meta=meta)
    write_json(other, tmp_path / "b.json", meta=meta)
    rows = compare_runs(read_results(tmp_path / "a.json"), read_results(tmp_path / "b.json"))
    assert [r["task"] for r in rows] == ["stove_toggle", "two_drawers", "all"]
    for i, r in enumerate(rows[:2]):
        assert (r["more"], r["fewer"]) == (int((gb[i] > ga[i]).sum()), int((gb[i] < ga[i]).sum()))
        assert r["p"] == pytest.approx(_brute_sign_p(r["more"], r["fewer"]))
    assert rows[2]["more"] == int((gb > ga).sum()) and rows[2]["fewer"] == int((gb < ga).sum())
    assert rows[2]["base"].n == 18 and rows[2]["other"].successes == int((gb == 3).sum())
    assert rows[2]["other_subgoal_frac"] == pytest.approx(gb.mean() / 3)
    assert "+%d / −%d" % (rows[2]["more"], rows[2]["fewer"]) in comparison_table(rows)
    # one variant against another of the other run
    r = compare_runs((base, meta), (other, meta), other_variant="tempofit")
    assert [x["task"] for x in r] == ["stove_toggle", "all"]
    with pytest.raises(ValueError, match="different episodes"):
        compare_runs((base, meta), (other, {"seed": 10000, "packed": False}))
    with pytest.raises(ValueError, match="no variant 'frames'"):
        compare_runs((base, meta), (other, meta), variant="frames")
    short = {"memoryless": {"stove_toggle": _g("stove_toggle", ga[0][:5])}}
    with pytest.raises(ValueError, match="not the same episodes"):
        compare_runs((base, meta), (short, meta))
