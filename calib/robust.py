"""Outliers: robust losses by IRLS, per-pose standardized residuals, outlier flags.

See docs/uncertainty-robust.md for the formulas and the constants.

All quantities here are in *whitened* units: the model's residual is already
``r = (y - f) / sigma`` (calib/model.py), so a pose block ``r_i`` (3 rows for P, 6 for
PZ, 12 for T) has ``E ||r_i||^2 = r_eff`` (Table 5.3: 3, 5, 6) under the stated noise.
The loss acts on the per-pose norm ``s_i = ||r_i||``, so a blunder in one coordinate of
a pose takes the whole pose down with it, which is what one wrong device reading is.

Robust loss (IRLS). Minimize ``sum_i rho(s_i)``. Its stationarity condition
``sum_i w(s_i) J_i^T r_i = 0`` with ``w(s) = rho'(s) / s`` is that of a weighted least-
squares problem, so we solve a sequence of weighted problems with the *same* solver and
exact Jacobians: rows of pose i are multiplied by ``sqrt(w_i)`` (residual and Jacobian),
the weights are recomputed from the new estimate between solves, until they settle.
The first solve is the plain least-squares one (w = 1); a redescending loss (Cauchy)
starts from the Huber solution, since it has local minima.

Threshold ``k = sqrt(chi2_{r_eff}.ppf(0.99))`` (3.37 for P, 3.88 for PZ, 4.10 for T): the
99 % point of a clean pose's norm ``s_i``, so 99 % of clean poses keep weight 1 under
Huber (efficiency near least squares), while a 2 mm blunder at sigma_p = 20 um
(s = 100) gets weight 0.03 and a 20 mm one 0.003.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import numpy as np

from calib.chisquare import chi2_isf
from calib.errors import ParameterError
from calib.solvers import SolveResult, SolverOptions, solve

LOSSES = ("linear", "huber", "cauchy", "soft_l1")
THRESHOLD_QUANTILE = 0.99  # Huber/Cauchy/soft-l1 scale: this quantile of a clean pose's norm
OUTLIER_K = 10.0  # flag t_i > median(t) + OUTLIER_K * MAD(t); docs/uncertainty-robust.md
OUTLIER_FLOOR = 3.0  # and t_i above this (3 sigma per axis): exact data's MAD is rounding
WEIGHT_TOL = 1e-6  # weights settled: max |w_new - w_old| below this
MAX_REWEIGHTINGS = 100


def check_loss(loss: str) -> None:
    """Raise ParameterError unless ``loss`` is one of :data:`LOSSES`."""
    if loss not in LOSSES:
        raise ParameterError(f"unknown loss '{loss}'; expected one of {', '.join(LOSSES)}")


@functools.cache
def threshold(r_eff: int) -> float:
    """Loss scale k in whitened units: the 99 % point of a clean pose's norm ``||r_i||``.

    Args:
        r_eff: Effective equations per pose (Table 5.3: P 3, PZ 5, T 6).

    Returns:
        k [whitened units, i.e. multiples of sigma].
    """
    return float(np.sqrt(chi2_isf(1.0 - THRESHOLD_QUANTILE, r_eff)))


def loss_weights(s: np.ndarray, loss: str, k: float) -> np.ndarray:
    """IRLS weights w(s) = rho'(s)/s of the per-pose norms.

    ``rho`` (with z = s^2/k^2): linear s^2; huber s^2 for s <= k else 2 k s - k^2;
    cauchy k^2 log(1 + z); soft_l1 2 k^2 (sqrt(1 + z) - 1).

    Args:
        s: Per-pose whitened residual norms, shape (N,).
        loss: One of :data:`LOSSES`.
        k: Scale [whitened units].

    Returns:
        Weights in (0, 1], shape (N,).
    """
    check_loss(loss)
    s = np.asarray(s, dtype=float)
    if loss == "linear":
        return np.ones_like(s)
    if loss == "huber":
        return np.where(s <= k, 1.0, k / np.maximum(s, k))
    z = (s / k) ** 2
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    return 1.0 / np.sqrt(1.0 + z)  # soft_l1


def weights_and_slopes(r: np.ndarray, block: int, loss: str, k: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pose: the norm s, the IRLS weight w(s) and s w'(s), each shape (N,).

    ``s w'`` is 0 for linear and inside Huber's k, ``-w`` outside it (w = k / s), ``-2 z w^2``
    for Cauchy and ``-z w^3`` for soft_l1 (z = s^2 / k^2).
    """
    s = pose_norms(r, block)
    w = loss_weights(s, loss, k)
    z = (s / k) ** 2
    if loss == "linear":
        s_dw = np.zeros_like(s)
    elif loss == "huber":
        s_dw = np.where(s <= k, 0.0, -w)
    elif loss == "cauchy":
        s_dw = -2.0 * z * w**2
    else:  # soft_l1: w = (1 + z)^-1/2
        s_dw = -z * w**3
    return s, w, s_dw


def effective_cost(r: np.ndarray, block: int, r_eff: int, loss: str, k: float) -> float:
    """The cost whose variance factor makes ``s^2 (J^T J)^-1`` an M-estimator's covariance.

    For the estimating equation sum_i J_i^T psi(r_i) = 0 with psi(r) = w(s) r, s = ||r||,
    Huber's asymptotic covariance (Robust Statistics, 1981, 7.6) is, with leverages small,
    ``[sum psi^2 / (m - n)] / [mean psi']^2 (J^T J)^-1``: here ``sum_i w_i^2 s_i^2`` and
    the mean over rows of the trace of d psi / d r = w I + s w'(s) u u^T (u = r / s),
    ``sum_i (r_eff w_i + s_i w'(s_i)) / (N r_eff)``. It returns ``sum psi^2 / (mean psi')^2``
    (the cost S itself for the linear loss). The weighted cost sum w_i s_i^2 it replaces
    counts a Huber blunder as k s_i (3.5 times too large a sigma with five 10 mm blunders at
    20 um), and a Cauchy fit of clean data at 0.7 of its variance (sigmas ~18 % optimistic).

    Args:
        r: Whitened residual at the estimate (unweighted), pose-major, shape (N * block,).
        block: Rows per pose.
        r_eff: Effective equations per pose.
        loss: One of :data:`LOSSES`.
        k: The loss scale [whitened units].
    """
    s, w, s_dw = weights_and_slopes(r, block, loss, k)
    dpsi = float(np.sum(r_eff * w + s_dw)) / (s.size * r_eff)
    return float(np.sum((w * s) ** 2)) / dpsi**2


def robust_variance_factor(r: np.ndarray, block: int, r_eff: int) -> float:
    """The data's own noise scale squared, in units of the stated one, from the median pose.

    ``median_i ||r_i||^2 / median(chi^2_{r_eff})``: 1 for residuals at the stated noise (a
    little less with the leverage), unmoved by up to half the poses being blunders. Under a
    robust loss it is what tells a stated sigma far below the data's noise: every pose then
    lies beyond the loss's threshold, a redescending loss fits a subset (Cauchy: 4 of the
    variance factor with the noise at 100 x sigma, the std 100 x too small) and
    :func:`effective_cost` cannot see it.

    Args:
        r: Whitened residual at the estimate (unweighted), pose-major, shape (N * block,).
        block: Rows per pose.
        r_eff: Effective equations per pose.
    """
    return float(np.median(pose_norms(r, block) ** 2)) / chi2_isf(0.5, r_eff)


def m_estimator_bread(J: np.ndarray, r: np.ndarray, block: int, loss: str, k: float) -> np.ndarray:
    """The M-estimator's bread: sum_i J_i^T (d psi / d r_i) J_i, shape (n, n).

    psi(r) = w(s) r with s = ||r||, so d psi / d r = w I + s w'(s) u u^T (u = r / s) and the
    bread is ``sum_i w_i J_i^T J_i + sum_i (w_i' / s_i) (J_i^T r_i)(J_i^T r_i)^T``. IRLS's
    weighted normal matrix is its first term; the second (<= 0) is what a redescending loss
    (Cauchy) takes away where the weights fall with s.

    Args:
        J: Whitened Jacobian at the estimate, shape (m, n), pose-major rows.
        r: Whitened residual (unweighted), shape (m,).
        block: Rows per pose.
        loss: One of :data:`LOSSES`.
        k: The loss scale [whitened units].
    """
    s, w, s_dw = weights_and_slopes(r, block, loss, k)
    N = s.size
    Jb = J.reshape(N, block, -1)
    g = np.einsum("ijn,ij->in", Jb, r.reshape(N, block))  # J_i^T r_i, (N, n)
    coef = np.where(s > 0, s_dw / np.maximum(s, np.finfo(float).tiny) ** 2, 0.0)  # w' / s = s w' / s^2
    return np.einsum("i,ijn,ijm->nm", w, Jb, Jb) + (g * coef[:, None]).T @ g


def pose_norms(r: np.ndarray, block: int) -> np.ndarray:
    """Per-pose norm of a pose-major whitened residual, shape (N,)."""
    return np.linalg.norm(np.asarray(r).reshape(-1, block), axis=1)


def weighted(fun, fun_jac, w: np.ndarray, block: int):
    """Residual and Jacobian callables with the rows of pose i scaled by sqrt(w_i).

    Args:
        fun: x -> r, shape (m,).
        fun_jac: x -> (r, J) (J of shape (m, n)); any further returned items are dropped.
        w: Per-pose weights, shape (N,) with N = m / block.
        block: Rows per pose.

    Returns:
        (fun_w, fun_jac_w) with the exact Jacobian of the weighted residual.
    """
    sw = np.repeat(np.sqrt(w), block)

    def fun_w(x):
        return sw * fun(x)

    def fun_jac_w(x):
        out = fun_jac(x)
        return sw * out[0], sw[:, None] * out[1]

    return fun_w, fun_jac_w


@dataclass(frozen=True)
class RobustSolve:
    """Outcome of :func:`robust_solve`.

    Attributes:
        solve: The combined solve: x and cost of the last weighted solve (cost is the
            weighted S = sum_i w_i ||r_i||^2), iterations/times/history summed over all
            solves, initial cost and status from the first and last solve.
        weights: Final per-pose weights, shape (N,) (ones for the linear loss).
        reweightings: Number of weighted solves after the least-squares one.
        settled: Whether the weights settled (max change < WEIGHT_TOL).
        k: Loss scale [whitened units].
        last_move: The last weighted solve's change of x, shape (n,) [SI]; zeros when no
            reweighting happened. Where the weights did not settle it says how far the
            estimate still moves from one reweighting to the next.
        previous_move: The one before, shape (n,) [SI] (zeros likewise): with ``last_move``
            the rate at which the moves shrink.
    """

    solve: SolveResult
    weights: np.ndarray
    reweightings: int
    settled: bool
    k: float
    last_move: np.ndarray | None = None
    previous_move: np.ndarray | None = None

    @property
    def pose_weights(self) -> np.ndarray | None:
        """The weights, or None when no reweighting happened (plain least squares)."""
        return None if self.reweightings == 0 else self.weights


START_PASSES = 3
"""Passes of :func:`start_weights` (each re-solves the start's registration with the weights)."""


def start_weights(r0: np.ndarray, block: int, r_eff: int, k: float, residual_with=None) -> np.ndarray:
    """The first solve's weights: Huber's at the start's own scale (docs/uncertainty-robust.md, "The start").

    A least-squares first solve is dragged by a gross blunder (one pose 30-1000 m off among 200: metres,
    after which every clean pose lay beyond k and IRLS never came back, the robust-loss audit). At the
    start the residuals are the nominal's errors, far above the noise, so the threshold is k times the
    start's scale c (the median pose's, ``robust_variance_factor`` as a standard deviation, at least 1):
    a blunder then pulls the first solve no more than a pose at k c, and poses within k c keep weight 1.
    A registration at the start (the nested scheme's closed form, the generic scheme's start CT) is
    pulled by the blunder too, so it is weighted in turn (``residual_with``), :data:`START_PASSES` times.

    Args:
        r0: Whitened residual at the start, pose-major, shape (N * block,).
        block: Rows per pose.
        r_eff: Effective equations per pose.
        k: The loss scale [whitened units].
        residual_with: ``w -> r``, the start's residual with its registration weighted by the
            per-pose weights w, shape (N,); None: the start has no registration to weight.

    Returns:
        Weights, shape (N,): all 1 where no pose lies beyond k c.
    """
    w = np.ones(r0.size // block)
    for _ in range(START_PASSES):
        c = max(1.0, math.sqrt(robust_variance_factor(r0, block, r_eff)))
        w_new = loss_weights(pose_norms(r0, block) / c, "huber", k)
        if np.max(np.abs(w_new - w)) < WEIGHT_TOL:
            break
        w = w_new
        if residual_with is None:
            break
        r0 = residual_with(w)
    return w


def robust_solve(
    fun,
    fun_jac,
    x0: np.ndarray,
    options: SolverOptions,
    trial_jacobian: bool,
    loss: str,
    n_poses: int,
    r_eff: int,
    reweighted=None,
) -> RobustSolve:
    """Minimize sum_i rho(||r_i(x)||) by IRLS around :func:`calib.solvers.solve`.

    Args:
        fun, fun_jac: Whitened residual and (r, J) callables as for :func:`solve`.
        x0: Initial parameters, shape (n,).
        options: Solver options (used for every weighted solve).
        trial_jacobian: As for :func:`solve`.
        loss: One of :data:`LOSSES`; "linear" is exactly one :func:`solve` call.
        n_poses: Number of poses N; the residual has m = N * block rows, pose-major.
        r_eff: Effective equations per pose (sets k, :func:`threshold`).
        reweighted: Optional ``w -> (fun, fun_jac)``: the unweighted residual callables of a
            model whose closed-form parts depend on the weights (the nested scheme's
            registration, ``CalibrationModel(..., pose_weights=w)``). None: ``fun``,
            ``fun_jac`` do not depend on the weights (generic scheme).

    Returns:
        The :class:`RobustSolve`.
    """
    check_loss(loss)
    k = threshold(r_eff)
    if loss == "linear" or x0.size == 0:
        sol = solve(fun, fun_jac, x0, options, trial_jacobian=trial_jacobian)
        return RobustSolve(sol, np.ones(n_poses), 0, True, k, np.zeros_like(sol.x), np.zeros_like(sol.x))
    r0 = fun(x0)
    block = r0.size // n_poses
    w = start_weights(r0, block, r_eff, k, None if reweighted is None else lambda w: reweighted(w)[0](x0))
    base_fun, base_jac = (fun, fun_jac) if reweighted is None or np.all(w == 1.0) else reweighted(w)
    fw, fjw = weighted(base_fun, base_jac, w, block)
    sol = solve(fw, fjw, x0, options, trial_jacobian=trial_jacobian)
    first = replace(sol, initial_cost=float(r0 @ r0))  # the cost before: least squares' at the start
    parts = [sol]
    x = sol.x
    last_move = previous_move = np.zeros_like(x)
    settled = False
    count = 0
    stages = ("huber", loss) if loss == "cauchy" else (loss,)
    for stage in stages:
        settled = False
        for _ in range(MAX_REWEIGHTINGS):
            w_new = loss_weights(pose_norms(base_fun(x), block), stage, k)
            if np.max(np.abs(w_new - w)) < WEIGHT_TOL:
                settled = True
                break
            w = w_new
            if reweighted is not None:
                base_fun, base_jac = reweighted(w)
            fw, fjw = weighted(base_fun, base_jac, w, block)
            sol = solve(fw, fjw, x, options, trial_jacobian=trial_jacobian)
            parts.append(sol)
            previous_move, last_move = last_move, sol.x - x
            x = sol.x
            count += 1
    combined = replace(
        sol,
        iterations=sum(p.iterations for p in parts),
        initial_cost=first.initial_cost,
        time_s=sum(p.time_s for p in parts),
        jacobian_time_s=sum(p.jacobian_time_s for p in parts),
        n_jacobian=sum(p.n_jacobian for p in parts),
        history=tuple(h for p in parts for h in p.history),
        setup_time_s=first.setup_time_s,
    )
    return RobustSolve(combined, w, count, settled, k, last_move, previous_move)


def standardized_residuals(
    r: np.ndarray,
    J: np.ndarray | None,
    block: int,
    r_eff: int,
    weights: np.ndarray | None = None,
    inverse: np.ndarray | None = None,
    leverage: np.ndarray | None = None,
) -> np.ndarray:
    """Per-pose standardized residual t_i = ||r_i|| / sqrt(r_eff - w_i tr(J_i A^-1 J_i^T)).

    ``A = sum_i w_i J_i^T J_i``; ``w_i tr(J_i A^-1 J_i^T)`` is the pose's leverage (the
    trace of its diagonal block of the hat matrix), so under the noise model
    ``E ||r_i||^2 = r_eff - leverage`` (linearized) and a clean pose has t_i of about 1
    (t_i^2 is roughly chi2_{r_eff} / r_eff). The block analogue of r_i / sqrt(1 - h_ii).

    Args:
        r: Whitened residual at the optimum (unweighted), shape (m,).
        J: Whitened model Jacobian of the free parameters (generic scheme), shape (m, n);
            None when ``leverage`` is given.
        block: Rows per pose.
        r_eff: Effective equations per pose.
        weights: Per-pose IRLS weights, shape (N,), or None (all 1).
        inverse: ``normal_inverse(weighted_normal_matrix(J, block, weights)).inverse``
            (A^-1) if the caller has it.
        leverage: Each row's leverage (:func:`row_leverages` of its weighted row), shape (m,),
            if the caller has it (read from J's rows by blocks: calib.uncertainty.diagnose).

    Returns:
        t, shape (N,) [dimensionless].
    """
    N = r.size // block
    if leverage is None:
        assert J is not None
        A_inv = normal_inverse(weighted_normal_matrix(J, block, weights)).inverse if inverse is None else inverse
        leverage = np.empty(J.shape[0])
        for rows in row_chunks(N, block):  # chunks bound the (rows, n) temporaries on large sets
            leverage[rows] = row_leverages(weighted_rows(J, rows, block, weights), A_inv)
    denom = np.maximum(r_eff - leverage.reshape(N, block).sum(axis=1), 1e-3 * r_eff)
    return pose_norms(r, block) / np.sqrt(denom)


def row_leverages(Jw: np.ndarray, inverse: np.ndarray) -> np.ndarray:
    """The leverage j A^-1 j^T of each weighted row j of J, shape (rows,).

    Args:
        Jw: Rows of sqrt(W) J, shape (rows, n).
        inverse: A^-1 (:func:`normal_inverse`), shape (n, n).
    """
    return ((Jw @ inverse) * Jw).sum(axis=1)


CHUNK_ROWS = 1 << 16  # rows of J handled at once by the post-solve statistics (~20 MB at n = 40)


def row_chunks(n_poses: int, block: int, rows: int = CHUNK_ROWS) -> list[slice]:
    """Slices of whole poses covering the m = n_poses * block rows, each at most ~``rows``."""
    per = max(1, rows // block)
    return [slice(i * block, min(i + per, n_poses) * block) for i in range(0, n_poses, per)]


def weighted_rows(J: np.ndarray, rows: slice | np.ndarray, block: int, weights: np.ndarray | None) -> np.ndarray:
    """sqrt(w_i) times the given rows of J (rows of pose i = row // block); J's rows if unweighted."""
    if weights is None:
        return J[rows]
    index = np.arange(J.shape[0])[rows]
    return np.sqrt(np.asarray(weights, dtype=float))[index // block][..., None] * J[rows]


def weighted_normal_matrix(J: np.ndarray, block: int, weights: np.ndarray | None) -> np.ndarray:
    """sum_i w_i J_i^T J_i, shape (n, n); J^T J exactly when unweighted."""
    if weights is None:
        return J.T @ J
    A = np.zeros((J.shape[1], J.shape[1]))
    for rows in row_chunks(J.shape[0] // block, block):
        Jc = weighted_rows(J, rows, block, weights)
        A += Jc.T @ Jc
    return A


def flag_outliers(t: np.ndarray, k: float = OUTLIER_K) -> np.ndarray:
    """Poses whose standardized residual exceeds median + k MAD (MAD unscaled) and
    :data:`OUTLIER_FLOOR`.

    With k = 10 a clean pose is flagged with probability 3e-8 (P), 1e-8 (PZ, T) under
    the noise model; the threshold lies near a pose norm of 6 sigma (a blunder of 8 sigma is
    flagged in 92 % of cases, of 10 sigma in 99.8 %: docs/uncertainty-robust.md). The floor
    matters only where the MAD is tiny: on exact data, whose residuals are rounding, median
    + 10 MAD flagged 126 of 900 rows of 1e-15 m.

    Args:
        t: Standardized residuals, shape (N,).
        k: Multiple of the median absolute deviation.

    Returns:
        Boolean mask, shape (N,).
    """
    t = np.asarray(t, dtype=float)
    med = float(np.median(t))
    mad = float(np.median(np.abs(t - med)))
    return (t > med + k * mad) & (t > OUTLIER_FLOOR)


NULL_EIGENVALUE = 1e-12  # eigenvalue of the unit-diagonal normal matrix treated as zero
NULL_SHARE = 1e-3  # a parameter whose squared share in the null space exceeds this is unidentifiable


@dataclass(frozen=True)
class NormalInverse:
    """Rank-revealing (pseudo-)inverse of a normal matrix J^T J and its null-space parameters.

    Attributes:
        inverse: (J^T J)^+, shape (n, n) [parameter units squared].
        null: Mask of the parameters with a share in the numerical null space, shape (n,):
            their variance is unbounded, report std = inf (JSON null), not the
            pseudo-inverse's.
    """

    inverse: np.ndarray
    null: np.ndarray


def r_factor_inverse(R: np.ndarray, tol: float) -> NormalInverse:
    """:class:`NormalInverse` of R^T R from the SVD of R (an R factor of J, shape (k, n)).

    The covariance's rank test (:func:`calib.covariance.uncertainty`): on the column-scaled R,
    singular values below ``tol`` times the largest are dropped, where the normal matrix's
    eigenvalues (:func:`normal_inverse`, 1e-12) drop everything under 1e-6 of it: a parameter
    the covariance gives a (large) finite sigma then had no sandwich sigma.

    Args:
        R: R factor (or any matrix with R^T R = J^T J), shape (k, n).
        tol: Relative singular-value threshold (:data:`calib.identifiability.TOL_SINGULAR`).
    """
    n = R.shape[1]
    norms = np.linalg.norm(R, axis=0)
    d = np.where(norms > 0, norms, 1.0)
    _, S, Vt = np.linalg.svd(R / d, full_matrices=True)
    S = np.concatenate([S, np.zeros(n - S.size)])  # fewer rows than columns: the rest is null
    keep = S > tol * max(S.max(initial=0.0), np.finfo(float).tiny)
    V = Vt.T
    inverse = (V[:, keep] / S[keep] ** 2) @ V[:, keep].T
    return NormalInverse(inverse / d[:, None] / d[None, :], (V[:, ~keep] ** 2).sum(axis=1) > NULL_SHARE)


def normal_inverse(A: np.ndarray) -> NormalInverse:
    """Pseudo-inverse and null-space parameters of A, from one eigendecomposition.

    On the unit-diagonal scaling of A, eigenvalues below NULL_EIGENVALUE x the largest
    are dropped (the Moore-Penrose inverse of the scaled matrix, scaled back); a parameter
    whose squared share in their eigenvectors exceeds NULL_SHARE is in the null space.

    Args:
        A: Normal matrix J^T J (or sum_i w_i J_i^T J_i), shape (n, n).

    Returns:
        The :class:`NormalInverse`.
    """
    d = np.sqrt(np.where(np.diag(A) > 0, np.diag(A), 1.0))
    lam, V = np.linalg.eigh(A / d[:, None] / d[None, :])
    limit = NULL_EIGENVALUE * max(lam.max(initial=0.0), np.finfo(float).tiny)
    keep, null = lam > limit, lam <= limit
    inverse = (V[:, keep] / lam[keep]) @ V[:, keep].T
    return NormalInverse(inverse / d[:, None] / d[None, :], (V[:, null] ** 2).sum(axis=1) > NULL_SHARE)
