#!/usr/bin/env python
"""What does the frozen policy plan at the memory decision, with and without memory? The
open-loop choice probe (``tempofit_jax/eval/choice_probe.py``; training-free).

The task's expert leads each episode to its memory decision (as ``evaluate.py --handover``
does); the policy's calls are replayed through each variant's memory, and at the decision call
``--samples`` action chunks per episode are drawn from the same noises for every variant and
classified by where they head (``Task.decision_options``: right, wrong, still). Paired per
episode, the change in p(right) against memoryless is TempoFit's effect on the choice itself,
free of the closed loop's chaos.

    python scripts/probe_choice.py --policy tempofit_jax/assets/pi05_small --out-dir runs/choice

Prints a table per task; writes ``choice_probe.json`` and ``choice_probe.md``. Variants by name
(``--variants``, the evaluation's names) and as specs (``--custom NAME:field=value,...``).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import tyro

from tempofit_jax.envs.config import EVAL_REPLAN_EVERY
from tempofit_jax.eval.demo import BUNDLED_POLICY

# the memory tasks whose first move from the decision shows the choice (return_to_pad picks the
# cube off the tray first either way: Task.decision_options is None there)
CHOICE_TASKS = ("stove_toggle", "button_sequence", "cup_shell_game", "two_drawers", "two_in_bin")
# tasks whose decision frame (the hand home after the first stage) aliases the episode's first
# frame: the same plan from both is a wrong one at one of them. Memory is empty at the first
# call, so there every variant plans as memoryless; the probe reports the memoryless plan there.
START_ALIASED = ("stove_toggle", "button_sequence")


@dataclasses.dataclass(frozen=True)
class Args:
    """Command-line arguments.

    Attributes:
      policy: policy bundle directory.
      out_dir: where the JSON and markdown go.
      tasks: memory tasks with decision options.
      variants: variant names as in ``evaluate.py``, ``bundle`` (the bundle's measured memory)
        included (the first is the base of the paired columns).
      custom: more variants as ``NAME:field=value,...`` specs.
      episodes: expert-led episodes per task.
      batch: episodes recorded per batch.
      samples: action chunks sampled per episode, call and variant.
      offsets: policy calls probed from the decision call on, the expert driving on between them
        (the choice unfolds over several calls: the policy may head for the right thing and
        turn away on the way).
      seed: episode seed base (150000: not a training or evaluation seed set so far).
      replan_every: control steps between two policy calls (the protocol's K).
      record_steps: control steps recorded per episode (default: the task's own limit; every
        task's expert reaches its decision well within it).
      still: planned hand travel (metres) below which a chunk counts as "still".
      deterministic: GPU: XLA's deterministic ops and no kernel autotuning
        (``tempofit_jax/determinism.py``; on by default, ``--no-deterministic`` turns it off);
        the JSON records it under ``environment``.
      driver: who drives from the handover on: ``expert`` (the calls after the decision probe
        the expert's path), or the policy itself (its own states, where a closed-loop episode
        turns wrong): ``memoryless``, ``tempofit`` (TempoFit full), or the name of any variant
        of this run (e.g. a ``--custom`` one), which then drives with its own memory.
    """

    policy: Path = BUNDLED_POLICY
    out_dir: Path = Path("runs/choice")
    tasks: tuple[str, ...] = CHOICE_TASKS
    variants: tuple[str, ...] = ("memoryless", "tempofit", "placebo")
    custom: tuple[str, ...] = ("span32x2:capacity=32,write_every=2", "gain4:gain=4")
    episodes: int = 48
    batch: int = 48
    samples: int = 16
    offsets: int = 8
    seed: int = 150000
    replan_every: int = EVAL_REPLAN_EVERY
    record_steps: int | None = None
    still: float = 0.02
    driver: str = "expert"
    deterministic: bool = True


def main(a: Args) -> None:
    from tempofit_jax.determinism import enable_deterministic

    enable_deterministic(a.deterministic, field="probe_choice --deterministic")  # before anything computes
    import numpy as np
    from tqdm import tqdm

    from tempofit_jax.config import MEMORYLESS, TempoFitConfig
    from tempofit_jax.convert.atomic import atomic_path
    from tempofit_jax.eval import choice_probe as cp
    from tempofit_jax.eval.bundle import demo_holds, load_bundle
    from tempofit_jax.eval.variants import describe, resolve_rows
    from tempofit_jax.train.runinfo import run_environment, write_json

    if a.episodes < 2 or a.samples < 1 or not a.still > 0:
        raise ValueError(f"probe_choice: need --episodes >= 2, --samples >= 1 and --still > 0, got "
                         f"{a.episodes}, {a.samples}, {a.still}")
    bad = [t for t in a.tasks if t not in CHOICE_TASKS]
    if bad:
        raise ValueError(f"probe_choice: --tasks {bad} have no decision options; choose among {CHOICE_TASKS}")
    b = load_bundle(a.policy)
    variants = resolve_rows(a.variants, a.custom, b.model.depth, bundle=b, where="probe_choice: --variants",
                            custom_where="probe_choice: --custom")
    if "bundle" in variants and b.memory_overrides(a.tasks):
        raise ValueError(f"probe_choice: --variants bundle: the bundle's memory.json runs its own entries on "
                         f"{sorted(b.memory_overrides(a.tasks))}, and a probe row is one setting on every "
                         f"task; give that task's setting with --custom")
    base = next(iter(variants))
    drivers = {"expert": None, "memoryless": MEMORYLESS, "tempofit": TempoFitConfig(), **variants}
    if a.driver not in drivers:
        raise ValueError(f"probe_choice: --driver must be 'expert', 'memoryless', 'tempofit' or one of this "
                         f"run's variants {sorted(variants)}, got {a.driver!r}")
    driver = drivers[a.driver]
    holds = demo_holds(a.policy)
    out = {"policy": str(a.policy), "driver": a.driver, "seed": a.seed, "episodes": a.episodes, "samples": a.samples,
           "offsets": a.offsets,
           "replan_every": a.replan_every, "still": a.still, "holds": holds, "base": base,
           "variants": {n: {"describe": describe(c, b.model.depth), **dataclasses.asdict(c)}
                        for n, c in variants.items()},
           "environment": run_environment(), "tasks": {}}
    tables = []
    head = (f"driver from the handover on: {a.driver}; variants: "
            + "; ".join(f"{n}: {v['describe']}" for n, v in out["variants"].items()))
    a.out_dir.mkdir(parents=True, exist_ok=True)
    for task in a.tasks:
        t0 = time.perf_counter()
        env = b.make_env(task)
        print(f"{task}: recording {a.episodes} expert-led episodes ...", flush=True)
        data, dec, recorded = cp.record_decisions(b, task, episodes=a.episodes, batch=a.batch, seed=a.seed,
                                                  replan_every=a.replan_every, offsets=a.offsets,
                                                  record_steps=a.record_steps, driver=driver,
                                                  holds=holds, env=env)
        calls = int(dec.calls.call.max()) + a.offsets
        total = sum(calls if c.enabled else a.offsets for c in variants.values())
        with tqdm(total=total, desc=f"{task} replay") as bar:
            chunks = cp.replay_chunks(b, data, dec.calls, variants, replan_every=a.replan_every,
                                      samples=a.samples, offsets=a.offsets, seed=a.seed, progress=bar.update)
        kw = dict(max_delta=env.config.max_delta, still=a.still)
        per_call = lambda c, o: cp.classify(c, dec.hand[:, o], dec.xy[:, o], dec.valid[:, o], dec.right[:, o], **kw)
        codes = {n: np.stack([per_call(c[:, o], o) for o in range(a.offsets)], 1) for n, c in chunks.items()}
        expert = np.stack([per_call(dec.expert[:, o, None], o)[:, 0] for o in range(a.offsets)], 1)
        groups = np.asarray(dec.info["n_cubes"]) if "n_cubes" in dec.info else None
        report = cp.choice_report(codes, dec.present, base=base, groups=groups, seed=a.seed)
        change = cp.plan_change(chunks, codes, dec.present, base=base, max_delta=env.config.max_delta)
        expert_right = float(np.mean(expert[dec.present] == cp.RIGHT)) if a.driver == "expert" else None
        start = None
        if task in START_ALIASED:  # the memoryless plan at the first frame, against the decision's options
            first = dataclasses.replace(dec.calls, call=np.zeros_like(dec.calls.call))
            c0 = cp.replay_chunks(b, data, first, {"memoryless": MEMORYLESS}, replan_every=a.replan_every,
                                  samples=a.samples, seed=a.seed)["memoryless"][:, 0]
            s0 = cp.shares(cp.classify(c0, dec.hand[:, 0], dec.xy[:, 0], dec.valid[:, 0], dec.right[:, 0], **kw))
            start = {k: float(v.mean()) for k, v in s0.items()}
        out["tasks"][task] = {
            "recorded": recorded, "probed": int(dec.calls.call.size),
            "handover_mean": float(dec.handover.mean()), "decision_call_mean": float(dec.calls.call.mean()),
            "driver_moves": {"right": float(np.mean(expert[dec.present] == cp.RIGHT)),
                             "still": float(np.mean(expert[dec.present] == cp.STILL)),
                             "right_per_offset": [float(np.mean(expert[dec.present[:, o], o] == cp.RIGHT))
                                                  for o in range(a.offsets) if dec.present[:, o].any()]},
            "start_plan_for_the_decisions_option": start,
            "seconds": time.perf_counter() - t0, **report, "plan_change": change,
            "per_episode_right": {n: np.where(dec.present, cp.shares(c)["right"], np.nan).tolist()
                                  for n, c in codes.items()}}
        tables.append(cp.markdown(task, report, expert_right) + "\n" + cp.plan_change_markdown(change, base))
        if start is not None:
            tables[-1] += (f"\nAt the episode's first frame (which the decision frame aliases; no memory yet) "
                           f"the memoryless plan heads for the decision's right option with p = {start['right']:.3f} "
                           f"(wrong there), for another with {start['wrong']:.3f}.\n")
        print(tables[-1], flush=True)
        # after every task (atomically): a run cut off at a time limit keeps the tasks it finished
        out["finished"] = len(out["tasks"]) == len(a.tasks)
        write_json(out, a.out_dir / "choice_probe.json")
        with atomic_path(a.out_dir / "choice_probe.md", force=True) as tmp:
            tmp.write_text(head + "\n\n" + "\n".join(tables) + "\n")


if __name__ == "__main__":
    main(tyro.cli(Args))
