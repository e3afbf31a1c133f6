"""Small statistics helpers for benchmark reports (no torch, no numpy needed).

Success rates in this benchmark come from 50 episodes per cell, often at or near 0% or 100%.
The normal-approximation ("Wald") interval collapses to zero width there, so every rate we
report carries a Wilson score interval instead, which stays inside [0, 1] and keeps a sensible
width at the extremes.
"""

from __future__ import annotations

import math
import operator

# Two-sided 95% normal quantile, Phi^-1(0.975), written out so that no scipy import is needed.
Z_95 = 1.959963984540054


def _as_int(value: object, name: str) -> int:
    """Accept Python and numpy integers, reject floats and bools (a bool count is a bug upstream)."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be an integer count, got bool {value!r}")
    try:
        return operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(f"{name} must be an integer count, got {type(value).__name__} {value!r}") from None


def wilson_interval(successes: int, n: int, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion ``successes / n``.

    Returns ``(low, high)`` as fractions in [0, 1]. With ``n == 0`` nothing is known, so the
    interval is the whole range ``(0.0, 1.0)``.

    Raises ``ValueError`` for negative counts, ``successes > n``, non-integer counts, or a
    non-positive / non-finite ``z``.
    """
    successes = _as_int(successes, "successes")
    n = _as_int(n, "n")
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if successes < 0:
        raise ValueError(f"successes must be >= 0, got {successes}")
    if successes > n:
        raise ValueError(f"successes ({successes}) cannot exceed n ({n})")
    if isinstance(z, bool) or not isinstance(z, (int, float)) or not math.isfinite(z) or z <= 0:
        raise ValueError(f"z must be a positive finite number, got {z!r}")
    if n == 0:
        return 0.0, 1.0

    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2.0 * n)) / denom
    half_width = z * math.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n)) / denom
    # At p = 0 (or 1) the bound is analytically exactly 0 (or 1); pin it so that rounding does
    # not print "-0.0" or "99.99999".
    low = 0.0 if successes == 0 else max(0.0, centre - half_width)
    high = 1.0 if successes == n else min(1.0, centre + half_width)
    return low, high
