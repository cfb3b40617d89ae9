"""Small statistics for reporting rates measured over episodes."""

from __future__ import annotations

import math

from latentshield.config import integer

__all__ = ["wilson_interval"]


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054
                    ) -> tuple[float, float]:
    """The Wilson score interval of a binomial rate (95 % by default).

    For p̂ = k/n::

        centre = (p̂ + z²/2n) / (1 + z²/n),
        half   = z·sqrt(p̂(1 − p̂)/n + z²/4n²) / (1 + z²/n),

    clipped to [0, 1]. Unlike the normal approximation it stays inside [0, 1] and is not
    degenerate at k = 0 or k = n (e.g. 100 / 100 gives [0.963, 1]).
    """
    successes, n = integer()("successes", successes), integer()("n", n)
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"need 0 ≤ successes ≤ n and n ≥ 1, got {successes} / {n}")
    if not math.isfinite(z) or z <= 0:
        raise ValueError(f"z must be a positive number, got {z!r}")
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)
