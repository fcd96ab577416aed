"""A trained policy directory (what ``train.loop.train`` writes) loaded for evaluation.

``load_bundle(dir)`` reads ``params/`` (cast to float32 or kept bf16), ``model_config.json``,
``norm_stats.json`` and ``tokenizer.model`` and returns a :class:`Bundle` with the adapter and
an env factory that tokenizes instructions the way the policy was trained, and, where the
directory has a ``memory.json``, the TempoFit setting measured for the policy
(:mod:`tempofit_jax.eval.bundle_memory`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

from tempofit_jax.config import Pi0Config, TempoFitConfig
from tempofit_jax.envs import EnvConfig, make_env
from tempofit_jax.envs.expert import parse_holds
from tempofit_jax.eval.adapter import Adapter, StatePromptTable, task_tokenizer
from tempofit_jax.eval.bundle_memory import MEMORY_FILE, MemoryRecord, TaskMemory, load_memory_record
from tempofit_jax.train.checkpoint import load_params
from tempofit_jax.train.normalize import NormStats, load_norm_stats
from tempofit_jax.train.runinfo import model_config_from_json
from tempofit_jax.train.text import SuiteTokenizer

BUNDLE_FILES = ("params", "model_config.json", "norm_stats.json", "tokenizer.model")


@dataclasses.dataclass(frozen=True)
class Bundle:
    """params: plain dict; model: Pi0Config; norm: NormStats; tokenizer; adapter; path;
    memory: the TempoFit setting recorded for the policy (``memory.json``) or None;
    memory_evidence: that file's ``evidence`` line (what was measured, where), "" without one;
    memory_tasks: its per-task entries (task -> ``bundle_memory.TaskMemory``), where a task
    runs another setting or none (:meth:`memory_for`)."""

    params: dict
    model: Pi0Config
    norm: NormStats
    tokenizer: SuiteTokenizer
    adapter: Adapter
    path: Path | None = None
    env_defaults: dict = dataclasses.field(default_factory=dict)
    memory: TempoFitConfig | None = None
    memory_evidence: str = ""
    memory_tasks: dict = dataclasses.field(default_factory=dict)

    def require_memory(self, where: str) -> TempoFitConfig:
        """:attr:`memory`, or a ValueError naming ``where`` and the file that is missing."""
        if self.memory is None:
            at = f"{self.path}/{MEMORY_FILE}" if self.path is not None else f"the bundle's {MEMORY_FILE}"
            raise ValueError(f"{where}: the bundle's measured memory was asked for, but {at} does not exist "
                             f"(write one with tempofit_jax.eval.bundle_memory.save_memory_config)")
        return self.memory

    def memory_for(self, task: str, where: str) -> TempoFitConfig:
        """The bundle's measured memory on ``task``: its ``memory.json`` entry for the task
        (``MEMORYLESS`` where that is null), else :attr:`memory`; an error naming ``where``
        without a file."""
        return MemoryRecord(self.require_memory(where), self.memory_evidence, self.memory_tasks).for_task(task)

    def memory_overrides(self, tasks, row: str = "bundle") -> dict:
        """{task: {row: setting}} for the ``tasks`` whose ``memory.json`` entry departs from the
        bundle's setting (``harness.evaluate``'s ``per_task``); {} without entries."""
        return {t: {row: self.memory_for(t, f"row {row!r}")} for t in tasks if t in self.memory_tasks}

    @property
    def supersample(self) -> int:
        """The ``EnvConfig.supersample`` the policy's training images were rendered with."""
        return int(self.env_defaults.get("supersample", EnvConfig.supersample))

    def env_config(self, task: str, **overrides) -> EnvConfig:
        """The EnvConfig of ``task`` at the policy's image size, with task segments of up to
        ``max_token_len`` tokens and the env settings it was trained with (``env_defaults``)."""
        kw = dict(task=task, image_size=self.model.siglip.image_size, token_len=self.model.max_token_len,
                  **self.env_defaults)
        kw.update(overrides)
        return EnvConfig(**kw)

    def make_env(self, task: str, **overrides):
        """The suite env of ``task`` with this policy's task tokenizer."""
        tok = task_tokenizer(self.tokenizer.encode, self.tokenizer.bos_id, self.model.max_token_len,
                             discrete_state=self.model.discrete_state_input)
        env = make_env(self.env_config(task, **overrides), tokenizer=tok)
        self.adapter.check_prompt_fits(env.mask_table)
        return env


# DataConfig fields that are EnvConfig fields: how the policy's training images were rendered
ENV_FIELDS_FROM_TRAINING = ("supersample",)


def env_defaults_from_train_config(train_config: dict) -> dict:
    """The env settings recorded in a run's ``train_config.json`` (``data`` section), for the
    fields of :data:`ENV_FIELDS_FROM_TRAINING` that it holds (older runs hold none)."""
    data = train_config.get("data", {})
    return {k: data[k] for k in ENV_FIELDS_FROM_TRAINING if k in data}


def demo_holds(path: str | os.PathLike) -> str:
    """The expert hold mode (``DataConfig.expert_holds``, see ``envs.expert``) of the demos a
    bundle or run directory was trained on, from its ``train_config.json``: ``"count"`` for
    runs older than the field (or without the file). A value that is no mode is an error
    naming the file."""
    tc = Path(path) / "train_config.json"
    data = json.loads(tc.read_text()).get("data", {}) if tc.exists() else {}
    holds = data.get("expert_holds", "count")
    parse_holds(holds, f"{tc}: data.expert_holds")
    return holds


def make_bundle(params: dict, model: Pi0Config, norm: NormStats, tokenizer: SuiteTokenizer,
                path: Path | None = None, env_defaults: dict | None = None,
                memory: TempoFitConfig | None = None, memory_evidence: str = "",
                memory_tasks: dict | None = None) -> Bundle:
    prompt = StatePromptTable.from_encoder(tokenizer.encode) if model.discrete_state_input else None
    if memory is not None:
        if not isinstance(memory, TempoFitConfig) or not memory.enabled:
            raise ValueError(f"make_bundle: memory must be an enabled TempoFitConfig or None, got {memory!r}")
        memory.resolved_layers(model.depth)
    if not isinstance(memory_evidence, str) or (memory_evidence and memory is None):
        raise ValueError(f"make_bundle: memory_evidence must be a string, and empty without a memory; got "
                         f"{memory_evidence!r} with memory={memory!r}")
    memory_tasks = dict(memory_tasks or {})
    if memory_tasks:
        if memory is None:
            raise ValueError(f"make_bundle: memory_tasks {sorted(memory_tasks)} depart from a bundle memory, "
                             f"and memory is None")
        bad = {t: e for t, e in memory_tasks.items() if not isinstance(e, TaskMemory)}
        if bad:
            raise ValueError(f"make_bundle: memory_tasks must map tasks to TaskMemory, got {bad!r}")
        for e in memory_tasks.values():
            if e.config is not None:
                e.config.resolved_layers(model.depth)
    return Bundle(params, model, norm, tokenizer, Adapter(model, norm, prompt=prompt), path,
                  dict(env_defaults or {}), memory, memory_evidence, memory_tasks)


def load_bundle(path: str | os.PathLike, *, dtype: str = "float32") -> Bundle:
    """Load a run directory; a missing file is an error naming it. ``memory.json`` is optional
    (:attr:`Bundle.memory` None without it) and read strictly."""
    path = Path(path)
    missing = [f for f in BUNDLE_FILES if not (path / f).exists()]
    if missing:
        raise FileNotFoundError(f"policy bundle {path}: missing {missing} (expected {list(BUNDLE_FILES)})")
    model = model_config_from_json(json.loads((path / "model_config.json").read_text()))
    params = load_params(path / "params", dtype=dtype)
    tc = path / "train_config.json"
    env_defaults = env_defaults_from_train_config(json.loads(tc.read_text())) if tc.exists() else {}
    record = load_memory_record(path, depth=model.depth) or MemoryRecord(None)
    return make_bundle(params, model, load_norm_stats(path / "norm_stats.json"),
                       SuiteTokenizer.load(path / "tokenizer.model"), path, env_defaults, record.config,
                       record.evidence, record.tasks)
