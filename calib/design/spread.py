"""Spread term of thesis 7.2.2 (7.7, 7.8): reward joint-value spread up to a threshold.

``-h log c(sigma_j(Q), sigma_th, r)`` with sigma_j the (population) standard deviation
of joint j over all configurations of the design and c the smooth clip (7.8), C^1 at
``a -+ r/2`` (docs/design.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def clip(x: np.ndarray | float, a: float, r: float) -> np.ndarray:
    """The thesis' smooth clip c(x, a, r) (7.8): x below a - r/2, a above a + r/2,
    the parabola -(x - a - r/2)^2 / (2r) + a between (value and slope continuous)."""
    x = np.asarray(x, dtype=float)
    if r <= 0:
        return np.minimum(x, a)
    mid = -((x - a - r / 2) ** 2) / (2 * r) + a
    return np.where(x <= a - r / 2, x, np.where(x >= a + r / 2, a, mid))


def clip_slope(x: np.ndarray | float, a: float, r: float) -> np.ndarray:
    """dc/dx of :func:`clip`."""
    x = np.asarray(x, dtype=float)
    if r <= 0:
        return np.where(x < a, 1.0, 0.0)
    return np.where(x <= a - r / 2, 1.0, np.where(x >= a + r / 2, 0.0, -(x - a - r / 2) / r))


@dataclass(frozen=True)
class Spread:
    """The ``[spread]`` table of design.toml.

    Attributes:
        joint: 1-based joint whose spread is rewarded.
        h: Weight of the term (dimensionless).
        sigma_th: Clip threshold a [rad or m].
        r: Smoothing margin [rad or m].
    """

    joint: int
    h: float
    sigma_th: float
    r: float

    def term(self, q_joint: np.ndarray) -> np.ndarray:
        """-h log c(std(q_joint), sigma_th, r); q_joint shape (..., N) -> (...). +inf at zero spread."""
        s = np.std(q_joint, axis=-1)
        c = clip(s, self.sigma_th, self.r)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(c > 0, -self.h * np.log(np.where(c > 0, c, 1.0)), np.inf)
