"""Outcomes split by each episode's hidden scene fact (``eval.scenes``, ``scripts/split_by_scene.py``),
against the documented packed key scheme and hand counts."""

import json
import math

import jax
import numpy as np
import pytest

from tempofit_jax.envs import TASK_NAMES, EnvConfig, make_env
from tempofit_jax.eval.results import TaskResult, results_to_json
from tempofit_jax.eval.scenes import default_key, pool_splits, scene_values, split_by_value, split_table

SEED = 10000


@pytest.fixture(scope="module")
def env():
    return make_env(EnvConfig(task="two_in_bin"))


@pytest.fixture(scope="module")
def counts(env):
    return scene_values(env, SEED, 24, "n_cubes")


def test_scene_values_follow_the_packed_keys(env, counts):
    # the harness's documented scheme: episode e of a task resets from
    # fold_in(fold_in(key(seed), task index), e), whatever batch row it ran in
    base = jax.random.fold_in(jax.random.key(SEED), TASK_NAMES.index("two_in_bin"))
    for e in (0, 5, 23):
        info = env.reset(jax.random.fold_in(base, e)).info
        assert int(info["n_cubes"]) == counts[e]
    assert set(np.unique(counts)) == {3, 4}  # the task's counts, both drawn in 24 scenes
    np.testing.assert_array_equal(scene_values(env, SEED, 8, "n_cubes"), counts[:8])  # a prefix
    assert not np.array_equal(scene_values(env, SEED + 1, 24, "n_cubes"), counts)  # the seed matters


def test_scene_values_refuse_bad_fields(env):
    with pytest.raises(ValueError, match=r"two_in_bin has no reset info field 'nope'; fields: \["):
        scene_values(env, SEED, 4, "nope")
    with pytest.raises(ValueError, match=r"info\['objects'\] of two_in_bin is not one scalar per episode"):
        scene_values(env, SEED, 4, "objects")
    with pytest.raises(ValueError, match="episodes must be an int >= 1, got 0"):
        scene_values(env, SEED, 0, "n_cubes")
    assert default_key("two_in_bin") == "n_cubes" and default_key("return_to_pad") == "start_pad"
    with pytest.raises(ValueError, match="stove_toggle' hides no discrete fact"):
        default_key("stove_toggle")
    with pytest.raises(ValueError, match="unknown task 'nope'"):
        default_key("nope")


def _result(success):
    return TaskResult("two_in_bin", tuple(bool(x) for x in success), tuple(170 for _ in success))


def test_split_by_value_counts_and_pairs():
    values = np.array([3, 4, 3, 4, 4, 3])
    base = _result([1, 0, 1, 0, 1, 0])
    other = _result([1, 1, 0, 1, 1, 1])
    split = split_by_value({"memoryless": {"two_in_bin": base}, "tf": {"two_in_bin": other}}, "two_in_bin",
                           values, base="memoryless")
    assert split["memoryless"][3]["successes"] == 2 and split["memoryless"][3]["n"] == 3
    assert split["memoryless"][4]["successes"] == 1 and "p" not in split["memoryless"][4]
    # value 4 (episodes 1, 3, 4): tf solves 1, 3, 4; memoryless only 4 -> +2 / -0
    r = split["tf"][4]
    assert (r["successes"], r["only_this"], r["only_base"]) == (3, 2, 0) and r["p"] == pytest.approx(0.5)
    # value 3 (episodes 0, 2, 5): tf 0, 5; memoryless 0, 2 -> +1 / -1
    assert (split["tf"][3]["only_this"], split["tf"][3]["only_base"]) == (1, 1)
    lo, hi = split["tf"][4]["ci95"]
    assert lo < 1.0 == hi
    pooled = pool_splits([split, split])
    assert pooled["tf"][4]["successes"] == 6 and pooled["tf"][4]["n"] == 6
    assert (pooled["tf"][4]["only_this"], pooled["tf"][4]["only_base"]) == (4, 0)
    assert pooled["tf"][4]["p"] == pytest.approx(2 * 0.5 ** 4)
    md = split_table(pooled, "two_in_bin", "n_cubes")
    assert "| 4 | 2 / 6 (33 %" in md and "+4 / −0 (p = 0.12)" in md
    # how the failures ended, with the step limit: lengths at the limit timed out, shorter ones
    # ended early (by the subgoals met when they did)
    ended = TaskResult("two_in_bin", (True, False, False, False, False, False), (90, 170, 120, 60, 170, 100),
                       (3, 1, 2, 2, 0, 1), 3)
    sp = split_by_value({"memoryless": {"two_in_bin": ended}}, "two_in_bin", values, limit=170)
    assert (sp["memoryless"][3]["timed_out"], sp["memoryless"][3]["ended_early"]) == (0, 2)  # eps 2, 5
    assert sp["memoryless"][3]["early_by_subgoals"] == {1: 1, 2: 1}
    assert (sp["memoryless"][4]["timed_out"], sp["memoryless"][4]["ended_early"]) == (2, 1)  # 1, 4 | 3
    assert sp["memoryless"][4]["early_by_subgoals"] == {2: 1}
    both = pool_splits([sp, sp])["memoryless"][4]
    assert (both["timed_out"], both["ended_early"], both["early_by_subgoals"]) == (4, 2, {2: 2})
    assert "failed: 4 timed out, 2 ended early" in split_table(pool_splits([sp, sp]), "two_in_bin", "n_cubes")
    assert "timed_out" not in pool_splits([sp, split])["memoryless"][4]  # one set without the limit
    with pytest.raises(ValueError, match="exceed the step limit 100"):
        split_by_value({"memoryless": {"two_in_bin": ended}}, "two_in_bin", values, limit=100)
    with pytest.raises(ValueError, match="has 6 episodes, the scene values 5"):
        split_by_value({"memoryless": {"two_in_bin": base}}, "two_in_bin", values[:5])
    with pytest.raises(ValueError, match=r"base variant 'x' not among \['memoryless', 'tf'\]"):
        split_by_value({"memoryless": {"two_in_bin": base}, "tf": {"two_in_bin": other}}, "two_in_bin",
                       values, base="x")
    with pytest.raises(ValueError, match="no variant has task 'two_in_bin'"):
        split_by_value({"memoryless": {}}, "two_in_bin", values)


def _write(path, results, per_episode_seeds=True, seed=SEED):
    meta = {"seed": seed, "eval_config": {"seed": seed, "per_episode_seeds": per_episode_seeds}}
    path.write_text(json.dumps({"meta": meta, "results": results_to_json(results)}))
    return path


def test_split_by_scene_cli(tmp_path, counts):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "split_by_scene", Path(__file__).resolve().parents[1] / "scripts" / "split_by_scene.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    # a policy that solves exactly the three-cube scenes, and one that solves none
    three = counts == 3
    res = {"memoryless": {"two_in_bin": _result(three)}, "never": {"two_in_bin": _result(np.zeros(24))}}
    path = _write(tmp_path / "results.json", res)
    rep = mod.main(mod.SplitArgs(runs=(path, path), task="two_in_bin", out=tmp_path / "split.json"))
    split = rep["runs"][0]["split"]
    assert split["memoryless"][3]["rate"] == 1.0 and split["memoryless"][4]["rate"] == 0.0
    n3 = int(three.sum())
    assert (split["never"][3]["only_this"], split["never"][3]["only_base"]) == (0, n3)
    assert math.isclose(split["never"][3]["p"], 2 * 0.5 ** n3)
    assert rep["pooled"]["memoryless"][3]["n"] == 2 * n3
    saved = json.loads((tmp_path / "split.json").read_text())
    assert saved["key"] == "n_cubes" and len(saved["runs"]) == 2
    with pytest.raises(ValueError, match="not a packed evaluation"):
        mod.main(mod.SplitArgs(runs=(_write(tmp_path / "b.json", res, per_episode_seeds=False),)))
    bad = json.loads(path.read_text())
    del bad["meta"]["seed"]
    (tmp_path / "c.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="meta.seed must be the evaluation's int seed base, got None"):
        mod.main(mod.SplitArgs(runs=(tmp_path / "c.json",)))
    with pytest.raises(ValueError, match="give at least one results.json"):
        mod.main(mod.SplitArgs(runs=()))


def test_split_by_scene_across_two_runs(tmp_path, counts):
    """``--across VARIANT``: two runs of the same scenes (e.g. two bundles), paired scene by scene
    per value of the hidden fact, pooled over seed sets; runs of other scenes are refused."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "split_by_scene", Path(__file__).resolve().parents[1] / "scripts" / "split_by_scene.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    three = counts == 3
    odd = np.arange(24) % 2 == 1
    old = _write(tmp_path / "old.json", {"memoryless": {"two_in_bin": _result(three)}})
    new = _write(tmp_path / "new.json", {"memoryless": {"two_in_bin": _result(odd)},
                                         "tempofit": {"two_in_bin": _result(np.ones(24))}})
    rep = mod.main(mod.SplitArgs(runs=(old, new, old, new), task="two_in_bin", across="memoryless"))
    assert rep["across"] == "memoryless" and len(rep["runs"]) == 2
    for val, m in ((3, three), (4, ~three)):
        row = rep["runs"][0]["split"]["other"][val]
        assert row["successes"] == int((odd & m).sum()) and row["n"] == int(m.sum())
        assert (row["only_this"], row["only_base"]) == (int((odd & m & ~three).sum()), int((three & m & ~odd).sum()))
        assert rep["runs"][0]["split"]["base"][val]["successes"] == int((three & m).sum())
        pooled = rep["pooled"]["other"][val]
        assert (pooled["n"], pooled["only_this"]) == (2 * row["n"], 2 * row["only_this"])
        assert math.isclose(pooled["p"], _sign_p(2 * row["only_this"], 2 * row["only_base"]))
    with pytest.raises(ValueError, match="give BASE OTHER pairs of results.json, got 3 files"):
        mod.main(mod.SplitArgs(runs=(old, new, old), across="memoryless"))
    elsewhere = _write(tmp_path / "seed2.json", {"memoryless": {"two_in_bin": _result(odd)}}, seed=SEED + 1)
    with pytest.raises(ValueError, match="are not the same scenes: meta.seed 10000 against 10001"):
        mod.main(mod.SplitArgs(runs=(old, elsewhere), across="memoryless"))
    with pytest.raises(ValueError, match=r"old.json: no variant 'tempofit' with task 'two_in_bin'"):
        mod.main(mod.SplitArgs(runs=(old, new), across="tempofit"))


def _sign_p(a, b):  # two-sided exact sign test, re-derived
    n, k = a + b, min(a, b)
    return min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n) if n else 1.0


def test_scene_report_splits_every_task_that_hides_a_fact(env, counts):
    """The report scripts/evaluate.py appends to its table (and results.json's meta.scenes): the
    same split as split_by_value on the recomputed scenes, paired against memoryless; tasks
    whose ambiguity is in time are left out."""
    from tempofit_jax.eval.scenes import scene_report

    three = counts == 3
    stove = TaskResult("stove_toggle", (True,) * 24, (130,) * 24)
    res = {"memoryless": {"two_in_bin": _result(three), "stove_toggle": stove},
           "mem": {"two_in_bin": _result(np.zeros(24)), "stove_toggle": stove}}
    text, out = scene_report(res, {"two_in_bin": env}, SEED, 24, {"two_in_bin": 340})
    assert list(out) == ["two_in_bin"] and out["two_in_bin"]["key"] == "n_cubes"
    want = split_by_value(res, "two_in_bin", counts, base="memoryless", limit=340)
    assert out["two_in_bin"]["split"] == want
    assert want["mem"][3]["only_base"] == int(three.sum()) and want["mem"][4]["only_base"] == 0
    assert "paired against `memoryless`" in text and split_table(want, "two_in_bin", "n_cubes") in text
    json.dumps(out)  # it goes into results.json as it is
    # without the memoryless row: unpaired counts
    text, out = scene_report({"mem": res["mem"]}, {"two_in_bin": env}, SEED, 24)
    assert "unpaired" in text and all("p" not in r for r in out["two_in_bin"]["split"]["mem"].values())
    assert scene_report({"memoryless": {"stove_toggle": stove}}, {}, SEED, 24) == ("", {})
    with pytest.raises(ValueError, match=r"scene_report: no env for task 'two_in_bin' \(envs: \[\]\)"):
        scene_report(res, {}, SEED, 24)
