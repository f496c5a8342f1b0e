"""Top-level experiment design (thesis chapter 4, 7.1, 7.2.2): :func:`design`.

docs/design.md derives every step; this module wires them:

1. prior beta (nominal kinematics + CT, or a previous result) and the candidates: a
   given pool (filtered by the constraints) or a generated feasible pool;
2. the free parameters: ``fix="auto"`` fixes what the identifiability analysis
   (:func:`calib.identify.select_fixed`) finds unidentifiable on the candidates, and what
   the structure leaves unidentifiable at nominal
   (:func:`calib.identifiability.structural_suggested_fixed`);
3. per-pose information, scaled by the candidates' column norms (3.32);
4. the relaxed optimum on the candidates (its value and Kiefer-Wolfowitz gap are the
   certificate), then either rounding + exchange ("pool") or the point-by-point search
   over continuous joint values ("point");
5. the result: criterion value, log det F, D-efficiency against N times the relaxed
   optimum, per-point constraint check (with the self-collision veto of a ``[collision]``
   table), and the CRB of every free parameter.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from calib.covariance import SCALED_CRB_WARNING, undetermined
from calib.design.constraints import Constraints
from calib.design.criteria import Criterion, d_efficiency, is_singular, log_det, reference_scale, value
from calib.design.errors import DesignError, SingularDesignError
from calib.design.exact import exact_design
from calib.design.information import Candidates, InformationModel
from calib.design.pointwise import pointwise_design
from calib.design.relaxed import solve_relaxed
from calib.design.sampler import sample_feasible
from calib.identifiability import TAU_ZERO, near_parallel_fixed, structural_suggested_fixed
from calib.identify import CalibrationOptions, select_fixed
from calib.parameters import ParameterLayout, nominal_vector
from calib.robot import Robot
from calib.threads import one_blas_thread

FORMAT = "fkcal.design/1"
METHODS = ("pool", "point")
SCREEN_SIZE = 300  # feasible poses screened per point-by-point step
POOL_SIZE = 3000  # feasible poses of a generated pool (pool method)
SEED_POOL = 200  # random feasible poses the point-by-point seed is drawn from


@dataclass(frozen=True)
class DesignResult:
    """An N-pose design and its certificate (``to_json`` gives design.json).

    Attributes:
        poses: The chosen poses (q [rad or m], tool, tau if the pool had torques).
        criterion: "D", "A" or "E".
        value: Phi of the design: -log det F (D, unscaled SI), tr F_s^-1 (A) or
            -lambda_min F_s (E) on the scaled parameters; plus the spread term if any.
        log_det: log det F of the design, F in SI units of the free parameters.
        relaxed_value: Phi of N times the relaxed optimum on the candidates (same scale).
        kw_gap: Equivalence-theorem gap of the relaxed optimum: max_i s_i / sum_i w_i s_i - 1
            (D: max_i tr(F^-1 F_i) / n - 1, Kiefer-Wolfowitz; E: max_i tr(E F_i) / lambda_min - 1
            with the dual matrix E of docs/design.md, 3a).
        d_efficiency: (det F / det(N F_relaxed))^(1/n), against the D-relaxed optimum.
        fixed, free: Parameter names held at nominal / designed for.
        n: Number of poses N.
        n_min: ceil(n_free / r) (4.10).
        method: "pool" or "point".
        seed: Random seed.
        constraints_satisfied: Per pose, whether every constraint holds at the prior (and,
            with a ``[collision]`` check, the pose does not self-collide).
        crb_std: 1-sigma Cramer-Rao bound of every free parameter for this design [SI].
        scale: Parameter scaling d_j (3.32) used by A and E [1/SI unit].
        n_candidates: Candidates considered (after the constraint filter).
        warnings: Notes for the user.
        held_prior: The held parameters whose prior covariance the criterion propagated
            (``design(held_prior=...)``; () without).
        total_std: With ``held_prior``, each free parameter's 1-sigma of the data's noise and
            the held ones' prior together (docs/partial-calibration.md) [SI]; else empty.
        exchange_passes: Point method: whole coordinate-exchange passes run after the search
            (``design(exchange_passes=...)`` at most; fewer when a pass moved no pose).
        exchange_gain: Point method: how much those passes lowered ``value`` (>= 0).
    """

    poses: Candidates
    criterion: str
    value: float
    log_det: float
    relaxed_value: float
    kw_gap: float
    d_efficiency: float
    fixed: tuple[str, ...]
    free: tuple[str, ...]
    n: int
    n_min: int
    method: str
    seed: int
    constraints_satisfied: tuple[bool, ...]
    crb_std: dict[str, float]
    scale: dict[str, float] = field(default_factory=dict)
    n_candidates: int = 0
    warnings: tuple[str, ...] = ()
    held_prior: tuple[str, ...] = ()
    total_std: dict[str, float] = field(default_factory=dict)
    exchange_passes: int = 0
    exchange_gain: float = 0.0

    def to_json(self) -> dict:
        """The design.json document (format ``fkcal.design/1``)."""
        return {
            "format": FORMAT,
            "criterion": self.criterion,
            "value": self.value,
            "log_det": self.log_det,
            "relaxed_value": self.relaxed_value,
            "kw_gap": self.kw_gap,
            "d_efficiency": self.d_efficiency,
            "fixed": list(self.fixed),
            "free": list(self.free),
            "n": self.n,
            "n_min": self.n_min,
            "method": self.method,
            "seed": self.seed,
            "constraints_satisfied": list(self.constraints_satisfied),
            "crb_std": dict(self.crb_std),
            "scale": dict(self.scale),
            "n_candidates": self.n_candidates,
            "q": self.poses.q.tolist(),
            "tool": self.poses.tool.tolist(),
            "warnings": list(self.warnings),
        } | ({"held_prior": list(self.held_prior), "total_std": dict(self.total_std)} if self.held_prior else {}) | (
            {"exchange_passes": self.exchange_passes, "exchange_gain": self.exchange_gain}
            if self.method == "point" else {})


def _distinct(cand: Candidates) -> np.ndarray:
    """Indices of the first row of each distinct pose (q, tool and tau if any), in pool order, shape (K,)."""
    key = np.column_stack([cand.q, cand.tool] + ([] if cand.tau is None else [cand.tau]))
    _, first = np.unique(key, axis=0, return_index=True)
    return np.sort(first)


def resolve_fixed(
    robot: Robot,
    beta: np.ndarray,
    candidates: Candidates,
    fix: str | tuple[str, ...],
    joint_sigma: np.ndarray | None,
) -> tuple[str, ...]:
    """Names held at nominal: ``"auto"`` (identifiability analysis on the candidates),
    ``"none"`` or explicit names."""
    return _fixed_and_notes(robot, beta, candidates, fix, joint_sigma)[0]


def _fixed_and_notes(
    robot: Robot,
    beta: np.ndarray,
    candidates: Candidates,
    fix: str | tuple[str, ...],
    joint_sigma: np.ndarray | None,
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """:func:`resolve_fixed` and the notes on the near-parallel d's it holds."""
    layout = ParameterLayout.for_robot(robot)
    if isinstance(fix, str) and fix not in ("auto", "none"):
        raise DesignError(f"fix: expected auto, none or parameter names, got {fix!r}")
    if not isinstance(fix, str):
        layout.indices(fix)
        return tuple(n for n in layout.names if n in fix), ()
    if fix == "none":
        return (), ()
    info = InformationModel(robot, beta, layout.names, None)
    model = info._model(candidates)
    fixed, report = select_fixed(model, beta, CalibrationOptions(fix="auto", joint_sigma=joint_sigma))
    # And what the structure leaves unidentifiable at nominal: at a calibrated prior, axes that
    # are parallel by design are a few urad apart, so the analysis there frees d2 of the AR-607
    # (singular value 1.6e-8 of the largest) and the information of the free set is singular.
    structural = set(structural_suggested_fixed(model, list(layout.names)))
    # A calibrated robot file has them 0.02 deg apart at its own nominal: held as calibrate holds them.
    rest = [n for n in layout.names if n not in fixed and n not in structural]
    near, notes = near_parallel_fixed(model, beta, rest, crb_limit=SCALED_CRB_WARNING, joint_sigma=joint_sigma,
                                      scaled_crb=None if report is None else report.scaled_crb)
    if extra := [n for n in layout.names if n in fixed and n not in structural]:
        # A 5-pose pool held 20 parameters any spread poses identify, silently (audit O): the
        # calibration of the designed poses then warned of those.
        notes = (*notes, f"the {candidates.n} candidates leave {len(extra)} parameter(s) unidentifiable that the "
                 f"robot's structure does not ({', '.join(extra)}): --fix auto holds them, so the design neither "
                 "identifies them nor counts them; give a larger or more varied pool, or --method point")
    return tuple(n for n in layout.names if n in fixed or n in structural or n in near), notes


def _singular_pool_message(Bs: np.ndarray, free: tuple[str, ...], fix: str | tuple[str, ...],
                           widen: str = "widen the pool") -> str:
    """Why a pool's information is singular: the free parameters whose share of the eigenvector
    of the smallest eigenvalue exceeds 10 %, and what to do (``widen``: how to give more poses)."""
    F = np.einsum("kri,krj->ij", Bs, Bs)
    vec = np.linalg.eigh(F)[1][:, 0]
    share = vec**2 / np.sum(vec**2)
    names = [free[k] for k in np.argsort(-share) if share[k] > 0.1]
    held = " --fix auto held what it found unidentifiable, and" if fix == "auto" else ""
    return (f"the {Bs.shape[0]} candidates together leave the Fisher information of the {len(free)} free parameters "
            f"singular:{held} the direction they cannot see is {', '.join(names)}; hold one of them with --fix, "
            f"or {widen}")


def _with_torques(cand: Candidates, torques: Callable[[np.ndarray], np.ndarray]) -> Candidates:
    """The candidates with the model's torques at their joint values."""
    return Candidates(cand.q, cand.tool, np.asarray(torques(cand.q), dtype=float))


# A joint torque of a model this far below the largest one of the candidates carries no information
# on its compliance: motor-current torque readings resolve ~0.1-1 % of their range, and a vertical
# joint 1 of a model written with 6 digits has ~1e-7 of the other joints' torques, not 0.
NEGLIGIBLE_TORQUE = 1e-4


def _without_negligible_torques(torques: Callable[[np.ndarray], np.ndarray], candidates: Candidates,
                                robot: Robot) -> tuple[Callable[[np.ndarray], np.ndarray], Candidates, str | None]:
    """The torque model with the joints whose torque is negligible in every candidate set to 0 (so
    their C is held as unidentifiable), and a note naming them."""
    assert candidates.tau is not None
    peak = np.abs(candidates.tau).max(axis=0)
    floor = max(NEGLIGIBLE_TORQUE * peak.max(), TAU_ZERO)  # every axis vertical (a SCARA): no torque at all
    small = (peak < floor) & np.array([j.compliance for j in robot.joints])
    if not small.any():
        return torques, candidates, None

    def zeroed(q: np.ndarray) -> np.ndarray:
        tau = np.array(torques(q), dtype=float)
        tau[:, small] = 0.0
        return tau

    names = ", ".join(f"tau{i + 1} (at most {peak[i]:.2g} N m)" for i in np.flatnonzero(small))
    note = (f"the torque model gives {names} below {NEGLIGIBLE_TORQUE:g} of the largest joint torque "
            f"({peak.max():.3g} N m) or {TAU_ZERO:g} N m at every candidate: taken as 0, so their compliance "
            "carries no information")
    return zeroed, _with_torques(candidates, zeroed), note


MAX_POOL_SIZE = 1_000_000
"""Generated candidates at most (``--pool-size``): a million is ~1 GB of Jacobian blocks."""

MAX_EXCHANGE_PASSES = 100
"""Coordinate-exchange passes at most (``--exchange-passes``); each costs about one search."""


@one_blas_thread
def design(
    robot: Robot,
    n: int,
    *,
    method: str = "point",
    criterion: str | Criterion = "D",
    constraints: Constraints | None = None,
    pool: Candidates | None = None,
    prior: np.ndarray | None = None,
    fix: str | tuple[str, ...] = "auto",
    joint_sigma: np.ndarray | None = None,
    seed: int = 0,
    pool_size: int | None = None,
    n_starts: int = 3,
    torques: Callable[[np.ndarray], np.ndarray] | None = None,
    held_prior: tuple[tuple[str, ...], np.ndarray] | None = None,
    exchange_passes: int = 0,
) -> DesignResult:
    """Design N poses for calibrating a robot.

    Args:
        robot: Robot description.
        n: Number of poses N.
        method: "pool" (relaxed 4.8 + rounding + exchange) or "point" (4.9 / 7.1).
        criterion: "D", "A" or "E".
        constraints: Pose constraints; default: the robot's joint limits only.
        pool: Candidate poses; default: ``pool_size`` random feasible poses.
        prior: Full parameter vector [SI]; default nominal with CT = identity.
        fix: "auto", "none", or names held at nominal.
        joint_sigma: Encoder noise per joint, shape (h,) [rad or m]; None uses the
            constraints' ``[noise]`` table, else V_x = 0.
        seed: Seed of every random draw (same seed, same design).
        pool_size: Candidates generated when there is no ``pool``: the pool of the pool method
            (default :data:`POOL_SIZE`), the poses the point method screens for its starts
            (default :data:`SCREEN_SIZE`).
        n_starts: SLSQP starts per point (point-by-point).
        torques: Joint torques of generated and moved poses, ``q (N, h) -> tau (N, h)``
            [N m or N] (:func:`calib.design.torques.gravity_torques`); None: a pool's own
            torques, else none (every C held).
        held_prior: (names, covariance [SI]) of parameters the calibration will hold at a
            prior's values (a partial calibration's, 7.2): the point method then scores the
            free parameters' total covariance, their prior's errors propagated (docs/design.md,
            10). Names with zero variance (exact) or free in this design are left out.
        exchange_passes: Point method: after the search, at most this many passes that
            re-optimize every pose against the others (a coordinate exchange; each pass costs
            about what the search did; docs/design.md, 5), stopping at a pass that moves none.
            At most :data:`MAX_EXCHANGE_PASSES`.

    Returns:
        The design.

    Raises:
        DesignError: bad option (also a pool with torques and ``torques``); SingularDesignError:
            N < N_min or a singular FIM.
    """
    if method not in METHODS:
        raise DesignError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    crit = Criterion.parse(criterion)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise DesignError(f"n: expected a positive number of poses, got {n!r}")
    for key, given, low in (("seed", seed, 0), ("n_starts", n_starts, 1), ("pool_size", pool_size, 1),
                            ("exchange_passes", exchange_passes, 0)):
        if given is None and key == "pool_size":
            continue
        if isinstance(given, bool) or not isinstance(given, (int, np.integer)) or given < low:
            raise DesignError(f"{key}: expected an integer >= {low}, got {given!r}")
    if exchange_passes > MAX_EXCHANGE_PASSES:
        raise DesignError(f"exchange_passes: {exchange_passes}; expected at most {MAX_EXCHANGE_PASSES} (each pass "
                          "re-optimizes every pose; passes stop by themselves once one moves no pose)")
    if exchange_passes and method == "pool":
        raise DesignError("exchange_passes: applies to the point method only (method 'point'); the pool method "
                          "always ends with its own (Fedorov) exchange (docs/design.md, 4)")
    if pool_size is not None and pool_size > MAX_POOL_SIZE:  # 1e9 was a MemoryError for 29.8 GiB (exit 1)
        raise DesignError(f"pool_size: {pool_size} candidates; expected at most {MAX_POOL_SIZE} (each holds its "
                          "Jacobian block: memory grows with it; the default screen is a few thousand)")
    # A path given: an AttributeError deep inside (the API audit).
    if constraints is not None and not isinstance(constraints, Constraints):
        raise DesignError(f"constraints: expected a Constraints (load_constraints(path)), got "
                          f"{type(constraints).__name__}")
    if pool is not None and not isinstance(pool, Candidates):
        raise DesignError(f"pool: expected a Candidates (load_pool(path, robot)), got {type(pool).__name__}")
    if pool is not None and not (pool.tool.shape == (pool.q.shape[0],) and pool.q.ndim == 2
                                 and pool.q.shape[1] == robot.n_joints):
        raise DesignError(f"pool: expected q of shape (K, {robot.n_joints}) and one tool per row, got q "
                          f"{pool.q.shape} and tool {pool.tool.shape}")
    rng = np.random.default_rng(seed)
    con = constraints or Constraints.for_robot(robot)
    if joint_sigma is None and con.joint_sigma is not None:
        joint_sigma = np.array(con.joint_sigma)
    beta = nominal_vector(robot) if prior is None else np.asarray(prior, dtype=float)
    layout = ParameterLayout.for_robot(robot)
    warnings: list[str] = [] if con.collision is None else list(con.collision.notes)
    probe = InformationModel(robot, beta, layout.names, None)  # validates beta
    if pool is not None and pool.tau is not None and torques is not None:
        raise DesignError("the pool has torque columns and a torque model is given (--gravity): give one of them")
    if pool is not None:
        ok = con.satisfied(pool.q, probe.features(pool), pool.tool)
        if not ok.any():
            raise DesignError(f"{con.source}: no pool pose satisfies the constraints at the prior model")
        if not ok.all():
            hit = ""
            if con.collision is not None:
                plain = np.all(con.evaluate(pool.q, probe.features(pool)) >= 0.0, axis=1)
                plain &= np.isin(pool.tool, con.tools)
                hit = f" ({int((plain & ~ok).sum())} of them self-collide)"
            warnings.append(
                f"{int((~ok).sum())} of {pool.n} pool poses violate the constraints{hit} and were dropped"
            )
        candidates = pool.subset(ok)
        first = _distinct(candidates)
        if first.size < candidates.n:
            warnings.append(f"{candidates.n - first.size} duplicate pool rows were dropped (a pose is measured once)")
            candidates = candidates.subset(first)
        if method == "point" and candidates.tau is not None and torques is None:
            warnings.append("the point-by-point search moves the joints off the pool's poses, so their torques do "
                            "not apply and were ignored (a compliance design needs --method pool)")
            candidates = Candidates(candidates.q, candidates.tool)
    else:
        size = pool_size or (POOL_SIZE if method == "pool" else SCREEN_SIZE)
        candidates = sample_feasible(probe, con, size, rng)
    if torques is not None:
        candidates = _with_torques(candidates, torques)
        torques, candidates, note = _without_negligible_torques(torques, candidates, robot)
        if note:
            warnings.append(note)
    if method == "pool" and n > candidates.n:
        raise DesignError(f"n: {n} poses wanted from a pool of {candidates.n} distinct feasible candidates")
    if con.spread is not None and method == "pool":
        warnings.append("the [spread] term applies to the point-by-point method only; ignored")
    analysed = candidates
    if method == "point" and fix == "auto" and candidates.n < SCREEN_SIZE:
        # The point-by-point search reaches every feasible pose, not only the few screened: the
        # analysis on those alone held identifiable parameters (a1, alpha1 of a 7-dof arm with 10).
        # Its own stream: the design's draws stay those of the same seed.
        extra = sample_feasible(probe, con, SCREEN_SIZE, rng.spawn(1)[0])
        analysed = Candidates.concat([candidates, extra if torques is None else _with_torques(extra, torques)])
    fixed, near_notes = _fixed_and_notes(robot, beta, analysed, fix, joint_sigma)
    warnings += near_notes
    held_c = [nm for nm, k in zip(layout.names, layout.kinds, strict=True) if k == "compliance" and nm in fixed]
    if held_c and fix == "auto" and torques is None and (pool is None or pool.tau is None):
        where = "generated poses have" if pool is None else "the pool has"
        warnings.append(f"{', '.join(held_c)} held: {where} no torques, so they carry no information on the "
                        f"compliance (a compliance design needs a --pool with tau1..tau{robot.n_joints} columns "
                        f"and --method pool)")
    free = tuple(nm for nm in layout.names if nm not in fixed)
    if not free:
        raise DesignError("fix: every parameter is fixed; nothing to design for")
    info = InformationModel(robot, beta, free, joint_sigma, torques)
    held_names, held_cov = _held(held_prior, fixed, method)
    if held_prior is not None and not held_names:
        warnings.append("held prior: no held parameter has a variance in the prior (a result without a covariance, "
                        "or none of its estimated parameters held here): the plain criterion was used")
    n_min = math.ceil(info.n / info.effective_rank)
    if n < n_min:
        raise SingularDesignError(
            f"N = {n} poses give at most {n * info.effective_rank} effective equations for {info.n} free "
            f"parameters; N_min = ceil(n / r) = {n_min} (4.10)"
        )
    B = info.blocks(candidates)
    d = reference_scale(B)
    Bs = B / d
    try:
        relaxed = solve_relaxed(Bs, crit)
    except SingularDesignError:
        widen = "widen the pool" if pool is not None else f"screen more poses (--pool-size, now {candidates.n})"
        raise SingularDesignError(_singular_pool_message(Bs, free, fix, widen)) from None
    relaxed_d = relaxed if crit is Criterion.D else solve_relaxed(Bs, Criterion.D)
    if not relaxed.converged:
        warnings.append(
            f"relaxed solver stopped at equivalence gap {relaxed.gap:.3g} after {relaxed.iterations} iterations"
        )
    if method == "pool":
        idx = exact_design(Bs, relaxed.weights, n, crit)
        chosen = candidates.subset(idx)
        spread_term = 0.0
        passes, gain = 0, 0.0
    else:
        if pool is not None:
            seed_pool = candidates.subset(rng.permutation(candidates.n))
            screen = candidates
        else:
            seed_pool = sample_feasible(probe, con, SEED_POOL, rng)
            screen = candidates
        if torques is not None:
            seed_pool = _with_torques(seed_pool, torques)
        if held_names:  # the trailing columns: the held parameters, scaled as the free ones are
            full = InformationModel(robot, beta, free + held_names, joint_sigma, torques)
            d_full = reference_scale(full.blocks(candidates))
            res = pointwise_design(full, con, n, crit, d_full, screen, seed_pool, rng, n_starts=n_starts,
                                   held=held_cov * np.outer(d_full[len(free):], d_full[len(free):]),
                                   exchange_passes=exchange_passes)
        else:
            res = pointwise_design(info, con, n, crit, d, screen, seed_pool, rng, n_starts=n_starts,
                                   exchange_passes=exchange_passes)
        passes, gain = res.exchange_passes, res.exchange_gain
        chosen = res.candidates if torques is None else _with_torques(res.candidates, torques)
        spread_term = 0.0 if con.spread is None else float(con.spread.term(chosen.q[:, con.spread.joint - 1]))
    Bc = info.blocks(chosen)
    F = np.einsum("kri,krj->ij", Bc, Bc)
    Fs = F / np.outer(d, d)
    ld = float(log_det(F))
    if not math.isfinite(ld) or is_singular(Fs):  # log det stays finite on rounding-level eigenvalues half the time
        raise SingularDesignError(
            f"the {n} designed poses leave the Fisher information singular: no {n} poses of this search determine "
            f"the {len(free)} free parameters (N_min counts equations, not their rank); design with a larger --n"
        )
    if crit is Criterion.D:
        val = -ld + spread_term
        rel_val = -(float(log_det(n * relaxed.F)) + 2 * float(np.sum(np.log(d))))
    else:
        val = float(value(Fs, crit)) + spread_term
        rel_val = float(value(n * relaxed.F, crit))
    eff = d_efficiency(Fs, n * relaxed_d.F)
    cov = np.linalg.inv(F)
    crb = {nm: float(math.sqrt(max(cov[k, k], 0.0))) for k, nm in enumerate(free)}
    total_std: dict[str, float] = {}
    if held_names:
        full = InformationModel(robot, beta, free + held_names, joint_sigma, torques)
        Bf = full.blocks(chosen)
        F_all = np.einsum("kri,krj->ij", Bf, Bf)
        A = np.linalg.solve(F_all[: len(free), : len(free)], F_all[: len(free), len(free):])
        total = cov + A @ held_cov @ A.T
        total_std = {nm: float(math.sqrt(max(total[k, k], 0.0))) for k, nm in enumerate(free)}
        # What was minimized: Phi of the information equivalent to the total covariance (scaled for A, E).
        if crit is Criterion.D:
            val = float(log_det(total)) + spread_term
        else:
            val = float(value(np.linalg.inv(total * np.outer(d, d)), crit)) + spread_term
    sat = con.satisfied(chosen.q, info.features(chosen), chosen.tool)
    return DesignResult(
        poses=chosen,
        criterion=crit.value,
        value=float(val),
        log_det=ld,
        relaxed_value=rel_val,
        kw_gap=float(relaxed.gap),
        d_efficiency=eff,
        fixed=fixed,
        free=free,
        n=int(n),
        n_min=n_min,
        method=method,
        seed=int(seed),
        constraints_satisfied=tuple(bool(s) for s in sat),
        crb_std=crb,
        scale={nm: float(x) for nm, x in zip(free, d, strict=True)},
        n_candidates=candidates.n,
        warnings=tuple(warnings),
        held_prior=held_names,
        total_std=total_std,
        exchange_passes=passes,
        exchange_gain=float(gain),
    )


def _held(held_prior: tuple[tuple[str, ...], np.ndarray] | None, fixed: tuple[str, ...],
          method: str) -> tuple[tuple[str, ...], np.ndarray]:
    """The held parameters with a prior variance, and their covariance [SI].

    Raises:
        DesignError: a covariance of another shape, not finite or not positive semi-definite,
            or the pool method (its relaxation is of the information).
    """
    if held_prior is None:
        return (), np.zeros((0, 0))
    names, cov = tuple(held_prior[0]), np.asarray(held_prior[1], dtype=float)
    if method != "point":
        raise DesignError("held prior: the criterion on the total covariance needs --method point (the pool "
                          "method's convex relaxation is of the information alone)")
    if cov.shape != (len(names), len(names)):
        raise DesignError(f"held prior: expected a {len(names)} x {len(names)} covariance, got {cov.shape}")
    held = [k for k, nm in enumerate(names) if nm in fixed]  # the free ones are designed for
    block = cov[np.ix_(held, held)]
    unknown = undetermined(block)
    if unknown.any():
        name = names[held[int(np.flatnonzero(unknown)[0])]]
        raise DesignError(f"held prior: the prior's covariance of {name} is undetermined (null): a held parameter "
                          "it could not identify has no uncertainty to propagate; free it or fix it exactly")
    keep = [k for k in range(len(held)) if block[k, k] > 0]
    sub = block[np.ix_(keep, keep)]
    if np.linalg.eigvalsh(0.5 * (sub + sub.T)).min(initial=0.0) < -1e-12 * max(np.abs(sub).max(initial=0.0), 1e-300):
        raise DesignError("held prior: the covariance of the held parameters is not positive semi-definite")
    return tuple(names[held[k]] for k in keep), sub


__all__ = ["FORMAT", "DesignResult", "design", "resolve_fixed"]
