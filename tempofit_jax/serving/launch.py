"""Turn the serve CLI's choices into a ready :class:`PolicyServer` (what ``scripts/serve_policy.py`` runs).

Policy sources (exactly one):
  * ``bundle``: a trained policy directory (``params/``, ``model_config.json``, ``norm_stats.json``,
    ``tokenizer.model``; the default is the bundled small policy ``tempofit_jax/assets/pi05_small``).
    Robot keys are LIBERO's flat keys with the bundle's state/action dims (``spec.libero_like``).
  * ``checkpoint`` + ``config``: any checkpoint the converters read (ours, openpi orbax in either
    layout, openpi-PyTorch safetensors), validated against a registered model config or a
    fixture ``config.json``; needs ``tokenizer`` (a SentencePiece model, e.g. PaliGemma's) and
    optionally openpi ``norm_stats``.
  * ``random_init`` + ``config``: random weights (smoke tests, benchmarks); needs ``tokenizer``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

from tempofit_jax.config import TempoFitConfig
from tempofit_jax.serving.loading import build_server, init_random_params, load_params, skip_absent_cameras
from tempofit_jax.serving.normalize import load_norm_stats
from tempofit_jax.serving.prompts import load_encoder
from tempofit_jax.serving.server import PolicyServer, ServerConfig
from tempofit_jax.serving.spec import ROBOTS, libero_like

DEFAULT_BUNDLE = Path(__file__).resolve().parents[1] / "assets" / "pi05_small"


@dataclasses.dataclass(frozen=True)
class ServeArgs:
    bundle: str | None = str(DEFAULT_BUNDLE)
    """Policy bundle directory (default: the bundled small policy). Ignored with --checkpoint / --random-init."""
    checkpoint: str | None = None
    """Checkpoint directory/file in any format the converters read (ours, openpi, safetensors)."""
    random_init: bool = False
    """Serve random weights of --config (smoke tests and benchmarks)."""
    config: str | None = None
    """Model config: a registered name (pi0, pi05, pi05_libero, pi0_tiny, ...) or a fixture config.json."""
    tokenizer: str | None = None
    """SentencePiece model for --checkpoint / --random-init (e.g. paligemma_tokenizer.model)."""
    norm_stats: str | None = None
    """openpi norm_stats.json for --checkpoint (state in, actions out)."""
    norm_mode: Literal["zscore", "quantile"] | None = None
    """Normalization of --norm-stats; default: the file's 'mode', else quantile for π0.5, zscore for π0."""
    robot: Literal["libero", "aloha"] = "libero"
    """Observation/action key layout for --checkpoint / --random-init."""
    dtype: Literal["float32", "bfloat16"] | None = None
    """Cast params while loading."""
    tempofit: TempoFitConfig = TempoFitConfig()
    """TempoFit memory (--tempofit.no-enabled for the memoryless policy)."""
    bundle_memory: bool = False
    """Serve the TempoFit setting measured for the bundle (its memory.json, tempofit_jax.eval.bundle_memory)
    instead of --tempofit.*; an error with --checkpoint / --random-init or where the bundle has none."""
    memory_task: str | None = None
    """With --bundle-memory: serve the setting the bundle's memory.json records for this suite task
    (its tasks entry, memoryless where that is null; the bundle's setting where it has none). Without
    it a bundle with task entries serves its own setting and names the entries in the metadata."""
    skip_absent_cameras: bool = True
    """Leave the cameras the robot does not have (LIBERO's right wrist) out of the prefix: the same
    actions, one SigLIP pass and its tokens less per step (serving.loading.skip_absent_cameras)."""
    num_steps: int = 10
    """Flow-matching Euler steps."""
    noise_scale: float = 1.0
    """Scale of the sampler's initial noise (1: openpi's sampler; 0: deterministic actions)."""
    max_sessions: int = 4
    """Batch rows = most concurrent clients; each holds one memory row."""
    window_ms: float = 5.0
    """Batching window."""
    idle_timeout_s: float = 300.0
    """Close a connection after this long without a message."""
    host: str = "0.0.0.0"
    port: int = 8000
    seed: int = 0
    deterministic: bool = False
    """XLA's deterministic GPU kernels without autotuning (tempofit_jax.determinism), for
    replaying a robot's episode: one compiled program then repeats its outcomes across runs and
    cards (the closed-loop evaluations of sessions 40 and 41). Off by default: it costs the
    full-size π0.5 step 1.16x at batch 1 on an H200 (docs/benchmarks.md). It must be set before
    anything computes, which the CLI does."""


def make_server(args: ServeArgs) -> PolicyServer:
    from tempofit_jax.determinism import enable_deterministic

    enable_deterministic(args.deterministic, field="ServeArgs.deterministic")  # before anything computes
    explicit = args.checkpoint is not None or args.random_init
    if explicit and (args.config is None or args.tokenizer is None):
        raise ValueError("--checkpoint / --random-init need --config and --tokenizer")
    if not explicit and args.bundle is None:
        raise ValueError("pass --bundle, --checkpoint or --random-init")
    if args.memory_task is not None and not args.bundle_memory:
        raise ValueError(f"ServeArgs.memory_task={args.memory_task!r} picks a task's entry of the bundle's "
                         f"memory.json; it needs --bundle-memory")
    if explicit and args.bundle_memory:
        raise ValueError("ServeArgs.bundle_memory reads a bundle's memory.json; it cannot go with "
                         "--checkpoint / --random-init (give the setting as --tempofit.* there)")
    from tempofit_jax.convert.pipeline import model_config as resolve_config
    from tempofit_jax.policy import make_policy

    norm = None
    tempofit = args.tempofit
    meta: dict = {"num_steps": args.num_steps,
                  "noise_scale": args.noise_scale, "deterministic": args.deterministic}
    if explicit:
        cfg = resolve_config(args.config)
        if args.dtype == "bfloat16":
            cfg = cfg.replace(dtype="bfloat16")
        params = (init_random_params(cfg, args.seed) if args.random_init
                  else load_params(args.checkpoint, cfg, dtype=args.dtype))
        encode = load_encoder(args.tokenizer, cfg)
        robot = ROBOTS[args.robot]
        if args.norm_stats is not None:
            mode = args.norm_mode
            if mode is None:
                import json

                mode = json.loads(Path(args.norm_stats).read_text()).get("mode") or (
                    "quantile" if cfg.pi05 else "zscore")
            norm = load_norm_stats(args.norm_stats, mode)
        meta.update(model=args.config, source=args.checkpoint or "random-init")
    else:
        from tempofit_jax.eval.bundle import load_bundle

        b = load_bundle(args.bundle, dtype=args.dtype or "float32")
        cfg, params, norm = b.model, b.params, b.norm
        encode = load_encoder(Path(args.bundle) / "tokenizer.model", cfg)
        robot = libero_like("bundle", cfg.camera_names, norm.state.dim, norm.actions.dim)
        meta.update(model="bundle", source=str(args.bundle))
        if args.bundle_memory:
            tempofit = (b.require_memory("ServeArgs.bundle_memory") if args.memory_task is None
                        else b.memory_for(args.memory_task, "ServeArgs.memory_task"))
    meta.update(tempofit=dataclasses.asdict(tempofit), tempofit_source="bundle" if args.bundle_memory else "args")
    if args.bundle_memory:
        entry = b.memory_tasks.get(args.memory_task)
        meta.update(tempofit_evidence=b.memory_evidence if entry is None else entry.evidence,
                    tempofit_task=args.memory_task,
                    tempofit_tasks={t: None if e.config is None else dataclasses.asdict(e.config)
                                    for t, e in b.memory_tasks.items()})
    if args.skip_absent_cameras:
        full = cfg.camera_names
        cfg, robot, tempofit = skip_absent_cameras(cfg, robot, tempofit)
        meta.update(skipped_cameras=[c for c in full if c not in cfg.camera_names],
                    tempofit=dataclasses.asdict(tempofit))
    policy = make_policy(cfg, tempofit, num_steps=args.num_steps, noise_scale=args.noise_scale)
    return build_server(
        policy, params, cfg, robot, encode, max_sessions=args.max_sessions, seed=args.seed, norm=norm,
        metadata=meta,
        config=ServerConfig(window_ms=args.window_ms, idle_timeout_s=args.idle_timeout_s),
    )
