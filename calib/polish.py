"""Gauss-Newton polish of an estimate its solver stopped short of (docs/uncertainty.md, "Stopped short").

A stopping rule says the solver stopped moving, not that it reached the optimum:
Levenberg-Marquardt's damping ``lambda diag(J^T J)`` all but stops it along a direction the
data see only weakly (scaled singular value ~1e-7: nearly parallel axes, d2 and d3 with
nothing fixed), and the error change (2.26) then meets its tolerance. The Gauss-Newton step
``(J^T J)^+ J^T r`` from the estimate, over the directions the rank counts, is zero at an
optimum whatever ended the solve; measured in each parameter's sigma it says how far the
estimate is from it, to first order.
"""

from __future__ import annotations

import math

import numpy as np

from calib.covariance import SCALED_CRB_WARNING, Uncertainty, gauss_newton_step, uncertainty
from calib.model import CalibrationModel
from calib.parameters import ct_from_transform
from calib.robust import effective_cost
from calib.uncertainty import jacobian_sums

SHORT_STEP_SIGMAS = 0.1
"""A converged solve whose Gauss-Newton step from the estimate moves a parameter by more than
this many of its own sigmas (over the identifiable directions) stopped short of the optimum:
it is polished (``POLISH_STEPS``), and if it still is, ``Status.STOPPED_SHORT``.

At an optimum the step is zero up to rounding; the default tolerances end 1e-4-1e-3
sigma from it (measured on the bench problem and the test suite's robots). A tolerance set
loose (``--eps-f 1``: one step, "converged") left estimates 2.3 sigma off (the CSV audit).
"""
POLISH_STEPS = 5
"""Gauss-Newton steps at most after a converged solve that stopped short (:func:`line_search`)."""
POLISH_TO_SIGMAS = 0.01
"""Once polishing, it goes on until no parameter moves by more than this many sigmas."""
ROUNDING_RESIDUAL_M = 1e-10
"""Below this rms position residual (sqrt(s^2) sigma_p) the residuals are rounding (exact data), and
so is the step. Relative to the stated sigma (s^2 < 1e-6, before) it switched the test off for a
sigma_p stated 1000 times too large (mm written as m: 0.46 sigma off, "converged"; the convergence
audit of 2026-12-24)."""


def well_seen(free: tuple[str, ...] | list[str], std: dict[str, float], scaled_crb: dict[str, float]) -> np.ndarray:
    """Which parameters a move is measured on, in their sigma: a finite, positive sigma and a scaled
    CRB at most :data:`calib.covariance.SCALED_CRB_WARNING` (along a barely seen direction the cost
    is flat to the noise), shape (len(free),), bool."""
    sigma = np.array([std.get(n, math.inf) for n in free], dtype=float)
    crb = np.array([scaled_crb.get(n, math.inf) for n in free], dtype=float)
    return np.isfinite(sigma) & (sigma > 0) & (crb <= SCALED_CRB_WARNING)


def fit_scales(
    sums, free: tuple[str, ...], n_eq: int, weighted_cost: float, effective_cost_: float | None
) -> tuple[np.ndarray, Uncertainty, Uncertainty | None]:
    """The R factor the step is taken on, its fit's uncertainty (with the step) and the reported one.

    Args:
        sums: The statistics' pass over J (:func:`calib.uncertainty.jacobian_sums`).
        free: The free parameters, in J's column order.
        n_eq: Number of independent equations N r.
        weighted_cost: sum_i w_i ||r_i||^2 at the estimate (S for least squares).
        effective_cost_: Under a robust loss the M-estimator's cost
            (:func:`calib.robust.effective_cost`), whose uncertainty calibrate reports; None
            for least squares (the fit's is the reported one).

    Returns:
        (R, the fit's uncertainty, the reported uncertainty or None).
    """
    R = sums.r_factor if sums.weighted_r_factor is None else sums.weighted_r_factor
    scale = uncertainty(R, free, weighted_cost, n_eq, sums.gradient)
    reported = None if effective_cost_ is None else uncertainty(sums.r_factor, free, effective_cost_, n_eq)
    return R, scale, reported


def short_step(
    scale: Uncertainty, free: tuple[str, ...], R: np.ndarray, gradient: np.ndarray, sigma_p: float,
    reported: Uncertainty | None = None,
) -> tuple[str, float, np.ndarray, float]:
    """The Gauss-Newton step from the estimate, the free parameter it moves most and by how many
    of its sigmas, and the variance factor of the fit the step is on.

    The step is over the directions the rank counts (:func:`calib.covariance.gauss_newton_step`,
    from the R factor the statistics have anyway). Only what the data see well is measured and
    moved: a kinematic parameter of a null-space group, or one the data barely see (scaled CRB
    above :data:`calib.covariance.SCALED_CRB_WARNING`, which calibrate warns about), is held, and
    the step is the least-squares one of the others (CT among them: the generic scheme's CT
    takes the held one's share; holding it after the full step left CT off its optimum, the
    convergence audit). Each other parameter's move is measured in its reported sigma. ("", 0,
    zeros, 1) when no parameter is measured or the residuals are rounding (exact data).

    Args:
        scale: :func:`calib.covariance.uncertainty` of the fit the step is on (IRLS-weighted
            under a robust loss), with its ``step``.
        free: The free parameters, in J's column order.
        R: That fit's R factor (of W^1/2 J under a robust loss).
        gradient: Its J^T r (sum_i w_i J_i^T r_i), shape (n,).
        sigma_p: The stated position noise [m].
        reported: The uncertainty calibrate reports, if not ``scale``'s (a robust loss: the
            M-estimator's scale; the weighted fit's sigma was 2-35 times larger, the audit).
    """
    factor = scale.variance_factor if scale.dof > 0 else 1.0
    std = np.array([(reported or scale).std[n] for n in free], dtype=float)
    # Along a direction the data see barely the cost is flat to the noise: polishing walked d2 and d3
    # of a pair 0.2 mrad from parallel 7 m along it (sigma 101 m) in five steps, each lowering the cost a
    # little, which turned a2's sigma 15 times larger at the new point.
    trusted = well_seen(free, (reported or scale).std, scale.scaled_crb)
    known = np.flatnonzero(trusted)
    if not known.size or not math.sqrt(max(factor, 0.0)) * sigma_p > ROUNDING_RESIDUAL_M:
        return "", 0.0, np.zeros(len(free)), 1.0
    held = np.array([not n.startswith("ct_") and not t for n, t in zip(free, trusted, strict=True)], dtype=bool)
    if held.any():
        step = np.zeros(len(free))
        step[~held] = gauss_newton_step(R[:, ~held], np.asarray(gradient)[~held])
    else:
        step = np.zeros(len(free)) if scale.step is None else scale.step.copy()
    ratio = np.abs(step[known]) / std[known]
    worst = int(np.argmax(ratio))
    return free[known[worst]], float(ratio[worst]), step, factor


def line_search(
    model: CalibrationModel, beta: np.ndarray, free_idx: np.ndarray, step: np.ndarray, weights: np.ndarray,
    pose_weights: np.ndarray | None, scheme: str, least: float,
) -> tuple[np.ndarray, float, float] | None:
    """The estimate moved by the step, halved until it lowers the cost by more than ``least``.

    The cost is the IRLS-weighted one with the final weights; the nested scheme registers CT
    again at the new kinematic parameters (with the pose weights). On the bench's ``--fix
    none`` solve the full first step raised the cost (it is curved on the way), and half of it
    and two full ones reached the optimum (0.46, 0.25, 0.057, then 0 sigma). Where no fraction
    of the step lowers the cost by ``least`` (the cost of a 0.01-sigma move: a valley curved
    beyond the step's reach) the estimate stays where it is, and calibrate says so if it is
    still short.

    Args:
        model: The (unweighted) model of the data.
        beta: The estimate, full vector, shape (n_all,).
        free_idx: Indices of the free parameters, shape (n,).
        step: :func:`short_step`'s step, shape (n,).
        weights: Per-pose weights of the cost (ones for least squares), shape (N,).
        pose_weights: The registration's pose weights (None for least squares).
        scheme: "nested" or "generic".
        least: The decrease a step must reach [whitened cost].

    Returns:
        (the new estimate, its cost, the fraction of the step taken), or None if no step down
        to 1/64 of it lowers the cost by ``least``.
    """
    r = model.residual(beta)
    w = np.repeat(weights, r.size // model.data.n_poses)
    cost = float(np.sum(w * r * r))
    weighted = model if pose_weights is None or scheme != "nested" else \
        CalibrationModel(model.robot, model.data, pose_weights, check=False)
    t = 1.0
    while t >= 1.0 / 64:
        new = beta.copy()
        new[free_idx] += t * step
        if scheme == "nested":
            new[model.n_kin :] = ct_from_transform(weighted.register(new[: model.n_kin]).T_cmm_base,
                                                   model.robot.measurement.euler)
        r_new = model.residual(new)
        cost_new = float(np.sum(w * r_new * r_new))
        if cost_new < cost - least:
            return new, cost_new, t
        t /= 2.0
    return None


def polish(
    model: CalibrationModel, beta: np.ndarray, free: tuple[str, ...], free_idx: np.ndarray, weights: np.ndarray,
    pose_weights: np.ndarray | None, scheme: str, loss: str, k: float = 0.0,
) -> np.ndarray:
    """The estimate polished by up to ``POLISH_STEPS`` steps (:func:`short_step`, :func:`line_search`)
    if it stopped short of the optimum, for a re-solve (a bootstrap replicate, a fold) that has no
    statistics pass of its own. A bootstrap of a nearly dependent pair (d2 and d3, sigma 101 m)
    restarted every replicate from the estimate, where LM's damping held the pair: std_bootstrap
    9.3e-6 m (the CSV audit of 2026-12-24).

    Args:
        model: The (unweighted) model of the data.
        beta: The re-solve's estimate, full vector, shape (n_all,).
        free: The free parameters' names, in free_idx's order.
        free_idx: Their indices, shape (n,).
        weights: Per-pose IRLS weights (ones for least squares), shape (N,).
        pose_weights: The registration's pose weights (None for least squares).
        scheme: "nested" or "generic".
        loss: The robust loss.
        k: Its scale [whitened units] (:attr:`calib.robust.RobustSolve.k`).

    Returns:
        The polished estimate (``beta`` itself when it was at its optimum).
    """
    n_eq = model.data.n_poses * model.robot.measurement.effective_dimension
    r_eff = model.robot.measurement.effective_dimension
    for polish_step in range(POLISH_STEPS):
        r, J = model.jacobian_rows(beta, free_idx)
        sums = jacobian_sums(J, r, weights, loss, r_eff)
        block = r.size // model.data.n_poses
        R, scale, reported = fit_scales(sums, free, n_eq, float(np.sum(np.repeat(weights, block) * r * r)),
                                        None if loss == "linear" else effective_cost(r, block, r_eff, loss, k))
        _, short, step, factor = short_step(scale, free, R, sums.gradient, model.robot.measurement.sigma_p, reported)
        if short <= (SHORT_STEP_SIGMAS if polish_step == 0 else POLISH_TO_SIGMAS):
            break
        moved = line_search(model, beta, free_idx, step, weights, pose_weights, scheme, POLISH_TO_SIGMAS**2 * factor)
        if moved is None:
            break
        beta = moved[0]
    return beta
