"""Forward kinematics of a DH / extended-DH chain with joint compliance, batched over poses.

Link transform (thesis 5.7, 5.10, 5.12, 5.18)::

    T_{i-1,i} = Q_i(q_i, tau_i) Tz(d_i) Rz(theta_i) Tx(a_i) Rx(alpha_i) [Ty(b_h) Ry(beta_h)]
    Q_i = Rz(q_i + C_i tau_i)  (revolute)   or   Tz(q_i)  (prismatic)

Every parameter and joint variable enters through one elementary screw motion, so its
exact derivative is a twist in the base frame: a unit rotation about an axis through a
point, or a unit translation along an axis. We return twists ``(omega, v)`` such that a
base-frame point p moves with ``dp = omega x p + v`` and a direction u with
``du = omega x u``. See docs/jacobians.md for the derivation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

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
    """

    p: np.ndarray
    R: np.ndarray
    omega_c: np.ndarray | None = None
    dp_c: np.ndarray | None = None
    omega_q: np.ndarray | None = None
    v_q: np.ndarray | None = None

    def point_derivative(self, omega: np.ndarray, v: np.ndarray) -> np.ndarray:
        """dp for each twist column: omega x p + v, shapes (N, 3, k)."""
        return cross(omega, self.p[:, :, None]) + v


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

    Returns:
        The tool poses in the base frame.
    """
    qT = np.ascontiguousarray(np.asarray(q, dtype=float).T)  # (h, N)
    tauT = None if tau is None else np.ascontiguousarray(np.asarray(tau, dtype=float).T)
    h, N = qT.shape
    # Frame axes and origin, component-major (3, N).
    x = np.zeros((3, N))
    y = np.zeros((3, N))
    z = np.zeros((3, N))
    x[0] = y[1] = z[2] = 1.0
    o = np.zeros((3, N))
    n_kin = beta_kin.shape[0]
    b_kin = np.asarray(beta_kin, dtype=float).tolist()  # Python floats, read once
    if parameter_twists:
        dp = np.empty((3, n_kin, N))  # every column is written below (C columns zeroed if tau is None)
        rot_cols, axes, anchors = [], [], []  # rotation columns, their axes, a point on each axis
    if joint_twists:
        omega_q = np.zeros((3, h, N))
        v_q = np.zeros((3, h, N))
    comp_cols = []  # (column of C_i, column of theta_i, joint index)
    k = 0
    c_col = sum(6 if j.extended else 4 for j in robot.joints)
    for i, joint in enumerate(robot.joints):
        d, theta, a, alpha = b_kin[k : k + 4]
        if joint.kind == "revolute":
            angle = qT[i] + theta
            if joint.compliance:
                if tauT is not None:
                    angle = angle + b_kin[c_col] * tauT[i]
                comp_cols.append((c_col, k + 1, i))
                c_col += 1
            o = o + d * z
        else:
            angle = theta
            o = o + (qT[i] + d) * z
        # d: translation along z_{i-1}; theta (and a revolute q): rotation about z_{i-1}
        # through o_{i-1} -- or any point of that axis, such as the shifted origin o.
        if parameter_twists:
            dp[:, k] = z
            rot_cols.append(k + 1)
            axes.append(z)
            anchors.append(o)
        if joint_twists:
            if joint.kind == "revolute":
                omega_q[:, i] = z
                v_q[:, i] = cross0(o, z)
            else:
                v_q[:, i] = z
        c, s = np.cos(angle), np.sin(angle)
        x, y = c * x + s * y, c * y - s * x
        o = o + a * x
        if parameter_twists:
            dp[:, k + 2] = x  # a: translation along x_i
            rot_cols.append(k + 3)  # alpha: rotation about x_i through o_i
            axes.append(x)
            anchors.append(o)
        ca, sa = np.cos(alpha), np.sin(alpha)
        y, z = ca * y + sa * z, ca * z - sa * y
        k += 4
        if joint.extended:
            b, beta = b_kin[k], b_kin[k + 1]
            o = o + b * y
            if parameter_twists:
                dp[:, k] = y  # b: translation along y
                rot_cols.append(k + 1)  # beta: rotation about y through the flange origin
                axes.append(y)
                anchors.append(o)
            cb, sb = np.cos(beta), np.sin(beta)
            x, z = cb * x - sb * z, sb * x + cb * z
            k += 2
    R = np.stack([x.T, y.T, z.T], axis=2)  # (N, 3, 3)
    T_ft = robot.tool_transforms[np.asarray(tool, dtype=int)]
    p_tool = o.T + (R @ T_ft[:, :3, 3:4])[:, :, 0]
    R_tool = R @ T_ft[:, :3, :3]
    omega: np.ndarray | None = None
    if parameter_twists:
        W = np.stack(axes, axis=1)  # (3, n_rot, N)
        dp[:, rot_cols] = cross0(W, p_tool.T[:, None, :] - np.stack(anchors, axis=1))
        if axis_twists:
            omega = np.zeros((3, n_kin, N))
            omega[:, rot_cols] = W
        if tauT is not None:  # a C_i column is tau_i times theta_i's
            for col_c, col_theta, i in comp_cols:
                dp[:, col_c] = dp[:, col_theta] * tauT[i]
                if omega is not None:
                    omega[:, col_c] = omega[:, col_theta] * tauT[i]
        else:  # no torque: compliance moves nothing
            for col_c, _, _ in comp_cols:
                dp[:, col_c] = 0.0
        dp[:, k + len(comp_cols) :] = 0.0  # columns no joint claims (none for a valid robot)
    return ToolPoses(
        p=p_tool,
        R=R_tool,
        omega_c=omega,
        dp_c=dp if parameter_twists else None,
        omega_q=np.transpose(omega_q, (2, 0, 1)) if joint_twists else None,
        v_q=np.transpose(v_q, (2, 0, 1)) if joint_twists else None,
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
