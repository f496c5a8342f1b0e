"""Exact N-point designs from a relaxed solution: efficient rounding, then exchange.

1. Efficient rounding (Pukelsheim & Rieder 1992) of the unit weights w to counts n_i
   summing to N: n_i = ceil((N - p/2) w_i) on the p support points (the N largest if
   p > N), then adjust one count at a time (raise argmin n_j/w_j, lower argmax (n_j-1)/w_j).
2. A pose is measured once (4.7's rho_i in {0, 1}): surplus copies go, one at a time, to
   the unused candidate of largest sensitivity.
3. Fedorov exchange: swap a chosen pose for an unused one while Phi decreases; each pass
   tries every chosen pose against the ``n_try`` unused candidates of largest
   sensitivity and takes the best swap (batched criterion evaluation); when none of
   them improves, against every unused candidate (within :data:`FULL_PASS_BUDGET` swaps in all).

docs/design.md.
"""

from __future__ import annotations

import math

import numpy as np

from calib.design.criteria import Criterion, information_of, is_singular, sensitivities, value


def efficient_rounding(weights: np.ndarray, N: int, threshold: float = 1e-8) -> np.ndarray:
    """Counts per candidate summing to N, shape (M,) int (Pukelsheim-Rieder)."""
    w = np.asarray(weights, dtype=float)
    support = np.flatnonzero(w > threshold * w.max())
    if support.size > N:
        support = support[np.argsort(-w[support], kind="stable")[:N]]
    ws = w[support] / w[support].sum()
    p = support.size
    n = np.ceil((N - p / 2) * ws).astype(int)
    n = np.maximum(n, 0)
    while n.sum() < N:
        n[int(np.argmin(n / ws))] += 1
    while n.sum() > N:
        ratio = np.where(n > 0, (n - 1) / ws, -np.inf)
        n[int(np.argmax(ratio))] -= 1
    counts = np.zeros(w.size, dtype=int)
    counts[support] = n
    return counts


def exact_design(
    blocks: np.ndarray,
    weights: np.ndarray,
    N: int,
    criterion: Criterion = Criterion.D,
    *,
    n_try: int = 64,
    max_passes: int = 200,
) -> np.ndarray:
    """N distinct candidate indices from relaxed weights (rounding + exchange).

    Args:
        blocks: Scaled whitened Jacobian blocks, shape (M, rows, n).
        weights: Relaxed unit weights, shape (M,).
        N: Number of poses (<= M).
        criterion: D, A or E.
        n_try: Unused candidates tried per exchange pass.
        max_passes: Exchange passes at most.

    Returns:
        Sorted indices, shape (N,).
    """
    M = blocks.shape[0]
    counts = efficient_rounding(weights, N)
    chosen = [int(i) for i in np.flatnonzero(counts)]
    surplus = int(counts.sum() - len(chosen))
    F = information_of(blocks, chosen).sum(axis=0)
    used = np.zeros(M, dtype=bool)
    used[chosen] = True
    for _ in range(surplus):  # step 2: one pose, one measurement
        s = _sens(F, blocks, criterion)
        s[used] = -np.inf
        j = int(np.argmax(s))
        chosen.append(j)
        used[j] = True
        F = F + information_of(blocks, j)
    singular0, value0 = _objective(F, criterion)
    cur_singular, cur = bool(singular0), float(value0)
    budget = FULL_PASS_BUDGET  # swaps left for full passes, over the whole exchange
    for _ in range(max_passes):  # step 3: Fedorov exchange
        s = _sens(F, blocks, criterion)
        s[used] = -np.inf
        n_open = int(np.sum(np.isfinite(s)))
        k = min(n_try, n_open)
        if k == 0:
            break
        cand = np.argpartition(-s, k - 1)[:k]
        swap = _best_swap(F, blocks, chosen, cand, criterion, cur_singular, cur)
        if swap is None and k < n_open and len(chosen) * n_open <= budget:
            budget -= len(chosen) * n_open
            # The shortlist ranks by the sensitivity of adding a pose, not of swapping one: at N near
            # N_min an improving swap ranked 124th-226th of 400 (the design audit: A 14 % lower after it).
            rest = np.setdiff1d(np.flatnonzero(np.isfinite(s)), cand)
            swap = min((sw for start in range(0, rest.size, n_try)
                        if (sw := _best_swap(F, blocks, chosen, rest[start : start + n_try], criterion,
                                             cur_singular, cur)) is not None),
                       key=lambda sw: (sw[3], sw[2]), default=None)
        if swap is None:
            break
        a, new, value_new, singular_new = swap
        out = chosen[a]
        chosen[a] = new
        used[out], used[new] = False, True
        F = F - information_of(blocks, out) + information_of(blocks, new)
        cur_singular, cur = singular_new, value_new
    return np.sort(np.array(chosen, dtype=int))


FULL_PASS_BUDGET = 200_000
"""Swaps (chosen poses x unused candidates) at most, over the whole exchange, for its passes over every
unused candidate where the shortlist finds none that improves: about 3 s of criterion evaluations at n = 34
(the AR-607 bench problem, N = 30 of a 2,000-pose pool: 60,000 swaps, 1.0 s, on a loaded host), so
large pools keep the shortlist's result."""


def _best_swap(F: np.ndarray, blocks: np.ndarray, chosen: list[int], cand: np.ndarray, criterion: Criterion,
               cur_singular: bool, cur: float) -> tuple[int, int, float, bool] | None:
    """The best swap of a chosen pose for one of ``cand`` if it improves the design, else None.

    Returns:
        (position in ``chosen``, candidate index, Phi after, singular after), or None.
    """
    idx = np.array(chosen)
    trial = (F[None, None] - information_of(blocks, idx)[:, None]
             + information_of(blocks, cand)[None, :])  # (N, k, n, n)
    singular, vals = _objective(trial, criterion)
    best = int(np.lexsort((vals.ravel(), singular.ravel()))[0])  # nonsingular first, then by value
    a, b = np.unravel_index(best, vals.shape)
    gain = vals[a, b] < cur - 1e-12 * max(1.0, abs(cur))
    if not ((cur_singular and not singular[a, b]) or (singular[a, b] == cur_singular and gain)):
        return None
    return int(a), int(cand[b]), float(vals[a, b]), bool(singular[a, b])


def _objective(F: np.ndarray, criterion: Criterion) -> tuple[np.ndarray, np.ndarray]:
    """(singular, Phi) of one or a batch of designs, compared lexicographically: a singular
    design's Phi is its regularized D value, so that an exchange from a singular rounding
    (E-optimal weights at N = N_min) moves towards a nonsingular F."""
    v = np.asarray(value(F, criterion), dtype=float)
    singular = ~np.isfinite(v)
    if singular.any():
        v = np.where(singular, np.asarray(value(_regularized(F), Criterion.D), dtype=float), v)
    return singular, v


def _sens(F: np.ndarray, blocks: np.ndarray, criterion: Criterion) -> np.ndarray:
    """Sensitivities at F; where F is singular, the D-criterion's on a regularized F."""
    if not is_singular(F) and math.isfinite(float(value(F, criterion))):  # (D's value can be finite on rounding)
        return sensitivities(F, blocks, criterion)
    return sensitivities(_regularized(F), blocks, Criterion.D)


def _regularized(F: np.ndarray) -> np.ndarray:
    """F + 1e-9 (tr F / n) I for one or a batch of (possibly singular) information matrices."""
    n = F.shape[-1]
    eps = 1e-9 * np.maximum(np.trace(F, axis1=-2, axis2=-1) / n, 1e-300)
    return F + np.asarray(eps)[..., None, None] * np.eye(n)
