"""An extension of step 4 for tools with a rounded end of known shape (not in the thesis).

The thesis' cumulative-percentage tip (:mod:`calib.oct.tip`) lands behind the apex of a
rounded end by an amount that depends on the view: ~50 um at 80 deg from the lens axis,
~90 um at 67 deg, ~175 um at 50 deg for a 0.9 mm I/A tip (``fkcal oct-precision``). When
the end is a half-ellipsoid of revolution with the shaft's radius r and a known length
c along the axis (c = r: a hemisphere), its visible points satisfy
``(t - s)^2 / c^2 + rho^2 / r^2 = 1`` about the fitted axis (t along it, rho from it);
one unknown, the centre's position s along the axis, follows from a robust 1-D fit, and
the apex is the centre plus c along the axis -- whatever part of the cap the scan sees.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from calib.oct.errors import LocalizationError

MIN_CAP_POINTS = 10


def hemisphere_tip(
    points: np.ndarray,
    axis: np.ndarray,
    axis_point: np.ndarray,
    radius: float,
    tip_guess: np.ndarray,
    cap_length: float | None = None,
) -> tuple[np.ndarray, int]:
    """Apex of a rounded end (half-ellipsoid; hemisphere by default) on the fitted axis.

    Args:
        points: Surface points in {m}, shape (n, 3) [m].
        axis: Unit tool axis (shaft -> tip), shape (3,).
        axis_point: A point on the axis, shape (3,) [m].
        radius: Shaft (and cap) radius [m].
        tip_guess: Initial tip on the axis (e.g. the thesis' estimate), shape (3,) [m].
        cap_length: Length of the end along the axis [m]; None: ``radius`` (hemisphere).

    Returns:
        The apex, shape (3,) [m], and the number of cap points used.

    Raises:
        LocalizationError: too few points on the cap.
    """
    c = radius if cap_length is None else cap_length
    s0 = float((tip_guess - axis_point) @ axis) - c  # centre behind the guess
    rel = points - axis_point
    t = rel @ axis
    radial = np.linalg.norm(rel - np.outer(t, axis), axis=1)
    for _ in range(3):  # re-select the cap (in front of the centre) as the centre moves
        cap = (t > s0 - 0.05 * c) & (radial < 1.2 * radius)
        if cap.sum() < MIN_CAP_POINTS:
            raise LocalizationError(f"hemisphere tip: {int(cap.sum())} cap points (< {MIN_CAP_POINTS})")
        tc, rc = t[cap], radial[cap]
        # Distance-like residual: (normalized radius - 1) scaled back to metres.
        def residual(s, tc=tc, rc=rc):
            return (np.hypot((tc - s[0]) / c, rc / radius) - 1.0) * radius

        fit = least_squares(residual, [s0], loss="soft_l1", f_scale=10e-6)
        s0 = float(fit.x[0])
    return axis_point + (s0 + c) * axis, int(cap.sum())
