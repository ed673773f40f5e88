"""Chi-square quantiles, for the innovation gate and the consistency statistics.

Statistics, no navigation. :func:`chi2_threshold` gives the threshold the
normalised innovation squared must not exceed at the gate of
:meth:`insgps_ros.nav.ekf.ErrorStateEKF.update` (innovation filtering,
Groves ch. 17), and the bound the NEES of :mod:`insgps_ros.report.consistency`
and :mod:`insgps_ros.analysis` is counted against. No scipy.stats (slow to
import): the regularised incomplete gamma function (Numerical Recipes 6.2)
inverted by bisection.
"""

from __future__ import annotations

import math
from functools import lru_cache


@lru_cache(maxsize=16)
def chi2_threshold(probability: float, dof: int) -> float:
    """Chi-square gate threshold for the given acceptance probability and degrees of freedom.

    ``scipy.stats.chi2.ppf(probability, dof)`` to about 1e-13 (tested), without
    scipy.stats (1.6 s to import: the live nodes would pay it at start, or at their
    first fix): the regularised incomplete gamma function inverted by bisection.
    """
    if not 0.0 < probability < 1.0 or dof < 1:
        raise ValueError(f"chi2_threshold needs 0 < probability < 1 and dof >= 1, got {probability}, {dof}")
    a = 0.5 * dof
    upper = probability > 0.5  # bisect on the smaller tail, for its relative precision
    target = 1.0 - probability if upper else probability

    def below_quantile(x: float) -> bool:
        value = _gamma_tail(a, 0.5 * x, upper)
        return value > target if upper else value < target

    lo, hi = 0.0, max(1.0, 2.0 * dof)
    while below_quantile(hi):
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if below_quantile(mid):
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-15 * hi:
            break
    return 0.5 * (lo + hi)


def _gamma_tail(a: float, x: float, upper: bool) -> float:
    """Regularised incomplete gamma: ``Q(a, x)`` (upper) or ``P(a, x)`` (Numerical Recipes 6.2)."""
    if x <= 0.0:
        return 1.0 if upper else 0.0
    log_front = -x + a * math.log(x) - math.lgamma(a)
    if x < a + 1.0:  # series for P
        term = total = 1.0 / a
        n = a
        for _ in range(10_000):
            n += 1.0
            term *= x / n
            total += term
            if abs(term) < abs(total) * 1e-17:
                break
        p = total * math.exp(log_front)
        return 1.0 - p if upper else p
    # continued fraction for Q (modified Lentz)
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 10_000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = d if abs(d) > tiny else tiny
        c = b + an / c
        c = c if abs(c) > tiny else tiny
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-17:
            break
    q = math.exp(log_front) * h
    return q if upper else 1.0 - q
