"""Validation of a calibrated model on data from another set-up (the device moved, tools re-mounted).

The calibrated robot file gives the kinematics (DH/EDH and C at its values); the device
transform of the new set-up is re-registered in closed form (thesis 5.5.2, the nested
scheme's inner step), and with ``refit="ct+tools"`` the tool frames used by the data are
re-fitted too, each evaluation registering CT in closed form (nested least squares over
the tool offsets only). The residuals are those of ``result.json`` (``residual_metrics``).

What ``ct+tools`` re-fits per tool: the position in the flange frame always; for PZ data
also the tilt of the tool z axis (rotations about the tool x and y axes; the rotation
about z is invisible to a PZ device and kept at the model's value); for T data the full
rotation. Tools the data never uses keep the model's values.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from calib.data import Measurements, tool_column_warning, validate
from calib.errors import CalibError, DataError, InsufficientDataError, ParameterError
from calib.frames import rpy_of
from calib.identifiability import r_factor
from calib.kinematics import tool_poses
from calib.metrics import residual_metrics
from calib.model import CalibrationModel, Prediction
from calib.parameters import CT_NAMES, ParameterLayout, ct_from_transform
from calib.registration import Registration, register
from calib.robot import Robot, Tool
from calib.robust import OUTLIER_K, flag_outliers
from calib.rotations import matrix_from_rotvec, rotation_angle
from calib.solvers import SolverOptions, solve

REFIT_CHOICES = ("ct", "ct+tools")
# The residual rms after re-fitting p parameters to m equations is about sqrt((m - p) / m) of the
# model's error; below this share validate warns that the re-fit absorbs a part of it.
REFIT_SHARE_WARNING = 0.9
REGISTRATION_SIGMA_WARNING = 0.01  # rad: 1-sigma of the re-registration's weakest rotation above which it warns
VALIDATION_FORMAT = "validation"  # JSON "format": "fkcal.validation/1"


@dataclass(frozen=True)
class Validation:
    """A calibrated model checked on one data set.

    Attributes:
        refit: "ct" or "ct+tools".
        metrics: ``residual_metrics`` of the data (the keys of result.json's residuals).
        T_cmm_base: Re-registered device transform, shape (4, 4).
        tools: The tools after the re-fit (the model's when not re-fitted).
        refitted_tools: Names of the tools re-fitted.
        tool_shift_m: Per re-fitted tool, |change of the tool point| [m].
        tool_rotation_rad: Per re-fitted tool, angle of the rotation change [rad].
        tool_shift_std_m: Per re-fitted tool, the largest standard error of its offset
            (x, y, z in the flange frame) [m].
        errors_m: Position error per pose, shape (N,) [m].
        n_equations: Independent equations of the data, N r (Table 5.3).
        n_refitted: Parameters re-fitted to them (6 of CT, and the tools').
        warnings: One line each: data that look incomplete for the model (a tool column, torques),
            few equations left after the re-fit, outlier rows.
        outliers: File lines of the rows whose standardized residual is above median + 10 MAD
            (:func:`calib.robust.flag_outliers`, as calibrate's ``outliers``) and above
            :data:`calib.robust.OUTLIER_FLOOR`.
    """

    refit: str
    metrics: dict
    T_cmm_base: np.ndarray
    tools: tuple[Tool, ...]
    refitted_tools: tuple[str, ...]
    tool_shift_m: dict[str, float]
    tool_rotation_rad: dict[str, float]
    errors_m: np.ndarray
    n_equations: int = 0
    n_refitted: int = 6
    warnings: tuple[str, ...] = ()
    tool_shift_std_m: dict[str, float] = field(default_factory=dict)
    outliers: tuple[int, ...] = ()

    def to_json(self, robot: Robot, model: str = "", data: str = "") -> dict:
        """The ``fkcal.validation/1`` payload (``"format"`` is stamped by calib.io)."""
        ct = ct_from_transform(self.T_cmm_base, robot.measurement.euler)
        return {
            "model": model,
            "data": data,
            "refit": self.refit,
            "measurement": str(robot.measurement.kind),
            "residuals": {"validation": self.metrics},
            "T_cmm_base": self.T_cmm_base.tolist(),
            "ct": dict(zip(CT_NAMES, (float(v) for v in ct), strict=True)),
            "euler": robot.measurement.euler,
            "tools": [
                {
                    "name": t.name,
                    "xyz": [float(v) for v in t.T_flange_tool[:3, 3]],
                    "rpy": [float(v) for v in rpy_of(t.T_flange_tool[:3, :3])],
                    "refitted": t.name in self.refitted_tools,
                    "shift_m": self.tool_shift_m.get(t.name, 0.0),
                    "shift_std_m": self.tool_shift_std_m.get(t.name) if t.name in self.refitted_tools else None,
                    "rotation_rad": self.tool_rotation_rad.get(t.name, 0.0),
                }
                for t in self.tools
            ],
            "position_errors_m": [float(e) for e in self.errors_m],
            "n_equations": self.n_equations,
            "n_refitted": self.n_refitted,
            "outliers": list(self.outliers),
            "warnings": list(self.warnings),
        }


def _predict(robot: Robot, beta_kin: np.ndarray, data: Measurements) -> tuple[Prediction, np.ndarray, Registration]:
    """Closed-form registration and the prediction in {m}; also the whitened residual and the registration."""
    m = robot.measurement
    cols = list(m.kind.axis_columns)
    poses = tool_poses(robot, beta_kin, data.q, data.tau, data.tool)
    u_b = np.swapaxes(poses.R[:, :, cols], 1, 2)  # (N, nd, 3)
    reg = register(data.p, poses.p, data.directions, u_b, m.sigma_p, m.sigma_z)
    R, t = reg.T_cmm_base[:3, :3], reg.T_cmm_base[:3, 3]
    pred = Prediction(poses.p @ R.T + t, u_b @ R.T, reg.T_cmm_base)
    r = np.concatenate([((data.p - pred.p) / m.sigma_p).ravel(),
                        ((data.directions - pred.directions) / m.sigma_z).ravel()])
    return pred, r, reg


def _tool_increment(kind: str) -> int:
    """Rotation parameters re-fitted per tool: none (P), tilt x, y (PZ), all three (T)."""
    return {"P": 0, "PZ": 2, "T": 3}[kind]


# Smallest singular value of the column-scaled tool re-fit Jacobian, relative to the largest,
# below which a tool parameter is taken as undetermined (CT absorbs it). Measured with the
# central differences below: 5e-11 to 1e-10 for an exact null space (one joint, or R + P,
# with one tool), 3e-3 for a nearly all-parallel (SCARA-like) calibrated robot, 0.86-0.99
# for generic 6-7 joint arms.
TOOL_REFIT_NULL = 1e-6
WEAK_TOOL_SIGMAS = 10.0
"""A re-fitted tool offset with a standard error above this many sigma_p is weakly seen (a
warning); a determined one is near sigma_p / sqrt(N)."""
REFIT_SOLVER = SolverOptions(eps_f=1e-12, eps_g=0.0, eps_beta=1e-12, max_iterations=100)


def _central_jacobian(fun, x: np.ndarray, h: float) -> np.ndarray:
    """d fun / d x by central differences, written column by column into one (m, n) array: the
    tool re-fit of 200,000 T rows has m = 2.4 million, and each copy of J is 350 MB."""
    J = np.empty((fun(x).size, x.size))
    for k, e in enumerate(np.eye(x.size)):
        J[:, k] = (fun(x + h * e) - fun(x - h * e)) / (2 * h)
    return J


# A column of the central-difference Jacobian this far below the largest is rounding, not a
# derivative: a tool offset the registration absorbs exactly (along parallel axes) comes out at
# ~eps |p| / h relative to CT's columns, 1e-11 (3e-6 against 3.5e5 on a SCARA-like arm, which the
# old cut of 1e-12 scaled up to a unit column that looked determined: the export audit of
# 2026-12-24, a tool "moved" 369 m). A tool seen through a real lever is above 1e-6.
ZERO_COLUMN = 1e-8


def _tool_refit_check(
    fun, x: np.ndarray, cost: float, names: tuple[str, ...], n_per: int, dof: int
) -> tuple[list[str], dict[str, float]]:
    """The tools whose re-fitted parameters lie in the null space of the re-fit at ``x``, and each
    tool's largest standard error of its offset [m] (s^2 (J^T J)^-1, s^2 = cost / dof, cost the
    re-fit's r^T r at ``x``)."""
    # Central differences (h = 1e-5 m and rad: truncation ~h^2, far above rounding); the SVD
    # of J's R factor has J's singular values and vectors, without an (m, n) U.
    R = r_factor(_central_jacobian(fun, x, 1e-5))
    norms = np.linalg.norm(R, axis=0)
    zero = norms <= ZERO_COLUMN * max(norms.max(initial=0.0), np.finfo(float).tiny)
    scaled = R / np.where(zero, 1.0, norms)
    scaled[:, zero] = 0.0
    _, S, Vt = np.linalg.svd(scaled, full_matrices=False)
    null = (S < TOOL_REFIT_NULL * S[0]) if S.size else np.zeros(0, bool)
    share = (Vt[null] ** 2).sum(axis=0) + zero  # a parameter's squared share in the null space
    undetermined = [n for k, n in enumerate(names) if (share[k * n_per : (k + 1) * n_per] > 1e-3).any()]
    s2 = cost / max(dof, 1)
    Vr, Sr = Vt[~null].T, S[~null]
    var = s2 * ((Vr / Sr) ** 2).sum(axis=1) / np.where(zero, 1.0, norms) ** 2
    std = {n: math.inf if n in undetermined else float(np.sqrt(var[k * n_per : k * n_per + 3].max()))
           for k, n in enumerate(names)}
    return undetermined, std


def _apply(T: np.ndarray, x: np.ndarray) -> np.ndarray:
    """T_flange_tool moved by x = (dx, dy, dz [m, flange frame], rotation vector [rad, tool frame])."""
    out = T.copy()
    out[:3, 3] = T[:3, 3] + x[:3]
    if x.size > 3:
        rv = np.zeros(3)
        rv[: x.size - 3] = x[3:]
        out[:3, :3] = T[:3, :3] @ matrix_from_rotvec(rv)
    return out


def validate_model(robot: Robot, data: Measurements, refit: str = "ct", *, check_outliers: bool = True) -> Validation:
    """Residuals of a calibrated robot on a data set, CT (and optionally tools) re-fitted.

    Args:
        robot: The calibrated robot (its file's values are the model).
        data: Measurements from the new set-up.
        refit: "ct" (closed-form registration) or "ct+tools".
        check_outliers: Flag outlier rows (``outliers``, and a warning with the rms re-fitted
            without them).

    Returns:
        The validation.

    Raises:
        ParameterError: an unknown ``refit``, or arguments of other types.
        RegistrationError: the data cannot fix T_cmm_base.
        InsufficientDataError: no more equations than re-fitted parameters (every model fits
            such data exactly).
        DataError: ``ct+tools`` and the data cannot tell a re-fitted tool frame from CT.
    """
    if not (isinstance(robot, Robot) and isinstance(data, Measurements)):  # an AttributeError (the API audit)
        raise ParameterError(f"validate_model: expected (Robot, Measurements), got ({type(robot).__name__}, "
                             f"{type(data).__name__})")
    if refit not in REFIT_CHOICES:
        raise ParameterError(f"refit: unknown choice {refit!r}; expected one of {', '.join(REFIT_CHOICES)}")
    validate(data, robot)
    n_eq = data.n_poses * robot.measurement.effective_dimension
    used_idx = sorted(set(int(t) for t in data.tool)) if refit == "ct+tools" else []  # the tools re-fitted
    n_per = 3 + _tool_increment(str(robot.measurement.kind))  # parameters per re-fitted tool
    n_tools = len(used_idx)
    n_fit = 6 + n_tools * n_per
    what = "CT" if refit == "ct" else f"CT and {n_tools} tool frame{'s' if n_tools > 1 else ''}"
    if n_eq <= n_fit:
        raise InsufficientDataError(
            f"{data.source}: {data.n_poses} {robot.measurement.kind} "
            f"{'pose gives' if data.n_poses == 1 else 'poses give'} {n_eq} equations for the {n_fit} parameters "
            f"re-fitted ({what}): any model fits them exactly, so they cannot validate one; measure at least "
            f"{n_fit // robot.measurement.effective_dimension + 1} poses")
    warnings = [w for w in (tool_column_warning(robot, data), torque_warning(robot, data)) if w]
    if np.sqrt((n_eq - n_fit) / n_eq) < REFIT_SHARE_WARNING:
        warnings.append(
            f"{data.source}: {n_eq} equations for {n_fit} re-fitted parameters ({what}): the re-fit absorbs part of "
            f"the model's error, so the rms is about sqrt({n_eq - n_fit}/{n_eq}) = "
            f"{np.sqrt((n_eq - n_fit) / n_eq):.2f} of it; measure more poses")
    beta_kin = ParameterLayout.for_robot(robot).nominal(robot)[: ParameterLayout.for_robot(robot).n_kin]
    tools = robot.tools
    shifts: dict[str, float] = {}
    rotations: dict[str, float] = {}
    used: tuple[str, ...] = ()
    shift_std: dict[str, float] = {}
    if refit == "ct+tools":
        used = tuple(tools[k].name for k in used_idx)

        def moved(x: np.ndarray) -> Robot:
            new = list(tools)
            for n, k in enumerate(used_idx):
                new[k] = Tool(tools[k].name, _apply(tools[k].T_flange_tool, x[n * n_per : (n + 1) * n_per]))
            return replace(robot, tools=tuple(new))

        def residual(x: np.ndarray) -> np.ndarray:
            return _predict(moved(x), beta_kin, data)[1]

        def residual_jacobian(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return CalibrationModel.fd_jacobian(residual, x, np.arange(x.size))  # J = -dr/dx, one array

        sol = solve(residual, residual_jacobian, np.zeros(n_per * len(used_idx)), REFIT_SOLVER)
        undetermined, shift_std = _tool_refit_check(residual, sol.x, sol.cost, used, n_per, n_eq - n_fit)
        if undetermined:
            raise DataError(
                f"{data.source}: --refit ct+tools: these data cannot tell tool {', '.join(undetermined)} from the "
                f"device transform (the re-fit is singular, its tool offsets arbitrary); use --refit ct, or "
                "measure with more tools or more joints moving"
            )
        robot = moved(sol.x)
        for k in used_idx:
            a, b = tools[k].T_flange_tool, robot.tools[k].T_flange_tool
            shifts[tools[k].name] = float(np.linalg.norm(b[:3, 3] - a[:3, 3]))
            rotations[tools[k].name] = rotation_angle(a[:3, :3].T @ b[:3, :3])
        weak = [n for n in used if shift_std[n] > WEAK_TOOL_SIGMAS * robot.measurement.sigma_p]
        if weak:
            warnings.append(
                f"{data.source}: --refit ct+tools: these data see the offset of tool {', '.join(weak)} only weakly "
                f"(standard error {', '.join(f'{shift_std[n] * 1e3:.3g} mm' for n in weak)}, more than "
                f"{WEAK_TOOL_SIGMAS:g} times the device's sigma_p: nearly parallel axes let CT absorb it): its shift "
                "is not a measurement of the tool; use --refit ct, or measure with more joints moving"
            )
        tools = robot.tools
    pred, _, reg = _predict(robot, beta_kin, data)
    # The weakest rotation's 1-sigma is 1/sqrt(lambda_min(H)) (H: the whitened cost's Hessian in the
    # rotation; Monte Carlo agrees to 3 %). One pose under three payloads gave nearly collinear points
    # and a T_cmm_base 1 m and 130 deg off the truth, with only the re-fit-share warning (audit H).
    weakest = 1.0 / math.sqrt(max(float(np.linalg.eigvalsh(reg.H)[0]), 1e-300))
    if weakest > REGISTRATION_SIGMA_WARNING:
        warnings.append(
            f"{data.source}: the points leave the re-registered device transform nearly free (nearly collinear or "
            f"clustered): its weakest rotation has a 1-sigma of "
            f"{f'{math.degrees(weakest):.3g} deg' if weakest < math.pi else 'more than 180 deg'} at the stated noise, "
            "so T_cmm_base is no measurement of the set-up and the re-fit absorbs much of the model's error; "
            "measure poses spread in all three directions")
    errors = np.linalg.norm(data.p - pred.p, axis=1)
    result = Validation(refit, residual_metrics(pred, data), pred.T_cmm_base, tools, used, shifts, rotations, errors,
                        n_eq, n_fit, tuple(warnings), shift_std if refit == "ct+tools" else {})
    return _with_outliers(result, robot, data, pred) if check_outliers else result


def prediction_outliers(robot: Robot, data: Measurements, pred: Prediction) -> np.ndarray:
    """Which rows of ``data`` stand out from a prediction of them as calibrate flags its own rows:
    standardized residual above median + 10 MAD (:func:`calib.robust.flag_outliers`, with its floor),
    the residual whitened by sigma_p / sigma_z over sqrt(r_eff) (a re-fit's or the calibration's
    leverage, a few parameters over the poses, left out).

    Args:
        robot: The robot (its measurement's sigmas and kind).
        data: The measured rows.
        pred: Their prediction (device frame).

    Returns:
        Flags, shape (N,).
    """
    m = robot.measurement
    s2 = (((data.p - pred.p) / m.sigma_p) ** 2).sum(axis=1)
    s2 += (((data.directions - pred.directions) / m.sigma_z) ** 2).sum(axis=(1, 2))
    return flag_outliers(np.sqrt(s2 / m.effective_dimension))


def file_lines(data: Measurements, flagged: np.ndarray) -> tuple[tuple[int, ...], str]:
    """The file lines of the flagged rows, and them as text (the first 20, then ...)."""
    lines = data.rows if data.rows is not None else np.arange(2, data.n_poses + 2)
    out = tuple(int(ln) for ln in lines[flagged])
    return out, ", ".join(str(x) for x in out[:20]) + (" ..." if len(out) > 20 else "")


def _with_outliers(result: Validation, robot: Robot, data: Measurements, pred: Prediction) -> Validation:
    """``result`` with the rows flagged as calibrate flags them (:func:`prediction_outliers`) and a
    warning giving the rms of the other rows, re-fitted without them (two 5 mm blunders among 100
    clean rows made the rms 0.70 mm against 0.034 mm, unsaid: the audit)."""
    flagged = prediction_outliers(robot, data, pred)
    if not flagged.any():
        return result
    outliers, shown = file_lines(data, flagged)
    try:
        rest = validate_model(robot, data.subset(~flagged), result.refit, check_outliers=False)
        without = (f"; without them ({result.refit} re-fitted to the other rows) the position rms is "
                   f"{rest.metrics['position_rms_m'] * 1e3:.4g} mm")
    except CalibError:  # too few rows left to re-fit
        without = ""
    warning = (f"{len(outliers)} outlier row(s) in {data.source} (standardized residual above median + "
               f"{OUTLIER_K:g} MAD), file line(s) {shown}: they weigh in the rms and in the re-fit{without}; "
               "check them")
    return replace(result, warnings=(*result.warnings, warning), outliers=outliers)


def torque_warning(robot: Robot, data: Measurements, compliant: list[str] | None = None) -> str | None:
    """A warning when the model's compliance would act but the data have no (or all-zero) torques.

    Args:
        robot: The model.
        data: The data it is validated on.
        compliant: The compliance parameters (``C<i>``) that act; None: those of the robot
            file's compliant joints with C != 0.
    """
    if compliant is None:
        compliant = [f"C{i}" for i, j in enumerate(robot.joints, start=1) if j.compliance and j.C != 0]
    if not compliant:
        return None
    acting = [f"C{i}" in compliant for i in range(1, robot.n_joints + 1)]
    if data.tau is not None and np.any(data.tau[:, acting]):
        return None
    cols = f"tau1..tau{robot.n_joints}"
    has = (f"the torque columns {cols} are zero in every row" if data.tau is not None
           else f"has no torque columns {cols}")
    return (f"{data.source}: {has}, but the model's {', '.join(compliant)} act on the joint torques: it is "
            "validated as the rigid model (is a torque column missing or misnamed?)")
