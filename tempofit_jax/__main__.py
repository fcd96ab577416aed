"""The main job: ``python -m tempofit_jax [demo|parity] [flags]``.

* ``demo`` (the default when the bundled policy ``tempofit_jax/assets/pi05_small`` exists):
  evaluate the bundled single-frame policy with and without TempoFit on the MJX suite
  (:mod:`tempofit_jax.eval.demo`; ``--help`` for its flags).
* ``parity`` (the default while no bundled policy exists): run the openpi parity check on every
  fixture directory under ``../shared/fixtures/openpi`` (or the directories given), print one
  table per fixture, exit non-zero if any output is out of tolerance.

Both run on the CPU with no downloads.
"""

from __future__ import annotations

import sys
from pathlib import Path


def _parity(argv: list[str]) -> int:
    import argparse

    from tempofit_jax import parity
    from tempofit_jax.convert.paths import shared_dir

    ap = argparse.ArgumentParser(prog="python -m tempofit_jax parity")
    ap.add_argument("fixtures", nargs="*", type=Path,
                    help="fixture directories (default: every one under ../shared/fixtures/openpi)")
    ap.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    args = ap.parse_args(argv)
    dirs = args.fixtures
    if not dirs:
        root = shared_dir() / "fixtures" / "openpi"
        dirs = sorted(p for p in root.iterdir() if (p / "config.json").is_file()) if root.is_dir() else []
        if not dirs:
            print(f"no openpi fixtures found under {root} (set TEMPOFIT_SHARED)", file=sys.stderr)
            return 2
    failed = []
    for d in dirs:
        print(parity.fixture_summary(d), flush=True)
        rows = parity.check_fixture(d, args.dtype)
        print(parity.format_table(rows), flush=True)
        bad = [r.name for r in rows if not r.ok]
        print(flush=True)
        if bad:
            failed.append((d.name, bad))
    if failed:
        print(f"FAILED: {failed}", file=sys.stderr)
        return 1
    print(f"openpi parity: all {len(dirs)} fixtures pass ({args.dtype})")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    from tempofit_jax.eval.demo import BUNDLED_POLICY

    if argv and argv[0] in ("demo", "parity"):
        cmd, argv = argv[0], argv[1:]
    else:
        cmd = "demo" if (BUNDLED_POLICY / "params").exists() else "parity"
        print(f"[tempofit_jax] main job: {cmd}"
              + ("" if cmd == "demo" else " (no bundled policy at tempofit_jax/assets/pi05_small yet)"), flush=True)
    if cmd == "parity":
        return _parity(argv)
    from tempofit_jax.eval import demo

    demo.main(argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
