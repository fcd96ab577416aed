"""The one-command training job behind ``scripts/train.py``: tokenizer -> envs -> expert demos
(generated on the device by the same MJX code) -> ``loop.train`` -> policy bundle."""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import numpy as np

from tempofit_jax.convert.atomic import atomic_path
from tempofit_jax.envs import EnvConfig, make_env
from tempofit_jax.eval.adapter import task_tokenizer
from tempofit_jax.train.configs import TrainConfig, get_config
from tempofit_jax.train.data import FrameData, concat_frames, make_frame_data
from tempofit_jax.train.demos import LearnerTakeover, generate_demos
from tempofit_jax.train.loop import FrameSpec, prepare_training, resolve_norm_stats, train
from tempofit_jax.train.text import SUITE_TOKENIZER, SuiteTokenizer, train_suite_tokenizer


@dataclasses.dataclass(frozen=True)
class TrainArgs:
    """Train the single-frame π0.5-style policy on the suite's expert demos.

    Attributes:
      train: the run (model, steps, batch, optimizer, data, out_dir).
      tokenizer: SentencePiece model for the prompts.
      make_tokenizer: (re)train the suite tokenizer into ``tokenizer`` first.
      demo_cache: an ``.npz`` of demo frames: read if it exists, else written after generation
        (lets a resumed run skip the simulation). It holds this run's own demos only.
      extra_demos: further demo caches (``.npz`` files that ``demo_cache`` wrote, e.g. an earlier
        DAgger round's) trained on together with this run's demos: DAgger's dataset aggregation,
        which keeps what earlier rounds' data taught. Each must hold the run's frame layout
        (cameras, image size, state, action and token sizes), and each frame's instruction tokens
        must be ones that the run's env gives that frame's task (so task order and tokenizer match).
      max_steps: cap on each demo episode's control steps (None = the task's default; tests).
      progress: show progress bars.
      job_budget_s: wall-clock cap (seconds) on the whole job: the optimizer loop gets what is
        left after the tokenizer and the demos, less ``export_reserve_s`` (it sets
        ``TrainConfig.time_budget_s``, or lowers it). None = no cap.
      export_reserve_s: seconds kept back for the checkpoint, the export and the plots.
      compile_workers: threads compiling the per-task demo recorders at once (0 = one per
        CPU core, at most one per task).
      precompile_train_step: compile the train step in a background thread while the demos
        are simulated (needs the run's norm stats up front: a resumed run or an ``init_from``
        bundle; otherwise the step compiles at the first step as before).
      compile_cache: a directory for JAX's persistent compilation cache (None: off; enabled by
        ``scripts/train.py``): a rerun or a resumed run loads the demo recorders and the train
        step instead of compiling them again.
    """

    train: TrainConfig = TrainConfig()
    tokenizer: Path = SUITE_TOKENIZER
    make_tokenizer: bool = False
    demo_cache: Path | None = None
    extra_demos: tuple[Path, ...] = ()
    max_steps: int | None = None
    progress: bool = True
    compile_workers: int = 0
    precompile_train_step: bool = True
    job_budget_s: float | None = None
    export_reserve_s: float = 30.0
    compile_cache: Path | None = None


_FIELDS = ("state", "actions", "tokens", "token_mask", "episode_end", "task")


def save_frames(data: FrameData, path: Path, *, supersample: int) -> None:
    """Uncompressed npz of the frames, written atomically, with the rendering setting the images
    were made with (``EnvConfig.supersample``: the image shape cannot tell it)."""
    arrays = {f: np.asarray(getattr(data, f)) for f in _FIELDS}
    arrays.update({f"images/{c}": np.asarray(v) for c, v in data.images.items()})
    arrays["meta/supersample"] = np.asarray(supersample, np.int32)
    with atomic_path(path, force=True) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def _cache_supersample(z, path) -> int:
    """The ``EnvConfig.supersample`` a demo cache's images were rendered with. Caches written
    before it was recorded hold no ``meta/supersample``; every one of them was rendered at 1."""
    if "meta/supersample" not in z.files:
        return 1
    k = z["meta/supersample"]
    if k.shape != () or not np.issubdtype(k.dtype, np.integer):
        raise ValueError(f"demo cache {path}: meta/supersample must be an integer scalar, got {k.dtype}{list(k.shape)}")
    return int(k)


def load_frames(path: Path, *, supersample: int | None = None) -> FrameData:
    """The frames of a ``save_frames`` cache. ``supersample``: the rendering setting the caller's
    envs use; a cache rendered otherwise is refused (None: not checked)."""
    with np.load(path) as z:
        missing = [f for f in _FIELDS if f not in z]
        if missing:
            raise ValueError(f"demo cache {path}: missing arrays {missing}")
        if supersample is not None and (got := _cache_supersample(z, path)) != supersample:
            raise ValueError(f"demo cache {path}: its images were rendered with supersample={got}; this run "
                             f"renders with supersample={supersample} (DataConfig.supersample)")
        # episode ids from the stored episode ends (one id per distinct end)
        _, episode_id = np.unique(z["episode_end"], return_inverse=True)
        return make_frame_data({k.split("/", 1)[1]: z[k] for k in z.files if k.startswith("images/")},
                               state=z["state"], actions=z["actions"], tokens=z["tokens"],
                               token_mask=z["token_mask"], episode_id=episode_id, task=z["task"])


def make_envs(tokenizer: SuiteTokenizer, model_cfg, tasks, max_steps=None, **env_kw) -> dict:
    """task -> Env at the model's image size, instructions tokenized as the policy's task segment;
    ``env_kw``: further ``EnvConfig`` fields (e.g. a bundle's ``env_defaults``)."""
    tok = task_tokenizer(tokenizer.encode, tokenizer.bos_id, model_cfg.max_token_len,
                         discrete_state=model_cfg.discrete_state_input)
    return {t: make_env(EnvConfig(task=t, image_size=model_cfg.siglip.image_size,
                                  token_len=model_cfg.max_token_len, max_steps=max_steps, **env_kw), tokenizer=tok)
            for t in tasks}


def learner_takeover(cfg, envs: dict, echo=print):
    """The ``LearnerTakeover`` of ``cfg.data`` (None without takeover episodes): the memoryless
    policy of ``data.takeover_policy`` (default ``init_from``), checked to read the envs'
    instruction tokens the way it was trained."""
    d = cfg.data
    if d.takeover_episodes_per_task == 0:
        return None
    path = d.takeover_policy or cfg.init_from
    if path is None:
        raise ValueError("DataConfig.takeover_episodes_per_task > 0 needs a learner: set "
                         "DataConfig.takeover_policy or TrainConfig.init_from to a policy bundle")
    import jax.numpy as jnp

    from tempofit_jax.config import MEMORYLESS
    from tempofit_jax.eval.bundle import load_bundle
    from tempofit_jax.eval.harness import policy_fns

    bundle = load_bundle(path)
    tok = task_tokenizer(bundle.tokenizer.encode, bundle.tokenizer.bos_id, bundle.model.max_token_len,
                         discrete_state=bundle.model.discrete_state_input)
    for name, env in envs.items():
        if env.config.image_size != bundle.model.siglip.image_size:
            raise ValueError(f"DataConfig.takeover_policy {path}: takes {bundle.model.siglip.image_size} px "
                             f"images, the {name} env renders {env.config.image_size} px")
        k = bundle.supersample
        if env.config.supersample != k:
            raise ValueError(f"DataConfig.takeover_policy {path}: trained on supersample={k} images, the "
                             f"{name} env renders with supersample={env.config.supersample} (DataConfig.supersample)")
        want = np.stack([np.asarray(tok(text)[0]) for text in env.instructions])
        if not np.array_equal(want, np.asarray(env.token_table)):
            raise ValueError(f"DataConfig.takeover_policy {path}: its tokenizer reads the {name} instructions "
                             "differently from the training tokenizer (TrainArgs.tokenizer)")
        bundle.adapter.check_prompt_fits(env.mask_table)
    # the evaluation's sampler (EvalConfig.num_flow_steps = 10 Euler steps)
    policy, policy_fn, _ = policy_fns(bundle, MEMORYLESS, num_steps=10)
    params = bundle.params

    def init_state(n, key):
        return params, policy.init_state(n, key), jnp.zeros((n,), bool)

    if d.takeover_hold_commit > bundle.model.action_horizon:
        raise ValueError(f"DataConfig.takeover_hold_commit must be at most {bundle.model.action_horizon} (the "
                         f"learner's action horizon: a commitment runs one chunk), got {d.takeover_hold_commit}")
    commit = "" if not d.takeover_hold_commit else f", commits {d.takeover_hold_commit} steps to a hold"
    echo(f"takeover learner: {path} (memoryless, re-plans every {d.takeover_replan_every} steps{commit}, "
         f"switch <= {d.takeover_max_frac:g} of each task's step limit, expert resync "
         f"{'on' if d.takeover_resync else 'off'})")
    return LearnerTakeover(policy_fn, init_state, d.takeover_episodes_per_task, d.takeover_replan_every,
                           d.takeover_max_frac, d.takeover_resync, d.takeover_commit())


def load_extra_demos(paths, envs: dict, spec: "FrameSpec") -> list[FrameData]:
    """The ``TrainArgs.extra_demos`` caches, each checked against the run: the frame layout
    ``spec``, the rendering setting (``EnvConfig.supersample``) of ``envs``, and every frame's
    task index and instruction tokens against ``envs`` (task name -> Env, in ``DataConfig.tasks``
    order)."""
    names = list(envs)
    out = []
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise FileNotFoundError(f"TrainArgs.extra_demos: {p} is not a file (expected a demo cache .npz)")
        try:
            d = load_frames(p, supersample=next(iter(envs.values())).config.supersample)
        except ValueError as e:
            raise ValueError(f"TrainArgs.extra_demos: {e}") from None
        if (got := FrameSpec.of(d)) != spec:
            raise ValueError(f"TrainArgs.extra_demos: {p} holds frames {got}; this run's are {spec}")
        task = np.asarray(d.task)
        if task.min() < 0 or task.max() >= len(names):
            raise ValueError(f"TrainArgs.extra_demos: {p} has task indices {task.min()}..{task.max()}; "
                             f"DataConfig.tasks has {len(names)} tasks {names}")
        tokens = np.asarray(d.tokens)
        for t in np.unique(task):
            table = np.asarray(envs[names[t]].token_table)
            rows = np.unique(tokens[task == t], axis=0)
            known = (rows[:, None, :] == table[None, :, :]).all(-1).any(-1)
            if not known.all():
                raise ValueError(f"TrainArgs.extra_demos: {p}: {int((~known).sum())} of the instruction token rows "
                                 f"of task index {t} are not instructions of {names[t]!r} under this run's "
                                 "tokenizer (another task order, or another tokenizer)")
        out.append(d)
    return out


def run(args: TrainArgs, echo=print) -> Path:
    """The whole job; returns the run directory."""
    from tqdm.auto import tqdm

    t_job = time.time()
    cfg = args.train
    if args.make_tokenizer:
        n = train_suite_tokenizer(args.tokenizer)
        echo(f"trained the suite tokenizer ({n} pieces) -> {args.tokenizer}")
    tokenizer = SuiteTokenizer.load(args.tokenizer)
    model_cfg = get_config(cfg.model)
    if cfg.data.image_size != model_cfg.siglip.image_size:
        raise ValueError(f"TrainConfig.data.image_size={cfg.data.image_size} but model {cfg.model!r} "
                         f"takes {model_cfg.siglip.image_size} px images")
    cached = args.demo_cache is not None and Path(args.demo_cache).exists()
    envs = None
    if args.extra_demos or not cached:
        envs = make_envs(tokenizer, model_cfg, cfg.data.tasks, args.max_steps, supersample=cfg.data.supersample)
    extra, extra_info = [], []
    if args.extra_demos:
        # checked before any simulation, so that a wrong cache costs seconds, not the demos' minutes
        extra = load_extra_demos(args.extra_demos, envs, FrameSpec.of_env(next(iter(envs.values()))))
        extra_info = [{"path": str(p), "frames": d.n_frames, "episodes": d.n_episodes}
                      for p, d in zip(args.extra_demos, extra)]
        for r in extra_info:
            echo(f"extra demos: {r['frames']} frames ({r['episodes']} episodes) from {r['path']}")
    t0 = time.time()
    demo_stats, prep = None, None
    if cached:
        data = load_frames(Path(args.demo_cache), supersample=cfg.data.supersample)
        echo(f"read {data.n_frames} demo frames from {args.demo_cache}")
    else:
        workers = args.compile_workers or min(len(envs), os.cpu_count() or 1)
        norm = resolve_norm_stats(cfg) if args.precompile_train_step else None
        if norm is not None:
            # the train step's shapes are known now: compile it while the demos simulate
            spec = FrameSpec.of_env(next(iter(envs.values())))
            prep = prepare_training(cfg, tokenizer, spec, norm=norm).compile_async()
            echo("train step: compiling in the background while the demos simulate")
        takeover = learner_takeover(cfg, envs, echo)
        n_eps = cfg.data.episodes_per_task + cfg.data.takeover_episodes_per_task
        bar = tqdm(total=len(envs) * n_eps, desc="demos", disable=not args.progress)
        data, demo_stats = generate_demos(envs, cfg.data.episodes_per_task, cfg.data.envs_per_batch,
                                          cfg.data.seed, replan_every=cfg.data.replan_every, progress=bar.update,
                                          only_successful=cfg.data.only_successful, compile_workers=workers,
                                          perturb=cfg.data.perturbation(), takeover=takeover,
                                          holds=cfg.data.expert_holds)
        bar.close()
        for s in demo_stats:
            drove = f" ({s.driven_frames} driven by the learner)" if s.kind == "takeover" else ""
            echo(f"  {s.task} [{s.kind}]: expert solved {s.solved}/{s.simulated}, kept {s.kept} episodes, "
                 f"{s.frames} frames{drove}")
        if args.demo_cache is not None:
            save_frames(data, Path(args.demo_cache), supersample=cfg.data.supersample)
    demo_s = time.time() - t0
    echo(f"demos: {data.n_frames} frames in {demo_s:.1f} s")
    info = {"data_config": dataclasses.asdict(cfg.data), "demo_seconds": demo_s, "demo_max_steps": args.max_steps,
            "demo_stats": [s.to_json() for s in demo_stats] if demo_stats else "from cache"}
    if extra:
        info["own_frames"], info["extra_demos"] = data.n_frames, extra_info
        data = concat_frames([data, *extra])
        echo(f"demos with the extra caches: {data.n_frames} frames")
    if args.job_budget_s is not None:
        left = args.job_budget_s - (time.time() - t_job) - args.export_reserve_s
        if left <= 0:
            raise TimeoutError(f"TrainArgs.job_budget_s={args.job_budget_s}: the demos took {demo_s:.0f} s, "
                               f"nothing is left for training (export reserve {args.export_reserve_s} s)")
        budget = left if cfg.time_budget_s is None else min(left, cfg.time_budget_s)
        cfg = dataclasses.replace(cfg, time_budget_s=budget)
        echo(f"training budget: {budget:.0f} s")
    if prep is not None and (got := FrameSpec.of(data)) != prep.spec:
        echo(f"the demo frames ({got}) are not the ones the train step was compiled for ({prep.spec}): "
             "compiling it again")
        prep = None
    out = train(cfg, data, tokenizer, data_info=info, progress=args.progress, prep=prep)
    echo(f"policy bundle -> {out}")
    return out
