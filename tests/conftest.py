"""Suite-wide test settings.

XLA compilation dominates this suite's time on a CPU. Many modules compile the same programs
(the same env step, the same tiny policy), so a persistent compilation cache shared by the
test processes of one run (``pytest -n 2`` workers included) saves those repeats. It lives in
the pytest cache directory of the checkout and can be deleted at any time.

The test processes also compile with LLVM optimization level 0
(``--xla_backend_optimization_level``; set ``TEMPOFIT_TEST_XLA_OPT_LEVEL`` to another level, or to
``default`` for XLA's own; an explicit level in ``XLA_FLAGS`` wins). The HLO passes (fusion,
layouts) run as always; only the machine-code optimization is skipped. Measured on this 2-core
CPU, cold cache, ``pytest -n 2``: 654 s at level 0, 823 s at level 1, 968 s at XLA's default
(the simulations run slower at level 0, the compiles are much faster). Clean clones' ``.ci/run``
at level 0: 843 s for 510 tests (session 21), 715 s for 512 (session 22), 899 s for 515
(session 23; 702 s for 512 earlier that session: the spread is the machine's), 945 s for 523
(session 24), 759 s for 524 (session 25, the frame-stacking test moved after the packed ones;
681 s at its end), 1,007 s for 525 (session 26: every slow test ≈ 1.5× session 25's, the
machine's), 930 s for 525 (session 27; 854 s earlier that session), 601 and 534 s for 525 (session 28). Level 0 can hide the
1-ulp rounding differences between two differently fused programs, which the cross-program
invariant "empty memory = the memoryless policy, bit for bit" must see:
``tests/test_policy.py::test_bit_for_bit_at_default_xla_optimization`` re-runs those checks at
XLA's default level in a fresh process.
"""

from __future__ import annotations

import os
from pathlib import Path

_LEVEL = os.environ.get("TEMPOFIT_TEST_XLA_OPT_LEVEL", "0")
if _LEVEL != "default" and "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --xla_backend_optimization_level={int(_LEVEL)}").strip()

import jax  # noqa: E402  (after XLA_FLAGS: the backend reads them when it starts)

_CACHE = Path(os.environ.get("TEMPOFIT_TEST_JAX_CACHE", Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax"))
_CACHE.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(_CACHE))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


# The compile-heavy modules first: pytest-xdist (``--dist loadfile``) hands out whole modules in
# collection order, so a long module collected last would run alone at the end.
_HEAVY_FIRST = ("test_eval_harness.py", "test_eval_packed.py", "test_envs_experts.py",
                "test_sharding_identity.py", "test_train_loop.py", "test_models_inputs.py", "test_rollout.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(_HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(Path(str(item.fspath)).name, len(rank)))  # stable
