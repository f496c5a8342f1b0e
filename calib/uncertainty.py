"""Uncertainty under model error: sandwich covariance, bootstrap, cross-validation.

See docs/uncertainty-robust.md for the formulas, the groupings and what none of these
can cover (the bias an unmodeled error puts into a parameter).

* :func:`sandwich_covariance` -- (3.26) with whitened residuals, the "meat"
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
from dataclasses import dataclass

import numpy as np

from calib.data import Measurements
from calib.errors import CalibError, ParameterError
from calib.leverage import inverse_sqrt_apply
from calib.metrics import direction_errors, position_errors
from calib.model import CalibrationModel, Prediction
from calib.parameters import ct_from_transform
from calib.robot import Robot
from calib.robust import (
    CHUNK_ROWS,
    OUTLIER_K,
    flag_outliers,
    m_estimator_bread,
    normal_inverse,
    robust_solve,
    standardized_residuals,
    threshold,
    weighted_normal_matrix,
    weighted_rows,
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


def sandwich_covariance(
    r: np.ndarray,
    J: np.ndarray,
    groups: np.ndarray,
    block: int,
    weights: np.ndarray | None = None,
    inverse: np.ndarray | None = None,
) -> np.ndarray:
    """Sandwich covariance (3.26) for whitened residuals, clustered by configuration.

    With W = I in whitened units, (3.26) is ``A^-1 B A^-1`` with ``A = J^T J`` and
    ``B = J^T V_e J``. V_e is estimated from the residuals at the optimum, one block per
    configuration c (errors of rows sharing q may be correlated):
    ``B = sum_c J_c^T rt_c rt_c^T J_c`` with ``rt_c = (I - H_cc)^(-1/2) r_c`` and
    ``H_cc = J_c A^-1 J_c^T`` (the leverage correction, CR2): for an exact model and
    whitened noise Cov(r_c) = (I - H)_cc, so E[B] = A and E[cov] = A^-1, the CRB.
    IRLS weights enter as sqrt(w) on the rows of r and J (the M-estimator sandwich).

    Args:
        r: Whitened residual at the optimum, shape (m,).
        J: Whitened model Jacobian of the free parameters, shape (m, n).
        groups: Configuration label per pose, shape (N,), N = m / block.
        block: Rows per pose.
        weights: Per-pose IRLS weights, shape (N,), or None.
        inverse: ``normal_inverse(weighted_normal_matrix(J, block, weights)).inverse``
            (A^-1) if the caller has it.

    Returns:
        Covariance of the free parameters, shape (n, n) [parameter units squared].
    """
    rw = r if weights is None else np.repeat(np.sqrt(np.asarray(weights, float)), block) * r
    A_inv = normal_inverse(weighted_normal_matrix(J, block, weights)).inverse if inverse is None else inverse
    row_group = np.repeat(np.asarray(groups), block)
    order = np.argsort(row_group, kind="stable")
    sizes = np.bincount(row_group)
    sizes = sizes[sizes > 0]
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    B = np.zeros_like(A_inv)
    n = A_inv.shape[0]
    L = None  # A^-1 = L L^T, for clusters of more rows than parameters
    # Clusters of equal size in batches: (I - H_cc) for all of them, one eigh call; at most
    # ~CHUNK_ROWS rows at once, so large sets need no (m, n) copies of J.
    for size in np.unique(sizes):
        all_rows = order[(starts[sizes == size][:, None] + np.arange(size)).ravel()].reshape(-1, size)
        per = max(1, CHUNK_ROWS // size)
        for k in range(0, all_rows.shape[0], per):
            rows = all_rows[k : k + per]
            Jc, rc = weighted_rows(J, rows, block, weights), rw[rows]  # (Gs, size, n), (Gs, size)
            if size <= n:
                H = (Jc @ A_inv) @ np.swapaxes(Jc, 1, 2)
                rt_cheb = inverse_sqrt_apply(H, rc)  # matrix-vector products (calib/leverage.py)
                if rt_cheb is not None:
                    rt = rt_cheb
                else:
                    lam, V = np.linalg.eigh(np.eye(size) - H)
                    # A cluster that alone determines a direction (I - H singular) gets no correction there.
                    lam = np.where(lam > 1e-6, lam, 1.0)
                    rt = np.einsum("gij,gj->gi", V, np.einsum("gji,gj->gi", V, rc) / np.sqrt(lam))
            else:
                # Many rows of one configuration (a tracker logging each pose many times): H_cc =
                # (J_c L)(J_c L)^T has rank <= n, so with J_c L = U S W^T (thin SVD)
                # (I - H_cc)^-1/2 = I + U ((1 - S^2)^-1/2 - 1) U^T: O(size n^2), not the eigh's O(size^3).
                if L is None:
                    d, E = np.linalg.eigh(A_inv)
                    L = E * np.sqrt(np.clip(d, 0.0, None))
                U, S, _ = np.linalg.svd(Jc @ L, full_matrices=False)  # (Gs, size, n), (Gs, n)
                lam = 1.0 - S**2
                coef = np.where(lam > 1e-6, 1.0 / np.sqrt(np.where(lam > 1e-6, lam, 1.0)) - 1.0, 0.0)
                rt = rc + np.einsum("gij,gj->gi", U, coef * np.einsum("gji,gj->gi", U, rc))
            g = np.einsum("gij,gi->gj", Jc, rt)  # (Gs, n)
            B += g.T @ g
    return A_inv @ B @ A_inv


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
        return _put(base, idx, rs.solve.x)
    beta = beta_start.copy()
    beta[:n_kin] = _put(base, idx, rs.solve.x)
    reg = CalibrationModel(spec.robot, data, rs.pose_weights).register(beta[:n_kin])
    beta[n_kin:] = ct_from_transform(reg.T_cmm_base, spec.robot.measurement.euler)
    return beta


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


@dataclass(frozen=True)
class Bootstrap:
    """Bootstrap over configurations.

    Attributes:
        std: Per free parameter, std of the K replicates (ddof = 1), shape (n,).
        replicates: Re-estimates of the free parameters, shape (K_ok, n).
        failed: Replicates whose re-solve failed (not in ``replicates``).
    """

    std: np.ndarray
    replicates: np.ndarray
    failed: int


def bootstrap_std(spec: Refit, data: Measurements, beta: np.ndarray, K: int, rng: np.random.Generator) -> Bootstrap:
    """Std of the estimate by resampling whole configurations with replacement.

    Each replicate draws G configurations (G = number in the data) with replacement,
    keeps all rows of each drawn configuration, and re-solves from the estimate.

    Args:
        spec: Scheme and free set of the original solve.
        data: Calibration measurements.
        beta: The estimate (full vector), shape (n_all,).
        K: Number of replicates (>= 2).
        rng: Seeded generator.

    Returns:
        The :class:`Bootstrap`.
    """
    if K < 2:
        raise ParameterError(f"bootstrap: need at least 2 replicates, got {K}")
    rows = _rows_of(configurations(data.q))
    G = len(rows)
    reps, failed = [], 0
    for _ in range(K):
        pick = rng.integers(0, G, G)
        idx = np.concatenate([rows[c] for c in pick])
        try:
            reps.append(refit(spec, data.subset(idx), beta)[spec.free_idx])
        except (CalibError, np.linalg.LinAlgError):
            failed += 1
    reps_arr = np.array(reps).reshape(len(reps), spec.free_idx.size)
    std = reps_arr.std(axis=0, ddof=1) if len(reps) >= 2 else np.full(spec.free_idx.size, np.nan)
    return Bootstrap(std, reps_arr, failed)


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
    """

    position_rms_m: float
    direction_rms_rad: float | None
    folds: int
    fold_position_rms_m: tuple[float, ...]
    failed: int
    excluded: int = 0

    def to_json(self) -> dict:
        return {
            "position_rms_m": self.position_rms_m,
            "direction_rms_rad": self.direction_rms_rad,
            "folds": self.folds,
            "fold_position_rms_m": list(self.fold_position_rms_m),
            "failed_folds": self.failed,
            "excluded_outlier_rows": self.excluded,
        }


def cross_validate(
    spec: Refit,
    data: Measurements,
    beta: np.ndarray,
    K: int,
    rng: np.random.Generator,
    exclude: np.ndarray | None = None,
) -> CrossValidation:
    """K-fold cross-validation over configurations.

    Each fold is predicted with the CT and kinematics calibrated on the other K-1 folds
    (re-solved from the full-data estimate with the same free set and loss): no
    registration to the held-out rows, so the number is the error a user sees at unseen
    poses. Rows in ``exclude`` (the flagged outliers) stay in the training folds but are
    not scored: a blunder is an error of that measurement, not of the calibration.

    Args:
        spec: Scheme and free set of the original solve.
        data: Calibration measurements.
        beta: The estimate (full vector), the starting point of each fold's solve.
        K: Number of folds.
        rng: Seeded generator (fold assignment).
        exclude: Boolean mask of rows not to score, shape (N,), or None.

    Returns:
        The :class:`CrossValidation`.
    """
    folds = fold_labels(data, K, rng)
    scored = np.ones(data.n_poses, bool) if exclude is None else ~np.asarray(exclude, bool)
    pos, ang, per_fold, failed = [], [], [], 0
    for f in range(K):
        test = folds == f
        try:
            beta_f = refit(spec, data.subset(~test), beta)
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
    if not pos:
        raise CalibError("cross-validation: no fold could be scored (every training solve failed)")
    e = np.concatenate(pos)
    direction = float(np.sqrt(np.mean(np.concatenate(ang) ** 2))) if ang else None
    return CrossValidation(float(np.sqrt(np.mean(e**2))), direction, K, tuple(per_fold), failed,
                           int((~scored).sum()))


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
    jacobian: tuple[np.ndarray, np.ndarray] | None = None,
    prediction: Prediction | None = None,
    unidentifiable: tuple[str, ...] = (),
) -> Diagnostics:
    """Everything of issue 13 items 4-5 after a solve, from the generic scheme's Jacobian.

    Args:
        spec: Scheme and free set of the solve.
        data: Calibration measurements.
        beta: The estimate (full vector), shape (n_all,).
        names: Names of the free parameters, in ``spec.free_idx`` order.
        weights: Final IRLS weights per pose, shape (N,), or None (least squares).
        bootstrap: Replicates (0: none).
        cv: Folds (0: none).
        seed: Seed; the bootstrap and CV draw from independent child streams of it.
        jacobian: The whitened residual and generic Jacobian of the free parameters at
            ``beta`` if the caller has them (saves one evaluation on large data sets).
        prediction: The model's prediction of ``data`` at ``beta`` if the caller has it.
        unidentifiable: Names the covariance (:func:`calib.covariance.uncertainty`, rule 3.43)
            put in the null space: their sandwich and bootstrap std are inf as well, even
            where this module's own null-space test would pass them.

    Returns:
        The :class:`Diagnostics`.
    """
    N = data.n_poses
    r_eff = spec.robot.measurement.effective_dimension
    if jacobian is None or prediction is None:
        model = CalibrationModel(spec.robot, data)
        jacobian = model.jacobian(beta, spec.free_idx) if jacobian is None else jacobian
        prediction = model.predict(beta) if prediction is None else prediction
    r, J = jacobian
    block = r.size // N
    groups = configurations(data.q)
    # One pass over J and one eigendecomposition for the sandwich, the null space and the leverage.
    normal = normal_inverse(weighted_normal_matrix(J, block, weights))
    bread = normal.inverse
    if spec.loss != "linear" and weights is not None:
        # The M-estimator sandwich's bread takes psi' (the weights fall with s), not the IRLS
        # normal matrix alone: for Cauchy its std was ~15 % low (the uncertainty audit).
        B = m_estimator_bread(J, r, block, spec.loss, threshold(r_eff))
        d = np.sqrt(np.where(np.diag(B) > 0, np.diag(B), 1.0))
        if np.linalg.eigvalsh(B / np.outer(d, d)).min() > 0:  # else (heavy redescent) the IRLS bread
            bread = normal_inverse(B).inverse
    cov = sandwich_covariance(r, J, groups, block, weights, inverse=bread)
    # Unbounded variance: inf (JSON null); also for what the covariance's rule (3.43) finds.
    null = normal.null | np.isin(np.asarray(names), list(unidentifiable))
    std = np.where(null, math.inf, np.sqrt(np.maximum(np.diag(cov), 0.0)))
    std_sandwich = dict(zip(names, std.tolist(), strict=True))
    t = standardized_residuals(r, J, block, r_eff, weights, inverse=normal.inverse)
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
    std_boot = None
    if bootstrap:
        b = bootstrap_std(spec, data, beta, bootstrap, np.random.default_rng(boot_seed))
        std_boot = {n: math.inf if z else float(s) for n, s, z in zip(names, b.std, null, strict=True)}
        if b.failed:
            warnings.append(f"bootstrap: {b.failed} of {bootstrap} replicates failed to converge and were dropped")
    cvr = None
    if cv:
        cvr = cross_validate(spec, data, beta, cv, np.random.default_rng(cv_seed), exclude=flagged)
        if cvr.failed:
            warnings.append(f"cross-validation: {cvr.failed} of {cv} folds failed to converge and were not scored")
    return Diagnostics(std_sandwich, std_boot, cvr, rows, outliers, tuple(warnings))
