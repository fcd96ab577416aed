"""Expert demonstrations recorded from the suite's MJX envs, straight into ``FrameData``.

The scripted expert (``envs.expert.make_expert``, privileged state) drives ``B`` vmapped
episodes through ``envs.rollout.make_rollout(record=True)``; every control step gives the
observation *before* the action (both cameras, proprio; the episode's task tokens) and the
action. Frames after an episode is done are discarded, and
so are whole episodes the expert failed (the policy learns from successes only).

Episode ``e`` of task ``i`` is simulated from ``split(fold_in(key(seed), i), B)[e]`` of its
rollout batch, so a demo set is reproducible from its ``DataConfig``.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from tempofit_jax.envs.expert import expert_state, make_expert
from tempofit_jax.envs.rollout import ActionPerturbation, check_demo_perturbation, make_rollout
from tempofit_jax.train.data import FrameData, make_frame_data


@dataclasses.dataclass(frozen=True)
class DemoStats:
    """Per task: episodes simulated, solved by the expert, kept, frames kept."""

    task: str
    simulated: int
    solved: int
    kept: int
    frames: int

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def make_recorder(env, n_episodes: int, *, replan_every: int = 5, max_steps: int | None = None,
                  perturb: ActionPerturbation | None = None):
    """``record(rng) -> dict`` of one jitted batch of expert episodes (``envs.rollout`` with
    ``record=True``), device arrays:

    {"images": {cam: uint8 [T,B,H,W,3]}, "proprio": [T,B,Ds], "actions": [T,B,Da],
    "valid": bool [T,B] (the step was taken before the episode ended), "tokens": [B,Tk],
    "token_mask": [B,Tk] (the episode's task segment), "success": bool [B]},
    T = ceil(max_steps / replan_every) * replan_every.

    ``perturb``: DART-style bursts in the executed actions (``envs.rollout.ActionPerturbation``);
    the recorded actions stay the expert's, which needs ``replan_every == 1`` so that every label
    is the expert's answer to the state actually reached (a plan made k steps earlier does not
    know about the burst).
    """
    check_demo_perturbation(perturb, replan_every, "make_recorder")
    if env.token_table is None:
        raise ValueError("make_recorder: the env has no tokenizer; build it with tokenizer=task_tokenizer(...)")
    policy_fn, reset_fn = make_expert(env, horizon=replan_every, advance=replan_every)
    run = make_rollout(env, policy_fn, n_episodes, replan_every=replan_every, reset_fn=reset_fn,
                       max_steps=max_steps, privileged=True, record=True, jit=False, perturb=perturb)
    table, mtable = env.token_table, env.mask_table

    def record(rng):
        r = run(expert_state(n_episodes), rng)
        instr = r.final_state.obs["instruction"]
        return {"images": r.frames, "proprio": r.proprio, "actions": r.actions, "valid": ~r.done,
                "tokens": table[instr], "token_mask": mtable[instr], "success": r.success}

    return jax.jit(record)


def demos_to_numpy(rec: dict, task_index: int, episode_offset: int, *, only_successful: bool = True) -> dict:
    """One recorded batch -> flat numpy frames of the successful (or, with
    ``only_successful=False``, all) episodes, time-major per episode.

    Returns {"images": {cam: [N,H,W,3]}, "proprio", "tokens", "token_mask", "actions",
    "episode_id" [N], "task" [N]} with episode ids ``episode_offset + e``.
    """
    rec = jax.device_get(rec)
    valid, success = np.asarray(rec["valid"]), np.asarray(rec["success"])
    keep_t, keep_b = [], []
    for e in (np.flatnonzero(success) if only_successful else range(success.shape[0])):
        t = np.flatnonzero(valid[:, e])
        keep_t.append(t)
        keep_b.append(np.full_like(t, e))
    if not keep_t:
        return None
    ti, bi = np.concatenate(keep_t), np.concatenate(keep_b)
    take = lambda x: np.asarray(x)[ti, bi]
    return {
        "images": {c: take(im) for c, im in rec["images"].items()},
        "proprio": take(rec["proprio"]).astype(np.float32),
        "tokens": np.asarray(rec["tokens"])[bi], "token_mask": np.asarray(rec["token_mask"])[bi],
        "actions": take(rec["actions"]).astype(np.float32),
        "episode_id": (episode_offset + bi).astype(np.int64),
        "task": np.full(ti.shape, task_index, np.int32),
    }


def concat_demos(parts: list[dict]) -> FrameData:
    """Concatenate :func:`demos_to_numpy` parts into a validated ``FrameData``."""
    parts = [p for p in parts if p is not None]
    if not parts:
        raise ValueError("concat_demos: the expert succeeded in no episode; nothing to train on")
    cat = lambda k: np.concatenate([p[k] for p in parts])
    return make_frame_data(
        {c: np.concatenate([p["images"][c] for p in parts]) for c in parts[0]["images"]},
        state=cat("proprio"), actions=cat("actions"), tokens=cat("tokens"), token_mask=cat("token_mask"),
        episode_id=cat("episode_id"), task=cat("task"),
    )


def compile_recorders(envs: dict, n_episodes: int, *, replan_every: int = 5, workers: int = 1,
                      perturb: ActionPerturbation | None = None) -> list:
    """One compiled :func:`make_recorder` per env, ahead of time; ``workers > 1`` compiles them
    in that many threads at once (XLA compiles outside the GIL: on a many-core host the
    seven suite tasks then compile in about the time of the slowest one)."""
    recs = [make_recorder(env, n_episodes, replan_every=replan_every, perturb=perturb) for env in envs.values()]
    key = jax.random.key(0)
    compile_one = lambda r: r.lower(key).compile()
    if workers <= 1 or len(recs) == 1:
        return [compile_one(r) for r in recs]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(compile_one, recs))


def generate_demos(envs: dict, episodes_per_task: int, envs_per_batch: int, seed: int, *,
                   replan_every: int = 5, progress=None, only_successful: bool = True,
                   compile_workers: int = 1, perturb: ActionPerturbation | None = None,
                   ) -> tuple[FrameData, list[DemoStats]]:
    """Expert demos of every env in ``envs`` (task name -> Env, in task-index order).

    Returns the frames and per-task statistics. ``progress``: optional ``callable(n)`` called
    after each batch with the episodes simulated. ``compile_workers``: threads compiling the
    per-task recorders up front (:func:`compile_recorders`). ``perturb``: DART-style
    demonstrations (:func:`make_recorder`).
    """
    parts, stats, offset = [], [], 0
    b = min(envs_per_batch, episodes_per_task)
    recorders = compile_recorders(envs, b, replan_every=replan_every, workers=compile_workers, perturb=perturb)
    for i, (name, env) in enumerate(envs.items()):
        record = recorders[i]
        n_batches = math.ceil(episodes_per_task / b)
        keys = jax.random.split(jax.random.fold_in(jax.random.key(seed), i), n_batches)
        kept = frames = solved = 0
        for j in range(n_batches):
            rec = record(keys[j])
            solved += int(np.asarray(rec["success"]).sum())
            part = demos_to_numpy(rec, i, offset, only_successful=only_successful)
            offset += b
            if part is not None:
                parts.append(part)
                kept += len(np.unique(part["episode_id"]))
                frames += part["proprio"].shape[0]
            if progress is not None:
                progress(b)
        stats.append(DemoStats(name, n_batches * b, solved, kept, frames))
    return concat_demos(parts), stats
