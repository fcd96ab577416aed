"""Suite-wide test settings.

XLA compilation dominates this suite's time on a CPU. Many modules compile the same programs
(the same env step, the same tiny policy), so a persistent compilation cache shared by the
test processes of one run (``pytest -n 2`` workers included) saves those repeats. It lives in
the pytest cache directory of the checkout and can be deleted at any time.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

_CACHE = Path(os.environ.get("TEMPOFIT_TEST_JAX_CACHE", Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax"))
_CACHE.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
