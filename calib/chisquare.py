"""The chi-square distribution's upper tail and its inverse, on Python floats.

For X ~ chi-square(k), P(X > x) = Q(k/2, x/2), the regularized upper incomplete gamma
function. Q is evaluated as in Numerical Recipes (Press et al., 3rd ed., 6.2): its power
series for x < a + 1 (where Q >= ~0.4, so 1 - P loses nothing) and Lentz's continued
fraction beyond, both with the prefactor exp(-x + a ln x - ln Gamma(a)) in logarithms, so
large k (10^6 degrees of freedom of a big calibration) neither overflows nor underflows
early. Relative accuracy ~1e-14 at small k, ~1e-12 at 10^6 (tests/test_chisquare.py compares with
scipy.special; near the mean of 5e6 dof it is scipy that is off, by 9e-10, against mpmath).

Why not ``scipy.special.chdtrc``: importing scipy.special takes ~0.4 s with scipy 1.17 and
numpy 2.4, a third of a whole ``fkcal calibrate`` on a small set (issue 14), for the
local-minimum test's p-value and the robust loss's threshold.
"""

from __future__ import annotations

import math

_EPS = 1e-16  # relative size of the last term kept
_TINY = 1e-300  # Lentz's guard against a zero denominator
_MAX_TERMS = 1_000_000  # ~sqrt(a) terms are needed: ample for any data set


_STIRLING = (1 / 12, -1 / 360, 1 / 1260, -1 / 1680, 1 / 1188, -691 / 360360)  # ln Gamma's series in 1/a^(2k+1)
_LARGE_A = 10.0  # from here ln Gamma(a) by Stirling's series (error < 1e-16)


def _log1p_minus(t: float) -> float:
    """ln(1 + t) - t without the cancellation of its two terms near t = 0."""
    if abs(t) >= 0.1:
        return math.log1p(t) - t
    total, power = 0.0, t
    for k in range(2, 40):
        power *= -t
        total += power / k  # (-1)^(k+1) t^k / k
        if abs(power) < 1e-17 * abs(total):
            break
    return total


def _log_prefactor(a: float, x: float) -> float:
    """ln(exp(-x) x^a / Gamma(a)).

    For large a the three terms are ~a and cancel to ~ln a; with Stirling's series it is
    a (ln(1 + t) - t) + (ln a - ln 2 pi) / 2 - e(a), t = x / a - 1, e(a) the series'
    remainder, where each piece is accurate.
    """
    t = x / a - 1.0
    if a < _LARGE_A or abs(t) > 0.5:  # no cancellation to fear (and ln(1 + t) would fail at x << a)
        return -x + a * math.log(x) - math.lgamma(a)
    inv, inv2 = 1.0 / a, 1.0 / (a * a)
    remainder, power = 0.0, inv
    for coefficient in _STIRLING:
        remainder += coefficient * power
        power *= inv2
    return a * _log1p_minus(t) + 0.5 * (math.log(a) - math.log(2.0 * math.pi)) - remainder


def _lower_series(a: float, x: float) -> float:
    """P(a, x) by its power series (x < a + 1)."""
    term = total = 1.0 / a
    ap = a
    for _ in range(_MAX_TERMS):
        ap += 1.0
        term *= x / ap
        total += term
        if abs(term) < abs(total) * _EPS:
            break
    return total * math.exp(_log_prefactor(a, x))


def _upper_fraction(a: float, x: float) -> float:
    """Q(a, x) by its continued fraction, modified Lentz (x >= a + 1)."""
    b = x + 1.0 - a
    c = 1.0 / _TINY
    d = 1.0 / b
    h = d
    for i in range(1, _MAX_TERMS):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = _TINY if abs(d) < _TINY else d
        c = b + an / c
        c = _TINY if abs(c) < _TINY else c
        d = 1.0 / d
        step = d * c
        h *= step
        if abs(step - 1.0) < _EPS:
            break
    return math.exp(_log_prefactor(a, x) + math.log(h))


def chi2_sf(x: float, dof: float) -> float:
    """P(X > x) for X ~ chi-square(dof), as ``scipy.special.chdtrc(dof, x)``.

    Args:
        x: The statistic (a whitened sum of squares) [-].
        dof: Degrees of freedom, > 0.

    Raises:
        ValueError: dof <= 0 or a non-finite argument.
    """
    if not (math.isfinite(x) and math.isfinite(dof) and dof > 0):
        raise ValueError(f"chi-square tail: expected finite x and dof > 0, got x = {x}, dof = {dof}")
    if x <= 0:
        return 1.0
    a, z = 0.5 * dof, 0.5 * x
    return 1.0 - _lower_series(a, z) if z < a + 1.0 else _upper_fraction(a, z)


def chi2_isf(p: float, dof: float) -> float:
    """The x with P(X > x) = p for X ~ chi-square(dof), as ``scipy.special.chdtri(dof, p)``.

    Bisection on log P(X > x), which decreases in x, to the resolution of floats.

    Args:
        p: Upper-tail probability in (0, 1).
        dof: Degrees of freedom, > 0.

    Raises:
        ValueError: p outside (0, 1) or dof <= 0.
    """
    if not (0.0 < p < 1.0 and math.isfinite(dof) and dof > 0):
        raise ValueError(f"chi-square quantile: expected 0 < p < 1 and dof > 0, got p = {p}, dof = {dof}")
    lo, hi = 0.0, max(1.0, dof)
    while chi2_sf(hi, dof) > p:
        lo, hi = hi, 2.0 * hi
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if chi2_sf(mid, dof) > p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
