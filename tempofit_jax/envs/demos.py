"""Demo datasets on disk: scripted-expert episodes in chunked ``.npz`` files (format in
``docs/DATA.md``).

``write_demos(out_dir, configs, episodes_per_task, ...)`` simulates each task's expert in
batches of ``batch_size`` vmapped episodes (one jitted rollout per task, recorded), and writes
one ``chunk_XXXXX.npz`` per batch plus ``meta.json``; every file is written atomically
(temporary file + rename). ``load_chunk`` / ``iter_chunks`` read them back.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Iterator

import jax
import numpy as np

from tempofit_jax.convert.atomic import atomic_path
from tempofit_jax.envs.config import EnvConfig
from tempofit_jax.envs.expert import check_holds, expert_state, make_expert
from tempofit_jax.envs.rollout import check_demo_perturbation, make_rollout

FORMAT_VERSION = 1
CHUNK_KEYS = ("images", "proprio", "actions", "valid", "length", "success", "task_id",
              "instruction", "seed")


def _atomic_write(path: str, write_fn) -> None:
    with atomic_path(path, force=True) as tmp, open(tmp, "wb") as f:
        write_fn(f)


def record_to_chunk(result, env, seed: int, *, executed: bool = False) -> dict:
    """A recorded ``RolloutResult`` (``record=True``) -> the chunk arrays (episode-major).

    images: uint8 [N, T, n_cams, H, W, 3] (camera order ``CAMERAS``); proprio float32 [N,T,P];
    actions float32 [N,T,A] (zero after done); valid bool [N,T] (the step was taken before the
    episode ended); length int32 [N]; success bool [N]; task_id, instruction int32 [N];
    tokens int32 [N,T_tok] / token_mask bool [N,T_tok] when the env has a tokenizer;
    executed float32 [N,T,A] (the actions applied) with ``executed=True`` (perturbed rollouts).
    """
    r = jax.device_get(result)
    from tempofit_jax.envs.core import CAMERAS

    images = np.stack([np.asarray(r.frames[c]) for c in CAMERAS], axis=2)  # [T,B,cam,H,W,3]
    valid = ~np.asarray(r.done)  # [T,B]
    actions = np.where(valid[..., None], np.asarray(r.actions), 0.0).astype(np.float32)
    proprio = np.asarray(r.proprio, np.float32)
    instr = np.asarray(r.final_state.obs["instruction"]).astype(np.int32)
    chunk = {
        "images": np.swapaxes(images, 0, 1),
        "proprio": np.swapaxes(proprio, 0, 1),
        "actions": np.swapaxes(actions, 0, 1),
        "valid": np.swapaxes(valid, 0, 1),
        "length": np.asarray(r.length, np.int32),
        "success": np.asarray(r.success, bool),
        "task_id": np.full(instr.shape, env.task_id, np.int32),
        "instruction": instr,
        "seed": np.full(instr.shape, seed, np.int64),
    }
    if executed:
        ex = np.where(valid[..., None], np.asarray(r.executed), 0.0).astype(np.float32)
        chunk["executed"] = np.swapaxes(ex, 0, 1)
    if env.token_table is not None:
        chunk["tokens"] = np.asarray(env.token_table)[instr]
        chunk["token_mask"] = np.asarray(env.mask_table)[instr]
    return chunk


def save_chunk(path: str, chunk: dict) -> None:
    """Write one chunk atomically as an uncompressed ``.npz`` (images are already uint8)."""
    missing = [k for k in CHUNK_KEYS if k not in chunk]
    if missing:
        raise ValueError(f"save_chunk: chunk is missing keys {missing}")
    _atomic_write(path, lambda f: np.savez(f, **chunk))


def load_chunk(path: str) -> dict:
    """Read a chunk written by :func:`save_chunk` (dict of numpy arrays), validating shapes."""
    with np.load(path) as z:
        chunk = {k: z[k] for k in z.files}
    missing = [k for k in CHUNK_KEYS if k not in chunk]
    if missing:
        raise ValueError(f"load_chunk({path}): missing arrays {missing}")
    n, t = chunk["valid"].shape
    for k, lead in (("images", (n, t)), ("proprio", (n, t)), ("actions", (n, t)),
                    ("length", (n,)), ("success", (n,)), ("instruction", (n,)), ("executed", (n, t))):
        if k in chunk and chunk[k].shape[:len(lead)] != lead:
            raise ValueError(f"load_chunk({path}): {k} has shape {chunk[k].shape}, expected "
                             f"leading dims {lead}")
    if chunk["images"].dtype != np.uint8:
        raise ValueError(f"load_chunk({path}): images must be uint8, got {chunk['images'].dtype}")
    return chunk


def read_meta(out_dir: str) -> dict:
    with open(os.path.join(out_dir, "meta.json")) as f:
        meta = json.load(f)
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{out_dir}/meta.json: format_version {meta.get('format_version')} != "
                         f"{FORMAT_VERSION}")
    return meta


def iter_chunks(out_dir: str) -> Iterator[dict]:
    """Yield the chunks listed in ``meta.json`` in order."""
    for c in read_meta(out_dir)["chunks"]:
        yield load_chunk(os.path.join(out_dir, c["file"]))


def write_demos(out_dir: str, configs: list[EnvConfig], episodes_per_task: int, *,
                batch_size: int = 32, seed: int = 0, replan_every: int = 5, tokenizer=None,
                keep_failures: bool = False, renderer_factory=None, progress: bool = True,
                perturb=None, holds: str = "count") -> dict:
    """Simulate and write expert demos of every task in ``configs``; returns the meta dict.

    ``holds``: how the expert ends its waits (``envs.expert``: "count", or "visible", which
    needs ``replan_every=1``); recorded in ``meta.json``.

    ``perturb``: an ``envs.rollout.ActionPerturbation`` for DART-style demos (needs
    ``replan_every=1``; ``actions`` stay the expert's labels, ``executed`` holds what was applied).

    Batch ``j`` of task ``i`` is rolled out from ``fold_in(fold_in(key(seed), i), j)``.
    Episodes the expert failed are dropped unless ``keep_failures`` (``success`` says which).
    """
    from tqdm import tqdm

    from tempofit_jax.envs import CAMERAS, make_env

    if episodes_per_task < 1 or batch_size < 1:
        raise ValueError(f"write_demos: episodes_per_task and batch_size must be >= 1, got "
                         f"{episodes_per_task}, {batch_size}")
    check_demo_perturbation(perturb, replan_every, "write_demos")
    check_holds(holds, replan_every, "write_demos")
    os.makedirs(out_dir, exist_ok=True)
    meta = {"format_version": FORMAT_VERSION, "cameras": list(CAMERAS), "seed": seed,
            "replan_every": replan_every, "tasks": {}, "chunks": [],
            "perturb": None if perturb is None else perturb._asdict(), "holds": holds}
    bar = tqdm(total=episodes_per_task * len(configs), desc="demos", unit="ep",
               disable=not progress)
    for i, cfg in enumerate(configs):
        env = make_env(cfg, tokenizer=tokenizer, renderer_factory=renderer_factory)
        b = min(batch_size, episodes_per_task)
        policy_fn, reset_fn = make_expert(env, replan_every, holds=holds)
        run = make_rollout(env, policy_fn, b, replan_every=replan_every, reset_fn=reset_fn,
                           privileged=True, record=True, perturb=perturb)
        meta["tasks"][cfg.task] = {"task_id": env.task_id, "instructions": list(env.instructions),
                                   "max_steps": env.max_steps, "config": dataclasses.asdict(cfg)}
        done = kept = 0
        j = 0
        while done < episodes_per_task:
            rng = jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), i), j)
            chunk = record_to_chunk(run(expert_state(b), rng), env, seed, executed=perturb is not None)
            take = min(b, episodes_per_task - done)
            sel = np.arange(b) < take
            if not keep_failures:
                sel &= chunk["success"]
            chunk = {k: v[sel] for k, v in chunk.items()}
            done += take
            if len(chunk["success"]):
                name = f"chunk_{len(meta['chunks']):05d}.npz"
                save_chunk(os.path.join(out_dir, name), chunk)
                meta["chunks"].append({"file": name, "task": cfg.task, "episodes": int(sel.sum()),
                                       "frames": int(chunk["valid"].sum())})
                kept += int(sel.sum())
            bar.update(take)
            j += 1
        meta["tasks"][cfg.task].update(simulated=done, kept=kept)
        _atomic_write(os.path.join(out_dir, "meta.json"),
                      lambda f: f.write(json.dumps(meta, indent=1).encode()))
    bar.close()
    return meta
