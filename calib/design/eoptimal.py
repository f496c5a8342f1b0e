"""E-optimal relaxed design: maximize lambda_min(sum_i w_i F_i) on the simplex, certified
by a dual matrix (docs/design.md, "E: a barrier method with a dual certificate").

lambda_min is not differentiable where the smallest eigenvalue is repeated, and that is where
E-optimal designs usually are, so the single-eigenvector sensitivity v^T F_i v of the D/A
solver gives no certificate there (a gap of 3.9 on the AR-607 after 5000 iterations). Here:

* the problem ``max t  s.t.  sum_i w_i F_i - t I >= 0, sum_i w_i = 1, w >= 0`` is solved
  on a working set of candidates by a primal log-barrier method (Boyd & Vandenberghe 11.3,
  Newton's method with the equality constraint in the KKT system);
* its dual, ``min_E max_i tr(E F_i)`` over E >= 0 with tr E = 1, gives for ANY such E an
  upper bound ``U = max_i tr(E F_i) >= OPT``; the barrier's ``E = S^-1 / tr S^-1`` (S = F - t I)
  is checked against every candidate, and those that break ``U <= lambda_min (1 + tol)`` join
  the working set (column generation);
* the gap ``U / lambda_min(F) - 1 >= 0`` bounds the E-efficiency of w from below by
  1 / (1 + gap); with E = v v^T it is the usual equivalence-theorem gap.
"""

from __future__ import annotations

import math

import numpy as np

from calib.design.criteria import information_of

TAU_FACTOR = 10.0  # barrier parameter growth per centering
NEWTON_TOL = 1e-9  # Newton decrement^2 / 2 that ends a centering
MAX_ROUNDS = 40  # column-generation rounds
ADD_PER_ROUND = 20  # candidates added to the working set per round (at most)


def _chol_inverse(S: np.ndarray) -> np.ndarray | None:
    """L^-1 of S = L L^T, or None if S is not positive definite."""
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return None
    return np.linalg.solve(L, np.eye(S.shape[0]))


def _barrier(F_set: np.ndarray, w: np.ndarray, t: float, tau: float) -> float:
    """-tau t - log det(F(w) - t I) - sum log w; +inf outside the domain."""
    if np.any(w <= 0):
        return math.inf
    S = np.tensordot(w, F_set, axes=(0, 0)) - t * np.eye(F_set.shape[1])
    try:  # positive definite, and its log det, from one factorization
        L = np.linalg.cholesky((S + S.T) / 2)
    except np.linalg.LinAlgError:
        return math.inf
    return -tau * t - 2.0 * float(np.sum(np.log(np.diag(L)))) - float(np.sum(np.log(w)))


def _center(F_set: np.ndarray, w: np.ndarray, t: float, tau: float, budget: int) -> tuple[np.ndarray, float, int]:
    """Newton's method on the barrier at tau from a strictly feasible (w, t); returns (w, t, steps)."""
    s, n = F_set.shape[0], F_set.shape[1]
    eye = np.eye(n)
    steps = 0
    f = _barrier(F_set, w, t, tau)
    while steps < budget:
        steps += 1
        S = np.tensordot(w, F_set, axes=(0, 0)) - t * eye
        Li = _chol_inverse((S + S.T) / 2)
        assert Li is not None  # the line search keeps S positive definite
        # P_k = L^-1 A_k L^-T for A_k = F_i (w_i) and -I (t): the Hessian is <P_k, P_l> (+ 1/w^2).
        P = np.concatenate([Li @ F_set @ Li.T, -(Li @ Li.T)[None]])
        X = P.reshape(s + 1, n * n)
        H = X @ X.T
        H[np.arange(s), np.arange(s)] += 1.0 / w**2
        g = -np.trace(P, axis1=1, axis2=2)
        g[:s] -= 1.0 / w
        g[s] -= tau
        K = np.zeros((s + 2, s + 2))
        K[: s + 1, : s + 1] = H
        K[:s, s + 1] = K[s + 1, :s] = 1.0
        try:
            sol = np.linalg.solve(K, np.concatenate([-g, [0.0]]))
        except np.linalg.LinAlgError:
            sol = np.linalg.lstsq(K, np.concatenate([-g, [0.0]]), rcond=None)[0]
        dx = sol[: s + 1]
        decrement = float(-g @ dx)
        if decrement / 2 <= NEWTON_TOL:
            break
        dw, dt = dx[:s], float(dx[s])
        shrink = dw < 0
        alpha = min(1.0, 0.99 * float(np.min(-w[shrink] / dw[shrink]))) if shrink.any() else 1.0
        while alpha > 1e-12:  # backtracking (Armijo, 0.25): the barrier is +inf outside the domain
            f_new = _barrier(F_set, w + alpha * dw, t + alpha * dt, tau)
            if f_new <= f - 0.25 * alpha * decrement:
                break
            alpha /= 2
        else:
            break
        w, t, f = w + alpha * dw, t + alpha * dt, f_new
    return w, t, steps


def certificate(F: np.ndarray, E: np.ndarray, blocks: np.ndarray) -> tuple[float, float]:
    """lambda_min(F) and the dual bound U = max_i tr(E F_i) >= OPT for E >= 0 with tr E = 1.

    Args:
        F: Information of the design (unit weight), shape (n, n).
        E: Dual matrix, positive semidefinite, unit trace, shape (n, n).
        blocks: Candidate blocks B_i (F_i = B_i^T B_i), shape (M, rows, n).
    """
    return float(np.linalg.eigvalsh(F)[0]), float(np.max(_scores(E, blocks)))


def _dual(F: np.ndarray, t: float) -> np.ndarray:
    """The barrier's dual matrix E = S^-1 / tr S^-1 for S = F - t I (or v v^T if S is singular)."""
    n = F.shape[0]
    Li = _chol_inverse(F - t * np.eye(n))
    if Li is None:  # a step sat on the boundary: E from the smallest eigenvector
        _, V = np.linalg.eigh(F)
        return np.outer(V[:, 0], V[:, 0])
    E = Li.T @ Li
    return E / np.trace(E)


def _scores(E: np.ndarray, blocks: np.ndarray) -> np.ndarray:
    """tr(E F_i) of every candidate, shape (M,)."""
    M, rows, n = blocks.shape
    d, V = np.linalg.eigh((E + E.T) / 2)
    C = V * np.sqrt(np.clip(d, 0.0, None))  # E = C C^T
    return np.sum((blocks.reshape(M * rows, n) @ C).reshape(M, rows * n) ** 2, axis=1)


def solve_e(
    blocks: np.ndarray, start: np.ndarray, tol: float, max_steps: int
) -> tuple[np.ndarray, float, int, bool]:
    """E-optimal unit-sum weights on the candidates.

    Every centering's dual matrix bounds the optimum; the best bound is kept, since at large
    barrier parameters S = F - t I loses its digits to rounding and the bound degrades again
    (on the trigonometric test the gap falls 10x per centering to 3e-8, then rises).

    Args:
        blocks: Scaled candidate blocks, shape (M, rows, n).
        start: Weights whose support (with positive weight) gives a nonsingular information:
            the first working set, shape (M,).
        tol: Stop when the certified gap U / lambda_min - 1 is at most this.
        max_steps: Newton steps in all.

    Returns:
        The best weights found (M,; zero off the working set), the certified gap of exactly
        these weights, Newton steps taken, whether gap <= tol.
    """
    M, n = blocks.shape[0], blocks.shape[2]
    work = np.flatnonzero(start > 0)
    w_work = start[work] / start[work].sum()
    steps = 0
    upper = math.inf  # the best dual bound on OPT so far
    best_w, best_lam = np.zeros(M), -math.inf
    score = np.zeros(M)
    for _ in range(MAX_ROUNDS):
        F_set = information_of(blocks, work)
        lam0 = float(np.linalg.eigvalsh(np.tensordot(w_work, F_set, axes=(0, 0)))[0])
        t = 0.5 * lam0 if lam0 > 0 else lam0 - 1.0  # strictly inside: F(w) - t I > 0
        s = work.size
        tau = (n + s) / max(abs(lam0), np.finfo(float).tiny)
        while steps < max_steps:
            w_work, t, k = _center(F_set, w_work, t, tau, max_steps - steps)
            steps += k
            F = np.tensordot(w_work, F_set, axes=(0, 0))
            F = (F + F.T) / 2
            lam = float(np.linalg.eigvalsh(F)[0])
            if lam > best_lam:
                best_lam = lam
                best_w = np.zeros(M)
                best_w[work] = w_work
            score = _scores(_dual(F, t), blocks)  # tr(E F_i) of every candidate
            upper = min(upper, float(np.max(score)))
            restricted_gap = (n + s) / tau  # of the working set's problem, at exact centering
            if upper / best_lam - 1.0 <= tol or restricted_gap <= 1e-10 * max(abs(t), np.finfo(float).tiny):
                break
            tau *= TAU_FACTOR
        if upper / best_lam - 1.0 <= tol or steps >= max_steps:
            break
        # Column generation: the candidates that the last dual matrix says would raise lambda_min.
        score[work] = -math.inf
        new = np.argsort(score)[::-1][:ADD_PER_ROUND]
        new = new[score[new] > best_lam * (1 + tol / 2)]
        if new.size == 0:
            break
        # Keep the working set small: drop what the barrier drove to (near) zero.
        alive = w_work > 1e-9 * w_work.max()
        work = np.concatenate([work[alive], new])
        w_work = np.concatenate([w_work[alive] * (1 - 0.1), np.full(new.size, 0.1 / new.size)])
    gap = upper / best_lam - 1.0 if best_lam > 0 else math.inf
    return best_w, float(gap), steps, bool(gap <= tol)
