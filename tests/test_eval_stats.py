"""Wilson intervals, results pooling, the report writers and the variant table."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from tempofit_jax.config import TempoFitConfig, default_memory_layers
from tempofit_jax.eval.report import bar_plot, markdown_table, write_json
from tempofit_jax.eval.cli import control_summary
from tempofit_jax.eval.results import TaskResult, paired_subgoals, pooled, results_from_json
from tempofit_jax.eval.variants import describe, paper_variants, select
from tempofit_jax.eval.wilson import format_p, intervals_overlap, sign_test, wilson_interval


def _coverage(n, p, z=1.959963984540054):
    """Exact coverage of the interval for Binomial(n, p), float64."""
    cov = 0.0
    for k in range(n + 1):
        lo, hi = wilson_interval(k, n, z)
        if lo <= p <= hi:
            cov += math.comb(n, k) * p ** k * (1 - p) ** (n - k)
    return cov


def test_wilson_known_values():
    # textbook value: 8/10 -> (0.4902, 0.9433)
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    lo, hi = wilson_interval(0, 20)
    assert lo == 0.0 and hi == pytest.approx(0.1611, abs=1e-4)
    lo, hi = wilson_interval(20, 20)
    assert hi == 1.0 and lo == pytest.approx(1 - 0.1611, abs=1e-4)


def test_wilson_is_a_score_interval():
    # the bounds are the roots of (p_hat - p)^2 = z^2 p (1-p) / n
    z = 1.959963984540054
    for k, n in [(3, 7), (11, 40), (49, 50)]:
        ph = k / n
        for p in wilson_interval(k, n):
            if 0 < p < 1:
                assert (ph - p) ** 2 == pytest.approx(z * z * p * (1 - p) / n, rel=1e-9)


def test_wilson_coverage_near_nominal():
    for n, p in [(30, 0.5), (50, 0.8), (100, 0.9)]:
        assert _coverage(n, p) > 0.92


def test_wilson_rejects_bad_counts():
    with pytest.raises(ValueError, match="n must be"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="successes"):
        wilson_interval(5, 4)
    assert intervals_overlap((0.1, 0.5), (0.5, 0.9)) and not intervals_overlap((0.1, 0.4), (0.5, 0.9))


def _results():
    rng = np.random.default_rng(0)
    out = {}
    for v, p in [("memoryless", 0.4), ("tempofit", 0.8)]:
        out[v] = {t: TaskResult(t, tuple(bool(b) for b in rng.random(12) < p),
                                tuple(int(l) for l in rng.integers(10, 80, 12)))
                  for t in ("stove_toggle", "return_to_pad")}
    return out


def test_pooled_and_json_round_trip(tmp_path):
    res = _results()
    m = pooled(res["tempofit"])
    assert m.n == 24
    assert m.successes == sum(res["tempofit"][t].successes for t in res["tempofit"])
    assert m.mean_length == pytest.approx(np.mean(sum((list(r.length) for r in res["tempofit"].values()), [])))
    write_json(res, tmp_path / "r.json", meta={"episodes": 12})
    raw = json.loads((tmp_path / "r.json").read_text())
    assert raw["meta"] == {"episodes": 12}
    back = results_from_json(raw["results"])
    assert back == res
    with pytest.raises(ValueError, match="equal count"):
        TaskResult("x", (True,), (1, 2))


def test_subgoals_summary_and_json(tmp_path):
    """Graded progress: the mean fraction is re-derived by hand, survives JSON, shows up as a
    third table, and malformed counts are refused."""
    a = TaskResult("stove_toggle", (False, True, False, False), (9, 5, 9, 9), (1, 3, 0, 2), 3)
    b = TaskResult("stove_toggle", (False,) * 4, (9,) * 4, (0, 0, 1, 0), 3)
    assert a.subgoal_frac == pytest.approx((1 + 3 + 0 + 2) / (4 * 3))
    assert TaskResult("x", (True,), (1,)).subgoal_frac is None
    res = {"memoryless": {"stove_toggle": b}, "tempofit": {"stove_toggle": a}}
    write_json(res, tmp_path / "g.json")
    assert results_from_json(json.loads((tmp_path / "g.json").read_text())["results"]) == res
    md = markdown_table(res)
    assert "Subgoals met" in md and "| stove_toggle [3] | 0.083 | 0.500 |" in md
    # paired: tempofit ahead in episodes 0, 1, 3, behind in 2; p = 2 (1 + 4) / 2^4
    assert paired_subgoals(b, a) == (3, 1) and paired_subgoals(a, b) == (1, 3)
    assert "| stove_toggle | +3 / -1 (p = 0.625) |" in md and "| **all** | +3 / -1 (p = 0.625) |" in md
    assert "Successes paired against `memoryless`" in md and "| stove_toggle | +1 / -0 (p = 1.000) |" in md
    line = control_summary(res, task="stove_toggle")
    assert "ahead in 3, behind in 1 episodes (sign test p = 0.625): no significant difference" in line
    with pytest.raises(ValueError, match="subgoals must be"):
        TaskResult("x", (True, False), (1, 2), (1, 4), 3)
    with pytest.raises(ValueError, match="subgoals must be"):
        TaskResult("x", (True, False), (1, 2), (1,), 3)


def test_sign_test_exact():
    """Two-sided exact sign test against closed forms."""
    assert sign_test(7, 0) == pytest.approx(2 * 0.5 ** 7) == sign_test(0, 7)
    assert sign_test(5, 5) == 1.0 and sign_test(0, 0) == 1.0
    assert sign_test(2, 8) == pytest.approx(2 * (1 + 10 + 45) / 2 ** 10)
    assert sign_test(1, 9) < sign_test(2, 8) < sign_test(3, 7)
    with pytest.raises(ValueError, match="counts must be"):
        sign_test(-1, 2)



def test_format_p_keeps_small_p_values_visible():
    assert format_p(0.625) == "0.625" and format_p(1.0) == "1.000" and format_p(0.001) == "0.001"
    # two-sided, 40 / 0: 2 * 2 ** -40 = 1.8e-12, which must not print as 0.000
    assert format_p(sign_test(40, 0)) == "1.8e-12" and float(format_p(sign_test(40, 0))) == pytest.approx(2 ** -39, rel=0.02)
    assert format_p(0.0) == "0.0e+00"
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="format_p"):
            format_p(bad)


def test_sign_test_past_float_range():
    """Pooled seed sets give more than 1,023 discordant pairs, where 2.0 ** n overflows: the test
    must still be exact, checked against a log-space sum of the binomial terms."""
    def ref(w, l):
        n, k = w + l, min(w, l)
        logs = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) - n * math.log(2)
                for i in range(k + 1)]
        top = max(logs)
        return min(1.0, 2 * math.exp(top) * sum(math.exp(x - top) for x in logs))
    for w, l in [(1100, 900), (560, 500), (700, 420), (2000, 2000)]:
        assert sign_test(w, l) == pytest.approx(ref(w, l), rel=1e-9) == sign_test(l, w)
    assert sign_test(3000, 0) == 0.0  # 2 ** -2999 lies below the smallest float

def test_markdown_and_plot(tmp_path):
    res = _results()
    md = markdown_table(res)
    r = res["memoryless"]["stove_toggle"]
    lo, hi = r.ci
    assert f"{100 * r.rate:.1f} [{100 * lo:.0f}, {100 * hi:.0f}]" in md
    assert "| **mean** |" in md and "12 episodes" in md
    assert md.count("| stove_toggle |") == 3  # success, length and paired-success tables
    from tempofit_jax.eval.results import paired_successes
    won, lost = paired_successes(res["memoryless"]["stove_toggle"], res["tempofit"]["stove_toggle"])
    m, t = res["memoryless"]["stove_toggle"].success, res["tempofit"]["stove_toggle"].success
    assert (won, lost) == (sum(b and not a for a, b in zip(m, t)), sum(a and not b for a, b in zip(m, t)))
    assert f"| stove_toggle | +{won} / -{lost} (p = {format_p(sign_test(won, lost))}) |" in md
    bar_plot(res, tmp_path / "bars.png")
    assert (tmp_path / "bars.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_markdown_failure_table_per_variant():
    """With the step limits, the report says how every cell's episodes ended: successes,
    failures that ran to the limit, failures the task ended before it (numpy reference); a
    task without a limit is refused by name."""
    limits = {"stove_toggle": 60, "return_to_pad": 45}
    res = {v: {t: TaskResult(t, r.success, tuple(min(l, limits[t]) for l in r.length)) for t, r in per.items()}
           for v, per in _results().items()}
    md = markdown_table(res, limits=limits)
    assert "How episodes ended" not in markdown_table(res)
    kinds = np.zeros(2, int)  # the data hold both kinds of failure
    for t, lim in limits.items():
        cells = []
        for v in res:
            ok, ln = np.asarray(res[v][t].success), np.asarray(res[v][t].length)
            timeout, early = int((~ok & (ln == lim)).sum()), int((~ok & (ln < lim)).sum())
            kinds += (timeout, early)
            cells.append(f"{ok.sum()} / {timeout} / {early}")
        assert f"| {t} (limit {lim}) | " + " | ".join(cells) + " |" in md
    assert (kinds > 0).all(), kinds
    with pytest.raises(ValueError, match=r"limits has no step limit for tasks \['return_to_pad'\]"):
        markdown_table(res, limits={"stove_toggle": 60})


def test_paper_variants_rows():
    depth = 12
    v = paper_variants(depth)
    assert not v["memoryless"].enabled
    assert v["tempofit"] == TempoFitConfig()
    assert v["no_fgtb"].fgtb is False and v["qk"].retrieval == "qk"
    assert v["concat"].injection == "concat" and v["residual_no_norm"].injection == "residual"
    assert v["layers_all"].layers == tuple(range(12))
    assert v["layers_lower"].layers == tuple(range(6)) and v["layers_upper"].layers == tuple(range(6, 12))
    assert v["layers_default"].layers == default_memory_layers(12)
    assert [v[f"C{c}"].capacity for c in (4, 8, 16, 32)] == [4, 8, 16, 32]
    assert v["beta_0.5"].beta == 0.5
    from tempofit_jax.eval.variants import FrameStacking, all_variants
    assert all_variants(depth)["framestack_4"] == FrameStacking(4) and set(v) < set(all_variants(depth))
    w4 = all_variants(depth)["write_every_4"]
    assert w4 == dataclasses.replace(v["tempofit"], write_every=4) and "write every 4" in describe(w4, depth)
    # every row resolves against the model depth
    for cfg in v.values():
        if cfg.enabled:
            cfg.resolved_layers(depth)
    with pytest.raises(ValueError, match="unknown variant"):
        select(v, ["tempofit", "nope"])


def test_wilson_contains_its_point_estimate_exactly():
    # regression: wilson_interval(0, 7) gave lo = 2.8e-17 > p = 0 (a negative error bar in plots)
    for n in range(1, 300):
        for k in (0, 1, n // 2, n - 1, n):
            lo, hi = wilson_interval(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0, (k, n, lo, hi)
        assert wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0


def test_plot_with_all_zero_and_all_one_cells(tmp_path):
    res = {"a": {"stove_toggle": TaskResult("stove_toggle", (False,) * 7, (5,) * 7)},
           "b": {"stove_toggle": TaskResult("stove_toggle", (True,) * 7, (5,) * 7)}}
    bar_plot(res, tmp_path / "edge.png")
    assert (tmp_path / "edge.png").exists()


def test_decisions_and_handover_in_results_and_tables(tmp_path):
    """Per-episode memory decisions and handover steps: counted, paired, tabled, round-tripped;
    bad values refused naming the field."""
    from tempofit_jax.eval.results import paired_decisions

    ml = TaskResult("return_to_pad", (False,) * 5, (190,) * 5, (2,) * 5, 3, (98,) * 5, (1, -1, 0, -1, 1))
    tf = TaskResult("return_to_pad", (False,) * 4 + (True,), (190,) * 4 + (150,), (2,) * 4 + (3,), 3, (98,) * 5,
                    (1, 1, 1, 0, 1))
    assert ml.decisions == (2, 2, 1) and tf.decisions == (4, 0, 1) and tf.handed_over == 5
    assert paired_decisions(ml, tf) == (2, 0) and paired_decisions(tf, ml) == (0, 2)
    res = {"memoryless": {"return_to_pad": ml}, "tempofit": {"return_to_pad": tf}}
    write_json(res, tmp_path / "d.json")
    assert results_from_json(json.loads((tmp_path / "d.json").read_text())["results"]) == res
    md = markdown_table(res)
    assert "| return_to_pad | 2 / 2 / 1 | 4 / 0 / 1 |" in md
    assert "Right choices paired against `memoryless`" in md and "| return_to_pad | +2 / -0 (p = 0.500) |" in md
    with pytest.raises(ValueError, match="decision must be"):
        TaskResult("x", (True, False), (1, 2), decision=(1, 2))
    with pytest.raises(ValueError, match="handover must be"):
        TaskResult("x", (True, False), (1, 2), handover=(0, 5))
    with pytest.raises(ValueError, match="both results need per-episode decisions"):
        paired_decisions(TaskResult("x", (True,), (1,)), ml)
