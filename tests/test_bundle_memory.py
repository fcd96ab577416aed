"""A bundle's measured memory (``memory.json``, ``eval.bundle_memory``): written atomically,
read strictly, and the setting every tool takes by name (the evaluate row ``bundle``, the main
job's TempoFit column, ``serve_policy --bundle-memory``). No rollout compiles here."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from tempofit_jax.config import MEMORYLESS, TempoFitConfig
from tempofit_jax.convert.atomic import DestinationExistsError
from tempofit_jax.eval.bundle import BUNDLE_FILES, load_bundle
from tempofit_jax.eval.bundle import make_bundle
from tempofit_jax.eval.bundle_memory import (MEMORY_FILE, MemoryRecord, TaskMemory, load_memory_config,
                                             load_memory_record, measured_evidence, memory_config_from_json,
                                             memory_config_to_json, save_memory_config, set_task_memory)
from tempofit_jax.eval.results import TaskResult
from tempofit_jax.eval.wilson import format_p, sign_test
from tempofit_jax.eval.cli import EvaluateArgs, check_save_memory, resolve_search_base, run_per_task, run_variants
from tempofit_jax.eval.demo import BUNDLED_POLICY, demo_memory, measured_note
from tempofit_jax.eval.variants import all_variants, resolve_rows

CFG = TempoFitConfig(layers=(9, 10, 11), capacity=32, write_every=2, load="v", fgtb=False)


@pytest.fixture(scope="module")
def bundled():
    return load_bundle(BUNDLED_POLICY)


def _bare_copy(tmp_path):
    """The bundled policy's files (linked) in a fresh directory, without its memory.json."""
    d = tmp_path / "bundle"
    d.mkdir()
    for f in (*BUNDLE_FILES, "train_config.json"):
        (d / f).symlink_to(BUNDLED_POLICY / f)
    return d


def test_round_trip_every_field_and_atomic(tmp_path):
    d = tmp_path / "b"
    d.mkdir()
    path = save_memory_config(d, CFG, "measured somewhere", depth=12)
    doc = json.loads(path.read_text())
    assert set(doc["tempofit"]) == {f.name for f in dataclasses.fields(TempoFitConfig)}  # every field
    assert doc["tempofit"]["layers"] == [9, 10, 11] and doc["evidence"] == "measured somewhere"
    got = load_memory_config(d, depth=12)
    assert got == CFG and isinstance(got.layers, tuple)
    assert load_memory_record(d, depth=12) == MemoryRecord(CFG, "measured somewhere", {})
    # the paper default (layers None: resolved per decoder) round-trips too
    assert memory_config_from_json(memory_config_to_json(TempoFitConfig())) == TempoFitConfig()
    assert load_memory_config(tmp_path) is None  # no file: no recorded memory
    assert load_memory_record(tmp_path) is None
    # an existing file is kept unless forced; nothing half-written is left beside it
    with pytest.raises(DestinationExistsError, match="memory.json exists"):
        save_memory_config(d, TempoFitConfig(), depth=12)
    assert load_memory_config(d) == CFG
    save_memory_config(d, TempoFitConfig(capacity=4), depth=12, force=True)
    assert load_memory_config(d) == TempoFitConfig(capacity=4)
    assert sorted(p.name for p in d.iterdir()) == [MEMORY_FILE]
    # what cannot be read back is never written
    with pytest.raises(ValueError, match=r"layers \(9, 10, 11\) has indices \[9, 10, 11\] outside \[0, 4\)"):
        save_memory_config(d, CFG, depth=4, force=True)
    with pytest.raises(ValueError, match="cfg must be an enabled TempoFitConfig"):
        save_memory_config(d, TempoFitConfig(enabled=False), force=True)
    assert load_memory_config(d) == TempoFitConfig(capacity=4)
    with pytest.raises(FileNotFoundError, match="bundle directory .* does not exist"):
        save_memory_config(tmp_path / "nowhere", CFG)


@pytest.mark.parametrize("edit, match", [
    (lambda d: d["tempofit"].update(capacty=8), r"unknown TempoFitConfig fields \['capacty'\]"),
    (lambda d: d["tempofit"].pop("write_every"), r"missing TempoFitConfig fields \['write_every'\]"),
    (lambda d: d["tempofit"].update(capacity="32"), r"tempofit.capacity must be an int, got '32'"),
    (lambda d: d["tempofit"].update(capacity=True), r"tempofit.capacity must be an int, got True"),
    (lambda d: d["tempofit"].update(fgtb=0), r"tempofit.fgtb must be true or false, got 0"),
    (lambda d: d["tempofit"].update(layers=[9, "10"]), r"tempofit.layers must be a list of ints"),
    (lambda d: d["tempofit"].update(beta="x"), r"tempofit.beta must be a number, got 'x'"),
    (lambda d: d["tempofit"].update(load=1), r"tempofit.load must be a string, got 1"),
    (lambda d: d["tempofit"].update(load="q"), r"TempoFitConfig.load must be 'kv', 'k' or 'v', got 'q'"),
    (lambda d: d["tempofit"].update(capacity=0), r"TempoFitConfig.capacity must be >= 1, got 0"),
    (lambda d: d["tempofit"].update(enabled=False), r"tempofit.enabled is false"),
    (lambda d: d["tempofit"].update(layers=[9, 12]), r"indices \[12\] outside \[0, 12\)"),
    (lambda d: d.update(format=2), r"format must be 1, got 2"),
    (lambda d: d.update(note="x"), r"unknown keys \['note'\]"),
    (lambda d: d.update(evidence=3), r"evidence must be a string, got 3"),
    (lambda d: d.update(tempofit=[1]), r"tempofit must be an object of TempoFitConfig fields"),
])
def test_a_bad_file_is_an_error_naming_the_file_and_field(tmp_path, edit, match):
    doc = memory_config_to_json(CFG, "e")
    edit(doc)
    (tmp_path / MEMORY_FILE).write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=match) as e:
        load_memory_config(tmp_path, depth=12)
    assert str(tmp_path / MEMORY_FILE) in str(e.value)


def test_not_json_is_an_error_naming_the_file(tmp_path):
    (tmp_path / MEMORY_FILE).write_text("{layers: 9-11")
    with pytest.raises(ValueError, match=rf"{MEMORY_FILE}: not valid JSON"):
        load_memory_config(tmp_path)


def test_the_bundled_policy_records_the_setting_measured_for_it(bundled, tmp_path):
    assert bundled.memory == CFG  # docs/RESULTS.md, session 44: no FGTB on the stove
    evidence = json.loads((BUNDLED_POLICY / MEMORY_FILE).read_text())["evidence"]
    assert "stove_toggle" in evidence and bundled.memory_evidence == evidence
    bare = load_bundle(_bare_copy(tmp_path))
    assert bare.memory is None and bare.memory_evidence == "" and bare.model == bundled.model
    # the evidence goes with a memory only
    with pytest.raises(ValueError, match="memory_evidence must be a string, and empty without a memory"):
        make_bundle(bare.params, bare.model, bare.norm, bare.tokenizer, memory_evidence="measured")
    with pytest.raises(ValueError, match="memory_evidence must be a string"):
        make_bundle(bare.params, bare.model, bare.norm, bare.tokenizer, memory=CFG, memory_evidence=3)
    # the main job prints it under its few-episode table when its column is the bundle's memory
    note = measured_note(bundled, "bundle")
    assert note is not None and note.endswith(evidence) and "few episodes per task" in note
    assert measured_note(bundled, "paper") is None and measured_note(bare, "bundle") is None
    quiet = make_bundle(bare.params, bare.model, bare.norm, bare.tokenizer, memory=CFG)  # no evidence line
    assert quiet.memory_evidence == "" and measured_note(quiet, "bundle") is None
    # a broken file is refused when the bundle loads, not when a tool first asks for it
    (tmp_path / "bundle" / MEMORY_FILE).write_text(json.dumps(memory_config_to_json(TempoFitConfig(layers=(20,)))))
    with pytest.raises(ValueError, match=r"bundle/memory.json: TempoFitConfig.layers \(20,\) has indices \[20\]"):
        load_bundle(tmp_path / "bundle")


def test_tools_take_the_bundles_memory_by_name(bundled, tmp_path):
    bare = load_bundle(_bare_copy(tmp_path))
    # evaluate: the row `bundle`, in the order given, beside Table IV rows and --custom rows
    rows = run_variants(EvaluateArgs(variants=("memoryless", "bundle", "tempofit"),
                                     custom=("mine:capacity=4",)), bundled)
    assert list(rows) == ["memoryless", "bundle", "tempofit", "mine"]
    assert rows["bundle"] == CFG and rows["tempofit"] == TempoFitConfig() == all_variants(12)["tempofit"]
    assert "bundle" not in run_variants(EvaluateArgs(variants=("all",)), bundled)  # not a Table IV row
    with pytest.raises(ValueError, match="EvaluateArgs.custom: the name 'bundle' .* is already a row"):
        run_variants(EvaluateArgs(variants=("bundle",), custom=("bundle:capacity=4",)), bundled)
    for ask in (lambda: run_variants(EvaluateArgs(variants=("memoryless", "bundle")), bare),
                lambda: demo_memory(bare, "bundle")):
        with pytest.raises(ValueError, match=rf"memory was asked for, but .*bundle/{MEMORY_FILE} does not exist"):
            ask()
    # the shared resolver (probe_choice.py uses it too) names its caller in every error
    assert resolve_rows(("bundle", "memoryless"), (), 12, bundle=bundled) == {"bundle": CFG,
                                                                           "memoryless": all_variants(12)["memoryless"]}
    with pytest.raises(ValueError, match=r"probe_choice: --variants: 'bundle' names .* no bundle was given"):
        resolve_rows(("bundle",), (), 12, where="probe_choice: --variants")
    with pytest.raises(ValueError, match=r"probe_choice: --variants 'bundle': the bundle's measured memory"):
        resolve_rows(("bundle",), (), 12, bundle=bare, where="probe_choice: --variants")
    with pytest.raises(ValueError, match=r"probe_choice: --custom: the name 'memoryless' .* is already a row"):
        resolve_rows(("memoryless",), ("memoryless:capacity=4",), 12, custom_where="probe_choice: --custom")
    with pytest.raises(ValueError, match=r"unknown variant\(s\) \['bundel'\]"):
        resolve_rows(("bundel",), (), 12, bundle=bundled)
    with pytest.raises(ValueError, match=r"indices \[12\] outside \[0, 12\)"):
        resolve_rows((), ("top:layers=11-12",), 12)
    # the search may start from it (the paper's default is a weak start for this policy)
    assert resolve_search_base(EvaluateArgs(search_base="bundle"), bundled) == CFG
    assert resolve_search_base(EvaluateArgs(search_base="capacity=4"), bundled) == TempoFitConfig(capacity=4)
    assert resolve_search_base(EvaluateArgs(), bundled) is None
    with pytest.raises(ValueError, match=r"EvaluateArgs.search_base 'bundle': .* does not exist"):
        resolve_search_base(EvaluateArgs(search_base="bundle"), bare)
    with pytest.raises(ValueError, match=r"search_base \(field=value,... or 'bundle'\).*unknown field 'bundel'"):
        resolve_search_base(EvaluateArgs(search_base="bundel=1"), bundled)
    # the main job: auto takes the bundle's where it has one, else the paper's; paper is the paper's
    assert demo_memory(bundled, "auto") == (CFG, "bundle") == demo_memory(bundled, "bundle")
    assert demo_memory(bundled, "paper") == (TempoFitConfig(), "paper") == demo_memory(bare, "auto")
    with pytest.raises(ValueError, match="DemoArgs.memory must be 'auto', 'bundle' or 'paper', got 'best'"):
        demo_memory(bundled, "best")


def test_serving_the_bundles_memory(tmp_path):
    from tempofit_jax.serving.launch import ServeArgs, make_server

    with pytest.raises(ValueError, match="bundle_memory reads a bundle's memory.json; it cannot go with"):
        make_server(ServeArgs(random_init=True, config="pi0_tiny", tokenizer="x", bundle_memory=True))
    with pytest.raises(ValueError, match=rf"ServeArgs.bundle_memory: .*bundle/{MEMORY_FILE} does not exist"):
        make_server(ServeArgs(bundle=str(_bare_copy(tmp_path)), bundle_memory=True))
    srv = make_server(ServeArgs(bundle=str(BUNDLED_POLICY), bundle_memory=True, max_sessions=1))
    meta = srv._metadata  # what every client receives first
    assert meta["tempofit_source"] == "bundle"
    assert meta["tempofit_evidence"] == load_memory_record(BUNDLED_POLICY).evidence != ""
    assert TempoFitConfig(**{**meta["tempofit"], "layers": tuple(meta["tempofit"]["layers"])}) == CFG
    srv2 = make_server(ServeArgs(bundle=str(BUNDLED_POLICY), max_sessions=1))  # --tempofit.* as given
    meta2 = srv2._metadata
    assert meta2["tempofit_source"] == "args" and meta2["tempofit"]["capacity"] == TempoFitConfig().capacity
    assert "tempofit_evidence" not in meta2


def test_the_evidence_line_pairs_the_row_with_memoryless():
    rng = np.random.default_rng(3)
    n = 40
    a, b = rng.random(n) < 0.5, rng.random(n) < 0.3
    da, db = rng.choice([-1, 0, 1], n), rng.choice([-1, 0, 1], n)
    res = {"memoryless": {"stove_toggle": TaskResult("stove_toggle", tuple(b), (10,) * n, decision=tuple(db)),
                          "two_in_bin_open": TaskResult("two_in_bin_open", (True, False), (5, 5))},
           "mine": {"stove_toggle": TaskResult("stove_toggle", tuple(a), (10,) * n, decision=tuple(da)),
                    "two_in_bin_open": TaskResult("two_in_bin_open", (True, True), (5, 5))}}
    line = measured_evidence(res, "mine", seed=7, handover=True, max_steps={"stove_toggle": 260, "two_in_bin_open": 260},
                             environment={"commit": "0123456789abcdef", "dirty": False, "backend": "gpu",
                                          "device_kind": ["NVIDIA H100 80GB HBM3"], "deterministic": True})
    w, l = int((a & ~b).sum()), int((b & ~a).sum())
    rw, rl = int(((da == 1) & (db != 1)).sum()), int(((db == 1) & (da != 1)).sum())
    assert (f"stove_toggle {a.sum()}/{n} vs memoryless {b.sum()} (+{w} / -{l}, p = {format_p(sign_test(w, l))}), "
            f"right at the decision {(da == 1).sum()} vs {(db == 1).sum()} (+{rw} / -{rl}, "
            f"p = {format_p(sign_test(rw, rl))})") in line
    assert "two_in_bin_open 2/2 vs memoryless 1 (+1 / -0, p = 1" in line and "right at" not in line.split(";")[1]
    assert line.endswith("Seed base 7, from the expert handover, step limits 260; commit 0123456789ab, gpu, "
                         "NVIDIA H100 80GB HBM3, deterministic.")
    with pytest.raises(ValueError, match=r"row 'theirs' is not in the results"):
        measured_evidence(res, "theirs", seed=7, handover=False, max_steps={})


def test_save_memory_is_checked_before_anything_runs(bundled, tmp_path):
    rows = run_variants(EvaluateArgs(variants=("memoryless", "bundle")), bundled)
    ok = EvaluateArgs(save_memory="bundle", save_memory_dir=tmp_path)
    assert check_save_memory(ok, bundled, rows) == tmp_path
    assert check_save_memory(EvaluateArgs(), bundled, rows) is None
    assert check_save_memory(EvaluateArgs(save_memory="searched", search=True, save_memory_dir=tmp_path),
                             bundled, rows) == tmp_path
    for args, match in [
        (EvaluateArgs(save_memory="tempofit", save_memory_dir=tmp_path), r"'tempofit' is not a row of this run"),
        (EvaluateArgs(save_memory="memoryless", save_memory_dir=tmp_path), r"row 'memoryless' has no TempoFit memory"),
        (EvaluateArgs(save_memory="searched", save_memory_dir=tmp_path), r"'searched' needs --search"),
        (EvaluateArgs(save_memory="searched", search=True, search_per_task=True, save_memory_dir=tmp_path),
         r"not --search-per-task"),
        (EvaluateArgs(save_memory="bundle", save_memory_dir=tmp_path / "nowhere"), r"save_memory_dir: .* is not a directory"),
    ]:
        with pytest.raises(ValueError, match=match):
            check_save_memory(args, bundled, rows)
    # the bundled policy already records one: kept unless forced
    with pytest.raises(DestinationExistsError, match="memory.json exists"):
        check_save_memory(EvaluateArgs(save_memory="bundle"), bundled, rows)
    assert check_save_memory(EvaluateArgs(save_memory="bundle", save_memory_force=True), bundled, rows) == BUNDLED_POLICY


ENTRY = "two_in_bin: memoryless 136 vs 123 of 192 (made up for the test)"


def test_per_task_entries_round_trip_and_are_added_atomically(tmp_path):
    d = tmp_path / "b"
    d.mkdir()
    with pytest.raises(FileNotFoundError, match="set_task_memory: .*memory.json does not exist"):
        set_task_memory(d, "two_in_bin", None, ENTRY)
    save_memory_config(d, CFG, "the bundle's own", depth=12)
    set_task_memory(d, "two_in_bin", None, ENTRY, depth=12)
    other = TempoFitConfig(capacity=8)
    set_task_memory(d, "two_drawers", other, "drawers measured", depth=12)
    doc = json.loads((d / MEMORY_FILE).read_text())
    assert doc["tasks"]["two_in_bin"] == {"tempofit": None, "evidence": ENTRY}
    assert set(doc["tasks"]["two_drawers"]["tempofit"]) == {f.name for f in dataclasses.fields(TempoFitConfig)}
    rec = load_memory_record(d, depth=12)
    assert rec == MemoryRecord(CFG, "the bundle's own", {"two_in_bin": TaskMemory(None, ENTRY),
                                                         "two_drawers": TaskMemory(other, "drawers measured")})
    # what each task runs: its entry (memoryless for null), else the bundle's setting
    assert rec.for_task("two_in_bin") == MEMORYLESS and rec.for_task("two_drawers") == other
    assert rec.for_task("stove_toggle") == CFG
    with pytest.raises(ValueError, match=r"for_task: unknown task 'stove'"):
        rec.for_task("stove")
    # an entry there is kept unless forced; forcing replaces that one entry only
    with pytest.raises(DestinationExistsError, match=r"has an entry for 'two_in_bin' already"):
        set_task_memory(d, "two_in_bin", other, "again", depth=12)
    set_task_memory(d, "two_in_bin", TempoFitConfig(enabled=False), "memoryless again", depth=12, force=True)
    rec2 = load_memory_record(d, depth=12)
    assert rec2.tasks["two_in_bin"] == TaskMemory(None, "memoryless again")  # disabled is written as null
    assert rec2.tasks["two_drawers"] == rec.tasks["two_drawers"] and rec2.config == CFG
    # what cannot be read back is never written, and nothing is left beside the file
    for task, cfg, ev, match in [("stove", None, "x", r"tasks.stove: unknown task"),
                                 ("stove_toggle", None, " ", r"tasks.stove_toggle.evidence must say what measured"),
                                 ("stove_toggle", CFG, "x", r"tasks.stove_toggle.tempofit is the bundle's own"),
                                 ("stove_toggle", TempoFitConfig(layers=(12,)), "x", r"indices \[12\] outside")]:
        with pytest.raises(ValueError, match=match):
            set_task_memory(d, task, cfg, ev, depth=12)
    assert load_memory_record(d, depth=12) == rec2 and sorted(p.name for p in d.iterdir()) == [MEMORY_FILE]
    with pytest.raises(ValueError, match="cfg must be a TempoFitConfig or None"):
        set_task_memory(d, "stove_toggle", {"capacity": 8}, "x", depth=12)
    # save_memory_config writes a whole file, entries included
    save_memory_config(d, CFG, "", depth=12, force=True, tasks={"two_in_bin": TaskMemory(None, ENTRY)})
    assert load_memory_record(d).tasks == {"two_in_bin": TaskMemory(None, ENTRY)}
    with pytest.raises(ValueError, match="tasks must map task names to TaskMemory"):
        memory_config_to_json(CFG, tasks={"two_in_bin": None})


@pytest.mark.parametrize("entry, match", [
    ("x", r"tasks.two_in_bin must be an object with exactly the keys tempofit"),
    ({"tempofit": None}, r"tasks.two_in_bin must be an object with exactly the keys"),
    ({"tempofit": None, "evidence": "e", "note": 1}, r"tasks.two_in_bin must be an object with exactly"),
    ({"tempofit": None, "evidence": 3}, r"tasks.two_in_bin.evidence must say what measured"),
    ({"tempofit": None, "evidence": ""}, r"tasks.two_in_bin.evidence must say what measured"),
    ({"tempofit": {**memory_config_to_json(CFG)["tempofit"], "enabled": False}, "evidence": "e"},
     r"tasks.two_in_bin.tempofit.enabled is false; write memoryless on a task as \"tempofit\": null"),
    ({"tempofit": {"capacity": 8}, "evidence": "e"}, r"tasks.two_in_bin: missing TempoFitConfig fields"),
    ({"tempofit": memory_config_to_json(CFG)["tempofit"], "evidence": "e"}, r"is the bundle's own setting"),
])
def test_a_bad_task_entry_is_an_error_naming_the_file_and_task(tmp_path, entry, match):
    doc = {**memory_config_to_json(CFG, "e"), "tasks": {"two_in_bin": entry}}
    (tmp_path / MEMORY_FILE).write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=match) as e:
        load_memory_config(tmp_path, depth=12)
    assert str(tmp_path / MEMORY_FILE) in str(e.value)
    (tmp_path / MEMORY_FILE).write_text(json.dumps({**doc, "tasks": ["two_in_bin"]}))
    with pytest.raises(ValueError, match=r"tasks must be an object of task -> \{tempofit, evidence\}"):
        load_memory_config(tmp_path, depth=12)


def test_every_tool_runs_a_tasks_entry_on_that_task(bundled, tmp_path):
    from tempofit_jax.eval.demo import demo_task_memory

    d = _bare_copy(tmp_path)
    save_memory_config(d, CFG, "the bundle's own", depth=12)
    set_task_memory(d, "two_in_bin", None, ENTRY, depth=12)
    b = load_bundle(d)
    assert b.memory == CFG and b.memory_tasks == {"two_in_bin": TaskMemory(None, ENTRY)}
    assert b.memory_for("two_in_bin", "here") == MEMORYLESS and b.memory_for("stove_toggle", "here") == CFG
    assert b.memory_overrides(("stove_toggle", "two_in_bin")) == {"two_in_bin": {"bundle": MEMORYLESS}}
    assert b.memory_overrides(("stove_toggle",)) == {} == bundled.memory_overrides(("two_in_bin",))
    # evaluate: the row `bundle` keeps the bundle's setting; the run's per_task gives the entries
    rows = run_variants(EvaluateArgs(variants=("memoryless", "bundle")), b)
    assert rows["bundle"] == CFG
    assert run_per_task(b.memory_overrides(("two_in_bin",)), {"two_in_bin": CFG, "stove_toggle": CFG}) == {
        "two_in_bin": {"bundle": MEMORYLESS, "searched": CFG}, "stove_toggle": {"searched": CFG}}
    # ... and refuses to record `bundle` as one setting where it ran an entry
    with pytest.raises(ValueError, match=r"row 'bundle' runs the memory.json entries of \['two_in_bin'\]"):
        check_save_memory(EvaluateArgs(tasks=("two_in_bin",), save_memory="bundle", save_memory_dir=tmp_path),
                          b, rows)
    assert check_save_memory(EvaluateArgs(tasks=("stove_toggle",), save_memory="bundle", save_memory_dir=tmp_path),
                             b, rows) == tmp_path
    # the main job: the column runs the entry on its task, and its note gives the entry's evidence
    assert demo_task_memory(b, "bundle", ("stove_toggle", "two_in_bin")) == {"two_in_bin": MEMORYLESS}
    assert demo_task_memory(b, "paper", ("two_in_bin",)) == {} == demo_task_memory(b, "bundle", ("stove_toggle",))
    note = measured_note(b, "bundle")
    assert "the bundle's own" in note and note.endswith(f"On two_in_bin it runs memoryless instead "
                                                        f"({MEMORY_FILE} tasks.two_in_bin): {ENTRY}")
    with pytest.raises(ValueError, match=r"memory_tasks \['two_in_bin'\] depart from a bundle memory"):
        make_bundle(b.params, b.model, b.norm, b.tokenizer, memory_tasks=b.memory_tasks)
    with pytest.raises(ValueError, match=r"memory_tasks must map tasks to TaskMemory"):
        make_bundle(b.params, b.model, b.norm, b.tokenizer, memory=CFG, memory_tasks={"two_in_bin": None})
    # serving: --memory-task picks a task's entry; without it the metadata names the entries
    from tempofit_jax.serving.launch import ServeArgs, make_server

    meta = make_server(ServeArgs(bundle=str(d), bundle_memory=True, memory_task="two_in_bin", max_sessions=1))._metadata
    assert meta["tempofit"]["enabled"] is False and meta["tempofit_task"] == "two_in_bin"
    assert meta["tempofit_evidence"] == ENTRY and meta["tempofit_tasks"] == {"two_in_bin": None}
    meta = make_server(ServeArgs(bundle=str(d), bundle_memory=True, max_sessions=1))._metadata
    assert meta["tempofit"]["capacity"] == 32 and meta["tempofit_evidence"] == "the bundle's own"
    assert meta["tempofit_task"] is None and meta["tempofit_tasks"] == {"two_in_bin": None}
    meta = make_server(ServeArgs(bundle=str(d), bundle_memory=True, memory_task="stove_toggle", max_sessions=1))._metadata
    assert meta["tempofit"]["capacity"] == 32 and meta["tempofit_evidence"] == "the bundle's own"
    with pytest.raises(ValueError, match=r"ServeArgs.memory_task='two_in_bin' picks a task's entry .* needs --bundle-memory"):
        make_server(ServeArgs(bundle=str(d), memory_task="two_in_bin"))
    with pytest.raises(ValueError, match=r"for_task: unknown task 'bin'"):
        make_server(ServeArgs(bundle=str(d), bundle_memory=True, memory_task="bin"))


def test_save_memory_task_is_checked_before_anything_runs(bundled, tmp_path):
    d = tmp_path / "d"
    d.mkdir()
    rows = run_variants(EvaluateArgs(variants=("memoryless", "bundle", "tempofit")), bundled)
    ask = lambda **kw: check_save_memory(EvaluateArgs(**{"tasks": ("two_in_bin",), "save_memory": "memoryless",
                                                         "save_memory_task": "two_in_bin", "save_memory_dir": d, **kw}),
                                         bundled, rows)
    with pytest.raises(ValueError, match=r"save_memory_task='two_in_bin': .*memory.json does not exist; a task's entry goes into"):
        ask()
    save_memory_config(d, CFG, "own")
    assert ask() == d and ask(save_memory="tempofit") == d and ask(save_memory="searched", search=True) == d
    for kw, match in [
        (dict(tasks=("stove_toggle",)), r"save_memory_task='two_in_bin': not a task of this run"),
        (dict(save_memory="bundle"), r"the row `bundle` is the setting the entry departs from"),
        (dict(save_memory="searched"), r"--save-memory searched needs --search"),
        (dict(save_memory="hi"), r"save_memory: 'hi' is not a row of this run"),
        (dict(save_memory=None), r"save_memory_task='two_in_bin' names the task .* give --save-memory too"),
    ]:
        with pytest.raises(ValueError, match=match):
            ask(**kw)
    with pytest.raises(ValueError, match=r"add the row `bundle`"):
        check_save_memory(EvaluateArgs(tasks=("two_in_bin",), save_memory="memoryless", save_memory_task="two_in_bin",
                                       save_memory_dir=d), bundled, {"memoryless": rows["memoryless"]})
    set_task_memory(d, "two_in_bin", None, ENTRY)
    with pytest.raises(DestinationExistsError, match=r"has an entry for 'two_in_bin' already; pass --save-memory-force"):
        ask()
    assert ask(save_memory_force=True) == d
