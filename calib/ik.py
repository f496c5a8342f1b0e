"""Inverse kinematics on the calibration model (DH / extended DH with joint compliance).

Given kinematic parameters ``beta_kin`` (the vector :func:`calib.kinematics.tool_poses`
takes) and a target for one tool in the robot base frame, find joint values q within the
joint limits whose modelled tool pose reaches the target. Three target kinds match the
measurement kinds of :class:`calib.robot.MeasurementSpec`:

* "P": a tool point position p [m] (3 residuals);
* "PZ": position and tool z axis u (3 + 3 residuals, ``L (z(q) - u)``);
* "T": position and full tool rotation R (3 + 9 residuals, ``L (R(q) - R_target)``
  column by column; zero exactly when the rotations agree).

Angle residuals are multiplied by the length ``L = angle_scale_m`` (0.1 m by default) so
that a rotation error of 1 rad weighs like a position error of L metres.

The Jacobian is exact: a joint twist ``(omega, v)`` in the base frame moves the tool
point by ``omega x p + v`` and a tool axis u by ``omega x u`` (see
:mod:`calib.kinematics`). With joint torques tau the compliant model is inverted: the
encoder values q are solved for, the joint deflection ``C tau`` is part of the model.

One configuration is evaluated by :func:`single_pose`, the chain walk of
:func:`calib.kinematics.tool_poses` on plain floats: ~10x cheaper than the batched
version for N = 1, equal to it to rounding.

The problem is solved with ``scipy.optimize.least_squares`` (method "trf", bounds = the
joint limits) from several starts: ``q0`` if given, then uniformly random
configurations within the limits. The first start meeting both tolerances is returned;
if none does, the start with the lowest residual is returned with ``success=False``.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from calib.errors import DataError, ParameterError
from calib.kinematics import ToolPoses, cross, tool_poses
from calib.parameters import ParameterLayout
from calib.robot import Robot

TARGET_KINDS = ("P", "PZ", "T")
IK_METHODS = ("trf", "lm", "lm+trf", "lm-first")
LM_MAX_EVALUATIONS = 200  # per start, for method="lm" without max_nfev
LM_STALL_WINDOW = 10  # evaluations over which the cost must at least halve (method="lm")
UNIT_TOL = 1e-6  # accepted deviation of |target_z| from 1 and of target_R from a rotation


@dataclass(frozen=True)
class IKResult:
    """Outcome of one inverse-kinematics solve.

    Attributes:
        q: Joint values of the best solution, shape (h,) [rad or m], within the limits.
        success: Whether both position_error_m <= position_tol and
            angle_error_rad <= angle_tol.
        position_error_m: Distance from the modelled tool point to the target [m].
        angle_error_rad: Angle between modelled and target tool z axis ("PZ") or the
            rotation angle of R_target^T R(q) ("T") [rad]; 0.0 for a position target.
        starts_tried: Number of starts run (1..n_starts).
    """

    q: np.ndarray
    success: bool
    position_error_m: float
    angle_error_rad: float
    starts_tried: int


@dataclass(frozen=True)
class _Target:
    """A validated target in the base frame: kind "P", "PZ" or "T"."""

    kind: str
    p: np.ndarray  # (3,)
    z: np.ndarray | None  # (3,) unit, for "PZ"
    R: np.ndarray | None  # (3, 3) rotation, for "T"


def _as_float_array(value, shape: tuple[int, ...], name: str, error=DataError) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise error(f"{name}: expected numbers of shape {shape}, got {value!r}") from None
    if arr.shape != shape:
        raise error(f"{name}: expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise error(f"{name}: expected finite values, got {arr.tolist()}")
    return arr


def _nearest_rotations(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest exact rotations of matrices (..., 3, 3), with max |R^T R - I| and det R of each."""
    dev = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-2, -1))
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt, dev, np.linalg.det(R)


def _check_rotation(R: np.ndarray, name: str) -> np.ndarray:
    """Validate a rotation matrix and return its nearest exact rotation."""
    nearest, dev, det = _nearest_rotations(R)
    if dev > UNIT_TOL or det <= 0:
        raise DataError(f"{name}: not a rotation matrix (max |R^T R - I| = {dev:.3g}, det = {det:.3g})")
    return nearest


def _tool_index(robot: Robot, tool) -> int:
    names = [t.name for t in robot.tools]
    if isinstance(tool, str):
        if tool not in names:
            raise ParameterError(f"tool: unknown tool name {tool!r}; this robot has {names}")
        return names.index(tool)
    if isinstance(tool, (bool, np.bool_)) or not isinstance(tool, (int, np.integer)):
        raise ParameterError(f"tool: expected an integer index or a tool name, got {tool!r}")
    if not 0 <= tool < len(robot.tools):
        raise ParameterError(f"tool: index {tool} out of range; this robot has {len(robot.tools)} tool(s) {names}")
    return int(tool)


def _check_beta(robot: Robot, beta_kin) -> np.ndarray:
    n_kin = ParameterLayout.for_robot(robot).n_kin
    return _as_float_array(beta_kin, (n_kin,), "beta_kin", error=ParameterError)


def _make_target(target_p, target_z, target_R, T_base_target_frame) -> _Target:
    p = _as_float_array(target_p, (3,), "target_p")
    z = R = None
    if target_z is not None and target_R is not None:
        raise DataError("target_z and target_R: give at most one (target_R already fixes the tool z axis)")
    if target_z is not None:
        z = _as_float_array(target_z, (3,), "target_z")
        norm = np.linalg.norm(z)
        if abs(norm - 1.0) > UNIT_TOL:
            raise DataError(f"target_z: expected a unit vector, got norm {norm:.9g}")
        z = z / norm
    if target_R is not None:
        R = _check_rotation(_as_float_array(target_R, (3, 3), "target_R"), "target_R")
    if T_base_target_frame is not None:
        T = _as_float_array(T_base_target_frame, (4, 4), "T_base_target_frame")
        if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 0:
            raise DataError(f"T_base_target_frame: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
        R_bf = _check_rotation(T[:3, :3], "T_base_target_frame")
        p = R_bf @ p + T[:3, 3]
        z = None if z is None else R_bf @ z
        R = None if R is None else R_bf @ R
    kind = "T" if R is not None else "PZ" if z is not None else "P"
    return _Target(kind, p, z, R)


@dataclass(frozen=True)
class SinglePose:
    """Tool frame of one configuration in the base frame, with joint derivatives.

    Attributes:
        p: Tool point, shape (3,) [m].
        R: Tool rotation R_base_tool, shape (3, 3).
        dp_q: d p / d q, shape (3, h) [m/rad or m/m]; None unless requested.
        omega_q: Rotation part of each joint's twist (the axis of a revolute joint,
            0 for a prismatic one), shape (3, h): a tool axis u moves with
            du/dq_i = omega_i x u. None unless requested.
    """

    p: np.ndarray
    R: np.ndarray
    dp_q: np.ndarray | None = None
    omega_q: np.ndarray | None = None


def single_pose(
    robot: Robot,
    beta_kin: np.ndarray,
    q: np.ndarray,
    tau: np.ndarray | None,
    tool: int,
    jacobian: bool = False,
) -> SinglePose:
    """:func:`calib.kinematics.tool_poses` of one configuration, on Python floats.

    The same chain walk (thesis 5.11, the same operations in the same order), without
    the per-pose array machinery that dominates for a single configuration.

    Args:
        robot: Robot description.
        beta_kin: Kinematic parameters in layout order, shape (n_kin,).
        q: Joint values, shape (h,) [rad or m].
        tau: Joint torques, shape (h,) [N m or N], or None for the rigid model.
        tool: Tool index.
        jacobian: Also return the joint derivatives.

    Returns:
        The tool pose.
    """
    b = beta_kin.tolist()
    qs = np.asarray(q, dtype=float).tolist()
    ts = None if tau is None else np.asarray(tau, dtype=float).tolist()
    x0, x1, x2 = 1.0, 0.0, 0.0
    y0, y1, y2 = 0.0, 1.0, 0.0
    z0, z1, z2 = 0.0, 0.0, 1.0
    o0, o1, o2 = 0.0, 0.0, 0.0
    joint_axes: list[tuple[bool, tuple[float, float, float], tuple[float, float, float] | None]] = []
    # per joint: (revolute, axis, point on the axis; None for a prismatic joint)
    k = 0
    c_col = robot.structure.n_dh
    cos, sin = math.cos, math.sin
    for i, joint in enumerate(robot.joints):
        d, theta, a, alpha = b[k], b[k + 1], b[k + 2], b[k + 3]
        if joint.kind == "revolute":
            angle = qs[i] + theta
            if joint.compliance:
                if ts is not None:
                    angle = angle + b[c_col] * ts[i]
                c_col += 1
            o0, o1, o2 = o0 + d * z0, o1 + d * z1, o2 + d * z2
            if jacobian:
                joint_axes.append((True, (z0, z1, z2), (o0, o1, o2)))
        else:
            angle = theta
            dq = qs[i] + d
            o0, o1, o2 = o0 + dq * z0, o1 + dq * z1, o2 + dq * z2
            if jacobian:
                joint_axes.append((False, (z0, z1, z2), None))
        c, s = cos(angle), sin(angle)
        x0, x1, x2, y0, y1, y2 = (
            c * x0 + s * y0, c * x1 + s * y1, c * x2 + s * y2, c * y0 - s * x0, c * y1 - s * x1, c * y2 - s * x2
        )
        o0, o1, o2 = o0 + a * x0, o1 + a * x1, o2 + a * x2
        ca, sa = cos(alpha), sin(alpha)
        y0, y1, y2, z0, z1, z2 = (
            ca * y0 + sa * z0, ca * y1 + sa * z1, ca * y2 + sa * z2,
            ca * z0 - sa * y0, ca * z1 - sa * y1, ca * z2 - sa * y2,
        )
        k += 4
        if joint.beta is not None:  # extended last link (b, beta) or Hayati's beta alone
            if joint.extended:
                bb = b[k]
                o0, o1, o2 = o0 + bb * y0, o1 + bb * y1, o2 + bb * y2
                k += 1
            cb, sb = cos(b[k]), sin(b[k])
            x0, x1, x2, z0, z1, z2 = (
                cb * x0 - sb * z0, cb * x1 - sb * z1, cb * x2 - sb * z2, sb * x0 + cb * z0, sb * x1 + cb * z1,
                sb * x2 + cb * z2,
            )
            k += 1
    R = np.array([[x0, y0, z0], [x1, y1, z1], [x2, y2, z2]])
    T_ft = robot.tool_transforms[tool]
    p = np.array([o0, o1, o2]) + R @ T_ft[:3, 3]
    R_tool = R @ T_ft[:3, :3]
    if not jacobian:
        return SinglePose(p, R_tool)
    h = len(joint_axes)
    dp = np.zeros((3, h))
    omega = np.zeros((3, h))
    p0, p1, p2 = p.tolist()
    for i, (revolute, (w0, w1, w2), anchor) in enumerate(joint_axes):
        if revolute:  # z x (p - o): omega x p + v with v = o x z
            assert anchor is not None  # a revolute joint has a point on its axis
            r0, r1, r2 = p0 - anchor[0], p1 - anchor[1], p2 - anchor[2]
            dp[0, i], dp[1, i], dp[2, i] = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0
            omega[0, i], omega[1, i], omega[2, i] = w0, w1, w2
        else:
            dp[0, i], dp[1, i], dp[2, i] = w0, w1, w2
    return SinglePose(p, R_tool, dp, omega)


def _cross_cols(omega: np.ndarray, u: np.ndarray) -> np.ndarray:
    """omega_i x u for every column i of omega (3, h); u shape (3,)."""
    return np.stack([omega[1] * u[2] - omega[2] * u[1], omega[2] * u[0] - omega[0] * u[2],
                     omega[0] * u[1] - omega[1] * u[0]])


def _residuals(
    robot: Robot,
    beta_kin: np.ndarray,
    q: np.ndarray,
    target: _Target,
    tool: int,
    tau: np.ndarray | None,
    angle_scale_m: float,
    jacobian: bool,
):
    pose = single_pose(robot, beta_kin, q, tau, tool, jacobian=jacobian)
    p, Rq = pose.p, pose.R
    if target.kind == "P":
        r = p - target.p
    elif target.kind == "PZ":
        r = np.concatenate([p - target.p, angle_scale_m * (Rq[:, 2] - target.z)])
    else:
        r = np.concatenate([p - target.p, angle_scale_m * (Rq - target.R).T.ravel()])  # columns x, y, z
    if not jacobian:
        return r, None, pose
    cols = {"P": (), "PZ": (2,), "T": (0, 1, 2)}[target.kind]
    assert pose.dp_q is not None and pose.omega_q is not None  # jacobian=True
    if not cols:
        return r, pose.dp_q, pose
    blocks = [pose.dp_q] + [angle_scale_m * _cross_cols(pose.omega_q, Rq[:, c]) for c in cols]
    return r, np.concatenate(blocks), pose


def _errors(pose: SinglePose, target: _Target) -> tuple[float, float]:
    """Position error [m] and angle error [rad] of one modelled pose."""
    pos = float(np.linalg.norm(pose.p - target.p))
    if target.kind == "P":
        return pos, 0.0
    z = None if target.z is None else target.z[None]
    R = None if target.R is None else target.R[None]
    return pos, float(_angle_errors(pose.R[None], z, R)[0])


def _angle_errors(Rq: np.ndarray, z: np.ndarray | None, R: np.ndarray | None) -> np.ndarray:
    """Angle [rad] between modelled tool rotations (N, 3, 3) and targets: the z axis to ``z``
    (N, 3), the rotation of R^T Rq for ``R`` (N, 3, 3), or zeros for a position target."""
    if z is not None:
        zq = Rq[:, :, 2]
        return np.arctan2(np.linalg.norm(np.cross(zq, z), axis=1), np.sum(zq * z, axis=1))
    if R is not None:
        E = np.swapaxes(R, 1, 2) @ Rq
        vee = np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], axis=1)
        return np.arctan2(0.5 * np.linalg.norm(vee, axis=1), 0.5 * (np.trace(E, axis1=1, axis2=2) - 1.0))
    return np.zeros(Rq.shape[0])


def _bounded_lm(fun_jac, x0: np.ndarray, lo: np.ndarray, hi: np.ndarray, max_evaluations: int) -> np.ndarray:
    """Projected Levenberg-Marquardt on a small residual within box bounds.

    Steps solve (J^T J + lam D) dx = -J^T r with Marquardt's scaling D = diag(J^T J)
    (floored at 1e-12 of its largest entry, so joints the target does not see stay
    put) over the joints not held at a bound (a joint at a bound whose descent
    direction points out of the box keeps its value), are clipped into [lo, hi] and
    kept if they lower r^T r; lam shrinks by 3 on
    success and grows by 4 otherwise. It stops when the cost reaches 1e-30 [m^2],
    stops decreasing (relative 1e-15), lam exceeds 1e16, after max_evaluations, or
    when it stalls above 1e-24 [m^2]: less than a halving of the cost over 10
    evaluations (a local minimum with a residual is approached linearly; a solution,
    quadratically), leaving the evaluations to the next start.

    Args:
        fun_jac: q -> (r, dr/dq), shapes (m,), (m, h).
        x0: Start, shape (h,).
        lo, hi: Bounds, shape (h,).
        max_evaluations: Residual-and-Jacobian evaluations allowed.

    Returns:
        The last accepted point, shape (h,), within the bounds.
    """
    x = np.clip(np.asarray(x0, dtype=float), lo, hi)
    r, J = fun_jac(x)
    S = float(r @ r)
    lam = 1e-3
    S_check = S
    for evaluation in range(1, max_evaluations):
        if S <= 1e-30:
            break
        if evaluation % LM_STALL_WINDOW == 0:
            if S > 1e-24 and S > 0.5 * S_check:
                break
            S_check = S
        A = J.T @ J
        g = J.T @ r
        d = np.diag(A)
        D = np.maximum(d, 1e-12 * max(float(d.max()), 1e-300))
        # Joints held at a bound that the descent direction -g pushes against stay there.
        free = ~(((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0)))
        dx = np.zeros_like(x)
        if free.any():
            try:
                dx[free] = np.linalg.solve(A[np.ix_(free, free)] + lam * np.diag(D[free]), -g[free])
            except np.linalg.LinAlgError:
                lam *= 4.0
                continue
        x_new = np.clip(x + dx, lo, hi)
        r_new, J_new = fun_jac(x_new)
        S_new = float(r_new @ r_new)
        if S_new < S:
            done = S - S_new <= 1e-15 * S or np.all(x_new == x)
            x, r, J, S = x_new, r_new, J_new, S_new
            lam = max(lam / 3.0, 1e-12)
            if done:
                break
        else:
            lam *= 4.0
            if lam > 1e16:
                break
    return x


def ik_residuals(
    robot: Robot,
    beta_kin: np.ndarray,
    q: np.ndarray,
    target_p: np.ndarray,
    *,
    target_z: np.ndarray | None = None,
    target_R: np.ndarray | None = None,
    tool: int | str = 0,
    tau: np.ndarray | None = None,
    angle_scale_m: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """The IK residual and its exact Jacobian at one configuration.

    Args:
        robot: Robot description.
        beta_kin: Kinematic parameters, shape (n_kin,) (layout order without CT).
        q: Joint values, shape (h,) [rad or m].
        target_p: Target tool point in the base frame, shape (3,) [m].
        target_z: Target tool z axis, unit, shape (3,); or None.
        target_R: Target tool rotation R_base_tool, shape (3, 3); or None.
        tool: Tool index or name.
        tau: Joint torques, shape (h,) [N m or N]; None for the rigid model.
        angle_scale_m: Length multiplying the angle residuals [m].

    Returns:
        r: Residual, shape (3,), (6,) or (12,) for a P, PZ or T target:
            ``p(q) - target_p`` [m], then ``angle_scale_m`` times ``z(q) - target_z``
            or the columns of ``R(q) - target_R`` [m].
        J: dr/dq, shape (len(r), h).

    Raises:
        DataError, ParameterError: on malformed inputs.
    """
    h = robot.n_joints
    beta_kin = _check_beta(robot, beta_kin)
    q = _as_float_array(q, (h,), "q")
    tool = _tool_index(robot, tool)
    tau = None if tau is None else _as_float_array(tau, (h,), "tau")
    target = _make_target(target_p, target_z, target_R, None)
    r, J, _ = _residuals(robot, beta_kin, q, target, tool, tau, float(angle_scale_m), True)
    return r, J


def solve_ik(
    robot: Robot,
    beta_kin: np.ndarray,
    target_p: np.ndarray,
    *,
    target_z: np.ndarray | None = None,
    target_R: np.ndarray | None = None,
    tool: int | str = 0,
    tau: np.ndarray | None = None,
    q0: np.ndarray | None = None,
    n_starts: int = 8,
    rng: np.random.Generator | int | None = None,
    position_tol: float = 1e-9,
    angle_tol: float = 1e-9,
    angle_scale_m: float = 0.1,
    max_nfev: int | None = None,
    T_base_target_frame: np.ndarray | None = None,
    method: str = "trf",
    starts: np.ndarray | None = None,
) -> IKResult:
    """Joint values that bring a tool to a target pose on the calibrated model.

    Args:
        robot: Robot description (joint kinds and limits, tools).
        beta_kin: Kinematic parameters in layout order without the CT entries (DH/EDH
            per joint, then C), shape (n_kin,) [m, rad, rad/(N m)].
        target_p: Target tool point, shape (3,) [m], in the base frame (or in the
            frame of ``T_base_target_frame``).
        target_z: Target tool z axis, unit vector, shape (3,): a "position + tool axis"
            target. Exclusive with target_R.
        target_R: Target tool rotation R_base_tool, shape (3, 3): a "full pose" target.
        tool: Tool index (or name) in ``robot.tools``.
        tau: Joint torques, shape (h,) [N m or N], applied through the compliance model;
            None for the rigid model.
        q0: First start, shape (h,) [rad or m]; clipped into the joint limits.
        n_starts: Maximum number of starts, q0 included (>= 1).
        rng: Generator (or seed) of the random starts; None means
            ``np.random.default_rng(0)``, so results are deterministic.
        position_tol: Success tolerance on the position error [m].
        angle_tol: Success tolerance on the angle error [rad] (unused for "P").
        angle_scale_m: Length multiplying angle residuals so both matter [m].
        max_nfev: Function-evaluation limit per start; None for scipy's default.
        T_base_target_frame: Optional transform, shape (4, 4), mapping the frame the
            targets are given in to the base frame.
        method: "trf" (default): scipy's bounded trust-region reflective solver, the
            reference; "lm": :func:`_bounded_lm`, a projected Levenberg-Marquardt on
            the same residual, several times faster per start (no scipy per-iteration
            machinery) but more often stuck in a local minimum; "lm+trf": LM, and trf
            from the same start when LM fails there (about as often successful as trf,
            nearly as fast as LM); "lm-first": LM from every start, and trf once, from
            the best LM end, when none meets the tolerances (a target no start reaches
            costs one trf run instead of one per start). All are deterministic; they may
            land on different points of a redundant solution set.
        starts: Further starts, shape (K, h), tried after q0 (and q0 a turn inward)
            and before random ones, within the ``n_starts`` budget; clipped into the limits.

    Returns:
        The first start that meets both tolerances, else the best one
        (``success=False``). Unreachable targets do not raise.

    Raises:
        DataError: malformed target, q0 or tau (shape, non-finite, non-unit target_z,
            non-rotation target_R, both target_z and target_R).
        ParameterError: wrong beta_kin length, unknown tool, bad solver settings.
    """
    h = robot.n_joints
    beta_kin = _check_beta(robot, beta_kin)
    target = _make_target(target_p, target_z, target_R, T_base_target_frame)
    tool = _tool_index(robot, tool)
    tau = None if tau is None else _as_float_array(tau, (h,), "tau")
    limits = robot.joint_limits
    lo, hi = limits[:, 0], limits[:, 1]
    if q0 is not None:
        q0 = np.clip(_as_float_array(q0, (h,), "q0"), lo, hi)
    if isinstance(n_starts, (bool, np.bool_)) or not isinstance(n_starts, (int, np.integer)) or n_starts < 1:
        raise ParameterError(f"n_starts: expected a positive integer, got {n_starts!r}")
    more = []
    if starts is not None:
        try:
            arr = np.asarray(starts, dtype=float)
        except (TypeError, ValueError):
            raise DataError(f"starts: expected numbers of shape (K, {h}), got {starts!r}") from None
        if arr.ndim != 2 or arr.shape[1] != h:
            raise DataError(f"starts: expected shape (K, {h}), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise DataError("starts: expected finite values")
        more = list(np.clip(arr, lo, hi))
    for name, val in (("position_tol", position_tol), ("angle_tol", angle_tol), ("angle_scale_m", angle_scale_m)):
        if not (np.isfinite(val) and val > 0):
            raise ParameterError(f"{name}: expected a positive number, got {val!r}")
    if max_nfev is not None and (not isinstance(max_nfev, (int, np.integer)) or max_nfev < 1):
        raise ParameterError(f"max_nfev: expected a positive integer or None, got {max_nfev!r}")
    if method not in IK_METHODS:
        raise ParameterError(f"method: expected one of {', '.join(IK_METHODS)}, got {method!r}")
    rng = np.random.default_rng(0 if rng is None else rng)
    L = float(angle_scale_m)

    # least_squares asks for r and J at the same x in turn; evaluate the FK once.
    cache: dict = {}

    def evaluate(q):
        key = q.tobytes()
        if cache.get("key") != key:
            r, J, _ = _residuals(robot, beta_kin, q, target, tool, tau, L, True)
            cache.update(key=key, r=r, J=J)
        return cache

    def _meets(q):
        _, _, pose = _residuals(robot, beta_kin, np.clip(q, lo, hi), target, tool, tau, L, False)
        pos_err, ang_err = _errors(pose, target)
        return pos_err <= position_tol and ang_err <= angle_tol

    def trf(x0: np.ndarray) -> np.ndarray:
        return least_squares(
            lambda q: evaluate(q)["r"],
            x0,
            jac=lambda q: evaluate(q)["J"],
            bounds=(lo, hi),
            method="trf",
            x_scale=1.0,
            ftol=1e-15,
            xtol=1e-15,
            gtol=1e-15,
            max_nfev=max_nfev,
        ).x

    best: tuple[float, np.ndarray, bool, float, float] | None = None

    def score(q: np.ndarray) -> bool:
        nonlocal best
        q = np.clip(q, lo, hi)
        _, _, pose = _residuals(robot, beta_kin, q, target, tool, tau, L, False)
        pos_err, ang_err = _errors(pose, target)
        ok = pos_err <= position_tol and ang_err <= angle_tol
        cost = pos_err**2 + (L * ang_err) ** 2
        if best is None or ok or cost < best[0]:
            best = (cost, q, ok, pos_err, ang_err)
        return ok

    # q0, then q0 with its joints at a limit a turn inward (the same pose: a correction past the
    # limit is reachable there), then the further starts, then random starts.
    given = [] if q0 is None else [q0] + ([] if (turned := _turned_inward(robot, q0, lo, hi)) is None else [turned])
    given += more
    start = 0
    for start in range(n_starts):
        x0 = given[start] if start < len(given) else rng.uniform(lo, hi)
        q = None
        if method != "trf":
            q = _bounded_lm(lambda q: _residuals(robot, beta_kin, q, target, tool, tau, L, True)[:2], x0, lo, hi,
                            LM_MAX_EVALUATIONS if max_nfev is None else max_nfev)
            if method == "lm+trf" and not _meets(q):
                q = None  # this start failed with LM: scipy's trf from the same start
        if score(trf(x0) if q is None else q):
            break
    assert best is not None  # n_starts >= 1 (checked above)
    if method == "lm-first" and not best[2]:
        score(trf(best[1]))  # no start reached it with LM: trf once, from the closest LM end
    _, q, ok, pos_err, ang_err = best
    q = q.copy()
    q.flags.writeable = False
    return IKResult(q=q, success=bool(ok), position_error_m=pos_err, angle_error_rad=ang_err, starts_tried=start + 1)


TURN_MARGIN_RAD = 0.5
"""A revolute joint this close to a limit is also started a turn inward (:func:`solve_ik`)."""


def _turned_inward(robot: Robot, q: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
    """q with every revolute joint within :data:`TURN_MARGIN_RAD` of a limit moved 2 pi inward
    where that stays within the limits (the same pose), or None when no joint moves."""
    out = q.copy()
    for j, joint in enumerate(robot.joints):
        if joint.kind != "revolute":
            continue
        if q[j] - lo[j] < TURN_MARGIN_RAD and q[j] + 2 * np.pi <= hi[j]:
            out[j] = q[j] + 2 * np.pi
        elif hi[j] - q[j] < TURN_MARGIN_RAD and q[j] - 2 * np.pi >= lo[j]:
            out[j] = q[j] - 2 * np.pi
    return None if np.array_equal(out, q) else out


BATCH_NEWTON_STEPS = 8
"""Damped Gauss-Newton steps of :func:`solve_ik_many`'s batched first pass from the given starts."""


def _batch_newton(robot: Robot, beta_kin: np.ndarray, p: np.ndarray, z: np.ndarray | None, R: np.ndarray | None,
                  tool: np.ndarray, tau: np.ndarray | None, q0: np.ndarray, options: dict) -> tuple[np.ndarray, ...]:
    """Gauss-Newton from every target's own start at once (the same residual as :func:`solve_ik`).

    Near the start (a compensation: a few mrad) it converges in 2-4 steps; a target it does
    not bring within the tolerances, or whose step leaves the joint limits, is left to
    :func:`solve_ik`.

    Args:
        p, z, R: Validated targets: points (N, 3), unit z axes (N, 3) or None, rotations
            (N, 3, 3) or None (at most one of z and R).
        tool: Tool index per target, shape (N,). tau: (N, h) or None. q0: starts within the limits, (N, h).
        options: solve_ik's keyword options (tolerances, angle scale).

    Returns:
        q (N, h), success (N,), position error (N,) [m], angle error (N,) [rad].
    """
    L = float(options.get("angle_scale_m", 0.1))
    pos_tol, ang_tol = float(options.get("position_tol", 1e-9)), float(options.get("angle_tol", 1e-9))
    lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
    q = q0.copy()
    N, h = q.shape
    inside = np.ones(N, dtype=bool)
    for step in range(BATCH_NEWTON_STEPS + 1):
        poses = tool_poses(robot, beta_kin, q, tau, tool, joint_twists=step < BATCH_NEWTON_STEPS)
        Rq = poses.R
        pos = np.linalg.norm(poses.p - p, axis=1)
        ang = _angle_errors(Rq, z, R)
        ok = inside & (pos <= pos_tol) & (ang <= ang_tol)
        if step == BATCH_NEWTON_STEPS or ok.all():
            break
        assert poses.omega_q is not None and poses.v_q is not None
        r = [poses.p - p]
        J = [poses.point_derivative(poses.omega_q, poses.v_q)]  # (N, 3, h)
        for c in () if z is None and R is None else (2,) if R is None else (0, 1, 2):
            target_c = z if R is None else R[:, :, c]
            r.append(L * (Rq[:, :, c] - target_c))
            J.append(L * cross(poses.omega_q, Rq[:, :, c][:, :, None]))
        res, Jac = np.concatenate(r, axis=1), np.concatenate(J, axis=1)  # (N, m), (N, m, h)
        A = np.swapaxes(Jac, 1, 2) @ Jac
        d = np.diagonal(A, axis1=1, axis2=2)
        # Damping proportional to the identity: a redundant target (P on 4 joints) takes the
        # minimum-norm step. Proportional to diag(J^T J) it made a joint with a short lever cheap
        # to move (a SCARA's q4 by 0.085 rad where 0.019 rad reach the point: audit F).
        A = A + 1e-9 * np.max(d, axis=1)[:, None, None] * np.eye(h)
        g = np.einsum("nmh,nm->nh", Jac, res)
        try:
            dq = np.linalg.solve(A, -g[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:  # a singular row: every row to solve_ik
            return q0, np.zeros(N, dtype=bool), pos, ang
        # A row that has converged stays where it is: moving it on while others converge made a
        # target's result depend on the targets beside it (the review).
        q_new = q + dq
        active = ~ok
        inside &= ~active | np.all((q_new >= lo) & (q_new <= hi), axis=1)
        q = np.where(active[:, None], np.clip(q_new, lo, hi), q)
    return q, ok, pos, ang


def _batch_targets(
    robot: Robot, targets_p, targets_z, targets_R, tool, tau, q0, N: int
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray, np.ndarray | None, np.ndarray] | None:
    """The targets as arrays for :func:`_batch_newton`, or None when any would need
    :func:`solve_ik`'s validation (its messages name the problem) or has no start."""
    h = robot.n_joints
    try:
        p = np.asarray(targets_p, dtype=float)
        q = np.broadcast_to(np.asarray(q0, dtype=float), (N, h)).copy()
        z = None if targets_z is None else np.broadcast_to(np.asarray(targets_z, dtype=float), (N, 3))
        R = None if targets_R is None else np.broadcast_to(np.asarray(targets_R, dtype=float), (N, 3, 3))
        tools = np.broadcast_to(np.asarray(tool), (N,))
        taus = None if tau is None else np.broadcast_to(np.asarray(tau, dtype=float), (N, h))
    except (TypeError, ValueError):
        return None
    if (p.shape != (N, 3) or (z is not None and R is not None) or tools.dtype.kind not in "iu"
            or not np.all((tools >= 0) & (tools < len(robot.tools)))):
        return None
    arrays = [p, q] + [a for a in (z, R, taus) if a is not None]
    if not all(np.all(np.isfinite(a)) for a in arrays):
        return None
    if z is not None:
        norm = np.linalg.norm(z, axis=1)
        if np.any(np.abs(norm - 1.0) > UNIT_TOL):
            return None
        z = z / norm[:, None]
    if R is not None:
        R, dev, det = _nearest_rotations(R)  # as solve_ik takes them
        if np.any(dev > UNIT_TOL) or np.any(det <= 0):
            return None
    lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
    return p, z, R, tools.astype(int), taus, np.clip(q, lo, hi)


SEED_SAMPLES = 2048
"""Random joint vectors whose poses seed the targets (:class:`_SampledStarts`)."""
SEED_CHUNK = 4096
"""Targets whose distances to the samples are computed at once (4096 x 2048 doubles: 67 MB)."""


class _SampledStarts:
    """Starts for targets without one: the nearest of :data:`SEED_SAMPLES` random joint vectors.

    Nearest in the residual :func:`solve_ik` minimizes, ``|p - p_t|^2 + L^2 sum_c |R_c - R_t,c|^2``
    over the columns the target gives (none, z, or all three), with the rigid model: a start
    in the target's basin instead of a uniform draw (Cartesian targets with 8 uniform starts
    missed one of ten full poses of a 6-joint arm that 32 reached). The samples' poses are
    computed once per tool; :meth:`nearest` takes any rows (the first start of every target for
    the batched pass, the further ones only for the targets it misses).
    """

    def __init__(self, robot: Robot, beta_kin: np.ndarray, rng: np.random.Generator, L: float):
        lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
        self.robot, self.beta_kin, self.L = robot, beta_kin, L
        self.samples = rng.uniform(lo, hi, (SEED_SAMPLES, robot.n_joints))
        self._poses: dict[int, ToolPoses] = {}

    def _poses_of(self, tool: int) -> ToolPoses:
        if tool not in self._poses:
            self._poses[tool] = tool_poses(self.robot, self.beta_kin, self.samples, None,
                                           np.full(SEED_SAMPLES, tool), joint_twists=False)
        return self._poses[tool]

    def nearest(self, p: np.ndarray, z: np.ndarray | None, R: np.ndarray | None, tool: np.ndarray,
                k: int) -> np.ndarray:
        """The k nearest samples of each target, nearest first, shape (n, k, h)."""
        best = np.zeros((p.shape[0], k), dtype=int)
        for t in np.unique(tool):
            poses = self._poses_of(int(t))
            of_tool = np.flatnonzero(tool == t)
            for rows in np.array_split(of_tool, -(-of_tool.size // SEED_CHUNK)):  # (chunk, samples) at a time
                # Squared distances by expansion, |a - b|^2 = |a|^2 + |b|^2 - 2 a.b.
                cols = [(p[rows], poses.p, 1.0)]
                if z is not None:
                    cols.append((z[rows], poses.R[:, :, 2], self.L))
                elif R is not None:
                    cols += [(R[rows][:, :, c], poses.R[:, :, c], self.L) for c in range(3)]
                cost = sum(w**2 * (np.sum(a**2, axis=1)[:, None] + np.sum(b**2, axis=1)[None] - 2.0 * a @ b.T)
                           for a, b, w in cols)
                nearest = np.argpartition(cost, k - 1, axis=1)[:, :k]
                order = np.argsort(np.take_along_axis(cost, nearest, axis=1), axis=1, kind="stable")
                best[rows] = np.take_along_axis(nearest, order, axis=1)
        return self.samples[best]


def solve_ik_many(
    robot: Robot,
    beta_kin: np.ndarray,
    targets_p: np.ndarray,
    targets_z: np.ndarray | None = None,
    targets_R: np.ndarray | None = None,
    *,
    tool=0,
    tau: np.ndarray | None = None,
    q0: np.ndarray | None = None,
    rng: np.random.Generator | int | None = None,
    **options,
) -> tuple[IKResult, ...]:
    """:func:`solve_ik` for N targets (one shared random generator).

    With a start ``q0`` for the targets (a compensation's nominal joints), one batched
    Gauss-Newton pass from the starts (:func:`_batch_newton`) comes first, and only the
    targets it does not reach go to :func:`solve_ik` in turn: 2,000 targets 4.4 -> 1.2 s.
    Without ``q0`` (Cartesian targets), each target's first start is the nearest of
    :data:`SEED_SAMPLES` random joint vectors (:class:`_SampledStarts`), and the same pass
    runs from those. A target the pass misses goes on, after its own start, from the next
    nearest samples (joint targets too: a correction past a joint limit lies on another branch).

    Args:
        robot, beta_kin: As for :func:`solve_ik`.
        targets_p: Target tool points, shape (N, 3) [m].
        targets_z: Target tool z axes, shape (N, 3) or (3,) for all; or None.
        targets_R: Target tool rotations, shape (N, 3, 3) or (3, 3) for all; or None.
        tool: One tool index / name for all targets, or indices of shape (N,).
        tau: Joint torques, shape (h,) for all targets or (N, h); or None.
        q0: First start, shape (h,) for all targets or (N, h); or None: sampled starts.
        rng: Generator (or seed) for all random starts; None means seed 0. Each target draws
            its starts from its own stream (seeded by one draw of ``rng`` and the target's own
            values), so its result does not depend on the other targets or its place among them.
        **options: Further keyword arguments of :func:`solve_ik`.

    Returns:
        One :class:`IKResult` per target, in order.

    Raises:
        DataError, ParameterError: as :func:`solve_ik`, or arrays of mismatched N.
    """
    targets_p = np.asarray(targets_p, dtype=float)
    if targets_p.ndim != 2 or targets_p.shape[1] != 3:
        raise DataError(f"targets_p: expected shape (N, 3), got {targets_p.shape}")
    N, h = targets_p.shape[0], robot.n_joints

    def per_target(value, shape, name):
        if value is None:
            return [None] * N
        arr = np.asarray(value)
        if arr.shape == shape:
            return [arr] * N
        if arr.shape == (N, *shape):
            return list(arr)
        alternative = f" or {shape}" if shape else ""
        raise DataError(f"{name}: expected shape {(N, *shape)}{alternative}, got {arr.shape}")

    zs = per_target(targets_z, (3,), "targets_z")
    Rs = per_target(targets_R, (3, 3), "targets_R")
    tools = [tool] * N if np.ndim(tool) == 0 else per_target(tool, (), "tool")
    # Names resolved once: a tool given by name had no batched pass and no sampled starts (the review).
    tools = [_tool_index(robot, t.item() if isinstance(t, np.ndarray) else t) for t in tools]
    taus = per_target(tau, (h,), "tau")
    q0s = per_target(q0, (h,), "q0")
    if "starts" in options:
        raise ParameterError("starts: solve_ik's option; solve_ik_many chooses each target's further starts")
    rng = np.random.default_rng(0 if rng is None else rng)

    def own_stream(k: int) -> np.random.Generator:
        """Target k's random starts, keyed by the target itself: a row's result was a function of
        how much of one shared stream the rows before it used (row 607 of 3,000 failed, alone it
        was reached: audit K)."""
        parts = [targets_p[k], zs[k], Rs[k], taus[k], q0s[k]]
        try:
            key = zlib.crc32(np.concatenate([np.ravel(np.asarray(x, dtype=float)) for x in parts if x is not None])
                             .tobytes())
        except (TypeError, ValueError):  # not numbers: solve_ik's validation names the problem
            key = 0
        return np.random.default_rng([root, key, tools[k]])

    done: dict[int, IKResult] = {}
    batch = None
    if "T_base_target_frame" not in options:
        batch = _batch_targets(robot, targets_p, targets_z, targets_R, np.array(tools), tau,
                               np.zeros(h) if q0 is None else q0, N)
    more: list[np.ndarray | None] = [None] * N  # further starts per target (Cartesian targets)
    seeds = None
    checked = _check_beta(robot, beta_kin)
    if batch is not None and q0 is None:  # Cartesian targets: each its nearest sampled start first
        seeds = _SampledStarts(robot, checked, rng, float(options.get("angle_scale_m", 0.1)))
        first = seeds.nearest(batch[0], batch[1], batch[2], batch[3], 1)[:, 0]
        batch = (*batch[:5], first)
        q0s = list(first)
    root = int(rng.integers(2**63))  # after the samples (what the sampled starts were measured with)
    if batch is not None:  # every start at once first; what that does not reach goes to solve_ik
        q, ok, pos, ang = _batch_newton(robot, checked, *batch, options)
        for k in np.flatnonzero(ok):
            qk = q[k].copy()
            qk.flags.writeable = False
            done[int(k)] = IKResult(q=qk, success=True, position_error_m=float(pos[k]), angle_error_rad=float(ang[k]),
                                    starts_tried=1)
        missed = np.flatnonzero(~ok)
        if missed.size:  # their further starts: the nearest samples (after a joint target's own start)
            if seeds is None:  # joint targets: a correction past a joint limit has a solution on another
                # branch, which uniform starts missed (3 of 200 rows of a 6-joint arm: audit K)
                seeds = _SampledStarts(robot, checked, rng, float(options.get("angle_scale_m", 0.1)))
            n_starts = options.get("n_starts", 8)
            ok_count = isinstance(n_starts, (int, np.integer)) and n_starts >= 1
            n_near = int(min(n_starts, SEED_SAMPLES)) if ok_count else 1
            p, z, R, tool_of = batch[0], batch[1], batch[2], batch[3]
            near = seeds.nearest(p[missed], None if z is None else z[missed], None if R is None else R[missed],
                                 tool_of[missed], n_near)
            for i, k in enumerate(missed):
                more[k] = near[i, 1:] if q0 is None else near[i]
    return tuple(
        done[k] if k in done else solve_ik(
            robot,
            beta_kin,
            targets_p[k],
            target_z=zs[k],
            target_R=Rs[k],
            tool=tools[k],
            tau=taus[k],
            q0=q0s[k],
            rng=own_stream(k),
            starts=more[k],
            **options,
        )
        for k in range(N)
    )
