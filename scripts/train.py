#!/usr/bin/env python
"""Train the suite's single-frame π0.5-style policy (``pi05_small``) from the MJX expert demos.

Default run (sized for ~10 minutes on one H100, demo generation included)::

    python scripts/train.py --train.out-dir "$OUT/pi05_small"

Writes the policy bundle (bf16 ``params/``, ``model_config.json``, ``norm_stats.json``,
``tokenizer.model``, ``run_info.json``, ``loss_log.jsonl``, ``loss_curve.png``) and resumable
``checkpoints/``; re-running with the same ``--train.out-dir`` resumes. ``--help`` lists every
flag (steps, batch, learning rate, EMA, episodes per task, ...).
"""

import tyro

from tempofit_jax.compile_cache import enable_compile_cache
from tempofit_jax.train.job import TrainArgs, run

if __name__ == "__main__":
    args = tyro.cli(TrainArgs)
    enable_compile_cache(args.compile_cache, field="TrainArgs.compile_cache")
    run(args)
