#!/usr/bin/env python
"""Turn ``ema_bf16_uint16.npz`` (the fallback of ``train_bundle.sh``: EMA params of the last
checkpoint, bfloat16 bits stored as uint16, flat ``a/b/c`` keys) into a bundle's ``params/``.

    python scripts/device/import_ema_npz.py ema_bf16_uint16.npz RUN_DIR/params
"""

import sys

import ml_dtypes
import numpy as np

from tempofit_jax.convert.tree import unflatten
from tempofit_jax.train.checkpoint import export_params


def main(src: str, dst: str) -> None:
    with np.load(src) as z:
        flat = {k: z[k].view(ml_dtypes.bfloat16) for k in z.files if k != "step"}
        step = int(z["step"]) if "step" in z.files else None
    export_params(unflatten(flat), dst, dtype=ml_dtypes.bfloat16, force=False)
    print(f"{len(flat)} arrays (step {step}) -> {dst}")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    main(sys.argv[1], sys.argv[2])
