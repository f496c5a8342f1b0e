"""Elementary homogeneous transforms and the fixed part of each DH / extended-DH link.

The link transform of README ("Conventions") splits into the joint motion and a fixed
part::

    T_{i-1,i} = Q_i(q_i) A_i,   A_i = Tz(d_i) Rz(theta_i) Tx(a_i) Rx(alpha_i) [Ty(b_h) Ry(beta_h)]

with ``Q_i = Rz(q_i + C_i tau_i)`` (revolute) or ``Tz(q_i)`` (prismatic). URDF and MJCF
place a joint's motion after a fixed origin, so the chain is written with the origin
of joint i equal to A_{i-1} (identity for joint 1) and the flange attached to link h by A_h.
"""

from __future__ import annotations

import numpy as np

from calib.robot import Joint, Robot
from calib.rotations import quat_from_matrix, rpy_from_matrix


def rot_x(angle: float) -> np.ndarray:
    """Rx(angle) as a 4 x 4 transform [rad]."""
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[1:3, 1:3] = [[c, -s], [s, c]]
    return T


def rot_y(angle: float) -> np.ndarray:
    """Ry(angle) as a 4 x 4 transform [rad]."""
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[0, 0], T[0, 2], T[2, 0], T[2, 2] = c, s, -s, c
    return T


def rot_z(angle: float) -> np.ndarray:
    """Rz(angle) as a 4 x 4 transform [rad]."""
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[0:2, 0:2] = [[c, -s], [s, c]]
    return T


def trans(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    """A pure translation [m], shape (4, 4)."""
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def link_fixed_transform(joint: Joint) -> np.ndarray:
    """A_i = Tz(d) Rz(theta) Tx(a) Rx(alpha) [Ty(b)] [Ry(beta)] of one joint, shape (4, 4).

    Ty(b) Ry(beta) for an extended last link (5.12), Ry(beta) alone for Hayati's tilt."""
    A = trans(z=joint.d) @ rot_z(joint.theta) @ trans(x=joint.a) @ rot_x(joint.alpha)
    if joint.b is not None:  # extended last link
        A = A @ trans(y=joint.b)
    if joint.beta is not None:
        A = A @ rot_y(joint.beta)
    return A


def link_fixed_transforms(robot: Robot) -> list[np.ndarray]:
    """A_1 .. A_h of a robot at its file's (nominal or calibrated) values."""
    return [link_fixed_transform(j) for j in robot.joints]


def rpy_of(R: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw [rad] of a rotation matrix: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    return rpy_from_matrix(R)  # exact near a gimbal lock too


def quat_wxyz_of(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), MuJoCo's order, of a rotation matrix."""
    x, y, z, w = quat_from_matrix(R)
    return np.array([w, x, y, z])


def fmt(values) -> str:
    """Space-separated shortest exact float reprs (what URDF and MJCF attributes take)."""
    return " ".join(repr(float(v)) for v in np.atleast_1d(values))
