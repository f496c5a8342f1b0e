"""fkcal's calibration library: forward-kinematics calibration of serial robots (Wu, UCLA 2023).

The public face of the library; everything else is implementation. Names are imported
on first use, so ``import calib`` (and ``calib.threads``, which must run before numpy
loads) is cheap.
"""

from __future__ import annotations

import importlib
from typing import Any

_PUBLIC = {
    "CT_NAMES": "calib.parameters",
    "CalibError": "calib.errors",
    "CalibrationModel": "calib.model",
    "CalibrationOptions": "calib.identify",
    "CalibrationResult": "calib.identify",
    "DataError": "calib.errors",
    "IKResult": "calib.ik",
    "IdentifiabilityReport": "calib.identifiability",
    "InsufficientDataError": "calib.errors",
    "Joint": "calib.robot",
    "MeasurementSpec": "calib.robot",
    "Measurements": "calib.data",
    "ParameterError": "calib.errors",
    "ParameterLayout": "calib.parameters",
    "Registration": "calib.registration",
    "RegistrationError": "calib.errors",
    "Robot": "calib.robot",
    "RobotFileError": "calib.errors",
    "SolverOptions": "calib.solvers",
    "Tool": "calib.robot",
    "analyze": "calib.identifiability",
    "calibrate": "calib.identify",
    "flange_transforms": "calib.kinematics",
    "initial_parameters": "calib.identify",
    "load_measurements": "calib.data",
    "load_robot": "calib.robot",
    "nominal_vector": "calib.parameters",
    "parse_measurements": "calib.data",
    "register": "calib.registration",
    "residual_metrics": "calib.metrics",
    "robot_from_dict": "calib.robot",
    "solve": "calib.solvers",
    "solve_ik": "calib.ik",
    "solve_ik_many": "calib.ik",
    "tool_poses": "calib.kinematics",
    "transform_from_ct": "calib.parameters",
}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str) -> Any:
    if name in _PUBLIC:
        value = getattr(importlib.import_module(_PUBLIC[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'calib' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*__all__, *globals()])
