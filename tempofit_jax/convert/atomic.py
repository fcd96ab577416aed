"""Write a file or directory beside its destination and rename it into place at the end.

A failure (exception, Ctrl-C) removes the temporary path, so the destination either holds the
complete result or does not exist. ``force=True`` replaces an existing destination, and only
after the new one is complete.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from collections.abc import Iterator
from pathlib import Path


class DestinationExistsError(FileExistsError):
    """The destination exists and ``force`` was not given."""


def check_destination(dst: Path, force: bool) -> None:
    """Raise DestinationExistsError if ``dst`` exists and ``force`` is False."""
    if dst.exists() and not force:
        raise DestinationExistsError(f"destination {dst} exists; pass force=True (--force) to overwrite it")


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_path(dst: str | os.PathLike, *, force: bool = False) -> Iterator[Path]:
    """Yield a fresh temporary path beside ``dst``; on success rename it to ``dst``.

    The caller creates the file or directory at the yielded path. Raises DestinationExistsError
    up front if ``dst`` exists and ``force`` is False.
    """
    dst = Path(dst).absolute()
    check_destination(dst, force)
    dst.parent.mkdir(parents=True, exist_ok=True)
    # the temp name ends in dst's name, so writers that pick a format by extension still can
    tmp = dst.parent / f".tmp-{uuid.uuid4().hex[:12]}-{dst.name}"
    try:
        yield tmp
        if not tmp.exists():
            raise FileNotFoundError(f"atomic write of {dst}: nothing was written to {tmp}")
        if dst.exists() or dst.is_symlink():
            check_destination(dst, force)  # someone created it meanwhile
            old = dst.parent / f".old-{uuid.uuid4().hex[:12]}-{dst.name}"
            os.replace(dst, old)
            try:
                os.replace(tmp, dst)
            except BaseException:
                os.replace(old, dst)
                raise
            _remove(old)
        else:
            os.replace(tmp, dst)
    finally:
        _remove(tmp)
