"""Convert π0 / π0.5 checkpoints between openpi (orbax, both layouts), big_vision PaliGemma npz,
openpi-PyTorch / LeRobot safetensors and our own format.

    python scripts/convert_checkpoint.py --src ~/.cache/openpi/.../pi05_base/params \
        --dst ckpt/pi05_base --dst-format ours --dtype bfloat16 --config pi05

The destination is written beside itself under a temporary name and renamed when complete;
an existing destination is refused without --force. Peak memory is one copy of the params in
the output dtype (see tempofit_jax/convert/pipeline.py).
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Literal

import tyro

from tempofit_jax.convert.pipeline import convert

Format = Literal["openpi", "openpi-nnx", "bigvision-npz", "safetensors", "ours"]


@dataclasses.dataclass(frozen=True)
class Args:
    src: str
    """Source checkpoint (directory or file)."""
    dst: str
    """Destination path; must not exist unless --force."""
    src_format: Format | None = None
    """Source format; autodetected when omitted."""
    dst_format: Format | None = None
    """Destination format; inferred from a .npz / .safetensors name when omitted."""
    dtype: Literal["float32", "bfloat16"] | None = None
    """Parameter dtype to write; omitted keeps the source dtype."""
    config: str | None = None
    """Registered model config name or a fixture config.json: validate paths and shapes against it."""
    force: bool = False
    """Replace an existing destination (only once the new one is complete)."""
    key_prefix: str = ""
    """safetensors destination: key prefix ('' for openpi, 'model.' for LeRobot)."""
    progress: bool = True
    """Show progress bars."""


def main(args: Args) -> int:
    report = convert(args.src, args.dst, src_format=args.src_format, dst_format=args.dst_format, dtype=args.dtype,
                     config=args.config, force=args.force, key_prefix=args.key_prefix, show_progress=args.progress,
                     log=lambda s: print(s, file=sys.stderr))
    print(f"wrote {report.dst} ({report.dst_format}, {report.dtype}, {report.subset}): "
          f"{report.num_leaves} tensors, {report.num_params:,} parameters")
    if report.left_out:
        print(f"left out {len(report.left_out)} tensors that {report.dst_format} cannot hold "
              f"(action expert / projections), e.g. {list(report.left_out[:3])}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(tyro.cli(Args)))
    except (ValueError, FileNotFoundError, FileExistsError, TypeError) as e:  # ConversionError is a ValueError
        print(f"convert_checkpoint: error: {e}", file=sys.stderr)
        sys.exit(2)
