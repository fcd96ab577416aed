#!/usr/bin/env python
"""Mix two policy bundles in weight space (WiSE-FT): ``(1 - alpha) * first + alpha * second``.

    python scripts/interpolate_policies.py tempofit_jax/assets/pi05_small runs/finetune/pi05_small \
        --alpha 0.5 --out runs/mix05/pi05_small

The two must share the model config, the normalisation statistics and the tokenizer (a fine-tune
made with ``--train.init-from`` does). The result is a bundle that ``scripts/evaluate.py
--policy`` reads; ``interpolate_info.json`` in it names the sources and ``alpha``.
"""

import dataclasses
from pathlib import Path
from typing import Literal

import tyro

from tempofit_jax.train.interpolate import interpolate_bundles


@dataclasses.dataclass(frozen=True)
class InterpolateArgs:
    """first / second: bundle directories; alpha: the weight of ``second`` (0 gives ``first``);
    out: the new bundle's directory; dtype: the exported params' dtype; force: replace ``out``."""

    first: tyro.conf.Positional[Path]
    second: tyro.conf.Positional[Path]
    out: Path
    alpha: float = 0.5
    dtype: Literal["bfloat16", "float32"] = "bfloat16"
    force: bool = False


if __name__ == "__main__":
    args = tyro.cli(InterpolateArgs)
    dst = interpolate_bundles(args.first, args.second, args.alpha, args.out, dtype=args.dtype, force=args.force)
    print(f"wrote {dst}: (1 - {args.alpha}) * {args.first} + {args.alpha} * {args.second}")
