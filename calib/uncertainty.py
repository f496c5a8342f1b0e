"""Uncertainty under model error: sandwich covariance, bootstrap, cross-validation.

See docs/uncertainty-robust.md for the formulas, the groupings and what none of these
can cover (the bias an unmodeled error puts into a parameter).

* :func:`sandwich` -- (3.26) with whitened residuals, the "meat"
  ``J^T W V_e W J`` estimated from the residuals themselves, clustered by configuration;
* :func:`bootstrap_std` -- resample whole configurations with replacement, re-solve;
* :func:`cross_validate` -- leave-configurations-out K-fold prediction error with the
  calibrated CT and kinematics (what a user gets at poses not used for calibration).

A *configuration* is a set of rows with identical joint values q (several tools or
payloads measured at one pose of the arm): their errors share the unmodeled part, so
they are resampled, held out and clustered together.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from calib.data import Measurements
from calib.errors import CalibError, ParameterError
from calib.identifiability import TOL_SINGULAR, StackedR
from calib.leverage import inverse_sqrt_apply
from calib.metrics import direction_errors, position_errors
from calib.model import CalibrationModel, JacobianRows, Prediction
from calib.parameters import ct_from_transform
from calib.robot import Robot
from calib.robust import (
    CHUNK_ROWS,
    OUTLIER_K,
    flag_outliers,
    m_estimator_bread,
    normal_inverse,
    r_factor_inverse,
    robust_solve,
    row_leverages,
    standardized_residuals,
    threshold,
    weighted_normal_matrix,
)
from calib.solvers import SolverOptions


def configurations(q: np.ndarray) -> np.ndarray:
    """Configuration label of each row: rows with identical joint values share one.

    Args:
        q: Joint values, shape (N, h).

    Returns:
        Labels 0..G-1 in order of first appearance, shape (N,).
    """
    q = np.asarray(q)
    # Rows in lexicographic order (a stable sort: equal rows keep data order), then runs of
    # equal rows; compared by value as np.unique(axis=0) does (0.0 == -0.0), at a third of its cost.
    order = np.lexsort(q.T[::-1])
    sorted_q = q[order]
    starts = np.ones(q.shape[0], dtype=bool)
    starts[1:] = np.any(sorted_q[1:] != sorted_q[:-1], axis=1)
    first = order[starts]  # each configuration's first row
    relabel = np.empty_like(first)  # relabel by first appearance: stable, data-order labels
    relabel[np.argsort(first)] = np.arange(first.size)
    labels = np.empty_like(order)
    labels[order] = relabel[np.cumsum(starts) - 1]
    return labels


def repeated_rows(data: Measurements) -> np.ndarray:
    """Indices of the rows identical in every value to an earlier row (copies, not re-measurements).

    Rows are bucketed by an exact integer hash of their bits (wrapping uint64 arithmetic, so
    the same bits give the same hash in any order; ~50 ms for 200,000 rows, where a
    lexicographic sort of ~20 columns takes 1 s), then compared in full.

    Returns:
        Row indices in data order, shape (k,).
    """
    parts = [data.q, data.tool[:, None].astype(float), data.p, data.directions.reshape(data.n_poses, -1)]
    if data.tau is not None:
        parts.append(data.tau)
    M = np.ascontiguousarray(np.hstack(parts), dtype=np.float64)
    bits = M.view(np.uint64)
    mult = (np.arange(1, bits.shape[1] + 1, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15)) | np.uint64(1)
    with np.errstate(over="ignore"):
        h = (bits * mult).sum(axis=1, dtype=np.uint64)
    order = np.argsort(h, kind="stable")  # equal rows: data order, the first one first
    cand = np.flatnonzero(h[order[1:]] == h[order[:-1]])
    same = np.all(M[order[cand + 1]] == M[order[cand]], axis=1)
    return np.sort(order[cand[same] + 1])


@dataclass(frozen=True)
class Sandwich:
    """The clustered sandwich and what its residuals cannot show.

    Attributes:
        covariance: ``A^-1 B A^-1`` (3.26), shape (n, n).
        unseen: ``A^-1 U A^-1`` with ``U = sum_c J_c^T P_c J_c``, P_c the projector on the
            directions a configuration alone determines (eigenvalue of I - H_cc at most
            :data:`SINGULAR_LEVERAGE_GAP`: its residuals are zero there whatever the noise), shape
            (n, n): at unit variance, the part of the covariance's expectation that the residuals
            cannot estimate.
    """

    covariance: np.ndarray
    unseen: np.ndarray


SINGULAR_LEVERAGE_GAP = 1e-6  # an eigenvalue of I - H_cc at most this: the configuration alone determines it


def sandwich(
    r: np.ndarray,
    J: np.ndarray | JacobianRows,
    groups: np.ndarray,
    block: int,
    weights: np.ndarray | None = None,
    inverse: np.ndarray | None = None,
    visit: Callable[[np.ndarray, np.ndarray], None] | None = None,
    hat_inverse: np.ndarray | None = None,
) -> Sandwich:
    """Sandwich covariance (3.26) for whitened residuals, clustered by configuration.

    With W = I in whitened units, (3.26) is ``A^-1 B A^-1`` with ``A = J^T J`` and
    ``B = J^T V_e J``. V_e is estimated from the residuals at the optimum, one block per
    configuration c (errors of rows sharing q may be correlated):
    ``B = sum_c J_c^T rt_c rt_c^T J_c`` with ``rt_c = (I - H_cc)^(-1/2) r_c`` and
    ``H_cc = J_c A^-1 J_c^T`` (the leverage correction, CR2): for an exact model and
    whitened noise Cov(r_c) = (I - H)_cc, so E[B] = A and E[cov] = A^-1, the CRB.
    IRLS weights enter as sqrt(w) on the rows of r and J (the M-estimator sandwich).

    Clusters of equal size are taken in batches of at most ~CHUNK_ROWS rows, whose rows of J
    are cut (or built: :class:`calib.model.JacobianRows`) one batch at a time.

    Args:
        r: Whitened residual at the optimum, shape (m,).
        J: Whitened model Jacobian of the free parameters, shape (m, n), or its rows.
        groups: Configuration label per pose, shape (N,), N = m / block.
        block: Rows per pose.
        weights: Per-pose IRLS weights, shape (N,), or None.
        inverse: ``normal_inverse(weighted_normal_matrix(J, block, weights)).inverse``
            (A^-1) if the caller has it.
        visit: Called with each batch's row indices, shape (G_s, s), and weighted rows of J,
            shape (G_s, s, n): another statistic of the same rows (the leverages) without
            building them again.
        hat_inverse: ``(sum_i w_i J_i^T J_i)^-1`` when ``inverse`` is another bread (the
            M-estimator's, from psi'): the hat matrix whose eigenvalue 1 says a configuration alone
            determines a direction. That bread's H_cc has eigenvalues above 1 (Cauchy's psi' < w),
            which are no such direction (the statistics audit: 31 of 36 std_sandwich nulled).

    A configuration that alone determines a direction of the fit (6 configurations of 2
    tools, 6 rows each, against 29 parameters) has I - H_cc singular there, and its
    residuals are zero in that direction whatever its noise: CR2 cannot correct them, and B
    misses that variance (std_sandwich up to 3000 times below the CRB: the uncertainty
    audit). ``unseen`` is that part at unit variance.

    Returns:
        Covariance of the free parameters, shape (n, n) [parameter units squared], and its
        unseen part.
    """
    jac = J if isinstance(J, JacobianRows) else JacobianRows.of(J, block)
    rw = r if weights is None else np.repeat(np.sqrt(np.asarray(weights, float)), block) * r
    A_inv = normal_inverse(_normal_matrix(jac, weights)).inverse if inverse is None else inverse
    B = np.zeros_like(A_inv)
    U = np.zeros_like(A_inv)
    L = None  # A^-1 = L L^T, for clusters of more rows than parameters
    L_hat = None if hat_inverse is None else _root(hat_inverse)
    for rows, Jc in _cluster_batches(jac, np.asarray(groups), weights):
        if visit is not None:
            visit(rows, Jc)
        many = rows.shape[1] > A_inv.shape[0]  # more rows than parameters: corrected through A^-1's root
        if many and L is None:
            L = _root(A_inv)
        rt, unseen = _cr2_residuals(Jc, rw[rows], A_inv, L if many else None, unseen=L_hat is None)
        if L_hat is not None:  # the test on the true hat matrix, not on the bread's
            U_hat, _, singular = _hat_spectrum(Jc, L_hat)
            unseen = _unseen(Jc, U_hat, singular)
        g = np.einsum("gij,gi->gj", Jc, rt)  # (Gs, n)
        B += g.T @ g
        if unseen is not None:
            U += unseen
    return Sandwich(A_inv @ B @ A_inv, A_inv @ U @ A_inv)


def _normal_matrix(jac: JacobianRows, weights: np.ndarray | None) -> np.ndarray:
    """``sum_i w_i J_i^T J_i`` over J's blocks, shape (n, n)."""
    A = np.zeros((jac.n_columns, jac.n_columns))
    for poses in jac.blocks():
        A += weighted_normal_matrix(jac.rows(poses), jac.block, _pose_weights(weights, poses))
    return A


def _pose_weights(weights: np.ndarray | None, poses: slice) -> np.ndarray | None:
    """The weights of a block of poses, or None."""
    return None if weights is None else np.asarray(weights, float)[poses]


def _cluster_batches(
    jac: JacobianRows, groups: np.ndarray, weights: np.ndarray | None
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Configurations of equal size in batches of at most ~CHUNK_ROWS rows (one eigh call each).

    Yields:
        The batch's row indices, shape (G_s, s) (s = the size in rows), and its rows of
        sqrt(W) J, shape (G_s, s, n).
    """
    block, n = jac.block, jac.n_columns
    order = np.argsort(groups, kind="stable")  # poses by configuration, in data order within one
    counts = np.bincount(groups)
    counts = counts[counts > 0]
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    sw = None if weights is None else np.sqrt(np.asarray(weights, float))
    for count in np.unique(counts):
        members = order[(starts[counts == count][:, None] + np.arange(count)).ravel()].reshape(-1, count)
        size = count * block
        per = max(1, CHUNK_ROWS // size)
        for k in range(0, members.shape[0], per):
            poses = members[k : k + per]
            rows = (poses[..., None] * block + np.arange(block)).reshape(-1, size)
            Jc = jac.rows(poses.ravel()).reshape(poses.shape[0], size, n)
            yield rows, Jc if sw is None else sw[rows // block][..., None] * Jc


def _root(A: np.ndarray) -> np.ndarray:
    """L with A = L L^T for a symmetric positive semi-definite A (negative rounding clipped), shape (n, n)."""
    d, E = np.linalg.eigh(A)
    return E * np.sqrt(np.clip(d, 0.0, None))


def _hat_spectrum(Jc: np.ndarray, L: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The hat matrix H_cc = (J_c L)(J_c L)^T of a batch of clusters by its thin SVD J_c L = U S W^T:
    U, shape (G_s, s, min(s, n)); the eigenvalues 1 - S^2 of I - H_cc on U's columns; and which of them
    are singular (at most :data:`SINGULAR_LEVERAGE_GAP`: the cluster alone determines that direction)."""
    U, S, _ = np.linalg.svd(Jc @ L, full_matrices=False)
    lam = 1.0 - S**2
    return U, lam, lam <= SINGULAR_LEVERAGE_GAP


def _cr2_residuals(
    Jc: np.ndarray, rc: np.ndarray, A_inv: np.ndarray, L: np.ndarray | None, unseen: bool = True
) -> tuple[np.ndarray, np.ndarray | None]:
    """The leverage-corrected residuals rt_c = (I - H_cc)^(-1/2) r_c of a batch of clusters.

    Args:
        Jc: The clusters' weighted rows of J, shape (G_s, s, n).
        rc: Their weighted residuals, shape (G_s, s).
        A_inv: A^-1, shape (n, n).
        L: A^-1 = L L^T, shape (n, n), for clusters of more rows than parameters (s > n).
        unseen: Also sum what the clusters alone determine (False: the caller tests another hat matrix).

    Returns:
        rt, shape (G_s, s); and ``sum_c J_c^T P_c J_c`` over the directions P_c that a cluster
        alone determines (I - H_cc singular: no correction there), shape (n, n), or None if none
        does (or not asked).
    """
    size = Jc.shape[1]
    if L is None:
        H = (Jc @ A_inv) @ np.swapaxes(Jc, 1, 2)
        rt_cheb = inverse_sqrt_apply(H, rc)  # matrix-vector products (calib/leverage.py): I - H regular
        if rt_cheb is not None:
            return rt_cheb, None
        lam, V = np.linalg.eigh(np.eye(size) - H)
        singular = lam <= SINGULAR_LEVERAGE_GAP
        lam = np.where(singular, 1.0, lam)
        rt = np.einsum("gij,gj->gi", V, np.einsum("gji,gj->gi", V, rc) / np.sqrt(lam))
        return rt, _unseen(Jc, V, singular) if unseen else None
    # Many rows of one configuration (a tracker logging each pose many times): H_cc =
    # (J_c L)(J_c L)^T has rank <= n, so with J_c L = U S W^T (thin SVD)
    # (I - H_cc)^-1/2 = I + U ((1 - S^2)^-1/2 - 1) U^T: O(size n^2), not the eigh's O(size^3).
    U, lam, singular = _hat_spectrum(Jc, L)
    coef = np.where(singular, 0.0, 1.0 / np.sqrt(np.where(singular, 1.0, lam)) - 1.0)
    rt = rc + np.einsum("gij,gj->gi", U, coef * np.einsum("gji,gj->gi", U, rc))
    return rt, _unseen(Jc, U, singular) if unseen else None


def _unseen(Jc: np.ndarray, V: np.ndarray, singular: np.ndarray) -> np.ndarray | None:
    """``sum_c J_c^T V_c S_c V_c^T J_c`` for the columns S_c of V_c marked ``singular``, or None."""
    if not singular.any():
        return None
    g = np.einsum("gsn,gsk->gkn", Jc, V) * singular[..., None]  # (G_s, k, n): J_c^T v for each direction
    flat = g.reshape(-1, g.shape[-1])
    return flat.T @ flat


@dataclass(frozen=True)
class JacobianSums:
    """What one pass over the rows of the generic Jacobian gives the statistics after a solve.

    Attributes:
        r_factor: R of J = Q R (unweighted), shape (min(m, n), n): J's column inner products,
            for :func:`calib.covariance.uncertainty`.
        weighted_r_factor: R of W^1/2 J (the IRLS weights per pose), whose R^T R is
            ``sum_i w_i J_i^T J_i``, under a robust loss with weights; else None (r_factor).
        bread: The M-estimator's bread (:func:`calib.robust.m_estimator_bread`), shape (n, n),
            under a robust loss with weights; else None.
        gradient: J^T r, or under a robust loss with weights sum_i w_i J_i^T r_i (zero at the
            IRLS fixed point), shape (n,).
    """

    r_factor: np.ndarray
    weighted_r_factor: np.ndarray | None
    bread: np.ndarray | None
    gradient: np.ndarray


def jacobian_sums(
    jac: JacobianRows, r: np.ndarray, weights: np.ndarray | None = None, loss: str = "linear", r_eff: int = 3
) -> JacobianSums:
    """The :class:`JacobianSums` of J's rows, in one pass over its blocks.

    Args:
        jac: Rows of the whitened Jacobian of the free parameters, m x n.
        r: Whitened residual at the estimate (unweighted), shape (m,).
        weights: Per-pose IRLS weights, shape (N,), or None.
        loss: The robust loss (:data:`calib.robust.LOSSES`) the weights come from.
        r_eff: Effective equations per pose (the loss's scale, :func:`calib.robust.threshold`).
    """
    n, block = jac.n_columns, jac.block
    robust = loss != "linear" and weights is not None
    stack = StackedR(n)
    weighted = StackedR(n) if robust else None
    bread = np.zeros((n, n)) if robust else None
    gradient = np.zeros(n)
    for poses in jac.blocks():
        Jb = jac.rows(poses)
        rb = r[jac.row_range(poses)]
        stack.add(Jb)
        if weighted is not None and bread is not None:
            w = np.repeat(np.asarray(weights, float)[poses], block)
            weighted.add(Jb * np.sqrt(w)[:, None])
            bread += m_estimator_bread(Jb, rb, block, loss, threshold(r_eff))
            gradient += Jb.T @ (w * rb)
        else:
            gradient += Jb.T @ rb
    return JacobianSums(stack.result(), None if weighted is None else weighted.result(), bread, gradient)


@dataclass(frozen=True)
class Refit:
    """What a re-solve needs besides the data (see :func:`refit`).

    Attributes:
        robot: The robot.
        free_idx: Indices of the free parameters in the full vector, shape (n,).
        scheme: "nested" or "generic".
        jacobian: "exact" or "fd".
        solver: Solver options.
        loss: Robust loss name (calib.robust.LOSSES).
    """

    robot: Robot
    free_idx: np.ndarray
    scheme: str
    jacobian: str
    solver: SolverOptions
    loss: str = "linear"


def refit(spec: Refit, data: Measurements, beta_start: np.ndarray) -> np.ndarray:
    """Re-solve the calibration on ``data`` from ``beta_start`` with the same free set.

    The same scheme, Jacobian, solver and loss as the original solve (both schemes keep
    their exact Jacobians; the nested scheme re-registers CT in closed form).

    Args:
        spec: Scheme and free set.
        data: Measurements (a resample or a training fold).
        beta_start: Full parameter vector to start from (the estimate), shape (n_all,).

    Returns:
        The re-estimated full parameter vector, shape (n_all,).

    Raises:
        CalibError: the solve did not converge (or the data cannot fix the parameters).
    """
    r_eff = spec.robot.measurement.effective_dimension
    free_idx = spec.free_idx
    n_kin = beta_start.size - 6
    if spec.scheme == "generic":
        idx, base = free_idx, beta_start.copy()
    else:
        idx, base = free_idx[free_idx < n_kin], beta_start[:n_kin].copy()
    fun, jac = scheme_callables(spec, data, base, idx)
    reweighted = None
    if spec.scheme == "nested":
        reweighted = lambda w: scheme_callables(spec, data, base, idx, w)  # noqa: E731
    rs = robust_solve(fun, jac, base[idx], spec.solver, spec.jacobian == "exact", spec.loss, data.n_poses, r_eff,
                      reweighted)
    if not rs.solve.converged:
        raise CalibError(f"re-solve did not converge: {rs.solve.status}")
    if spec.scheme == "generic":
        beta = _put(base, idx, rs.solve.x)
    else:
        beta = beta_start.copy()
        beta[:n_kin] = _put(base, idx, rs.solve.x)
        reg = CalibrationModel(spec.robot, data, rs.pose_weights).register(beta[:n_kin])
        beta[n_kin:] = ct_from_transform(reg.T_cmm_base, spec.robot.measurement.euler)
    # Where the solver stopped short (a weakly seen direction), as calibrate does: else every replicate
    # stays where the estimate is along it (std_bootstrap 9.3e-6 m against a std of 101 m).
    from calib.polish import polish

    model = CalibrationModel(spec.robot, data)
    return polish(model, beta, tuple(model.layout.names[i] for i in free_idx), free_idx, rs.weights,
                  rs.pose_weights, spec.scheme, spec.loss, rs.k)


def scheme_callables(spec: Refit, data: Measurements, base: np.ndarray, idx: np.ndarray, weights=None):
    """Whitened residual and (r, J) callables of the free parameters x of one scheme.

    Args:
        spec: Scheme and Jacobian kind.
        data: Measurements.
        base: Full vector (generic) or kinematic vector (nested) that x is written into.
        idx: Indices of x in ``base``.
        weights: Per-pose weights for the nested scheme's registration, or None.

    Returns:
        (fun, fun_jac): x -> r and x -> (r, J), J = -dr/dx.
    """
    model = CalibrationModel(spec.robot, data, weights)
    if spec.scheme == "generic":
        fun = lambda x: model.residual(_put(base, idx, x))  # noqa: E731
        jac = lambda x: model.jacobian(_put(base, idx, x), idx)  # noqa: E731
    else:
        fun = lambda x: model.reduced_residual(_put(base, idx, x))  # noqa: E731
        jac = lambda x: model.reduced_jacobian(_put(base, idx, x), idx)[:2]  # noqa: E731
    if spec.jacobian == "fd":
        jac = lambda x: model.fd_jacobian(fun, x, np.arange(x.size))  # noqa: E731
    return fun, jac


def _put(base: np.ndarray, idx: np.ndarray, x: np.ndarray) -> np.ndarray:
    b = base.copy()
    b[idx] = x
    return b


def _rows_of(groups: np.ndarray) -> list[np.ndarray]:
    """The poses of every label 0..max(groups), in order: one stable sort, not a scan per label
    (200,000 configurations: quadratic, most of a 48 s bootstrap; the large-data audit)."""
    order = np.argsort(groups, kind="stable")
    return np.split(order, np.cumsum(np.bincount(groups, minlength=int(groups.max()) + 1))[:-1])


SANDWICH_MIN_CONFIGS = 3
"""Configurations below which ``std_sandwich`` is null (its middle term then rests on one score)."""
UNSEEN_SHARE = 0.1
"""A parameter's ``std_sandwich`` is null when more than this share of its expected sandwich variance
lies in directions single configurations determine (:attr:`Sandwich.unseen`): its residuals cannot show it."""
FEW_CONFIGS = 15
"""Configurations below which a warning calls ``std_sandwich`` and ``std_bootstrap`` rough
(docs/uncertainty-robust.md)."""


def undetermined(spec: Refit, data: Measurements, beta: np.ndarray) -> np.ndarray:
    """Mask of the free parameters (``spec.free_idx`` order) that ``data`` cannot determine at
    ``beta``: the covariance's rank test (:func:`calib.robust.r_factor_inverse`) on their
    generic Jacobian, from its R factor.

    A resample or a training fold with such a parameter that the whole data set determines
    is re-solved from the estimate, and the solver does not move along the direction the
    subset cannot see: the estimate fitted with every row then stays in it, and the rows
    left out leak into their own prediction (a 2-fold CV of 12 AR-607 poses, 18 equations
    per fold for 34 parameters, said 0.011 mm where unseen poses gave 0.114 mm: audit H).
    """
    _, J = CalibrationModel(spec.robot, data).jacobian(beta, spec.free_idx)
    R = np.asarray(np.linalg.qr(J, mode="r")) if J.shape[0] > J.shape[1] else J
    return r_factor_inverse(R, TOL_SINGULAR).null


@dataclass(frozen=True)
class Bootstrap:
    """Bootstrap over configurations.

    Attributes:
        std: Per free parameter, std of the K replicates (ddof = 1), shape (n,).
        replicates: Re-estimates of the free parameters, shape (K_ok, n).
        failed: Replicates whose re-solve failed (not in ``replicates``).
        undetermined: Replicates that could not determine a parameter the data determine
            (:func:`undetermined`; not re-solved, not in ``replicates``).
    """

    std: np.ndarray
    replicates: np.ndarray
    failed: int
    undetermined: int = 0


def bootstrap_std(spec: Refit, data: Measurements, beta: np.ndarray, K: int, rng: np.random.Generator,
                  lost: np.ndarray | None = None) -> Bootstrap:
    """Std of the estimate by resampling whole configurations with replacement.

    Each replicate draws G configurations (G = number in the data) with replacement,
    keeps all rows of each drawn configuration, and re-solves from the estimate. A replicate
    that cannot determine a parameter the data determine (:func:`undetermined`: few distinct
    configurations drawn) is left out, and counted.

    Args:
        spec: Scheme and free set of the original solve.
        data: Calibration measurements.
        beta: The estimate (full vector), shape (n_all,).
        K: Number of replicates (>= 2).
        rng: Seeded generator.
        lost: Mask of the free parameters a replicate may lose and still be solved, shape (n,):
            those the whole data set cannot determine (None: :func:`undetermined` of ``data``)
            and, from :func:`diagnose`, those it sees only barely (their std_bootstrap is null
            anyway: with --fix none the parallel axes' d2, d3, scaled CRB 1e16, fell under the
            rank test in 2 of 3 folds whose held-out errors equalled --fix auto's, audit L).

    Returns:
        The :class:`Bootstrap`.
    """
    if K < 2:
        raise ParameterError(f"bootstrap: need at least 2 replicates, got {K}")
    rows = _rows_of(configurations(data.q))
    G = len(rows)
    seen = undetermined(spec, data, beta) if lost is None else np.asarray(lost, bool)
    reps, failed, blind = [], 0, 0
    for _ in range(K):
        pick = rng.integers(0, G, G)
        idx = np.concatenate([rows[c] for c in pick])
        sample = data.subset(idx)
        if (undetermined(spec, sample, beta) & ~seen).any():
            blind += 1
            continue
        try:
            reps.append(refit(spec, sample, beta)[spec.free_idx])
        except (CalibError, np.linalg.LinAlgError):
            failed += 1
    reps_arr = np.array(reps).reshape(len(reps), spec.free_idx.size)
    std = reps_arr.std(axis=0, ddof=1) if len(reps) >= 2 else np.full(spec.free_idx.size, np.nan)
    return Bootstrap(std, reps_arr, failed, blind)


def fold_labels(data: Measurements, K: int, rng: np.random.Generator) -> np.ndarray:
    """Fold (0..K-1) of each row: configurations shuffled, then dealt round-robin.

    Rows sharing joint values are always in one fold; fold sizes (in configurations)
    differ by at most one.

    Args:
        data: Measurements.
        K: Number of folds, 2 <= K <= number of configurations.
        rng: Seeded generator.

    Returns:
        Fold per row, shape (N,).
    """
    groups = configurations(data.q)
    G = int(groups.max()) + 1
    if not 2 <= K <= G:
        raise ParameterError(f"cv: need 2 <= K <= {G} (the number of distinct configurations), got {K}")
    fold_of = np.empty(G, dtype=int)
    fold_of[rng.permutation(G)] = np.arange(G) % K
    return fold_of[groups]


@dataclass(frozen=True)
class CrossValidation:
    """Leave-configurations-out K-fold prediction error.

    Attributes:
        position_rms_m: rms over the scored held-out rows of |p_measured - p_model| [m].
        direction_rms_rad: rms tool z-axis angle over them [rad] (PZ/T), else None.
        folds: K.
        fold_position_rms_m: Per scored fold, the held-out position rms [m].
        failed: Folds whose training solve failed (their rows are not scored).
        excluded: Held-out rows not scored because they are flagged outliers.
        undetermined: Folds whose training rows cannot determine a parameter the whole data
            set determines (:func:`undetermined`): not solved, their rows not scored.
    """

    position_rms_m: float
    direction_rms_rad: float | None
    folds: int
    fold_position_rms_m: tuple[float, ...]
    failed: int
    excluded: int = 0
    undetermined: int = 0

    def to_json(self) -> dict:
        return {
            "position_rms_m": self.position_rms_m,
            "direction_rms_rad": self.direction_rms_rad,
            "folds": self.folds,
            "fold_position_rms_m": list(self.fold_position_rms_m),
            "failed_folds": self.failed,
            "excluded_outlier_rows": self.excluded,
            "undetermined_folds": self.undetermined,
        }


def cross_validate(
    spec: Refit,
    data: Measurements,
    beta: np.ndarray,
    K: int,
    rng: np.random.Generator,
    exclude: np.ndarray | None = None,
    lost: np.ndarray | None = None,
) -> CrossValidation | None:
    """K-fold cross-validation over configurations.

    Each fold is predicted with the CT and kinematics calibrated on the other K-1 folds
    (re-solved from the full-data estimate with the same free set and loss): no
    registration to the held-out rows, so the number is the error a user sees at unseen
    poses. Rows in ``exclude`` (the flagged outliers) stay in the training folds but are
    not scored: a blunder is an error of that measurement, not of the calibration. A fold
    whose training rows cannot determine a parameter the data determine (:func:`undetermined`)
    is not scored either: its prediction would be the full estimate's along that direction.

    Args:
        spec: Scheme and free set of the original solve.
        data: Calibration measurements.
        beta: The estimate (full vector), the starting point of each fold's solve.
        K: Number of folds.
        rng: Seeded generator (fold assignment).
        exclude: Boolean mask of rows not to score, shape (N,), or None.
        lost: As for :func:`bootstrap_std`: a fold that loses only these is scored.

    Returns:
        The :class:`CrossValidation`, or None when no fold could be scored (every training
        solve failed or was undetermined).
    """
    folds = fold_labels(data, K, rng)
    scored = np.ones(data.n_poses, bool) if exclude is None else ~np.asarray(exclude, bool)
    seen = undetermined(spec, data, beta) if lost is None else np.asarray(lost, bool)
    pos, ang, per_fold, failed, blind = [], [], [], 0, 0
    for f in range(K):
        test = folds == f
        train = data.subset(~test)
        if (undetermined(spec, train, beta) & ~seen).any():
            blind += 1
            continue
        try:
            beta_f = refit(spec, train, beta)
        except (CalibError, np.linalg.LinAlgError):
            failed += 1
            continue
        held = data.subset(test & scored)
        if held.n_poses == 0:
            continue
        pred = CalibrationModel(spec.robot, held).predict(beta_f)
        e = position_errors(pred, held)
        pos.append(e)
        per_fold.append(float(np.sqrt(np.mean(e**2))))
        if held.directions.shape[1]:
            ang.append(direction_errors(pred, held))
    if not pos:  # the calibration stands; only its cross-validated error is unknown (diagnose warns)
        return None
    e = np.concatenate(pos)
    direction = float(np.sqrt(np.mean(np.concatenate(ang) ** 2))) if ang else None
    return CrossValidation(float(np.sqrt(np.mean(e**2))), direction, K, tuple(per_fold), failed,
                           int((~scored).sum()), blind)


def json_std(std: dict[str, float] | None) -> dict[str, float | None] | None:
    """A std dict for JSON: inf (a parameter in the null space) becomes null."""
    return None if std is None else {n: (v if math.isfinite(v) else None) for n, v in std.items()}


@dataclass(frozen=True)
class Diagnostics:
    """The outputs of :func:`diagnose` (result.json keys in parentheses).

    Attributes:
        std_sandwich: Sandwich std per free parameter (``std_sandwich``); inf for a
            parameter in the null space of J (JSON null).
        std_bootstrap: Bootstrap std per free parameter, or None (``std_bootstrap``);
            inf as for the sandwich.
        cross_validation: Or None (``cross_validation``).
        rows: Per calibration row: line, residual_norm_m, standardized_residual,
            weight (``rows``).
        outliers: File lines of the flagged rows (``outliers``).
        warnings: Messages for the result's warnings.
    """

    std_sandwich: dict[str, float]
    std_bootstrap: dict[str, float] | None
    cross_validation: CrossValidation | None
    rows: tuple[dict, ...]
    outliers: tuple[int, ...]
    warnings: tuple[str, ...]


def diagnose(
    spec: Refit,
    data: Measurements,
    beta: np.ndarray,
    names: tuple[str, ...],
    weights: np.ndarray | None = None,
    bootstrap: int = 0,
    cv: int = 0,
    seed: int = 0,
    jacobian: tuple[np.ndarray, JacobianRows] | None = None,
    prediction: Prediction | None = None,
    unidentifiable: tuple[str, ...] = (),
    sums: JacobianSums | None = None,
    exact_fit: bool = False,
    barely: tuple[str, ...] = (),
    net_residual: np.ndarray | None = None,
    net_leverage: np.ndarray | None = None,
) -> Diagnostics:
    """Everything of issue 13 items 4-5 after a solve, from the generic scheme's Jacobian.

    J is read in two passes over its rows (:class:`calib.model.JacobianRows`): its sums
    (:func:`jacobian_sums`, unless given), then its configurations for the sandwich and the
    leverages together.

    Args:
        spec: Scheme and free set of the solve.
        data: Calibration measurements.
        beta: The estimate (full vector), shape (n_all,).
        names: Names of the free parameters, in ``spec.free_idx`` order.
        weights: Final IRLS weights per pose, shape (N,), or None (least squares).
        bootstrap: Replicates (0: none).
        cv: Folds (0: none).
        seed: Seed; the bootstrap and CV draw from independent child streams of it.
        jacobian: The whitened residual and the rows of the generic Jacobian of the free
            parameters at ``beta`` (:meth:`calib.model.CalibrationModel.jacobian_rows`) if the
            caller has them (saves one evaluation on large data sets).
        prediction: The model's prediction of ``data`` at ``beta`` if the caller has it.
        unidentifiable: Names the covariance (:func:`calib.covariance.uncertainty`, rule 3.43)
            put in the null space: their sandwich and bootstrap std are inf as well, even
            where this module's own null-space test would pass them.
        sums: ``jacobian_sums(J, r, weights, spec.loss, r_eff)`` if the caller has them.
        exact_fit: The fit has 0 degrees of freedom (as many equations as free parameters):
            every residual is rounding, so ``std_sandwich`` is null (the caller says why).
        barely: Names the data see only barely (scaled CRB above the warning level): a fold or
            replicate that loses only them is still solved (:func:`bootstrap_std`).
        net_residual: The residual for the sandwich's middle term and the standardized
            residuals (the outlier test) instead of ``jacobian``'s, shape (m,): with parameters
            held at an uncertain prior, the residual less what the estimated held errors put in
            it (:class:`calib.covariance.HeldUncertainty`). The sandwich's share of those errors
            the caller adds as A Sigma_h A^T; a pose the held errors move far (a pose unlike the
            prior's) is no outlier for the misfit they explain.
        net_leverage: With ``net_residual``, what estimating the held errors takes from each
            row's expected square (:attr:`calib.covariance.HeldUncertainty.leverage_net`), shape
            (m,): added to the freed parameters' leverage in the standardized residuals.

    Returns:
        The :class:`Diagnostics`.
    """
    N = data.n_poses
    r_eff = spec.robot.measurement.effective_dimension
    if jacobian is None or prediction is None:
        model = CalibrationModel(spec.robot, data)
        jacobian = model.jacobian_rows(beta, spec.free_idx) if jacobian is None else jacobian
        prediction = model.predict(beta) if prediction is None else prediction
    r, jac = jacobian
    block = r.size // N
    groups = configurations(data.q)
    # One eigendecomposition for the sandwich, the null space and the leverage.
    sums = jacobian_sums(jac, r, weights, spec.loss, r_eff) if sums is None else sums
    # The (weighted) R factor's SVD: the covariance's rank test, so no parameter has a finite std
    # and an unbounded sandwich std from two thresholds.
    R = sums.r_factor if sums.weighted_r_factor is None else sums.weighted_r_factor
    normal = r_factor_inverse(R, TOL_SINGULAR)
    bread = normal.inverse
    if sums.bread is not None:
        # The M-estimator sandwich's bread takes psi' (the weights fall with s), not the IRLS
        # normal matrix alone: for Cauchy its std was ~15 % low (the uncertainty audit).
        B = sums.bread
        d = np.sqrt(np.where(np.diag(B) > 0, np.diag(B), 1.0))
        if np.linalg.eigvalsh(B / np.outer(d, d)).min() > 0:  # else (heavy redescent) the IRLS bread
            bread = normal_inverse(B).inverse
    leverage = np.empty(jac.m)

    def leverages_of(rows: np.ndarray, Jc: np.ndarray) -> None:
        leverage[rows.ravel()] = row_leverages(Jc.reshape(rows.size, jac.n_columns), normal.inverse)

    r_net = r if net_residual is None else net_residual
    parts = sandwich(r_net, jac, groups, block, weights, inverse=bread, visit=leverages_of,
                     hat_inverse=None if bread is normal.inverse else normal.inverse)
    cov = parts.covariance
    # Unbounded variance: inf (JSON null); also for what the covariance's rule (3.43) finds.
    null = normal.null | np.isin(np.asarray(names), list(unidentifiable))
    std = np.where(null, math.inf, np.sqrt(np.maximum(np.diag(cov), 0.0)))
    # Inestimable: more than UNSEEN_SHARE of the variance the sandwich expects at unit noise (bread A
    # bread, A_w^-1 in least squares) lies where a configuration alone determines the fit, and its
    # residuals show none of it.
    expected = np.diag(bread @ (R.T @ R) @ bread)
    unseen_share = np.diag(parts.unseen) / np.where(expected > 0, expected, 1.0)
    unseen = ~null & (unseen_share > UNSEEN_SHARE)
    std = np.where(unseen, math.inf, std)
    std_sandwich = dict(zip(names, std.tolist(), strict=True))
    t = standardized_residuals(r_net, None, block, r_eff,
                               leverage=leverage if net_leverage is None else leverage + net_leverage)
    flagged = flag_outliers(t)
    lines = data.rows if data.rows is not None else np.arange(2, N + 2)
    e = position_errors(prediction, data)
    w = np.ones(N) if weights is None else np.asarray(weights, float)
    rows = tuple(  # tolist: Python ints and floats in one call each, not one conversion per value
        {"line": ln, "residual_norm_m": ek, "standardized_residual": tk, "weight": wk}
        for ln, ek, tk, wk in zip(lines.astype(int).tolist(), e.tolist(), t.tolist(), w.tolist(), strict=True)
    )
    outliers = tuple(int(ln) for ln in lines[flagged])
    warnings = []
    n_configs = int(groups.max()) + 1
    if exact_fit:  # its residuals are rounding (std_sandwich 9e-17 m where std was 1.5e-5 m: audits F, H)
        std_sandwich = dict.fromkeys(names, math.inf)
    elif n_configs < SANDWICH_MIN_CONFIGS:
        # The middle term sums one score per configuration, and the scores add up to J^T r = 0 at
        # the optimum: one configuration gives 0 (std_sandwich 1.75e-7 m where std was 304 m), two
        # give one score twice (audit H).
        std_sandwich = dict.fromkeys(names, math.inf)
        warnings.append(
            f"std_sandwich is null: its middle term sums one score per configuration (distinct joint values), "
            f"{n_configs} here, and they add up to zero at the optimum, so it rests on at most {n_configs - 1} "
            f"independent one(s); it needs {SANDWICH_MIN_CONFIGS} or more configurations"
        )
    else:
        if unseen.any():
            inestimable = [n for n, u in zip(names, unseen, strict=True) if u]
            worst = float(unseen_share[unseen].max())
            warnings.append(
                f"std_sandwich is null for {', '.join(inestimable[:12])}{' ...' if len(inestimable) > 12 else ''}: "
                "configurations that alone determine a direction of the fit (their rows have a leverage of 1 "
                f"there, so their residuals are zero whatever the noise) hold up to {worst:.0%} of its expected "
                f"variance (more than {UNSEEN_SHARE:.0%}), which no residual shows; {n_configs} configurations "
                f"for {len(names)} free parameters: measure more configurations"
            )
        if n_configs < FEW_CONFIGS:
            rough = 1 / math.sqrt(2 * (n_configs - 1))
            warnings.append(
                f"std_sandwich rests on {n_configs} configurations (distinct joint values): each of its sigmas has "
                f"a relative sampling error of about 1/sqrt(2 ({n_configs} - 1)) = {rough:.0%} or more, and under "
                "model error it runs low (0.8 of the true scatter at 15 configurations: docs/uncertainty-robust.md); "
                "read it as a rough figure"
            )
    repeated = repeated_rows(data)
    if repeated.size:
        shown = ", ".join(str(x) for x in lines[repeated][:20]) + (" ..." if repeated.size > 20 else "")
        warnings.append(
            f"{repeated.size} row(s) of {data.source} repeat an earlier row exactly (joints, torques, tool and "
            f"reading), file line(s) {shown}: a repeated measurement has its own noise, so these look copied; "
            "each copy counts as a new measurement and shrinks every sigma"
        )
    if outliers:
        shown = ", ".join(str(x) for x in outliers[:20]) + (" ..." if len(outliers) > 20 else "")
        warnings.append(
            f"{len(outliers)} outlier row(s) in {data.source} (standardized residual above median + "
            f"{OUTLIER_K:g} MAD), file line(s) {shown}: "
            + ("check them, or use --loss huber" if spec.loss == "linear" else f"check them (the {spec.loss} loss "
               "has down-weighted them)")
        )
    boot_seed, cv_seed = np.random.SeedSequence(seed).spawn(2) if bootstrap or cv else (None, None)
    # What a fold or replicate may lose: the full data's null space (the covariance's rank test
    # above) and what they see only barely; computed once, not by each of bootstrap and CV.
    lost = null | np.isin(np.asarray(names), list(barely))
    std_boot = None
    if bootstrap:
        b = bootstrap_std(spec, data, beta, bootstrap, np.random.default_rng(boot_seed), lost)
        if len(b.replicates) >= max(2, bootstrap / 2):
            std_boot = {n: math.inf if z else float(s) for n, s, z in zip(names, b.std, null, strict=True)}
        if b.undetermined:
            warnings.append(
                f"bootstrap: {b.undetermined} of {bootstrap} replicates could not determine every parameter the data "
                f"determine (a resample of the {n_configs} configurations repeats some and misses others) "
                "and were left out"
                + ("" if std_boot is not None else f"; with {len(b.replicates)} replicates left, std_bootstrap is null "
                   "(re-solved from the estimate, an undetermined resample keeps it along what it cannot see, so their "
                   "scatter understated the estimate's 3-6 times). Measure more configurations")
            )
        if b.failed:
            warnings.append(f"bootstrap: {b.failed} of {bootstrap} replicates failed to converge and were dropped")
        if std_boot is not None and n_configs < FEW_CONFIGS:
            warnings.append(
                f"std_bootstrap rests on {n_configs} configurations (distinct joint values): a resample holds about "
                f"{1 - (1 - 1 / n_configs) ** n_configs:.0%} of them, and the few nearly degenerate ones dominate "
                "its scatter (at 10 configurations it ran 12-80 times the true scatter; 1.5 at 15: "
                "docs/uncertainty-robust.md); read it as a rough, high figure"
            )
        if std_boot is None and not b.undetermined:
            warnings.append(f"bootstrap: only {len(b.replicates)} of {bootstrap} replicates converged: std_bootstrap "
                            "is null")
    cvr = None
    if cv:
        cvr = cross_validate(spec, data, beta, cv, np.random.default_rng(cv_seed), exclude=flagged, lost=lost)
        if cvr is None:
            warnings.append(f"cross-validation: none of the {cv} folds' training sets could be solved, or each "
                            "could not determine every parameter the data determine (too few configurations in "
                            "each): no cross-validated error (cross_validation null)")
        else:
            if cvr.undetermined:
                warnings.append(f"cross-validation: {cvr.undetermined} of {cv} folds' training sets cannot determine "
                                "every parameter the data determine and were not scored (their prediction would be "
                                "the full estimate's along what they cannot see): use fewer, larger folds")
            if cvr.failed:
                warnings.append(f"cross-validation: {cvr.failed} of {cv} folds failed to converge and were not "
                                "scored")
    return Diagnostics(std_sandwich, std_boot, cvr, rows, outliers, tuple(warnings))
