#!/usr/bin/env python
"""Evaluate policy variants (the paper's Table IV rows) on the suite, and the layer/β/C search.

    # memoryless vs TempoFit, 50 seeded episodes per task (GPU)
    python scripts/evaluate.py --variants memoryless tempofit --episodes 50 --batch 50
    # the full ablation table
    python scripts/evaluate.py --variants all --episodes 50 --batch 50 --out-dir "$OUT/table4"
    # training-free search on validation seeds, reported on the (disjoint) test seeds
    python scripts/evaluate.py --search --variants memoryless tempofit --episodes 50 --batch 50

Writes ``table.md`` (printed too), ``results.json`` and ``success.png`` to ``--out-dir``
(``search.json`` with ``--search``; ``episode.gif`` with ``--gif``).

    # the same, episodes split over 8 GPUs (multi-host: the JAX_COORDINATOR_ADDRESS /
    # JAX_NUM_PROCESSES / JAX_PROCESS_ID env vars, or SLURM / Open MPI, start jax.distributed)
    python scripts/evaluate.py --variants memoryless tempofit --episodes 400 --batch 400 --devices 8
    # GPU runs are deterministic by default (tempofit_jax/determinism.py: they repeat bit for bit
    # on the same card, software and batch size, for ~1.05x the time); autotuned instead:
    python scripts/evaluate.py --variants memoryless tempofit --episodes 96 --batch 96 --no-deterministic
"""

import tyro

from tempofit_jax.compile_cache import enable_compile_cache
from tempofit_jax.determinism import enable_deterministic
from tempofit_jax.eval.cli import EvaluateArgs, run
from tempofit_jax.sharding import initialize_distributed

if __name__ == "__main__":
    args = tyro.cli(EvaluateArgs)
    enable_deterministic(args.deterministic, field="EvaluateArgs.deterministic")  # before anything computes
    enable_compile_cache(args.compile_cache, field="EvaluateArgs.compile_cache")
    initialize_distributed()  # before any JAX computation; a no-op on one host
    run(args)
