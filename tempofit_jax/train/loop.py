"""``train(config)``: demos -> norm stats -> (resumed) training -> exported bf16 policy bundle.

A run directory (``TrainConfig.out_dir``) ends up holding::

    params/              EMA params, bfloat16, openpi layout (the shipped checkpoint)
    model_config.json    the Pi0Config
    train_config.json    the TrainConfig
    norm_stats.json      action / state statistics of the demos (openpi layout)
    tokenizer.model      the SentencePiece model the prompts were built with
    run_info.json        demo statistics, frames, commit, wall times, final loss, param count
    loss_log.jsonl       one row per logged step (step, loss, grad_norm, param_norm, lr)
    loss_curve.png       the training curve
    checkpoints/<step>/  the resumable TrainState (float32, optimizer state; not shipped)

Re-running with the same ``out_dir`` resumes from the newest checkpoint; the demos are
re-generated from the same seeds (deterministic), or read from ``demo_cache`` if given.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tempofit_jax.eval.adapter import Adapter, StatePromptTable
from tempofit_jax.models import pi0
from tempofit_jax.train import checkpoint as ckpt
from tempofit_jax.train.configs import TrainConfig, get_config
from tempofit_jax.train.curves import append_log, plot_curves, read_log, truncate_log
from tempofit_jax.train.data import FrameData, sample_frames
from tempofit_jax.train.normalize import compute_norm_stats, load_norm_stats, save_norm_stats
from tempofit_jax.train.optim import lr_schedule, make_optimizer
from tempofit_jax.train.runinfo import git_commit, model_config_to_json, write_json
from tempofit_jax.train.state import init_train_state
from tempofit_jax.train.step import make_train_step


def make_sampler(batch_size: int, horizon: int):
    """``sample(data, rng, step) -> batch``, jitted: the frames (:func:`sample_frames`) of train
    step ``step``, drawn with the first half of ``split(fold_in(rng, step))``; the step's loss
    noise is the second half (:func:`make_loss_fn`). The batch's shapes do not depend on how
    many frames ``data`` holds, so the train step can compile before the demos exist."""

    @jax.jit
    def sample(data: FrameData, rng, step):
        k_batch, _ = jax.random.split(jax.random.fold_in(rng, step))
        return sample_frames(data, k_batch, batch_size, horizon)

    return sample


def make_loss_fn(model_config, adapter: Adapter):
    """``loss(params, key, batch)``: ``key`` = ``fold_in(rng, step)`` (what
    :func:`~tempofit_jax.train.step.make_train_step` passes), ``batch`` the raw frames of
    :func:`make_sampler`. Builds the observations and normalized chunks on device and returns
    the mean flow-matching loss (float32 whatever the compute dtype)."""

    def loss_fn(params, key, batch):
        _, k_loss = jax.random.split(key)
        b = adapter.train_batch(batch)
        loss = pi0.compute_loss(params, model_config, k_loss, b["obs"], b["actions"])
        return jnp.mean(loss.astype(jnp.float32))

    return loss_fn


@dataclasses.dataclass(frozen=True)
class FrameSpec:
    """What the train step's shapes depend on: the demo frames' cameras and per-frame sizes."""

    cameras: tuple[str, ...]
    image_size: int
    state_dim: int
    action_dim: int
    token_len: int

    @classmethod
    def of(cls, data: FrameData) -> "FrameSpec":
        sizes = sorted({tuple(im.shape[1:3]) for im in data.images.values()})
        if len(sizes) != 1 or sizes[0][0] != sizes[0][1]:
            raise ValueError(f"FrameSpec: the cameras' images must share one square size, got {sizes}")
        return cls(tuple(data.images), int(sizes[0][0]), int(data.state.shape[1]), int(data.actions.shape[1]),
                   int(data.tokens.shape[1]))

    @classmethod
    def of_env(cls, env) -> "FrameSpec":
        """The frames that the demos of ``env`` (an ``envs.Env`` with a tokenizer) hold."""
        from tempofit_jax.envs import CAMERAS

        if env.token_table is None:
            raise ValueError("FrameSpec.of_env: the env has no tokenizer (its demos would hold no tokens)")
        return cls(tuple(CAMERAS), int(env.config.image_size), int(env.proprio_dim), int(env.action_dim),
                   int(env.token_table.shape[1]))

    def like(self, n: int = 1) -> FrameData:
        """A ``FrameData`` of ``jax.ShapeDtypeStruct`` leaves with ``n`` frames (the dtypes of
        :func:`~tempofit_jax.train.data.make_frame_data`)."""
        sd = jax.ShapeDtypeStruct
        return FrameData(
            images={c: sd((n, self.image_size, self.image_size, 3), jnp.uint8) for c in self.cameras},
            state=sd((n, self.state_dim), jnp.float32), actions=sd((n, self.action_dim), jnp.float32),
            tokens=sd((n, self.token_len), jnp.int32), token_mask=sd((n, self.token_len), jnp.bool_),
            episode_end=sd((n,), jnp.int32), task=sd((n,), jnp.int32))


def resolve_norm_stats(cfg: TrainConfig, data: FrameData | None = None):
    """The run's norm stats: re-read from ``out_dir`` (a resumed run), else the ones the
    ``init_from`` params were trained with (fine-tuning keeps them), else computed from
    ``data``; written to ``out_dir/norm_stats.json``. None when only ``data`` could give them
    and it is None."""
    out = Path(cfg.out_dir)
    stats_path = out / "norm_stats.json"
    init_dir = resolve_init_from(cfg.init_from) if cfg.init_from is not None else None
    if stats_path.exists():
        return load_norm_stats(stats_path)
    if init_dir is not None and (init_dir.parent / "norm_stats.json").exists():
        norm = load_norm_stats(init_dir.parent / "norm_stats.json")
    elif data is None:
        return None
    else:
        norm = compute_norm_stats(np.asarray(data.state), np.asarray(data.actions), cfg.data.norm_mode)
    out.mkdir(parents=True, exist_ok=True)
    save_norm_stats(norm, stats_path)
    return norm


@dataclasses.dataclass
class TrainPrep:
    """What the train step is built from, before any demo frame exists: the model, the adapter
    (with the run's norm stats), optimizer and the jitted step, for frames of ``spec``. :meth:`compile_async`
    compiles the step in a background thread (XLA compiles outside the GIL), so that on a GPU
    the compile overlaps the demo simulation instead of delaying the first step."""

    cfg: TrainConfig
    spec: FrameSpec
    model_config: object
    adapter: Adapter
    tx: object
    step_fn: object
    future: object = None

    def state_like(self):
        params = jax.eval_shape(lambda: pi0.init_params(self.model_config, jax.random.key(0)))
        return jax.eval_shape(lambda p: init_train_state(p, self.tx), params)

    def batch_like(self):
        h = self.model_config.action_horizon
        return jax.eval_shape(lambda d, k: sample_frames(d, k, self.cfg.batch_size, h), self.spec.like(),
                              jax.random.key(0))

    def compile(self):
        """The step compiled ahead of time for (``state_like``, ``batch_like``, a key)."""
        return self.step_fn.lower(self.state_like(), self.batch_like(), jax.random.key(0)).compile()

    def compile_async(self) -> "TrainPrep":
        """Start :meth:`compile` in a background thread; returns self. :func:`train` waits for
        it, and falls back to the jitted step if it failed."""
        from concurrent.futures import ThreadPoolExecutor

        if self.future is None:
            pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="train-step-compile")
            self.future = pool.submit(self.compile)
            pool.shutdown(wait=False)
        return self


def prepare_training(cfg: TrainConfig, tokenizer, spec: FrameSpec, norm=None) -> TrainPrep:
    """The :class:`TrainPrep` of ``cfg`` for frames of ``spec``. ``norm``: the run's norm stats
    (default :func:`resolve_norm_stats` without data: a resumed run's or the ``init_from``
    bundle's; a ValueError if neither exists)."""
    model_cfg = get_config(cfg.model)
    size = model_cfg.siglip.image_size
    if spec.image_size != size:
        raise ValueError(f"train: demo images are {spec.image_size} px, the model {cfg.model!r} takes {size} px")
    if norm is None:
        norm = resolve_norm_stats(cfg)
        if norm is None:
            raise ValueError("prepare_training: no norm stats before the demos (no resumed run in "
                             "TrainConfig.out_dir, no TrainConfig.init_from bundle with norm_stats.json); pass norm=")
    prompt = StatePromptTable.from_encoder(tokenizer.encode) if model_cfg.discrete_state_input else None
    adapter = Adapter(model_cfg, norm, env_cameras=spec.cameras, prompt=prompt)
    tx = make_optimizer(cfg.optim, cfg.steps)
    loss_cfg = dataclasses.replace(model_cfg, dtype=cfg.compute_dtype)
    step_fn = make_train_step(make_loss_fn(loss_cfg, adapter), tx, cfg.ema_decay, lr_schedule(cfg.optim, cfg.steps),
                              ema_warmup=cfg.ema_warmup)
    return TrainPrep(cfg, spec, model_cfg, adapter, tx, step_fn)


def param_count(params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))


def resolve_init_from(path) -> Path:
    """``TrainConfig.init_from`` -> the ``params/`` directory (a bundle or its params dir)."""
    p = Path(path)
    d = p / "params" if (p / "params").is_dir() else p
    if not d.is_dir():
        raise FileNotFoundError(f"TrainConfig.init_from={str(path)!r}: no params directory at {p} or {p / 'params'}")
    return d


def load_init_params(params_dir: Path, like: dict) -> dict:
    """Params read from ``params_dir`` (float32), checked leaf by leaf against ``like`` (the
    model's init): every path present, none extra, same shapes."""
    from tempofit_jax.convert.tree import as_flat, unflatten

    got = as_flat(ckpt.load_params(params_dir, dtype="float32"))
    want = as_flat(like)
    missing, extra = sorted(set(want) - set(got)), sorted(set(got) - set(want))
    bad = [(k, tuple(got[k].shape), tuple(want[k].shape)) for k in sorted(set(want) & set(got))
           if tuple(got[k].shape) != tuple(want[k].shape)]
    if missing or extra or bad:
        raise ValueError(f"TrainConfig.init_from={str(params_dir)!r} does not fit the model: missing "
                         f"{missing[:5]}, unexpected {extra[:5]}, (path, shape, expected) {bad[:5]}")
    return unflatten({k: jnp.asarray(v, jnp.float32) for k, v in got.items()})


def train(cfg: TrainConfig, data: FrameData, tokenizer, *, data_info: dict | None = None,
          progress: bool = True, prep: TrainPrep | None = None) -> Path:
    """Train on ``data`` (demo frames) and write the run directory; returns its path.

    ``tokenizer``: object with ``encode(text) -> list[int]``, ``bos_id`` and ``model_path``
    (the SentencePiece file copied into the bundle); it must be the one the data's task
    tokens were made with.
    """
    from tqdm.auto import tqdm

    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    size = (prep.model_config if prep is not None else get_config(cfg.model)).siglip.image_size
    for cam, im in data.images.items():
        if tuple(im.shape[1:]) != (size, size, 3):
            raise ValueError(f"train: demo images[{cam!r}] are {tuple(im.shape[1:])}, the model "
                             f"{cfg.model!r} takes ({size}, {size}, 3)")
    spec = FrameSpec.of(data)
    if prep is None:
        prep = prepare_training(cfg, tokenizer, spec, norm=resolve_norm_stats(cfg, data))
    elif prep.spec != spec:
        raise ValueError(f"train: prep= was prepared for other frames ({prep.spec} vs the data's {spec})")
    elif dataclasses.replace(prep.cfg, time_budget_s=cfg.time_budget_s) != cfg:  # the budget is not in the step
        raise ValueError("train: prep= was prepared for another TrainConfig")
    model_cfg, adapter = prep.model_config, prep.adapter
    adapter.check_prompt_fits(np.asarray(data.token_mask))
    write_json(model_config_to_json(model_cfg), out / "model_config.json")
    write_json(cfg, out / "train_config.json")
    if Path(tokenizer.model_path).resolve() != (out / "tokenizer.model").resolve():
        shutil.copyfile(tokenizer.model_path, out / "tokenizer.model")

    tx = prep.tx
    rng = jax.random.key(cfg.seed)
    k_init, k_train = jax.random.split(rng)
    params0 = pi0.init_params(model_cfg, k_init)
    init_dir = resolve_init_from(cfg.init_from) if cfg.init_from is not None else None
    mngr = ckpt.checkpoint_manager(out)
    if init_dir is not None and mngr.latest_step() is None:
        params0 = load_init_params(init_dir, params0)
    state = init_train_state(params0, tx)
    restored = ckpt.restore_latest(mngr, state)
    if restored is not None:
        state = restored
    start = int(state.step)
    log_path = out / "loss_log.jsonl"
    if log_path.exists():
        truncate_log(log_path, start)

    t0 = time.time()  # the time budget counts a wait for the background compile, as it would the compile
    step_fn, precompiled, precompile_error = prep.step_fn, False, None
    if prep.future is not None:
        try:
            step_fn, precompiled = prep.future.result(), True
        except Exception as e:  # noqa: BLE001  (the jitted step compiles at the first call instead)
            precompile_error = f"{type(e).__name__}: {e}"
    sample = make_sampler(cfg.batch_size, model_cfg.action_horizon)
    dev_data = jax.device_put(data)
    bar = tqdm(total=cfg.steps, initial=start, desc="train", disable=not progress, smoothing=0.1)
    acc, last, stopped_at_budget, first_step_s = [], None, False, None
    for step in range(start, cfg.steps):
        if cfg.time_budget_s is not None and step > start and time.time() - t0 >= cfg.time_budget_s:
            stopped_at_budget = True
            break
        batch = sample(dev_data, k_train, np.int32(step))
        state, met = step_fn(state, batch, k_train)
        if step == start:
            jax.block_until_ready(met)
            first_step_s = time.time() - t0  # compile + one step
        acc.append(met)
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            mean = {k: float(np.mean([float(m[k]) for m in acc])) for k in acc[0]}
            if not np.isfinite(mean["loss"]):
                raise FloatingPointError(f"train: loss became {mean['loss']} at step {step + 1}")
            append_log(log_path, step + 1, mean)
            bar.set_postfix(loss=f"{mean['loss']:.4f}", lr=f"{mean.get('lr', 0):.2e}")
            acc, last = [], mean
        if (step + 1) % cfg.save_every == 0 and step + 1 < cfg.steps:
            ckpt.save_state(mngr, state)
        bar.update(1)
    bar.close()
    if acc:  # steps since the last logged one (a run stopped at its time budget)
        mean = {k: float(np.mean([float(m[k]) for m in acc])) for k in acc[0]}
        append_log(log_path, int(state.step), mean)
        last = mean
    if int(state.step) > start or mngr.latest_step() != int(state.step):
        ckpt.save_state(mngr, state)
    mngr.close()
    train_s = time.time() - t0

    dtype = jnp.bfloat16 if cfg.param_dtype_export == "bfloat16" else jnp.float32
    ckpt.export_params(state.ema_params, out / "params", dtype=dtype)
    rows = read_log(log_path)
    if rows:
        plot_curves(rows, out / "loss_curve.png", title=f"{cfg.model}: flow-matching loss")
    info = {
        "model": cfg.model, "param_count": param_count(state.params),
        "params_bytes": ckpt.dir_size_bytes(out / "params"), "export_dtype": cfg.param_dtype_export,
        "frames": data.n_frames, "episodes": data.n_episodes,
        "steps": int(state.step), "steps_planned": cfg.steps, "stopped_at_time_budget": stopped_at_budget,
        "resumed_from": start, "train_seconds_this_session": train_s,
        "first_step_seconds": first_step_s, "train_step_precompiled": precompiled,
        **({"precompile_error": precompile_error} if precompile_error else {}),
        "steps_per_second": ((int(state.step) - start - 1) / (train_s - first_step_s)
                             if first_step_s is not None and int(state.step) - start > 1 else None),
        "final_logged": last or (rows[-1] if rows else None),
        "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
        **git_commit(), **(data_info or {}),
    }
    write_json(info, out / "run_info.json")
    return out
