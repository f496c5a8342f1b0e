"""Relaxed pool design (thesis 4.8) with an optimality certificate (docs/design.md).

Minimize Phi(sum_i w_i F_i) over unit-sum weights w >= 0 (4.8 divided by N). E, which is
not differentiable where lambda_min is repeated, is solved as a semidefinite program by
:mod:`calib.design.eoptimal`. For D and A each iteration combines three monotone moves on
the convex problem:

1. a multiplicative update ``w_i <- w_i (s_i / sum_j w_j s_j)^lambda`` (Titterington /
   Silvey-Titterington-Torsney for D with lambda = 1; Fellman/Yu's lambda = 1/2 for A);
2. a Fedorov-Wynn vertex step toward the pose of largest sensitivity, exact line search;
3. a pairwise (away) step moving weight from the support pose of smallest sensitivity to
   that of largest, exact line search.

The stopping rule is the equivalence theorem: ``gap = max_i s_i / sum_i w_i s_i - 1``
(for E with the dual matrix of docs/design.md, 3a);
for D this is the Kiefer-Wolfowitz ``max_i tr(F^-1 F_i) / n - 1`` and bounds the D-efficiency of w
from below by ``exp(-gap)`` (docs/design.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from calib.design.criteria import (
    Criterion,
    information_of,
    is_singular,
    reference_sum,
    sensitivities,
    value,
)
from calib.design.eoptimal import solve_e
from calib.design.errors import SingularDesignError

PRUNE = 1e-2  # relative weight below which a multiplicative step drops a pose
PAIRWISE_STEPS = (10, 100)  # vertex-exchange steps per iteration: large support, support <= 5 n
_EXPONENT = {Criterion.D: 1.0, Criterion.A: 0.5}


@dataclass(frozen=True)
class RelaxedResult:
    """Solution of the relaxed problem at unit total weight.

    Attributes:
        weights: Unit-sum weights per candidate, shape (M,).
        F: Information sum_i w_i F_i (scaled), shape (n, n).
        value: Phi(F) (scaled; D: -log det of the scaled F).
        gap: Equivalence-theorem gap max_i s_i / sum w s - 1 (>= 0; 0 at the optimum).
        iterations: Iterations run.
        converged: Whether gap <= tol.
    """

    weights: np.ndarray
    F: np.ndarray
    value: float
    gap: float
    iterations: int
    converged: bool


def _information(weights: np.ndarray, blocks: np.ndarray) -> np.ndarray:
    """sum_i w_i B_i^T B_i over the support of w, shape (n, n): from the blocks, so that no
    (M, n, n) stack of the candidates' information is held (925 MB for 100,000 candidates of
    34 parameters; the large-data audit)."""
    support = np.flatnonzero(weights)
    X = (blocks[support] * np.sqrt(weights[support])[:, None, None]).reshape(-1, blocks.shape[2])
    F = X.T @ X
    return (F + F.T) / 2


def _line_search_d(F: np.ndarray, D: np.ndarray, t_max: float) -> float:
    """Maximizer of log det(F + t D) on [0, t_max].

    With mu_k the generalized eigenvalues of (D, F), the slope of -log det(F + t D) is
    g(t) = -sum_k mu_k / (1 + t mu_k), increasing in t (g' = sum_k mu_k^2 / (1 + t mu_k)^2).
    """
    mu = scipy.linalg.eigh(D, F, eigvals_only=True)

    def slope(t: float) -> tuple[float, float]:
        """g(t) and g'(t); g = +inf where F + t D is not positive definite."""
        den = 1.0 + t * mu
        if np.any(den <= 0):
            return np.inf, 0.0
        ratio = mu / den
        return -float(np.sum(ratio)), float(ratio @ ratio)

    return _root_of_slope(slope, mu, t_max)


def _line_search_a(F: np.ndarray, D: np.ndarray, t_max: float) -> float:
    """Minimizer of tr (F + t D)^-1 on [0, t_max], exactly.

    With F V = D V diag(1/mu) normalized as V^T F V = I (scipy's generalized eigh), V^T D V =
    diag(mu), so (F + t D)^-1 = V diag(1 / (1 + t mu)) V^T and tr (F + t D)^-1 =
    sum_k c_k / (1 + t mu_k), c_k = |v_k|^2: its slope g(t) = -sum_k c_k mu_k / (1 + t mu_k)^2
    increases in t (g' = 2 sum_k c_k mu_k^2 / (1 + t mu_k)^3). One decomposition per search,
    where bisection on the slope took ~40 Cholesky factors and inverses (a `--criterion A`
    design of 100 IRISS candidates: 7 minutes; the safety audit).
    """
    mu, V = scipy.linalg.eigh(D, F)
    c = np.sum(V * V, axis=0)

    def slope(t: float) -> tuple[float, float]:
        den = 1.0 + t * mu
        if np.any(den <= 0):
            return np.inf, 0.0
        ratio = mu / den
        w = c * ratio / den
        return -float(np.sum(w)), 2.0 * float(w @ ratio)

    return _root_of_slope(slope, mu, t_max)


def _root_of_slope(slope, mu: np.ndarray, t_max: float) -> float:
    """The step t in [0, t_max] where an increasing slope g(t) (with g' > 0; g = +inf where
    1 + t mu_k <= 0 for some k) changes sign: Newton's method safeguarded by a bracket [lo, hi]
    with g(lo) <= 0 < g(hi) (a step leaving the bracket is replaced by its midpoint), to the
    resolution of floats in ~6 evaluations where bisection needs 60. The result is lo: a step
    that never overshoots."""
    if t_max <= 0 or slope(0.0)[0] >= 0:
        return 0.0
    neg = mu[mu < 0]
    cap = t_max if neg.size == 0 else min(t_max, -1.0 / neg.min() * (1 - 1e-12))
    if slope(cap)[0] <= 0:
        return cap
    lo, hi = 0.0, cap
    t = 0.0
    g, dg = slope(t)
    for _ in range(100):
        t_new = t - g / dg if dg > 0 else (lo + hi) / 2
        if t_new == t:  # Newton is at the resolution of floats at t
            if g <= 0:
                break
            t_new = np.nextafter(t, lo)  # past the root by a rounding error: step back
        if not lo < t_new < hi:
            t_new = (lo + hi) / 2
            if not lo < t_new < hi:  # lo and hi are adjacent floats
                break
        t = t_new
        g, dg = slope(t)
        if g <= 0:
            lo = t
        else:
            hi = t
        if hi - lo <= 4 * np.finfo(float).eps * hi:
            break
    return float(lo)


def solve_relaxed(
    blocks: np.ndarray,
    criterion: Criterion = Criterion.D,
    *,
    tol: float = 1e-4,
    max_iterations: int = 5000,
    weights0: np.ndarray | None = None,
) -> RelaxedResult:
    """Approximate design on a candidate pool, certified by the equivalence theorem.

    Args:
        blocks: Scaled whitened Jacobian blocks of the M candidates, shape (M, rows, n).
        criterion: D, A or E.
        tol: Stop when the relative equivalence gap is at most this.
        max_iterations: Iteration limit.
        weights0: Start weights, shape (M,); uniform by default.

    Returns:
        The relaxed solution (weights sum to 1).

    Raises:
        SingularDesignError: even all candidates together leave F singular.
    """
    M, rows, n = blocks.shape
    w = np.full(M, 1.0 / M) if weights0 is None else np.asarray(weights0, dtype=float) / np.sum(weights0)
    F = _information(w, blocks)
    if is_singular(F) or not np.isfinite(value(F, criterion)):
        raise SingularDesignError(
            f"the {M} candidates together leave the Fisher information of the {n} free parameters singular; "
            "widen the pool, or fix the unidentifiable parameters"
        )
    if criterion is Criterion.E:  # not differentiable: its own method and certificate
        start = solve_relaxed(blocks, Criterion.D, tol=1e-3).weights if weights0 is None else w
        w, gap, steps, done = solve_e(blocks, start, tol, max_iterations)
        F = _information(w, blocks)
        return RelaxedResult(w, F, float(value(F, criterion)), gap, steps, done)
    lam = _EXPONENT[criterion]
    gap = np.inf

    def step(F: np.ndarray, D: np.ndarray, t_max: float) -> float:
        return (_line_search_d if criterion is Criterion.D else _line_search_a)(F, D, t_max)

    it = 0
    while it < max_iterations:
        it += 1
        s = sensitivities(F, blocks, criterion)
        ref = reference_sum(F, criterion)
        gap = float(np.max(s) / ref - 1.0)
        if gap <= tol:
            break
        j_plus = int(np.argmax(s))
        w_new = w * (np.maximum(s, 0.0) / ref) ** lam
        w_new /= w_new.sum()
        # Drop what the multiplicative steps have nearly removed: a vertex step below
        # re-adds any pose that the equivalence theorem still wants.
        # Only poses the update shrinks (s_i < sum w s) are dropped, never a fresh vertex.
        keep = (w_new > PRUNE * np.max(w_new)) | (s >= ref)
        if not np.all(keep):
            w_try = np.where(keep, w_new, 0.0)
            w_try /= w_try.sum()
            F_try = _information(w_try, blocks)
            if np.isfinite(value(F_try, criterion)):
                w_new = w_try
        w = w_new
        F = _information(w, blocks)
        # Vertex (Fedorov-Wynn) step: w <- (1 - a) w + a e_j, i.e. along F + a (F_j - F).
        F_plus = information_of(blocks, j_plus)
        a = step(F, F_plus - F, 1.0 - 1e-12)
        if a > 0:
            w = (1 - a) * w
            w[j_plus] += a
            F = (1 - a) * F + a * F_plus
        # Pairwise (vertex-exchange) steps within the support: cheap, and what removes
        # the weight of poses that the optimum does not use.
        support = np.flatnonzero(w > 0)
        steps = PAIRWISE_STEPS[0] if support.size > 5 * n else PAIRWISE_STEPS[1]
        for _ in range(min(2 * support.size, steps)):
            s_sup = sensitivities(F, blocks[support], criterion)
            hi, lo = int(np.argmax(s_sup)), int(np.argmin(s_sup))
            if (s_sup[hi] - s_sup[lo]) <= 0.1 * tol * reference_sum(F, criterion):
                break
            jp, jm = int(support[hi]), int(support[lo])
            D = information_of(blocks, jp) - information_of(blocks, jm)
            t = step(F, D, float(w[jm]))
            if t <= 0:
                break
            w[jp] += t
            w[jm] = 0.0 if t >= w[jm] * (1 - 1e-12) else w[jm] - t
            F = F + t * D
            if w[jm] == 0.0:
                support = np.flatnonzero(w > 0)
    return RelaxedResult(w, F, float(value(F, criterion)), gap, it, gap <= tol)
