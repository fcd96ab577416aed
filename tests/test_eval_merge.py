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
