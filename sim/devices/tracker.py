"""A laser tracker (P type), AT901-class: spherical-coordinate noise, SMR acceptance
angle, and a free line of sight checked by ray casting against the robot."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.devices.base import Reading, SiteView


def _perpendiculars(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0, 0]) if abs(u[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(u, e1)


@dataclass(frozen=True)
class Tracker:
    """A laser tracker at the origin of {m}.

    Noise is Gaussian in spherical coordinates about the tracker: along the beam
    sigma_r = a + b r, across it sigma_t = c + d r on both transverse axes.

    Attributes:
        range_sigma_m, range_sigma_per_m: a [m] and b [m/m] of the range noise.
        transverse_sigma_m, transverse_sigma_per_m: c [m] and d [m/m] across the beam.
        acceptance_rad: Half-angle of the SMR's acceptance cone about its opening (site z).
        smr_radius_m: SMR ball radius; the line-of-sight ray starts outside the ball.
    """

    range_sigma_m: float = 5e-6
    range_sigma_per_m: float = 0.15e-6
    transverse_sigma_m: float = 7.5e-6
    transverse_sigma_per_m: float = 3e-6
    acceptance_rad: float = math.radians(30.0)
    smr_radius_m: float = 0.0191 / 2

    @property
    def kind(self) -> str:
        return "P"

    def reading(self, view: SiteView, rng: np.random.Generator) -> Reading:
        """Measure an SMR centre, or say why the tracker cannot see it."""
        p_m = view.p_m
        dist = float(np.linalg.norm(p_m))
        beam = -p_m / dist  # from the SMR towards the tracker
        opening = view.R_m[:, 2]
        if np.dot(opening, beam) < np.cos(self.acceptance_rad):
            return Reading(None, None, "acceptance angle")
        start = p_m + beam * (self.smr_radius_m + 1e-3)
        if view.ray_distance(start, beam) < dist:
            return Reading(None, None, "line of sight")
        u = p_m / dist
        e1, e2 = _perpendiculars(u)
        s_r = self.range_sigma_m + self.range_sigma_per_m * dist
        s_t = self.transverse_sigma_m + self.transverse_sigma_per_m * dist
        n = rng.normal(size=3)
        return Reading(p_m + n[0] * s_r * u + n[1] * s_t * e1 + n[2] * s_t * e2, None)
