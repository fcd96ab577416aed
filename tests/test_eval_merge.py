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
    sa, sb = ga == 3, gb == 3  # success = every subgoal met
    for i, r in enumerate(rows[:2]):
        assert (r["won"], r["lost"]) == (int((sb[i] & ~sa[i]).sum()), int((sa[i] & ~sb[i]).sum()))
        assert r["p_success"] == pytest.approx(_brute_sign_p(r["won"], r["lost"]))
    assert (rows[2]["won"], rows[2]["lost"]) == (int((sb & ~sa).sum()), int((sa & ~sb).sum()))
    assert "+%d / −%d" % (rows[2]["won"], rows[2]["lost"]) in comparison_table(rows)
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


def _run(cells: dict, seed, *, packed=True, max_steps=None, variants=None, replan=2):
    """(results, meta) as scripts/evaluate.py records them."""
    meta = {"seed": seed, "packed": packed, "eval_config": {"replan_every": replan, "num_flow_steps": 10,
                                                            "noise_scale": 1.0, "temporal_ensemble": None}}
    if max_steps is not None:
        meta["max_steps"] = max_steps
    if variants is not None:
        meta["variants"] = variants
    return cells, meta


def test_pool_seed_sets_concatenates_disjoint_sets_and_keeps_pairs(tmp_path):
    """Each pooled cell is its sets' episodes in increasing seed order (one set may come in two
    files); pairing across variants survives, so the paired counts are the sets' sums."""
    import numpy as np

    from tempofit_jax.eval.merge import pool_seed_sets
    from tempofit_jax.eval.results import paired_subgoals, paired_successes

    rng = np.random.default_rng(3)
    g = {s: rng.integers(0, 4, (2, 2, 7)) for s in (20000, 10000)}  # seed -> [variant, task, episode]
    names, tasks = ("memoryless", "span"), ("stove_toggle", "two_in_bin")
    runs = []
    for s, arr in g.items():
        for ti, t in enumerate(tasks):  # one file per task, as split runs write them
            runs.append(_run({v: {t: _g(t, arr[vi, ti])} for vi, v in enumerate(names)}, s,
                             max_steps={t: 100 + ti}))
    for i, (res, meta) in enumerate(runs):
        write_json(res, tmp_path / f"{i}.json", meta=meta)
    out, meta = pool_seed_sets([read_results(tmp_path / f"{i}.json") for i in range(len(runs))])
    assert meta["seeds"] == [10000, 20000] and meta["episodes_per_task"] == [14] and meta["parts"] == 4
    for vi, v in enumerate(names):
        for ti, t in enumerate(tasks):
            want = np.concatenate([g[10000][vi, ti], g[20000][vi, ti]])
            assert out[v][t].subgoals == tuple(int(x) for x in want)
            assert out[v][t].successes == int((want == 3).sum())
    for ti, t in enumerate(tasks):
        a, b = np.concatenate([g[s][0, ti] for s in (10000, 20000)]), np.concatenate([g[s][1, ti] for s in (10000, 20000)])
        assert paired_subgoals(out["memoryless"][t], out["span"][t]) == (int((b > a).sum()), int((b < a).sum()))
        assert paired_successes(out["memoryless"][t], out["span"][t]) == (int(((b == 3) & (a < 3)).sum()),
                                                                          int(((a == 3) & (b < 3)).sum()))
    one, _ = pool_seed_sets([read_results(tmp_path / f"{i}.json") for i in range(len(runs))],
                            variant_order=("span",), tasks=("two_in_bin",))
    assert list(one) == ["span"] and list(one["span"]) == ["two_in_bin"]


def test_pool_seed_sets_refusals():
    from tempofit_jax.eval.merge import pool_seed_sets

    t = "two_in_bin"
    a = _run({"memoryless": {t: _g(t, [1, 3])}, "span": {t: _g(t, [3, 3])}}, 10000, max_steps={t: 340})
    b = _run({"memoryless": {t: _g(t, [0, 3])}, "span": {t: _g(t, [2, 3])}}, 20000, max_steps={t: 340})
    assert pool_seed_sets([a, b])[0]["span"][t].n == 4
    with pytest.raises(ValueError, match="nothing to pool"):
        pool_seed_sets([a, a])
    with pytest.raises(ValueError, match="packed and per batch"):
        pool_seed_sets([a, _run(b[0], 20000, packed=False, max_steps={t: 340})])
    with pytest.raises(ValueError, match=r"max_steps\.two_in_bin: 340 vs 170"):
        pool_seed_sets([a, _run(b[0], 20000, max_steps={t: 170})])
    with pytest.raises(ValueError, match=r"eval_config\.replan_every"):
        pool_seed_sets([a, _run(b[0], 20000, max_steps={t: 340}, replan=5)])
    cfg = lambda c: {"span": {"type": "TempoFitConfig", "capacity": c}}
    with pytest.raises(ValueError, match=r"variants\.span\.capacity: '32' vs '16'"):
        pool_seed_sets([_run(a[0], 10000, variants=cfg(32)), _run(b[0], 20000, variants=cfg(16))])
    # a config field one part does not record (an output older than the field) is not compared
    newer = {"span": {"type": "TempoFitConfig", "capacity": 32, "write_every": 1}}
    assert pool_seed_sets([_run(a[0], 10000, variants=cfg(32)), _run(b[0], 20000, variants=newer)])[0]["span"][t].n == 4
    with pytest.raises(ValueError, match=r"cells missing from a seed set .*\(20000, 'span', 'two_in_bin'\)"):
        pool_seed_sets([a, _run({"memoryless": b[0]["memoryless"]}, 20000, max_steps={t: 340})])
    with pytest.raises(ValueError, match=r"cells missing .*\(10000, 'memoryless', 'stove_toggle'\)"):
        pool_seed_sets([a, b], tasks=("stove_toggle", t))
    with pytest.raises(ValueError, match="unknown tasks"):
        pool_seed_sets([a, b], tasks=("stove",))
    with pytest.raises(ValueError, match=r"\[3, 4\] subgoals"):
        pool_seed_sets([a, _run({"memoryless": {t: _g(t, [0, 4], 4)}, "span": {t: _g(t, [4, 4], 4)}}, 20000,
                                max_steps={t: 340})])
    with pytest.raises(ValueError, match="no seed base"):
        pool_seed_sets([a, (b[0], {})])
    # a plain merge refuses mixed protocols too
    with pytest.raises(ValueError, match=r"merge_results: parts 0 and 1 differ in max_steps\.two_in_bin"):
        merge_results([a, _run({"other": {t: _g(t, [1, 1])}}, 10000, max_steps={t: 170})])


def test_merge_script_pools_the_committed_two_in_bin_runs(tmp_path, capsys):
    """scripts/merge_results.py --pool-seeds on session 16's test and validation runs of
    span256: the pooled counts are the two files' sums, read independently from the raw JSON."""
    import importlib.util
    import json
    from pathlib import Path

    bench = Path(__file__).resolve().parents[1] / "docs" / "bench"
    files = [bench / "results_two_in_bin_span_stage5_cpu_24eps_replan2_limit2x.json",
             bench / "results_span256_val_stage5_cpu_24eps_replan2_limit2x.json"]
    spec = importlib.util.spec_from_file_location("merge_script", files[0].parents[2] / "scripts" / "merge_results.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.main(mod.MergeArgs(inputs=tuple(files), out_dir=tmp_path / "pooled", variants=("memoryless", "span256"),
                           pool_seeds=True))
    raw = [json.loads(f.read_text())["results"] for f in files]
    got = json.loads((tmp_path / "pooled" / "results.json").read_text())
    for v in ("memoryless", "span256"):
        want = sum(sum(map(bool, r[v]["two_in_bin"]["success"])) for r in raw)
        assert sum(map(bool, got["results"][v]["two_in_bin"]["success"])) == want
    assert got["meta"]["seeds"] == [10000, 20000]
    table = (tmp_path / "pooled" / "table.md").read_text()
    assert table.startswith("Pooled over seed bases 10000, 20000 (24 + 24 episodes per cell).")
    assert "Successes paired against `memoryless`" in table and "success.png" in {p.name for p in (tmp_path / "pooled").iterdir()}
    # both runs recorded their 340-step limit: how the pooled episodes ended, from the raw lists
    assert got["meta"]["max_steps"] == {"two_in_bin": 340}
    cells = []
    for v in ("memoryless", "span256"):
        ok = [bool(x) for r in raw for x in r[v]["two_in_bin"]["success"]]
        ln = [int(x) for r in raw for x in r[v]["two_in_bin"]["length"]]
        timeout = sum(1 for o, l in zip(ok, ln) if not o and l == 340)
        cells.append(f"{sum(ok)} / {timeout} / {len(ok) - sum(ok) - timeout}")
    assert "| two_in_bin (limit 340) | " + " | ".join(cells) + " |" in table
    with pytest.raises(SystemExit, match="--tasks applies with --pool-seeds only"):
        mod.main(mod.MergeArgs(inputs=tuple(files), tasks=("two_in_bin",)))


def test_compare_seed_sets_pools_every_pair_and_refuses_double_counting():
    """Three seed sets, each a (base, other) pair: the pooled comparison counts every set's
    episodes, as if one run had met them all (numpy on the concatenated arrays); one pair is a
    plain compare_runs; pairs of mismatched episodes or a repeated seed base are refused."""
    import numpy as np

    from tempofit_jax.eval.merge import compare_runs, compare_seed_sets

    rng = np.random.default_rng(11)
    seeds, tasks = (30000, 10000, 20000), ("stove_toggle", "two_in_bin")
    g = {s: rng.integers(0, 4, (2, 2, 6 + i)) for i, s in enumerate(seeds)}  # seed -> [run, task, episode]
    pairs = [(_run({"memoryless": {t: _g(t, g[s][0, ti]) for ti, t in enumerate(tasks)}}, s),
              _run({"memoryless": {t: _g(t, g[s][1, ti]) for ti, t in enumerate(tasks)}}, s)) for s in seeds]
    rows, got_seeds = compare_seed_sets(pairs)
    assert got_seeds == [10000, 20000, 30000]
    assert [r["task"] for r in rows] == ["stove_toggle", "two_in_bin", "all"]
    for ti, r in enumerate(rows[:2]):
        a = np.concatenate([g[s][0, ti] for s in sorted(seeds)])
        b = np.concatenate([g[s][1, ti] for s in sorted(seeds)])
        assert r["base"].n == r["other"].n == len(a) == 6 + 7 + 8
        assert (r["more"], r["fewer"]) == (int((b > a).sum()), int((b < a).sum()))
        assert (r["won"], r["lost"]) == (int(((b == 3) & (a < 3)).sum()), int(((a == 3) & (b < 3)).sum()))
        assert r["p"] == pytest.approx(_brute_sign_p(r["more"], r["fewer"]))
    assert rows[2]["won"] == rows[0]["won"] + rows[1]["won"] and rows[2]["lost"] == rows[0]["lost"] + rows[1]["lost"]
    one, one_seed = compare_seed_sets(pairs[:1])
    assert one_seed == [30000] and one == compare_runs(*pairs[0])
    with pytest.raises(ValueError, match="no \\(base, other\\) pair"):
        compare_seed_sets([])
    with pytest.raises(ValueError, match="pair 1: base and other met different episodes"):
        compare_seed_sets([pairs[0], (pairs[1][0], pairs[2][1])])
    with pytest.raises(ValueError, match="pairs share a seed base"):
        compare_seed_sets([pairs[0], pairs[0]])
    # a task one run lacks is left out of the pool (here: the first set's base ran stove_toggle only)
    cut = ({"memoryless": {"stove_toggle": pairs[0][0][0]["memoryless"]["stove_toggle"]}}, pairs[0][0][1])
    rows_cut, _ = compare_seed_sets([(cut, pairs[0][1]), pairs[1]])
    assert [r["task"] for r in rows_cut] == ["stove_toggle", "all"]
    with pytest.raises(ValueError, match="pair 0: the other run has no variant 'tempofit'"):
        compare_seed_sets([pairs[0], pairs[1]], other_variant="tempofit")


def test_failure_modes_split_timeouts_from_early_endings():
    """Where both runs record their step limits, compare_runs (and the pooled compare_seed_sets)
    split each run's failures into timeouts (length = limit) and early endings (a failure
    condition before the limit), with the paired split of the latter; numpy on the arrays is the
    reference, also for how far the early endings got. An episode longer than its limit is refused."""
    import numpy as np

    from tempofit_jax.eval.merge import compare_runs, compare_seed_sets, early_stage_table, failure_table
    from tempofit_jax.eval.results import failure_split

    rng = np.random.default_rng(5)
    limit = {"stove_toggle": 30, "two_in_bin": 40}

    def cell(t, n, lim):
        ok = rng.random(n) < 0.4
        length = np.where(rng.random(n) < 0.5, lim, rng.integers(3, lim, n))
        length = np.where(ok, rng.integers(3, lim + 1, n), length)
        goals = np.where(ok, 3, rng.integers(0, 3, n))
        return TaskResult(t, tuple(map(bool, ok)), tuple(map(int, length)), tuple(map(int, goals)), 3)

    def run(seed, lims):
        return ({"memoryless": {t: cell(t, 9, lims[t]) for t in limit}},
                {"seed": seed, "packed": True, "max_steps": dict(lims)})

    other_lim = {t: 2 * l for t, l in limit.items()}  # the other run ran twice the limits
    pairs = [(run(s, limit), run(s, other_lim)) for s in (10000, 20000)]
    for rows, sets in ((compare_runs(*pairs[0]), pairs[:1]), (compare_seed_sets(pairs)[0], pairs)):
        ref = {}
        for ti, t in enumerate(limit):
            masks = []
            for k, lims in ((0, limit), (1, other_lim)):
                ok = np.concatenate([np.asarray(p[k][0]["memoryless"][t].success) for p in sets])
                ln = np.concatenate([np.asarray(p[k][0]["memoryless"][t].length) for p in sets])
                masks.append((~ok & (ln == lims[t]), ~ok & (ln < lims[t])))
            ref[t] = masks
            r = rows[ti]
            assert r["timeouts"] == (int(masks[0][0].sum()), int(masks[1][0].sum()))
            assert r["early"] == (int(masks[0][1].sum()), int(masks[1][1].sum()))
            assert (r["early_more"], r["early_fewer"]) == (int((masks[1][1] & ~masks[0][1]).sum()),
                                                           int((masks[0][1] & ~masks[1][1]).sum()))
            assert r["p_early"] == pytest.approx(_brute_sign_p(r["early_more"], r["early_fewer"]))
            assert r["base"].successes + r["timeouts"][0] + r["early"][0] == r["base"].n
            goals = [np.concatenate([np.asarray(p[k][0]["memoryless"][t].subgoals) for p in sets]) for k in (0, 1)]
            assert [e["k"] for e in r["early_upto"]] == [0, 1]  # k = 2 of 3 would be every early ending
            for e in r["early_upto"]:
                b, o = masks[0][1] & (goals[0] <= e["k"]), masks[1][1] & (goals[1] <= e["k"])
                assert (e["base"], e["other"], e["more"], e["fewer"]) == (
                    int(b.sum()), int(o.sum()), int((o & ~b).sum()), int((b & ~o).sum()))
                assert e["p"] == pytest.approx(_brute_sign_p(e["more"], e["fewer"]))
                assert f"| {t} | k = {e['k']} of 3 | {e['base']} | {e['other']} | +{e['more']} / −{e['fewer']} (" \
                    in early_stage_table(rows, "a", "b")
        assert "early_upto" not in rows[-1]  # tasks may differ in their subgoal counts
        assert rows[-1]["early"] == tuple(sum(rows[i]["early"][k] for i in range(2)) for k in (0, 1))
        assert rows[-1]["early_more"] == rows[0]["early_more"] + rows[1]["early_more"]
        table = failure_table(rows, "a", "b")
        assert f"| all | {rows[-1]['base'].successes} / {rows[-1]['timeouts'][0]} / {rows[-1]['early'][0]} |" in table
    # no step limits recorded: no failure modes, no table
    bare = [((res, {"seed": m["seed"], "packed": True}), o) for (res, m), o in pairs[:1]]
    assert "early" not in compare_runs(*bare[0])[0] and failure_table(compare_runs(*bare[0])) == ""
    assert early_stage_table(compare_runs(*bare[0])) == ""
    r0 = TaskResult("two_in_bin", (False, True), (41, 12))
    with pytest.raises(ValueError, match=r"failure_split\(two_in_bin\): episode lengths up to 41 exceed the step limit 40"):
        failure_split(r0, 40)
    with pytest.raises(ValueError, match="limit must be an int >= 1, got 0"):
        failure_split(r0, 0)


def test_compare_runs_pairs_the_memory_decision_across_seed_sets():
    """Where both runs record per-episode decisions (1 right, -1 wrong, 0 none), the rows carry
    each run's right choices and the paired split of right choices (numpy on the concatenated
    sets); a task without decisions gets none and stays out of the pooled line; the table
    prints them and is empty when no task recorded a decision."""
    import numpy as np

    from tempofit_jax.eval.merge import compare_seed_sets, decision_table

    rng = np.random.default_rng(5)
    seeds = (40000, 41000)
    d = {s: rng.integers(-1, 2, (2, 7 + i)) for i, s in enumerate(seeds)}  # seed -> [run, episode]

    def cell(dec):
        return TaskResult("stove_toggle", tuple(x == 1 for x in dec), tuple(5 for _ in dec),
                          tuple(int(x == 1) for x in dec), 1, decision=tuple(int(x) for x in dec))

    pairs = [(_run({"memoryless": {"stove_toggle": cell(d[s][0]), "two_drawers": _g("two_drawers", [3, 1])}}, s),
              _run({"memoryless": {"stove_toggle": cell(d[s][1]), "two_drawers": _g("two_drawers", [0, 2])}}, s))
             for s in seeds]
    rows, _ = compare_seed_sets(pairs)
    a = np.concatenate([d[s][0] for s in seeds]) == 1
    b = np.concatenate([d[s][1] for s in seeds]) == 1
    stove, drawers, every = rows
    assert stove["right"] == (int(a.sum()), int(b.sum()))
    assert (stove["right_more"], stove["right_fewer"]) == (int((b & ~a).sum()), int((a & ~b).sum()))
    assert stove["p_right"] == pytest.approx(_brute_sign_p(stove["right_more"], stove["right_fewer"]))
    assert "right" not in drawers
    assert every["decision_tasks"] == ["stove_toggle"] and every["right"] == stove["right"]
    assert (every["right_more"], every["right_fewer"]) == (stove["right_more"], stove["right_fewer"])
    table = decision_table(rows, "ml", "tf")
    assert f"| stove_toggle | {int(a.sum())} / {len(a)} | {int(b.sum())} / {len(b)} |" in table
    assert "two_drawers" not in table and "all (stove_toggle)" in table
    plain = [{k: v for k, v in r.items() if k not in ("right", "right_more", "right_fewer", "p_right")} for r in rows]
    assert decision_table(plain) == ""
