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

It is read strictly: a missing or unknown field, a wrong type, ``enabled`` false, or layers
outside the bundle's decoder are errors naming the file and the field. It is written
atomically (:func:`save_memory_config`), never half.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from tempofit_jax.config import TempoFitConfig

MEMORY_FILE = "memory.json"
FORMAT = 1
_FIELDS = {f.name: f for f in dataclasses.fields(TempoFitConfig)}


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


def memory_config_from_json(d, where: str = MEMORY_FILE, *, depth: int | None = None) -> TempoFitConfig:
    """The ``TempoFitConfig`` a ``memory.json`` document records, checked field by field
    (``depth``: the decoder's, to refuse layers outside it)."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(d).__name__}")
    if d.get("format") != FORMAT:
        raise ValueError(f"{where}: format must be {FORMAT}, got {d.get('format')!r}")
    unknown_top = sorted(set(d) - {"format", "tempofit", "evidence"})
    if unknown_top:
        raise ValueError(f"{where}: unknown keys {unknown_top} (expected format, tempofit, evidence)")
    if not isinstance(d.get("evidence", ""), str):
        raise ValueError(f"{where}: evidence must be a string, got {d['evidence']!r}")
    t = d.get("tempofit")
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


def memory_config_to_json(cfg: TempoFitConfig, evidence: str = "") -> dict:
    """The ``memory.json`` document of ``cfg`` (every field written out)."""
    if not isinstance(cfg, TempoFitConfig) or not cfg.enabled:
        raise ValueError(f"memory_config_to_json: cfg must be an enabled TempoFitConfig, got {cfg!r}")
    if not isinstance(evidence, str):
        raise ValueError(f"memory_config_to_json: evidence must be a string, got {evidence!r}")
    t = dataclasses.asdict(cfg)
    t["layers"] = None if cfg.layers is None else list(cfg.layers)
    return {"format": FORMAT, "tempofit": t, "evidence": evidence}


def load_memory_record(bundle_dir: str | os.PathLike, *,
                       depth: int | None = None) -> tuple[TempoFitConfig, str] | None:
    """(the bundle's recorded memory, its ``evidence`` line), or None when it has no
    ``memory.json``; read as strictly as :func:`memory_config_from_json`."""
    path = Path(bundle_dir) / MEMORY_FILE
    if not path.exists():
        return None
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    return memory_config_from_json(doc, str(path), depth=depth), doc.get("evidence", "")


def load_memory_config(bundle_dir: str | os.PathLike, *, depth: int | None = None) -> TempoFitConfig | None:
    """The bundle's recorded memory, or None when it has no ``memory.json``."""
    record = load_memory_record(bundle_dir, depth=depth)
    return None if record is None else record[0]


def save_memory_config(bundle_dir: str | os.PathLike, cfg: TempoFitConfig, evidence: str = "", *,
                       depth: int | None = None, force: bool = False) -> Path:
    """Write ``memory.json`` into ``bundle_dir`` atomically; an existing file is kept unless
    ``force`` (``DestinationExistsError`` names it). Returns the path."""
    from tempofit_jax.convert.atomic import atomic_path

    bundle_dir = Path(bundle_dir)
    if not bundle_dir.is_dir():
        raise FileNotFoundError(f"save_memory_config: bundle directory {bundle_dir} does not exist")
    doc = memory_config_to_json(cfg, evidence)
    memory_config_from_json(doc, "save_memory_config", depth=depth)  # what is written reads back
    path = bundle_dir / MEMORY_FILE
    with atomic_path(path, force=force) as tmp:
        tmp.write_text(json.dumps(doc, indent=1) + "\n")
    return path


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
