"""Typed ``[experiment]`` settings of a world file (thesis 6.1 and 7.1.3).

Two experiment designs exist: the AR-607 cell's *tracker sector* (SMR points in a
cylindrical sector facing the tracker, 6.1) and IRISS's *cube* (tool tip uniform in a cube
of the device frame with the tool-axis angle constraint 7.5, 7.1.3). The table's
``kind`` names one; without it the keys decide (``cube_size_m`` means a cube). Unknown
keys, missing keys and out-of-range values are one-line errors naming the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

from calib.errors import CalibError


class ExperimentError(CalibError):
    """The experiment cannot find the poses it needs, or its settings are wrong."""


WHERE = "world.toml [experiment]"


MAX_COUNT = 10_000  # poses or configurations per phase: a bench measures tens to thousands


def _count(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ExperimentError(f"{WHERE}: {name} must be a whole number >= 1, got {value!r}")
    if value > MAX_COUNT:  # 1e11 ran silently for minutes (the safety audit)
        raise ExperimentError(f"{WHERE}: {name} = {value} is not plausible; expected 1 to {MAX_COUNT:,}")
    return value


def _number(name: str, value: Any, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ExperimentError(f"{WHERE}: {name} must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise ExperimentError(f"{WHERE}: {name} must be > 0, got {value!r}")
    return float(value)


def _vector(name: str, value: Any, n: int, positive: bool = False) -> tuple[float, ...]:
    if not isinstance(value, list | tuple) or len(value) != n:
        raise ExperimentError(f"{WHERE}: {name} must be a list of {n} numbers, got {value!r}")
    return tuple(_number(f"{name}[{k}]", v, positive) for k, v in enumerate(value))


def _interval(name: str, value: Any, positive: bool = False) -> tuple[float, float]:
    lo, hi = _vector(name, value, 2)
    if not lo < hi or (positive and lo < 0):
        raise ExperimentError(f"{WHERE}: {name} must be [low, high] with {'0 <= ' if positive else ''}low < high, "
                              f"got {list(value)!r}")
    return lo, hi


@dataclass(frozen=True)
class TrackerSectorExperiment:
    """AR-607 (6.1): 8 registration poses, then configurations x tools x payloads.

    Attributes:
        n_registration: Poses of the registration experiment (nominal DH, C = 0).
        n_calibration_configs, n_validation_configs: Configurations per phase.
        radius_m: SMR distance from the joint-1 axis, [low, high] [m].
        height_m: SMR height in the base frame, [low, high] [m].
        sector_deg: Width of the sector around the direction of the tracker [deg].
    """

    n_registration: int
    n_calibration_configs: int
    n_validation_configs: int
    radius_m: tuple[float, float]
    height_m: tuple[float, float]
    sector_deg: float

    def __post_init__(self):
        for name in ("n_registration", "n_calibration_configs", "n_validation_configs"):
            _count(name, getattr(self, name))
        object.__setattr__(self, "radius_m", _interval("radius_m", self.radius_m, positive=True))
        object.__setattr__(self, "height_m", _interval("height_m", self.height_m))
        # In mm (the bench audit: radius_m = [350, 620] failed as "inverse kinematics"): no arm reaches 10 m.
        for name in ("radius_m", "height_m"):
            if max(abs(v) for v in getattr(self, name)) > 10.0:
                raise ExperimentError(f"{WHERE}: {name} = {list(getattr(self, name))} is not plausible; expected "
                                      "|x| <= 10 [m] (in mm?)")
        sector = _number("sector_deg", self.sector_deg, positive=True)
        if sector > 360:
            raise ExperimentError(f"{WHERE}: sector_deg must be in (0, 360], got {sector}")
        object.__setattr__(self, "sector_deg", sector)


@dataclass(frozen=True)
class CubeExperiment:
    """IRISS (7.1.3): tool tip uniform in a cube of {m}, axis at least phi_th from the lens axis.

    Attributes:
        n_registration: Readings of the registration (tool jogged into view).
        n_calibration, n_validation: Points per phase.
        cube_center_m: Cube centre in the device frame, shape (3,) [m].
        cube_size_m: Edge length L [m].
        phi_th_deg: Minimum angle of the tool axis to the lens axis (7.5) [deg].
        view_half_m: Half-size of the field of view used while jogging, shape (3,) [m].
        jog_sigma: Per joint 1-sigma of the registration jog [rad or m].
    """

    n_registration: int
    n_calibration: int
    n_validation: int
    cube_center_m: tuple[float, float, float]
    cube_size_m: float
    phi_th_deg: float
    view_half_m: tuple[float, float, float]
    jog_sigma: tuple[float, ...]

    def __post_init__(self):
        for name in ("n_registration", "n_calibration", "n_validation"):
            _count(name, getattr(self, name))
        object.__setattr__(self, "cube_center_m", _vector("cube_center_m", self.cube_center_m, 3))
        object.__setattr__(self, "cube_size_m", _number("cube_size_m", self.cube_size_m, positive=True))
        phi = _number("phi_th_deg", self.phi_th_deg)
        if not 0 <= phi < 90:
            raise ExperimentError(f"{WHERE}: phi_th_deg must be in [0, 90), got {phi}")
        object.__setattr__(self, "phi_th_deg", phi)
        object.__setattr__(self, "view_half_m", _vector("view_half_m", self.view_half_m, 3, positive=True))
        jog = self.jog_sigma
        if not isinstance(jog, list | tuple) or not jog:
            raise ExperimentError(f"{WHERE}: jog_sigma must be a list of numbers, one per joint, got {jog!r}")
        sig = tuple(_number(f"jog_sigma[{k}]", v) for k, v in enumerate(jog))
        if any(s < 0 for s in sig):
            raise ExperimentError(f"{WHERE}: jog_sigma must be >= 0, got {list(jog)!r}")
        object.__setattr__(self, "jog_sigma", sig)


ExperimentSettings = TrackerSectorExperiment | CubeExperiment
KINDS: dict[str, type[TrackerSectorExperiment] | type[CubeExperiment]] = {
    "tracker-sector": TrackerSectorExperiment,
    "cube": CubeExperiment,
}


def parse_experiment(table: dict[str, Any], n_joints: int | None = None) -> ExperimentSettings:
    """The typed settings of an ``[experiment]`` table.

    Args:
        table: The TOML table (``kind`` optional).
        n_joints: The robot's joint count, to check ``jog_sigma``; None skips the check.

    Raises:
        ExperimentError: unknown kind or key, missing key, or a bad value (named).
    """
    if not isinstance(table, dict):
        raise ExperimentError(f"{WHERE}: expected a table")
    body = {k: v for k, v in table.items() if k != "kind"}
    kind = table.get("kind", "cube" if "cube_size_m" in table or "cube_center_m" in table else "tracker-sector")
    if kind not in KINDS:
        raise ExperimentError(f"{WHERE}: kind must be one of {', '.join(KINDS)}, got {kind!r}")
    cls = KINDS[kind]
    names = [f.name for f in fields(cls)]
    unknown = sorted(set(body) - set(names))
    if unknown:
        raise ExperimentError(f"{WHERE}: unknown key '{unknown[0]}' for a {kind} experiment; allowed keys are "
                              f"kind, {', '.join(names)}")
    missing = [n for n in names if n not in body]
    if missing:
        raise ExperimentError(f"{WHERE}: missing key '{missing[0]}'")
    settings = cls(**body)
    if isinstance(settings, CubeExperiment) and n_joints is not None and len(settings.jog_sigma) != n_joints:
        raise ExperimentError(f"{WHERE}: jog_sigma must have one entry per joint ({n_joints}), "
                              f"got {len(settings.jog_sigma)}")
    return settings


def with_overrides(settings: ExperimentSettings, overrides: dict[str, Any] | None) -> ExperimentSettings:
    """A copy with some settings replaced (checked like the file's)."""
    if not overrides:
        return settings
    kind = next(k for k, c in KINDS.items() if isinstance(settings, c))
    table = {f.name: getattr(settings, f.name) for f in fields(settings)}
    return parse_experiment({**table, **overrides, "kind": kind})
