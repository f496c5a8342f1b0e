"""Step 3 of the tool localization (thesis 5.4): the tool axis from a cylinder fit.

Nonlinear least squares on the shaft points with residual ``distance to axis - radius``.
The OCT sees at most the upper half of the shaft, an arc on which radius and axis
offset are correlated, so the fit starts from the PCA axis and an algebraic circle fit
of the points projected on the plane perpendicular to it, and uses a robust loss.

The robust loss bounds, but does not remove, the pull of points off the cylinder: each point
of the aspiration port's recess (the port wall and the lumen behind it, 20-105 um inside the
shaft's surface, 0.65-0.95 mm behind the apex, so behind step 2's 0.5 mm split) still pulls
with about ``f_scale_m``, and some 20 of them seen obliquely tilted the axis by 6-14 mdeg (the
port azimuth off the lens by 30-60 deg; docs/oct-localization.md). So the fit is repeated without
the points further from the fitted surface than ``reject_sigmas`` robust standard deviations of
the residuals (and than ``reject_floor_m``), until the set kept no longer changes.

Parameters (5, no gauge freedom): the axis is ``normalize(a0 + u e1 + v e2)`` and
passes through ``c0 + x e1 + y e2``, with (e1, e2) orthonormal and perpendicular to the
initial axis ``a0`` and ``c0`` the centroid; plus the radius. Lengths are scaled by
the initial radius inside the solver.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from calib.oct.errors import LocalizationError

MIN_POINTS = 6  # 5 parameters, one redundant equation at least


@dataclass(frozen=True)
class CylinderOptions:
    """Settings of the cylinder fit.

    Attributes:
        loss: ``scipy.optimize.least_squares`` loss (``"soft_l1"``, ``"huber"``,
            ``"linear"``, ...).
        f_scale_m: Residual scale where the robust loss turns from quadratic to linear,
            a few times the surface noise [m].
        radius_m: A known shaft radius to hold fixed [m], or None to fit it.
        max_points: Evenly thinned to this many shaft points for speed (an axis from
            thousands of points is far more precise than the surface noise needs).
        max_nfev: Bound on solver evaluations; a tool converges in about ten, a cloud
            that is no cylinder (a flat sample surface) can wander much longer, and
            then comes back with ``success`` False.
        reject_sigmas: Points whose residual exceeds this many robust standard deviations
            (1.4826 MAD) of the residuals, and ``reject_floor_m``, are left out and the fit
            repeated (see the module docstring); None: one fit of all points.
        reject_floor_m: The smallest residual rejected [m]: a few times the surface noise, so
            a cloud of near-exact points keeps its slightly curved or blurred ones.
        max_reject_rounds: Bound on the reject-and-refit rounds.
    """

    loss: str = "soft_l1"
    f_scale_m: float = 10e-6
    radius_m: float | None = None
    max_points: int = 10000
    max_nfev: int = 50
    reject_sigmas: float | None = 5.0
    reject_floor_m: float = 10e-6
    max_reject_rounds: int = 5


@dataclass(frozen=True)
class CylinderFit:
    """A cylinder fitted to points.

    Attributes:
        axis: Unit axis direction, on the side of the initial guess, shape (3,).
        point_m: Point of the axis closest to the centroid of the points, shape (3,) [m].
        radius_m: Radius [m].
        rms_m: RMS of ``distance to axis - radius`` over all points, the rejected ones too
            (a cloud that is no cylinder shows in it) [m].
        n_points: Points used (after thinning, before rejection).
        n_rejected: Of them, points left out as off the cylinder (``reject_sigmas``).
        success: The solver reported convergence.
        axis_cov: Covariance of ``axis`` from the fit's rms and Jacobian (rms^2 (J^T J)^-1 of
            the tilt parameters, mapped onto the unit vector), shape (3, 3), rank 2; NaN
            when J^T J is singular.
        radius_std_m: Standard error of ``radius_m`` likewise [m]; NaN when J^T J is
            singular or the radius is held (``CylinderOptions.radius_m``).
    """

    axis: np.ndarray
    point_m: np.ndarray
    radius_m: float
    rms_m: float
    n_points: int
    success: bool
    axis_cov: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    radius_std_m: float = float("nan")
    n_rejected: int = 0


def fit_cylinder(
    points: np.ndarray,
    axis_guess: np.ndarray,
    options: CylinderOptions = CylinderOptions(),
) -> CylinderFit:
    """Least-squares cylinder through ``points`` starting from ``axis_guess``.

    Args:
        points: Shaft points, shape (n, 3) [m], n >= 6.
        axis_guess: Initial axis direction, shape (3,) (need not be unit).
        options: Settings.

    Returns:
        The fit.

    Raises:
        LocalizationError: too few points, zero axis, or points that do not bend
            around the axis (no circle through their projection).
    """
    n = points.shape[0]
    if n < MIN_POINTS:
        raise LocalizationError(f"cylinder fit needs at least {MIN_POINTS} points, got {n}")
    norm = float(np.linalg.norm(axis_guess))
    if not norm > 0:
        raise LocalizationError("cylinder fit needs a nonzero initial axis")
    if n > options.max_points:
        points = points[np.linspace(0, n - 1, options.max_points).astype(int)]
    frame = CylinderFrame.around(np.asarray(axis_guess, dtype=float) / norm, options.radius_m is not None)
    c0 = points.mean(axis=0)
    rel = points - c0
    cx, cy, r0 = _circle_fit(rel @ frame.e1, rel @ frame.e2)
    if options.radius_m is not None:
        r0 = float(options.radius_m)
    if not (np.isfinite(r0) and r0 > 0):
        raise LocalizationError("cylinder fit: the points do not bend around the axis guess")
    L = r0  # length scale of the solver
    X = rel / L
    x0 = np.array([0.0, 0.0, cx / L, cy / L] + ([] if frame.fixed_radius else [1.0]))
    keep = np.ones(len(X), dtype=bool)
    rounds = 0 if options.reject_sigmas is None else max(int(options.max_reject_rounds), 0)
    k_reject = 0.0 if options.reject_sigmas is None else float(options.reject_sigmas)
    last = None  # the previous round's (sol, keep, res): kept if a refit fails
    for round_ in range(rounds + 1):
        sol = least_squares(
            residuals, x0, jac=jacobian, args=(X[keep], frame), loss=options.loss,
            f_scale=options.f_scale_m / L, method="trf", max_nfev=options.max_nfev,
        )
        res = residuals(sol.x, X, frame) * L
        if not sol.success and last is not None:
            sol, keep, res = last
            break
        if round_ == rounds or not sol.success:
            break
        last = (sol, keep, res)
        kept = res[keep]
        sigma = 1.4826 * float(np.median(np.abs(kept - np.median(kept))))
        new = np.abs(res) <= max(k_reject * sigma, options.reject_floor_m)
        if np.array_equal(new, keep) or new.sum() < max(MIN_POINTS, len(X) // 2):
            break  # converged, or the "outliers" are the cloud: keep the last fit
        keep, x0 = new, sol.x
    a, p, r = frame.unpack(sol.x)
    rms_m = float(np.sqrt(np.mean(res**2)))
    rms_kept = float(np.sqrt(np.mean(res[keep] ** 2)))
    point = c0 + L * p
    point = point + ((c0 - point) @ a) * a  # foot of the centroid on the axis
    return CylinderFit(
        axis=a,
        point_m=point,
        radius_m=float(r * L),
        rms_m=rms_m,
        n_points=int(points.shape[0]),
        success=bool(sol.success),
        n_rejected=int((~keep).sum()),
        **_uncertainty(sol.x, X[keep], frame, rms_kept / L, L),
    )


def _uncertainty(x: np.ndarray, X: np.ndarray, frame: CylinderFrame, rms: float, length_m: float) -> dict:
    """``axis_cov`` and ``radius_std_m`` of :class:`CylinderFit` from rms^2 (J^T J)^-1: the tilt
    (u, v) through d axis / d(u, v) = (I - a a^T) [e1 e2] / |n|. ``rms`` in the solver's length
    unit ``length_m``."""
    J = jacobian(x, X, frame)
    try:
        cov = rms**2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return {}
    n = frame.a0 + x[0] * frame.e1 + x[1] * frame.e2
    norm = float(np.linalg.norm(n))
    a = n / norm
    G = (np.eye(3) - np.outer(a, a)) @ np.column_stack([frame.e1, frame.e2]) / norm
    radius_std = float("nan") if frame.fixed_radius else float(np.sqrt(cov[4, 4]) * length_m)
    return {"axis_cov": G @ cov[:2, :2] @ G.T, "radius_std_m": radius_std}


@dataclass(frozen=True)
class CylinderFrame:
    """The solver's parameterization around the initial axis (see the module docstring).

    Attributes:
        a0: Initial unit axis, shape (3,).
        e1: Unit vector perpendicular to ``a0``, shape (3,).
        e2: ``a0 x e1``, shape (3,).
        fixed_radius: The radius is held at 1 (the length unit) and not a parameter.
    """

    a0: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    fixed_radius: bool

    @classmethod
    def around(cls, a0: np.ndarray, fixed_radius: bool) -> CylinderFrame:
        """The frame of unit axis ``a0``, with e1 built from its smallest component."""
        helper = np.eye(3)[int(np.argmin(np.abs(a0)))]
        e1 = np.cross(a0, helper)
        e1 /= np.linalg.norm(e1)
        return cls(a0, e1, np.cross(a0, e1), fixed_radius)

    def unpack(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """Unit axis, axis point (relative to the centroid) and radius of parameters ``x``."""
        n = self.a0 + x[0] * self.e1 + x[1] * self.e2
        r = 1.0 if self.fixed_radius else x[4]
        return n / np.linalg.norm(n), x[2] * self.e1 + x[3] * self.e2, r


def residuals(x: np.ndarray, X: np.ndarray, frame: CylinderFrame) -> np.ndarray:
    """Distance to the axis minus radius, shape (n,) [length unit].

    Args:
        x: Parameters (u, v, x, y[, r]), shape (4,) or (5,).
        X: Points relative to the centroid, in the length unit, shape (n, 3).
        frame: The parameterization.
    """
    a, p, r = frame.unpack(x)
    w = X - p
    wa = w @ a
    return np.sqrt(np.maximum(np.einsum("ij,ij->i", w, w) - wa * wa, 0.0)) - r


def jacobian(x: np.ndarray, X: np.ndarray, frame: CylinderFrame) -> np.ndarray:
    """d residuals / d x, shape (n, len(x)); arguments as :func:`residuals`.

    With w = X - p, w_perp = w - (w.a) a and a = n / |n|, n = a0 + u e1 + v e2:
    d/dp = -unit(w_perp), d/du = -(w.a) unit(w_perp).e1 / |n| (likewise v), d/dr = -1.
    """
    a, p, _ = frame.unpack(x)
    n_norm = np.linalg.norm(frame.a0 + x[0] * frame.e1 + x[1] * frame.e2)
    w = X - p
    wa = w @ a
    w_perp = w - np.outer(wa, a)
    u_perp = w_perp / np.maximum(np.linalg.norm(w_perp, axis=1), 1e-12)[:, None]
    g1, g2 = u_perp @ frame.e1, u_perp @ frame.e2
    J = np.empty((X.shape[0], x.size))
    J[:, 0] = -wa * g1 / n_norm
    J[:, 1] = -wa * g2 / n_norm
    J[:, 2] = -g1
    J[:, 3] = -g2
    if not frame.fixed_radius:
        J[:, 4] = -1.0
    return J


def _circle_fit(u: np.ndarray, v: np.ndarray) -> tuple[float, float, float]:
    """Algebraic (Kasa) circle fit: centre (cx, cy) and radius, NaN if degenerate."""
    A = np.column_stack([u, v, np.ones_like(u)])
    rhs = u * u + v * v
    sol, *_ = np.linalg.lstsq(A, rhs, rcond=None)
    cx, cy = sol[0] / 2, sol[1] / 2
    r2 = sol[2] + cx * cx + cy * cy
    return float(cx), float(cy), float(np.sqrt(r2)) if r2 > 0 else float("nan")
