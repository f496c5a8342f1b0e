"""Parameter identification: generic and nested schemes (thesis 5.5.1, 5.5.3).

Parameter selection: a Table 6.3 scenario (``ct``, ``ct+dh``, ``ct+dh+c``) holds some
parameters at nominal; ``fix="auto"`` then fixes, at nominal, what the identifiability
analysis finds unidentifiable (3.4, 5.3). CT parameters are never fixed automatically
(no good initial guess exists for them, 5.3.3). Within a dependent group we keep joint
zero offsets (theta of a revolute joint, d of a prismatic joint) free where the group
allows, and otherwise fix the member earliest in the chain; a member with a tiny lever
(:data:`calib.identifiability.WEAK_LEVER`: an angle acting through a sub-cm offset) is
fixed before all others, since the others' errors would need huge values of it.

Re-analysis at the estimate (``fix="auto"``, ``refree=True``): the first analysis runs at
nominal, where symmetries of the design (zero wrist offsets, exactly parallel axes) can
make parameters dependent that the real robot's geometry separates. After the first
solve the analysis is repeated at the estimate; a parameter the first analysis fixed as
a member of a dependent group, or a DH/EDH parameter that moved nothing at nominal (the tool
point on a rotation's axis), is freed again when, at the estimate, (a) it is no longer
in a dependent group, (b) its scaled CRB (3.39) is below :data:`SCALED_CRB_WARNING`, and
(c) the variance-bias test (3.50), with the bias bound B = |linearized deviation of the
parameter from nominal| (one Gauss-Newton step from the first estimate with the parameter
free), exceeds :data:`REFREE_CHI2` times the variance factor. With a single parameter,
(3.50)'s value is (B / sigma)^2, the linearized drop of the cost S from freeing it. The
thesis' B is an a-priori bound; estimated from the data it is biased, E[B^2] = b^2 +
sigma^2 for a true deviation b, and a parameter freed because its estimate wandered has
a larger error than its sigma says: with the threshold at the noise's mean (s^2, chi-square
with one degree of freedom) a third of the parameters at nominal were freed on noise, and
the freed estimates were worse than the held ones in 85-97 % of those (the identifiability
audit: IRISS theta3 freed in 14 of 40 seeds, coverage of its 1.96 sigma interval 64 %).
So (c) asks for a significant deviation. Then the problem is solved again, from the first
estimate (docs/uncertainty.md, "Re-analysis at the estimate").

Uncertainty and conditioning (rank-revealing covariance, scaled CRB, a prior's
propagated uncertainty): :mod:`calib.covariance`.

Local minimum: see :data:`LOCAL_MINIMUM_P` and :data:`LOCAL_MINIMUM_FACTOR`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from calib.chisquare import chi2_isf, chi2_sf
from calib.covariance import (
    GIMBAL_GROUP,
    SCALED_CRB_WARNING,
    Uncertainty,
    gimbal_lock,
    uncertainty,
    with_prior_uncertainty,
)
from calib.data import Measurements, tool_column_warning, validate
from calib.errors import DataError, InsufficientDataError, ParameterError, RegistrationError
from calib.identifiability import (
    TAU_ZERO,
    TOL_SINGULAR,
    IdentifiabilityReport,
    analyze,
    jacobian_r_factor,
    near_parallel_fixed,
    structural_suggested_fixed,
    with_symmetry_causes,
)
from calib.kinematics import ToolPoses, tool_poses
from calib.metrics import residual_metrics
from calib.model import CalibrationModel, Prediction
from calib.parameters import CT_NAMES, NEGATIVE_C_SIGMAS, PARAMETER_SETS, ParameterLayout, ct_from_transform
from calib.polish import (
    POLISH_STEPS,
    POLISH_TO_SIGMAS,
    SHORT_STEP_SIGMAS,
    fit_scales,
    line_search,
    short_step,
    well_seen,
)
from calib.prior import Prior
from calib.registration import Registration
from calib.robot import MAX_ABS, MAX_ANGLE_RAD, Robot
from calib.robust import (
    MAX_REWEIGHTINGS,
    OUTLIER_K,
    RobustSolve,
    check_loss,
    effective_cost,
    robust_solve,
    robust_variance_factor,
    start_weights,
    threshold,
)
from calib.solvers import IterationLog, SolveResult, SolverOptions, Status
from calib.tilt import ParallelTilt, parallel_pairs, tilt_tests
from calib.uncertainty import CrossValidation, Refit, diagnose, jacobian_sums, json_std, scheme_callables
from calib.validate import file_lines, prediction_outliers, torque_warning

SCHEMES = ("nested", "generic")
# A variance factor S / (N r - n) this far above 1 cannot come from the stated noise.
VARIANCE_FACTOR_WARNING = 100.0
# Below this, with the chi-square test's lower tail under LOCAL_MINIMUM_P, the stated noise is
# too large for the data (sigma overstated by more than sqrt(2), e.g. a unit mistake): large data
# sets alone (vf 0.99 is significant at 6e5 dof) do not warn.
VARIANCE_FACTOR_LOW = 0.5
# Above this, with the chi-square test's upper tail under LOCAL_MINIMUM_P, the data do not fit the
# model at the stated noise (sigma understated by more than sqrt(2), a parameter held off its value,
# an unmodeled error); std's rescaling by the variance factor covers the first only. Between 2 and
# VARIANCE_FACTOR_WARNING nothing had been said: a compliance held at 0 by --fix left vf 35.7,
# chi2_p 0, exit 0 and no warning (the tracker-data audit).
VARIANCE_FACTOR_HIGH = 2.0
JACOBIANS = ("exact", "fd")
MAX_BOOTSTRAP = 10_000
LOCAL_MINIMUM_P = 1e-6
"""Upper-tail level of the chi-square test of the final cost S against N r - n dof."""
EXACT_FIT_FACTOR = 1.0
"""At 0 dof, the cost per equation S / (N r) above which the fit is called a local minimum: a
regular estimate fits as many equations as free parameters exactly, so S is then rounding."""
LOCAL_MINIMUM_FACTOR = 1e4
"""The variance factor s^2 = S / (N r - n) above which a rejected chi-square test is
called a local minimum rather than model error.

With the stated noise S is chi-square with N r - n degrees of freedom, so any real data
set fails the test at p < 1e-6 once its unmodeled errors exceed the noise a little; an
honest fit of real data with model error legitimately has s^2 of 10-100 (residual rms
3-10 times the device noise), and up to ~1e3 for a loosely stated sigma. A local
minimum of the generic scheme from CT = 0 leaves residuals of 0.1 m on a 20 um device:
s^2 ~ 1e7. 1e4 (residual rms 100 times the stated device noise) lies between the two
on a log scale, a factor 100 from each. A run whose stop is a stopping rule and whose
s^2 exceeds both bounds gets ``local_minimum_suspected``, ``converged = False``.
The generic scheme is also flagged when the closed-form registration at its final
kinematic parameters lowers the cost by more than max(1, 1e-6 S): then CT is provably
not at its optimum, whatever the noise.
"""
JOINT_SIGMA_MAX = 1.0
"""Largest accepted encoder noise [rad or m]: the first-order propagation V_e = V_y +
J_x V_x J_x^T (2.10) is meaningless for joint errors of a radian (sin 1 = 0.84)."""


@dataclass(frozen=True)
class CalibrationOptions:
    """What to identify and how.

    Attributes:
        scheme: "nested" or "generic".
        params: "ct", "ct+dh", "ct+dh+c", or None for every parameter the robot defines.
        fix: "auto", "none", or the names held at nominal (a list is taken as a tuple).
        ct_guess: Initial CT parameters for the generic scheme [m, rad]; None uses the
            registration at nominal (6.3.1).
        jacobian: "exact" (analytic) or "fd" (the thesis' forward differences, 2.14).
        solver: Solver options.
        joint_sigma: Encoder noise per joint [rad or m] for V_e in the identifiability
            analysis, or None.
        refree: With ``fix="auto"``, re-analyse identifiability at the first estimate and
            free what only the nominal's symmetry made dependent (module docs).
        loss: "linear" (least squares), "huber", "cauchy" or "soft_l1": a robust loss
            on each pose's whitened residual norm, by IRLS (calib/robust.py).
        bootstrap: Bootstrap replicates over configurations for ``std_bootstrap`` (0: none).
        cv: Folds of the leave-configurations-out cross-validation (0: none, else >= 2).
        seed: Seed of the bootstrap resampling and the fold assignment.
        prior: A previous result (:func:`calib.prior.load_prior`) to start from; with
            ``free``, the parameters not freed are held at its values, not at nominal
            (partial calibration, 7.2), and the sigma of the freed ones includes the
            propagated uncertainty of the held ones (docs/partial-calibration.md).
        free: The only parameters to identify (all others held), or None. With
            ``fix="auto"`` the identifiability analysis may still fix some of them.
    """

    scheme: str = "nested"
    params: str | None = None
    fix: str | tuple[str, ...] = "auto"
    ct_guess: np.ndarray | None = None
    jacobian: str = "exact"
    solver: SolverOptions = field(default_factory=SolverOptions)
    joint_sigma: np.ndarray | None = None
    refree: bool = True
    loss: str = "linear"
    bootstrap: int = 0
    cv: int = 0
    seed: int = 0
    prior: Prior | None = None
    free: tuple[str, ...] | None = None

    def __post_init__(self):
        # A list of names is a tuple of them: calibrate tested isinstance(fix, tuple), so fix=["a2"]
        # was taken as "none" and a2 left free (the API audit).
        if not isinstance(self.fix, str):
            object.__setattr__(self, "fix", _names(self.fix, "fix", 'auto, none or a list of names'))
        if self.free is not None:
            free = _names(self.free, "free", "a list of parameter names, or None")
            if not free:
                raise ParameterError("free: an empty list frees nothing; give the names to identify, or None")
            object.__setattr__(self, "free", free)
        if not isinstance(self.solver, SolverOptions):
            raise ParameterError(f"solver: expected a calib.SolverOptions, got {type(self.solver).__name__}")
        if self.prior is not None and not isinstance(self.prior, Prior):
            raise ParameterError(f"prior: expected a calib.Prior (calib.prior.load_prior) or None, got "
                                 f"{type(self.prior).__name__}")
        if not isinstance(self.refree, (bool, np.bool_)):
            raise ParameterError(f"refree: expected True or False, got {self.refree!r}")
        if self.params is not None and self.params not in PARAMETER_SETS:
            raise ParameterError(f"unknown parameter set {self.params!r}; expected one of {', '.join(PARAMETER_SETS)} "
                                 "or None")
        check_loss(self.loss)
        for key in ("bootstrap", "cv", "seed"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ParameterError(f"{key}: expected a non-negative integer, got {value!r}")
        if self.bootstrap == 1 or self.cv == 1:
            raise ParameterError("bootstrap and cv need at least 2 (replicates, folds), or 0 for none")
        if self.bootstrap > MAX_BOOTSTRAP:  # 1e8 started and would have run for days (the CSV audit)
            raise ParameterError(f"bootstrap: {self.bootstrap} replicates; expected at most {MAX_BOOTSTRAP} (a std "
                                 "from K replicates is 1/sqrt(2K) uncertain: 0.7 % at 10000)")
        if self.scheme not in SCHEMES:
            raise ParameterError(f"unknown scheme '{self.scheme}'; expected one of {', '.join(SCHEMES)}")
        if self.jacobian not in JACOBIANS:
            raise ParameterError(f"unknown jacobian '{self.jacobian}'; expected one of {', '.join(JACOBIANS)}")
        if isinstance(self.fix, str) and self.fix not in ("auto", "none"):
            raise ParameterError(f"unknown fix mode '{self.fix}'; expected auto, none or a list of names")
        if self.free is not None and not isinstance(self.fix, str):
            both = [n for n in self.free if n in self.fix]
            if both:
                raise ParameterError(f"{both[0]} is both freed (--free) and fixed (--fix): give it once")
        if self.ct_guess is not None:
            try:
                ct = np.array(self.ct_guess, dtype=float)  # a copy: checked here, then used as checked
            except (TypeError, ValueError):
                raise ParameterError(f"ct_guess: expected 6 numbers X,Y,Z,R1,R2,R3 [m, rad], got {self.ct_guess!r}") \
                    from None
            if ct.shape != (6,) or not np.isfinite(ct).all():
                raise ParameterError("ct_guess: expected 6 finite numbers X,Y,Z,R1,R2,R3 [m, rad]")
            if np.abs(ct[:3]).max() > MAX_ABS or np.abs(ct[3:]).max() > MAX_ANGLE_RAD:
                raise ParameterError(f"ct_guess: {', '.join(f'{v:g}' for v in ct)} is not a plausible CT (|X,Y,Z| <= "
                                     f"{MAX_ABS:g} m, |R1,R2,R3| <= 2 pi rad)")
            ct.setflags(write=False)
            object.__setattr__(self, "ct_guess", ct)


def _names(value, key: str, expected: str) -> tuple[str, ...]:
    """A sequence of parameter names as a tuple (their existence is checked against the robot later).

    Raises:
        ParameterError: a bare string, or not a sequence of strings.
    """
    if isinstance(value, str) or not isinstance(value, (list, tuple)) or not all(isinstance(n, str) for n in value):
        raise ParameterError(f"{key}: expected {expected}, got {value!r}")
    return tuple(value)


def check_joint_sigma(joint_sigma, robot: Robot) -> np.ndarray | None:
    """Validate an encoder-noise vector for :func:`calib.identifiability.analyze`.

    Args:
        joint_sigma: One noise value per joint [rad or m], or None.
        robot: The robot (number and kinds of joints).

    Returns:
        The values as a float array of shape (h,), or None.

    Raises:
        ParameterError: wrong length, or a value that is not finite, negative, or above
            :data:`JOINT_SIGMA_MAX`.
    """
    if joint_sigma is None:
        return None
    try:
        values = np.asarray(joint_sigma, dtype=float).reshape(-1)
    except (TypeError, ValueError):  # "abc": numpy's ValueError escaped the documented errors (the API audit)
        raise ParameterError(f"joint sigma: expected numbers, one per joint [rad or m], got {joint_sigma!r}") from None
    h = robot.n_joints
    if values.size != h:
        raise ParameterError(f"joint sigma: expected {h} values (one per joint), got {values.size}")
    for i, v in enumerate(values, start=1):
        unit = "m" if robot.joints[i - 1].kind == "prismatic" else "rad"
        if not (math.isfinite(v) and 0.0 <= v <= JOINT_SIGMA_MAX):
            raise ParameterError(
                f"joint sigma of joint {i}: expected a finite value in [0, {JOINT_SIGMA_MAX:g}] {unit}, got {v:g}"
            )
    return values


def _finite_or_none(value):
    """JSON has no inf/NaN: map them to null."""
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_none(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


@dataclass(frozen=True)
class CalibrationResult:
    """Outcome of :func:`calibrate` (serialized as ``result.json``).

    Attributes:
        code: Machine-readable status; ``.value`` is JSON's ``status``.
        status: The same for people, with details (what the CLI prints).
        std, std_apriori: 1-sigma per free parameter [SI]; ``inf`` (JSON null) for a
            parameter the data cannot determine (in the null space of J).
        conditioning: ``scaled_crb_max`` (largest finite scaled CRB, 3.39),
            ``scaled_crb_worst`` (its parameter), ``condition_number`` of J_s (inf if
            singular), ``unidentifiable`` (names with infinite sigma), ``groups``.
        identifiability: The analysis at nominal behind ``fix="auto"``.
        structural_fixed, near_parallel_fixed: What ``fix="auto"`` holds by the robot's
            structure alone and for near-parallel pairs (the JSON's ``identifiability`` has
            them, as ``fkcal identifiability`` does).
        identifiability_at_estimate: The re-analysis at the first estimate, or None.
        refreed: Parameters the re-analysis freed (solved a second time).
        iterations: Solver iterations (of the last solve); 0 when the solver had nothing
            to iterate on (CT alone in the nested scheme: closed form).
        n_iterated: Number of parameters the solver iterated on (nested: the kinematic ones).
        tools: The robot file's tools (name, T_flange_tool) the data were measured with,
            for export's check that a robot file is the one calibrated from.
        covariance_with_held: With held-at-prior parameters: (freed then held names, their
            joint covariance) (:class:`calib.covariance.HeldUncertainty`), for a later
            partial calibration from this result.
        parallel_tilt: The score test of each parallel pair's tilt across its common normal,
            which DH cannot represent (:mod:`calib.tilt`); a significant one is also a warning.
        validation_outliers: File lines of the validation rows that stand out from the
            prediction (:func:`calib.validate.prediction_outliers`); also a warning.
        joint_kinds: The robot file's joint kinds, joint by joint, for a later ``--prior`` or
            export's check that a robot file is the one calibrated from.
    """

    scheme: str
    measurement: str
    code: Status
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
    structural_fixed: tuple[str, ...] = ()
    near_parallel_fixed: tuple[str, ...] = ()
    warnings: tuple[str, ...] = ()
    std_sandwich: dict[str, float] = field(default_factory=dict)
    prior_source: str | None = None
    held_at_prior: tuple[str, ...] = ()
    std_conditional: dict[str, float] = field(default_factory=dict)
    parallel_tilt: tuple[ParallelTilt, ...] = ()
    covariance_with_held: tuple[tuple[str, ...], np.ndarray] | None = None
    std_bootstrap: dict[str, float] | None = None
    cross_validation: CrossValidation | None = None
    rows: tuple[dict, ...] = ()
    outliers: tuple[int, ...] = ()
    validation_outliers: tuple[int, ...] = ()
    loss: str = "linear"
    conditioning: dict = field(default_factory=dict)
    identifiability_at_estimate: IdentifiabilityReport | None = None
    refreed: tuple[str, ...] = ()
    n_iterated: int = 0
    tools: tuple[tuple[str, np.ndarray], ...] = ()
    joint_kinds: tuple[str, ...] = ()
    chi2_p: float = float("nan")

    @property
    def converged(self) -> bool:
        """A stopping rule was met and no local minimum is suspected (from :attr:`code`)."""
        return self.code.converged

    @property
    def n_free(self) -> int:
        """Number of estimated parameters (CT included, also when solved in closed form)."""
        return len(self.free)

    @property
    def params(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.beta, strict=True)}

    def to_json(self) -> dict:
        out = {
            "scheme": self.scheme,
            "measurement": self.measurement,
            "converged": self.converged,
            "status": self.code.value,
            "status_message": self.status,
            "iterations": self.iterations,
            "n_free": self.n_free,
            "n_iterated": self.n_iterated,
            "time_s": self.time_s,
            "jacobian_time_s": self.jacobian_time_s,
            "params": self.params,
            "nominal": {n: float(v) for n, v in zip(self.names, self.nominal, strict=True)},
            "tools": [{"name": name, "T_flange_tool": T.tolist()} for name, T in self.tools],
            "joint_kinds": list(self.joint_kinds) or None,
            "fixed": list(self.fixed),
            "free": list(self.free),
            "std": self.std,
            "std_apriori": self.std_apriori,
            "variance_factor": self.variance_factor,
            "chi2_p": self.chi2_p,
            "conditioning": self.conditioning,
            "covariance": self.covariance.tolist(),
            "T_cmm_base": self.T_cmm_base.tolist(),
            "residuals": self.residuals,
            "initial_cost": self.solve.initial_cost,
            "final_cost": self.solve.cost,
            "history": [h.to_json() for h in self.solve.history],
            "identifiability": None if self.identifiability is None else {
                **self.identifiability.to_json(), "structural_fixed": list(self.structural_fixed),
                "near_parallel_fixed": list(self.near_parallel_fixed)},
            "identifiability_at_estimate": None
            if self.identifiability_at_estimate is None
            else self.identifiability_at_estimate.to_json(),
            "refreed": list(self.refreed),
            "warnings": list(self.warnings),
            "loss": self.loss,
            "std_sandwich": json_std(self.std_sandwich),
            "std_bootstrap": json_std(self.std_bootstrap),
            "cross_validation": None if self.cross_validation is None else self.cross_validation.to_json(),
            "rows": list(self.rows),
            "outliers": list(self.outliers),
            "validation_outliers": list(self.validation_outliers),
            "prior": self.prior_source,
            "held_at_prior": list(self.held_at_prior),
            "std_conditional": self.std_conditional or None,
            "parallel_tilt": [t.to_json() for t in self.parallel_tilt],
            "covariance_with_held": None if self.covariance_with_held is None else {
                "names": list(self.covariance_with_held[0]), "matrix": self.covariance_with_held[1].tolist()},
        }
        return _finite_or_none(out)


VALIDATION_MOVED_FACTOR = 20.0
"""Validation rms this many times the calibration's (real cells: 1.3-3) points at a device
that moved between the two data sets, not at the model."""


UNIT_SPREAD_RATIO = 10.0
"""Measured points spreading this many times wider (or narrower) about their centroid than the
model puts them: no geometry error does that (a rigid CT keeps the spread); a unit mistake
does (mm read as m: 1000)."""


SPREAD_ROWS = 4096
"""Rows the spread check looks at, evenly spaced through the file: a spread is a mean, and a
factor of 10 needs no more (the whole of 200,000 rows cost 0.55 s of forward kinematics)."""


def spread_warning(robot: Robot, data: Measurements, nominal_poses: ToolPoses | None = None) -> str | None:
    """A warning when the measured points' spread is off the nominal model's by a unit-like factor, else None.

    Args:
        robot: The robot file's model.
        data: The measurements.
        nominal_poses: The nominal model's tool poses of every row, if the caller has them
            (then every row is used); else :data:`SPREAD_ROWS` rows are evaluated.
    """
    if nominal_poses is not None:
        p_model, p = nominal_poses.p, data.p
    else:
        rows = np.unique(np.linspace(0, data.n_poses - 1, min(data.n_poses, SPREAD_ROWS)).astype(int))
        tau = None if data.tau is None else data.tau[rows]
        beta_kin = ParameterLayout.for_robot(robot).nominal_kinematic(robot)
        p_model, p = tool_poses(robot, beta_kin, data.q[rows], tau, data.tool[rows]).p, data.p[rows]
    model = float(np.sqrt(np.mean(np.sum((p_model - p_model.mean(axis=0)) ** 2, axis=1))))
    measured = float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1))))
    if not (model > 0 and measured > 0):
        return None
    ratio = measured / model
    if 1 / UNIT_SPREAD_RATIO < ratio < UNIT_SPREAD_RATIO:
        return None
    return (f"{data.source}: the measured points spread {ratio:.3g} times as wide about their centroid as the robot "
            "file's kinematics put them: a unit mistake? (fkcal reads m; points in mm give 1000)")


def initial_parameters(model: CalibrationModel, nominal_poses: ToolPoses | None = None) -> np.ndarray:
    """Nominal kinematics with CT from the registration at nominal (6.1, 6.3.1).

    Args:
        model: The calibration model.
        nominal_poses: ``model.poses`` of the nominal kinematics, if the caller has them.
    """
    beta_kin = model.layout.nominal_kinematic(model.robot)
    reg = model.register(beta_kin, nominal_poses)
    return np.concatenate([beta_kin, ct_from_transform(reg.T_cmm_base, model.robot.measurement.euler)])


def _robust_start(model: CalibrationModel, start: np.ndarray) -> np.ndarray:
    """The generic scheme's start under a robust loss: CT from the registration at the start's
    kinematics with the weights of :func:`calib.robust.start_weights`. The unweighted registration
    at nominal is dragged metres by a 1 km blunder, and the first solve's weights, at that start's
    own scale, then hardly set the blunder aside (exit 3 on the AR-607 bench with one such row, and a
    wrong branch with exit 0 on a random PZ arm: the regression hunt of 2026-12-25).

    Args:
        model: The calibration model.
        start: The start, full vector [SI]: kinematics and the registration at nominal.

    Returns:
        The start with the weighted registration's CT, or ``start`` itself where every pose lies
        within the start's threshold (least squares' registration, as before).
    """
    n_kin, euler = model.n_kin, model.robot.measurement.euler

    def registered(w: np.ndarray) -> np.ndarray:
        out = start.copy()
        reg = CalibrationModel(model.robot, model.data, w, check=False).register(start[:n_kin])
        out[n_kin:] = ct_from_transform(reg.T_cmm_base, euler)
        return out

    r0 = model.residual(start)
    r_eff = model.robot.measurement.effective_dimension
    w = start_weights(r0, r0.size // model.data.n_poses, r_eff, threshold(r_eff),
                      lambda w: model.residual(registered(w)))
    return start if np.all(w == 1.0) else registered(w)


def _check_free_in_set(layout: ParameterLayout, options: CalibrationOptions) -> None:
    """Raise if ``free`` names a parameter that ``params`` holds (it was dropped silently: free a2,
    C2 with ct+dh left C2 fixed, the CSV audit)."""
    layout.indices(options.free)  # validates names
    held = set(layout.parameter_set_fixed(options.params)) if options.params else set()
    outside = [n for n in options.free or () if n in held]
    if outside:
        wider = "ct+dh" if all(layout.kinds[layout.index[n]] != "compliance" for n in outside) else "ct+dh+c"
        raise ParameterError(f"free: {', '.join(outside)} not in the parameter set {options.params!r}, which holds "
                             f"{'them' if len(outside) > 1 else 'it'} at nominal: use params {wider!r} (--params), "
                             "or do not free it")


def select_fixed(
    model: CalibrationModel, beta0: np.ndarray, options: CalibrationOptions
) -> tuple[tuple[str, ...], IdentifiabilityReport | None]:
    """The parameters held at nominal, and the identifiability report behind ``auto``."""
    layout = model.layout
    fixed = list(layout.parameter_set_fixed(options.params) if options.params else ())
    if options.free is not None:
        layout.indices(options.free)  # validates names
        fixed += [n for n in layout.names if n not in options.free and n not in fixed]
    report = None
    if isinstance(options.fix, tuple):
        layout.indices(options.fix)  # validates names
        fixed += [n for n in options.fix if n not in fixed]
    elif options.fix == "auto":
        free = [n for n in layout.names if n not in fixed]
        joint_sigma = check_joint_sigma(options.joint_sigma, model.robot)
        report = analyze(model, beta0, free, joint_sigma=joint_sigma)
        fixed += [n for n in report.suggested_fixed if n not in fixed]
        if options.free is not None:
            # What the structure leaves unidentifiable at nominal stays at the prior: at a calibrated
            # prior, axes parallel by design are a little apart, and the analysis there holds another
            # member of their group (IRISS links 3-4: theta4, the weak lever, where the structure holds
            # d4 too; d4 free left d3 0.27 mm uncertain against 0.03 mm).
            fixed += [n for n in structural_suggested_fixed(model, free) if n not in fixed]
            # A partial calibration frees whole links; a parameter that the held ones make
            # nearly dependent (scaled CRB above the warning level) stays at the prior too.
            while True:
                rest = [n for n in layout.names if n not in fixed]
                if not rest:
                    break
                crb = analyze(model, beta0, rest, joint_sigma=joint_sigma).scaled_crb
                worst = max(rest, key=lambda n: crb.get(n, 0.0))
                if not crb.get(worst, 0.0) > SCALED_CRB_WARNING:
                    break
                fixed.append(worst)
    return tuple(n for n in layout.names if n in fixed), report


@dataclass(frozen=True)
class _Solved:
    beta: np.ndarray
    sol: SolveResult
    n_iterated: int
    robust: RobustSolve
    poses: ToolPoses | None = None  # model.poses(beta_kin, twists=True, frames) if the solver has them


def _within_half_a_turn(layout: ParameterLayout, beta: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``beta`` with each DH, EDH or Hayati angle that ended more than half a turn from
    ``reference``'s, and each CT angle the solve moved that ended beyond +-pi, moved back by whole
    turns: the same kinematics,
    where a fit that ended a turn away had printed "theta5 deviation 359.9291 deg" and exported
    theta = 6.28 (the robust-loss audit). The others are returned bit for bit.

    Args:
        layout: The parameter layout.
        beta: The estimate, full vector [SI].
        reference: The start, full vector [SI].
    """
    kinds = np.array(layout.kinds)
    # A CT angle held at its start (a prior's, past pi) stays as held.
    moved_ct = (kinds == "ct_angle") & (beta != reference)
    away = np.where(kinds == "angle", beta - reference, np.where(moved_ct, beta, 0.0))
    turns = np.round(away / (2 * math.pi))
    return beta - 2 * math.pi * turns if np.any(turns) else beta


def _solve_once(
    model: CalibrationModel, start: np.ndarray, free_idx: np.ndarray, options: CalibrationOptions, spec: Refit,
    frames: tuple[int, ...] = (),
) -> _Solved:
    """One solve (:func:`_solve_in_turn`), its angles within half a turn of the start's
    (:func:`_within_half_a_turn`)."""
    solved = _solve_in_turn(model, start, free_idx, options, spec, frames)
    beta = _within_half_a_turn(model.layout, solved.beta, start)
    if beta is solved.beta:
        return solved
    return replace(solved, beta=beta, poses=None)  # the poses are recomputed at the turned angles


def _solve_in_turn(
    model: CalibrationModel, start: np.ndarray, free_idx: np.ndarray, options: CalibrationOptions, spec: Refit,
    frames: tuple[int, ...] = (),
) -> _Solved:
    """One solve of the selected scheme from the full vector ``start`` (fixed entries kept),
    with the robust loss by IRLS when one is asked for (calib/robust.py); ``frames``: the DH
    frames the statistics want with the poses at the solution (kept from the nested solver's
    last evaluation when it was there)."""
    data, r_eff = model.data, model.robot.measurement.effective_dimension
    if options.scheme == "generic":
        x0 = start[free_idx]
        assemble = model.layout.embed(start, free_idx)
        fun = lambda x: model.residual(assemble(x))  # noqa: E731
        if options.jacobian == "exact":
            fun_jac = lambda x: model.jacobian(assemble(x), free_idx)  # noqa: E731
        else:
            fun_jac = lambda x: _fd(model, fun, x)  # noqa: E731
        robust = robust_solve(fun, fun_jac, x0, options.solver, options.jacobian == "exact", options.loss,
                              data.n_poses, r_eff)
        return _Solved(assemble(robust.solve.x), robust.solve, int(free_idx.size), robust)
    kin_free = free_idx[free_idx < model.n_kin]
    beta_kin0 = start[: model.n_kin]
    assemble_kin = model.layout.embed(beta_kin0, kin_free)
    fun = lambda x: model.reduced_residual(assemble_kin(x))  # noqa: E731
    reduced = _ReducedJacobian(model, assemble_kin, kin_free, frames)
    fun_jac = reduced if options.jacobian == "exact" else lambda x: _fd(model, fun, x)
    reweighted = lambda w: scheme_callables(spec, data, beta_kin0, kin_free, w)  # noqa: E731
    robust = robust_solve(fun, fun_jac, beta_kin0[kin_free], options.solver, options.jacobian == "exact",
                          options.loss, data.n_poses, r_eff, reweighted)
    sol = robust.solve
    if kin_free.size == 0:
        # One true statement: the CT parameters are free, but solved in closed form.
        n_ct = int(np.sum(free_idx >= model.n_kin))
        sol = replace(
            sol,
            status=f"no kinematic parameters free: the {n_ct} CT parameters are solved in closed form "
            "by the registration (5.42)",
        )
    beta = start.copy()
    beta[: model.n_kin] = assemble_kin(sol.x)
    # The solver's last evaluation is at its solution when it stops on an accepted step; with
    # reweightings the last solves ran on a weighted model, whose registration is another.
    reg = reduced.registration_at(beta[: model.n_kin]) if robust.pose_weights is None else None
    if reg is None:
        weighted = model if robust.pose_weights is None else CalibrationModel(model.robot, data, robust.pose_weights)
        reg = weighted.register(beta[: model.n_kin])
    beta[model.n_kin :] = ct_from_transform(reg.T_cmm_base, model.robot.measurement.euler)
    return _Solved(beta, sol, int(kin_free.size), robust, reduced.poses_at(beta[: model.n_kin]))


class _ReducedJacobian:
    """x -> (r, J) of the nested scheme that keeps the registration and poses of its last evaluation.

    Args:
        model: The (unweighted) measurement model.
        assemble_kin: x -> the kinematic vector with x at the free positions.
        kin_free: Indices of x in the kinematic vector.
        frames: DH frames the poses also carry (the statistics' tilt test reuses the last ones).
    """

    def __init__(
        self, model: CalibrationModel, assemble_kin: Callable[[np.ndarray], np.ndarray], kin_free: np.ndarray,
        frames: tuple[int, ...] = (),
    ):
        self._model, self._assemble_kin, self._kin_free, self._frames = model, assemble_kin, kin_free, frames
        self._last: tuple[bytes, Registration, ToolPoses | None] | None = None

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        beta_kin = self._assemble_kin(x)
        # With one block the chain walk with twists serves J and, at the solution, the statistics.
        poses = None
        if len(self._model.chunks()) == 1:
            poses = self._model.poses(beta_kin, twists=True, frames=self._frames)
        r, J, reg = self._model.reduced_jacobian(beta_kin, self._kin_free, poses)
        self._last = (beta_kin.tobytes(), reg, poses)
        return r, J

    def registration_at(self, beta_kin: np.ndarray) -> Registration | None:
        """The registration of the last evaluation if it was at exactly (bitwise) ``beta_kin``, else None."""
        if self._last is None or self._last[0] != beta_kin.tobytes():
            return None
        return self._last[1]

    def poses_at(self, beta_kin: np.ndarray) -> ToolPoses | None:
        """The poses (with twists and the frames) of the last evaluation if it was at exactly ``beta_kin``."""
        if self._last is None or self._last[0] != beta_kin.tobytes():
            return None
        return self._last[2]


FAR_LENGTH_M = 0.05  # a calibration moves lengths by mm: this far from nominal is a wrong nominal or another branch
FAR_ANGLE_RAD = 0.3  # ~17 deg, likewise for angles (wrapped to +-pi)


def _far_from_nominal(layout: ParameterLayout, beta: np.ndarray, nominal: np.ndarray, free: tuple[str, ...]) -> str:
    """A warning naming free DH parameters estimated far from the robot file's nominal, or "".

    Several DH values give the same kinematics (alpha + pi with a -> -a and theta +- pi, for one):
    a fit can end on such a branch with a sound validation, and a2 -599.5 mm or alpha1 +180 deg is
    then written into the calibrated robot without a word (the honesty audit)."""
    far = []
    for name in free:
        k = layout.index[name]
        kind = layout.kinds[k]
        if kind not in ("length", "angle"):
            continue
        d = float(beta[k] - nominal[k])
        if kind == "angle":
            d = math.remainder(d, 2 * math.pi)
        if abs(d) > (FAR_LENGTH_M if kind == "length" else FAR_ANGLE_RAD):
            far.append(f"{name} {d * 1e3:+.1f} mm" if kind == "length" else f"{name} {math.degrees(d):+.1f} deg")
    if not far:
        return ""
    return (f"estimated far from the robot file's nominal: {', '.join(far[:6])}{' ...' if len(far) > 6 else ''}; "
            "a calibration moves DH values by millimetres and tenths of a degree, so the nominal is wrong there or "
            "the fit took an equivalent DH branch (alpha + 180 deg with a -> -a, theta +- 180 deg): check the robot "
            "file, or start from a better one")


ROBUST_SCALE_MIN = 4.0
"""Under a robust loss, a data scale (median pose residual) above this variance factor, the noise twice
the stated sigma or more, and above the M-estimator's, sizes std instead (the M-estimator's understates
a noise its threshold was not set for). At the stated noise the median scale is ~1 (its sampling error
~12 % at 100 poses), so it does not act on data that fit the noise model, blunders or not."""

NOISE_RATIO_WARNING = 4.0
"""Position and direction rows' variance factors further apart than this (the stated sigma_p /
sigma_z off by 2) are a warning; F(75, 75) exceeds 2.3 once in 10^4 by chance."""


def _noise_ratio_warning(r: np.ndarray, n_poses: int, robot: Robot, variance_factor: float,
                         weights: np.ndarray | None = None) -> str:
    """A warning when the position rows and the direction rows fit the stated noise differently, or "".

    One variance factor scales std; with sigma_z stated 3 times too large the direction-borne
    parameters' std came out 2.2 times too large (coverage 0.83 at 2 sigma), with no word of it
    (the uncertainty audit of 2026-12-24). Each kind's factor is its residual sum over its
    equations (3 per pose for positions, N r - 3 N for directions; the parameters' share of the
    degrees of freedom is not split, which the bound's margin covers). Under a robust loss
    (``weights`` given) each kind's factor is its median pose's (a pose's position rows are
    chi-square with 3 degrees of freedom, its direction rows with r - 3), so blunders do not speak
    for the noise: weighted sums still carried them (Huber, 5 rows 2 mm off: 16.8 against 0.80,
    a false warning: the review audit); it was given under the linear loss only (the robust-loss
    audit: Huber's std 1.5 times off, unsaid).
    """
    m = robot.measurement
    r_eff = m.effective_dimension
    nd = r.size // n_poses // 3 - 1
    if nd == 0 or n_poses * min(3, r_eff - 3) < 20:
        return ""
    rows = r.reshape(n_poses, 1 + nd, 3)
    if weights is None:
        vf_p = float(np.sum(rows[:, 0] ** 2)) / (3 * n_poses)
        vf_z = float(np.sum(rows[:, 1:] ** 2)) / ((r_eff - 3) * n_poses)
    else:  # the median pose of each kind: a Huber-weighted blunder still adds k |r| to a weighted sum
        vf_p = float(np.median(np.sum(rows[:, 0] ** 2, axis=1))) / chi2_isf(0.5, 3)
        vf_z = float(np.median(np.sum(rows[:, 1:] ** 2, axis=(1, 2)))) / chi2_isf(0.5, r_eff - 3)
    if not (vf_p > 0 and vf_z > 0) or max(vf_p, vf_z) / min(vf_p, vf_z) <= NOISE_RATIO_WARNING:
        return ""
    ratio = max(vf_p, vf_z) / min(vf_p, vf_z)
    return (f"the position rows fit the stated noise with variance factor {vf_p:.3g}, the direction rows with "
            f"{vf_z:.3g}: sigma_p and sigma_z (stated {m.sigma_p:.3g} m, {m.sigma_z:.3g} rad) are not in the data's "
            "ratio, or the model's error shows in one kind; std is scaled by one factor "
            f"({variance_factor:.3g}), so a parameter the other kind determines has a std off by up to "
            f"sqrt({ratio:.3g}) = {math.sqrt(ratio):.3g} times (std_sandwich does not assume the ratio); the fit's "
            "weighting w = sigma_p / sigma_z is the stated one")


def _irls_move(robust: RobustSolve, free_idx: np.ndarray, scheme: str, model: CalibrationModel,
               unc: Uncertainty) -> tuple[float, str]:
    """How far weights that did not settle leave a well-seen parameter from where the reweighting
    heads, in its reported sigma, and its name (0 and "" when there is nothing to measure).

    The moves of successive reweightings shrink by a rate rho (the last over the one before, in
    sigma): the remaining distance of a geometric tail is last rho / (1 - rho); a rate of one or
    more (weights flipping between two sets) leaves the last move as the estimate's uncertainty.
    """
    if robust.last_move is None or robust.previous_move is None or not robust.last_move.size:
        return 0.0, ""
    solver_idx = free_idx if scheme == "generic" else free_idx[free_idx < model.n_kin]
    names = [model.layout.names[i] for i in solver_idx]
    sig = np.array([unc.std.get(n, math.inf) for n in names])
    seen = well_seen(names, unc.std, unc.scaled_crb)
    if not seen.any():
        return 0.0, ""
    last = np.abs(robust.last_move[seen]) / sig[seen]
    before = float(np.max(np.abs(robust.previous_move[seen]) / sig[seen]))
    rho = float(last.max()) / before if before > 0 else math.inf
    tail = last * (rho / (1.0 - rho) if rho < 1.0 else 1.0)
    k = int(np.argmax(tail))
    return float(tail[k]), [n for n, s in zip(names, seen, strict=True) if s][k]


def _bootstrap_of_the_barely_seen(
    std_bootstrap: dict[str, float], scaled_crb: dict[str, float]
) -> tuple[dict[str, float], list[str]]:
    """std_bootstrap with the barely seen parameters' (scaled CRB above the warning level) set to
    inf (JSON null), and their names: a nearly dependent pair (d2, d3 of axes 0.2 mrad from
    parallel, std 101 m) had std_bootstrap 9.3e-6 m, each replicate left where it started by LM's
    damping (the CSV audit of 2026-12-24)."""
    barely = [n for n, s in std_bootstrap.items()
              if math.isfinite(s) and scaled_crb.get(n, math.inf) > SCALED_CRB_WARNING]
    return {n: math.inf if n in barely else s for n, s in std_bootstrap.items()}, barely


def _negative_compliance(
    layout: ParameterLayout, beta: np.ndarray, std: dict[str, float], free: tuple[str, ...]
) -> str:
    """A warning for compliances far below zero: a joint does not stiffen under load, the torques'
    sign is the other convention's (the CSV audit: tau negated gave C2 = -2.0e-5, 2237 sigma, exit 0,
    and the export then advised dropping a real 8 mrad deflection), or ""."""
    bad = []
    for name in free:
        if layout.kinds[layout.index[name]] == "compliance":
            value, s = float(beta[layout.index[name]]), std.get(name, math.inf)
            if math.isfinite(s) and s > 0 and value < -NEGATIVE_C_SIGMAS * s:
                bad.append(f"{name} = {value:.3g} rad/(N m) ({-value / s:.3g} sigma)")
    if not bad:
        return ""
    return (f"negative compliance far beyond its noise: {', '.join(bad)}; a joint does not stiffen under load, so "
            "the torques probably have the opposite sign to fkcal's (tau = -qfrc_bias: the torque the joint holds "
            "against gravity and the payload, C > 0 for a joint that yields, 5.17; a controller's motor torque or "
            "a gravity torque has the other sign): negate the tau columns and recalibrate")


AXES_REVERSED_FACTOR = 10.0
"""PZ data whose tool axes fit the nominal model this many times better negated are warned of."""


def _reversed_axes(model: CalibrationModel, beta_kin: np.ndarray) -> str:
    """A warning when PZ tool axes fit the nominal model far better negated, or "".

    A device that reports the tool axis the other way (out of the tool, not into it) cannot be
    absorbed by the CT (negating every axis is no rotation): IRISS's data with every axis negated
    ended "converged" at a variance factor of 508, while a fit at 1.1 exists (audit H). At nominal
    the nested scheme's residual (closed-form registration) of both readings tells them apart
    (the true one fitted 40 times better).
    """
    data = model.data
    if data.directions.shape[1] != 1:
        return ""
    negated = CalibrationModel(model.robot, replace(data, directions=-data.directions), check=False)
    try:
        costs = [float(r @ r) for r in (m.reduced_residual(beta_kin) for m in (model, negated))]
    except RegistrationError:
        return ""
    if costs[1] * AXES_REVERSED_FACTOR >= costs[0]:
        return ""
    return (f"the measured tool axes (zx, zy, zz) fit the nominal model {costs[0] / costs[1]:.3g} times better "
            "negated: does the device report the tool axis the other way (out of the tool rather than along the "
            "robot file's tool z)? Negate the zx, zy, zz columns and recalibrate")


CHI2_REASON = "the final cost is implausible for the stated noise"


def _local_minimum(
    model: CalibrationModel, solved: _Solved, dof: int, scheme: str, free: tuple[str, ...] = (),
    loss: str = "linear", cost: float | None = None, net_residual: np.ndarray | None = None,
) -> tuple[bool, float, str]:
    """The local-minimum test (module docs): (suspected, chi-square p, reason). ``cost`` replaces
    the solver's, and ``net_residual`` (shape (m,)) the residual at the estimate in the median-pose test
    under a robust loss, where the residuals' covariance is not the noise's alone (parameters held at an
    uncertain prior: :func:`calib.covariance.held_cost`).

    Under a robust loss the solver's cost is the weighted one, which grows only linearly
    (Huber) or logarithmically (Cauchy) with the residuals and almost never exceeds the
    chi-square limit: a CT guess 2 rad off then ended "converged" 58 mm from the truth (the
    honesty audit). There the median pose's residual at the estimate decides
    (:func:`robust_variance_factor`, unmoved by up to half the poses being outliers), and the
    registration test compares costs with the final IRLS weights (docs/uncertainty.md).
    """
    S_fit = solved.sol.cost  # the registration test below compares r^T r with r^T r
    S = S_fit if cost is None or not math.isfinite(cost) else cost
    p = chi2_sf(S, dof) if dof > 0 and math.isfinite(S) else float("nan")  # a diverged solve has S = inf
    if not solved.sol.converged:
        return False, p, ""
    if loss == "linear":
        m = model.data.n_poses * model.robot.measurement.effective_dimension
        if dof == 0 and math.isfinite(S) and S / m > EXACT_FIT_FACTOR:
            # As many equations as free parameters: a regular estimate fits them exactly (the noise
            # too), so a cost above the noise is a point the solver could not leave (audit H: 1.24 mm
            # rms on a 0.02 mm tracker from a wrong nominal, "converged").
            return True, p, (
                f"0 degrees of freedom, where a regular estimate fits the data exactly, yet the residual is "
                f"{math.sqrt(S / m):.3g} times the stated noise (cost {S:.3g} over {m} equations)"
            )
        if dof > 0 and p < LOCAL_MINIMUM_P and S / dof > LOCAL_MINIMUM_FACTOR:
            return True, p, (
                f"{CHI2_REASON}: variance factor {S / dof:.3g} > {LOCAL_MINIMUM_FACTOR:g} and chi-square p = {p:.2g} "
                f"< {LOCAL_MINIMUM_P:g} ({dof} dof)"
            )
    else:
        # At the estimate's own CT (the nested scheme's weighted registration): an unweighted one at the
        # final kinematics is pulled by the outliers the loss set aside (20-40 % outliers flagged good fits).
        r_est = model.residual(solved.beta)
        block = r_est.size // model.data.n_poses
        # The median pose net of the held errors' misfit; the registration test below compares the fit's own
        # residual with a registration's, both with that misfit (the net one had hidden a CT off its optimum).
        vf = robust_variance_factor(r_est if net_residual is None else net_residual, block,
                                    model.robot.measurement.effective_dimension)
        if vf > LOCAL_MINIMUM_FACTOR:
            return True, p, (
                f"the median pose's residual is {math.sqrt(vf):.3g} times the stated noise (variance factor {vf:.3g} "
                f"> {LOCAL_MINIMUM_FACTOR:g}): not the {loss} loss's outliers, the fit itself"
            )
    if scheme == "generic" and all(n in free for n in model.layout.names[model.layout.ct]):
        # Only when CT is free: a CT held at a prior's value is not meant to be optimal here. Under a
        # robust loss both costs are the IRLS-weighted ones, sum_i w_i ||r_i||^2, with the registration
        # that minimizes that sum (pose weights enter a model's registration only, not its residuals).
        S = S_fit
        if loss == "linear":
            r = model.reduced_residual(solved.beta[: model.n_kin])
        else:
            sw = np.repeat(np.sqrt(solved.robust.weights), block)
            S = float(np.sum((sw * r_est) ** 2))
            weighted = CalibrationModel(model.robot, model.data, solved.robust.weights, check=False)
            r = sw * weighted.reduced_residual(solved.beta[: model.n_kin])
        S_reg = float(r @ r)
        if S - S_reg > max(1.0, 1e-6 * S):
            return True, p, (
                f"the registration at the final kinematic parameters lowers the cost from {S:.6g} to {S_reg:.6g}: "
                "CT is not at its optimum"
            )
    return False, p, ""


def _polished(
    model: CalibrationModel, solved: _Solved, free_idx: np.ndarray, step: np.ndarray, scheme: str, least: float,
) -> _Solved | None:
    """The estimate moved by :func:`calib.polish.line_search` (one history entry), or None."""
    moved = line_search(model, solved.beta, free_idx, step, solved.robust.weights, solved.robust.pose_weights,
                        scheme, least)
    if moved is None:
        return None
    beta, cost, t = moved
    sol = solved.sol
    log = IterationLog(cost, 0.0, float(t * np.linalg.norm(step)), sol.time_s, True)
    return replace(solved, beta=beta, poses=None, sol=replace(sol, cost=cost, iterations=sol.iterations + 1,
                                                              history=(*sol.history, log)))


def _linear_deviation(J: np.ndarray, r: np.ndarray, cols: list[int], cand: int) -> tuple[float, float]:
    """Gauss-Newton deviation of column ``cand`` when freed next to ``cols``, and the cost drop.

    Only inner products of the columns of [J, r] enter, so J and r may be the columns of the R
    factor of [J, r] (shapes (k, n) and (k,)) as well as the whitened Jacobian and residual.

    Returns (delta [SI], linearized drop of S).
    """
    j2 = J[:, cand]
    if cols:
        Q, _ = np.linalg.qr(J[:, cols])
        j2 = j2 - Q @ (Q.T @ j2)
    nn = float(j2 @ j2)
    if nn <= 0.0:
        return 0.0, 0.0
    delta = float(j2 @ r) / nn
    return delta, delta**2 * nn


REFREE_CHI2 = 6.635
"""A parameter fixed at nominal by a symmetry is freed again when (3.50)'s value (B / sigma)^2
exceeds this times the variance factor: chi-square's 99 % point at one degree of freedom,
so noise alone frees 1 % of the parameters that sit at nominal, and a true deviation b is
freed with probability P(|N(b / sigma, 1)| > 2.58): half at 2.6 sigma, 97 % at 4.5 sigma. A
held deviation is therefore within about three sigmas of what freeing would estimate."""

STRUCTURAL_CAUSES = ("base frame (5.3.3)", "prismatic joint", "partial measurement of the last link (5.3.4")


def _structural(cause: str) -> bool:
    """Whether every case named in a dependent group's cause holds for any geometry values
    (base frame 5.3.3, prismatic joint 5.3.2, partial measurement of the last link 5.3.4)."""
    return all(c.strip().startswith(STRUCTURAL_CAUSES) for c in cause.split(";"))


def _reanalyze(
    model: CalibrationModel,
    first: _Solved,
    fixed: tuple[str, ...],
    report: IdentifiabilityReport,
    options: CalibrationOptions,
    variance_factor: float,
    nominal: np.ndarray,
) -> tuple[IdentifiabilityReport | None, tuple[str, ...], list[str]]:
    """Identifiability again at the first estimate; which symmetry-fixed parameters to free."""
    layout = model.layout
    # Only a dependency that the nominal's values create (parallel axes, a practical one) can
    # vanish at the estimate; the structural cases hold for any geometry.
    group_fixed = [n for g in report.dependent if not _structural(g.cause) for n in g.fixed]
    # A DH/EDH parameter that moves nothing at nominal because of the nominal's values (the tool
    # point on a rotation's axis, intersecting wrist axes) may move the tool at the estimate.
    geometric = ("length", "angle")
    group_fixed += [n for n in report.redundant if layout.kinds[layout.index[n]] in geometric]
    if not group_fixed:
        return None, (), []
    free = [n for n in layout.names if n not in fixed]
    candidates = [n for n in group_fixed if n in fixed]
    joint_sigma = check_joint_sigma(options.joint_sigma, model.robot)
    analysed = [n for n in layout.names if n in free or n in candidates]
    with np.errstate(invalid="ignore"):  # a near-singular CRB at the estimate is NaN in the report, not a warning
        at_est = analyze(model, first.beta, analysed, joint_sigma=joint_sigma)
    still = set(at_est.unidentifiable)
    idx = layout.index
    # Everything below is column inner products of [J, r] (whitened, all columns): R of it, by blocks.
    # Under a robust loss, of the IRLS-weighted rows: the unweighted residual let the blunders the loss
    # down-weights decide (5 rows 2 mm off freed IRISS theta3, true value nominal, 2.3 sigma off: the
    # review audit).
    r_all, rows = model.jacobian_rows(first.beta)
    w = first.robust.pose_weights
    R = jacobian_r_factor(rows, r_all[:, None],
                          None if w is None else np.repeat(np.sqrt(w), r_all.size // model.data.n_poses))
    J, r = R[:, : layout.n], R[:, layout.n]
    free_cols = [idx[n] for n in free]
    notes: list[str] = []
    refreed: list[str] = []
    s2 = max(variance_factor, 1.0) if math.isfinite(variance_factor) else 1.0
    for n in candidates:
        if n in still:
            continue
        # Scaled CRB (3.39) with this candidate freed besides those already freed again: tested one
        # at a time against the free set alone, d2, d3, d4 of parallel axes each passed (2.9e3) and
        # together were ill-conditioned (9e11).
        cols = free_cols + [idx[m] for m in refreed]
        Js = J[:, cols + [idx[n]]]
        Js = Js / np.linalg.norm(Js, axis=0)
        _, sv, Vt = np.linalg.svd(Js, full_matrices=False)
        if sv[-1] < TOL_SINGULAR * sv[0]:
            continue
        scrb = float(np.sum(Vt[:, -1] ** 2 / sv**2))  # from the SVD: inv(J_s^T J_s) squares the condition
        if not scrb < SCALED_CRB_WARNING:
            continue
        delta, _ = _linear_deviation(J, r, cols, idx[n])
        b = abs(float(first.beta[idx[n]] + delta - nominal[idx[n]]))
        with np.errstate(invalid="ignore"):  # analyze's CRB of a near-singular set: only (3.50) is used here
            vb = analyze(model, first.beta, free + refreed + [n], joint_sigma=joint_sigma,
                         bias_bounds={n: b}).variance_bias
        vb_value = vb.value if vb is not None else 0.0
        if vb_value > REFREE_CHI2 * s2:
            refreed.append(n)
            how = "as redundant" if n in report.redundant else "as a member of a dependent group"
            notes.append(
                f"{n} freed again: fixed at nominal {how}, but identifiable at the "
                f"estimate (scaled CRB {scrb:.3g} < {SCALED_CRB_WARNING:g}; variance-bias test (3.50) "
                f"{vb_value:.3g} > {REFREE_CHI2 * s2:.3g}, chi-square's 99 % point times the variance factor: "
                "its deviation from nominal is significant, and fixing it would bias the other parameters)"
            )
    return at_est, tuple(n for n in layout.names if n in refreed), notes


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
        The result; ``converged`` False means no stopping rule was met, or a local
        minimum is suspected (``code`` tells which).

    Raises:
        InsufficientDataError: fewer equations than free parameters (4.10).
        RegistrationError: the data cannot fix T_cmm_base.
        ParameterError: an unknown name, CT fixed with the nested scheme, or a bad
            joint sigma.
        DataError: ``params="ct+dh+c"`` asked for a compliant robot with data without
            torque columns.
    """
    if not (isinstance(robot, Robot) and isinstance(data, Measurements) and isinstance(options, CalibrationOptions)):
        raise ParameterError("calibrate: expected (Robot, Measurements, CalibrationOptions[, Measurements]), got "
                             f"({type(robot).__name__}, {type(data).__name__}, {type(options).__name__})")
    if validation is not None and not isinstance(validation, Measurements):  # an AttributeError (the API audit)
        raise ParameterError(f"calibrate: validation: expected Measurements, got {type(validation).__name__}")
    model = CalibrationModel(robot, data)
    if validation is not None:
        validate(validation, robot)  # before its spread is looked at
    layout = model.layout
    check_joint_sigma(options.joint_sigma, robot)
    if options.prior is not None:
        options.prior.check_robot(robot)
    # Parameters held at the prior's values: by --free, a --params set or a --fix list.
    held_at_values = (options.free is not None or isinstance(options.fix, tuple)
                      or (options.params is not None and bool(layout.parameter_set_fixed(options.params))))
    warnings = [] if options.prior is None else options.prior.notes(robot, partial=held_at_values)
    compliant = [n for n, k in zip(layout.names, layout.kinds, strict=True) if k == "compliance"]
    # Torque columns zero in every row for every compliant joint (a logging failure) are no torques.
    zero_tau = compliant and data.tau is not None and bool(
        np.all(np.abs(data.tau[:, [j.compliance for j in robot.joints]]) < TAU_ZERO))
    if compliant and (data.tau is None or zero_tau):
        cols = f"tau1..tau{robot.n_joints}"
        what = f"the torque columns {cols} are zero in every row" if zero_tau else f"no torque columns {cols}"
        if options.params == "ct+dh+c":
            raise DataError(
                f"{data.source}: {what}, but --params ct+dh+c asks for the "
                f"compliance of joints {', '.join(compliant)}; add the torques or use --params ct+dh"
            )
        if options.free is not None and (asked := [n for n in options.free if n in compliant]):
            # As --params ct+dh+c: an explicit request for what cannot act (it had been exit 0 with a null
            # sigma, the partial-calibration audit).
            raise DataError(
                f"{data.source}: {what}, but --free asks for {', '.join(asked)}; add the torques or free "
                "other parameters"
            )
        has = f": the torque columns {cols} are zero in every row" if zero_tau else f" has no torque columns {cols}"
        warnings.append(
            f"{data.source}{has}: the compliance parameters "
            f"{', '.join(compliant)} cannot act and are not identified (the robot file declares them)"
        )
    if (tools := tool_column_warning(robot, data)) is not None:
        warnings.append(tools)
    nominal_poses = model.poses(layout.nominal_kinematic(robot))
    validation_unit = None if validation is None else spread_warning(robot, validation)
    warnings += [u for u in (spread_warning(robot, data, nominal_poses), validation_unit) if u]
    # Checked before the automatic fixes too: they resolve dependencies, not missing data.
    if options.free is not None:
        _check_free_in_set(layout, options)
    pre_fixed = set(layout.parameter_set_fixed(options.params) if options.params else ())
    if isinstance(options.fix, tuple):
        pre_fixed |= set(options.fix)
    if options.free is not None:
        pre_fixed |= set(layout.names) - set(options.free)
    pre_free = [n for n in layout.names if n not in pre_fixed]
    # 4.10 counts what any data could identify, whatever --fix holds: with --fix none or a list the
    # structure's unidentifiable stay free but use no equations (the covariance's dof is N r - rank);
    # counting them refused 6 gantry poses that --fix auto calibrates (the identifiability audit).
    r_eff = robot.measurement.effective_dimension
    # (--fix auto needs the structure's share anyway; otherwise it is looked for only where the count
    # of every free parameter would refuse the data: no cost to a calibration with enough poses.)
    needed = options.fix == "auto" or data.n_poses * r_eff < len(pre_free)
    structural = structural_suggested_fixed(model, pre_free) if pre_free and needed else ()
    _check_equations(data, r_eff, len(pre_free) - len(structural), len(structural))
    try:
        nominal = initial_parameters(model, nominal_poses)
    except RegistrationError:
        if options.prior is None:
            raise
        # A calibration from a prior starts at the prior, not at this registration: two points of a
        # partial calibration (CT held at the prior's) were refused as collinear (audit L).
        nominal = np.concatenate([layout.nominal_kinematic(robot), options.prior.beta[layout.ct]])
    beta0 = nominal.copy() if options.prior is None else options.prior.beta.copy()
    fixed, report = select_fixed(model, beta0, options)
    if options.fix == "auto" and options.free is None:
        joint_sigma = check_joint_sigma(options.joint_sigma, robot)
        near, near_notes = near_parallel_fixed(model, beta0, [n for n in layout.names if n not in fixed],
                                               crb_limit=SCALED_CRB_WARNING, joint_sigma=joint_sigma,
                                               scaled_crb=None if report is None else report.scaled_crb,
                                               at="nominal" if options.prior is None else "the prior's value")
        fixed = tuple(n for n in layout.names if n in fixed or n in near)
        warnings += near_notes
    else:
        near = ()
    if report is not None:
        report = with_symmetry_causes(report, structural)
    if report is not None and options.free is None and len(report.suggested_fixed) > len(structural):
        extra = [n for n in report.suggested_fixed if n not in structural]
        warnings.append(
            f"{data.source}: the data leave {len(report.suggested_fixed) - len(structural)} more parameter(s) "
            f"unidentifiable than the robot's structure does; --fix auto held them at nominal ({', '.join(extra)}): "
            "measure more, and more varied, poses"
        )
    free = tuple(n for n in layout.names if n not in fixed)
    free_idx = layout.indices(free)
    n_eq = data.n_poses * r_eff
    unseen = 0 if options.fix == "auto" else len(structural)  # left free, identifiable by no data
    _check_equations(data, r_eff, len(free) - unseen, unseen)
    spec = Refit(robot, free_idx, options.scheme, options.jacobian, options.solver, options.loss)
    if options.scheme == "nested":
        ct_fixed = [n for n in fixed if n.startswith("ct_")]
        if ct_fixed:
            raise ParameterError(
                f"the nested scheme solves CT in closed form and cannot hold '{ct_fixed[0]}' fixed; "
                "use the generic scheme"
            )
    start = beta0.copy()
    if options.scheme == "generic" and options.ct_guess is not None:
        if held_ct := [n for n in CT_NAMES if n in fixed]:
            # It had replaced them silently, while the result said CT was held at the prior's values (the
            # partial-calibration audit: ct_x 3.5 prior sigma off, d3 moved 1.3 sigma).
            at = "the prior's values" if options.prior is not None else "the registration at nominal"
            raise ParameterError(
                f"ct_guess (--ct-guess): {', '.join(held_ct)} are held at {at} in this calibration, and a CT guess "
                "would replace them; give a CT guess only where all six ct_ parameters are free"
            )
        start[model.n_kin :] = options.ct_guess
    elif (options.scheme == "generic" and options.loss != "linear" and options.prior is None
          and not any(n in fixed for n in CT_NAMES)):
        start = _robust_start(model, start)
    pairs = tuple(parallel_pairs(robot))
    solved = _solve_once(model, start, free_idx, options, spec, pairs)
    dof = n_eq - (len(free) - unseen)
    at_est: IdentifiabilityReport | None = None
    refreed: tuple[str, ...] = ()
    if (
        options.fix == "auto"
        and options.refree
        and options.free is None
        and report is not None
        and solved.sol.converged
        and not _local_minimum(model, solved, dof, options.scheme, free, options.loss)[0]  # none at a local minimum
    ):
        vf1 = float(solved.sol.cost / dof) if dof > 0 else float("nan")
        at_est, refreed, notes = _reanalyze(model, solved, fixed, report, options, vf1, nominal)
        if refreed:
            fixed = tuple(n for n in fixed if n not in refreed)
            free = tuple(n for n in layout.names if n not in fixed)
            free_idx = layout.indices(free)
            _check_equations(data, r_eff, len(free))
            dof = n_eq - len(free)
            second = _solve_once(model, solved.beta, free_idx, options, replace(spec, free_idx=free_idx), pairs)
            first_time, first_jac = solved.sol.time_s, solved.sol.jacobian_time_s
            solved = replace(
                second,
                sol=replace(
                    second.sol,
                    time_s=second.sol.time_s + first_time,
                    jacobian_time_s=second.sol.jacobian_time_s + first_jac,
                ),
            )
            warnings += notes
    spec = replace(spec, free_idx=free_idx)
    # One chain walk for the prediction, J and the parallel pairs' tilt test, unless J is
    # built a block of poses at a time (the twists of every pose at once are 3-4 times J).
    whole = len(model.chunks()) == 1
    for polish in range(POLISH_STEPS + 1):  # a solve that stopped short is polished (calib.polish)
        beta, sol, robust = solved.beta, solved.sol, solved.robust
        poses = solved.poses if whole and solved.poses is not None else model.poses(beta[: model.n_kin],
                                                                                     twists=whole, frames=pairs)
        solved = replace(solved, poses=None)
        pred = model.predict(beta, poses)
        # J's rows: held whole for a small set, else built by blocks for each pass of the statistics.
        r_final, J = model.jacobian_rows(beta, free_idx, poses if whole else None)
        tilts = tuple(tilt_tests(model, beta, r_final, J, robust.pose_weights, poses,
                                 free=tuple(model.layout.names[k] for k in free_idx)))
        del poses  # the twists are (3, n_kin, N) twice: not alive through the statistics
        sums = jacobian_sums(J, r_final, robust.weights, options.loss, r_eff)  # one pass: R, normal matrix, bread
        # The step is the IRLS-weighted fit's, measured in the reported sigma (the statistics' own below).
        block = r_final.size // data.n_poses
        R_w, scale, reported = (
            fit_scales(sums, free, n_eq, sol.cost, None) if options.loss == "linear" else
            fit_scales(sums, free, n_eq, float(np.sum(np.repeat(robust.weights, block) * r_final**2)),
                       effective_cost(r_final, block, r_eff, options.loss, robust.k)))
        weakest, short, step, factor = short_step(scale, free, R_w, sums.gradient, robot.measurement.sigma_p,
                                                  reported)
        limit = SHORT_STEP_SIGMAS if polish == 0 else POLISH_TO_SIGMAS
        if short <= limit or not sol.code.converged or sol.code is Status.NO_FREE_PARAMETERS or polish == POLISH_STEPS:
            break
        # No step lowering the cost (a curved valley) leaves the estimate short, and said so below.
        polished = _polished(model, solved, free_idx, step, options.scheme, POLISH_TO_SIGMAS**2 * factor)
        if polished is None:
            break
        solved = polished
    # Under a robust loss the weighted cost is not the noise's: the M-estimator's (Huber 1981), as ``reported``.
    conditional = scale if reported is None else reported
    # Whatever holds them (--free, --params, --fix), the parameters held start and stay at the prior's
    # values, so its uncertainty of them enters the freed ones' (--params ct held the prior's DH and C as
    # exact: std 11 times smaller than the same fit by --free, the audit).
    held = () if options.prior is None else tuple(n for n in options.prior.uncertain if n in fixed)
    row_weights = None if options.loss == "linear" else np.repeat(robust.weights, block)

    def propagated(cond: Uncertainty, residual: np.ndarray | None):
        """The gimbal-locked conditional uncertainty, with the held prior's added, and the held term."""
        cond, lock = gimbal_lock(cond, free, beta[free_idx], model.robot.measurement.euler)
        if options.prior is None:
            return cond, cond, None, lock
        total, term = with_prior_uncertainty(
            model, beta, free, held, options.prior, cond, residual, row_weights,
            None if row_weights is None else lambda r: effective_cost(r, block, r_eff, options.loss, robust.k))
        return cond, total, term, lock

    conditional, unc, held_unc, locked = propagated(conditional, r_final)
    if options.loss != "linear" and unc.dof > 0:
        # A stated sigma below the data's noise puts clean poses past the loss's threshold, and a
        # redescending loss then fits a subset: the M-estimator's scale understates the noise (Cauchy
        # with sigma stated 8 times too small: 40 against 69, coverage 0.70 at 2 sigma; 3 times: 0.92,
        # the robust-loss audit). Where the data's own scale (the median pose,
        # calib.robust.robust_variance_factor; net of the held errors' misfit) says the noise is
        # ROBUST_SCALE_MIN or more and the M-estimator's is smaller, the data's sizes std.
        vf_data = robust_variance_factor(
            r_final if held_unc is None or held_unc.residual_net is None else held_unc.residual_net, block, r_eff)
        if vf_data > ROBUST_SCALE_MIN and vf_data > unc.variance_factor:
            warnings.append(
                f"the median pose residual is {math.sqrt(vf_data):.3g} times the stated noise, so clean poses lie "
                f"beyond the {options.loss} loss's threshold ({robust.k:.3g} sigma) and the robust fit is not the "
                f"M-estimate the loss intends (its scale, variance factor {unc.variance_factor:.3g}, understates the "
                f"noise); std is scaled by the data's own noise (variance factor {vf_data:.3g}). Check "
                "sigma_p/sigma_z (in m and rad) or calibrate with --loss linear"
            )
            net = held_unc  # vf_data is already net of the held errors' misfit: no second correction
            conditional, unc, held_unc, locked = propagated(uncertainty(sums.r_factor, free, vf_data * unc.dof, n_eq),
                                                            None)
            if net is not None and held_unc is not None:
                held_unc = replace(held_unc, residual_net=net.residual_net, leverage_net=net.leverage_net)
    if locked:
        warnings.append(locked)
    std_conditional: dict[str, float] = {}
    if options.prior is not None and (held or options.free is not None):
        # at the noise the data show net of the held errors' misfit
        std_conditional = {n: v * math.sqrt(1.0 if held_unc is None else held_unc.noise_scale)
                           for n, v in conditional.std.items()}
    if options.prior is not None and held_unc is not None and held_unc.undetermined_free:
        warnings.append(
            f"the prior {options.prior.source} could not determine {', '.join(held_unc.undetermined_held)} (null "
            f"sigma there), held here, and the freed {', '.join(held_unc.undetermined_free)} depend on them: "
            "their std is null (std_conditional is their sigma with the held ones taken as exact); give a prior "
            "calibrated with --fix auto, or free those parameters too"
        )
    dof, variance_factor = unc.dof, unc.variance_factor
    code, status = sol.code, sol.status
    # What the noise tests read (outliers, the kinds' ratio, the median pose): with parameters held at an
    # uncertain prior, the residual net of the held errors' estimate. A correct pose unlike the prior's
    # (IRISS on its other IK branch) had been flagged an outlier at t = 36; net of them its t is 2.06.
    r_net = r_final if held_unc is None or held_unc.residual_net is None else held_unc.residual_net
    diag = diagnose(spec, data, beta, free, robust.weights, options.bootstrap, options.cv, options.seed,
                    jacobian=(r_final, J), prediction=pred, unidentifiable=unc.unidentifiable, sums=sums,
                    exact_fit=dof == 0,
                    barely=tuple(n for n, v in unc.scaled_crb.items() if v > SCALED_CRB_WARNING),
                    net_residual=r_net, net_leverage=None if held_unc is None else held_unc.leverage_net)
    warnings += diag.warnings
    std_sandwich, std_bootstrap = diag.std_sandwich, diag.std_bootstrap
    if dof == 0:
        warnings.append(
            f"0 degrees of freedom: {n_eq} equations for as many free parameters, so the data fit any such model "
            "exactly and cannot test it: variance_factor and chi2_p are null, std is the CRB at the stated "
            "sigma_p/sigma_z (not rescaled), std_sandwich is null. Measure more poses"
        )
    if std_bootstrap is not None:
        std_bootstrap, barely = _bootstrap_of_the_barely_seen(std_bootstrap, unc.scaled_crb)
        if barely:
            warnings.append(
                f"std_bootstrap of {', '.join(barely)} is null: the data see them barely (scaled CRB above "
                f"{SCALED_CRB_WARNING:g}), and replicates re-solved from the estimate do not move along that "
                "direction, so their scatter understates the estimate's; std is the covariance's"
            )
    if held_unc is not None:  # as std: the held parameters' prior uncertainty added
        std_sandwich = held_unc.std_with(free, std_sandwich)
        std_bootstrap = None if std_bootstrap is None else held_unc.std_with(free, std_bootstrap)
    warnings += [t.warning() for t in tilts if t.significant or t.not_small]
    if far := _far_from_nominal(layout, beta, nominal, free):
        warnings.append(far)
    if negative := _negative_compliance(layout, beta, unc.std, free):
        warnings.append(negative)
    suspected, p, reason = _local_minimum(model, solved, dof, options.scheme, free, options.loss,
                                          variance_factor * dof if held_unc is not None else None,
                                          None if held_unc is None else held_unc.residual_net)
    if ((suspected or (dof > 0 and variance_factor > VARIANCE_FACTOR_WARNING))
            and (reversed_axes := _reversed_axes(model, nominal[: model.n_kin]))):
        warnings.append(reversed_axes)
    if options.loss != "linear" and dof > 0:
        # The weighted cost is no chi-square (Cauchy's p was ~0.97 on clean data and 0.02 where its own
        # variance factor said 2.16 at 92 dof: the uncertainty audit); the M-estimator's scale is.
        p = chi2_sf(variance_factor * dof, dof)
    if split := _noise_ratio_warning(r_net, data.n_poses, robot, variance_factor, robust.pose_weights):
        warnings.append(split)
    exempted = False  # a rejected chi-square test put down to flagged blunders (said once)
    if suspected and diag.outliers and options.loss == "linear" and reason.startswith(CHI2_REASON):
        # A few blunders raise the cost as much as a local minimum does; the median pose tells which it
        # is (before, any flagged row called it blunders: a CT guess 2 rad off with 4 blunders "converged").
        vf_median = robust_variance_factor(r_net, r_net.size // data.n_poses, r_eff)
        if vf_median <= LOCAL_MINIMUM_FACTOR:
            suspected, exempted = False, True
            # "Fits the noise" was said of a median pose at 48 sigma (vf 2.73e3; audit H): say it only where so.
            median = (f"the median pose fits the noise (its variance factor {vf_median:.3g})"
                      if vf_median <= VARIANCE_FACTOR_WARNING else
                      f"the median pose is {math.sqrt(vf_median):.3g} times the noise, so they pull the whole fit "
                      f"(its variance factor {vf_median:.3g}, below the local-minimum limit {LOCAL_MINIMUM_FACTOR:g})")
            warnings.append(
                f"{reason}, and {len(diag.outliers)} rows are flagged as outliers while {median}: their blunders "
                "dominate the cost. Check those rows, or use --loss huber"
            )
    low = dof > 0 and variance_factor < VARIANCE_FACTOR_LOW  # then the lower tail 1 - sf loses nothing
    p_low = 1.0 - chi2_sf(variance_factor * dof, dof) if low else 1.0
    p_high = chi2_sf(variance_factor * dof, dof) if dof > 0 and variance_factor > VARIANCE_FACTOR_HIGH else 1.0
    if suspected:
        code, status = Status.LOCAL_MINIMUM_SUSPECTED, f"local minimum suspected after {sol.status}: {reason}"
        if options.scheme == "nested":  # CT was already in closed form: the cost has other causes
            advice = ("the nested scheme (CT in closed form) was used, so check the robot file's nominal geometry "
                      "(the start), the data's units, sigma_p/sigma_z, and for unmodeled errors")
        elif options.ct_guess is not None:
            advice = ("the nested scheme (CT in closed form) or the generic scheme from the registration-based CT "
                      "guess (the default: no --ct-guess) avoids it")
        else:  # from the registration-based guess already: the start or the model, not the CT guess
            advice = ("the CT guess was the registration at nominal, so try the nested scheme (CT in closed form), "
                      "and check the robot file's nominal geometry (the start), the data's units, sigma_p/sigma_z, "
                      "and for unmodeled errors")
        if options.loss == "linear":  # a large share of blunders pulls a least-squares fit as far
            advice += "; if a share of the rows are blunders (a reflector off its nest, swapped tools), --loss huber"
        warnings.append(f"local minimum suspected: {reason}. {advice[0].upper()}{advice[1:]}")
    elif code.converged and code is not Status.NO_FREE_PARAMETERS and short > SHORT_STEP_SIGMAS:
        # (after _polished: its steps met no tolerance, or none lowered the cost: the short step decides)
        why = f"a Gauss-Newton step from the estimate still moves {weakest} by {short:.3g} sigma (0 at an optimum)"
        code, status = Status.STOPPED_SHORT, f"stopped short of the optimum after {sol.status}: {why}"
        warnings.append(
            f"stopped short of the optimum: {why}, also after {POLISH_STEPS} Gauss-Newton steps. Tighten the "
            "solver's tolerances (eps_f, eps_g, eps_beta; --eps-f, default 1e-9) or raise --max-iterations; where "
            "the data see a parameter only weakly (a large scaled CRB, a curved valley of the cost) fix it "
            "(--fix auto) instead"
        )
    elif exempted:
        pass
    elif dof > 0 and variance_factor > VARIANCE_FACTOR_WARNING and diag.outliers and options.loss == "linear":
        warnings.append(
            f"residuals are far above the noise model (variance factor {variance_factor:.3g}) and "
            f"{len(diag.outliers)} rows are flagged as outliers: their blunders dominate the cost. Check those rows, "
            "or use --loss huber"
        )
    elif dof > 0 and variance_factor > VARIANCE_FACTOR_WARNING:
        cause = ("a wrong nominal geometry (the start)" if options.scheme == "nested"
                 else "a local minimum (try the nested scheme or a better CT guess)")
        warnings.append(
            f"residuals are far above the noise model (variance factor {variance_factor:.3g}): {cause}, "
            "sigma_p/sigma_z too small, or unmodeled errors"
        )
    elif p_high < LOCAL_MINIMUM_P:
        warnings.append(
            f"residuals are above the noise model (variance factor {variance_factor:.3g}, chi-square upper tail "
            f"p = {p_high:.2g} < {LOCAL_MINIMUM_P:g}): sigma_p/sigma_z are smaller than the data's noise, a held "
            "parameter is off its value (--fix, --free; with --prior, further than the prior's covariance says), "
            "or the model misses an error (compliance, a payload, thermal drift); std is rescaled by the variance "
            "factor, which covers an understated noise only, so check the prediction error with --cv"
            + (f"; {len(diag.outliers)} rows are flagged as outliers, whose blunders raise it too (check them, or "
               "use --loss huber)" if diag.outliers and options.loss == "linear" else "")
        )
    elif p_low < LOCAL_MINIMUM_P:
        warnings.append(
            f"residuals are far below the noise model (variance factor {variance_factor:.3g}, chi-square lower tail "
            f"p = {p_low:.2g} < {LOCAL_MINIMUM_P:g}): sigma_p/sigma_z are larger "
            "than the data's noise (a unit mistake? both are in m and rad), or rows are copied; std is rescaled by "
            "the variance factor, but std_apriori and the weighting w = sigma_p / sigma_z use the stated values"
        )
    other = [g for g in unc.groups if not (locked and g == GIMBAL_GROUP)]  # the gimbal lock has its own warning
    undetermined = [n for n in unc.unidentifiable if any(n in g for g in other)]
    if undetermined:
        groups = "; ".join("{" + ", ".join(g) + "}" for g in other)
        warnings.append(
            f"the data cannot determine {', '.join(undetermined)} (singular covariance: std = inf); "
            f"dependent groups {groups}; fix one member per group (--fix auto does) or measure more varied poses"
        )
    finite = {n: v for n, v in unc.scaled_crb.items() if math.isfinite(v)}
    worst = max(finite, key=lambda n: finite[n]) if finite else None
    conditioning = {
        "scaled_crb_max": finite[worst] if worst else None,
        "scaled_crb_worst": worst,
        "condition_number": unc.condition_number,
        "scaled_crb": unc.scaled_crb,
        "threshold": SCALED_CRB_WARNING,
        "unidentifiable": list(unc.unidentifiable),
        "groups": [list(g) for g in unc.groups],
    }
    ill = sorted((n for n, v in finite.items() if v > SCALED_CRB_WARNING), key=lambda n: -finite[n])
    if ill:
        warnings.append(
            f"ill-conditioned: scaled CRB (3.39) of {', '.join(f'{n} {finite[n]:.3g}' for n in ill[:5])}"
            f"{' ...' if len(ill) > 5 else ''} exceeds {SCALED_CRB_WARNING:g} (condition number "
            f"{unc.condition_number:.3g}): their estimates are unreliable; fix them, or measure more spread poses"
        )
    if report is not None and report.unresolved:
        warnings.append("unresolved dependent groups (only CT could be fixed): " + "; ".join(report.unresolved))
    if not robust.settled:
        # Weights that go on changing move the estimate from one reweighting to the next; beyond the
        # stopped-short bound (in the reported sigma, over the well-seen parameters) that is no estimate
        # (the robust-loss audit: Cauchy, sigma stated 10 times too small, d6 moving 0.39-0.56 sigma
        # with "converged", exit 0).
        moved, name = _irls_move(robust, free_idx, options.scheme, model, unc)
        text = (f"robust loss {options.loss}: the IRLS weights did not settle in {MAX_REWEIGHTINGS} reweightings "
                f"(their moves leave {name} {moved:.2g} sigma from where they head)" if name else
                f"robust loss {options.loss}: the IRLS weights did not settle")
        warnings.append(text)
        if moved > SHORT_STEP_SIGMAS and code.converged:
            code, status = Status.MAX_ITERATIONS, f"{text}: not converged"
    residuals = {"calibration": residual_metrics(pred, data)}
    validation_outliers: tuple[int, ...] = ()
    if validation is not None:
        vmodel = CalibrationModel(robot, validation)
        vpred = vmodel.predict(beta)
        residuals["validation"] = residual_metrics(vpred, validation)
        flagged = prediction_outliers(robot, validation, vpred)
        if flagged.any():
            # Four blunders among 90 validation rows had made the rms 0.53 mm against 0.035 mm, unsaid
            # (the robust-loss audit; fkcal validate flagged them).
            validation_outliers, shown = file_lines(validation, flagged)
            keep = ~flagged
            rest = (residual_metrics(Prediction(vpred.p[keep], vpred.directions[keep], vpred.T_cmm_base),
                                     validation.subset(keep)) if keep.any() else None)
            without = ("" if rest is None else
                       f"; without them the position rms is {rest['position_rms_m'] * 1e3:.4g} mm")
            warnings.append(
                f"{len(validation_outliers)} outlier row(s) in the validation data {validation.source} "
                f"(standardized residual above median + {OUTLIER_K:g} MAD), file line(s) {shown}: they weigh in the "
                f"validation rms{without}; check them"
            )
        acting = [n for n in compliant if beta[layout.index[n]] != 0]
        if (rigid := torque_warning(robot, validation, acting)) is not None:
            warnings.append(rigid)
        v, c = residuals["validation"]["position_rms_m"], residuals["calibration"]["position_rms_m"]
        # A unit mistake in the validation data says why already.
        if v > VALIDATION_MOVED_FACTOR * max(c, robot.measurement.sigma_p) and validation_unit is None:
            warnings.append(
                f"{validation.source}: validation rms {v * 1e3:.4g} mm is {v / max(c, robot.measurement.sigma_p):.0f} "
                f"times the calibration's ({c * 1e3:.4g} mm): --validate predicts with this calibration's device "
                "pose; if the device moved between the two sets, use fkcal validate, which re-registers it"
            )
    return CalibrationResult(
        tools=tuple((t.name, np.array(t.T_flange_tool, dtype=float)) for t in robot.tools),
        joint_kinds=tuple(j.kind for j in robot.joints),
        scheme=options.scheme,
        measurement=robot.measurement.kind,
        code=code,
        status=status,
        iterations=sol.iterations,
        time_s=sol.time_s,
        jacobian_time_s=sol.jacobian_time_s,
        names=layout.names,
        beta=beta,
        nominal=nominal,
        fixed=fixed,
        free=free,
        std=unc.std,
        std_apriori=unc.std_apriori,
        covariance=unc.covariance,
        variance_factor=variance_factor,
        T_cmm_base=pred.T_cmm_base,
        residuals=residuals,
        solve=sol,
        identifiability=report,
        structural_fixed=structural if options.fix == "auto" else (),
        near_parallel_fixed=near,
        warnings=tuple(warnings),
        conditioning=conditioning,
        identifiability_at_estimate=at_est,
        refreed=refreed,
        n_iterated=solved.n_iterated,
        chi2_p=p,
        std_sandwich=std_sandwich,
        std_bootstrap=std_bootstrap,
        cross_validation=diag.cross_validation,
        rows=diag.rows,
        outliers=diag.outliers,
        validation_outliers=validation_outliers,
        loss=options.loss,
        prior_source=None if options.prior is None else options.prior.source,
        held_at_prior=held,
        std_conditional=std_conditional,
        parallel_tilt=tilts,
        covariance_with_held=None if held_unc is None else (held_unc.names, held_unc.joint),
    )


def _check_equations(data: Measurements, r_eff: int, n_free: int, n_structural: int = 0) -> None:
    """Raise unless N r >= n (4.10); ``n_structural`` more free parameters are unidentifiable by structure."""
    n_eq = data.n_poses * r_eff
    if n_eq < n_free:
        more = f" (and {n_structural} unidentifiable by structure)" if n_structural else ""
        raise InsufficientDataError(
            f"{data.source}: {data.n_poses} poses x {r_eff} equations = {n_eq} < {n_free} free parameters{more}; "
            f"need at least N_min = {math.ceil(n_free / r_eff)} poses (4.10)"
        )


def _fd(model: CalibrationModel, fun, x: np.ndarray):
    return model.fd_jacobian(fun, x, np.arange(x.size))
