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
"""

import tyro

from tempofit_jax.eval.cli import EvaluateArgs, run

if __name__ == "__main__":
    run(tyro.cli(EvaluateArgs))
