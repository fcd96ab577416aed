"""On-policy action agreement: how the policy's actions differ from the expert's on the
states the policy itself reaches (the error DAgger trains on), as a diagnostic.

The policy drives every episode closed-loop at the evaluation's re-planning period (its chunks
executed ``replan_every`` actions at a time, as in ``evaluate.py``), and at every control step
the task's scripted expert, reading the privileged state, says what it would do there
(``envs.rollout.Takeover`` with a switch step past the episode's end). Nothing is trained.
Open-loop imitation (``eval.open_loop``) scores the policy on the expert's own states; this
scores it where it actually goes, and splits the episode into time windows, because the two
differ most once the first small errors have compounded.

Per window of control steps, over the steps taken before the episode ended
(:func:`agreement_stats`; translation = the first three action dims, in the env's units of
``max_delta`` per step, the gripper = the fourth):

* ``speed_expert``, ``speed_policy``: mean translation norm;
* ``cos_median``, ``cos_mean``: cosine between the two translations (steps where both move);
* ``progress``: the policy's displacement along the expert's direction, summed, over the
  expert's summed speed (1 = as far as the expert, in its direction; 0 = no net progress);
* ``stop_policy``, ``stop_expert``: fraction of steps whose translation norm is below
  ``stop_tol``; ``stall``: the policy stops while the expert moves faster than ``move_tol``;
* ``grip_agree``: the two gripper commands have the same sign.
"""

from __future__ import annotations

import dataclasses

import numpy as np

DEFAULT_WINDOWS = (0, 10, 20, 40, 80, 160, 320, 640)
METRICS = ("speed_expert", "speed_policy", "cos_median", "cos_mean", "progress", "stop_policy",
           "stop_expert", "stall", "grip_agree")
_NEVER = 2 ** 30  # a takeover switch step past any episode's end: the policy drives throughout


def _check(name: str, x: np.ndarray, shape: tuple, dtype_kind: str) -> None:
    if x.shape != shape or x.dtype.kind not in dtype_kind:
        raise ValueError(f"agreement_stats: {name} must be {dtype_kind!r}-kind {shape}, got "
                         f"{x.dtype} {x.shape}")


def agreement_stats(expert: np.ndarray, policy: np.ndarray, valid: np.ndarray, *,
                    windows: tuple[int, ...] = DEFAULT_WINDOWS, stop_tol: float = 0.15,
                    move_tol: float = 0.5) -> list[dict]:
    """The module docstring's metrics per window ``[windows[i], windows[i+1])`` of control steps.

    expert, policy: float [T, B, A >= 4] (the expert's label and the executed action at every
    step); valid: bool [T, B] (the step was taken before the episode ended). A window with no
    valid step reports ``n = 0`` and NaN metrics.
    """
    expert, policy, valid = np.asarray(expert), np.asarray(policy), np.asarray(valid)
    if expert.ndim != 3 or expert.shape[2] < 4:
        raise ValueError(f"agreement_stats: expert must be float [T, B, A >= 4], got {expert.shape}")
    _check("expert", expert, expert.shape, "f")
    _check("policy", policy, expert.shape, "f")
    _check("valid", valid, expert.shape[:2], "b")
    w = tuple(int(x) for x in windows)
    if len(w) < 2 or w[0] < 0 or any(b <= a for a, b in zip(w, w[1:])):
        raise ValueError(f"agreement_stats: windows must be >= 2 strictly increasing step counts "
                         f">= 0, got {windows}")
    if not 0.0 <= stop_tol < move_tol:
        raise ValueError(f"agreement_stats: need 0 <= stop_tol < move_tol, got {stop_tol}, {move_tol}")
    e = expert.astype(np.float64)
    p = policy.astype(np.float64)
    ne = np.linalg.norm(e[..., :3], axis=-1)
    npl = np.linalg.norm(p[..., :3], axis=-1)
    dot = (e[..., :3] * p[..., :3]).sum(-1)
    moving = (ne > 1e-6) & (npl > 1e-6)
    cos_all = np.where(moving, dot / np.maximum(ne * npl, 1e-12), np.nan)
    along = np.where(ne > 1e-6, dot / np.maximum(ne, 1e-12), 0.0)  # policy displacement along the expert's
    stall = (npl < stop_tol) & (ne > move_tol)
    grip = np.sign(e[..., 3]) == np.sign(p[..., 3])
    t = np.arange(e.shape[0])[:, None]
    out = []
    for lo, hi in zip(w, w[1:]):
        m = valid & (t >= lo) & (t < hi)
        n = int(m.sum())
        row = {"window": [lo, hi], "n": n}
        if n == 0:
            row.update({k: float("nan") for k in METRICS})
            out.append(row)
            continue
        cos = cos_all[m & moving]
        row.update({
            "speed_expert": float(ne[m].mean()),
            "speed_policy": float(npl[m].mean()),
            "cos_median": float(np.median(cos)) if cos.size else float("nan"),
            "cos_mean": float(cos.mean()) if cos.size else float("nan"),
            "progress": float(along[m].sum() / ne[m].sum()) if ne[m].sum() > 0 else float("nan"),
            "stop_policy": float((npl[m] < stop_tol).mean()),
            "stop_expert": float((ne[m] < stop_tol).mean()),
            "stall": float(stall[m].mean()),
            "grip_agree": float(grip[m].mean()),
        })
        out.append(row)
    return out


@dataclasses.dataclass(frozen=True)
class AgreementRun:
    """One task's closed-loop episodes with the expert's labels (numpy, time-major)."""

    task: str
    expert: np.ndarray     # [T, B, A] the expert's action at every state reached
    policy: np.ndarray     # [T, B, A] the executed (policy's) action
    valid: np.ndarray      # [T, B] step taken before the episode ended
    success: np.ndarray    # [B]
    length: np.ndarray     # [B]
    info: dict = None      # the privileged state before every step ({key: [T, B, ...]})


def episode_keys(seed: int, n_episodes: int):
    """(reset keys [B], policy noise key) of an agreement run's ``seed``: episode ``e`` starts
    from ``fold_in(key(seed), e)``."""
    import jax
    import jax.numpy as jnp

    base = jax.random.key(seed)
    return (jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n_episodes)),
            jax.random.fold_in(base, 1_000_003))


def make_agreement_run(bundle, task: str, n_episodes: int, *, tempofit=None, replan_every: int = 2,
                       num_flow_steps: int = 10, noise_scale: float = 1.0,
                       max_steps_scale: float = 1.0, resync: bool = True, holds: str = "count"):
    """``go(seed) -> AgreementRun`` for ``task`` (compiled once; the policy's memory config
    ``tempofit`` defaults to memoryless). A seed's episodes come from :func:`episode_keys`, so
    a run is reproducible and its episodes do not depend on the batch.
    ``max_steps_scale``: the episode limit is the task's default times this (as ``evaluate.py
    --max-steps-scale``). ``resync``: the labelling expert continues its plan from the state it
    finds (``Task.resync``), not from the last waypoint it saw reached; without it, its labels
    keep pointing back to any waypoint the policy skipped. ``holds``: how the labelling expert
    ends its waits (``envs.expert``; label with the one the policy's demos used)."""
    import jax
    import jax.numpy as jnp

    from tempofit_jax.config import MEMORYLESS
    from tempofit_jax.envs.expert import expert_state, make_expert
    from tempofit_jax.envs.rollout import Takeover, make_rollout
    from tempofit_jax.envs.tasks import TASKS
    from tempofit_jax.eval.harness import policy_fns

    if n_episodes < 1:
        raise ValueError(f"make_agreement_run: n_episodes must be >= 1, got {n_episodes}")
    if not max_steps_scale > 0:
        raise ValueError(f"make_agreement_run: max_steps_scale must be > 0, got {max_steps_scale}")
    env = bundle.make_env(task, max_steps=max(1, round(max_steps_scale * TASKS[task]().default_max_steps)))
    policy, pfn, _ = policy_fns(bundle, MEMORYLESS if tempofit is None else tempofit,
                                num_steps=num_flow_steps, noise_scale=noise_scale)
    efn, ereset = make_expert(env, horizon=1, advance=1, resync=resync, holds=holds)
    run = make_rollout(env, efn, n_episodes, replan_every=1, reset_fn=ereset, privileged=True,
                       record=True,
                       takeover=Takeover(pfn, replan_every=replan_every, max_switch=_NEVER))

    def go(seed: int | None = None, *, reset_keys=None, policy_key=None) -> AgreementRun:
        """``seed``, or the episodes' ``reset_keys`` [B] and the policy's noise key explicitly
        (e.g. an evaluation's, to label exactly its episodes)."""
        given = (reset_keys is not None, policy_key is not None)
        if (seed is None) != any(given):
            raise ValueError("agreement run: give seed, or reset_keys and policy_key")
        if not all(given) and any(given):
            raise ValueError("agreement run: reset_keys and policy_key go together")
        keys, pkey = episode_keys(seed, n_episodes) if seed is not None else (reset_keys, policy_key)
        ds = (bundle.params, policy.init_state(n_episodes, pkey), jnp.zeros((n_episodes,), bool))
        r = jax.device_get(run((expert_state(n_episodes), ds), keys))
        valid = np.asarray(r.driven) & ~np.asarray(r.done)
        return AgreementRun(task, np.asarray(r.actions), np.asarray(r.executed), valid,
                            np.asarray(r.success), np.asarray(r.length),
                            {k: np.asarray(v) for k, v in r.info.items()})

    return go


def markdown(report: dict) -> str:
    """One table per task of :func:`agreement_stats` rows (``report[task] = {"success", "rows"}``)."""
    cols = ("steps", "n", "‖a‖ expert", "‖a‖ policy", "cos (median)", "progress", "policy stops",
            "expert stops", "stall", "gripper agrees")
    lines = []
    for task, r in report.items():
        lines += [f"**{task}**: {r['successes']} / {r['episodes']} episodes solved by the policy", "",
                  "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for row in r["rows"]:
            lo, hi = row["window"]
            vals = [row[k] for k in ("speed_expert", "speed_policy", "cos_median", "progress",
                                     "stop_policy", "stop_expert", "stall", "grip_agree")]
            lines.append(f"| {lo}–{hi} | {row['n']} | " + " | ".join(
                "–" if np.isnan(v) else f"{v:.2f}" for v in vals) + " |")
        lines.append("")
    return "\n".join(lines)
