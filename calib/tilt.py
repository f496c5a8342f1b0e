"""Parallel axes: is there a tilt in the residuals that DH cannot represent? (5.3.1)

For consecutive joints i and i+1 with (nearly) parallel axes, DH's common normal
is undetermined (5.3.1): a tilt of axis i+1 *about* the normal is ``alpha_i``, but a tilt
*across* it -- about frame i's y axis, Hayati's beta_i -- needs a common normal that runs
off to (offset / angle). A real robot's "parallel" shoulder and elbow are never exactly
parallel, and what DH cannot hold stays in the residuals with no parameter to blame.

This is a score test of that one missing parameter at the estimate (derivation and
figures: docs/parallel-tilt.md): with the whitened residual r, Jacobian J of the free parameters and the column g of the
tilt beta_i (a rotation about y_i through frame i's origin of everything after it),
g_perp = g - J (J^T J)^-1 J^T g is what the model cannot mimic, and one Gauss-Newton step
with beta_i free lowers the cost S = r^T r by ``dS = (g_perp^T r)^2 / (g_perp^T g_perp)``
at a tilt ``(g_perp^T r) / (g_perp^T g_perp)``. Noise alone gives dS ~ s^2 chi^2(1)
(s^2 the variance factor); a pair is reported when dS / s^2 exceeds :data:`SCORE_LIMIT`
and dS is at least :data:`SHARE_LIMIT` of S (the tilt explains the residuals, not just
a sliver of another unmodeled error), and s^2 is above :data:`ROUNDING_VARIANCE_FACTOR`:
on exact data the residuals are rounding (s^2 ~ 1e-11) and a tilt of 1e-10 rad took 98 % of
them at a score of 319 (a limit on dS against the stated noise instead missed a real 0.5 mrad
tilt with sigma stated 10 times too large).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from calib.identifiability import StackedR, axis_tilt_sin
from calib.kinematics import ToolPoses, cross0, tool_poses
from calib.model import CalibrationModel, JacobianRows, euler_axes
from calib.robot import Robot
from calib.robust import weighted_normal_matrix

PARALLEL_SIN = 1e-3  # |z_{i-1} x z_i| (alpha_i, Hayati's beta_i) below this in the robot file: axes i, i+1 parallel
SCORE_LIMIT = 25.0  # dS / s^2: chi-square(1) exceeds 25 with probability 6e-7
SHARE_LIMIT = 0.1  # dS / S
ROUNDING_VARIANCE_FACTOR = 1e-6  # s^2 below this: residuals at rounding level (exact data), nothing to test
INLIER_WEIGHT = 0.5  # a pose the robust loss weights at least this much counts as an inlier for S and s^2
# |g_perp|^2 / |g|^2 below this: the model mimics the tilt (a SCARA's second parallel pair at 5e-8 gave a
# "tilt" of -3.2 rad from what rounding left: the statistics audit)
MIMICKED = 1e-6
# A one-step estimate beyond this is no small tilt: a geometry the robot file has wrong (the estimate matched
# the truth within 1 % at 0.08 and 0.2 rad on tests/test_hayati.py's SCARA; Hayati's beta fits any such tilt)
MAX_TILT_RAD = 0.3


@dataclass(frozen=True)
class ParallelTilt:
    """The score test of one parallel pair's missing tilt.

    Attributes:
        joint: i (1-based): the pair is joints i and i+1.
        tilt_rad: The tilt about y_i one Gauss-Newton step would estimate [rad] (the taken pairs'
            fitted together).
        cost_share: dS / S: the share of the cost (left by the ``given`` tilts) it would remove.
        score: dS / s^2 (chi-square with 1 dof under the model).
        significant: Taken by the forward selection (past the three limits of the module docs given
            the tilts taken before it) with a small tilt (at most :data:`MAX_TILT_RAD`).
        beta_held: The robot file has Hayati's beta for the pair, held (``--fix``, ``--free``, a
            prior): the advice is to free it. Not in the JSON (the robot file says it).
        explained_by: The pair (its i) whose tilt explains this one's score: the limits are
            exceeded, but not given that tilt (JSON ``explained_by``, only when set).
        not_small: The limits are exceeded by a tilt beyond :data:`MAX_TILT_RAD`: no small tilt,
            a geometry the robot file has wrong near the pair (JSON ``not_small``, only when set).
        given: The pairs (their i) whose tilts the test was given (taken before it by the forward
            selection): ``cost_share`` is of the cost they leave (JSON ``given``, only when set).
    """

    joint: int
    tilt_rad: float
    cost_share: float
    score: float
    significant: bool
    beta_held: bool = False
    explained_by: int | None = None
    not_small: bool = False
    given: tuple[int, ...] = ()

    def to_json(self) -> dict:
        out = {"joints": [self.joint, self.joint + 1], "tilt_rad": self.tilt_rad, "cost_share": self.cost_share,
               "score": self.score, "significant": self.significant}
        if self.explained_by is not None:
            out["explained_by"] = [self.explained_by, self.explained_by + 1]
        if self.not_small:
            out["not_small"] = True
        if self.given:
            out["given"] = [[i, i + 1] for i in self.given]
        return out

    def _of_the_cost(self) -> str:
        if not self.given:
            return "of the cost"
        pairs = ", ".join(f"{i}-{i + 1}" for i in self.given)
        return f"of the cost left by the tilt{'s' if len(self.given) > 1 else ''} of joints {pairs}"

    def warning(self) -> str:
        if self.not_small:
            return (f"joints {self.joint} and {self.joint + 1} are parallel, and the residuals hold an error along "
                    f"their tilt across the common normal that one step puts at {self.tilt_rad:.3g} rad, removing "
                    f"{self.cost_share:.0%} {self._of_the_cost()} (score {self.score:.3g}): no small tilt (above "
                    f"{MAX_TILT_RAD:g} rad); check the robot file's geometry near these joints")
        if self.beta_held:
            return (f"joints {self.joint} and {self.joint + 1} are parallel and Hayati's beta{self.joint}, which "
                    f"holds a tilt of joint {self.joint + 1}'s axis across their common normal, is held: such a tilt "
                    f"of {self.tilt_rad * 1e3:.3g} mrad would remove {self.cost_share:.0%} {self._of_the_cost()} "
                    f"(score {self.score:.3g} against chi-square(1)); free beta{self.joint} (drop it from --fix or "
                    "--free, or from what a prior holds)")
        return (f"joints {self.joint} and {self.joint + 1} are parallel, where DH cannot represent a tilt of joint "
                f"{self.joint + 1}'s axis across their common normal (5.3.1): such a tilt of "
                f"{self.tilt_rad * 1e3:.3g} mrad would remove {self.cost_share:.0%} {self._of_the_cost()} (score "
                f"{self.score:.3g} against chi-square(1)); the residuals hold it, and parameters near it absorb what "
                f"they can. Hayati's parameter beta{self.joint}, free, fits it: add 'beta = 0.0' to joint "
                f"{self.joint}'s [[joint]] table of the robot file (docs/parallel-tilt.md)")


def parallel_pairs(robot: Robot) -> list[int]:
    """Joints i (1-based) whose axis and the next's are parallel in the robot file (the
    structure DH was built on: a calibrated alpha_i of a few mrad is the tilt about the
    normal, and the pair keeps its undetermined normal), revolute or prismatic: a prismatic
    joint's normal runs off the same way (d_i is then its offset), as a Tiago's torso lift
    and shoulder showed (variance factor 73.7, nothing said: the robots audit)."""
    joints = robot.joints
    return [i for i, j in enumerate(joints[:-1], start=1)
            if axis_tilt_sin(j.alpha, j.beta if j.hayati else None) < PARALLEL_SIN]


def tilt_columns(
    model: CalibrationModel, beta: np.ndarray, joints: list[int], poses: ToolPoses | None = None
) -> np.ndarray:
    """Whitened Jacobian columns of the tilts about y_i (Hayati's beta_i) of DH frames i.

    A tilt of frame i about its y axis through its origin turns everything after it: the
    tool point by ``y_i x (p - o_i)``, a tool axis u by ``y_i x u`` (base frame), then
    into the device frame by R_cmm_base; divided by sigma as the model's rows.

    Args:
        model: The calibration model.
        beta: Full parameter vector, shape (n_all,).
        joints: The frames i (1-based, < h).
        poses: ``tool_poses(..., frames=tuple(joints))`` of the data at ``beta`` if the caller has them.

    Returns:
        df/dbeta_i / sigma, pose-major rows as :meth:`CalibrationModel.jacobian`'s, shape (m, k).
    """
    n_kin = model.n_kin
    d = model.data
    R_mb, _ = euler_axes(model.robot.measurement.euler, beta[n_kin + 3 :])
    if poses is None or poses.frame_y is None or poses.frame_y.shape[1] != len(joints):
        poses = tool_poses(model.robot, beta[:n_kin], d.q, d.tau, d.tool, frames=tuple(joints))
    assert poses.frame_y is not None and poses.frame_o is not None
    nd = model.nd
    u_b = np.swapaxes(poses.R[:, :, list(model.robot.measurement.kind.axis_columns)], 1, 2)  # (N, nd, 3)
    N = poses.p.shape[0]
    G = np.empty((N, 1 + nd, 3, len(joints)))
    for k in range(len(joints)):
        y, o = poses.frame_y[:, k], poses.frame_o[:, k]  # (3, N): frame joints[k]
        G[:, 0, :, k] = (R_mb @ cross0(y, poses.p.T - o)).T
        for a in range(nd):
            G[:, 1 + a, :, k] = (R_mb @ cross0(y, u_b[:, a].T)).T
    return G.reshape(model.m, len(joints)) / model.sigma[:, None]


def tilt_tests(
    model: CalibrationModel,
    beta: np.ndarray,
    r: np.ndarray,
    J: JacobianRows,
    weights: np.ndarray | None = None,
    poses: ToolPoses | None = None,
    free: tuple[str, ...] | None = None,
) -> list[ParallelTilt]:
    """The score test of every parallel pair's tilt at the estimate.

    J is read in two passes over its blocks (:meth:`calib.model.JacobianRows.blocks`): the
    normal equations of the projection, then the part of each tilt column they leave.

    Args:
        model: The calibration model (robot and data).
        beta: The estimate, full vector, shape (n_all,).
        r: Whitened residual at ``beta`` (generic scheme), shape (m,).
        J: Rows of the whitened Jacobian of the free parameters at ``beta``, m x n.
        weights: IRLS weights per pose, shape (N,), or None.
        poses: The data's tool poses at ``beta`` with frames, if the caller has them.
        free: The free parameters' names (for the advice on a held beta), or None: every beta
            of the robot file held.

    Returns:
        One :class:`ParallelTilt` per parallel pair (none without parallel pairs or
        without degrees of freedom).
    """
    pairs = parallel_pairs(model.robot)
    m, n = J.m, J.n_columns
    block = J.block
    r_eff = model.robot.measurement.effective_dimension  # a measured unit axis has 2 dof of its 3 rows
    if not pairs or (m // block) * r_eff <= n:
        return []
    g_all = tilt_columns(model, beta, pairs, poses)
    # IRLS weights scale pose i's rows by sqrt(w_i); applied to r and g, and inside the n x n
    # products for J, so that no (m, n) copy of J is made (100 MB at 10^5 poses).
    sw = np.ones(m) if weights is None else np.repeat(np.sqrt(np.asarray(weights, dtype=float)), block)
    rw, g_w = sw * r, sw[:, None] * g_all
    # Under a robust loss the cost and the noise scale are the inliers' (weight >= INLIER_WEIGHT): an
    # outlier's k s in the weighted cost is no model error a tilt could explain (25 % outliers of 1-50 mm
    # left a real 0.5 mrad tilt 0.3 % of the cost, unreported).
    inlier: slice | np.ndarray = slice(None)  # every row, as views, without weights
    n_in = m // block
    if weights is not None:
        keep = np.asarray(weights) >= INLIER_WEIGHT
        inlier, n_in = np.repeat(keep, block), int(keep.sum())
    # The variance factor's degrees of freedom, as the result's: r_eff per pose, not its rows (a T pose
    # has 12 rows and 6 dof; rows - n had doubled every T score: the tilt-statistics audit).
    dof = n_in * r_eff - n
    if dof <= 0:
        return []
    rw_in = rw[inlier]
    coef = _projection(J, weights, sw, g_w)
    g_perp = np.empty((len(pairs), m))  # what J cannot mimic of each tilt column, contiguous for its dot products
    for rows in J.blocks():
        Jb, at = J.rows(rows), J.row_range(rows)
        for k in range(len(pairs)):
            g_perp[k, at] = g_w[at, k] - sw[at] * (Jb @ coef[:, k])
    columns = {}
    for k, i in enumerate(pairs):
        g = g_perp[k][inlier]
        if float(g @ g) > MIMICKED * float(g_w[inlier, k] @ g_w[inlier, k]):  # else the model mimics it
            columns[i] = g
    held = {i: model.robot.joints[i - 1].hayati and (free is None or f"beta{i}" not in free) for i in columns}
    return _forward_selection(columns, rw_in, dof, held)


def _test(g: np.ndarray, r: np.ndarray, S: float, s2: float) -> tuple[float, float, float, bool, bool]:
    """One column's score test against residual r of cost S and variance factor s2: tilt [rad], cost share,
    score, whether the limits are exceeded, and whether the tilt is small."""
    gg = float(g @ g)
    gr = float(g @ r)
    dS = gr * gr / gg
    share = dS / S if S > 0 else 0.0
    score = dS / s2 if s2 > 0 else 0.0
    exceeded = score > SCORE_LIMIT and share >= SHARE_LIMIT and s2 > ROUNDING_VARIANCE_FACTOR
    return gr / gg, share, score, exceeded, abs(gr / gg) <= MAX_TILT_RAD


def _forward_selection(columns: dict[int, np.ndarray], r: np.ndarray, dof: int,
                       held: dict[int, bool]) -> list[ParallelTilt]:
    """Every pair's test, by forward selection: the pair of the largest cost drop, if past the limits, is
    taken (its tilt fitted: one Gauss-Newton step, its column and the residual made orthogonal), and the
    others are tested again given it, against the cost and variance factor left, until none passes.

    Neighbouring pairs share much of their columns: one real tilt had made both "significant" (a SCARA),
    and a strong tilt's residue in S and s^2 had hidden a weaker real one (a UR with 1 and 0.2 mrad: the
    statistics audits). A taken pair reports its test given the pairs taken before it; one never taken
    reports its test given all taken pairs, and ``explained_by`` the taken pair it shares most with if it
    was past the limits on its own.

    Args:
        columns: Pair i -> its column net of J on the inlier rows, shape (m_in,) (pairs J mimics left out).
        r: The inlier rows of the weighted residual, shape (m_in,).
        dof: Degrees of freedom of the fit (inlier poses x r_eff - n).
        held: Pair i -> whether the robot file's beta_i is held.
    """
    r0 = r
    S0 = float(r @ r)
    alone = {i: _test(g, r, S0, S0 / dof) for i, g in columns.items()}
    left = dict(columns)
    basis: list[tuple[int, np.ndarray]] = []  # taken pairs and their columns, orthonormal
    out: dict[int, ParallelTilt] = {}

    def seen(i: int, g: np.ndarray) -> bool:  # else the taken tilts mimic pair i's column
        return float(g @ g) > MIMICKED * float(columns[i] @ columns[i])

    while left:
        S = float(r @ r)
        s2 = S / (dof - len(basis)) if dof > len(basis) else 0.0
        tests = {i: _test(g, r, S, s2) for i, g in left.items() if seen(i, g)}
        if not tests:
            break
        best = max(tests, key=lambda i: tests[i][2])
        tilt, share, score, exceeded, small = tests[best]
        if not exceeded:
            break
        out[best] = ParallelTilt(best, tilt, share, score, small, held[best], not_small=not small,
                                 given=tuple(j for j, _ in basis))
        b = left.pop(best)
        b = b / math.sqrt(float(b @ b))
        basis.append((best, b))
        r = r - (b @ r) * b  # the Gauss-Newton step with this tilt free
        left = {i: g - (b @ g) * b for i, g in left.items()}
    if len(basis) > 1:  # the taken tilts fitted together (each step's was given only those before it)
        taken = [j for j, _ in basis]
        joint = np.linalg.lstsq(np.stack([columns[j] for j in taken], axis=1), r0, rcond=None)[0]
        for j, t in zip(taken, joint.tolist(), strict=True):  # and whether it is small, on that fit
            small = abs(t) <= MAX_TILT_RAD
            out[j] = replace(out[j], tilt_rad=t, significant=small, not_small=not small)
    S = float(r @ r)
    s2 = S / (dof - len(basis)) if dof > len(basis) else 0.0
    for i, g in left.items():
        tilt, share, score = _test(g, r, S, s2)[:3] if seen(i, g) else (0.0, 0.0, 0.0)
        explained = None
        if alone[i][3] and basis:
            explained = max(basis, key=lambda jb: float(jb[1] @ columns[i]) ** 2)[0]
        out[i] = ParallelTilt(i, tilt, share, score, False, held[i], explained_by=explained,
                              given=tuple(j for j, _ in basis))
    return [out[i] for i in sorted(out)]


def _projection(J: JacobianRows, weights: np.ndarray | None, sw: np.ndarray, g_w: np.ndarray) -> np.ndarray:
    """Coefficients of the weighted least-squares projection of the tilt columns on J's, shape (n, pairs).

    From the normal equations of the unit-norm columns (their condition is the square root of
    the largest scaled CRB; a tenth of lstsq's time), summed over J's blocks; for a singular free
    set the minimum-norm projection from the R factor of [sqrt(W) J, sqrt(W) g], which has the
    same least-squares solutions (lstsq's cutoff of the tall matrix kept).

    Args:
        J: Rows of the whitened Jacobian, m x n.
        weights: IRLS weights per pose, shape (N,), or None.
        sw: sqrt(w) per row, shape (m,).
        g_w: The weighted tilt columns, shape (m, pairs).
    """
    n, block = J.n_columns, J.block
    A = np.zeros((n, n))
    b = np.zeros((n, g_w.shape[1]))
    for rows in J.blocks():
        Jb, at = J.rows(rows), J.row_range(rows)
        A += weighted_normal_matrix(Jb, block, None if weights is None else np.asarray(weights, float)[rows])
        b += Jb.T @ (sw[at, None] * g_w[at])  # (sqrt(W) J)^T sqrt(W) g
    norms = np.sqrt(np.diag(A))
    norms[norms == 0] = 1.0
    try:
        return np.linalg.solve(A / np.outer(norms, norms), b / norms[:, None]) / norms[:, None]
    except np.linalg.LinAlgError:  # a singular free set: the minimum-norm projection
        stack = StackedR(n + g_w.shape[1])
        for rows in J.blocks():
            at = J.row_range(rows)
            stack.add(np.hstack([sw[at, None] * J.rows(rows), g_w[at]]))
        R = stack.result()
        return np.linalg.lstsq(R[:, :n], R[:, n:], rcond=np.finfo(float).eps * max(J.m, n))[0]

