"""Point-by-point design (thesis 4.1.2, 4.9, 7.1, 7.7; docs/design.md).

Seed with N_min = ceil(n / r) random feasible poses (4.10; more while F stays singular),
then add one pose at a time: ``min_q Phi(sum_i F_i + F(q)) [+ spread term]`` subject to
the constraints, over continuous joint values. Each step screens a fixed sample of
random feasible poses with the batched criterion and polishes the ``n_starts`` best with
SLSQP (constraint functions g(q) >= 0, joint limits as bounds, forward-difference
gradients from one batched evaluation of h + 1 poses). Finally every seed pose is
re-optimized once against the others (a coordinate exchange), which only lowers Phi.
Optionally (``exchange_passes``), whole passes of that exchange over every pose follow,
until a pass moves none (docs/design.md, 5).

Self-collision (``[collision]``, :mod:`calib.design.collision`): contact is a yes/no
answer of the pose and not differentiable in q (the nearest pair's signed distance jumps
from pair to pair and has kinks; meshes are convex hulls), so it is not an SLSQP
constraint. Screen and seed poses that collide
are dropped once; an SLSQP optimum that collides is rejected and the search polishes the
next start instead (up to :data:`COLLISION_START_FACTOR` times ``n_starts`` starts); if
every polished optimum collides the best screened pose, which does not, is kept.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from calib.design.constraints import Constraints
from calib.design.criteria import Criterion, total_information, value
from calib.design.errors import DesignError, SingularDesignError
from calib.design.information import Candidates, InformationModel

MARGIN = 1e-9  # constraints are tightened by this while optimizing (m, or cosine)
FD_RELATIVE_STEP = 1e-7  # forward-difference step per joint, relative to its range
COLLISION_START_FACTOR = 3  # with a collision veto: at most this many times n_starts starts polished


@dataclass(frozen=True)
class PointwiseResult:
    """A point-by-point design.

    Attributes:
        candidates: The N poses in the order they were chosen (seed first).
        n_seed: Number of seed poses.
        value: Phi of the scaled information, plus the spread term if any.
        exchange_passes: Whole exchange passes run (at most the ``exchange_passes`` asked).
        exchange_gain: How much those passes lowered Phi (>= 0; 0 without them).
    """

    candidates: Candidates
    n_seed: int
    value: float
    exchange_passes: int = 0
    exchange_gain: float = 0.0


def _phi(F: np.ndarray, criterion: Criterion, held: np.ndarray | None) -> np.ndarray:
    """Phi of the freed parameters: of F, or of their total covariance with ``held`` (scaled
    prior covariance of F's trailing held columns; :func:`calib.design.criteria.total_information`)."""
    return value(F if held is None else total_information(F, held), criterion)


class _Objective:
    """Phi(F_base + F(q)) + spread(q) and g(q), with forward differences from one batch."""

    def __init__(self, info: InformationModel, constraints: Constraints, criterion: Criterion, scale: np.ndarray,
                 F_base: np.ndarray, q_others: np.ndarray, tool: int, held: np.ndarray | None = None):
        self.info, self.con, self.crit, self.scale, self.held = info, constraints, criterion, scale, held
        self.F_base, self.q_others, self.tool = F_base, q_others, tool
        lo, hi = constraints.limits[:, 0], constraints.limits[:, 1]
        self.lo, self.hi = lo, hi
        self.step = FD_RELATIVE_STEP * (hi - lo)
        self.key: bytes | None = None

    def batch_values(self, q: np.ndarray, tool: np.ndarray):
        """Objective and constraint values of K poses, shapes (K,), (K, m)."""
        cand = Candidates(q, tool)
        B, features = self.info.blocks_and_features(cand, check=False)
        B = B / self.scale
        F = self.F_base[None] + np.einsum("kri,krj->kij", B, B)
        f = _phi(F, self.crit, self.held)
        sp = self.con.spread
        if sp is not None:
            j = sp.joint - 1
            others = np.broadcast_to(self.q_others[:, j], (q.shape[0], self.q_others.shape[0]))
            f = f + sp.term(np.concatenate([others, q[:, j : j + 1]], axis=1))
        g = self.con.evaluate(q, features, margin=MARGIN)
        return f, g

    def _eval(self, x: np.ndarray) -> None:
        key = x.tobytes()
        if key == self.key:
            return
        x = np.clip(x, self.lo, self.hi)
        h = x.size
        step = np.where(x + self.step <= self.hi, self.step, -self.step)
        Q = np.repeat(x[None], h + 1, axis=0)
        Q[1:] += np.diag(step)
        f, g = self.batch_values(Q, np.full(h + 1, self.tool))
        self.key = key
        self.f, self.g = float(f[0]), g[0]
        finite = np.isfinite(f)
        self.df = np.where(finite[1:] & finite[0], (f[1:] - f[0]) / step, 0.0)
        self.dg = ((g[1:] - g[0]) / step[:, None]).T

    def fun(self, x):
        self._eval(x)
        return self.f if math.isfinite(self.f) else 1e300

    def jac(self, x):
        self._eval(x)
        return self.df

    def cons(self, x):
        self._eval(x)
        return self.g

    def cons_jac(self, x):
        self._eval(x)
        return self.dg


def _best_next(info, con, crit, scale, F_base, q_others, screen: Candidates, n_starts: int, rng, held=None):
    """The best feasible next pose: screen, then polish the best starts with SLSQP."""
    # Screen all candidates at once (one tool each, their own).
    obj0 = _Objective(info, con, crit, scale, F_base, q_others, 0, held)
    f, g = obj0.batch_values(screen.q, screen.tool)
    # Feasible as the polish's result is judged (g is tightened by MARGIN): a screen of poses on a bound
    # (a measured pool with q3 at its limit) was all "infeasible", and its first pose was returned for
    # every point (4 distinct of 12, D-efficiency 0.33 against the pool method's 0.995: the design audit).
    feasible = np.all(g >= -MARGIN, axis=1)
    f = np.where(feasible, f, np.inf)
    order = np.argsort(f, kind="stable")
    best_q, best_tool, best_f = screen.q[order[0]].copy(), int(screen.tool[order[0]]), float(f[order[0]])
    veto = con.collision is not None
    accepted = 0
    for k in order[: n_starts * (COLLISION_START_FACTOR if veto else 1)]:
        if accepted >= n_starts:
            break
        if not np.isfinite(f[k]):
            continue
        obj = _Objective(info, con, crit, scale, F_base, q_others, int(screen.tool[k]), held)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = minimize(
                obj.fun,
                screen.q[k],
                jac=obj.jac,
                method="SLSQP",
                bounds=list(zip(obj.lo, obj.hi, strict=True)),
                constraints=[{"type": "ineq", "fun": obj.cons, "jac": obj.cons_jac}],
                options={"maxiter": 100, "ftol": 1e-10},
            )
        x = np.clip(res.x, obj.lo, obj.hi)
        if veto and con.collides(x[None])[0]:
            continue  # contact is not differentiable: reject this optimum, polish the next start
        accepted += 1
        fx, gx = obj.batch_values(x[None], np.array([obj.tool]))
        if np.all(gx >= -MARGIN) and fx[0] < best_f:
            best_q, best_tool, best_f = x, obj.tool, float(fx[0])
    if not feasible.any():
        raise DesignError(f"point method: none of the {len(screen.q)} screened poses meets the constraints, and no "
                          "polish started: check the constraints (and --pool) against the robot's joint limits")
    return best_q, best_tool, best_f


def _pose_information(info: InformationModel, q: np.ndarray, tool: int, scale: np.ndarray) -> np.ndarray:
    """The scaled information B^T B of one pose, shape (n, n)."""
    B = info.blocks(Candidates(q[None], np.array([tool])))[0] / scale
    return B.T @ B


def _exchange(info, constraints, criterion, scale, q: list, tools: list, Fs: list, F: np.ndarray,
              indices, screen: Candidates, n_starts: int, rng, held) -> tuple[np.ndarray, bool]:
    """Re-optimize each pose of ``indices`` against the others, in place; (F, whether any moved).

    A pose is replaced only by a better one (Phi strictly lower), so Phi never rises.
    """
    moved = False
    for i in indices:
        F_rest = F - Fs[i]
        others = np.array([q[j] for j in range(len(q)) if j != i])
        obj = _Objective(info, constraints, criterion, scale, F_rest, others, tools[i], held)
        f_old = obj.batch_values(q[i][None], np.array([tools[i]]))[0][0]
        qn, tn, f_new = _best_next(info, constraints, criterion, scale, F_rest, others, screen, n_starts, rng, held)
        if f_new < f_old:
            q[i], tools[i], Fs[i] = qn, tn, _pose_information(info, qn, tn, scale)
            F = F_rest + Fs[i]
            moved = True
    return F, moved


def _total(F: np.ndarray, q: list, criterion: Criterion, constraints: Constraints, held) -> float:
    """Phi of F plus the spread term of the poses q."""
    total = float(_phi(F, criterion, held))
    if constraints.spread is not None:
        total += float(constraints.spread.term(np.array(q)[:, constraints.spread.joint - 1]))
    return total


def pointwise_design(
    info: InformationModel,
    constraints: Constraints,
    N: int,
    criterion: Criterion,
    scale: np.ndarray,
    screen: Candidates,
    seed_pool: Candidates,
    rng: np.random.Generator,
    *,
    n_starts: int = 3,
    refine_seed: bool = True,
    held: np.ndarray | None = None,
    exchange_passes: int = 0,
) -> PointwiseResult:
    """Point-by-point design of N poses.

    Args:
        info: Prior model.
        constraints: Pose constraints (and the optional spread term).
        N: Number of poses.
        criterion: D, A or E.
        scale: Parameter scaling d (3.32), shape (n,).
        screen: Feasible poses screened at every step (the SLSQP starts come from them);
            with a collision veto, colliding ones are dropped first.
        seed_pool: Feasible random poses the seed is drawn from, in order (colliding ones
            dropped likewise).
        rng: Random generator (reserved for future random restarts; unused draws keep
            the output a function of the seed only).
        n_starts: SLSQP starts per pose.
        refine_seed: Re-optimize every seed pose once at the end.
        held: Scaled prior covariance of parameters held at a prior, the trailing
            ``held.shape[0]`` columns of ``info``: Phi is then of the freed parameters' total
            covariance (docs/design.md, 10); None: of their information.
        exchange_passes: After the search (and the seed's re-optimization), at most this many
            passes re-optimizing every pose against the others in turn; they stop at the first
            pass that moves no pose.

    Raises:
        SingularDesignError: N < N_min, or no seed of at most N poses makes F regular.
    """
    n, r = info.n - (0 if held is None else held.shape[0]), info.effective_rank
    n_min = math.ceil(n / r)
    if N < n_min:
        raise SingularDesignError(
            f"N = {N} poses give at most {N * r} effective equations for {n} free parameters; "
            f"N_min = ceil(n / r) = {n_min} (4.10)"
        )
    if constraints.collision is not None:
        screen = screen.subset(~constraints.collides(screen.q))
        seed_pool = seed_pool.subset(~constraints.collides(seed_pool.q))
        if screen.n == 0:
            raise DesignError(f"{constraints.source}: every screened pose self-collides")
    Bseed = info.blocks(seed_pool) / scale
    k = n_min
    while k <= min(N, seed_pool.n) and not np.isfinite(
        _phi(np.einsum("kri,krj->ij", Bseed[:k], Bseed[:k]), Criterion.D, held)
    ):
        k += 1
    if k > min(N, seed_pool.n):
        raise SingularDesignError(
            f"no seed of at most {min(N, seed_pool.n)} random feasible poses makes the Fisher information of the "
            f"{n} free parameters regular; fix the unidentifiable parameters or widen the constraints"
        )
    q = [row for row in seed_pool.q[:k]]
    tools = [int(t) for t in seed_pool.tool[:k]]
    Fs = [b.T @ b for b in Bseed[:k]]
    F = np.sum(Fs, axis=0)
    for _ in range(k, N):
        qn, tn, _ = _best_next(info, constraints, criterion, scale, F, np.array(q), screen, n_starts, rng, held)
        q.append(qn)
        tools.append(tn)
        Fs.append(_pose_information(info, qn, tn, scale))
        F = F + Fs[-1]
    if refine_seed:
        F, _ = _exchange(info, constraints, criterion, scale, q, tools, Fs, F, range(k), screen, n_starts, rng, held)
    before = _total(F, q, criterion, constraints, held)
    passes = 0
    while passes < exchange_passes:
        passes += 1
        F, moved = _exchange(info, constraints, criterion, scale, q, tools, Fs, F, range(N), screen, n_starts, rng,
                             held)
        if not moved:
            break
    total = _total(F, q, criterion, constraints, held)
    return PointwiseResult(Candidates(np.array(q), np.array(tools, dtype=int)), k, total, passes, before - total)
