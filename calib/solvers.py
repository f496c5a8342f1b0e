"""Nonlinear least-squares solvers: Gauss-Newton (Algorithm 1), Levenberg-Marquardt
(Algorithm 2) and scipy's ``least_squares`` as a cross-check backend.

All solvers minimize S(x) = r(x)^T r(x) for a whitened residual r = W^(1/2) e and take
``J = -dr/dx`` (the model Jacobian, 2.13), so the Gauss-Newton step is
``(J^T J)^-1 J^T r`` (2.22).

Stopping rules (any one ends the run as converged):

* first-order optimality (2.24): ||2 J^T r|| < eps_g;
* step size (2.25): max_i |dx_i| / max(|x_i|, 1) < eps_beta (the max(., 1) guards
  parameters whose value is zero, as the step rule 2.19 does);
* error change (2.26): | ||r_k|| - ||r_k-1|| | < eps_f ||r_k-1||.

One deliberate difference from Algorithm 2 as printed: a step that raises the cost is
rejected (x stays, lambda doubles) rather than taken; the printed algorithm always
moves, which can walk uphill. Accepted steps halve lambda, as there.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from calib.errors import ParameterError

METHODS = ("lm", "gn", "scipy")
DAMPINGS = ("marquardt", "identity")
LAMBDA_MAX = 1e16  # beyond this the LM step is zero to working precision
# A Jacobian column shorter than this fraction of the longest is rounding (the
# redundancy rule of calib.identifiability, 3.3.1).
REDUNDANT_COLUMN = 1e-9


class Status(Enum):
    """Why a solve ended. ``.value`` is what ``result.json`` writes as ``status``.

    The values are the strings result.json carried before the enum existed, where one
    existed; ``LOCAL_MINIMUM_SUSPECTED`` is set by :func:`calib.identify.calibrate`, not
    by the solver. :attr:`converged` tells which members count as a converged run.
    """

    GRADIENT = "gradient (2.24)"
    STEP_SIZE = "step size (2.25)"
    ERROR_CHANGE = "error change (2.26)"
    PRECISION_FLOOR = "no further decrease: cost at working precision"
    NO_FREE_PARAMETERS = "no free parameters"
    MAX_ITERATIONS = "maximum iterations reached"
    DIVERGED = "diverged (non-finite cost)"
    STALLED = "stalled: no step lowers the cost"
    FAILED = "solver failed"
    LOCAL_MINIMUM_SUSPECTED = "local_minimum_suspected"
    STOPPED_SHORT = "stopped_short_of_optimum"

    @property
    def converged(self) -> bool:
        """True for the stopping rules (2.24)-(2.26), the precision floor and an empty problem."""
        return self in _CONVERGED

    @property
    def message(self) -> str:
        """One sentence for people: what ended the run."""
        return _MESSAGES[self]


_CONVERGED = frozenset(
    {Status.GRADIENT, Status.STEP_SIZE, Status.ERROR_CHANGE, Status.PRECISION_FLOOR, Status.NO_FREE_PARAMETERS}
)
_MESSAGES = {
    Status.GRADIENT: "gradient (2.24): first-order optimality ||2 J^T r|| < eps_g",
    Status.STEP_SIZE: "step size (2.25): relative step below eps_beta",
    Status.ERROR_CHANGE: "error change (2.26): relative change of ||r|| below eps_f",
    Status.PRECISION_FLOOR: "no further decrease: cost at working precision",
    Status.NO_FREE_PARAMETERS: "no free parameters",
    Status.MAX_ITERATIONS: "maximum iterations reached",
    Status.DIVERGED: "diverged (non-finite cost)",
    Status.STALLED: "stalled: no step lowers the cost",
    Status.FAILED: "solver failed",
    Status.LOCAL_MINIMUM_SUSPECTED: (
        "local minimum suspected: a stopping rule was met, but the final cost is implausible for the noise model"
    ),
    Status.STOPPED_SHORT: (
        "stopped short of the optimum: a stopping rule was met, but a Gauss-Newton step from the estimate still "
        "moves a parameter by more than a tenth of its sigma"
    ),
}


@dataclass(frozen=True)
class SolverOptions:
    """Options of :func:`solve`.

    Attributes:
        method: "lm", "gn" or "scipy".
        damping: LM damping, "marquardt" (lambda diag(J^T J), 2.37) or "identity"
            (lambda I, 2.27; lambda then scales with max diag(J^T J)).
        lambda0: Initial damping factor.
        eps_f: Error-change tolerance (2.26); the thesis uses 1e-9.
        eps_g: Gradient tolerance (2.24), in whitened units.
        eps_beta: Step-size tolerance (2.25).
        max_iterations: Iteration limit; reaching it is reported as not converged.
    """

    method: str = "lm"
    damping: str = "marquardt"
    lambda0: float = 1e-3
    eps_f: float = 1e-9
    eps_g: float = 1e-10
    eps_beta: float = 1e-12
    max_iterations: int = 200

    def __post_init__(self):
        if self.method not in METHODS:
            raise ParameterError(f"unknown solver '{self.method}'; expected one of {', '.join(METHODS)}")
        if self.damping not in DAMPINGS:
            raise ParameterError(f"unknown damping '{self.damping}'; expected one of {', '.join(DAMPINGS)}")
        # A negative lambda0 returned the start as converged (the API audit): every step was rejected.
        # eps_f and eps_beta are relative: 1 or more stops after the first accepted step (the CSV audit).
        for key, low in (("lambda0", "> 0"), ("eps_f", "in [0, 1)"), ("eps_g", ">= 0"), ("eps_beta", "in [0, 1)")):
            value = getattr(self, key)
            ok = isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool) and \
                math.isfinite(value) and (value > 0 if low == "> 0" else value >= 0) and \
                (low != "in [0, 1)" or value < 1)
            if not ok:
                raise ParameterError(f"solver {key}: expected a finite number {low}, got {value!r}")
        if isinstance(self.max_iterations, bool) or not isinstance(self.max_iterations, (int, np.integer)) or \
                self.max_iterations < 1:
            raise ParameterError(f"solver max_iterations: expected a positive integer, got {self.max_iterations!r}")


@dataclass(frozen=True)
class IterationLog:
    """One solver iteration: cost S after it, damping used, step taken, elapsed time."""

    cost: float
    lam: float
    step_norm: float
    time_s: float
    accepted: bool

    def to_json(self) -> dict:
        return {
            "cost": self.cost,
            "lambda": self.lam,
            "step_norm": self.step_norm,
            "time_s": self.time_s,
            "accepted": self.accepted,
        }


@dataclass(frozen=True)
class SolveResult:
    """Outcome of :func:`solve`.

    Attributes:
        x: Final parameters.
        code: Which rule ended the run, or why it failed (its ``.value`` goes to JSON).
        status: The same for people, with details (e.g. "maximum of 200 iterations reached").
        iterations: Number of iterations (trial steps).
        initial_cost, cost: S at the start and at x.
        time_s: Wall time of the whole solve [s].
        jacobian_time_s: Part of it spent computing residual+Jacobian [s].
        n_jacobian: Number of Jacobian evaluations.
        history: One entry per iteration.
        setup_time_s: Part of time_s spent on the initial residual and Jacobian, before
            the first iteration [s].
    """

    x: np.ndarray
    code: Status
    status: str
    iterations: int
    initial_cost: float
    cost: float
    time_s: float
    jacobian_time_s: float
    n_jacobian: int
    history: tuple[IterationLog, ...] = field(default=())
    setup_time_s: float = 0.0

    @property
    def converged(self) -> bool:
        """Whether a stopping rule was met (derived from :attr:`code`)."""
        return self.code.converged

    @property
    def time_per_iteration_s(self) -> float:
        """Mean wall time of one iteration, setup excluded [s]."""
        return (self.time_s - self.setup_time_s) / max(self.iterations, 1)


ResidualFn = Callable[[np.ndarray], np.ndarray]
JacobianFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def _solve_damped(A: np.ndarray, g: np.ndarray, lam: float, damping: str) -> np.ndarray:
    """Solve (A + lam D) dx = g with D = diag(A) or I, on a unit-diagonal scaling of A.

    Columns at rounding level (diag(A) below ``REDUNDANT_COLUMN^2 max diag(A)``) get a
    zero step: the unit-diagonal scaling would otherwise blow their rounding up to unit
    length and walk the parameter without bound (d1 = 3e7 m, theta1 = 1e9 rad with
    ``--fix none`` in the nested scheme, where the registration absorbs both). Problems
    without such columns are unaffected.
    """
    diag = np.diag(A).copy()
    # A column at rounding level (a parameter the residual does not depend on, such as d1
    # in the nested scheme, whose effect the registration absorbs) would be normalized to
    # unit length and stepped along as if informative: hold it instead.
    dead = diag <= REDUNDANT_COLUMN**2 * max(diag.max(initial=0.0), np.finfo(float).tiny)
    if dead.any():
        dx = np.zeros_like(g)
        live = np.flatnonzero(~dead)
        if live.size:
            dx[live] = _solve_damped(A[np.ix_(live, live)], g[live], lam, damping)
        return dx
    scale = np.sqrt(diag)
    As = A / scale[:, None] / scale[None, :]
    gs = g / scale
    diagonal = As.reshape(-1)[:: A.shape[0] + 1]  # a view: the damping goes onto it in place
    diagonal += lam if damping == "marquardt" else lam / scale**2
    try:  # LAPACK gesv: a fraction of scipy's Cholesky wrappers' overhead at this size (issue 14)
        ys = np.linalg.solve(As, gs)
    except np.linalg.LinAlgError:
        ys = np.linalg.lstsq(As, gs, rcond=None)[0]
    return ys / scale


def solve(
    fun: ResidualFn,
    fun_jac: JacobianFn,
    x0: np.ndarray,
    options: SolverOptions = SolverOptions(),
    trial_jacobian: bool = False,
) -> SolveResult:
    """Minimize r(x)^T r(x).

    Args:
        fun: x -> r, shape (m,).
        fun_jac: x -> (r, J) with J = -dr/dx, shape (m, n).
        x0: Initial parameters, shape (n,).
        options: Method and stopping rules.
        trial_jacobian: Evaluate the Jacobian together with every trial residual.
            Right when the Jacobian costs little more than the residual (analytic):
            an accepted step then needs no second evaluation. Wrong for finite
            differences, where a rejected step would waste n evaluations.

    Returns:
        The result; ``converged`` is False when no stopping rule was met.
    """
    if options.method == "scipy":
        return _solve_scipy(fun, fun_jac, x0, options)
    t0 = time.perf_counter()
    jac_time = 0.0
    x = np.array(x0, dtype=float)
    if x.size == 0:
        r = fun(x)
        S = float(r @ r)
        return SolveResult(x, Status.NO_FREE_PARAMETERS, Status.NO_FREE_PARAMETERS.message, 0, S, S,
                           time.perf_counter() - t0, 0.0, 0)
    tj = time.perf_counter()
    r, J = fun_jac(x)
    jac_time += time.perf_counter() - tj
    n_jac = 1
    S = float(r @ r)
    S0 = S
    setup = time.perf_counter() - t0
    history: list[IterationLog] = []
    A, g = J.T @ J, J.T @ r
    if options.method != "gn":
        del J  # LM needs only A and g: on large sets J is the largest array alive during a trial
    lam = options.lambda0
    if options.damping == "identity":
        lam *= float(np.max(np.diag(A)))
    code, status = Status.MAX_ITERATIONS, f"maximum of {options.max_iterations} iterations reached"
    for _ in range(options.max_iterations):
        if 2.0 * math.sqrt(float(g @ g)) < options.eps_g:  # (2.24), ||2 g||
            code = Status.GRADIENT
            break
        if options.method == "gn":
            dx = np.linalg.lstsq(J, r, rcond=None)[0]  # (2.22)
        else:
            dx = _solve_damped(A, g, lam, options.damping)
        x_trial = x + dx
        if trial_jacobian:
            tj = time.perf_counter()
            r_trial, J_trial = fun_jac(x_trial)
            jac_time += time.perf_counter() - tj
            n_jac += 1
        else:
            r_trial = fun(x_trial)
        S_trial = float(r_trial @ r_trial)
        accept = options.method == "gn" or (math.isfinite(S_trial) and S_trial <= S)
        norm_old, norm_new = math.sqrt(S), math.sqrt(S_trial)
        if accept:
            x = x_trial
            if trial_jacobian:
                r, J = r_trial, J_trial
                del J_trial
            else:
                tj = time.perf_counter()
                r, J = fun_jac(x)
                jac_time += time.perf_counter() - tj
                n_jac += 1
            S = float(r @ r)
            A, g = J.T @ J, J.T @ r
            if options.method != "gn":
                del J
            lam_used = lam
            lam = lam / 2.0
        else:
            if trial_jacobian:
                del J_trial  # rejected: not kept alive through the next trial
            lam_used = lam
            lam = lam * 2.0
        history.append(IterationLog(S, lam_used, float(np.linalg.norm(dx)), time.perf_counter() - t0, accept))
        if not np.isfinite(S):
            code = Status.DIVERGED
            break
        if accept:
            if abs(norm_new - norm_old) < options.eps_f * norm_old:  # (2.26)
                code = Status.ERROR_CHANGE
                break
            if np.max(np.abs(dx) / np.maximum(np.abs(x), 1.0)) < options.eps_beta:  # (2.25)
                code = Status.STEP_SIZE
                break
        elif lam > LAMBDA_MAX:
            floor = abs(S_trial - S) <= 1e-12 * max(S, np.finfo(float).tiny)
            code = Status.PRECISION_FLOOR if floor else Status.STALLED
            break
    if code is not Status.MAX_ITERATIONS:
        status = code.value
    return SolveResult(
        x, code, status, len(history), S0, S, time.perf_counter() - t0, jac_time, n_jac, tuple(history), setup
    )


# scipy least_squares status -> ours (scipy docs: -1 improper input, 0 max_nfev reached,
# 1 gtol, 2 ftol, 3 xtol, 4 ftol and xtol).
_SCIPY_STATUS = {
    -1: Status.FAILED,
    0: Status.MAX_ITERATIONS,
    1: Status.GRADIENT,
    2: Status.ERROR_CHANGE,
    3: Status.STEP_SIZE,
    4: Status.ERROR_CHANGE,
}


def _row_space(J: np.ndarray) -> np.ndarray | None:
    """The directions the scipy backend may move along: the scaled row space of J.

    LM's damped step has no component along the null space of the column-scaled J
    (3.32, 3.34), and rounding-level columns get none (:func:`_solve_damped`). scipy's
    MINPACK and trust-region steps do: at a rank-deficient J they walk along the null
    directions (d1 by 5e6 m and theta1 by 5e7 rad with ``--fix none`` on the AR-607-like
    bench; x1 - x2 from 0.4 to -44 where only x1 + x2 is seen), which costs digits of
    every other parameter. The backend therefore solves over the span of the scaled
    right singular vectors counted in the rank (:func:`calib.covariance.scaled_svd`, the
    statistics' own decision).

    Args:
        J: Jacobian at the start, shape (m, n).

    Returns:
        A basis B, shape (n, k), of the directions x0 + B z; None when J has full rank.
    """
    # Imported here: the solvers need the statistics' rank decision only for this backend.
    from calib.covariance import scaled_svd

    norms, keep, _, V, in_rank = scaled_svd(J)
    if keep.size == J.shape[1] and in_rank.all():
        return None
    basis = np.zeros((J.shape[1], int(in_rank.sum())))
    basis[keep] = V[:, in_rank] / norms[keep][:, None]
    return basis


def _solve_scipy(fun: ResidualFn, fun_jac: JacobianFn, x0: np.ndarray, options: SolverOptions) -> SolveResult:
    """scipy's least_squares with our tolerances; ``max_iterations`` bounds the residual evaluations.

    least_squares counts function evaluations, not iterations; every iteration evaluates
    the residual at least once, so ``max_nfev = max_iterations`` guarantees at most
    ``max_iterations`` iterations (Jacobian evaluations), and hitting it is reported as
    :attr:`Status.MAX_ITERATIONS`, not converged. On a rank-deficient Jacobian the solve
    keeps to its row space at the start (:func:`_row_space`), as LM does.
    """
    t0 = time.perf_counter()
    x0 = np.asarray(x0, dtype=float)
    if x0.size == 0:
        r0 = fun(x0)
        S0 = float(r0 @ r0)
        return SolveResult(x0, Status.NO_FREE_PARAMETERS, Status.NO_FREE_PARAMETERS.value, 0, S0, S0, 0.0, 0.0, 0)
    r0, J0 = fun_jac(x0)
    jac_time = [time.perf_counter() - t0]
    S0 = float(r0 @ r0)
    basis = _row_space(J0)
    del J0
    if basis is not None and not basis.shape[1]:  # no column above rounding: the gradient is zero (2.24)
        return SolveResult(x0, Status.GRADIENT, Status.GRADIENT.value, 0, S0, S0, time.perf_counter() - t0,
                           jac_time[0], 1)
    z0 = x0 if basis is None else np.zeros(basis.shape[1])

    def to_x(z: np.ndarray) -> np.ndarray:
        return z if basis is None else x0 + basis @ z

    def residual(z):
        return fun(to_x(z))

    def jac(z):
        tj = time.perf_counter()
        _, J = fun_jac(to_x(z))
        jac_time[0] += time.perf_counter() - tj
        return -J if basis is None else -(J @ basis)

    # Imported here: scipy.optimize costs ~0.1 s, and only this backend needs it.
    from scipy.optimize import least_squares

    method = "lm" if r0.size >= z0.size else "trf"
    res = least_squares(
        residual,
        z0,
        jac=jac,
        method=method,
        x_scale="jac",
        ftol=max(options.eps_f, np.finfo(float).eps),  # below it (0 too) scipy's lm raised: an internal error
        xtol=max(options.eps_beta, np.finfo(float).eps),
        gtol=max(options.eps_g, np.finfo(float).eps),
        max_nfev=options.max_iterations,
    )
    S = float(res.fun @ res.fun)
    code = _SCIPY_STATUS.get(int(res.status), Status.FAILED)
    if not np.isfinite(S):
        code = Status.DIVERGED
    n_jac = int(res.njev) if res.njev is not None else int(res.nfev)
    return SolveResult(
        to_x(res.x),
        code,
        f"scipy least_squares ({method}): {res.message}",
        n_jac,
        S0,
        S,
        time.perf_counter() - t0,
        jac_time[0],
        n_jac + 1,
    )
