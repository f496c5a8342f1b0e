"""Parameter identification: generic and nested schemes (thesis 5.5.1, 5.5.3).

Parameter selection: a Table 6.3 scenario (``ct``, ``ct+dh``, ``ct+dh+c``) holds some
parameters at nominal; ``fix="auto"`` then fixes, at nominal, what the identifiability
analysis finds unidentifiable (3.4, 5.3). CT parameters are never fixed automatically
(no good initial guess exists for them, 5.3.3). Within a dependent group we keep joint
zero offsets (theta of a revolute joint, d of a prismatic joint) free where the group
allows, and otherwise fix the member earliest in the chain.

Uncertainty: cov = s^2 (J^T J)^-1 with the whitened Jacobian of the generic scheme at
the optimum and the variance factor s^2 = S / (N r - n) (r from Table 5.3); the
a-priori covariance (J^T J)^-1 is the CRB (3.2) at the estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from calib.data import Measurements
from calib.errors import InsufficientDataError, ParameterError
from calib.identifiability import IdentifiabilityReport, analyze
from calib.metrics import residual_metrics
from calib.model import CalibrationModel
from calib.parameters import ct_from_transform, nominal_vector
from calib.robot import Robot
from calib.robust import check_loss, robust_solve
from calib.solvers import SolveResult, SolverOptions
from calib.uncertainty import CrossValidation, Refit, diagnose, json_std, scheme_callables

SCHEMES = ("nested", "generic")
# A variance factor S / (N r - n) this far above 1 cannot come from the stated noise.
VARIANCE_FACTOR_WARNING = 100.0
JACOBIANS = ("exact", "fd")


@dataclass(frozen=True)
class CalibrationOptions:
    """What to identify and how.

    Attributes:
        scheme: "nested" or "generic".
        params: "ct", "ct+dh", "ct+dh+c", or None for every parameter the robot defines.
        fix: "auto", "none", or a tuple of names held at nominal.
        ct_guess: Initial CT parameters for the generic scheme [m, rad]; None uses the
            registration at nominal (6.3.1).
        jacobian: "exact" (analytic) or "fd" (the thesis' forward differences, 2.14).
        solver: Solver options.
        joint_sigma: Encoder noise per joint [rad or m] for V_e in the identifiability
            analysis, or None.
        loss: "linear" (least squares), "huber", "cauchy" or "soft_l1": a robust loss
            on each pose's whitened residual norm, by IRLS (calib/robust.py).
        bootstrap: Bootstrap replicates over configurations for ``std_bootstrap`` (0: none).
        cv: Folds of the leave-configurations-out cross-validation (0: none, else >= 2).
        seed: Seed of the bootstrap resampling and the fold assignment.
    """

    scheme: str = "nested"
    params: str | None = None
    fix: str | tuple[str, ...] = "auto"
    ct_guess: np.ndarray | None = None
    jacobian: str = "exact"
    solver: SolverOptions = field(default_factory=SolverOptions)
    joint_sigma: np.ndarray | None = None
    loss: str = "linear"
    bootstrap: int = 0
    cv: int = 0
    seed: int = 0

    def __post_init__(self):
        check_loss(self.loss)
        for key in ("bootstrap", "cv", "seed"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ParameterError(f"{key}: expected a non-negative integer, got {value!r}")
        if self.bootstrap == 1 or self.cv == 1:
            raise ParameterError("bootstrap and cv need at least 2 (replicates, folds), or 0 for none")
        if self.scheme not in SCHEMES:
            raise ParameterError(f"unknown scheme '{self.scheme}'; expected one of {', '.join(SCHEMES)}")
        if self.jacobian not in JACOBIANS:
            raise ParameterError(f"unknown jacobian '{self.jacobian}'; expected one of {', '.join(JACOBIANS)}")
        if isinstance(self.fix, str) and self.fix not in ("auto", "none"):
            raise ParameterError(f"unknown fix mode '{self.fix}'; expected auto, none or a list of names")
        if self.ct_guess is not None and np.shape(self.ct_guess) != (6,):
            raise ParameterError("ct_guess: expected 6 numbers X,Y,Z,R1,R2,R3 [m, rad]")


@dataclass(frozen=True)
class CalibrationResult:
    """Outcome of :func:`calibrate` (serialized as ``result.json``)."""

    scheme: str
    measurement: str
    converged: bool
    status: str
    iterations: int
    time_s: float
    jacobian_time_s: float
    names: tuple[str, ...]
    beta: np.ndarray
    nominal: np.ndarray
    fixed: tuple[str, ...]
    free: tuple[str, ...]
    std: dict[str, float]
    std_apriori: dict[str, float]
    covariance: np.ndarray
    variance_factor: float
    T_cmm_base: np.ndarray
    residuals: dict[str, dict]
    solve: SolveResult
    identifiability: IdentifiabilityReport | None = None
    warnings: tuple[str, ...] = ()
    std_sandwich: dict[str, float] = field(default_factory=dict)
    std_bootstrap: dict[str, float] | None = None
    cross_validation: CrossValidation | None = None
    rows: tuple[dict, ...] = ()
    outliers: tuple[int, ...] = ()
    loss: str = "linear"

    @property
    def params(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.beta)}

    def to_json(self) -> dict:
        return {
            "scheme": self.scheme,
            "measurement": self.measurement,
            "converged": self.converged,
            "status": self.solve.status,
            "iterations": self.iterations,
            "time_s": self.time_s,
            "jacobian_time_s": self.jacobian_time_s,
            "params": self.params,
            "nominal": {n: float(v) for n, v in zip(self.names, self.nominal)},
            "fixed": list(self.fixed),
            "free": list(self.free),
            "std": self.std,
            "std_apriori": self.std_apriori,
            "variance_factor": self.variance_factor,
            "covariance": self.covariance.tolist(),
            "T_cmm_base": self.T_cmm_base.tolist(),
            "residuals": self.residuals,
            "initial_cost": self.solve.initial_cost,
            "final_cost": self.solve.cost,
            "history": [h.to_json() for h in self.solve.history],
            "identifiability": None if self.identifiability is None else self.identifiability.to_json(),
            "warnings": list(self.warnings),
            "loss": self.loss,
            "std_sandwich": json_std(self.std_sandwich),
            "std_bootstrap": json_std(self.std_bootstrap),
            "cross_validation": None if self.cross_validation is None else self.cross_validation.to_json(),
            "rows": list(self.rows),
            "outliers": list(self.outliers),
        }


def initial_parameters(model: CalibrationModel) -> np.ndarray:
    """Nominal kinematics with CT from the registration at nominal (6.1, 6.3.1)."""
    beta = nominal_vector(model.robot)
    reg = model.register(beta[: model.n_kin])
    beta[model.n_kin :] = ct_from_transform(reg.T_cmm_base, model.robot.measurement.euler)
    return beta


def select_fixed(
    model: CalibrationModel, beta0: np.ndarray, options: CalibrationOptions
) -> tuple[tuple[str, ...], IdentifiabilityReport | None]:
    """The parameters held at nominal, and the identifiability report behind ``auto``."""
    layout = model.layout
    fixed = list(layout.scenario_fixed(options.params) if options.params else ())
    report = None
    if isinstance(options.fix, tuple):
        layout.indices(options.fix)  # validates names
        fixed += [n for n in options.fix if n not in fixed]
    elif options.fix == "auto":
        free = [n for n in layout.names if n not in fixed]
        report = analyze(model, beta0, free, joint_sigma=options.joint_sigma)
        fixed += [n for n in report.suggested_fixed if n not in fixed]
    return tuple(n for n in layout.names if n in fixed), report


def calibrate(
    robot: Robot,
    data: Measurements,
    options: CalibrationOptions = CalibrationOptions(),
    validation: Measurements | None = None,
) -> CalibrationResult:
    """Identify the free parameters from measured data.

    Args:
        robot: Nominal robot (initial guess of DH and C).
        data: Calibration measurements.
        options: Scheme, parameter selection, solver.
        validation: Optional validation measurements for the residual table.

    Returns:
        The result; ``converged`` False means no stopping rule was met.

    Raises:
        InsufficientDataError: fewer equations than free parameters (4.10).
        RegistrationError: the data cannot fix T_cmm_base.
        ParameterError: an unknown name, or CT fixed with the nested scheme.
    """
    model = CalibrationModel(robot, data)
    layout = model.layout
    # Checked before the automatic fixes too: they resolve dependencies, not missing data.
    pre_fixed = set(layout.scenario_fixed(options.params) if options.params else ())
    if isinstance(options.fix, tuple):
        pre_fixed |= set(options.fix)
    _check_equations(data, robot.measurement.effective_dimension, layout.n - len(pre_fixed))
    beta0 = initial_parameters(model)
    nominal = beta0.copy()
    fixed, report = select_fixed(model, beta0, options)
    free = tuple(n for n in layout.names if n not in fixed)
    free_idx = layout.indices(free)
    r_eff = robot.measurement.effective_dimension
    n_eq = data.n_poses * r_eff
    _check_equations(data, r_eff, len(free))
    spec = Refit(robot, free_idx, options.scheme, options.jacobian, options.solver, options.loss)
    if options.scheme == "generic":
        if options.ct_guess is not None:
            beta0[model.n_kin :] = options.ct_guess
        x0 = beta0[free_idx]
        assemble = _embedding(beta0, free_idx)
        fun = lambda x: model.residual(assemble(x))  # noqa: E731
        if options.jacobian == "exact":
            fun_jac = lambda x: model.jacobian(assemble(x), free_idx)  # noqa: E731
        else:
            fun_jac = lambda x: _fd(model, fun, x)  # noqa: E731
        robust = robust_solve(fun, fun_jac, x0, options.solver, options.jacobian == "exact", options.loss,
                              data.n_poses, r_eff)
        sol = robust.solve
        beta = assemble(sol.x)
    else:
        ct_fixed = [n for n in fixed if n.startswith("ct_")]
        if ct_fixed:
            raise ParameterError(
                f"the nested scheme solves CT in closed form and cannot hold '{ct_fixed[0]}' fixed; "
                "use the generic scheme"
            )
        kin_free = free_idx[free_idx < model.n_kin]
        beta_kin0 = beta0[: model.n_kin]
        assemble_kin = _embedding(beta_kin0, kin_free)
        fun = lambda x: model.reduced_residual(assemble_kin(x))  # noqa: E731
        if options.jacobian == "exact":
            fun_jac = lambda x: model.reduced_jacobian(assemble_kin(x), kin_free)[:2]  # noqa: E731
        else:
            fun_jac = lambda x: _fd(model, fun, x)  # noqa: E731
        reweighted = lambda w: scheme_callables(spec, data, beta_kin0, kin_free, w)  # noqa: E731
        robust = robust_solve(fun, fun_jac, beta_kin0[kin_free], options.solver, options.jacobian == "exact",
                              options.loss, data.n_poses, r_eff, reweighted)
        sol = robust.solve
        beta = beta0.copy()
        beta[: model.n_kin] = assemble_kin(sol.x)
        reg = (model if robust.pose_weights is None else CalibrationModel(robot, data, robust.pose_weights)).register(
            beta[: model.n_kin]
        )
        beta[model.n_kin :] = ct_from_transform(reg.T_cmm_base, robot.measurement.euler)
    pred = model.predict(beta)
    _, J = model.jacobian(beta, free_idx)
    cov_apriori = _inverse(J.T @ J)
    dof = n_eq - len(free)
    variance_factor = float(sol.cost / dof) if dof > 0 else float("nan")
    cov = cov_apriori * (variance_factor if dof > 0 else 1.0)
    std = {n: float(np.sqrt(max(cov[k, k], 0.0))) for k, n in enumerate(free)}
    std_apriori = {n: float(np.sqrt(max(cov_apriori[k, k], 0.0))) for k, n in enumerate(free)}
    warnings = []
    if dof > 0 and variance_factor > VARIANCE_FACTOR_WARNING:
        warnings.append(
            f"residuals are far above the noise model (variance factor {variance_factor:.3g}): a local minimum "
            "(try the nested scheme or a better CT guess), sigma_p/sigma_z too small, or unmodeled errors"
        )
    if report is not None and report.unresolved:
        warnings.append("unresolved dependent groups (only CT could be fixed): " + "; ".join(report.unresolved))
    if not robust.settled:
        warnings.append(f"robust loss {options.loss}: the IRLS weights did not settle")
    diag = diagnose(spec, data, beta, free, robust.weights, options.bootstrap, options.cv, options.seed)
    warnings += diag.warnings
    residuals = {"calibration": residual_metrics(pred, data)}
    if validation is not None:
        vmodel = CalibrationModel(robot, validation)
        residuals["validation"] = residual_metrics(vmodel.predict(beta), validation)
    return CalibrationResult(
        scheme=options.scheme,
        measurement=robot.measurement.kind,
        converged=sol.converged,
        status=sol.status,
        iterations=sol.iterations,
        time_s=sol.time_s,
        jacobian_time_s=sol.jacobian_time_s,
        names=layout.names,
        beta=beta,
        nominal=nominal,
        fixed=fixed,
        free=free,
        std=std,
        std_apriori=std_apriori,
        covariance=cov,
        variance_factor=variance_factor,
        T_cmm_base=pred.T_cmm_base,
        residuals=residuals,
        solve=sol,
        identifiability=report,
        warnings=tuple(warnings),
        std_sandwich=diag.std_sandwich,
        std_bootstrap=diag.std_bootstrap,
        cross_validation=diag.cross_validation,
        rows=diag.rows,
        outliers=diag.outliers,
        loss=options.loss,
    )


def _embedding(base: np.ndarray, idx: np.ndarray):
    """x -> a copy of base with x written at idx (free parameters into the full vector)."""

    def assemble(x: np.ndarray) -> np.ndarray:
        b = base.copy()
        b[idx] = x
        return b

    return assemble


def _check_equations(data: Measurements, r_eff: int, n_free: int) -> None:
    """Raise unless N r >= n (4.10)."""
    n_eq = data.n_poses * r_eff
    if n_eq < n_free:
        raise InsufficientDataError(
            f"{data.source}: {data.n_poses} poses x {r_eff} equations = {n_eq} < {n_free} free parameters; "
            f"need at least N_min = {math.ceil(n_free / r_eff)} poses (4.10)"
        )


def _fd(model: CalibrationModel, fun, x: np.ndarray):
    return model.fd_jacobian(fun, x, np.arange(x.size))


def _inverse(A: np.ndarray) -> np.ndarray:
    """Inverse of J^T J on a unit-diagonal scaling; pseudo-inverse if singular."""
    d = np.sqrt(np.where(np.diag(A) > 0, np.diag(A), 1.0))
    As = A / d[:, None] / d[None, :]
    try:
        inv = np.linalg.inv(As)
    except np.linalg.LinAlgError:
        inv = np.linalg.pinv(As)
    return inv / d[:, None] / d[None, :]
