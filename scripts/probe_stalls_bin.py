#!/usr/bin/env python
"""Where does the policy stall on a bin task, and where do the expert's demos wait?

The policy drives (memoryless, the evaluation's re-planning), the resyncing expert labels each
state (``eval.agreement``); a stall is a step where the policy's translation is below
``stop_tol`` while the expert's is above ``move_tol``. Each stall, each policy-driven step, and
each stop of the expert's own episodes from the same scenes is classed by the state: holding
cube 0 or 1, the hand at grasp height (not holding), the hand over the bin, elsewhere.

    python scripts/probe_stalls_bin.py --task two_in_bin_open --episodes 16

Prints the three distributions; writes ``stalls.json``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import tyro

from tempofit_jax.envs.config import EVAL_REPLAN_EVERY
from tempofit_jax.eval.demo import BUNDLED_POLICY

CLASSES = ("holding a cube", "hand at grasp height", "hand over the bin", "elsewhere")


@dataclasses.dataclass(frozen=True)
class Args:
    """Command-line arguments.

    Attributes:
      policy: policy bundle directory.
      task: two_in_bin or two_in_bin_open.
      episodes: closed-loop episodes (one batch).
      seed: their seed (the agreement run's convention).
      replan_every: control steps executed per policy call.
      stop_tol: a translation norm below this is a stop; move_tol: the expert moves above this.
      out_dir: where stalls.json goes.
    """

    policy: Path = BUNDLED_POLICY
    task: str = "two_in_bin_open"
    episodes: int = 16
    seed: int = 4242
    replan_every: int = EVAL_REPLAN_EVERY
    stop_tol: float = 0.15
    move_tol: float = 0.5
    out_dir: Path = Path("runs/stalls")


def state_classes(info: dict) -> np.ndarray:
    """int [T, B]: the index in CLASSES of every recorded state (bin-task info, numpy)."""
    import jax

    from tempofit_jax.envs.tasks import base as B
    from tempofit_jax.envs.tasks import bin as binmod

    hand = np.asarray(info["hand"])
    state = {k: np.asarray(info[k]) for k in ("hand", "objects", "grip")}
    grasped = jax.vmap(jax.vmap(binmod.PutTwoInBin().grasped))(state)  # the task's own test
    held = np.asarray(grasped).any(-1)
    low = hand[..., 2] < B.GRASP_Z + 0.02
    over = np.all(np.abs(hand[..., :2] - binmod.BIN) < binmod.BIN_HALF, axis=-1)
    return np.select([held, low, over], [0, 1, 2], 3)


def shares(classes: np.ndarray, mask: np.ndarray) -> dict:
    n = int(mask.sum())
    return {"n": n, **{c: (float((classes[mask] == k).mean()) if n else float("nan"))
                       for k, c in enumerate(CLASSES)}}


def main(a: Args) -> None:
    import jax

    from tempofit_jax.envs.expert import expert_state, make_expert
    from tempofit_jax.envs.rollout import make_rollout
    from tempofit_jax.eval.agreement import episode_keys, make_agreement_run
    from tempofit_jax.eval.bundle import load_bundle
    from tempofit_jax.train.runinfo import write_json

    if a.task not in ("two_in_bin", "two_in_bin_open"):
        raise ValueError(f"Args.task must be two_in_bin or two_in_bin_open, got {a.task!r}")
    b = load_bundle(a.policy)
    r = make_agreement_run(b, a.task, a.episodes, replan_every=a.replan_every)(a.seed)
    npol = np.linalg.norm(r.policy[..., :3], axis=-1)
    nexp = np.linalg.norm(r.expert[..., :3], axis=-1)
    cls = state_classes(r.info)
    # the expert's own episodes from the same reset keys
    env = b.make_env(a.task)
    efn, er = make_expert(env, horizon=1, advance=1)
    keys, _ = episode_keys(a.seed, a.episodes)
    own = jax.device_get(make_rollout(env, efn, a.episodes, replan_every=1, reset_fn=er, privileged=True,
                                      record=True)(expert_state(a.episodes), keys))
    ovalid = ~np.asarray(own.done)
    ostop = ovalid & (np.linalg.norm(np.asarray(own.actions)[..., :3], axis=-1) < a.stop_tol)
    out = {"policy stalls": shares(cls, r.valid & (npol < a.stop_tol) & (nexp > a.move_tol)),
           "all policy-driven steps": shares(cls, r.valid),
           "expert's own stops": shares(state_classes(own.info), ostop),
           "expert's own steps": shares(state_classes(own.info), ovalid)}
    print("| steps | n | " + " | ".join(CLASSES) + " |\n|" + "---|" * (len(CLASSES) + 2))
    for k, v in out.items():
        print(f"| {k} | {v['n']} | " + " | ".join(f"{v[c]:.2f}" for c in CLASSES) + " |")
    a.out_dir.mkdir(parents=True, exist_ok=True)
    write_json({"policy": str(a.policy), "args": dataclasses.asdict(a), "shares": out,
                "policy_successes": int(r.success.sum())}, a.out_dir / "stalls.json")


if __name__ == "__main__":
    main(tyro.cli(Args))
