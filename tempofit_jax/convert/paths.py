"""Where the shared reference data lives (fixtures, assets) for tests and scripts.

``shared_dir()`` is ``$TEMPOFIT_SHARED`` when set, else ``<repo>/../shared`` (the layout used
both here and in CI: the repository and ``shared/`` are siblings).
"""

from __future__ import annotations

import os
from pathlib import Path

_ENV = "TEMPOFIT_SHARED"


def shared_dir() -> Path:
    """The shared data directory; raises FileNotFoundError naming where it looked."""
    env = os.environ.get(_ENV)
    if env:
        path = Path(env).expanduser().resolve()
        source = f"${_ENV}"
    else:
        # tempofit_jax/convert/paths.py -> parents[2] is the repository root.
        path = Path(__file__).resolve().parents[2].parent / "shared"
        source = "the repository's sibling directory"
    if not path.is_dir():
        raise FileNotFoundError(f"shared data directory not found at {path} (from {source}); "
                                f"set {_ENV} to its location")
    return path


def fixture_dir(name: str) -> Path:
    """``shared/fixtures/openpi/<name>`` (e.g. "pi0", "pi05_asym") or ``shared/fixtures/<name>``.

    Raises FileNotFoundError listing the fixtures that do exist.
    """
    root = shared_dir() / "fixtures"
    for cand in (root / "openpi" / name, root / name):
        if cand.is_dir():
            return cand
    known = sorted(p.name for p in (root / "openpi").glob("*") if p.is_dir()) if (root / "openpi").is_dir() else []
    raise FileNotFoundError(f"fixture {name!r} not found under {root} (openpi fixtures: {known})")
