"""An ideal PZ device: tool tip and tool z axis with isotropic Gaussian noise (7.1.1)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.devices.base import Reading, SiteView


@dataclass(frozen=True)
class IdealPZ:
    """Tip and axis in {m}, each with Gaussian noise.

    Attributes:
        sigma_p: Position noise per axis [m].
        sigma_z: Noise per component of the (then renormalized) axis [rad].
    """

    sigma_p: float = 15e-6
    sigma_z: float = math.radians(0.035)

    @property
    def kind(self) -> str:
        return "PZ"

    def reading(self, view: SiteView, rng: np.random.Generator) -> Reading:
        z_noisy = view.R_m[:, 2] + rng.normal(0.0, self.sigma_z, 3)
        return Reading(view.p_m + rng.normal(0.0, self.sigma_p, 3), z_noisy / np.linalg.norm(z_noisy))
