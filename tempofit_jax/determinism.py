"""Run-to-run determinism of XLA on a GPU, for the command-line jobs (on by default there).

On one CPU machine with one install our programs repeat bit for bit (another CPU model or another
version of a package may round them otherwise: session 39). On a GPU two more things may change
the rounding between two runs of the same command: XLA autotunes the kernels of a compile (it
times candidates and keeps the fastest, so a compile on another host or under another load may
keep another), and reductions and scatter-adds done with atomics sum in the order the threads
arrive. A closed
loop amplifies a rounding difference into another episode (on the cups, session 38: one policy's
memoryless row changed its class in 36 of 96 episodes between two H100 runs; session 40: the same
36 between two processes of one host, each of the two matching one of those earlier runs episode
for episode: the autotuner keeps one of a few kernel sets per compile).
``--deterministic`` (the default of ``scripts/evaluate.py`` and ``scripts/probe_choice.py``)
turns both off through two XLA flags:

* ``--xla_gpu_deterministic_ops=true``: deterministic implementations of the ops that use
  atomics (scatter, the reductions);
* ``--xla_gpu_autotune_level=0``: no autotuning; each kernel is XLA's heuristic choice for the
  shapes and the card.

XLA reads ``XLA_FLAGS`` once, when the first backend starts (``import jax`` alone does not start
one); set later, a flag is silently ignored. So :func:`enable_deterministic` refuses to run after
a backend has started, and only entry points call it (``scripts/evaluate.py``,
``scripts/probe_choice.py``), before anything computes. The CPU backend parses the flags and
does not use them. JAX's persistent compilation cache (``--compile-cache``) hashes
``XLA_FLAGS`` into its keys (``jax/_src/cache_key.py``), so deterministic and default runs never
load each other's executables. What determinism costs in speed is a benchmark's to say
(``scripts/bench_determinism.py``), not a test's.
"""

from __future__ import annotations

import os

DETERMINISTIC_XLA_FLAGS: tuple[tuple[str, str], ...] = (
    ("--xla_gpu_deterministic_ops", "true"),
    ("--xla_gpu_autotune_level", "0"),
)


def _parse(flags: str) -> list[tuple[str, str | None]]:
    out = []
    for tok in flags.split():
        name, eq, value = tok.partition("=")
        out.append((name, value if eq else None))
    return out


def merge_xla_flags(current: str | None, wanted=DETERMINISTIC_XLA_FLAGS, *, field: str = "XLA_FLAGS") -> str:
    """``current`` (the ``XLA_FLAGS`` string, None = unset) with every ``(name, value)`` of
    ``wanted`` in it: a flag already there with the same value is kept once, a missing one is
    appended, the rest of ``current`` is kept as it was, in its order.

    Raises ValueError naming ``field`` when ``current`` sets a wanted flag to another value (the
    user asked for something else; it is not overwritten)."""
    cur = _parse(current or "")
    have = {}
    for name, value in cur:
        have.setdefault(name, []).append(value)
    extra = []
    for name, value in wanted:
        if name in have:
            bad = [v for v in have[name] if v != value]
            if bad:
                shown = f"{name} (no value)" if bad[0] is None else f"{name}={bad[0]}"
                raise ValueError(f"{field}: determinism needs {name}={value}, but XLA_FLAGS sets "
                                 f"{shown} (unset it, or drop the deterministic switch)")
        else:
            extra.append(f"{name}={value}")
    return " ".join([t for t in (current or "").split()] + extra)


def deterministic_flags_in(flags: str | None) -> bool:
    """Whether ``flags`` (an ``XLA_FLAGS`` string) sets every flag of
    :data:`DETERMINISTIC_XLA_FLAGS` to its value (the last setting of a flag counts, as in XLA)."""
    last = {}
    for name, value in _parse(flags or ""):
        last[name] = value
    return all(last.get(n) == v for n, v in DETERMINISTIC_XLA_FLAGS)


def backends_started() -> bool:
    """Whether a JAX backend has started (after that, ``XLA_FLAGS`` is no longer read)."""
    import jax._src.xla_bridge as xb  # no public spelling of this question in jax 0.4-0.12

    started = getattr(xb, "backends_are_initialized", None)
    if started is not None:
        return bool(started())
    return bool(getattr(xb, "_backends", {}))


def enable_deterministic(on: bool, *, field: str = "deterministic") -> bool:
    """``on``: add :data:`DETERMINISTIC_XLA_FLAGS` to ``os.environ["XLA_FLAGS"]``
    (:func:`merge_xla_flags`); returns ``on``. ``on=False`` changes nothing.

    Raises RuntimeError naming ``field`` when a backend has already started (the flags would be
    ignored without a word), ValueError when ``XLA_FLAGS`` sets one of them otherwise."""
    if not on:
        return False
    current = os.environ.get("XLA_FLAGS")
    merged = merge_xla_flags(current, field=field)  # refuses a conflicting setting
    if deterministic_flags_in(current):
        return True  # already there (exported by the caller), read when the backend started
    if backends_started():
        raise RuntimeError(f"{field}: a JAX backend has already started, so XLA_FLAGS is no longer read; "
                           f"enable determinism before anything computes, export "
                           f"XLA_FLAGS='{merged}' before the process starts, or turn it off "
                           f"({field}=False; --no-deterministic on the command line)")
    os.environ["XLA_FLAGS"] = merged
    return True
