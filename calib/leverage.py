"""The CR2 leverage correction ``(I - H)^(-1/2) r`` for batches of clusters (docs/cr2-chebyshev.md).

H is a cluster's block of the hat matrix, symmetric with its spectrum in [0, 1]. An
eigendecomposition per cluster is exact but costs ~40 us for a 27 x 27 block (LAPACK
syevd, one call per matrix): 1.1 of the AR-607 bench calibration's 6.6 ms. Where a bound
h on every cluster's largest eigenvalue is below :data:`H_MAX`, a Chebyshev interpolant p
of f(x) = (1 - x)^(-1/2) on [0, h] gives p(H) r with matrix-vector products alone; since
H is symmetric, ``||p(H) r - f(H) r|| <= max_[0, h] |p - f| ||r||``, and p is built until
that maximum, checked on a fine grid, is below :data:`RELATIVE_ERROR` of f.

The bound is ``(tr H^4)^(1/4) = ||H^2||_F^(1/2) >= lambda_max``, tighter than ``||H||_F``
(the bench: 0.73 and 0.94 for lambda_max 0.70), or ``(tr H^8)^(1/8)`` when that is above
:data:`H_MAX` (a block of many similar eigenvalues).
"""

from __future__ import annotations

import functools

import numpy as np

H_GRID = (0.25, 0.5, 0.7, 0.8, 0.9, 0.95, 0.97)
"""Interpolation intervals [0, h]: the smallest above a batch's bound is used (terms: 11 ... 83)."""
H_MAX = H_GRID[-1]
RELATIVE_ERROR = 1e-13
_CHECK_POINTS = 4001


@functools.cache
def chebyshev_coefficients(h: float) -> np.ndarray:
    """Chebyshev coefficients in t = 2 x / h - 1 of an interpolant of (1 - x)^(-1/2) on [0, h]
    whose relative error is below :data:`RELATIVE_ERROR` on a grid of 4001 points.

    Raises:
        ValueError: h not in (0, 1).
    """
    if not 0.0 < h < 1.0:
        raise ValueError(f"h must lie in (0, 1), got {h!r}")

    def f(t: np.ndarray) -> np.ndarray:
        return 1.0 / np.sqrt(1.0 - h * (t + 1.0) / 2.0)

    t = np.linspace(-1.0, 1.0, _CHECK_POINTS)
    exact = f(t)
    for degree in range(4, 400, 2):
        c = np.asarray(np.polynomial.chebyshev.chebinterpolate(f, degree), dtype=float)  # type: ignore[type-var]
        if np.max(np.abs(np.polynomial.chebyshev.chebval(t, c) - exact) / exact) < RELATIVE_ERROR:
            c.flags.writeable = False
            return c
    raise AssertionError(f"no Chebyshev interpolant of degree < 400 for h = {h}")  # h < 1: never


def inverse_sqrt_apply(H: np.ndarray, r: np.ndarray) -> np.ndarray | None:
    """``(I - H)^(-1/2) r`` per cluster by a Chebyshev interpolant, or None when the spectral
    bound of some cluster is above :data:`H_MAX` (then the caller decomposes).

    Args:
        H: Hat-matrix blocks, symmetric, spectrum in [0, 1], shape (G, s, s).
        r: Residuals, shape (G, s).

    Returns:
        Shape (G, s), or None.
    """
    power = H @ H
    bound = float(np.max(np.einsum("gij,gij->g", power, power), initial=0.0)) ** 0.25  # (tr H^4)^(1/4)
    if bound > H_MAX:  # many eigenvalues of one size: (tr H^8)^(1/8), closer to lambda_max
        power = power @ power
        bound = float(np.max(np.einsum("gij,gij->g", power, power), initial=0.0)) ** 0.125
    k = int(np.searchsorted(H_GRID, bound))
    if k == len(H_GRID):
        return None
    h = H_GRID[k]
    c = chebyshev_coefficients(h)
    s = H.shape[1]
    B = H * (2.0 / h)  # t = 2 x / h - 1, applied as B = 2 H / h - I
    B[:, np.arange(s), np.arange(s)] -= 1.0
    prev = r[..., None]
    cur = B @ prev
    out = c[0] * prev + c[1] * cur
    for ck in c[2:]:
        prev, cur = cur, 2.0 * (B @ cur) - prev
        out += ck * cur
    return out[..., 0]
