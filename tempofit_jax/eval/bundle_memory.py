"""A policy bundle's measured memory: ``memory.json`` next to its params.

The paper's default TempoFit setting (``TempoFitConfig()``: the intermediate layers, C 8, keys
and values, β 0.25) is a starting point, not what a given frozen policy needs: for the bundled
``pi05_small`` the setting that lifted the stove toggle with the intervals apart was another
one (the top three layers, C 32 written every 2nd call, values only, no FGTB; ``docs/RESULTS.md``).
So a bundle may record the setting measured for it, with where the evidence is, and every tool
that runs the bundle with memory can take it by name instead of by a spec string to remember:

* ``scripts/evaluate.py --variants memoryless bundle`` (the row ``bundle``),
* the main job (``python -m tempofit_jax``, ``--memory bundle``, its default when the file exists),
* ``scripts/serve_policy.py --bundle-memory``.

The file holds every ``TempoFitConfig`` field (not overrides of today's defaults, so a changed
default cannot change a recorded setting) and a free-text ``evidence`` line::

    {"format": 1, "tempofit": {"enabled": true, "layers": [9, 10, 11], ...}, "evidence": "..."}

A setting measured for a policy may still cost it one task, so the file may also hold
per-task entries, each with its own evidence line; ``"tempofit": null`` there means memoryless
on that task (the other tasks keep the setting above)::

    {..., "tasks": {"two_in_bin": {"tempofit": null, "evidence": "..."}}}

Every tool that takes the bundle's memory by name runs a task's entry on that task
(:meth:`MemoryRecord.for_task`, ``Bundle.memory_for``); ``set_task_memory`` adds one.

It is read strictly: a missing or unknown field, a wrong type, ``enabled`` false, layers
outside the bundle's decoder, an unknown task, or a task entry without evidence or the same as
the bundle's setting are errors naming the file and the field. It is written atomically
(:func:`save_memory_config`, :func:`set_task_memory`), never half.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from tempofit_jax.config import MEMORYLESS, TempoFitConfig
from tempofit_jax.envs.config import TASK_NAMES

MEMORY_FILE = "memory.json"
FORMAT = 1
_FIELDS = {f.name: f for f in dataclasses.fields(TempoFitConfig)}


@dataclasses.dataclass(frozen=True)
class TaskMemory:
    """One task's entry: ``config`` the TempoFit setting on that task, None for memoryless;
    ``evidence`` what measured it."""

    config: TempoFitConfig | None
    evidence: str


@dataclasses.dataclass(frozen=True)
class MemoryRecord:
    """What a ``memory.json`` holds: the bundle's setting (``config``), its ``evidence`` line,
    and the per-task entries (``tasks``, task -> :class:`TaskMemory`; empty for most files)."""

    config: TempoFitConfig
    evidence: str = ""
    tasks: dict = dataclasses.field(default_factory=dict)

    def for_task(self, task: str) -> TempoFitConfig:
        """The setting the bundle's memory runs on ``task``: its entry's (``MEMORYLESS`` where
        the entry is null), else the bundle's."""
        if task not in TASK_NAMES:
            raise ValueError(f"MemoryRecord.for_task: unknown task {task!r}; tasks: {list(TASK_NAMES)}")
        entry = self.tasks.get(task)
        if entry is None:
            return self.config
        return MEMORYLESS if entry.config is None else entry.config


def _check_value(where: str, key: str, value, default):
    """``value`` of field ``key`` as the dataclass holds it, or a ValueError naming both."""
    if key == "layers":
        if value is None:
            return None
        if not isinstance(value, list) or not all(isinstance(l, int) and not isinstance(l, bool) for l in value):
            raise ValueError(f"{where}: tempofit.layers must be a list of ints (or null), got {value!r}")
        return tuple(value)
    if key == "alpha_s":
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: tempofit.alpha_s must be a number or null, got {value!r}")
        return float(value)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ValueError(f"{where}: tempofit.{key} must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: tempofit.{key} must be an int, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: tempofit.{key} must be a number, got {value!r}")
        return float(value)
    if not isinstance(value, str):
        raise ValueError(f"{where}: tempofit.{key} must be a string, got {value!r}")
    return value


def _config_from_obj(t, where: str, depth: int | None) -> TempoFitConfig:
    """The enabled ``TempoFitConfig`` a ``tempofit`` object records, checked field by field."""
    if not isinstance(t, dict):
        raise ValueError(f"{where}: tempofit must be an object of TempoFitConfig fields, got {t!r}")
    unknown = sorted(set(t) - set(_FIELDS))
    if unknown:
        raise ValueError(f"{where}: unknown TempoFitConfig fields {unknown}; fields: {list(_FIELDS)}")
    missing = [k for k in _FIELDS if k not in t]
    if missing:
        raise ValueError(f"{where}: missing TempoFitConfig fields {missing} (the file records every field, "
                         f"so that a changed default cannot change it)")
    defaults = TempoFitConfig()
    kw = {k: _check_value(where, k, t[k], getattr(defaults, k)) for k in _FIELDS}
    try:
        cfg = TempoFitConfig(**kw)
    except ValueError as e:
        raise ValueError(f"{where}: {e}") from None
    if not cfg.enabled:
        raise ValueError(f"{where}: tempofit.enabled is false; a bundle's memory must be an enabled "
                         f"TempoFit setting (the memoryless row needs no file)")
    if depth is not None:
        try:
            cfg.resolved_layers(depth)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
    return cfg


def memory_record_from_json(d, where: str = MEMORY_FILE, *, depth: int | None = None) -> MemoryRecord:
    """The :class:`MemoryRecord` a ``memory.json`` document holds, checked field by field
    (``depth``: the decoder's, to refuse layers outside it)."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(d).__name__}")
    if d.get("format") != FORMAT:
        raise ValueError(f"{where}: format must be {FORMAT}, got {d.get('format')!r}")
    unknown_top = sorted(set(d) - {"format", "tempofit", "evidence", "tasks"})
    if unknown_top:
        raise ValueError(f"{where}: unknown keys {unknown_top} (expected format, tempofit, evidence, tasks)")
    if not isinstance(d.get("evidence", ""), str):
        raise ValueError(f"{where}: evidence must be a string, got {d['evidence']!r}")
    cfg = _config_from_obj(d.get("tempofit"), where, depth)
    tasks = d.get("tasks", {})
    if not isinstance(tasks, dict):
        raise ValueError(f"{where}: tasks must be an object of task -> {{tempofit, evidence}}, got {tasks!r}")
    entries = {}
    for task, e in tasks.items():
        at = f"{where}: tasks.{task}"
        if task not in TASK_NAMES:
            raise ValueError(f"{at}: unknown task; tasks: {list(TASK_NAMES)}")
        if not isinstance(e, dict) or set(e) != {"tempofit", "evidence"}:
            raise ValueError(f"{at} must be an object with exactly the keys tempofit (null for memoryless, or "
                             f"every TempoFitConfig field) and evidence, got {e!r}")
        if not isinstance(e["evidence"], str) or not e["evidence"].strip():
            raise ValueError(f"{at}.evidence must say what measured this task's setting (a non-empty string), "
                             f"got {e['evidence']!r}")
        if isinstance(e["tempofit"], dict) and e["tempofit"].get("enabled") is False:
            raise ValueError(f"{at}.tempofit.enabled is false; write memoryless on a task as \"tempofit\": null")
        tc = None if e["tempofit"] is None else _config_from_obj(e["tempofit"], at, depth)
        if tc == cfg:
            raise ValueError(f"{at}.tempofit is the bundle's own setting; leave the task out instead")
        entries[task] = TaskMemory(tc, e["evidence"])
    return MemoryRecord(cfg, d.get("evidence", ""), entries)


def memory_config_from_json(d, where: str = MEMORY_FILE, *, depth: int | None = None) -> TempoFitConfig:
    """The bundle's ``TempoFitConfig`` a ``memory.json`` document records (its per-task entries
    checked too; :func:`memory_record_from_json` returns them)."""
    return memory_record_from_json(d, where, depth=depth).config


def _tempofit_obj(cfg: TempoFitConfig) -> dict:
    t = dataclasses.asdict(cfg)
    t["layers"] = None if cfg.layers is None else list(cfg.layers)
    return t


def memory_config_to_json(cfg: TempoFitConfig, evidence: str = "", tasks: dict | None = None) -> dict:
    """The ``memory.json`` document of ``cfg`` (every field written out), with the per-task
    entries ``tasks`` (task -> :class:`TaskMemory`) where given."""
    if not isinstance(cfg, TempoFitConfig) or not cfg.enabled:
        raise ValueError(f"memory_config_to_json: cfg must be an enabled TempoFitConfig, got {cfg!r}")
    if not isinstance(evidence, str):
        raise ValueError(f"memory_config_to_json: evidence must be a string, got {evidence!r}")
    doc = {"format": FORMAT, "tempofit": _tempofit_obj(cfg), "evidence": evidence}
    if tasks:
        bad = {t: e for t, e in tasks.items() if not isinstance(e, TaskMemory)}
        if bad:
            raise ValueError(f"memory_config_to_json: tasks must map task names to TaskMemory, got {bad!r}")
        doc["tasks"] = {t: {"tempofit": None if e.config is None else _tempofit_obj(e.config),
                            "evidence": e.evidence} for t, e in sorted(tasks.items())}
    return doc


def load_memory_record(bundle_dir: str | os.PathLike, *, depth: int | None = None) -> MemoryRecord | None:
    """The bundle's :class:`MemoryRecord`, or None when it has no ``memory.json``; read as
    strictly as :func:`memory_record_from_json`."""
    path = Path(bundle_dir) / MEMORY_FILE
    if not path.exists():
        return None
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    return memory_record_from_json(doc, str(path), depth=depth)


def load_memory_config(bundle_dir: str | os.PathLike, *, depth: int | None = None) -> TempoFitConfig | None:
    """The bundle's recorded memory, or None when it has no ``memory.json``."""
    record = load_memory_record(bundle_dir, depth=depth)
    return None if record is None else record.config


def _write(where: str, path: Path, doc: dict, depth: int | None, force: bool) -> Path:
    from tempofit_jax.convert.atomic import atomic_path

    memory_record_from_json(doc, where, depth=depth)  # what is written reads back
    with atomic_path(path, force=force) as tmp:
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def save_memory_config(bundle_dir: str | os.PathLike, cfg: TempoFitConfig, evidence: str = "", *,
                       depth: int | None = None, force: bool = False, tasks: dict | None = None) -> Path:
    """Write ``memory.json`` into ``bundle_dir`` atomically (with the per-task entries ``tasks``
    where given); an existing file is kept unless ``force`` (``DestinationExistsError`` names
    it). Returns the path."""
    bundle_dir = Path(bundle_dir)
    if not bundle_dir.is_dir():
        raise FileNotFoundError(f"save_memory_config: bundle directory {bundle_dir} does not exist")
    return _write("save_memory_config", bundle_dir / MEMORY_FILE, memory_config_to_json(cfg, evidence, tasks),
                  depth, force)


def set_task_memory(bundle_dir: str | os.PathLike, task: str, cfg: TempoFitConfig | None, evidence: str, *,
                    depth: int | None = None, force: bool = False) -> Path:
    """Add ``task``'s entry (``cfg``, None or ``MEMORYLESS`` for memoryless there) to the
    bundle's existing ``memory.json``, atomically; an entry already there for the task is kept
    unless ``force``. The bundle's own setting and the other entries stay as they are."""
    from tempofit_jax.convert.atomic import DestinationExistsError

    path = Path(bundle_dir) / MEMORY_FILE
    record = load_memory_record(bundle_dir, depth=depth)
    if record is None:
        raise FileNotFoundError(f"set_task_memory: {path} does not exist; a task's entry departs from the "
                                f"bundle's setting, so write that first (save_memory_config)")
    if cfg is not None and not isinstance(cfg, TempoFitConfig):
        raise ValueError(f"set_task_memory: cfg must be a TempoFitConfig or None (memoryless), got {cfg!r}")
    if cfg is not None and not cfg.enabled:  # memoryless is written as null
        cfg = None
    if task in record.tasks and not force:
        raise DestinationExistsError(f"set_task_memory: {path} has an entry for {task!r} already "
                                     f"({record.tasks[task]}); pass force=True to replace it")
    tasks = {**record.tasks, task: TaskMemory(cfg, evidence)}
    doc = memory_config_to_json(record.config, record.evidence, tasks)
    return _write(f"set_task_memory({task!r})", path, doc, depth, force=True)


def measured_evidence(results: dict, row: str, *, seed: int, handover: bool, max_steps: dict,
                      environment: dict | None = None, base: str = "memoryless") -> str:
    """The ``evidence`` line for ``row`` of an evaluation's ``results`` ({variant: {task:
    TaskResult}}): per task its successes (and right choices at the memory decision where the
    task records them) against ``base`` on the same episodes, paired, with the exact sign test;
    then the seed base, whether the expert led to the decision, the step limits, and where it ran
    (commit, backend, device) from ``environment`` (``meta["environment"]``)."""
    from tempofit_jax.eval.results import paired_decisions, paired_successes
    from tempofit_jax.eval.wilson import format_p, sign_test

    if row not in results:
        raise ValueError(f"measured_evidence: row {row!r} is not in the results (rows: {list(results)})")
    parts = []
    for task, r in results[row].items():
        text = f"{task} {sum(map(bool, r.success))}/{r.n}"
        b = results.get(base, {}).get(task)
        if b is not None and b.n == r.n:
            w, l = paired_successes(b, r)
            text += f" vs {base} {sum(map(bool, b.success))} (+{w} / -{l}, p = {format_p(sign_test(w, l))})"
            if r.decision and b.decision:
                w, l = paired_decisions(b, r)
                text += (f", right at the decision {sum(d == 1 for d in r.decision)} vs "
                         f"{sum(d == 1 for d in b.decision)} (+{w} / -{l}, p = {format_p(sign_test(w, l))})")
        parts.append(text)
    env = environment or {}
    where = ", ".join(x for x in (
        f"commit {env['commit'][:12]}" + (" (dirty)" if env.get("dirty") else "") if env.get("commit") else "",
        env.get("backend", ""), "/".join(env.get("device_kind", ())),
        "deterministic" if env.get("deterministic") else "") if x)
    limits = sorted({v for v in max_steps.values()})
    return (f"scripts/evaluate.py row {row!r}: " + "; ".join(parts)
            + f". Seed base {seed}, {'from the expert handover' if handover else 'from the start'}, "
            + f"step limits {dict(max_steps) if len(limits) > 1 else limits[0] if limits else 'default'}"
            + (f"; {where}." if where else "."))
