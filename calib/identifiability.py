"""Identifiability analysis (thesis chapter 3, 5.3): redundant parameters, dependent
groups by SVD of the scaled Jacobian, which members to fix, CRB and variance-bias test.

Practical tolerances (3.43 uses the floating-point epsilon, which rounding in any real
Jacobian exceeds; an analytically zero singular value comes out near 1e-15):

* redundant: ||J_j|| <= TOL_REDUNDANT * max_k ||J_k|| on the whitened Jacobian;
* singular: sigma_v < TOL_SINGULAR * sigma_1 of J_s = V_e^-1/2 J D^-1 (3.34);
* vector entries (3.43): V_uv^2 > TOL_VECTOR * max(max_i V_iv^2, max_j V_uj^2). A null
  vector's entries carry rounding of about eps / (spectral gap) ~ 1e-12 relative (the gap
  is >= 1e-4 once singular values under 1e-9 sigma_1 are null), so 1e-10 (|V| > 1e-5
  relative) keeps them out while a real member with a small entry stays in: a CT 1 mrad from
  a ZYX gimbal lock gives theta1 an entry of 5e-4 in the base group (CT angles need
  ~1/1e-3 of the turn), which 1e-6 (|V| > 1e-3) missed, leaving theta1 free with a finite
  sigma though the data cannot move it.

Everything here depends on the whitened Jacobian J (m x n, m up to ~10^5 rows) only
through inner products of its columns, so :func:`analyze` factors it once, J = Q R
(Householder QR, R of shape (min(m, n), n)), and works on R: J[:, c] and R[:, c] have
the same singular values and right singular vectors for every column subset c, and
J_c^T J_c = R_c^T R_c. The ~20 SVDs of the group analysis are then n x n.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace

import numpy as np

from calib.errors import ParameterError
from calib.kinematics import ToolPoses, cross, tool_poses
from calib.model import CalibrationModel, JacobianRows, euler_axes
from calib.robot import MAX_ABS

TOL_REDUNDANT = 1e-9
TOL_SINGULAR = 1e-9
TOL_VECTOR = 1e-10
TAU_ZERO = 1e-9  # N m; a joint torque below this in every pose is "no torque"
# A group member whose effect (whitened column norm, 1 rad counted as 1 m) is below this share
# of the group's strongest length or angle member is fixed first: an angle with a lever under
# ~1 cm absorbs a 1 mm error of a length only at 0.1 rad or more, far from linear, or not at all
# (the tool's 0.2 mm offset across the last axis of a SO-101 is alpha5's only lever on d5).
WEAK_LEVER = 1e-2
CONDITIONING_GAIN = 10.0
"""The greedy members of a dependent group are replaced by another choice that resolves the group
when that leaves the group's free members' largest scaled CRB (3.39) more than this factor
smaller: first-order identifiable is not enough where the free members reach the truth only
through a far, curved path (a 6R arm's extended last link, one SMR: d6, a6, alpha6 held left
theta6 and b6 at scaled CRB 157 and 149, and the fit ended 17 times above the noise; the
lowest-scoring set, theta6, alpha6, beta6, leaves d6, a6, b6 at 1.9, 1.5, 1.6 and fits the
noise; docs/identifiability-choice.md)."""
MAX_CHOICES = 512  # combinations of a group's members tried; a larger group keeps the greedy choice
NEAR_PARALLEL_SIN = 0.05
"""|sin alpha_i| below this (and not 0): axes i and i+1 near parallel for :func:`near_parallel_fixed`.
Calibrated parallel pairs land 1e-5 to 2e-3 rad apart (AR-607 3.7e-4; UR5 1.0-1.7e-3, Kinova
1.0-1.7e-3: the recalibration audit), and the IRISS' prismatic joint 3 and joint 4 0.025 rad
(its truth: 1.5 deg); a d is held only where it is ill-conditioned free as well."""


def axis_tilt_sin(alpha: float, beta: float | None) -> float:
    """|z_{i-1} x z_i|: the sine of the angle between joint axes i and i+1 [-].

    z_i = Rz(.) Rx(alpha) Ry(beta) e_z = (sin beta, -sin alpha cos beta, cos alpha cos beta) in a
    frame with z_{i-1} = e_z; beta is Hayati's tilt (None or 0 without it).
    """
    b = 0.0 if beta is None else beta
    return math.hypot(math.sin(b), math.sin(alpha) * math.cos(b))


def _axes_opposed(alpha: float, beta: float | None) -> bool:
    return math.cos(alpha) * math.cos(0.0 if beta is None else beta) < 0


@dataclass(frozen=True)
class DependentGroup:
    """Parameters whose scaled-Jacobian columns are linearly dependent.

    Attributes:
        names: Members of the group.
        nullity: Number of independent directions the data cannot see.
        cause: The known structural case it matches (5.3.x), or a note that none does.
        fixed: Members suggested to hold at nominal.
    """

    names: tuple[str, ...]
    nullity: int
    cause: str
    fixed: tuple[str, ...]

    def to_json(self) -> dict:
        return {"names": list(self.names), "nullity": self.nullity, "cause": self.cause, "fixed": list(self.fixed)}


@dataclass(frozen=True)
class VarianceBias:
    """The sufficient condition (3.50) for fixing a set of parameters."""

    names: tuple[str, ...]
    value: float  # ||J2s_perp^T J2s_perp|| * sum(B2s^2)
    fix_lowers_mse: bool

    def to_json(self) -> dict:
        return {"names": list(self.names), "value": self.value, "fix_lowers_mse": self.fix_lowers_mse}


@dataclass(frozen=True)
class IdentifiabilityReport:
    """Outcome of :func:`analyze`.

    Attributes:
        analysed: The free parameters examined.
        redundant: Name -> cause, for zero Jacobian columns (3.3.2).
        dependent: Dependent groups (3.3.3).
        suggested_fixed: Redundant parameters plus the fixed members of each group.
        singular_values: Of J_s over analysed minus redundant, descending.
        crb_std: 1-sigma CRB (3.2) of each parameter left free [SI].
        scaled_crb: CRB of the scaled parameter (3.39), >= 1, for each parameter left free.
        unresolved: Groups that only CT parameters could resolve (never fixed).
        variance_bias: The (3.50) test, if bias bounds were given.
    """

    analysed: tuple[str, ...]
    redundant: dict[str, str]
    dependent: tuple[DependentGroup, ...]
    suggested_fixed: tuple[str, ...]
    singular_values: np.ndarray
    crb_std: dict[str, float]
    scaled_crb: dict[str, float]
    unresolved: tuple[str, ...] = ()
    variance_bias: VarianceBias | None = None
    notes: tuple[str, ...] = field(default=())

    @property
    def unidentifiable(self) -> tuple[str, ...]:
        names = list(self.redundant)
        for g in self.dependent:
            names += [n for n in g.names if n not in names]
        return tuple(names)

    def to_json(self) -> dict:
        return {
            "analysed": list(self.analysed),
            "redundant": list(self.redundant),
            "redundant_causes": dict(self.redundant),
            "dependent": [g.to_json() for g in self.dependent],
            "suggested_fixed": list(self.suggested_fixed),
            "singular_values": [float(s) for s in self.singular_values],
            "crb_std": self.crb_std,
            "scaled_crb": self.scaled_crb,
            "unresolved": list(self.unresolved),
            "variance_bias": None if self.variance_bias is None else self.variance_bias.to_json(),
            "notes": list(self.notes),
        }


def whitened_jacobian(
    model: CalibrationModel,
    beta: np.ndarray,
    joint_sigma: np.ndarray | None = None,
    columns: np.ndarray | None = None,
) -> np.ndarray:
    """V_e^-1/2 J of the parameters (3.3, 3.34), shape (m, n).

    Args:
        model: The calibration model.
        beta: Parameter vector at which to evaluate (nominal, or identified).
        joint_sigma: Encoder noise per joint, shape (h,) [rad or m]; V_e = V_y + J_x V_x J_x^T
            (2.10, 3.3) when given, V_y alone otherwise.
        columns: Indices of the parameters wanted (default all): built alone, not cut from the
            full matrix (a copy of 180 MB at 200,000 P rows).
    """
    _, J = model.jacobian(beta, columns)  # already V_y^-1/2 J
    if joint_sigma is None:
        return J
    Jx = joint_jacobian(model, beta) / model.sigma[:, None]  # V_y^-1/2 J_x
    N = model.data.n_poses
    rows = model.m // N
    Jx = Jx.reshape(N, rows, -1) * np.asarray(joint_sigma)[None, None, :]
    Ve = np.eye(rows)[None] + Jx @ np.swapaxes(Jx, 1, 2)  # whitened V_e per pose
    L = np.linalg.cholesky(Ve)
    Jb = J.reshape(N, rows, -1)
    return np.linalg.solve(L, Jb).reshape(model.m, -1)


def joint_jacobian(model: CalibrationModel, beta: np.ndarray, poses: ToolPoses | None = None) -> np.ndarray:
    """d f / d q of each pose's measurement (unwhitened), shape (m, h).

    Args:
        model: The measurement model (its data's q, tau and tools).
        beta: Full parameter vector, shape (n,).
        poses: The model's tool poses at ``beta`` with ``joint_twists``, if the caller has them.
    """
    d = model.data
    n_kin = model.n_kin
    if poses is None:
        poses = tool_poses(model.robot, beta[:n_kin], d.q, d.tau, d.tool, joint_twists=True)
    assert poses.omega_q is not None and poses.v_q is not None  # joint_twists=True
    R = euler_axes(model.robot.measurement.euler, beta[n_kin + 3 :])[0]
    dp = np.einsum("ij,njk->nik", R, poses.point_derivative(poses.omega_q, poses.v_q))
    omega_m = np.einsum("ij,njk->nik", R, poses.omega_q)
    blocks = [dp]
    u_m = model._axes(poses.R) @ R.T
    for a in range(model.nd):
        blocks.append(cross(omega_m, u_m[:, a, :, None]))
    return np.stack(blocks, axis=1).reshape(model.m, -1)


ANALYSIS_CHUNK_POSES = 16384
"""Poses whose whitened Jacobian :func:`whitened_r_factor` builds at once: J of 200,000 P
poses is 144 MB and, with joint noise, the joint Jacobian and V_e beside it; a chunk's a
twelfth of that (the model builds each chunk's J in its own smaller blocks)."""


def whitened_r_factor(
    model: CalibrationModel,
    beta: np.ndarray,
    joint_sigma: np.ndarray | None = None,
    columns: np.ndarray | None = None,
) -> np.ndarray:
    """R of the whitened Jacobian (:func:`whitened_jacobian`), built a chunk of poses at a time.

    J's rows are pose blocks, whitened pose by pose, so J of all poses is the stack of the
    chunks' and its R that of their R factors stacked (:func:`r_factor`): the analysis needs
    only inner products of J's columns, and never holds J.

    Returns:
        R, shape (min(m, n), n).
    """
    N = model.data.n_poses
    if N <= ANALYSIS_CHUNK_POSES:
        return r_factor(whitened_jacobian(model, beta, joint_sigma, columns))
    R: np.ndarray | None = None
    for start in range(0, N, ANALYSIS_CHUNK_POSES):
        part = CalibrationModel(model.robot, model.data.subset(np.arange(start, min(N, start + ANALYSIS_CHUNK_POSES))),
                                check=False)
        Jk = whitened_jacobian(part, beta, joint_sigma, columns)
        R = r_factor(Jk if R is None else np.vstack([R, Jk]))
    assert R is not None
    return R


QR_CHUNK_ROWS = 1 << 16
"""Rows of J factored at once by :func:`r_factor` (~20 MB at n = 40)."""


def r_factor(J: np.ndarray) -> np.ndarray:
    """R of J = Q R, shape (min(m, n), n): same column inner products as J (m, n).

    Tall J is factored a block of :data:`QR_CHUNK_ROWS` rows at a time (:class:`StackedR`):
    LAPACK's copy and workspace are a block's, not J's (180 MB each at 200,000 P rows).
    """
    stack = StackedR(J.shape[1])
    stack.add(J)
    return stack.result()


def jacobian_r_factor(jac: JacobianRows, extra: np.ndarray | None = None,
                      row_scale: np.ndarray | None = None) -> np.ndarray:
    """R of the Jacobian [J, extra] from its rows by blocks (:meth:`JacobianRows.blocks`).

    Args:
        jac: J's rows, m x n.
        extra: Further columns beside J (the residual), shape (m, p), or None.
        row_scale: A factor per row of [J, extra], shape (m,) (the square roots of a robust
            loss's IRLS weights), or None.

    Returns:
        R, shape (min(m, n + p), n + p).
    """
    stack = StackedR(jac.n_columns + (0 if extra is None else extra.shape[1]))
    for poses in jac.blocks():
        rows = jac.rows(poses)
        block = rows if extra is None else np.hstack([rows, extra[jac.row_range(poses)]])
        stack.add(block if row_scale is None else block * row_scale[jac.row_range(poses)][:, None])
    return stack.result()


class StackedR:
    """R of a tall matrix given its rows a block at a time, as :func:`r_factor` of the whole would be.

    Rows are gathered to :data:`QR_CHUNK_ROWS` (at least 4 n); each such chunk is factored below
    the R so far (R of [R_k; J_k+1] is R of the rows so far, up to the signs of its rows, which no
    inner product sees), so the result is the same to the last bit however the rows are split.

    Args:
        n: Number of columns.
    """

    def __init__(self, n: int):
        self._n = n
        self._step = max(QR_CHUNK_ROWS, 4 * n)
        self._R: np.ndarray | None = None
        self._pending: list[np.ndarray] = []
        self._count = 0  # rows pending
        self._rows = 0  # rows given

    def add(self, rows: np.ndarray) -> None:
        """Append rows, shape (k, n)."""
        self._rows += rows.shape[0]
        while rows.shape[0]:
            piece, rows = rows[: self._step - self._count], rows[self._step - self._count :]
            self._pending.append(piece)
            self._count += piece.shape[0]
            if self._count == self._step and self._n:
                self._factor()

    def result(self) -> np.ndarray:
        """R, shape (min(m, n), n); the rows themselves when there are no more than n (or n = 0)."""
        if self._R is None and (self._rows <= self._n or self._n == 0):
            return np.vstack(self._pending) if self._pending else np.zeros((0, self._n))
        if self._count:
            self._factor()
        assert self._R is not None
        return self._R

    def _factor(self) -> None:
        part = self._pending[0] if len(self._pending) == 1 else np.vstack(self._pending)
        stacked = part if self._R is None else np.vstack([self._R, part])
        self._R = np.linalg.qr(stacked, mode="r")  # type: ignore[assignment]  # mode="r" returns R alone
        self._pending, self._count = [], 0


def _nullity(Rs: np.ndarray, cols: list[int]) -> int:
    """Number of zero singular values of J_s[:, cols], from its R factor Rs."""
    if not cols:
        return 0
    A = Rs[:, cols]
    s = np.linalg.svd(A, compute_uv=False)
    # Fewer rows than columns: the missing singular values are zero. R has
    # min(m, n) rows, so this is the same count as on J_s itself.
    return int(np.sum(s < TOL_SINGULAR * s[0])) + max(0, A.shape[1] - A.shape[0])


def analyze(
    model: CalibrationModel,
    beta: np.ndarray,
    free: list[str],
    *,
    joint_sigma: np.ndarray | None = None,
    bias_bounds: dict[str, float] | None = None,
) -> IdentifiabilityReport:
    """Identifiability of the free parameters at beta on the model's poses.

    Args:
        model: Robot, device and the (designed or measured) poses.
        beta: Full parameter vector (nominal kinematics; CT from registration).
        free: Names of the parameters to examine.
        joint_sigma: Encoder noise per joint for V_e (3.3), or None.
        bias_bounds: Name -> bias bound B [SI] of parameters one considers fixing;
            enables the variance-bias test (3.50) for that set.

    Returns:
        The report.

    Raises:
        ParameterError: no or unknown names in ``free``, a ``beta`` not of the layout's size or not
            finite, a ``joint_sigma`` not one finite value >= 0 per joint.
    """
    layout = model.layout
    idx = layout.index
    if isinstance(free, str) or not len(free):
        raise ParameterError(f"free: expected a non-empty list of parameter names, got {free!r}")
    free = list(free)
    free_idx = layout.indices(free)
    beta = np.asarray(beta, dtype=float)
    if beta.shape != (len(layout.names),) or not np.isfinite(beta).all():
        raise ParameterError(f"beta: expected {len(layout.names)} finite values (every parameter, layout order), "
                             f"got shape {beta.shape}")
    if joint_sigma is not None:
        sigma = np.asarray(joint_sigma, dtype=float)
        if sigma.shape != (model.robot.n_joints,) or not np.isfinite(sigma).all() or (sigma < 0).any():
            raise ParameterError(f"joint_sigma: expected {model.robot.n_joints} finite values >= 0 (one per joint), "
                                 f"got {joint_sigma!r}")
    Rw = whitened_r_factor(model, beta, joint_sigma, free_idx)  # R of the tall whitened Jacobian
    norms = np.linalg.norm(Rw, axis=0)  # J's column norms
    redundant_mask = norms <= TOL_REDUNDANT * max(norms.max(), np.finfo(float).tiny)
    redundant = {free[k]: _redundant_cause(model, beta, free[k]) for k in np.flatnonzero(redundant_mask)}
    keep = [k for k in range(len(free)) if not redundant_mask[k]]
    names = [free[k] for k in keep]
    Js = Rw[:, keep] / norms[keep]  # R factor of J_s (3.34), D = column norms (3.32)
    if Js.shape[1] > 0:
        _, S, Vt = np.linalg.svd(Js, full_matrices=Js.shape[0] < Js.shape[1])
        S = np.concatenate([S, np.zeros(Vt.shape[0] - S.size)])  # fewer equations than parameters
    else:
        S, Vt = np.zeros(0), np.zeros((0, 0))
    V = Vt.T
    null = np.flatnonzero(S < TOL_SINGULAR * (S[0] if S.size else 1.0))
    flagged = []
    for u in range(len(names)):
        for v in null:
            if V[u, v] ** 2 > TOL_VECTOR * max(np.max(V[:, v] ** 2), np.max(V[u, :] ** 2)):  # (3.43)
                flagged.append(u)
                break
    Vn = V[:, null]
    P = Vn @ Vn.T  # projector onto the null space: basis-independent coupling
    groups = coupled_groups(flagged, P)
    # Gimbal lock (5.1.2): CT Euler angles dependent among themselves. With a sequence
    # such as ZYZ at r2 = 0 the locked pair turns about the base z axis too, so it lands
    # in the base-frame group and cannot be told apart from 5.3.3 by group membership.
    ct_angle_cols = [u for u in range(len(names)) if layout.kinds[idx[names[u]]] == "ct_angle"]
    gimbal_lock = _nullity(Js, ct_angle_cols) > 0
    # Greedy choice of members to fix, group by group (see module docs of calib.identify).
    fixed_cols: list[int] = []
    unresolved = []
    all_cols = list(range(len(names)))
    nullities, orders, picks = [], [], []
    for g in groups:
        nullity = int(round(np.trace(P[np.ix_(g, g)])))
        geometric = [u for u in g if layout.kinds[idx[names[u]]] in ("length", "angle")]
        strongest = max((norms[keep[u]] for u in geometric), default=0.0)
        weak = {u for u in geometric if norms[keep[u]] < WEAK_LEVER * strongest}
        order = sorted(
            (u for u in g if layout.kinds[idx[names[u]]][:3] != "ct_"),
            key=lambda u: (u not in weak, layout.is_zero_offset(names[u], model.robot), idx[names[u]]),
        )
        chosen: list[int] = []
        for u in order:
            if len(chosen) == nullity:
                break
            before = _nullity(Js, [c for c in all_cols if c not in fixed_cols])
            after = _nullity(Js, [c for c in all_cols if c not in fixed_cols + [u]])
            if after == before - 1:
                fixed_cols.append(u)
                chosen.append(u)
        if len(chosen) < nullity:
            unresolved.append(", ".join(names[u] for u in g))
        nullities.append(nullity)
        orders.append(order)
        picks.append(chosen)
    if not unresolved:
        better = [_better_conditioned(Js, g, order, chosen, [c for c in fixed_cols if c not in chosen])
                  for g, order, chosen in zip(groups, orders, picks, strict=True)]
        # Each group's choice was scored with the others' greedy ones: keep them only if together
        # they still resolve every group.
        together = [u for chosen in better for u in chosen]
        if _nullity(Js, [c for c in all_cols if c not in together]) == 0:
            picks, fixed_cols = better, together
    dependent = []
    for g, nullity, chosen in zip(groups, nullities, picks, strict=True):
        g_names = tuple(names[u] for u in g)
        locked = gimbal_lock and _nullity(Js, [u for u in g if u in ct_angle_cols]) > 0
        cause = _group_cause(model, g_names, gimbal_lock=locked)
        dependent.append(DependentGroup(g_names, nullity, cause, tuple(names[u] for u in chosen)))
    suggested = tuple(redundant) + tuple(names[u] for u in fixed_cols)
    left = [c for c in all_cols if c not in fixed_cols]
    crb_std, scaled_crb = {}, {}
    if left and _nullity(Js, left) == 0:
        # (3.37) from the SVD of J_s, not inv(J_s^T J_s): a set that passes the nullity test
        # (condition < 1 / TOL_SINGULAR) may square to a numerically singular matrix
        _, sv, Vt = np.linalg.svd(Js[:, left], full_matrices=False)
        crb_s = (Vt.T / sv**2) @ Vt
        d = norms[keep][left]
        for k, c in enumerate(left):
            scaled_crb[names[c]] = float(crb_s[k, k])  # (3.39)
            crb_std[names[c]] = float(np.sqrt(crb_s[k, k]) / d[k])  # (3.38)
    vb = None
    if bias_bounds:
        vb = _variance_bias(Rw, norms, free, suggested, bias_bounds)
    notes: tuple[str, ...] = ()
    if gimbal_lock:
        notes = ("a CT Euler angle is dependent on other CT angles: gimbal lock, choose another sequence (5.1.2)",)
    return IdentifiabilityReport(
        analysed=tuple(free),
        redundant=redundant,
        dependent=tuple(dependent),
        suggested_fixed=suggested,
        singular_values=S,
        crb_std=crb_std,
        scaled_crb=scaled_crb,
        unresolved=tuple(unresolved),
        variance_bias=vb,
        notes=notes,
    )


def _worst_scaled_crb(Js: np.ndarray, left: list[int], members: list[int]) -> float:
    """The largest scaled CRB (3.39) among ``members`` with the columns ``left`` free; inf where
    those columns are dependent."""
    if _nullity(Js, left) > 0:
        return float("inf")
    _, sv, Vt = np.linalg.svd(Js[:, left], full_matrices=False)
    crb = np.sum((Vt / sv[:, None]) ** 2, axis=0)  # diag(V S^-2 V^T)
    pos = {c: k for k, c in enumerate(left)}
    return float(max((crb[pos[u]] for u in members if u in pos), default=0.0))


def _better_conditioned(Js: np.ndarray, group: list[int], order: list[int], chosen: list[int],
                        fixed_other: list[int]) -> list[int]:
    """The members of ``group`` to fix: the greedy ``chosen`` unless another choice of as many
    members of ``order`` resolves the group too and leaves its free members better conditioned
    by more than :data:`CONDITIONING_GAIN` (largest scaled CRB). ``docs/identifiability-choice.md``.
    """
    if not chosen or math.comb(len(order), len(chosen)) > MAX_CHOICES:
        return chosen

    def left_of(combo) -> list[int]:
        return [c for c in range(Js.shape[1]) if c not in fixed_other and c not in combo]

    greedy = _worst_scaled_crb(Js, left_of(chosen), group)
    best, best_score = chosen, greedy
    for combo in itertools.combinations(order, len(chosen)):
        score = _worst_scaled_crb(Js, left_of(combo), group)
        if score < best_score:
            best, best_score = list(combo), score
    return best if best_score * CONDITIONING_GAIN < greedy else chosen


def coupled_groups(flagged: list[int], P: np.ndarray) -> list[list[int]]:
    """Connected components of the flagged parameters under null-space coupling P (3.43):
    u and v are coupled when P_uv^2 > TOL_VECTOR P_uu P_vv."""
    remaining = list(flagged)
    groups = []
    while remaining:
        stack, comp = [remaining.pop(0)], []
        while stack:
            u = stack.pop()
            comp.append(u)
            for v in list(remaining):
                if P[u, v] ** 2 > TOL_VECTOR * P[u, u] * P[v, v]:
                    remaining.remove(v)
                    stack.append(v)
        groups.append(sorted(comp))
    return groups


def _variance_bias(Jw, norms, free, suggested, bounds: dict[str, float]) -> VarianceBias:
    """Sufficient condition (3.50): ||J2s_perp^T J2s_perp|| sum B2s^2 <= 1.

    Jw may be the whitened Jacobian or its R factor: the value depends on column inner
    products only.
    """
    unknown = [n for n in bounds if n not in free]
    if unknown:
        raise ParameterError(f"bias bound for '{unknown[0]}', which is not a free parameter")
    bad = [n for n, b in bounds.items() if not 0 <= b <= MAX_ABS]  # NaN too
    if bad:
        raise ParameterError(f"bias bound for '{bad[0]}': {bounds[bad[0]]!r} is not a plausible SI bound "
                             f"(0 <= B <= {MAX_ABS:g})")
    two = [free.index(n) for n in bounds]
    one = [k for k in range(len(free)) if k not in two and free[k] not in suggested]
    d2 = norms[two]
    safe = np.where(d2 > 0, d2, 1.0)
    J2s = Jw[:, two] / safe
    B2s = d2 * np.array([bounds[n] for n in bounds])
    if one:
        J1s = Jw[:, one] / norms[one]
        U, s, _ = np.linalg.svd(J1s, full_matrices=False)
        U = U[:, s > TOL_SINGULAR * s[0]]
        J2s = J2s - U @ (U.T @ J2s)
    value = float(np.linalg.norm(J2s.T @ J2s, 2) * np.sum(B2s**2))
    return VarianceBias(tuple(bounds), value, value <= 1.0)


def _is_base_group(names) -> bool:
    return any(n.startswith("ct_") for n in names) and any(n in ("d1", "theta1") for n in names)


def _group_cause(model: CalibrationModel, names: tuple[str, ...], gimbal_lock: bool = False) -> str:
    robot = model.robot
    h = robot.n_joints
    causes = []
    if gimbal_lock:
        causes.append(
            f"gimbal lock (5.1.2): CT Euler angles of sequence {robot.measurement.euler} are dependent on "
            "each other; choose another sequence"
        )
    if _is_base_group(names):
        causes.append("base frame (5.3.3): {b} may slide along and turn about joint axis 1, and CT absorbs d1, theta1")
    for i in range(2, h + 1):
        prev = robot.joints[i - 2]
        tilt = axis_tilt_sin(prev.alpha, prev.beta if prev.hayati else None)
        if tilt < NEAR_PARALLEL_SIN and {f"d{i - 1}", f"d{i}"} <= set(names):
            opposed = _axes_opposed(prev.alpha, prev.beta if prev.hayati else None)
            angles = f"alpha{i - 1}" + (f", beta{i - 1}" if prev.hayati else "")
            exact = f"alpha{i - 1} = {'180 deg' if opposed else '0'}" + (f", beta{i - 1} = 0" if prev.hayati else "")
            how = (f"parallel ({exact}{', axes opposed' if opposed else ''})" if tilt < 1e-6 else
                   f"{np.degrees(np.arcsin(tilt)):.2g} deg from parallel ({angles}; near parallel counts too)")
            causes.append(f"parallel axes (5.3.1): joints {i - 1} and {i} are {how}")
    for i, j in enumerate(robot.joints[:-1], start=1):
        tilt = axis_tilt_sin(j.alpha, j.beta) if j.hayati else 0.0
        if j.hayati and f"beta{i}" in names and tilt >= NEAR_PARALLEL_SIN:
            causes.append(f"Hayati's beta{i} on joints {i} and {i + 1}, {np.degrees(np.arcsin(min(1.0, tilt))):.3g} "
                          "deg from parallel: two axes' relative placement has four degrees of freedom, DH's four, so "
                          f"beta{i} is one too many at any poses (it is for near-parallel axes, "
                          "docs/parallel-tilt.md); remove it from the robot file")
    for i, j in enumerate(robot.joints, start=1):
        if j.kind == "prismatic":
            members = {f"a{i}", f"a{i - 1}", f"d{i + 1}", f"d{i}", f"d{i - 1}"}
            if len(members & set(names)) >= 2:
                causes.append(f"prismatic joint {i} (5.3.2): its axis may be placed anywhere parallel to itself")
    last = {f"{k}{h}" for k in ("d", "theta", "a", "alpha", "b", "beta")}
    if robot.measurement.kind != "T" and len(set(names) & last) >= 2 and set(names) <= last | {f"C{h}"}:
        used = sorted(set(model.data.tool.tolist()))
        # Tools at one point are one point for a P device (three coinciding SMR mounts were called "3 tools").
        points = np.round(robot.tool_transforms[used][:, :3, 3] / 1e-9)
        n_points = len({tuple(p) for p in points})
        same = f" at {n_points} distinct point(s): the tool definitions coincide" if n_points < len(used) else ""
        causes.append(
            f"partial measurement of the last link (5.3.4, Table 5.2): a {robot.measurement.kind} device with "
            f"{len(used)} tool(s){same} cannot place the flange frame"
        )
    q = model.data.q
    for i, j in enumerate(robot.joints, start=1):
        own = {f"d{i}", f"theta{i}", f"a{i}", f"alpha{i}", f"C{i}"}
        if q.shape[0] and float(np.ptp(q[:, i - 1])) == 0.0 and own & set(names):
            unit = "m" if j.kind == "prismatic" else "rad"
            causes.append(f"joint {i} never moves in the data (q{i} = {q[0, i - 1]:.6g} {unit} in every row): "
                          "its axis is not seen, its link is a fixed transform with too many parameters; move it")
    tau = model.data.tau
    for i, j in enumerate(robot.joints, start=1):
        if tau is None or not tau.shape[0] or not j.compliance or f"C{i}" not in names:
            continue
        column = tau[:, i - 1]
        if float(np.ptp(column)) < TAU_ZERO and float(np.abs(column).max()) >= TAU_ZERO:
            causes.append(f"joint {i}'s torque is the same in every row (tau{i} = {column[0]:.6g} N m): its "
                          f"compliance turns the link by the same C{i} tau{i} in every pose, an offset of theta{i} "
                          "(5.17); measure it under other loads")
    if not causes:
        causes.append(PRACTICAL_CAUSE)
    return "; ".join(causes)


PRACTICAL_CAUSE = "no known structural case: practical non-identifiability; spread the poses and torques (5.3)"
SYMMETRY_CAUSE = (
    "a symmetry of the nominal geometry, not of these poses (any poses leave it: see structural_fixed), such as "
    "a tool point on a joint's axis or intersecting axes; more poses do not help, the re-analysis at the estimate "
    "(calibrate --fix auto) frees what the real robot's geometry breaks (5.3)"
)


def with_symmetry_causes(report: IdentifiabilityReport, structural: tuple[str, ...]) -> IdentifiabilityReport:
    """``report`` with each group of no known case whose fixed members the structural analysis
    (:func:`structural_suggested_fixed`) fixes too named a symmetry of the nominal geometry:
    "spread the poses" is the wrong advice for those (the URDF audit: {d5, alpha5} and {theta5,
    a5} of a UR5 whose tool0 lies on the last axis)."""
    groups = []
    for g in report.dependent:
        if g.cause == PRACTICAL_CAUSE and g.fixed and set(g.fixed) <= set(structural):
            g = DependentGroup(g.names, g.nullity, SYMMETRY_CAUSE, g.fixed)
        groups.append(g)
    return replace(report, dependent=tuple(groups))


def _redundant_cause(model: CalibrationModel, beta: np.ndarray, name: str) -> str:
    layout = model.layout
    k = layout.index[name]
    i = layout.joint_of[k]
    if layout.kinds[k] == "compliance":
        tau = model.data.tau
        if tau is None:
            return "no joint torques in the data: compliance cannot act (5.18)"
        if np.all(np.abs(tau) < TAU_ZERO):
            return "the joint torques are zero in every row of the data: compliance cannot act (5.18)"
        if np.all(np.abs(tau[:, i - 1]) < TAU_ZERO):
            return (f"joint {i} carries no torque in any pose: its axis is parallel to gravity (6.2), or the "
                    "load after it has its centre of mass on the axis")
        return f"joint {i}'s torque does not move any measured quantity"
    if model.kind != "T" and layout.kinds[k] == "angle":
        # A rotation leaves a point unmoved only if its axis passes through it, and an
        # axis unturned only if parallel to it.
        return (
            f"rotates the tool about its own measured axis, which a {model.kind} device does not see (7.1.2)"
            if model.kind == "PZ"
            else "rotates the tool about its measured point, which a P device does not see"
        )
    return "changing it alone moves no measured quantity (3.3.1)"


STRUCTURE_SEED = 4010
"""Seed of the random poses of :func:`structural_suggested_fixed` (fixed: the structure's rank
is the same for almost every set of poses)."""


GENERIC_CT = np.array([0.0, 0.0, 0.0, 0.3, 0.4, 0.5])
"""CT of the structural analysis [m, rad]: a rotation far from every Euler sequence's gimbal lock."""


def structural_suggested_fixed(model: CalibrationModel, free: list[str]) -> tuple[str, ...]:
    """What :func:`analyze` fixes on poses that leave nothing to chance: the robot's structure.

    The thesis' N_min = ceil(n / r) (4.10) counts the n parameters any data could identify.
    Those the kinematic structure makes redundant or dependent (5.3) are fixed whatever the
    poses; others only by poor data (too few or too alike poses, a joint that never moves).
    Here the free parameters are analysed on 2 n / r + 10 poses drawn uniformly within the
    joint limits, with the data's tools and, where the data has torques, normal torques of the
    data's mean and spread per joint, at the nominal kinematics and :data:`GENERIC_CT`: what is fixed
    there is the structure's share.

    Args:
        model: The calibration model of the data (its robot, tools and torques are used).
        free: Names of the parameters to examine.

    Returns:
        The names :func:`analyze` suggests fixing on the random poses.
    """
    from calib.data import Measurements

    robot, data = model.robot, model.data
    rng = np.random.default_rng(STRUCTURE_SEED)
    r = robot.measurement.effective_dimension
    n = 2 * -(-len(free) // r) + 10
    lo, hi = robot.joint_limits.T
    q = rng.uniform(lo, hi, (n, robot.n_joints))
    # The data's mean too: a torque the same in every row (std 0) still turns its joint by C tau, which
    # a held theta leaves identifiable; with the spread alone it was no torque, and --free C4 held C4
    # as "structural" (audit N).
    tau = None if data.tau is None else (data.tau.mean(axis=0)
                                         + rng.normal(0.0, 1.0, (n, robot.n_joints)) * data.tau.std(axis=0))
    tools = np.unique(data.tool)
    synthetic = Measurements(q, tau, tools[np.arange(n) % tools.size], np.zeros((n, 3)),
                             np.zeros((n, data.directions.shape[1], 3)), source="structure")
    beta = np.concatenate([model.layout.nominal_kinematic(robot), GENERIC_CT])
    return analyze(CalibrationModel(robot, synthetic, check=False), beta, free).suggested_fixed


def near_parallel_fixed(
    model: CalibrationModel,
    beta: np.ndarray,
    free: list[str],
    *,
    crb_limit: float,
    joint_sigma: np.ndarray | None = None,
    scaled_crb: dict[str, float] | None = None,
    at: str = "nominal",
) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The d parameters that near-parallel axis pairs leave dependent (5.3.1), and a note each.

    The thesis' parallel-axis case holds for parallel "or near parallel" axes: a calibrated
    robot file (``fkcal export``) keeps the identified alpha_i of a parallel pair, a few
    mrad or less, and there d_i, d_i+1 are not dependent to rounding (the analysis keeps
    them free: scaled CRB ~1e14 on the AR-607 at alpha2 = 0.02 deg, sigmas of metres) but
    only through that tilt. The analysis is repeated with every alpha_i within
    :data:`NEAR_PARALLEL_SIN` of parallel made exactly 0 (or pi); of the d's it fixes there,
    those whose scaled CRB (3.39) at ``beta`` exceeds ``crb_limit`` are returned (a pair
    further apart that the data do identify stays free).

    Args:
        model: The calibration model.
        beta: Full parameter vector of the analysis (the nominal, or a prior).
        free: Names of the parameters still free.
        crb_limit: Scaled CRB above which a parameter is ill-conditioned
            (:data:`calib.covariance.SCALED_CRB_WARNING`).
        joint_sigma: As :func:`analyze`.
        scaled_crb: The analysis at ``beta`` of (a superset of) ``free``
            (:attr:`IdentifiabilityReport.scaled_crb`); None: analysed here.
        at: Where the held values come from, for the notes ("nominal", "the prior's value").

    Returns:
        The names to hold (layout order) and one note per name.
    """
    layout, robot = model.layout, model.robot
    snapped = beta.copy()
    pairs = []
    for i in range(1, robot.n_joints):
        k = layout.index.get(f"alpha{i}")
        kb = layout.index.get(f"beta{i}") if robot.joints[i - 1].hayati else None
        if k is None or not 0 < axis_tilt_sin(beta[k], None if kb is None else beta[kb]) < NEAR_PARALLEL_SIN:
            continue
        snapped[k] = np.pi * round(beta[k] / np.pi)
        if kb is not None:  # Hayati's tilt of a near-parallel pair: parallel without it
            snapped[kb] = np.pi * round(beta[kb] / np.pi)
        pairs.append(i)
    members = {f"d{j}": i for i in pairs for j in (i, i + 1)}
    if not any(n in free for n in members):
        return (), ()
    candidates = [n for n in analyze(model, snapped, free, joint_sigma=joint_sigma).suggested_fixed if n in members]
    if not candidates:
        return (), ()
    if scaled_crb is None:
        scaled_crb = analyze(model, beta, free, joint_sigma=joint_sigma).scaled_crb
    # In layout order; a name absent from scaled_crb is singular free.
    held = [n for n in layout.names if n in candidates and not scaled_crb.get(n, np.inf) <= crb_limit]
    notes = []
    for n in held:
        i = members[n]
        kb = layout.index.get(f"beta{i}") if robot.joints[i - 1].hayati else None
        angle = math.asin(min(1.0, axis_tilt_sin(beta[layout.index[f"alpha{i}"]], None if kb is None else beta[kb])))
        crb = f"scaled CRB {scaled_crb[n]:.2g} if free" if n in scaled_crb else "singular if free"
        notes.append(f"{n} held at {at} (--fix auto): joints {i} and {i + 1} are {np.degrees(angle):.2g} deg from "
                     f"parallel, where d{i} and d{i + 1} are dependent (5.3.1; {crb})")
    return tuple(held), tuple(notes)
