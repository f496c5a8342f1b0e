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
    "Compensation": "calib.compensation",
    "DataError": "calib.errors",
    "IKResult": "calib.ik",
    "IdentifiabilityReport": "calib.identifiability",
    "ImportedRobot": "calib.urdf_import",
    "InsufficientDataError": "calib.errors",
    "Joint": "calib.robot",
    "MeasurementSpec": "calib.robot",
    "Measurements": "calib.data",
    "ParameterError": "calib.errors",
    "ParameterLayout": "calib.parameters",
    "Prior": "calib.prior",
    "Registration": "calib.registration",
    "RegistrationError": "calib.errors",
    "Robot": "calib.robot",
    "RobotFileError": "calib.errors",
    "SolverOptions": "calib.solvers",
    "Targets": "calib.compensation",
    "Tool": "calib.robot",
    "Validation": "calib.validate",
    "analyze": "calib.identifiability",
    "calibrate": "calib.identify",
    "calibrated_robot": "calib.export",
    "compensate": "calib.compensation",
    "flange_transforms": "calib.kinematics",
    "import_mjcf": "calib.mjcf_import",
    "import_urdf": "calib.urdf_import",
    "initial_parameters": "calib.identify",
    "load_measurements": "calib.data",
    "load_prior": "calib.prior",
    "load_robot": "calib.robot",
    "load_targets": "calib.compensation",
    "nominal_vector": "calib.parameters",
    "parse_measurements": "calib.data",
    "register": "calib.registration",
    "residual_metrics": "calib.metrics",
    "robot_from_dict": "calib.robot",
    "robot_to_mjcf": "calib.mjcf_export",
    "robot_to_urdf": "calib.urdf_export",
    "solve": "calib.solvers",
    "solve_ik": "calib.ik",
    "solve_ik_many": "calib.ik",
    "tool_poses": "calib.kinematics",
    "transform_from_ct": "calib.parameters",
    "validate_model": "calib.validate",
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
