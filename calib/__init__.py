"""fkcal: forward-kinematics calibration of serial robots (Wu, UCLA 2023).

The public face of the library; everything else is implementation.
"""

from calib.compensate import Compensation, Targets, compensate, load_targets
from calib.data import Measurements, load_measurements, parse_measurements
from calib.errors import (
    CalibError,
    DataError,
    InsufficientDataError,
    ParameterError,
    RegistrationError,
    RobotFileError,
)
from calib.export import calibrated_robot
from calib.identifiability import IdentifiabilityReport, analyze
from calib.identify import CalibrationOptions, CalibrationResult, calibrate, initial_parameters
from calib.ik import IKResult, solve_ik, solve_ik_many
from calib.kinematics import flange_transforms, tool_poses
from calib.metrics import residual_metrics
from calib.mjcf_export import robot_to_mjcf
from calib.model import CalibrationModel
from calib.parameters import CT_NAMES, ParameterLayout, nominal_vector, transform_from_ct
from calib.prior import Prior, load_prior
from calib.registration import Registration, register
from calib.robot import Joint, MeasurementSpec, Robot, Tool, load_robot, robot_from_dict
from calib.solvers import SolverOptions, solve
from calib.urdf_export import robot_to_urdf
from calib.urdf_import import ImportedRobot, import_urdf
from calib.validate import Validation, validate_model

__all__ = [
    "CT_NAMES",
    "CalibError",
    "CalibrationModel",
    "CalibrationOptions",
    "CalibrationResult",
    "Compensation",
    "DataError",
    "IKResult",
    "IdentifiabilityReport",
    "ImportedRobot",
    "InsufficientDataError",
    "Joint",
    "MeasurementSpec",
    "Measurements",
    "ParameterError",
    "ParameterLayout",
    "Prior",
    "Registration",
    "RegistrationError",
    "Robot",
    "RobotFileError",
    "SolverOptions",
    "Targets",
    "Tool",
    "Validation",
    "analyze",
    "calibrate",
    "calibrated_robot",
    "compensate",
    "flange_transforms",
    "import_urdf",
    "initial_parameters",
    "load_measurements",
    "load_prior",
    "load_robot",
    "load_targets",
    "nominal_vector",
    "parse_measurements",
    "register",
    "residual_metrics",
    "robot_from_dict",
    "robot_to_mjcf",
    "robot_to_urdf",
    "solve",
    "solve_ik",
    "solve_ik_many",
    "tool_poses",
    "transform_from_ct",
    "validate_model",
]
