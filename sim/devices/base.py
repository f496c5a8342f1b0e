"""The device interface: what a simulated measuring device sees and what it reports.

A device is anything with ``reading(view, rng) -> Reading``. The simulator puts the
robot at rest, then hands each device a :class:`SiteView` of the measured tool site:
its true pose in the device frame {m} and a ray cast against the robot's geoms (for line
of sight). Devices never see the robot's kinematics, only what MuJoCo computed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Reading:
    """One device reading, or the reason there is none.

    Attributes:
        p: Measured point in {m}, shape (3,) [m], or None.
        z: Measured tool axis in {m} (PZ devices), shape (3,), or None.
        rejected: "" if measured, else why not ("acceptance angle", "line of sight", ...).
    """

    p: np.ndarray | None
    z: np.ndarray | None
    rejected: str = ""


@dataclass(frozen=True)
class SiteView:
    """The true state of one tool site, as a device in {m} can observe it.

    Attributes:
        T_cmm_site: True pose of the site in {m}, shape (4, 4) [m].
        T_cmm_world: The device frame's pose of the world (= robot base) frame, shape (4, 4).
        ray_distance: ``(start_m, direction_m) -> distance [m]`` to the first robot geom hit
            along a ray given in {m}, ``inf`` if none.
        name: A label for this reading (e.g. ``scan0007``), unique within a run.
    """

    T_cmm_site: np.ndarray
    T_cmm_world: np.ndarray
    ray_distance: Callable[[np.ndarray, np.ndarray], float]
    name: str = ""

    @property
    def p_m(self) -> np.ndarray:
        """Site position in {m}, shape (3,) [m]."""
        return self.T_cmm_site[:3, 3]

    @property
    def R_m(self) -> np.ndarray:
        """Site orientation in {m}, shape (3, 3)."""
        return self.T_cmm_site[:3, :3]


@runtime_checkable
class Device(Protocol):
    """A simulated measuring device (laser tracker, ideal PZ, OCT)."""

    @property
    def kind(self) -> str:
        """The measurement kind it produces: "P" or "PZ"."""
        ...

    def reading(self, view: SiteView, rng: np.random.Generator) -> Reading:
        """Measure the site, with the device's noise drawn from ``rng``."""
        ...
