"""An extension of step 4 for tools with a rounded end of known shape (not in the thesis).

The thesis' cumulative-percentage tip (:mod:`calib.oct.tip`) lands behind the apex of a
rounded end by an amount that depends on the view: ~50 um at 80 deg from the lens axis,
~90 um at 67 deg, ~175 um at 50 deg for a 0.9 mm I/A tip (``fkcal oct-precision``). When
the end is a half-ellipsoid of revolution with the shaft's radius r and a known length
c along the axis (c = r: a hemisphere), its visible points satisfy
``(t - s)^2 / c^2 + rho^2 / r^2 = 1`` about the fitted axis (t along it, rho from it);
one unknown, the centre's position s along the axis, follows from a robust 1-D fit, and
the apex is the centre plus c along the axis -- whatever part of the cap the scan sees.

An end rounded otherwise than assumed can fit well and still move the apex: a 0.4 mm long
end on a 0.3 mm shaft, fitted as a hemisphere, leaves 9-11 um rms, close to the scan's
noise, with the apex 33-48 um short. The same points fitted with the length free as well
(s, c) tell how far the assumption moves the apex, and with what standard error
(docs/oct-localization.md, "An end of another length").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from calib.oct.errors import LocalizationError

MIN_CAP_POINTS = 10
# The synthetic OCT (sim/devices/oct_render.py) detects the I/A tips' ends down to 8-14 deg
# from grazing (measured on its scans at 35-85 deg from the lens axis); assumed: 20 deg.
GRAZING_RAD = np.deg2rad(20.0)
# The free-length fit's bounds, as shares of the assumed length: beyond them the end is no
# half-ellipsoid of the shaft's radius worth the name (and the fit could run off to 0 or infinity).
MIN_LENGTH_SHARE, MAX_LENGTH_SHARE = 0.2, 5.0
# Residuals beyond this count linearly in the cap fits (soft L1): a few speckle outliers [m].
ROBUST_SCALE_M = 10e-6


@dataclass(frozen=True)
class CapFit:
    """The apex of a rounded end and how well the end has the assumed shape.

    Attributes:
        apex_m: The apex on the fitted axis, shape (3,) [m].
        n_points: Cap points in the final fit.
        rms_m: RMS distance-like residual of those points from the fitted end [m]. At the
            scan's noise for an end of the assumed shape; a flat or differently rounded
            end leaves residuals of a sizeable fraction of the radius.
        beyond_m: How far the apex lies beyond the farthest cap point along the axis:
            at most :func:`hidden_length` for an end of the assumed shape; up to the end's
            length when the fit has made a cap of a shaft that ends flat [m].
        length_fit_m: The end's length along the axis fitted with the centre, the radius
            held [m]; NaN when the points do not determine it (a singular fit).
        apex_shift_m: The apex of that fit less the assumed shape's, along the axis [m].
        apex_shift_std_m: Standard error of ``apex_shift_m`` from the fit's residuals,
            rms^2 (J^T J)^-1 [m]; infinite when the points do not determine the length.
    """

    apex_m: np.ndarray
    n_points: int
    rms_m: float
    beyond_m: float
    length_fit_m: float = float("nan")
    apex_shift_m: float = float("nan")
    apex_shift_std_m: float = float("inf")


def hidden_length(axis: np.ndarray, view: np.ndarray, radius: float, cap_length: float | None = None,
                  grazing_rad: float = GRAZING_RAD) -> float:
    """How much of a rounded end's length a view hides in front of its visible part.

    The end's points (t, rho) = (c cos th, r sin th) about its centre have normals at
    w = atan((c / r) tan th) from the axis. Seen along ``view`` at phi from the axis, a
    point returns light where its normal faces the lens by more than the grazing angle
    g: w >= 90 deg + g - phi. The visible points therefore end at th* = atan((r / c) tan
    w*), c cos th* in front of the centre; a hemisphere at g = 0 shows c sin phi of its c
    (docs/oct-localization.md, "When a tip model does not fit the end").

    Args:
        axis: Unit tool axis (shaft -> tip), shape (3,).
        view: Unit viewing direction (the A-lines, from the lens), shape (3,).
        radius: Shaft radius r [m].
        cap_length: The end's length c along the axis [m]; None: ``radius``.
        grazing_rad: Surfaces seen closer to grazing than this return too little light.

    Returns:
        The hidden length c (1 - cos th*) along the axis: 0 when the apex faces the lens,
        c when the view sees none of the end [m].
    """
    c = radius if cap_length is None else cap_length
    phi = float(np.arccos(np.clip(np.asarray(axis) @ np.asarray(view), -1.0, 1.0)))
    w = np.pi / 2 + grazing_rad - phi
    if w <= 0:
        return 0.0
    if w >= np.pi / 2:
        return c
    return c * (1.0 - float(np.cos(np.arctan(radius / c * np.tan(w)))))


def hemisphere_tip(
    points: np.ndarray,
    axis: np.ndarray,
    axis_point: np.ndarray,
    radius: float,
    tip_guess: np.ndarray,
    cap_length: float | None = None,
) -> CapFit:
    """Apex of a rounded end (half-ellipsoid; hemisphere by default) on the fitted axis.

    Args:
        points: Surface points in {m}, shape (n, 3) [m].
        axis: Unit tool axis (shaft -> tip), shape (3,).
        axis_point: A point on the axis, shape (3,) [m].
        radius: Shaft (and cap) radius [m].
        tip_guess: Initial tip on the axis (e.g. the thesis' estimate), shape (3,) [m].
        cap_length: Length of the end along the axis [m]; None: ``radius`` (hemisphere).

    Returns:
        The fit: apex, cap points used, their residual RMS, the apex beyond them, and the fit of
        the end's length with its apex shift and that shift's standard error (:func:`_free_length`).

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

        fit = least_squares(residual, [s0], loss="soft_l1", f_scale=ROBUST_SCALE_M)
        s0 = float(fit.x[0])
    rms = float(np.sqrt(np.mean(residual(fit.x) ** 2)))
    length, shift, shift_std = _free_length(t / radius, radial / radius, s0 / radius, c / radius,
                                           ROBUST_SCALE_M / radius)
    return CapFit(axis_point + (s0 + c) * axis, int(cap.sum()), rms, float(s0 + c - tc.max()),
                  length * radius, shift * radius, shift_std * radius)


def length_residual(x: np.ndarray, t: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Distance-like residuals of points from a shaft ending in a half-ellipsoid, in shaft radii.

    The whole profile, shaft and end: a point behind the end's centre lies on the shaft
    (rho = 1), one in front of it on the end. Fitting the end alone to the points in front
    of a guessed centre let the shaft's points between a guess behind the true centre and
    the centre pass for the end's, and a fit started there stayed there (an end half as long
    as assumed, seen at 35 deg: its length fitted 0.41 mm for 0.225, the OCT length audit).

    Args:
        x: The end's centre s along the axis and its length c, shape (2,) [radii].
        t: The points' positions along the axis, shape (n,) [radii].
        rho: Their distances from the axis, shape (n,) [radii].

    Returns:
        sqrt(max((t - s) / c, 0)^2 + rho^2) - 1, shape (n,).
    """
    return np.hypot(np.maximum((t - x[0]) / x[1], 0.0), rho) - 1.0


def length_jacobian(x: np.ndarray, t: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """Jacobian of :func:`length_residual` with respect to (s, c), shape (n, 2) (0 on the shaft)."""
    u = np.maximum((t - x[0]) / x[1], 0.0)
    h = np.maximum(np.hypot(u, rho), 1e-12)
    return np.column_stack([-u / (x[1] * h), -u * u / (x[1] * h)])


def _free_length(t: np.ndarray, rho: np.ndarray, s0: float, c0: float, f_scale: float) -> tuple[float, float, float]:
    """Fit the centre s and the length c of a half-ellipsoidal end together.

    All lengths are in units of the shaft radius (which the residuals are in too, so the
    solver's tolerances see numbers of order one).

    The points within 1.2 radii of the axis from one assumed length behind the centre on are
    fitted with the whole profile (:func:`length_residual`: the shaft behind the centre, the
    end in front of it), and chosen again as the centre moves.

    Args:
        t: The points' positions along the axis, shape (n,).
        rho: Their distances from the axis, shape (n,).
        s0: The centre fitted with the assumed length.
        c0: The assumed length.
        f_scale: The robust loss's scale (the residual where it turns linear).

    Returns:
        The fitted length, its apex (s + c) less s0 + c0, and that difference's standard
        error (NaN, NaN, inf when the fit is singular: too few points, or a view that
        shows none of the end's curvature).
    """
    x = np.array([s0, c0])
    for _ in range(3):
        cap = (t > x[0] - c0) & (rho < 1.2)
        if cap.sum() < MIN_CAP_POINTS:
            return float("nan"), float("nan"), float("inf")
        tc, rc = t[cap], rho[cap]
        x = least_squares(length_residual, x, jac=length_jacobian, args=(tc, rc), loss="soft_l1", f_scale=f_scale,
                          bounds=([-np.inf, MIN_LENGTH_SHARE * c0], [np.inf, MAX_LENGTH_SHARE * c0]),
                          xtol=1e-12, ftol=1e-12, gtol=1e-12).x
    r = length_residual(x, tc, rc)
    J = length_jacobian(x, tc, rc)
    dof = r.size - 2
    g = np.array([1.0, 1.0])  # d(s + c) / d(s, c)
    try:
        cov = np.linalg.inv(J.T @ J) * (r @ r / dof) if dof > 0 else None
    except np.linalg.LinAlgError:
        cov = None
    if cov is None or not np.all(np.isfinite(cov)) or g @ cov @ g <= 0:
        return float("nan"), float("nan"), float("inf")
    return float(x[1]), float(x[0] + x[1] - s0 - c0), float(np.sqrt(g @ cov @ g))
