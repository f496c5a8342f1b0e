"""A check of step 3 (thesis 5.4): is the shaft one cylinder?

The shaft points are cut at their median along the fitted axis, and each half gets a
cylinder fit of its own. On a straight cylindrical shaft the two axes agree within their
noise; a conical or tapered end long enough for step 2's split to send part of it into the
shaft (a 10 deg cone: 1.7 mm of taper on a 0.3 mm needle), or a bent tool, tilts the nearer
half's axis. The whole-shaft fit then lies between the two and its rms can stay below its
limit, because the scan sees one side of the shaft and the fit tilts onto that side's line
(docs/oct-localization.md, "Tapered ends").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calib.oct.cylinder import CylinderFit, CylinderOptions, fit_cylinder
from calib.oct.errors import LocalizationError

NAN = float("nan")


@dataclass(frozen=True)
class ShaftBend:
    """The two halves of the shaft, each with its own cylinder. NaN throughout if a half
    has too few points or does not fit.

    Attributes:
        angle_rad: Angle between the halves' axes [rad].
        angle_sigmas: Their difference in standard errors: the Mahalanobis distance of the
            difference of the axes under the sum of the halves' ``axis_cov``, in the plane
            perpendicular to the whole shaft's axis.
        radius_near_m: Fitted radius of the half nearer the tip [m].
        radius_far_m: Fitted radius of the other half [m].
        taper_sigmas: ``radius_far_m - radius_near_m`` in standard errors (the halves'
            ``radius_std_m``), signed.
    """

    angle_rad: float = NAN
    angle_sigmas: float = NAN
    radius_near_m: float = NAN
    radius_far_m: float = NAN
    taper_sigmas: float = NAN

    @property
    def taper_m(self) -> float:
        """How much wider the far half is than the near one [m]."""
        return self.radius_far_m - self.radius_near_m

    def exceeds(self, max_angle_rad: float, max_taper_m: float, sigmas: float) -> bool:
        """Whether the halves' axes, or their radii either way (a taper, a bulb), differ by more than
        the limit and by more than ``sigmas`` standard errors (NaN figures never do)."""
        bent = self.angle_rad > max_angle_rad and self.angle_sigmas > sigmas
        return bent or (abs(self.taper_m) > max_taper_m and abs(self.taper_sigmas) > sigmas)


def shaft_bend(points_m: np.ndarray, fit: CylinderFit, options: CylinderOptions) -> ShaftBend:
    """Fit each half of the shaft (cut at the median along ``fit.axis``) with its own cylinder.

    Args:
        points_m: Shaft points, shape (n, 3) [m].
        fit: The whole shaft's cylinder; its axis points towards the tip.
        options: Settings of the halves' fits.

    Returns:
        The halves' angle and radii, and how significant their differences are.
    """
    t = (points_m - fit.point_m) @ fit.axis
    cut = float(np.median(t))
    try:
        near, far = (fit_cylinder(points_m[part], fit.axis, options) for part in (t > cut, t <= cut))
    except LocalizationError:
        return ShaftBend()
    angle = math.acos(min(1.0, abs(float(near.axis @ far.axis))))
    # the plane perpendicular to the shaft, where both halves' axis errors lie (to first order)
    basis = np.linalg.svd(np.eye(3) - np.outer(fit.axis, fit.axis))[0][:, :2]
    delta = basis.T @ (near.axis - far.axis)
    cov = basis.T @ (near.axis_cov + far.axis_cov) @ basis
    try:
        angle_sigmas = math.sqrt(max(float(delta @ np.linalg.solve(cov, delta)), 0.0))
    except np.linalg.LinAlgError:
        angle_sigmas = NAN
    taper = far.radius_m - near.radius_m
    spread = math.hypot(near.radius_std_m, far.radius_std_m)
    taper_sigmas = taper / spread if spread > 0 else (math.copysign(math.inf, taper) if taper else 0.0)
    return ShaftBend(angle, angle_sigmas if math.isfinite(angle_sigmas) else NAN, near.radius_m, far.radius_m,
                     taper_sigmas)
