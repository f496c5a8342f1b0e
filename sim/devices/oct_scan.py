"""Where the synthetic OCT's A-lines really go: the galvo scanner and the scan lens.

The device writes each A-line at a nominal position of its raster and its depth as the
optical path along the beam (docs/oct-volume-format.md). A real scanner departs from
that ideal in three ways, each a setting of :class:`ScanImperfections`:

* Non-telecentricity (fan distortion). A telecentric scan lens needs the scan pivot at
  its front focal point; a two-mirror galvo scanner can put only one point there, so each
  mirror's pivot lies a distance d (half the mirror spacing, signed) from it. By
  Newton's lens equation the lens images that pivot a distance L = f^2 / d from its back
  focal plane: with the mirror between the front focal point and the lens (d > 0) the
  image is virtual and the A-lines of that axis fan out from it (L > 0); with the mirror
  beyond the focal point (d < 0) they converge toward a real image (L < 0). The
  lateral scale then changes with depth by 1 / L per metre,
  and the surfaces of equal optical path are spheres about the pivot images, so a flat
  target at the focal plane appears bent by u^2 / (2 L) (Westphal et al. 2002, Ortiz et
  al. 2010: the fan distortion of scanning OCT).
* Scan nonlinearity: the beam lands at u (1 + k (u / h)^2) instead of u, h the half
  field: a cubic deviation from the linear angle-to-position map (the galvo's
  linearity and the lens' residual f-theta distortion), ``k`` at the field edge.
* B-scan jitter: each B-scan's beam position is off by a Gaussian offset (galvo
  repeatability), the same for all A-lines of that B-scan.

The reference plane of the mapping is the focal plane, where the device's field is
calibrated. All lateral positions are relative to the lens axis (the raster centre).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from calib.errors import CalibError


class ScanSettingsError(CalibError):
    """Scanner imperfection settings that are not valid."""


@dataclass(frozen=True)
class ScanImperfections:
    """Departures of the OCT scanner from the ideal telecentric, linear raster. SI units.

    Attributes:
        focal_length_m: Effective focal length f of the scan lens [m].
        mirror_offset_m: Signed distance d of the x (A-line) and y (B-scan) galvo
            mirror from the lens' front focal point along the beam, (d_x, d_y) [m];
            0: telecentric along that axis. Positive: the A-lines fan out with depth (the
            mirror between the front focal point and the lens: they seem to come from its
            virtual image); negative: they converge (a mirror beyond the focal point has a
            real image past the lens).
        distortion: Relative cubic scan nonlinearity at the field edge along x and y,
            (k_x, k_y): the beam lands at u (1 + k (u / h)^2) [-].
        bscan_jitter_m: 1-sigma of the per-B-scan beam position error along x and y
            [m] (galvo repeatability at the sample).
    """

    focal_length_m: float = 54e-3
    mirror_offset_m: tuple[float, float] = (0.0, 0.0)
    distortion: tuple[float, float] = (0.0, 0.0)
    bscan_jitter_m: float = 0.0

    def __post_init__(self) -> None:
        problems = []
        if not (math.isfinite(self.focal_length_m) and self.focal_length_m > 0):
            problems.append(f"focal_length_m = {self.focal_length_m} must be positive")
        for name in ("mirror_offset_m", "distortion"):
            v = getattr(self, name)
            if len(v) != 2 or not all(math.isfinite(x) for x in v):
                problems.append(f"{name} {v} must be two finite numbers (x, y)")
        if not (math.isfinite(self.bscan_jitter_m) and self.bscan_jitter_m >= 0):
            problems.append(f"bscan_jitter_m = {self.bscan_jitter_m} must be >= 0")
        if problems:
            raise ScanSettingsError("OCT scan imperfections: " + "; ".join(problems))

    @classmethod
    def from_table(cls, table: dict, where: str) -> ScanImperfections:
        """The settings of a TOML table; unknown keys and bad values are a one-line error.

        Raises:
            ScanSettingsError: naming ``where`` and the key.
        """
        if not isinstance(table, dict):
            raise ScanSettingsError(f"{where}: expected a table of OCT scan imperfections")
        allowed = [f.name for f in fields(cls)]
        extra = sorted(set(table) - set(allowed))
        if extra:
            raise ScanSettingsError(f"{where}: unknown key '{extra[0]}'; allowed keys are {allowed}")
        kw: dict = {}
        for name, value in table.items():
            pair = name in ("mirror_offset_m", "distortion")
            ok = (isinstance(value, list) and len(value) == 2 and all(_is_number(x) for x in value)) if pair \
                else _is_number(value)
            if not ok:
                want = "a list of two numbers" if pair else "a number"
                raise ScanSettingsError(f"{where}.{name}: expected {want}, got {value!r}")
            kw[name] = tuple(float(x) for x in value) if pair else float(value)
        try:
            return cls(**kw)
        except ScanSettingsError as err:
            raise ScanSettingsError(f"{where}: {err}") from None

    @property
    def ideal(self) -> bool:
        """True when the scan is the ideal telecentric, linear, jitter-free raster."""
        return self.mirror_offset_m == (0.0, 0.0) and self.distortion == (0.0, 0.0) and self.bscan_jitter_m == 0

    @property
    def inverse_pivot_per_m(self) -> np.ndarray:
        """1 / L = d / f^2 per axis (x, y): the lateral scale change per metre of depth [1/m]."""
        return np.asarray(self.mirror_offset_m, dtype=float) / self.focal_length_m**2


@dataclass(frozen=True)
class BeamRays:
    """The A-lines' beams near the focal plane.

    Attributes:
        lateral_m: Beam position (x, y) at the reference plane, relative to the lens
            axis, shape (N, 2) [m].
        slope: dx/dz and dy/dz of each beam, shape (N, 2).
        z_ref_m: Depth of the reference (focal) plane in {m} [m].
    """

    lateral_m: np.ndarray
    slope: np.ndarray
    z_ref_m: float

    def at_depth(self, z_m: float) -> np.ndarray:
        """Lateral position (x, y) of every beam at depth ``z_m``, relative to the lens axis, shape (N, 2) [m]."""
        return self.lateral_m + self.slope * (z_m - self.z_ref_m)

    @property
    def directions(self) -> np.ndarray:
        """Unit beam directions in {m}, shape (N, 3)."""
        d = np.column_stack([self.slope, np.ones(len(self.slope))])
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def imaged_depth(self, z_m: np.ndarray, scan: ScanImperfections) -> np.ndarray:
        """The depth the device reports for points at true depth ``z_m`` on each beam, shape (N,) [m].

        The optical path from the pivot image, relative to the lens axis: the path along
        the tilted beam plus the bend u^2 / (2 L) of the equal-path sphere at the
        reference plane.
        """
        inv_l = scan.inverse_pivot_per_m
        bend = 0.5 * (self.lateral_m**2 @ inv_l)
        stretch = np.sqrt(1.0 + np.sum(self.slope**2, axis=1))
        return self.z_ref_m + bend + (np.asarray(z_m) - self.z_ref_m) * stretch


def beam_rays(
    nominal_m: np.ndarray,
    half_field_m: tuple[float, float],
    z_ref_m: float,
    n_b: int,
    scan: ScanImperfections,
    rng: np.random.Generator,
) -> BeamRays:
    """The true beams of the raster's A-lines.

    Args:
        nominal_m: Nominal A-line positions (x, y) relative to the lens axis, B-scan by
            B-scan (row-major over (n_b, n_a)), shape (N, 2) [m].
        half_field_m: Half the field along x and y, h in the nonlinearity [m].
        z_ref_m: Depth of the focal plane in {m} [m].
        n_b: Number of B-scans (the jitter is drawn once per B-scan).
        scan: The imperfections.
        rng: Source of the jitter; not used when ``bscan_jitter_m`` is 0.

    Returns:
        The beams, in the order of ``nominal_m``.
    """
    u = np.asarray(nominal_m, dtype=float)
    h = np.asarray(half_field_m, dtype=float)
    k = np.asarray(scan.distortion, dtype=float)
    lateral = u * (1.0 + k * (u / h) ** 2)
    if scan.bscan_jitter_m > 0:
        jitter = rng.normal(0.0, scan.bscan_jitter_m, (n_b, 2))
        lateral = lateral + np.repeat(jitter, len(u) // n_b, axis=0)
    return BeamRays(lateral_m=lateral, slope=lateral * scan.inverse_pivot_per_m, z_ref_m=float(z_ref_m))


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
