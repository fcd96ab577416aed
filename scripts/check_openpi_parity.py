#!/usr/bin/env python
"""Check our π0 / π0.5 against an openpi reference fixture.

    check_openpi_parity.py FIXTURE_DIR [--dtype float32|bfloat16] [--rtol R]

FIXTURE_DIR holds config.json, params/ (openpi orbax) and reference.npz (reference_bf16.npz for
--dtype bfloat16); see shared/fixtures/openpi/README.md. Prints one row per output (max abs diff,
relative error ||ours-ref||/||ref||, tolerance, ok) and exits 1 if any row fails.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from tempofit_jax import parity


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("fixture_dir", type=Path, help="fixture directory (config.json, params/, reference*.npz)")
    ap.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32",
                    help="compute dtype; bfloat16 compares against reference_bf16.npz")
    ap.add_argument("--rtol", type=float, default=None,
                    help=f"relative-error tolerance (default {parity.F32_RTOL} float32, {parity.BF16_RTOL} bfloat16)")
    args = ap.parse_args(argv)
    if not (args.fixture_dir / "config.json").is_file():
        ap.error(f"{args.fixture_dir} has no config.json (not a fixture directory)")
    t0 = time.perf_counter()
    rows = parity.check_fixture(args.fixture_dir, args.dtype, rtol=args.rtol)
    print(f"{parity.fixture_summary(args.fixture_dir)}, dtype {args.dtype}, {time.perf_counter() - t0:.1f} s")
    print(parity.format_table(rows))
    return 0 if all(r.ok for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
