"""Opt-in persistent XLA compilation cache for the command-line jobs.

The main job, ``scripts/evaluate.py`` and ``scripts/train.py`` spend much of a short run
compiling (the per-task rollouts, the train step). With ``--compile-cache DIR`` they store each
compiled executable under DIR, and a later run of the same programs on the same machine and JAX
version loads it instead of compiling again. JAX reads the same setting from the environment
(``JAX_COMPILATION_CACHE_DIR``); the flag is that setting made explicit per run.

It is process-wide JAX configuration, so only entry points call :func:`enable_compile_cache`,
before they compile anything; library code never does.
"""

from __future__ import annotations

import os
from pathlib import Path


def enable_compile_cache(path, *, field: str = "compile_cache") -> Path | None:
    """Points JAX's persistent compilation cache at ``path`` (created if missing); returns it.
    ``path=None`` (the flag's default: off) changes nothing and returns None.

    Raises ValueError naming ``field`` if ``path`` exists and is not a directory, or cannot be
    written."""
    if path is None:
        return None
    import jax

    p = Path(os.path.expanduser(str(path)))
    if p.exists() and not p.is_dir():
        raise ValueError(f"{field}: expected a directory for the compilation cache, got the file {p}")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"{field}: cannot create the compilation cache directory {p}: {e}") from e
    if not os.access(p, os.W_OK | os.X_OK):
        raise ValueError(f"{field}: the compilation cache directory {p} is not writable")
    jax.config.update("jax_compilation_cache_dir", str(p))
    return p
