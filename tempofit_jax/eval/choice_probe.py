"""What does the policy plan at the memory decision? A training-free, open-loop choice probe.

The closed-loop handover (``eval --handover``) says what each episode committed to there, but one
episode is one draw of a chaotic loop (the same policy compiled twice flips a quarter of them).
This probe asks the policy's action distribution itself, at the decision state:

1. The task's expert leads each episode to its memory decision exactly as ``--handover`` does
   (``envs.expert.make_guide``) and records every frame; the decision call is the last policy
   call (every ``replan_every`` steps) at or before the handover step: its frame is the state
   the lead left, before any driven step (a later call would already show one step of whoever
   drives on, for the expert a step towards the right option).
2. The policy's calls ``0 .. decision`` are replayed through each variant's memory (the FIFO,
   write stride and FGTB times of a rollout: ``Policy.prefix_fn``), so at the decision its
   memory holds the same past a ``--handover`` rollout's would.
3. From each variant's prefix cache there, ``samples`` action chunks are drawn from the **same
   noises per episode** for every variant, and each chunk's planned hand travel (the sum of its
   xy deltas times the env's ``max_delta``) is classified by the option it heads for
   (``Task.decision_options``): **right**, **wrong**, or **still** (travel under ``still``
   metres).

Per episode and variant that gives p(right), p(wrong), p(still) from many draws; the variants
are paired per episode and noise, so the difference in p(right) against memoryless is measured
without the closed loop's amplification. The expert's own next ``action_horizon`` steps from the
decision are classified the same way (a check of the classifier: the expert knows the fact).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.config import TempoFitConfig
from tempofit_jax.eval.alias_probe import DecisionCalls, batch_at, call_frames, episode_bounds, frame_index
from tempofit_jax.eval.wilson import sign_test

RIGHT, WRONG, STILL = 1, -1, 0


# ---------------------------------------------------------------- recording the expert's lead
@dataclasses.dataclass(frozen=True)
class Decisions:
    """The recorded episodes that reached the decision, at their decision call and the
    ``offsets - 1`` calls after it (the expert driving on): ``calls`` (``label`` = the right
    option at the decision), ``present`` bool [E, O] (the episode still runs at that call), the
    options there (``xy`` [E, O, M, 2], ``valid`` [E, O, M], ``right`` [E, O]), the hand's xy
    ([E, O, 2]), the expert's next chunk (env units [E, O, AH, Da]), the handover step [E] and
    the scene's privileged fields at the decision (``info``, leaves [E, ...])."""

    calls: DecisionCalls
    present: np.ndarray
    xy: np.ndarray
    valid: np.ndarray
    right: np.ndarray
    hand: np.ndarray
    expert: np.ndarray
    handover: np.ndarray
    info: dict


def record_decisions(bundle, task: str, *, episodes: int, batch: int, seed: int, replan_every: int,
                     offsets: int = 1, near: float = 0.05, record_steps: int | None = None,
                     holds: str = "count", driver: TempoFitConfig | None = None, env=None):
    """Record ``episodes`` expert-led episodes of ``task`` (in batches of ``batch``, seeds
    ``fold_in(key(seed), j)``) up to ``record_steps`` control steps (default: the env's limit)
    and find each one's decision call. With ``driver=None`` the expert keeps driving after the
    handover (as the policy of the recording rollout), so the frames and actions past it are the
    expert's too; with a ``TempoFitConfig`` the bundle's policy with that memory drives from the
    handover (as ``eval --handover`` runs it, its memory holding the expert's lead), so the calls
    after the decision probe the policy's own states, and ``Decisions.expert`` holds the
    driver's executed actions instead.

    An episode is ``present`` at a call while it runs and its hand is still more than ``near``
    metres (xy) from the right option: closer, the move's direction no longer tells the options
    apart.

    Returns (FrameData of all recorded frames, :class:`Decisions`, episodes recorded); episodes
    whose handover did not come within the recording are left out."""
    from tempofit_jax.envs.expert import expert_state, make_expert, make_guide
    from tempofit_jax.envs.rollout import make_rollout
    from tempofit_jax.envs.tasks.base import Task
    from tempofit_jax.train.data import gather_frames
    from tempofit_jax.train.demos import concat_demos, demos_to_numpy, rollout_record

    if min(episodes, batch, replan_every, offsets) < 1:
        raise ValueError(f"record_decisions: episodes, batch, replan_every and offsets must be >= 1, got "
                         f"{episodes}, {batch}, {replan_every}, {offsets}")
    if not near >= 0:
        raise ValueError(f"record_decisions: near must be >= 0 metres, got {near!r}")
    env = bundle.make_env(task) if env is None else env
    if env.task.decision_waypoint is None or type(env.task).decision_options is Task.decision_options:
        raise ValueError(f"record_decisions: task {task!r} has no decision options (its Task.decision_options "
                         f"is None: the first move after its decision is the same either way)")
    steps = env.max_steps if record_steps is None else int(record_steps)
    if steps < 1:
        raise ValueError(f"record_decisions: record_steps must be >= 1, got {record_steps}")
    if driver is None:
        policy_fn, reset_fn = make_expert(env, horizon=replan_every, advance=replan_every, holds=holds)
        start_state = lambda key: expert_state(batch)
    else:
        from tempofit_jax.eval.harness import policy_fns

        pol, policy_fn, reset_fn = policy_fns(bundle, driver, bundle.model.num_flow_steps)
        params = jax.tree.map(jnp.asarray, bundle.params)
        start_state = lambda key: (params, pol.init_state(batch, jax.random.fold_in(key, 1)),
                                   jnp.zeros((batch,), bool))
    run = jax.jit(make_rollout(env, policy_fn, batch, replan_every=replan_every, reset_fn=reset_fn,
                               max_steps=steps, privileged=True, record=True, jit=False,
                               guide=make_guide(env, holds)))
    parts, infos, handover = [], [], []
    n_batches = -(-episodes // batch)
    for j in range(n_batches):
        key = jax.random.fold_in(jax.random.key(seed), j)
        r = run(start_state(key), key)
        rec = rollout_record(r, env, info=True)
        part = demos_to_numpy(rec, 0, j * batch, only_successful=False)
        infos.append(part.pop("info"))
        parts.append(part)
        handover.append(np.asarray(r.handover))
    episode_id = np.concatenate([p["episode_id"] for p in parts])
    info = jax.tree.map(lambda *x: np.concatenate(x), *infos)
    handover = np.concatenate(handover)  # by episode id (batch j, row i: j * batch + i)
    data = concat_demos(parts)
    starts, lengths = episode_bounds(episode_id)
    ids = episode_id[starts]
    ok = (ids < episodes) & (handover[ids] >= 0)  # the last batch's rows past `episodes` left out
    s, ln, e = starts[ok], lengths[ok], ids[ok]
    call = handover[e].astype(np.int64) // replan_every  # the last call before a driven step
    ok = call * replan_every < ln
    if not ok.any():
        raise ValueError(f"record_decisions: no episode of {task!r} reached its decision within "
                         f"{steps} recorded steps")
    s, ln, e, call = s[ok], ln[ok], e[ok], call[ok]
    at_call = call[:, None] + np.arange(offsets)[None]  # [E, O]
    frames = frame_index(s, ln, at_call, replan_every)  # [E, O]
    at = jax.tree.map(lambda x: x[frames], info)  # leaves [E, O, ...]
    xy, valid, right = (np.asarray(x) for x in
                        jax.vmap(jax.vmap(env.task.decision_options))(jax.tree.map(jnp.asarray, at)))
    right = right.astype(np.int64)
    expert = np.asarray(gather_frames(data, jnp.asarray(frames.reshape(-1)), bundle.model.action_horizon)["actions"])
    xy, hand = xy.astype(np.float64), np.asarray(at["hand"][..., :2], np.float64)
    far = np.linalg.norm(np.take_along_axis(xy, right[..., None, None], 2)[:, :, 0] - hand, axis=-1) > near
    present = (at_call * replan_every < ln[:, None]) & far
    keep = present[:, 0]  # an episode whose hand starts at its target has no choice to probe
    if not keep.any():
        raise ValueError(f"record_decisions: no episode of {task!r} is more than near={near} m from its "
                         f"right option at its decision")
    calls = DecisionCalls(start=s[keep], length=ln[keep], call=call[keep], label=right[keep, 0])
    return data, Decisions(calls=calls, present=present[keep], xy=xy[keep], valid=valid[keep].astype(bool),
                           right=right[keep], hand=hand[keep],
                           expert=expert.reshape(frames.shape + expert.shape[1:])[keep], handover=handover[e][keep],
                           info=jax.tree.map(lambda x: x[keep, 0], at)), n_batches * batch


# ---------------------------------------------------------------- classifying a planned move
def planned_travel(chunks, max_delta: float) -> np.ndarray:
    """A chunk's planned hand travel ``max_delta · Σ_t (dx_t, dy_t)``: float64 [..., 2] from
    env-unit actions [..., AH, Da]."""
    return max_delta * np.asarray(chunks, np.float64)[..., :2].sum(-2)


def classify(chunks, hand, xy, valid, right, *, max_delta: float, still: float) -> np.ndarray:
    """The option each chunk heads for: int8 [E, ...] of RIGHT / WRONG / STILL.

    chunks: env-unit actions [E, ..., AH, Da] (dx, dy, ... in [-1, 1]); hand [E, 2]; xy [E, M, 2];
    valid bool [E, M]; right int [E]. The planned travel is ``max_delta · Σ_t (dx_t, dy_t)``; under
    ``still`` metres the chunk is STILL, else it heads for the valid option whose direction from
    the hand has the largest cosine with the travel."""
    c = np.asarray(chunks, np.float64)
    e = c.shape[0]
    hand, xy, valid, right = (np.asarray(hand, np.float64), np.asarray(xy, np.float64),
                              np.asarray(valid, bool), np.asarray(right))
    m = xy.shape[1] if xy.ndim == 3 else -1
    for name, x, shape in (("hand", hand, (e, 2)), ("xy", xy, (e, m, 2)), ("valid", valid, (e, m)),
                           ("right", right, (e,))):
        if x.shape != shape:
            raise ValueError(f"classify: {name} must have shape {shape} for {e} episodes, got {x.shape}")
    if c.ndim < 3 or c.shape[-1] < 2:
        raise ValueError(f"classify: chunks must be [E, ..., AH, Da >= 2], got {c.shape}")
    if np.any((right < 0) | (right >= m)) or not np.all(valid[np.arange(e), right]):
        raise ValueError("classify: every episode's right option must be a valid row of xy")
    travel = planned_travel(c, max_delta)  # [E, ..., 2]
    lead = travel.shape[1:-1]
    to = xy - hand[:, None]  # [E, M, 2]
    to = to / np.maximum(np.linalg.norm(to, axis=-1, keepdims=True), 1e-12)
    t = travel.reshape(e, -1, 2)
    cos = np.einsum("end,emd->enm", t, to) / np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)
    cos = np.where(valid[:, None, :], cos, -np.inf)
    pick = np.argmax(cos, -1)  # [E, n]
    out = np.where(pick == right[:, None], RIGHT, WRONG)
    out = np.where(np.linalg.norm(t, axis=-1) < still, STILL, out)
    return out.reshape((e,) + lead).astype(np.int8)


# ---------------------------------------------------------------- the policy's plans there
def replay_chunks(bundle, data, calls: DecisionCalls, variants: dict[str, TempoFitConfig], *,
                  replan_every: int, samples: int, offsets: int = 1, seed: int = 0, params=None,
                  progress=None) -> dict:
    """Per variant: ``samples`` action chunks (env units [E, offsets, samples, AH, Da]) sampled at
    each episode's decision call and the ``offsets - 1`` calls after it, from the variant's prefix
    cache there; the same noises per episode and offset for every variant. A memoryful variant's
    memory is filled by replaying the episode's calls before (its own FIFO, stride and FGTB
    times: ``Policy.prefix_fn``); calls past an episode's end repeat its last frame."""
    from tempofit_jax.models import pi0
    from tempofit_jax.policy import make_policy

    if samples < 1 or offsets < 1:
        raise ValueError(f"replay_chunks: samples and offsets must be >= 1, got {samples}, {offsets}")
    if not variants:
        raise ValueError("replay_chunks: no variants")
    e = int(calls.call.size)
    if e == 0:
        raise ValueError("replay_chunks: no decision calls")
    bad = [n for n, c in variants.items() if not isinstance(c, TempoFitConfig)]
    if bad:
        raise ValueError(f"replay_chunks: variants {bad} are not TempoFitConfigs (frame stacking is not probed)")
    model = bundle.model
    params = jax.tree.map(jnp.asarray, bundle.params if params is None else params)
    noise = jax.random.normal(jax.random.key(seed), (offsets, samples, e, model.action_horizon,
                                                      model.action_dim), jnp.float32)
    out = {}
    for name, cfg in variants.items():
        pol = make_policy(model, cfg, num_steps=model.num_flow_steps)
        prefix = jax.jit(pol.prefix_fn)

        @jax.jit
        def sample(params, cache, noise):
            draw = lambda n: pi0.sample_from_cache(params, pol.prefix_config, cache, n, num_steps=pol.num_steps)
            return bundle.adapter.actions_to_env(jax.vmap(draw)(noise))  # [N, E, AH, Da]

        state = pol.init_state(e, jax.random.key(seed))
        held = [None] * offsets
        if cfg.enabled:  # every call from the first, through the memory
            plan = [(np.full(e, c), calls.call + np.arange(offsets)[:, None] == c)
                    for c in range(int(calls.call.max()) + offsets)]
        else:  # no memory: only the probed calls themselves
            plan = [(calls.call + o, np.eye(offsets, dtype=bool)[:, o:o + 1].repeat(e, 1)) for o in range(offsets)]
        for at, rows in plan:  # rows: bool [offsets, E], the offsets this call is for
            cache, state = prefix(params, state, batch_at(bundle, data, call_frames(calls, at, replan_every))["obs"])
            for o in np.flatnonzero(rows.any(1)):
                held[o] = cache if held[o] is None else _keep_rows(held[o], cache, jnp.asarray(rows[o]))
            if progress is not None:
                progress(1)
        out[name] = np.stack([np.swapaxes(np.asarray(sample(params, held[o], noise[o])), 0, 1)
                              for o in range(offsets)], 1)
    return out


@jax.jit
def _keep_rows(held, cache, rows):
    """The prefix cache ``cache`` in the episodes ``rows`` (bool [B]), ``held`` in the others
    (K / V are [L, B, ...]; the mask and state [B, ...])."""
    pick = lambda h, c, axis: jnp.where(rows.reshape((1,) * axis + (-1,) + (1,) * (h.ndim - axis - 1)), c, h)
    return cache.replace(
        k=pick(held.k, cache.k, 1), v=pick(held.v, cache.v, 1), mask=pick(held.mask, cache.mask, 0),
        state=None if cache.state is None else pick(held.state, cache.state, 0))


# ---------------------------------------------------------------- how far memory moves a plan
def plan_change(chunks: dict[str, np.ndarray], codes: dict[str, np.ndarray], present, *, base: str,
                max_delta: float) -> dict:
    """How far each variant's plans lie from ``base``'s drawn from the same noise: an inert
    memory (all ``d_right`` near 0) and a memory that moves the plan, only not towards the
    right option, read the same in p(right); this tells them apart.

    ``chunks`` {variant: env-unit actions [E, O, N, AH, Da]}, ``codes`` {variant: int [E, O, N]}
    (``classify``), ``present`` bool [E, O]. Over the present (episode, call, sample) draws, per
    variant: ``shift_m``, the mean distance between its planned hand travel (``max_delta · Σ_t
    (dx_t, dy_t)``) and ``base``'s for the same draw; ``travel_m``, its own mean travel length;
    ``flip``, the share of draws whose class (right / wrong / still) differs from ``base``'s."""
    if base not in chunks or base not in codes:
        raise ValueError(f"plan_change: base variant {base!r} must be in chunks and codes")
    if set(chunks) != set(codes):
        raise ValueError(f"plan_change: chunks and codes name different variants: {sorted(chunks)} vs {sorted(codes)}")
    present = np.asarray(present, bool)
    b = np.asarray(chunks[base], np.float64)
    if b.ndim != 5 or b.shape[:2] != present.shape or b.shape[-1] < 2:
        raise ValueError(f"plan_change: chunks must be [E, O, N, AH, Da >= 2] with [E, O] = present's "
                         f"{present.shape}, got {b.shape} for {base!r}")
    tb, cb, out = planned_travel(b, max_delta), np.asarray(codes[base]), {}  # travel [E, O, N, 2]
    for name, c in chunks.items():
        if np.shape(c) != b.shape or np.shape(codes[name]) != b.shape[:3]:
            raise ValueError(f"plan_change: {name!r} has chunks {np.shape(c)} / codes {np.shape(codes[name])}, "
                             f"expected {b.shape} / {b.shape[:3]} like {base!r}")
        tv = planned_travel(c, max_delta)
        shift = np.linalg.norm(tv - tb, axis=-1)[present]  # [present draws, N]
        flip = (np.asarray(codes[name]) != cb)[present]
        out[name] = {"shift_m": float(shift.mean()), "travel_m": float(np.linalg.norm(tv, axis=-1)[present].mean()),
                     "flip": float(flip.mean())}
    return out


def plan_change_markdown(change: dict, base: str) -> str:
    """A table of :func:`plan_change`'s rows."""
    lines = [f"How far each variant's plans lie from `{base}`'s, drawn from the same noise (over the path):", "",
             "| variant | mean planned travel (cm) | mean distance to the base's plan (cm) | class changed |",
             "|---|---|---|---|"]
    for name, r in change.items():
        lines.append(f"| {name} | {100 * r['travel_m']:.2f} | {100 * r['shift_m']:.2f} | {r['flip']:.3f} |")
    return "\n".join(lines + [""])


# ---------------------------------------------------------------- the report
def shares(codes) -> dict:
    """Per-episode shares of the sampled plans: {"right", "wrong", "still"} float [E]."""
    c = np.asarray(codes)
    return {"right": np.mean(c == RIGHT, -1), "wrong": np.mean(c == WRONG, -1), "still": np.mean(c == STILL, -1)}


def bootstrap_mean_ci(x, *, n_boot: int = 10000, seed: int = 0) -> tuple[float, float]:
    """95 % percentile-bootstrap interval of the mean of ``x`` over its entries (episodes)."""
    x = np.asarray(x, np.float64)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"bootstrap_mean_ci: x must be a non-empty 1-D array, got shape {x.shape}")
    idx = np.random.default_rng(seed).integers(0, x.size, (n_boot, x.size))
    m = x[idx].mean(1)
    return float(np.quantile(m, 0.025)), float(np.quantile(m, 0.975))


def _paired_rows(per_episode: dict[str, dict], base: str, seed: int) -> dict:
    """{variant: mean shares, and against ``base`` the paired change of p(right)} from
    per-episode shares {variant: {"right"/"wrong"/"still": [E]}}."""
    out, b = {}, per_episode[base]["right"]
    for name, s in per_episode.items():
        row = {k: float(np.mean(v)) for k, v in s.items()}
        row["episodes"] = int(b.size)
        if name != base:
            d = s["right"] - b
            up, down = int(np.sum(d > 0)), int(np.sum(d < 0))
            row.update(d_right=float(d.mean()), d_right_ci95=list(bootstrap_mean_ci(d, seed=seed)),
                       up=up, down=down, p=sign_test(up, down))
        out[name] = row
    return out


def choice_report(codes: dict[str, np.ndarray], present, *, base: str = "memoryless", groups=None,
                  seed: int = 0) -> dict:
    """``codes`` {variant: int [E, O, N]} (``classify`` per offset), ``present`` bool [E, O].

    Per offset (the episodes still running there) and over the **path** (per episode, the mean
    of its p(right) / p(wrong) / p(still) over its present offsets): per variant the mean shares,
    and against ``base`` the paired per-episode change of p(right) with a bootstrap 95 %
    interval, the episodes where it rose / fell and a two-sided sign test. ``groups`` (int [E],
    e.g. a scene's cube count) adds the path rows per group."""
    if base not in codes:
        raise ValueError(f"choice_report: base variant {base!r} is not among {sorted(codes)}")
    present = np.asarray(present, bool)
    shapes = {k: np.asarray(v).shape[:2] for k, v in codes.items()}
    bad = {k: sh for k, sh in shapes.items() if sh != present.shape}
    if bad:
        raise ValueError(f"choice_report: codes must be [E, O, N] with [E, O] = present's {present.shape}, got {bad}")
    if not present[:, 0].all():
        raise ValueError("choice_report: every episode must be present at its decision call (offset 0)")
    sh = {k: shares(v) for k, v in codes.items()}  # {variant: {kind: [E, O]}}
    offsets = []
    for o in range(present.shape[1]):
        m = present[:, o]
        if m.sum() >= 1:
            offsets.append({"offset": o, **_paired_rows({k: {c: x[m, o] for c, x in s.items()} for k, s in sh.items()},
                                                         base, seed)})
    n_present = present.sum(1)
    path = {k: {c: np.where(present, x, 0.0).sum(1) / n_present for c, x in s.items()} for k, s in sh.items()}
    report = {"base": base, "path": _paired_rows(path, base, seed), "offsets": offsets, "groups": {}}
    if groups is not None:
        g = np.asarray(groups)
        if g.shape != (present.shape[0],):
            raise ValueError(f"choice_report: groups must have shape ({present.shape[0]},), got {g.shape}")
        report["groups"] = {int(v): _paired_rows({k: {c: x[g == v] for c, x in s.items()} for k, s in path.items()},
                                                 base, seed) for v in np.unique(g)}
    return report


def markdown(task: str, report: dict, expert_right: float | None = None) -> str:
    """Per task: the path table (a row per variant: its shares, its change against the base) and
    p(right) per offset; the path table per group."""
    def table(rows, title):
        lines = [title, "", "| variant | p(right) | p(wrong) | p(still) | Δ p(right) [95 %] | episodes up / down (p) |",
                 "|---|---|---|---|---|---|"]
        for name, r in rows.items():
            d = ("" if "d_right" not in r else
                 f"{r['d_right']:+.3f} [{r['d_right_ci95'][0]:+.3f}, {r['d_right_ci95'][1]:+.3f}]")
            ud = "" if "up" not in r else f"+{r['up']} / −{r['down']} ({r['p']:.2g})"
            lines.append(f"| {name} | {r['right']:.3f} | {r['wrong']:.3f} | {r['still']:.3f} | {d} | {ud} |")
        return lines + [""]

    path = report["path"]
    n = next(iter(path.values()))["episodes"]
    head = f"**{task}**, over the path ({n} episodes, {len(report['offsets'])} calls from the decision"
    head += "" if expert_right is None else f"; the expert's own moves classified right: {expert_right:.0%}"
    lines = table(path, head + ")")
    names = list(path)
    lines += ["p(right) per call from the decision:", "", "| variant | " + " | ".join(
        f"{r['offset']} ({next(iter(v for k, v in r.items() if k in names))['episodes']})" for r in report["offsets"]) + " |",
        "|---|" + "---|" * len(report["offsets"])]
    for name in names:
        lines.append(f"| {name} | " + " | ".join(f"{r[name]['right']:.2f}" for r in report["offsets"]) + " |")
    lines.append("")
    for g, rows in report["groups"].items():
        lines += table(rows, f"{task}, group {g}, over the path ({next(iter(rows.values()))['episodes']} episodes)")
    return "\n".join(lines)
