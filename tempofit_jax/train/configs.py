"""Training configs and the ``pi05_small`` policy config.

``pi05_small`` is the suite's frozen single-frame base policy: a π0.5-style model sized so
that the TempoFit ablations (layer subsets of a deep decoder) mean something and a bfloat16
checkpoint stays under 16 MB.

  * two cameras ("base", "wrist") at 64x64, SigLIP patch 8 -> 64 tokens per camera
  * PaliGemma LM: width 256, depth 12, MLP 384, 4 query heads, 1 KV head (MQA), head dim 32
  * action expert: width 128 (half), MLP 192, same depth / heads / head dim (shared attention)
  * SigLIP: width 128, depth 4, MLP 256, 4 heads
  * action_dim 4 (the suite's (dx, dy, dz, grip)), horizon 10
  * prompt 64 tokens (the longest suite prompt, instruction + 4 state numbers, is 56 with the
    suite tokenizer), vocab 256 (``tempofit_jax/assets/suite_tokenizer.model``)
  * 7.84 M parameters (``tests/test_train_loop.py`` checks <= 8 M); prefix 2 x 64 + 64 = 192

The model registry in ``tempofit_jax/config.py`` is owned by the model engineer; until it
lists ``pi05_small``, :func:`get_config` resolves our names first and then the registry's.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from tempofit_jax.config import GemmaConfig, Pi0Config, SigLIPConfig, get_model_config
from tempofit_jax.envs.config import EVAL_REPLAN_EVERY, TASK_NAMES
from tempofit_jax.train.optim import OptimConfig

SMALL_CAMERAS = ("base", "wrist")

PI05_SMALL = Pi0Config(
    pi05=True,
    paligemma=GemmaConfig(width=256, depth=12, mlp_dim=384, num_heads=4, num_kv_heads=1, head_dim=32),
    action_expert=GemmaConfig(width=128, depth=12, mlp_dim=192, num_heads=4, num_kv_heads=1, head_dim=32),
    siglip=SigLIPConfig(width=128, depth=4, mlp_dim=256, num_heads=4, patch_size=8, image_size=64),
    action_dim=4,
    action_horizon=10,
    max_token_len=64,
    vocab_size=256,
    camera_names=SMALL_CAMERAS,
    discrete_state_input=True,
)

# A few-second stand-in with the same interface (tests, smoke runs).
PI05_SMALL_TEST = Pi0Config(
    pi05=True,
    paligemma=GemmaConfig(width=32, depth=4, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16),
    action_expert=GemmaConfig(width=16, depth=4, mlp_dim=32, num_heads=2, num_kv_heads=1, head_dim=16),
    siglip=SigLIPConfig(width=16, depth=1, mlp_dim=32, num_heads=2, patch_size=8, image_size=32),
    action_dim=4,
    action_horizon=10,
    max_token_len=64,
    vocab_size=256,
    camera_names=SMALL_CAMERAS,
    discrete_state_input=True,
)

TRAIN_MODEL_CONFIGS: dict[str, Pi0Config] = {"pi05_small": PI05_SMALL, "pi05_small_test": PI05_SMALL_TEST}


def get_config(name: str, **overrides) -> Pi0Config:
    """``pi05_small`` / ``pi05_small_test``, else a config of the model registry."""
    if name in TRAIN_MODEL_CONFIGS:
        cfg = TRAIN_MODEL_CONFIGS[name]
        return dataclasses.replace(cfg, **overrides) if overrides else cfg
    return get_model_config(name, **overrides)


def check_whole_batches(n: int, envs_per_batch: int, field: str) -> None:
    """Demos run in batches of one fixed shape, ``min(envs_per_batch, n)`` episodes each (one
    compile per task and kind), so ``n`` episodes must fill whole batches: otherwise the last
    batch would simulate more episodes than were asked for. ``n == 0`` (none) passes."""
    if n <= 0:
        return
    b = min(envs_per_batch, n)
    if n % b:
        lo, hi = n - n % b, n - n % b + b
        raise ValueError(f"{field}={n} is not a whole number of batches of envs_per_batch={envs_per_batch}: "
                         f"the demos run in fixed-shape batches, so {hi} episodes would be simulated; "
                         f"ask for {lo} or {hi}, or set envs_per_batch to a divisor of {n}")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """The expert demos the policy learns from (generated with the suite's MJX envs).

    Attributes:
      tasks: suite tasks (multi-task training, conditioned on the instruction).
      episodes_per_task: expert episodes rolled out per task (failed ones are dropped).
      envs_per_batch: episodes simulated in parallel per rollout call; ``episodes_per_task``
        and ``takeover_episodes_per_task`` must each be a whole number of such batches (a
        count below it is one batch of that size).
      replan_every: expert re-planning period (control steps per expert call).
      seed: base seed of the demo episodes (task i uses ``fold_in(key(seed), i)``); the eval
        seeds are disjoint from it.
      image_size: camera resolution (must equal the model's SigLIP image size).
      norm_mode: action/state normalization ("quantile" as openpi's π0.5).
      only_successful: drop episodes the expert failed (False only for smoke tests with
        truncated episodes).
      perturb_prob / perturb_max_len / perturb_scale: DART-style demos
        (``envs.rollout.ActionPerturbation``): each step starts, with probability
        ``perturb_prob``, a burst of 1 ... ``perturb_max_len`` steps of random translation in
        [-scale, scale]^3 while the recorded labels stay the expert's; 0 = clean demos. Needs
        ``replan_every = 1``.
      perturb_grip_close: probability that a burst also closes an open gripper (a grasp on
        nothing): demos of the expert's answer to an empty closed gripper.
      takeover_episodes_per_task: extra episodes per task that a trained policy (the learner)
        drives first, the expert labelling every step and taking over at a random switch step
        (DAgger-style data, ``train.demos.LearnerTakeover``); kept where the expert then
        succeeds. 0 = none. Needs ``replan_every = 1``.
      takeover_policy: the learner's policy bundle; None = ``TrainConfig.init_from``.
      takeover_max_frac: switch steps are uniform in 0 ... ``takeover_max_frac`` x the task's
        step limit.
      takeover_replan_every: the learner's re-planning period while it drives (the evaluation's).
      takeover_hold_commit: 0, or N: the learner drives under a hold commitment of N steps
        (``envs.rollout.HoldCommit``, as ``scripts/evaluate.py --hold-commit N``), so that its
        episodes reach the states an evaluation with that commitment reaches.
      takeover_hold_tol: that commitment's translation norm below which a chunk starts at rest.
      takeover_resync: the labelling expert continues its plan from the state the learner left
        (``Task.resync``; every task but two_drawers infers it, that one keeps the expert's own
        index). Off, as in stage 5: after a learner skipped a waypoint, the labels keep steering
        back to it.
      expert_holds: how the expert ends its waits at a grasp, release, press or home
        (``envs.expert``): ``"count"`` (stages 1-5) after a fixed number of steps, which no frame
        shows; ``"visible"`` as soon as hand and fingers have come to rest under the waypoint's
        gripper command, a state a single frame shows; ``"visible+m"`` m steps after that (a
        margin, 1 <= m <= 16). Needs ``replan_every = 1``. Measured
        (docs/RESULTS.md, "Holds that a frame can time"): a 300-step fine-tune of stage 5 on
        visible-hold demos of the bin tasks solved 0 of 48 episodes, on counted ones 16;
        with ``visible+2`` also 0 ("A margin after the settle does not help").
      supersample: the envs' anti-aliasing (``EnvConfig.supersample``); recorded in the bundle's
        ``train_config.json``, so the evaluation renders the same way.
    """

    tasks: tuple[str, ...] = TASK_NAMES
    episodes_per_task: int = 48
    envs_per_batch: int = 48
    replan_every: int = 5
    seed: int = 0
    image_size: int = 64
    norm_mode: Literal["quantile", "zscore"] = "quantile"
    only_successful: bool = True
    perturb_prob: float = 0.0
    perturb_max_len: int = 4
    perturb_scale: float = 1.0
    perturb_grip_close: float = 0.0
    takeover_episodes_per_task: int = 0
    takeover_policy: str | None = None
    takeover_max_frac: float = 0.5
    takeover_replan_every: int = EVAL_REPLAN_EVERY
    takeover_hold_commit: int = 0
    takeover_hold_tol: float = 0.15
    takeover_resync: bool = True
    expert_holds: str = "count"
    supersample: int = 1

    def __post_init__(self):
        bad = [t for t in self.tasks if t not in TASK_NAMES]
        if bad or not self.tasks:
            raise ValueError(f"DataConfig.tasks: unknown {bad} (known {TASK_NAMES})")
        if self.episodes_per_task < 1 or self.envs_per_batch < 1:
            raise ValueError(f"DataConfig: episodes_per_task and envs_per_batch must be >= 1, got "
                             f"{self.episodes_per_task}, {self.envs_per_batch}")
        for name in ("episodes_per_task", "takeover_episodes_per_task"):
            check_whole_batches(getattr(self, name), self.envs_per_batch, f"DataConfig.{name}")
        if self.replan_every < 1:
            raise ValueError(f"DataConfig.replan_every must be >= 1, got {self.replan_every}")
        if self.perturb_prob > 0:
            from tempofit_jax.envs.rollout import check_demo_perturbation

            check_demo_perturbation(self.perturbation(), self.replan_every,
                                    f"DataConfig (perturb_prob={self.perturb_prob})")
        elif self.perturb_prob < 0:
            raise ValueError(f"DataConfig.perturb_prob must be >= 0, got {self.perturb_prob}")
        if self.takeover_episodes_per_task < 0:
            raise ValueError(f"DataConfig.takeover_episodes_per_task must be >= 0, got "
                             f"{self.takeover_episodes_per_task}")
        if self.takeover_episodes_per_task > 0 and self.replan_every != 1:
            raise ValueError(f"DataConfig.takeover_episodes_per_task={self.takeover_episodes_per_task} needs "
                             f"replan_every=1 (got {self.replan_every}): the expert must label every state "
                             "the learner reaches")
        if not 0.0 <= self.takeover_max_frac <= 1.0:
            raise ValueError(f"DataConfig.takeover_max_frac must be in [0, 1], got {self.takeover_max_frac}")
        if self.expert_holds != "count":  # (the check imports the envs; the default needs none)
            from tempofit_jax.envs.expert import check_holds

            check_holds(self.expert_holds, self.replan_every, "DataConfig.expert_holds")
        if not 1 <= self.supersample <= 4:
            raise ValueError(f"DataConfig.supersample must be in [1, 4], got {self.supersample}")
        if self.takeover_replan_every < 1:
            raise ValueError(f"DataConfig.takeover_replan_every must be >= 1, got {self.takeover_replan_every}")
        if (isinstance(self.takeover_hold_commit, bool) or not isinstance(self.takeover_hold_commit, int)
                or self.takeover_hold_commit < 0):
            raise ValueError(f"DataConfig.takeover_hold_commit must be an int >= 0 (0 = off), got "
                             f"{self.takeover_hold_commit!r}")
        if self.takeover_hold_commit:
            self.takeover_commit().check(self.takeover_replan_every)

    def takeover_commit(self):
        """The learner's ``HoldCommit`` while it drives (None: no commitment)."""
        if not self.takeover_hold_commit:
            return None
        from tempofit_jax.envs.rollout import HoldCommit

        return HoldCommit(self.takeover_hold_commit, self.takeover_hold_tol)

    def perturbation(self):
        """The demos' ``ActionPerturbation`` (None for clean demos)."""
        if self.perturb_prob <= 0:
            return None
        from tempofit_jax.envs.rollout import ActionPerturbation

        return ActionPerturbation(self.perturb_prob, self.perturb_max_len, self.perturb_scale,
                                  self.perturb_grip_close)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run; ``scripts/train.py`` exposes every field as a flag.

    Attributes:
      model: model config name (:func:`get_config`).
      out_dir: run directory (checkpoints, exported params, configs, curves); resumed if it
        holds checkpoints.
      steps: total optimizer steps (the schedule's length).
      batch_size: frames per step.
      ema_decay: EMA of params; the exported params are the EMA.
      ema_warmup: use ``min(ema_decay, (1 + t) / (10 + t))`` at step t (the usual num-updates
        warm-up), so that the EMA of a short run is not diluted by the initial params (with a
        plain 0.999 a 2.6k-step run keeps 0.999^2600 = 7 % of its random init).
      init_from: start from the params of a policy bundle (or its ``params/`` directory)
        instead of a random init, with a fresh optimizer and the bundle's norm stats: fine-tuning,
        or continuing a run in a later session from its exported bf16 params. Ignored when the
        run directory already holds a checkpoint (that is resumed).
      log_every / save_every: logging and checkpoint periods (steps).
      seed: init and batch-sampling seed.
      param_dtype_export: dtype of the shipped params.
      compute_dtype: the forward/backward pass's activations ("bfloat16": mixed precision,
        with float32 params, optimizer state, norms, RoPE, softmax and loss, as openpi trains);
        the bundle's model config keeps the model's own dtype.
      time_budget_s: wall-clock cap (seconds) on the optimizer loop of this session (compile
        included); when it is reached the run saves a checkpoint and exports the EMA params of
        the step it got to (``run_info.json`` says so), and re-running resumes. None = no cap.
    """

    model: str = "pi05_small"
    out_dir: str = "runs/pi05_small"
    steps: int = 4000
    batch_size: int = 96
    ema_decay: float = 0.999
    ema_warmup: bool = True
    init_from: str | None = None
    log_every: int = 25
    save_every: int = 500
    seed: int = 0
    param_dtype_export: Literal["bfloat16", "float32"] = "bfloat16"
    compute_dtype: Literal["float32", "bfloat16"] = "float32"
    time_budget_s: float | None = None
    optim: OptimConfig = OptimConfig(peak_lr=3e-4, warmup_steps=200, end_lr=3e-5)
    data: DataConfig = DataConfig()

    def __post_init__(self):
        if self.steps < 1 or self.batch_size < 1 or self.log_every < 1 or self.save_every < 1:
            raise ValueError(f"TrainConfig: steps, batch_size, log_every, save_every must be >= 1, got "
                             f"{self.steps}, {self.batch_size}, {self.log_every}, {self.save_every}")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise ValueError(f"TrainConfig.time_budget_s must be > 0 or None, got {self.time_budget_s}")
        self.optim.total(self.steps)  # the schedule must fit the run
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ValueError(f"TrainConfig.compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
