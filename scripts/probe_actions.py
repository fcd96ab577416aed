#!/usr/bin/env python
"""On-policy action agreement (see ``tempofit_jax/eval/agreement.py``): the policy drives every
episode closed-loop, the scripted expert labels every state it reaches, and per time window the
table says how fast and in which direction each moves, how often the policy stops where the
expert moves on, and whether their grippers agree. The error DAgger's labels train on.

    python scripts/probe_actions.py --policy tempofit_jax/assets/pi05_small --tasks two_in_bin_open

Prints one table per task; writes ``action_agreement.json`` and ``action_agreement.md``.
Episodes from ``--seed`` (default 4242, not a training or evaluation seed); training-free.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import tyro

from tempofit_jax.config import MEMORYLESS, TempoFitConfig
from tempofit_jax.envs.config import EVAL_REPLAN_EVERY, TASK_NAMES
from tempofit_jax.eval.agreement import DEFAULT_WINDOWS
from tempofit_jax.eval.demo import BUNDLED_POLICY


@dataclasses.dataclass(frozen=True)
class Args:
    """Command-line arguments.

    Attributes:
      policy: policy bundle directory.
      out_dir: where the JSON and markdown go.
      tasks: suite tasks.
      episodes: closed-loop episodes per task (one batch).
      seed: their seed.
      replan_every: control steps executed per policy call (the evaluation's protocol).
      num_flow_steps: Euler steps of the flow sampler.
      noise_scale: the sampler's initial-noise scale.
      max_steps_scale: each task's step limit times this.
      windows: edges of the time windows, in control steps.
      stop_tol: a translation norm below this counts as a stop (env units, max_delta per step).
      move_tol: the expert "moves" above this (for the stall count).
      tempofit: the policy's memory config (default memoryless).
      resync: the labelling expert continues its plan from the state it finds (``Task.resync``,
        all tasks but two_drawers); off (``--no-resync``), it continues from the last waypoint
        it saw reached, as the learner-first demos of stage 5 did.
      holds: how the labelling expert ends its waits (``envs.expert``: count, visible, visible+m);
        None means the setting of the policy's own demos (its train_config.json, else count).
    """

    policy: Path = BUNDLED_POLICY
    out_dir: Path = Path("runs/action_agreement")
    tasks: tuple[str, ...] = TASK_NAMES
    episodes: int = 16
    seed: int = 4242
    replan_every: int = EVAL_REPLAN_EVERY
    num_flow_steps: int = 10
    noise_scale: float = 1.0
    max_steps_scale: float = 1.0
    windows: tuple[int, ...] = DEFAULT_WINDOWS
    stop_tol: float = 0.15
    move_tol: float = 0.5
    tempofit: TempoFitConfig = MEMORYLESS
    resync: bool = True
    holds: str | None = None


def main(a: Args) -> None:
    from tempofit_jax.eval.agreement import agreement_stats, make_agreement_run, markdown
    from tempofit_jax.eval.bundle import demo_holds, load_bundle
    from tempofit_jax.train.runinfo import write_json

    unknown = [t for t in a.tasks if t not in TASK_NAMES]
    if unknown:
        raise ValueError(f"Args.tasks: unknown task(s) {unknown}; the suite's are {list(TASK_NAMES)}")
    b = load_bundle(a.policy)
    holds = a.holds or demo_holds(a.policy)
    print(f"labels: expert with {holds} holds, resync {'on' if a.resync else 'off'}", flush=True)
    report = {}
    a.out_dir.mkdir(parents=True, exist_ok=True)
    for task in a.tasks:
        t0 = time.time()
        go = make_agreement_run(b, task, a.episodes, tempofit=a.tempofit, replan_every=a.replan_every,
                                num_flow_steps=a.num_flow_steps, noise_scale=a.noise_scale,
                                max_steps_scale=a.max_steps_scale, resync=a.resync, holds=holds)
        r = go(a.seed)
        rows = agreement_stats(r.expert, r.policy, r.valid, windows=a.windows, stop_tol=a.stop_tol,
                               move_tol=a.move_tol)
        overall = agreement_stats(r.expert, r.policy, r.valid, windows=(0, int(r.valid.shape[0])),
                                  stop_tol=a.stop_tol, move_tol=a.move_tol)[0]
        report[task] = {"episodes": a.episodes, "successes": int(r.success.sum()),
                        "length": r.length.tolist(), "success": r.success.tolist(),
                        "rows": [x for x in rows if x["n"] > 0], "all": overall,
                        "seconds": round(time.time() - t0, 1)}
        print(markdown({task: report[task]}), flush=True)
        write_json({"policy": str(a.policy), "args": dataclasses.asdict(a), "holds": holds, "tasks": report},
                   a.out_dir / "action_agreement.json")
    (a.out_dir / "action_agreement.md").write_text(markdown(report) + "\n")


if __name__ == "__main__":
    main(tyro.cli(Args))
