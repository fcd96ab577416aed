"""Wilson score intervals for a binomial success rate; the exact sign test for paired outcomes."""

from __future__ import annotations

import math

Z95 = 1.959963984540054  # the 0.975 quantile of the standard normal


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval (lo, hi) of ``successes`` out of ``n`` trials.

    Unlike the normal approximation it stays inside [0, 1] and is not degenerate at 0 or n.
    """
    if n < 1:
        raise ValueError(f"wilson_interval: n must be >= 1, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: successes must be in [0, n={n}], got {successes}")
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    # The exact bounds at the ends are 0 (no success) and 1 (all successes); in floating point
    # centre - half can land a few ulp beside them, which would put p outside its own interval.
    lo = 0.0 if successes == 0 else max(0.0, min(p, centre - half))
    hi = 1.0 if successes == n else min(1.0, max(p, centre + half))
    return lo, hi


def intervals_overlap(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Whether two closed intervals share a point."""
    return a[0] <= b[1] and b[0] <= a[1]


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact sign test: the probability, with wins and losses equally likely, of a
    split at least as uneven as ``wins`` : ``losses`` (ties are dropped before calling).
    Returns 1.0 when there is nothing to compare."""
    if wins < 0 or losses < 0:
        raise ValueError(f"sign_test: counts must be >= 0, got {wins}, {losses}")
    n = wins + losses
    if n == 0:
        return 1.0
    k = min(wins, losses)
    # integer true division: exact counts, correctly rounded, and no float overflow of 2 ** n
    # (2.0 ** n overflows past n = 1023, which pooled seed sets reach)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / (1 << n)
    return min(1.0, 2.0 * tail)


def format_p(p: float) -> str:
    """A p-value for tables: three decimals down to 0.001, below that two significant digits in
    exponent form, so a pooled run's 6.4e-09 does not read as 0.000."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"format_p: p must lie in [0, 1], got {p!r}")
    return f"{p:.3f}" if p >= 0.001 else f"{p:.1e}"
