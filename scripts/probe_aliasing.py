#!/usr/bin/env python
"""Can the hidden cube count of ``two_in_bin`` be read from the policy's prefix cache at the
task's decision, without memory, with TempoFit's memory, and from the oldest frame the memory
holds? (``tempofit_jax/eval/alias_probe.py``; training-free, the expert drives.)

    python scripts/probe_aliasing.py --policy tempofit_jax/assets/pi05_small --out-dir runs/alias

Prints a table per offset (policy calls after the decision) with a row per decoder layer;
writes ``alias_probe.json`` and ``alias_probe.md``. ``--custom NAME:field=value,...`` probes
another memory (e.g. ``span256:capacity=32,write_every=4``) instead of TempoFit full.
``--driver memoryless`` (or ``tempofit``: with the probed memory) replays the policy's own
episodes, solved or not, at the protocol's re-planning period, instead of the expert's: the
states where a policy actually fails.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

import tyro

from tempofit_jax.envs.config import EVAL_REPLAN_EVERY
from tempofit_jax.eval.demo import BUNDLED_POLICY


@dataclasses.dataclass(frozen=True)
class Args:
    """Command-line arguments.

    Attributes:
      policy: policy bundle directory.
      out_dir: where the JSON and markdown go.
      episodes: expert episodes (both counts, drawn as the task draws them).
      batch: episodes recorded per batch.
      seed: the episodes' seed base (999: not a training seed).
      offsets: probed calls, from the decision call on.
      folds: cross-validation folds (grouped by episode).
      custom: the memory to probe, as a variant spec (default TempoFit full).
      replan_every: control steps between two policy calls (the protocol's K).
      driver: who drives the replayed episodes: the scripted expert, or the policy itself
        (memoryless, or with the probed memory).
    """

    policy: Path = BUNDLED_POLICY
    out_dir: Path = Path("runs/alias")
    episodes: int = 96
    batch: int = 32
    seed: int = 999
    offsets: int = 4
    folds: int = 5
    custom: str | None = None
    replan_every: int = EVAL_REPLAN_EVERY
    driver: Literal["expert", "memoryless", "tempofit"] = "expert"


def main(a: Args) -> None:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    from tempofit_jax.config import MEMORYLESS, TempoFitConfig
    from tempofit_jax.convert.atomic import atomic_path
    from tempofit_jax.eval import alias_probe as ap
    from tempofit_jax.eval.bundle import load_bundle
    from tempofit_jax.eval.variants import describe, parse_variant_spec
    from tempofit_jax.train.demos import concat_demos, make_recorder
    from tempofit_jax.train.runinfo import write_json

    if a.episodes < 2 * a.folds or a.batch < 1:
        raise ValueError(f"probe_aliasing: --episodes must be >= 2 * --folds ({2 * a.folds}) and --batch >= 1, "
                         f"got {a.episodes}, {a.batch}")
    name, tf = ("full", TempoFitConfig()) if a.custom is None else parse_variant_spec(a.custom)
    b = load_bundle(a.policy)
    env = b.make_env("two_in_bin")
    n_batches = -(-a.episodes // a.batch)
    if a.driver == "expert":
        run, make_state = make_recorder(env, a.batch, replan_every=a.replan_every, info=True), None
    else:
        from tempofit_jax.envs.rollout import make_rollout
        from tempofit_jax.eval.harness import policy_fns

        pol, policy_fn, reset_fn = policy_fns(b, MEMORYLESS if a.driver == "memoryless" else tf,
                                              b.model.num_flow_steps)
        run = jax.jit(make_rollout(env, policy_fn, a.batch, replan_every=a.replan_every, reset_fn=reset_fn,
                                   privileged=True, record=True, jit=False))
        params = jax.tree.map(jnp.asarray, b.params)
        make_state = lambda key: (params, pol.init_state(a.batch, jax.random.fold_in(key, 1)),
                                  jnp.zeros((a.batch,), bool))
    print(f"recording {n_batches} x {a.batch} episodes driven by the {a.driver} ...", flush=True)
    parts, info, success = ap.recorded_episodes(env, run, a.batch, n_batches, a.seed, make_state)
    episode_id = np.concatenate([p["episode_id"] for p in parts])
    data = jax.tree.map(jnp.asarray, concat_demos(parts))
    calls = ap.decision_calls(episode_id, info["step"], info["in_bin"], info["n_cubes"], a.replan_every)
    n_calls = int(calls.call.max()) + a.offsets
    with tqdm(total=n_calls, desc=f"replay ({name})") as bar:
        rep = ap.replay_features(b, data, calls, tempofit=tf, replan_every=a.replan_every, offsets=a.offsets,
                                 progress=bar.update)
    inputs = ap.input_features(data, calls, replan_every=a.replan_every, offsets=a.offsets)
    report = ap.alias_report(rep, calls, n_folds=a.folds, seed=a.seed, agreement=a.driver == "expert",
                             inputs=inputs)
    probed_ids = episode_id[calls.start]  # ids are j * batch + e, every episode kept: success's index
    outcome = {int(v): {"probed": int(np.sum(calls.label == v)),
                        "solved": int(success[probed_ids[calls.label == v]].sum())}
               for v in np.unique(calls.label)}
    n_cubes = info["n_cubes"][ap.episode_bounds(episode_id)[0]]
    n_by_count = {int(v): int(np.sum(n_cubes == v)) for v in np.unique(n_cubes)}
    a.out_dir.mkdir(parents=True, exist_ok=True)
    write_json({"policy": str(a.policy), "seed": a.seed, "episodes": a.episodes, "probed": int(calls.call.size),
                "driver": a.driver, "episodes_by_count": n_by_count, "outcome_of_probed": outcome,
                "solved": int(success.sum()),
                "replan_every": a.replan_every, "variant": name, "tempofit": dataclasses.asdict(tf),
                "decision_call": {"mean": float(calls.call.mean()), "by_count": {
                    int(v): float(calls.call[calls.label == v].mean()) for v in np.unique(calls.label)}},
                **report}, a.out_dir / "alias_probe.json")
    table = (f"variant {name}: {describe(tf, b.model.depth)}; driver {a.driver}; {success.size} episodes "
             f"(by count {n_by_count}), {int(success.sum())} solved; probed (reached the decision) by count: "
             f"{outcome}\n\n" + ap.markdown(report))
    with atomic_path(a.out_dir / "alias_probe.md", force=True) as tmp:
        tmp.write_text(table + "\n")
    print(table)


if __name__ == "__main__":
    main(tyro.cli(Args))
