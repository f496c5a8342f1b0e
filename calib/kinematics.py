"""Forward kinematics of a DH / extended-DH chain with joint compliance, batched over poses.

Link transform (thesis 5.7, 5.10, 5.12, 5.18)::

    T_{i-1,i} = Q_i(q_i, tau_i) Tz(d_i) Rz(theta_i) Tx(a_i) Rx(alpha_i) [Ty(b_h) Ry(beta_h)]
    Q_i = Rz(q_i + C_i tau_i)  (revolute)   or   Tz(q_i)  (prismatic)

A joint before the last may have Hayati's ``Ry(beta_i)`` after ``Rx(alpha_i)``, without the
translation (docs/parallel-tilt.md).

Every parameter and joint variable enters through one elementary screw motion, so its
exact derivative is a twist in the base frame: a unit rotation about an axis through a
point, or a unit translation along an axis. We return twists ``(omega, v)`` such that a
base-frame point p moves with ``dp = omega x p + v`` and a direction u with
``du = omega x u``. See docs/jacobians.md for the derivation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from calib.errors import DataError, ParameterError
from calib.robot import Robot, Tool


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product along axis 1 of broadcastable arrays shaped (N, 3, ...)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[:, 0] = a1 * b2 - a2 * b1
    out[:, 1] = a2 * b0 - a0 * b2
    out[:, 2] = a0 * b1 - a1 * b0
    return out


def cross0(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product along axis 0 of broadcastable component-major arrays (3, ...).

    Component-major arrays keep each coordinate contiguous over poses, which makes the
    hot loops several times faster than (N, 3) rows for a few hundred poses.
    """
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@dataclass(frozen=True)
class ToolPoses:
    """Tool frames of N poses in the robot base frame, with optional derivatives.

    Attributes:
        p: Tool point T_base_tool translation, shape (N, 3) [m].
        R: Tool rotation, shape (N, 3, 3).
        omega_c: Rotation part of each kinematic parameter's twist, component-major,
            shape (3, n_kin, N), in layout order (DH/EDH per joint, then C); a tool
            axis u moves with du = omega x u. None unless requested.
        dp_c: Derivative of the tool point by each kinematic parameter,
            component-major, shape (3, n_kin, N). None unless requested.
        omega_q, v_q: Joint-variable twists, shape (N, 3, h): dp = omega x p + v,
            du = omega x u. The twist of a torque tau_i is C_i times that of q_i.
            None unless requested.
        frame_y, frame_o: y axis and origin of the requested DH frames i (after joint i's
            A_i, before an extended last link's b and beta), component-major, shape
            (3, k, N) [-, m] for k frames. None unless requested.
    """

    p: np.ndarray
    R: np.ndarray
    omega_c: np.ndarray | None = None
    dp_c: np.ndarray | None = None
    omega_q: np.ndarray | None = None
    v_q: np.ndarray | None = None
    frame_y: np.ndarray | None = None
    frame_o: np.ndarray | None = None

    def point_derivative(self, omega: np.ndarray, v: np.ndarray) -> np.ndarray:
        """dp for each twist column: omega x p + v, shapes (N, 3, k)."""
        return cross(omega, self.p[:, :, None]) + v


def _check_inputs(robot: Robot, beta_kin: np.ndarray, q: np.ndarray, tau: np.ndarray | None, tool: np.ndarray) -> None:
    """Raise if the arguments of tool_poses do not fit the robot (a few array checks a call)."""
    structure = robot.structure
    n_kin = structure.n_dh + structure.compliance_columns.size
    if np.shape(beta_kin) != (n_kin,):
        raise ParameterError(f"beta_kin must hold the {n_kin} kinematic parameters of {robot.name!r} "
                             f"(DH/EDH, then C, layout order), got shape {np.shape(beta_kin)}")
    shape = np.shape(q)
    if len(shape) != 2 or shape[1] != robot.n_joints:
        raise DataError(f"q must have shape (N, {robot.n_joints}), one row of joint values per pose, got {shape}")
    if tau is not None and np.shape(tau) != shape:
        raise DataError(f"tau must have the shape of q {shape}, got {np.shape(tau)}")
    tool = np.asarray(tool)
    whole = tool.dtype.kind in "iu" or (tool.dtype.kind == "f" and bool(np.all(tool == np.round(tool))))
    if tool.shape != (shape[0],) or not whole:
        raise DataError(f"tool must be {shape[0]} whole tool indices, one per pose (got shape {tool.shape}, "
                        f"dtype {tool.dtype})")
    if tool.size and (tool.min() < 0 or tool.max() >= len(robot.tools)):
        raise DataError(f"tool indices must lie in 0..{len(robot.tools) - 1} (the tools of {robot.name!r}), "
                        f"got {int(tool.min())}..{int(tool.max())}")


def tool_poses(
    robot: Robot,
    beta_kin: np.ndarray,
    q: np.ndarray,
    tau: np.ndarray | None,
    tool: np.ndarray,
    *,
    parameter_twists: bool = False,
    axis_twists: bool = True,
    joint_twists: bool = False,
    frames: tuple[int, ...] = (),
) -> ToolPoses:
    """Tool poses T_base_tool of N configurations (thesis 5.11 and the tool transform).

    Args:
        robot: Robot description (joint kinds, extended last link, tools).
        beta_kin: Kinematic parameters in layout order (DH/EDH per joint, then C),
            shape (n_kin,) [m, rad, rad/(N m)].
        q: Encoder joint values, shape (N, h) [rad or m].
        tau: Joint torques, shape (N, h) [N m or N]; None for a rigid model.
        tool: Tool index of every pose, shape (N,).
        parameter_twists: Also return the derivatives by every kinematic parameter.
        axis_twists: With parameter_twists, also their rotations ``omega_c`` (what tool
            axes need; a P-type model can skip them).
        joint_twists: Also return the twists of every joint variable.
        frames: DH frames i (1-based) whose y axis and origin to return too (``frame_y``,
            ``frame_o``, in this order).

    Returns:
        The tool poses in the base frame.

    Raises:
        ParameterError: beta_kin is not one value per kinematic parameter.
        DataError: q, tau or tool do not fit the robot or each other (shapes, tool
            indices that are not whole numbers in range).
    """
    _check_inputs(robot, beta_kin, q, tau, tool)
    qT = np.ascontiguousarray(np.asarray(q, dtype=float).T)  # (h, N)
    tauT = None if tau is None else np.ascontiguousarray(np.asarray(tau, dtype=float).T)
    h, N = qT.shape
    # Frame axes and origin, component-major (3, N). The axes live in two complex
    # arrays, w = x + i y and v = y + i z (v.real is refreshed before each use): a
    # rotation about z multiplies w by exp(-i angle), one about x multiplies v by
    # exp(-i alpha). That is c x + s y and c y - s x (ca y + sa z, ca z - sa y) with
    # the same products and sums as the real form, in a third of the numpy calls.
    w = np.zeros((3, N), complex)
    v = np.zeros((3, N), complex)
    w.real[0] = w.imag[1] = v.imag[2] = 1.0
    x, z = w.real, v.imag  # views: always the current x and z
    n_kin = beta_kin.shape[0]
    b_kin = np.asarray(beta_kin, dtype=float).tolist()  # Python floats, read once
    structure = robot.structure
    if parameter_twists:
        W = np.empty((3, structure.n_rotations, N))  # axis of every rotation column
        anchor = np.empty((3, structure.n_rotations, N))  # a point on that axis
    if joint_twists:
        omega_q = np.zeros((3, h, N))
        v_q = np.zeros((3, h, N))
    if frames:
        slot = {f - 1: k for k, f in enumerate(frames)}  # joint index -> column of frame_y / frame_o
        frame_y = np.empty((3, len(frames), N))
        frame_o = np.empty((3, len(frames), N))
    # Every joint's rotation about z_{i-1} at once: q_i + theta_i (+ C_i tau_i), shape (h, N).
    beta_arr = np.asarray(beta_kin, dtype=float)
    angles = (qT if structure.all_revolute else np.where(structure.revolute[:, None], qT, 0.0)) + beta_arr[
        structure.theta_columns, None
    ]
    cj = structure.compliant_joints
    if tauT is not None and cj.size:
        angles[cj] += beta_arr[structure.compliance_columns, None] * tauT[cj]
    turns = np.exp(-1j * angles)
    o = np.zeros((3, N))
    k = j = 0
    for i, joint in enumerate(robot.joints):
        d, a, alpha = b_kin[k], b_kin[k + 2], b_kin[k + 3]
        o = o + (d * z if joint.kind == "revolute" else (qT[i] + d) * z)
        w *= turns[i]
        # d: translation along z_{i-1}; theta (and a revolute q): rotation about z_{i-1}
        # through o_{i-1} -- or any point of that axis, such as the shifted origin o.
        if parameter_twists:
            W[:, j] = z
            anchor[:, j] = o
        if joint_twists:
            if joint.kind == "revolute":
                omega_q[:, i] = z
                v_q[:, i] = cross0(o, z)
            else:
                v_q[:, i] = z
        o = o + a * x  # a: translation along x_i
        if parameter_twists:
            W[:, j + 1] = x  # alpha: rotation about x_i through o_i
            anchor[:, j + 1] = o
        j += 2
        v.real = w.imag
        v *= complex(math.cos(alpha), -math.sin(alpha))
        w.imag = v.real
        k += 4
        if frames and i in slot:
            frame_y[:, slot[i]] = w.imag
            frame_o[:, slot[i]] = o
        if joint.beta is not None:  # extended last link (b, beta) or Hayati's beta alone
            if joint.extended:
                o = o + b_kin[k] * v.real  # b: translation along y
                k += 1
            if parameter_twists:
                W[:, j] = v.real  # beta: rotation about y through the (shifted) frame origin
                anchor[:, j] = o
            j += 1
            cb, sb = math.cos(b_kin[k]), math.sin(b_kin[k])
            x_new = cb * x - sb * z
            z[...] = sb * x + cb * z
            x[...] = x_new
            k += 1
    R = np.stack([x.T, w.imag.T, z.T], axis=2)  # (N, 3, 3)
    if structure.single_tool:  # its offset as Python floats
        t0, t1, t2 = structure.tool_offsets[0].tolist()
    else:
        t0, t1, t2 = structure.tool_offsets[np.asarray(tool, dtype=int)].T
    p_c = x * t0 + w.imag * t1 + z * t2 + o  # tool point, component-major (3, N)
    p_tool = p_c.T
    R_tool = R if structure.tool_rotations_identity else R @ robot.tool_transforms[np.asarray(tool, dtype=int), :3, :3]
    omega: np.ndarray | None = None
    if parameter_twists:
        rot_cols = structure.rotation_columns
        dp = np.empty((3, n_kin, N))  # every column is written below (C columns zeroed if tau is None)
        dp[:, rot_cols] = cross0(W, p_c[:, None, :] - anchor)
        # d, a, b: a unit translation along the axis of the rotation after it (a Hayati beta has none)
        if structure.all_translated:
            dp[:, rot_cols - 1] = W
        else:
            dp[:, rot_cols[structure.translated] - 1] = W[:, structure.translated]
        if axis_twists:
            omega = np.zeros((3, n_kin, N))
            omega[:, rot_cols] = W
        c_cols = structure.compliance_columns
        if tauT is not None:  # a C_i column is tau_i times theta_i's
            dp[:, c_cols] = dp[:, structure.theta_columns[cj]] * tauT[cj]
            if omega is not None:
                omega[:, c_cols] = omega[:, structure.theta_columns[cj]] * tauT[cj]
        else:  # no torque: compliance moves nothing
            dp[:, c_cols] = 0.0
        dp[:, k + cj.size :] = 0.0  # columns no joint claims (none for a valid robot)
    return ToolPoses(
        p=p_tool,
        R=R_tool,
        omega_c=omega,
        dp_c=dp if parameter_twists else None,
        omega_q=np.transpose(omega_q, (2, 0, 1)) if joint_twists else None,
        v_q=np.transpose(v_q, (2, 0, 1)) if joint_twists else None,
        frame_y=frame_y if frames else None,
        frame_o=frame_o if frames else None,
    )


def flange_transforms(robot: Robot, beta_kin: np.ndarray, q: np.ndarray, tau: np.ndarray | None = None) -> np.ndarray:
    """T_base_flange of N configurations, shape (N, 4, 4)."""
    q = np.asarray(q, dtype=float)
    flange_robot = replace(robot, tools=(Tool("flange", np.eye(4)),))
    poses = tool_poses(flange_robot, beta_kin, q, tau, np.zeros(q.shape[0], dtype=int))
    T = np.broadcast_to(np.eye(4), (q.shape[0], 4, 4)).copy()
    T[:, :3, :3] = poses.R
    T[:, :3, 3] = poses.p
    return T
