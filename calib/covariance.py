"""Covariance of identified parameters: rank revealing, with conditioning, and with a
prior's uncertainty propagated (partial calibration).

Uncertainty: cov = s^2 (J^T J)^+ with the whitened Jacobian of the generic scheme at the
optimum and the variance factor s^2 = S / (N r - rank) (r from Table 5.3); the a-priori
covariance (J^T J)^+ is the CRB (3.2) at the estimate. The inverse is rank revealing: on
the scaled Jacobian J_s = J D^-1 (3.32, 3.34) a singular value below
``TOL_SINGULAR sigma_1`` (1e-9, the rule of :mod:`calib.identifiability`) spans the null
space; a parameter with a component in it (3.43, ``TOL_VECTOR``) has an infinite CRB
(3.40): its ``std`` and ``std_apriori`` are ``inf`` (JSON ``null``). See docs/uncertainty.md
and, for the propagation of held parameters' uncertainty, docs/partial-calibration.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from calib.identifiability import TOL_REDUNDANT, TOL_SINGULAR, TOL_VECTOR, coupled_groups, jacobian_r_factor, r_factor
from calib.model import CalibrationModel
from calib.prior import Prior

SCALED_CRB_WARNING = 1e6
"""Warn when a free parameter's scaled CRB (3.39) exceeds this.

The scaled CRB is the variance inflation factor 1 / (1 - R^2) of the parameter's
whitened Jacobian column against the others (3.39 >= 1): 1e6 means the column lies
within asin(1e-3) = 0.06 deg of the span of the others, and the parameter's sigma is
1000 times what the same data would give with every other parameter known. A model
error of a given size moves such a parameter by that factor more than it moves a
well-separated one, so its estimate is no longer trustworthy even when its sigma looks
acceptable. Measured (fix=auto, 60 random poses, 15 random 4-6 joint robots with P,
PZ and T devices, and the AR-607-like bench of calib.bench): the largest scaled CRB is
41-8.7e3 (bench: 71); 60 poses jittered by 1e-4 rad around one configuration give
2e8-2e10. 1e6 leaves a factor > 100 to each side.
"""

@dataclass(frozen=True)
class Uncertainty:
    """Covariance of the free parameters and the conditioning of the scaled Jacobian.

    Attributes:
        covariance: s^2 (J^T J)^+, shape (k, k) [SI]; NaN rows/columns (inf diagonal)
            for parameters in the null space.
        std, std_apriori: 1-sigma a posteriori and a priori (CRB) per free name [SI],
            ``inf`` for parameters in the null space.
        scaled_crb: CRB of the scaled parameter (3.39) per free name, ``inf`` in the null space.
        condition_number: sigma_1 / sigma_k of J_s (3.34), ``inf`` if rank deficient.
        groups: Null-space groups: names coupled by the null space (3.43).
        rank: Numerical rank of J_s; the degrees of freedom are N r - rank.
        dof: N r - rank.
        variance_factor: S / dof, NaN when dof <= 0.
        step: The Gauss-Newton step from the estimate given its gradient
            (:func:`gauss_newton_step`), shape (k,) [SI]; None without one.
    """

    covariance: np.ndarray
    std: dict[str, float]
    std_apriori: dict[str, float]
    scaled_crb: dict[str, float]
    condition_number: float
    groups: tuple[tuple[str, ...], ...]
    rank: int
    dof: int
    variance_factor: float
    step: np.ndarray | None = None

    @property
    def unidentifiable(self) -> tuple[str, ...]:
        return tuple(n for n, s in self.std_apriori.items() if not math.isfinite(s))


def scaled_svd(J: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The rank decision of :func:`uncertainty` on the scaled Jacobian J_s = J D^-1 (3.32, 3.34).

    The R factor of J has J's singular values and right singular vectors, and so has
    R[:, keep] those of J[:, keep]: one QR of the tall matrix, no (m, k) U, scaled copy or
    squares (3.32, 3.40).

    Args:
        J: Whitened Jacobian, shape (m, k), or its R factor.

    Returns:
        Column norms D (k,); the columns kept (not redundant, ``TOL_REDUNDANT``); the
        singular values (descending) and right singular vectors (as columns) of the kept
        scaled columns; which singular values count in the rank (``TOL_SINGULAR``).
    """
    R = r_factor(J)
    norms = np.linalg.norm(R, axis=0)
    keep = np.flatnonzero(norms > TOL_REDUNDANT * max(norms.max(initial=0.0), np.finfo(float).tiny))
    if not keep.size:
        return norms, keep, np.zeros(0), np.zeros((0, 0)), np.zeros(0, dtype=bool)
    _, S, Vt = np.linalg.svd(R[:, keep] / norms[keep], full_matrices=False)
    return norms, keep, S, Vt.T, S >= TOL_SINGULAR * S[0]


def gauss_newton_step(J: np.ndarray, gradient: np.ndarray) -> np.ndarray:
    """The Gauss-Newton step from the estimate, (J^T J)^+ g, over the directions
    :func:`uncertainty` counts in the rank (none along the null space).

    At a least-squares optimum it is zero up to rounding, whatever stopping rule ended the
    solve (docs/uncertainty.md, "Stopped short").

    Args:
        J: Whitened Jacobian of the free parameters, J = -dr/dbeta (the solvers'), shape
            (m, k), or its R factor (under a robust loss, of W^1/2 J).
        gradient: J^T r at the estimate (under a robust loss, sum_i w_i J_i^T r_i), shape (k,).

    Returns:
        The step, shape (k,) [SI].
    """
    return _step(*scaled_svd(J), np.asarray(gradient, float))


def _step(norms: np.ndarray, keep: np.ndarray, S: np.ndarray, V: np.ndarray, rank_ok: np.ndarray,
          gradient: np.ndarray) -> np.ndarray:
    """:func:`gauss_newton_step` from the rank decision of :func:`scaled_svd`."""
    step = np.zeros(norms.size)
    if rank_ok.any():
        Vr = V[:, rank_ok]
        step[keep] = (Vr @ ((Vr.T @ (gradient[keep] / norms[keep])) / S[rank_ok] ** 2)) / norms[keep]
    return step


def uncertainty(
    J: np.ndarray, names: tuple[str, ...], cost: float, n_eq: int, gradient: np.ndarray | None = None
) -> Uncertainty:
    """Rank-revealing covariance of the free parameters (module docs).

    Args:
        J: Whitened model Jacobian of the free parameters, shape (m, k), or its R factor
            (:func:`calib.identifiability.jacobian_r_factor`: the same column inner products).
        names: Their names, length k.
        cost: Final cost S = r^T r (whitened).
        n_eq: Number of independent equations N r (Table 5.3).
        gradient: J^T r at the estimate, shape (k,), for the Gauss-Newton step from it
            (``step``; from the same SVD), or None.

    The variance factor is S / (N r - rank): a direction the data cannot see uses no
    degree of freedom, so ``--fix none`` and an identifying ``--fix`` give the same sigma
    to the estimable parameters. With no degrees of freedom the a-posteriori covariance
    is the a-priori one.
    """
    k = J.shape[1]
    norms, keep, S, V, rank_ok = svd = scaled_svd(J)
    zero = np.ones(k, dtype=bool)
    zero[keep] = False
    cov0 = np.full((k, k), np.nan)
    in_null = zero.copy()
    groups: list[tuple[str, ...]] = [(names[u],) for u in np.flatnonzero(zero)]
    cond = math.inf
    rank = 0
    if keep.size:
        rank = int(rank_ok.sum())
        null = np.flatnonzero(~rank_ok)
        Vr, Sr = V[:, rank_ok], S[rank_ok]
        inv_s = (Vr / Sr**2) @ Vr.T  # (J_s^T J_s)^+ (3.40)
        flagged = []
        for u in range(keep.size):
            for v in null:
                if V[u, v] ** 2 > TOL_VECTOR * max(np.max(V[:, v] ** 2), np.max(V[u, :] ** 2)):  # (3.43)
                    flagged.append(u)
                    break
        Vn = V[:, null]
        P = Vn @ Vn.T
        for comp in coupled_groups(flagged, P):
            groups.append(tuple(names[keep[u]] for u in comp))
        in_null[keep[flagged]] = True
        cond = math.inf if (zero.any() or null.size) else float(S[0] / S[-1])
        d = norms[keep]
        cov0[np.ix_(keep, keep)] = inv_s / d[:, None] / d[None, :]
        scaled = np.diag(inv_s)
    bad = np.flatnonzero(in_null)
    cov0[bad, :] = np.nan
    cov0[:, bad] = np.nan
    cov0[bad, bad] = np.inf
    dof = n_eq - rank
    variance_factor = float(cost / dof) if dof > 0 else float("nan")
    factor = variance_factor if dof > 0 else 1.0
    cov = cov0 * factor
    crb = np.full(k, math.inf)
    if keep.size:
        crb[keep] = scaled
    std_apriori = _by_name(names, np.sqrt(np.diag(cov0)), in_null)
    std = _by_name(names, np.sqrt(np.diag(cov)), in_null)
    scaled_crb = _by_name(names, crb, in_null)
    step = None if gradient is None else _step(*svd, np.asarray(gradient, float))
    return Uncertainty(cov, std, std_apriori, scaled_crb, cond, tuple(groups), rank, dof, variance_factor, step)


GIMBAL_SIGMAS = 3.0
"""A CT whose second Euler angle lies within this many of its sigmas of the sequence's gimbal
lock (0 or pi for a proper sequence such as ZYZ, +-pi/2 for a Tait-Bryan one) leaves its first
and third angles undetermined one by one (docs/uncertainty.md, "Gimbal lock")."""

CT_ANGLES = ("ct_r1", "ct_r2", "ct_r3")
GIMBAL_GROUP = ("ct_r1", "ct_r3")


def gimbal_lock(unc: Uncertainty, names: tuple[str, ...], values: np.ndarray, euler: str) -> tuple[Uncertainty, str]:
    """``unc`` with the CT's first and third Euler angles undetermined near a gimbal lock.

    At the lock the two turn about one axis and only their sum (or difference) is seen; a
    linearization at an estimate near it gives each a sigma ~ s / |sin(distance)| that holds
    only where the distance is many of its own sigmas (a level tracker in ZYZ: r2 = 8.6e-6 +-
    5.0e-6 rad gave r1 and r3 each 29.7 deg, though the data cannot tell them apart).

    Args:
        unc: The covariance of the free parameters ``names``.
        names: Free parameter names, length k.
        values: Their estimates, shape (k,) [SI].
        euler: The CT's Euler sequence (``measurement.euler``).

    Returns:
        The covariance (unchanged unless all three CT angles are free and the second lies within
        :data:`GIMBAL_SIGMAS` of its sigmas of the lock) and a warning ("" if no lock; also one
        when the lock is exact and the covariance already has ``GIMBAL_GROUP`` as a group).
    """
    if not all(n in names for n in CT_ANGLES):
        return unc, ""
    i1, i2, i3 = (names.index(n) for n in CT_ANGLES)
    axes = euler.lower()
    r2 = float(values[i2])
    distance = abs(math.sin(r2)) if axes[0] == axes[2] else abs(math.cos(r2))
    lock = "0 or pi" if axes[0] == axes[2] else "+-pi/2"
    advice = ("give measurement.euler a sequence whose lock is far from this device pose (a level tracker in ZYZ "
              "is at its lock; ZYX is not)")
    if GIMBAL_GROUP in unc.groups:  # exactly at the lock: the SVD found it
        return unc, (f"gimbal lock (5.1.2): the CT's second {euler} angle ct_r2 = {r2:.3g} rad is at its lock "
                     f"({lock}), where ct_r1 and ct_r3 turn about one axis: only their combination is determined, so "
                     f"each has std = inf; {advice}")
    sigma = unc.std["ct_r2"]
    # Where GIMBAL_SIGMAS sigma reach 1 every r2 is "near the lock": the data do not fix the rotation at
    # all (three nearly collinear points gave ct_r2 = -0.255 +- 90 rad, called a lock 1.3 rad from it:
    # audit H); the ill-conditioning warning names that.
    if (not (math.isfinite(sigma) and distance < GIMBAL_SIGMAS * sigma < 1.0)
            or unc.std["ct_r1"] == math.inf):
        return unc, ""
    cov = unc.covariance.copy()
    for i in (i1, i3):
        cov[i, :] = np.nan
        cov[:, i] = np.nan
        cov[i, i] = np.inf
    inf = {"ct_r1": math.inf, "ct_r3": math.inf}
    out = replace(unc, covariance=cov, std={**unc.std, **inf}, std_apriori={**unc.std_apriori, **inf},
                  scaled_crb={**unc.scaled_crb, **inf}, condition_number=math.inf,
                  groups=(*unc.groups, GIMBAL_GROUP))
    warning = (f"gimbal lock (5.1.2): the CT's second {euler} angle ct_r2 = {r2:.3g} rad lies {distance / sigma:.2g} "
               f"sigma from its lock ({lock}), where ct_r1 and ct_r3 turn about one axis: only their combination is "
               f"determined, so each has std = inf; {advice}")
    return out, warning


def _by_name(names: tuple[str, ...], values: np.ndarray, in_null: np.ndarray) -> dict[str, float]:
    """Per-parameter values as a name -> float dict, ``inf`` in the null space."""
    return dict(zip(names, np.where(in_null, math.inf, values).tolist(), strict=True))


class HeldFit(NamedTuple):
    """What a partial calibration's residual shows of the held errors (:func:`held_cost`).

    Attributes:
        cost: r^T (P V P)^+ r (>= 0), the residual tested against its covariance.
        errors: E[d_h | r], the held errors' estimate, shape (n_h,) [SI].
        gain: G = L (I + L B^T B L)^-1 L, shape (n_h, n_h) [SI^2].
        penalty: d_h^T Sigma_h^+ d_h of that estimate (>= 0): ``cost`` is |rho - B d_h|^2 +
            ``penalty``, the form a robust loss's cost of the net residual takes too.
    """

    cost: float
    errors: np.ndarray
    gain: np.ndarray
    penalty: float


def held_cost(R: np.ndarray, nf: int, rank: int, Sigma_h: np.ndarray, cost: float) -> HeldFit:
    """The cost r^T (P V P)^+ r of a partial calibration's residual r, V = I + J_h Sigma_h J_h^T
    the covariance of the whitened residuals with held errors d_h ~ N(0, Sigma_h), P the
    projector off J_f: chi-square with the fit's dof where the model and Sigma_h are right.

    With J = Q R for [J_f, J_h, r], P acts on R's columns as the projector off the range of
    R_f's ``rank`` leading left singular vectors (of the column-scaled R_f, as the rank of the
    fit was found; a QR's first nf directions span more than a rank-deficient J_f's range, audit
    R), giving B = P R_h and rho = P R_r. By Woodbury with L = Sigma_h^(1/2):
    cost - g^T (I + L B^T B L)^-1 g, g = L B^T rho; and E[d_h | rho] = L (I + L B^T B L)^-1 g,
    the held errors' estimate (what the residual shows of them). With G = L (I + L B^T B L)^-1 L,
    the residual net of that estimate, (I - B G B^T) rho, has the covariance P - B G B^T
    (docs/partial-calibration.md): b_i G b_i^T is what estimating the held errors takes from row
    i's expected square, as the freed parameters' leverage does. The cost is also
    min_d |rho - B d|^2 + d^T Sigma_h^+ d, reached at d_h, whose penalty d_h^T Sigma_h^+ d_h is
    y^T y for y = (I + L B^T B L)^-1 g (y lies in the range of L).

    Args:
        R: R factor of [J_f, J_h, r], shape (p, nf + n_h + 1).
        nf: Number of freed columns.
        rank: Numerical rank of the freed columns (the fit's).
        Sigma_h: The held parameters' covariance, shape (n_h, n_h) [SI] (0 where unknown).
        cost: r^T r, the least-squares cost.

    Returns:
        The cost, the held errors' estimate, G and the estimate's penalty (:class:`HeldFit`).
    """
    Rf, Rh, rr = R[:, :nf], R[:, nf:-1], R[:, -1]
    norms = np.linalg.norm(Rf, axis=0)
    U = np.linalg.svd(Rf / np.where(norms > 0, norms, 1.0), full_matrices=False)[0][:, :rank]
    B = Rh - U @ (U.T @ Rh)
    rho = rr - U @ (U.T @ rr)
    w, E = np.linalg.eigh((Sigma_h + Sigma_h.T) / 2)
    L = (E * np.sqrt(np.clip(w, 0.0, None))) @ E.T
    BL = B @ L
    g = BL.T @ rho
    M = np.eye(len(g)) + BL.T @ BL
    Y = np.linalg.solve(M, np.column_stack([g, L]))  # M^-1 g and M^-1 L from one factorization
    y = Y[:, 0]
    return HeldFit(float(max(cost - g @ y, 0.0)), L @ y, L @ Y[:, 1:], float(y @ y))


@dataclass(frozen=True)
class HeldUncertainty:
    """What holding parameters at an uncertain prior adds (docs/partial-calibration.md).

    Attributes:
        added: A Sigma_h A^T, the freed parameters' covariance from the held ones' errors,
            shape (n_f, n_f) [SI].
        names: Freed then held names.
        joint: Covariance of the freed (propagated) and held parameters together,
            ``[[Cov_c + A Sigma_h A^T, -A Sigma_h], [-Sigma_h A^T, Sigma_h]]``, shape
            (n_f + n_h, n_f + n_h) [SI]: what a later partial calibration holding any of
            them needs.
        undetermined_held: Held parameters the prior could not determine (null sigma).
        undetermined_free: Freed parameters they move, whose sigma is therefore null.
        noise_scale: :func:`held_cost` / S (under a robust loss the loss's cost of the net
            residual plus the held estimate's penalty, over its cost of the residual), the factor
            the conditional covariance was scaled by (1 where the cost was not corrected: 0 dof).
        residual_net: The whitened residual less what the estimated held errors put in it
            (P J_h E[d_h | r]), shape (m,), for the sandwich's middle term and the outlier test;
            None where the cost was not corrected.
        leverage_net: What estimating the held errors takes from each row's expected square
            in ``residual_net``, b_i G b_i^T with b_i row i of P J_h (:func:`held_cost`; times
            the row's IRLS weight under a robust loss, as the freed parameters' leverage), shape
            (m,); None with ``residual_net``.
    """

    added: np.ndarray
    names: tuple[str, ...]
    joint: np.ndarray
    undetermined_held: tuple[str, ...] = ()
    undetermined_free: tuple[str, ...] = ()
    noise_scale: float = 1.0
    residual_net: np.ndarray | None = None
    leverage_net: np.ndarray | None = None

    def std_with(self, free: tuple[str, ...], std: dict[str, float]) -> dict[str, float]:
        """A conditional 1-sigma per freed name (sandwich, bootstrap) with the held term added;
        inf where either is not finite."""
        out = {}
        for k, n in enumerate(free):
            total = std[n] ** 2 + self.added[k, k]
            out[n] = float(math.sqrt(total)) if math.isfinite(std[n]) and np.isfinite(total) else math.inf
        return out


def undetermined(cov: np.ndarray) -> np.ndarray:
    """Which parameters a covariance (shape (k, k), NaN for null) leaves undetermined, shape (k,): a
    NaN variance, or a NaN covariance between two determined ones (which no result writes: it
    counts against both)."""
    unknown = ~np.isfinite(np.diag(cov))
    return unknown | ~np.all(np.isfinite(np.where(unknown[:, None] | unknown[None, :], 0.0, cov)), axis=1)


def with_prior_uncertainty(
    model: CalibrationModel, beta: np.ndarray, free: tuple[str, ...], held: tuple[str, ...], prior: Prior,
    unc: Uncertainty, residual: np.ndarray | None = None, weights: np.ndarray | None = None,
    noise_cost: Callable[[np.ndarray], float] | None = None,
) -> tuple[Uncertainty, HeldUncertainty | None]:
    """Add the held parameters' prior uncertainty to the freed ones' (docs/partial-calibration.md).

    beta_f minimizes S(beta_f, beta_h) with beta_h held at the prior's estimate; to first
    order a held error d_h moves it by -A d_h, A = (J_f^T J_f)^-1 J_f^T J_h, so
    Cov(beta_f) = Cov_conditional + A Sigma_h A^T with Sigma_h the prior's covariance of
    the held parameters (independent of the new data's noise), and Cov(beta_f, beta_h) =
    -A Sigma_h.

    With ``residual``, the held errors' misfit is also taken out of the noise: the variance
    factor becomes :func:`held_cost` / dof, the residuals tested against their covariance
    I + J_h Sigma_h J_h^T, and the conditional covariance is rescaled by it (S / dof had counted
    that misfit as noise, and A Sigma_h A^T counted it again: audit N, vf 4.5 and std twice the
    scatter with a prior from 8 configurations). Under a robust loss (``weights``) A and the held
    errors' estimate are the IRLS-weighted fit's, and the variance factor is the loss's cost of
    the net residual plus the estimate's penalty, over dof, as held_cost is |net|^2 + penalty
    (docs/partial-calibration.md, "Under a robust loss").

    Args:
        model: The model of the data.
        beta: The estimate, full vector [SI].
        free: The freed names.
        held: The held names (uncertain at the prior).
        prior: The prior.
        unc: The conditional uncertainty of the freed parameters.
        residual: The whitened residual at the estimate (unweighted), shape (m,), or None: no
            correction of the noise scale.
        weights: A robust fit's IRLS weight of each row, shape (m,), or None (least squares).
        noise_cost: With ``weights``, the cost whose / dof is the loss's variance factor, of a
            residual shape (m,) (:func:`calib.robust.effective_cost`); ``unc``'s variance factor
            is that of ``residual``.

    Returns:
        The uncertainty with the propagated covariance and std; the held term (None when
        nothing is held).
    """
    if not held:
        return unc, None
    layout = model.layout
    idx = layout.indices(list(free) + list(held))
    # A from the R factor of [J_f, J_h] (built by blocks of poses): J = Q R, so J_f a - J_h and
    # R_f a - R_h have the same norm; lstsq's cutoff of the tall J_f kept.
    rows = model.jacobian_rows(beta, idx)[1]
    nf, nh = len(free), len(held)
    R = jacobian_r_factor(rows, None if residual is None else residual[:, None],
                          None if weights is None else np.sqrt(weights))
    A = np.linalg.lstsq(R[:, :nf], R[:, nf : nf + nh], rcond=np.finfo(float).eps * max(rows.m, nf))[0]
    Sigma_h = prior.covariance_of(held)
    # A held parameter the prior could not determine (NaN) makes the freed ones it moves
    # undetermined, and only those: 0 x NaN would spread it to every freed parameter.
    unknown = undetermined(Sigma_h)
    touched = np.any(A[:, unknown] != 0, axis=1)
    Sigma_known = np.where(unknown[:, None] | unknown[None, :], 0.0, Sigma_h)
    scale, net, lev = 1.0, None, None
    if residual is not None and unc.dof > 0 and math.isfinite(unc.variance_factor):
        cost = unc.variance_factor * unc.dof
        fit = held_cost(R, nf, unc.rank, Sigma_known, cost if weights is None else float(weights @ residual**2))
        d_h, G = fit.errors, fit.gain
        # P J_h = [J_f, J_h] [-A; I], by blocks of poses as J is built.
        X = np.vstack([-A, np.eye(nh)])
        net, lev = residual.copy(), np.empty(residual.size)
        for poses in rows.blocks():
            B = rows.rows(poses) @ X
            net[rows.row_range(poses)] -= B @ d_h
            lev[rows.row_range(poses)] = ((B @ G) * B).sum(axis=1) * (1.0 if weights is None
                                                                      else weights[rows.row_range(poses)])
        if weights is None:
            cost_held = fit.cost
        else:  # the loss's cost: fit.cost is of the weighted rows, in other units than unc's (a mixed ratio)
            assert noise_cost is not None, "with_prior_uncertainty: weights (a robust loss) need noise_cost"
            cost_held = noise_cost(net) + fit.penalty
        scale = cost_held / cost if cost > 0 else 1.0
        unc = replace(unc, covariance=unc.covariance * scale, variance_factor=cost_held / unc.dof,
                      std={n: v * math.sqrt(scale) for n, v in unc.std.items()})
    added = A @ Sigma_known @ A.T
    added[touched, :] = np.nan
    added[:, touched] = np.nan
    with np.errstate(invalid="ignore"):
        total = unc.covariance + added
        cross = -A @ Sigma_known
    cross[touched, :] = np.nan
    cross[:, unknown] = np.nan
    std = {n: float(np.sqrt(total[k, k])) if np.isfinite(total[k, k]) and math.isfinite(unc.std[n]) else math.inf
           for k, n in enumerate(free)}
    joint = np.block([[total, cross], [cross.T, Sigma_h]])
    lost = (tuple(n for n, u in zip(held, unknown, strict=True) if u),
            tuple(n for n, t in zip(free, touched, strict=True) if t))
    held_unc = HeldUncertainty(added, (*free, *held), joint, *lost, scale, net, lev)
    return replace(unc, covariance=total, std=std), held_unc


