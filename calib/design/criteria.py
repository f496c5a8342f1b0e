"""Optimality criteria Phi(F) (thesis 4.1) on scaled information, and their sensitivities.

All functions take *scaled* information ``F_s = D^-1 F D^-1`` (3.32: D = reference
column norms, see :func:`reference_scale`) so that A and E do not depend on units;
D is unit-invariant anyway (it moves by the constant 2 sum log d_j). docs/design.md.

* D: Phi = -log det F_s;   sensitivity s_i = tr(F_s^-1 F_i,s)
* A: Phi = tr F_s^-1;      s_i = tr(F_s^-2 F_i,s)
* E: Phi = -lambda_min(F_s); s_i = v^T F_i,s v (v: unit eigenvector of lambda_min)

``s_i = -dPhi/dw_i`` for F_s = sum_i w_i F_i,s. Equivalence theorem (Kiefer-Wolfowitz for
D): a unit-weight design is optimal iff max_i s_i <= sum_i w_i s_i (= n for D).
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np

from calib.design.errors import DesignError


class Criterion(StrEnum):
    """Scalarization of the Fisher information (4.1)."""

    D = "D"
    A = "A"
    E = "E"

    @classmethod
    def parse(cls, value: str | Criterion) -> Criterion:
        try:
            return cls(str(value.value if isinstance(value, Criterion) else value).upper())
        except ValueError:
            raise DesignError(f"criterion: expected D, A or E, got {value!r}") from None


def reference_scale(blocks: np.ndarray) -> np.ndarray:
    """Scaling D of 3.32: RMS per-pose column norm of the whitened Jacobian, shape (n,).

    Args:
        blocks: Whitened Jacobian blocks of a reference set of poses, shape (N, rows, n).

    Returns:
        d_j = sqrt(mean_i ||B_i e_j||^2) [1/unit of parameter j]; 1 where a column is zero.
    """
    d = np.sqrt(np.mean(np.sum(blocks**2, axis=1), axis=0))
    return np.where(d > 0, d, 1.0)


def information_of(blocks: np.ndarray, idx) -> np.ndarray:
    """B_i^T B_i of the candidates ``idx`` (an index: (n, n); an index array: (k, n, n))."""
    B = blocks[idx]
    return np.einsum("...ri,...rj->...ij", B, B)


def log_det(F: np.ndarray) -> np.ndarray:
    """log det of symmetric matrices, shape (..., n, n) -> (...); -inf where not positive definite."""
    sign, ld = np.linalg.slogdet(F)
    return np.where(sign > 0, ld, -np.inf)


def _singular(lam: np.ndarray) -> np.ndarray:
    """Eigenvalues (ascending, shape (..., n)) of a matrix that is singular at rounding level."""
    return lam[..., 0] <= 1e-12 * np.maximum(np.abs(lam[..., -1]), np.finfo(float).tiny)


def is_singular(F: np.ndarray) -> bool:
    """Whether a scaled information matrix (n, n) is singular to rounding (lambda_min <= 1e-12 lambda_max).

    The D criterion's log det stays finite on such a matrix (its rounding-level eigenvalues
    keep a positive sign about half the time), so singularity is decided here, not by Phi.
    """
    return bool(_singular(np.linalg.eigvalsh(F)))


def value(F: np.ndarray, criterion: Criterion) -> np.ndarray:
    """Phi(F) for one or a batch of scaled information matrices; +inf where singular.

    Args:
        F: Shape (..., n, n).
        criterion: D, A or E.

    Returns:
        Shape (...).
    """
    if criterion is Criterion.D:
        return -log_det(F)
    lam = np.linalg.eigvalsh(F)
    singular = _singular(lam)
    if criterion is Criterion.A:
        safe = np.where(singular[..., None], 1.0, lam)
        return np.where(singular, np.inf, np.sum(1.0 / safe, axis=-1))
    return np.where(singular, np.inf, -lam[..., 0])


def total_information(F: np.ndarray, held: np.ndarray) -> np.ndarray:
    """The information equivalent to the freed parameters' total covariance (docs/design.md, 10).

    The trailing ``k = held.shape[0]`` rows and columns of ``F`` are parameters held at a
    prior's values with covariance ``held``; the freed ones' covariance is then
    ``Cov_c + A held A^T``, ``Cov_c = F_ff^-1``, ``A = F_ff^-1 F_fh`` (docs/partial-calibration.md),
    and this returns its inverse, so that :func:`value` scores the total covariance.

    Args:
        F: Scaled information of freed then held parameters, shape (..., n_f + k, n_f + k).
        held: Scaled prior covariance of the held ones, shape (k, k).

    Returns:
        Shape (..., n_f, n_f); zeros (singular, +inf for :func:`value`) where F_ff is singular.
    """
    nf = F.shape[-1] - held.shape[0]
    Fff, Ffh = F[..., :nf, :nf], F[..., :nf, nf:]
    regular = ~_singular(np.linalg.eigvalsh(Fff))
    out = np.zeros_like(Fff)
    cov_c = np.linalg.inv(Fff[regular])
    A = cov_c @ Ffh[regular]
    total = cov_c + A @ held @ np.swapaxes(A, -1, -2)
    out[regular] = np.linalg.inv(0.5 * (total + np.swapaxes(total, -1, -2)))
    return out


def sensitivities(F: np.ndarray, blocks: np.ndarray, criterion: Criterion) -> np.ndarray:
    """s_i = -dPhi(F)/dw_i of adding weight to pose i, shape (N,).

    Args:
        F: Current scaled information, shape (n, n), positive definite.
        blocks: Scaled whitened Jacobian blocks B_i (F_i = B_i^T B_i), shape (N, rows, n).
        criterion: D, A or E.
    """
    N, rows, n = blocks.shape
    flat = blocks.reshape(N * rows, n)
    if criterion is Criterion.E:
        _, V = np.linalg.eigh(F)
        return np.sum((flat @ V[:, 0]).reshape(N, rows) ** 2, axis=1)
    L = np.linalg.cholesky(F)
    Linv = np.linalg.inv(L)
    if criterion is Criterion.D:
        G = flat @ Linv.T  # rows of B_i L^-T
    else:
        G = flat @ (Linv.T @ Linv)  # rows of B_i F^-1
    return np.sum((G * G).reshape(N, rows * n), axis=1)


def reference_sum(F: np.ndarray, criterion: Criterion) -> float:
    """sum_i w_i s_i at a unit-weight design with information F: n, tr F^-1, lambda_min."""
    if criterion is Criterion.D:
        return float(F.shape[0])
    if criterion is Criterion.A:
        return float(np.trace(np.linalg.inv(F)))
    return float(np.linalg.eigvalsh(F)[0])


def d_efficiency(F_exact: np.ndarray, F_reference: np.ndarray) -> float:
    """(det F_exact / det F_reference)^(1/n): D-efficiency of a design against a reference."""
    n = F_exact.shape[0]
    return float(np.exp((log_det(F_exact) - log_det(F_reference)) / n))


def directional(F: np.ndarray, D: np.ndarray, criterion: Criterion) -> float:
    """-dPhi(F + t D)/dt at t = 0: tr(F^-1 D) (D), tr(F^-2 D) (A), v^T D v (E)."""
    if criterion is Criterion.E:
        _, V = np.linalg.eigh(F)
        return float(V[:, 0] @ D @ V[:, 0])
    Finv = np.linalg.inv(F)
    if criterion is Criterion.D:
        return float(np.sum(Finv * D))
    return float(np.sum((Finv @ Finv) * D))
