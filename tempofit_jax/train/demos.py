"""Expert demonstrations recorded from the suite's MJX envs, straight into ``FrameData``.

The scripted expert (``envs.expert.make_expert``, privileged state) drives ``B`` vmapped
episodes through ``envs.rollout.make_rollout(record=True)``; every control step gives the
observation *before* the action (both cameras, proprio; the episode's task tokens) and the
action. Frames after an episode is done are discarded, and
so are whole episodes the expert failed (the policy learns from successes only).

Episode ``e`` of task ``i`` is simulated from ``split(fold_in(key(seed), i), B)[e]`` of its
rollout batch, so a demo set is reproducible from its ``DataConfig``.

With a :class:`LearnerTakeover`, each task also gets episodes that a trained policy (the
learner) drives up to a random switch step before the expert takes over, the expert labelling
every step (``envs.rollout.Takeover``); the kept ones (the expert succeeded after taking over)
show the way back from the learner's own mistakes.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import numpy as np

from tempofit_jax.envs.expert import expert_state, make_expert
from tempofit_jax.envs.rollout import ActionPerturbation, HoldCommit, Takeover, check_demo_perturbation, make_rollout
from tempofit_jax.train.configs import check_whole_batches
from tempofit_jax.train.data import FrameData, make_frame_data


@dataclasses.dataclass(frozen=True)
class DemoStats:
    """Per task and kind ("expert", or "takeover": learner first): episodes simulated, solved
    by the expert, kept, frames kept, and of those the frames the learner drove."""

    task: str
    simulated: int
    solved: int
    kept: int
    frames: int
    kind: str = "expert"
    driven_frames: int = 0

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class LearnerTakeover:
    """Takeover episodes for every task (see ``envs.rollout.Takeover``).

    policy_fn: the learner, ``(state, obs_batch) -> (chunk [B, AH, 4] env units, state)``;
    init_state: ``(n_episodes, key) -> state`` (a fresh learner state per batch);
    episodes_per_task: takeover episodes simulated per task; replan_every: the learner's
    re-planning period; max_frac: switch steps are uniform in ``0 ... max_frac * max_steps``
    of the task's env; resync: the labelling expert resyncs its plan to the state
    (``envs.expert.make_expert(resync=True)``); hold_commit: None, or the learner's
    ``envs.rollout.HoldCommit`` while it drives.
    """

    policy_fn: Callable
    init_state: Callable[[int, Any], Any]
    episodes_per_task: int
    replan_every: int = 5
    max_frac: float = 0.5
    resync: bool = True
    hold_commit: HoldCommit | None = None

    def __post_init__(self):
        if self.episodes_per_task < 1:
            raise ValueError(f"LearnerTakeover.episodes_per_task must be >= 1, got {self.episodes_per_task}")
        if not 0.0 <= self.max_frac <= 1.0:
            raise ValueError(f"LearnerTakeover.max_frac must be in [0, 1], got {self.max_frac}")

    def for_env(self, env) -> Takeover:
        return Takeover(self.policy_fn, self.replan_every, int(round(self.max_frac * env.max_steps)),
                        self.hold_commit)


_TAKEOVER_SEED_SALT = 0x7A4E0


def make_recorder(env, n_episodes: int, *, replan_every: int = 5, max_steps: int | None = None,
                  perturb: ActionPerturbation | None = None, takeover: Takeover | None = None,
                  resync: bool = False, holds: str = "count", info: bool = False):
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

    ``takeover``: a learner drives each episode up to its switch step (``envs.rollout.Takeover``);
    then ``record(rng, driver_state)`` also returns "driven": bool [T,B].

    ``resync``: the expert continues its plan from the state it finds (``Task.resync``), for
    labelling the learner's states; the expert's own episodes are unchanged by it.

    ``holds``: how the expert ends its waits (``envs.expert``): ``"count"`` after fixed step
    counts, ``"visible"`` once the state has settled (needs ``replan_every == 1``).

    ``info``: also return "info", the privileged task state before each step (leaves
    [T,B,...]), for diagnostics that need the hidden facts behind each frame.
    """
    check_demo_perturbation(perturb, replan_every, "make_recorder")
    if env.token_table is None:
        raise ValueError("make_recorder: the env has no tokenizer; build it with tokenizer=task_tokenizer(...)")
    policy_fn, reset_fn = make_expert(env, horizon=replan_every, advance=replan_every, resync=resync,
                                      holds=holds)
    run = make_rollout(env, policy_fn, n_episodes, replan_every=replan_every, reset_fn=reset_fn,
                       max_steps=max_steps, privileged=True, record=True, jit=False, perturb=perturb,
                       takeover=takeover)
    def record(rng, driver_state=None):
        ps = expert_state(n_episodes) if takeover is None else (expert_state(n_episodes), driver_state)
        r = run(ps, rng)
        out = rollout_record(r, env, info=info)
        if takeover is not None:
            out["driven"] = r.driven
        return out

    return jax.jit(record)


def rollout_record(r, env, *, info: bool = False) -> dict:
    """A recorded ``RolloutResult`` (``record=True``; ``privileged=True`` for ``info``) -> the
    dict :func:`make_recorder` returns and :func:`demos_to_numpy` reads (without "driven"), the
    episodes' task segments looked up in ``env``'s token tables."""
    instr = r.final_state.obs["instruction"]
    out = {"images": r.frames, "proprio": r.proprio, "actions": r.actions, "valid": ~r.done,
           "tokens": env.token_table[instr], "token_mask": env.mask_table[instr], "success": r.success}
    if info:
        out["info"] = r.info
    return out


def demos_to_numpy(rec: dict, task_index: int, episode_offset: int, *, only_successful: bool = True) -> dict:
    """One recorded batch -> flat numpy frames of the successful (or, with
    ``only_successful=False``, all) episodes, time-major per episode.

    Returns {"images": {cam: [N,H,W,3]}, "proprio", "tokens", "token_mask", "actions",
    "episode_id" [N], "task" [N]} with episode ids ``episode_offset + e`` (and "driven" [N],
    "info" {key: [N, ...]} when the recording has them).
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
        **({"driven": take(rec["driven"])} if "driven" in rec else {}),
        **({"info": jax.tree.map(take, rec["info"])} if "info" in rec else {}),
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
                      perturb: ActionPerturbation | None = None,
                      takeover: LearnerTakeover | None = None, holds: str = "count") -> list:
    """One compiled :func:`make_recorder` per env (``holds``: the expert's, see there), ahead
    of time; ``workers > 1`` compiles them in that many threads at once (XLA compiles outside
    the GIL: on a many-core host the seven suite tasks then compile in about the time of the
    slowest one). With ``takeover``:
    the takeover recorders (``record(rng, driver_state)``)."""
    key = jax.random.key(0)
    if takeover is None:
        recs = [make_recorder(env, n_episodes, replan_every=replan_every, perturb=perturb, holds=holds)
                for env in envs.values()]
        compile_one = lambda r: r.lower(key).compile()
    else:
        recs = [make_recorder(env, n_episodes, replan_every=replan_every, perturb=perturb,
                              takeover=takeover.for_env(env), resync=takeover.resync, holds=holds)
                for env in envs.values()]
        example = takeover.init_state(n_episodes, key)
        compile_one = lambda r: r.lower(key, example).compile()
    if workers <= 1 or len(recs) == 1:
        return [compile_one(r) for r in recs]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(compile_one, recs))


def generate_demos(envs: dict, episodes_per_task: int, envs_per_batch: int, seed: int, *,
                   replan_every: int = 5, progress=None, only_successful: bool = True,
                   compile_workers: int = 1, perturb: ActionPerturbation | None = None,
                   takeover: LearnerTakeover | None = None,
                   holds: str = "count") -> tuple[FrameData, list[DemoStats]]:
    """Expert demos of every env in ``envs`` (task name -> Env, in task-index order).

    Returns the frames and per-task statistics. ``progress``: optional ``callable(n)`` called
    after each batch with the episodes simulated. ``compile_workers``: threads compiling the
    per-task recorders up front (:func:`compile_recorders`). ``perturb``: DART-style
    demonstrations (:func:`make_recorder`). ``takeover``: after each task's expert episodes,
    ``takeover.episodes_per_task`` learner-first episodes in batches of ``envs_per_batch``, from
    ``fold_in(key(seed ^ 0x7A4E0), i)`` (their own stream; the expert episodes are unchanged).
    ``holds``: how the expert ends its waits (:func:`make_recorder`), for both kinds of episode.
    """
    check_whole_batches(episodes_per_task, envs_per_batch, "generate_demos: episodes_per_task")
    if takeover is not None:
        check_whole_batches(takeover.episodes_per_task, envs_per_batch, "generate_demos: takeover.episodes_per_task")
    parts, stats, offset = [], [], 0
    b = min(envs_per_batch, episodes_per_task)
    recorders = compile_recorders(envs, b, replan_every=replan_every, workers=compile_workers, perturb=perturb,
                                  holds=holds)
    jobs = [("expert", recorders, episodes_per_task, b, seed)]
    if takeover is not None:
        bt = min(envs_per_batch, takeover.episodes_per_task)
        trecs = compile_recorders(envs, bt, replan_every=replan_every, workers=compile_workers, perturb=perturb,
                                  takeover=takeover, holds=holds)
        jobs.append(("takeover", trecs, takeover.episodes_per_task, bt, seed ^ _TAKEOVER_SEED_SALT))
    for i, name in enumerate(envs):
        for kind, recs, n_eps, bk, sd in jobs:
            n_batches = n_eps // bk  # whole batches (checked above)
            keys = jax.random.split(jax.random.fold_in(jax.random.key(sd), i), n_batches)
            kept = frames = solved = driven = 0
            for j in range(n_batches):
                if kind == "expert":
                    rec = recs[i](keys[j])
                else:
                    rec = recs[i](keys[j], takeover.init_state(bk, jax.random.fold_in(keys[j], 1)))
                solved += int(np.asarray(rec["success"]).sum())
                part = demos_to_numpy(rec, i, offset, only_successful=only_successful)
                offset += bk
                if part is not None:
                    driven += int(part.pop("driven").sum()) if "driven" in part else 0
                    parts.append(part)
                    kept += len(np.unique(part["episode_id"]))
                    frames += part["proprio"].shape[0]
                if progress is not None:
                    progress(bk)
            stats.append(DemoStats(name, n_batches * bk, solved, kept, frames, kind, driven))
    return concat_demos(parts), stats
