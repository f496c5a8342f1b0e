"""Rotation matrices, unit quaternions and Euler angles of one rotation, in scipy's conventions.

The CT angles of every result (5.14), the rpy of every robot file and the registration
follow ``scipy.spatial.transform.Rotation``: Euler sequences are three axes from "xyz",
upper case intrinsic (R = R_A(a) R_B(b) R_C(c) for "ABC"), lower case extrinsic
(R = R_c(c) R_b(b) R_a(a) for "abc"); quaternions are scalar-last (x, y, z, w).

This module reproduces those functions on Python floats for one rotation, with scipy's
own algorithms and operation order, so every number is what scipy 1.17 gives to the last
bit (tests/test_rotations.py compares them; calibrations then reproduce the releases that
called scipy):

* matrix -> quaternion: Shepperd's method in scipy's branch order, then normalized;
* Euler angles -> quaternion: the product of the elementary quaternions;
* quaternion -> Euler angles: Bernardes & Viollet, "Quaternion to Euler angles conversion:
  A direct, general and computationally efficient method", PLoS ONE 17(11), 2022, with
  scipy's handling of a gimbal lock (the second angle within 1e-7 of its singular value:
  the third angle is set to zero, the first takes the whole turn).

Why not scipy itself: importing ``scipy.spatial`` (or ``scipy.special``) takes ~0.55 s with
scipy 1.17 and numpy 2.4, half of a whole ``fkcal calibrate`` on a small set (issue 14,
docs/benchmarks.md), while calibration needs only these few formulas.
"""

from __future__ import annotations

import math

import numpy as np

GIMBAL_TOLERANCE = 1e-7  # second angle this close to 0 or pi (proper) / +-pi/2 (Tait-Bryan) [rad]
ORTHOGONALITY_TOLERANCE = 1e-12  # |R R^T - I| within this: used as is, else its nearest rotation
RPY_TOLERANCE = 1e-13  # scipy's rpy kept when they give the matrix back within this (rounding is ~1e-16)
_AXIS = {"x": 0, "y": 1, "z": 2}

Quaternion = tuple[float, float, float, float]


def check_sequence(seq: str) -> tuple[bool, list[int]]:
    """An Euler sequence's kind and axes.

    Args:
        seq: Three axes from "xyz" (extrinsic) or "XYZ" (intrinsic), no two consecutive equal.

    Returns:
        (intrinsic, axis indices 0..2).

    Raises:
        ValueError: another string.
    """
    if not (isinstance(seq, str) and len(seq) == 3 and (seq.isupper() or seq.islower())
            and set(seq.lower()) <= set("xyz") and seq[0] != seq[1] and seq[1] != seq[2]):
        raise ValueError(f"expected an Euler sequence of three axes from 'xyz' or 'XYZ', no two consecutive equal, "
                         f"got {seq!r}")
    return seq.isupper(), [_AXIS[c] for c in seq.lower()]


def quat_from_matrix(R: np.ndarray) -> Quaternion:
    """Unit quaternion (x, y, z, w) of a rotation matrix, as ``Rotation.from_matrix``.

    A matrix orthogonal only to within more than :data:`ORTHOGONALITY_TOLERANCE` is first
    replaced by its nearest rotation (U V^T of its SVD), as scipy does.

    Raises:
        ValueError: det(R) <= 0 (a reflection or a singular matrix).
    """
    R = np.asarray(R, dtype=float)
    if not np.linalg.det(R) > 0:
        raise ValueError(f"not a rotation matrix (non-positive determinant): {R.tolist()}")
    if not np.allclose(R @ R.T, np.eye(3), rtol=1e-05, atol=ORTHOGONALITY_TOLERANCE):
        U, _, Vt = np.linalg.svd(R)
        R = U @ Vt
    return quat_from_rotation(R)


def quat_from_rotation(R: np.ndarray) -> Quaternion:
    """:func:`quat_from_matrix` without its checks, for a matrix known to be a rotation to
    rounding (the registration's U V^T: ~5 us instead of ~25 us)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = R.tolist()
    tr = m00 + m11 + m22
    decision = (m00, m11, m22, tr)
    case = max(range(4), key=decision.__getitem__)
    if case == 0:
        q = (1 - tr + 2 * m00, m10 + m01, m20 + m02, m21 - m12)
    elif case == 1:
        q = (m10 + m01, 1 - tr + 2 * m11, m21 + m12, m02 - m20)
    elif case == 2:
        q = (m20 + m02, m21 + m12, 1 - tr + 2 * m22, m10 - m01)
    else:
        q = (m21 - m12, m02 - m20, m10 - m01, 1 + tr)
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return q[0] / n, q[1] / n, q[2] / n, q[3] / n


def matrix_from_quat(q: Quaternion) -> np.ndarray:
    """Rotation matrix of a unit quaternion (x, y, z, w), as ``Rotation.as_matrix``, shape (3, 3)."""
    x, y, z, w = q
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.array(
        [
            [x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw)],
            [2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw)],
            [2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2],
        ]
    )


def _compose(p: Quaternion, q: Quaternion) -> Quaternion:
    """The quaternion product p q (first q, then p), as scipy composes them."""
    px, py, pz, pw = p
    qx, qy, qz, qw = q
    cx, cy, cz = py * qz - pz * qy, pz * qx - px * qz, px * qy - py * qx
    return (pw * qx + qw * px + cx, pw * qy + qw * py + cy, pw * qz + qw * pz + cz,
            pw * qw - px * qx - py * qy - pz * qz)


def _elementary(axis: int, angle: float) -> Quaternion:
    q = [0.0, 0.0, 0.0, math.cos(angle / 2.0)]
    q[axis] = math.sin(angle / 2.0)
    return q[0], q[1], q[2], q[3]


def quat_from_euler(seq: str, angles) -> Quaternion:
    """Unit quaternion of Euler angles [rad], as ``Rotation.from_euler(seq, angles)``.

    Raises:
        ValueError: an unknown sequence or not three angles.
    """
    intrinsic, axes = check_sequence(seq)
    a = [float(v) for v in np.asarray(angles, dtype=float).reshape(-1)]
    if len(a) != 3:
        raise ValueError(f"expected 3 Euler angles, got {len(a)}")
    q = _elementary(axes[0], a[0])
    for axis, angle in zip(axes[1:], a[1:], strict=True):
        e = _elementary(axis, angle)
        q = _compose(q, e) if intrinsic else _compose(e, q)
    return q


def elementary_matrix(axis: int, angle: float) -> np.ndarray:
    """Rotation by ``angle`` [rad] about coordinate axis 0, 1 or 2 (x, y, z), shape (3, 3),
    as ``Rotation.from_rotvec(angle * e_axis).as_matrix()`` to the last bit."""
    v = [0.0, 0.0, 0.0]
    v[axis] = float(angle)
    return matrix_from_rotvec(v)


def matrix_from_rotvec(rotvec) -> np.ndarray:
    """Rotation matrix of a rotation vector [rad], as ``Rotation.from_rotvec(v).as_matrix()``, (3, 3)."""
    v = [float(c) for c in np.asarray(rotvec, dtype=float).reshape(3)]
    angle = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if angle <= 1e-3:  # scipy's series of sin(angle / 2) / angle
        scale = 0.5 - angle * angle / 48 + angle**4 / 3840
    else:
        scale = math.sin(angle / 2) / angle
    return matrix_from_quat((scale * v[0], scale * v[1], scale * v[2], math.cos(angle / 2)))


def rotation_angle(R: np.ndarray) -> float:
    """Angle [rad] of a rotation matrix, in [0, pi], as ``Rotation.from_matrix(R).magnitude()``."""
    x, y, z, w = quat_from_matrix(R)
    return 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), abs(w))


def matrix_from_euler(seq: str, angles) -> np.ndarray:
    """Rotation matrix of Euler angles [rad], as ``Rotation.from_euler(seq, angles).as_matrix()``, (3, 3)."""
    return matrix_from_quat(quat_from_euler(seq, angles))


def euler_from_quat(q: Quaternion, seq: str) -> np.ndarray:
    """Euler angles [rad] of a unit quaternion, as ``Rotation.as_euler(seq)``, shape (3,).

    The second angle lies in [0, pi] for a proper sequence ("ZYZ") and in [-pi/2, pi/2]
    for a Tait-Bryan one ("ZYX"); the others in [-pi, pi). At a gimbal lock the third
    angle is 0.
    """
    intrinsic, axes = check_sequence(seq)
    i, j, k = axes[::-1] if intrinsic else axes
    symmetric = i == k
    if symmetric:
        k = 3 - i - j
    sign = float((i - j) * (j - k) * (k - i) // 2)
    qw = q[3]
    if symmetric:
        a, b, c, d = qw, q[i], q[j], q[k] * sign
    else:
        a, b, c, d = qw - q[j], q[i] + q[k] * sign, q[j] + qw, q[k] * sign - q[i]
    half_sum = math.atan2(b, a)
    half_diff = math.atan2(d, c)
    # libm's hypot, as scipy's compiled code (math.hypot is rounded differently)
    angles = [0.0, 2 * math.atan2(float(np.hypot(c, d)), float(np.hypot(a, b))), 0.0]
    first, third = (2, 0) if intrinsic else (0, 2)
    near_zero = abs(angles[1]) <= GIMBAL_TOLERANCE
    near_pi = abs(angles[1] - math.pi) <= GIMBAL_TOLERANCE
    if near_zero:
        angles[0] = 2 * half_sum
    elif near_pi:
        angles[0] = 2 * half_diff * (1.0 if intrinsic else -1.0)
    else:
        angles[first] = half_sum - half_diff
        angles[third] = half_sum + half_diff
    if not symmetric:
        angles[third] *= sign
        angles[1] -= math.pi / 2
    for n, v in enumerate(angles):  # into [-pi, pi] by one turn at most, as scipy (no rounding of in-range angles)
        if v < -math.pi:
            angles[n] = v + 2 * math.pi
        elif v > math.pi:
            angles[n] = v - 2 * math.pi
    return np.array(angles)


def euler_from_matrix(R: np.ndarray, seq: str) -> np.ndarray:
    """Euler angles [rad] of a rotation matrix, as ``Rotation.from_matrix(R).as_euler(seq)``, shape (3,).

    Raises:
        ValueError: not a rotation matrix, or an unknown sequence.
    """
    return euler_from_quat(quat_from_matrix(R), seq)


def rpy_from_matrix(R: np.ndarray) -> np.ndarray:
    """URDF roll, pitch, yaw [rad] of a rotation matrix that give it back to rounding, shape (3,).

    ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (scipy's extrinsic "xyz"). These are scipy's angles
    (:func:`euler_from_matrix`) wherever those give R back, at a gimbal lock too. Within scipy's
    gimbal band (pitch 1e-7 from +-pi/2, e.g. pi/2 written to 7 decimals) they do not: yaw set to 0
    turns the rotation by up to twice the distance to the lock. There yaw is taken from the first
    column and roll and pitch from ``Rz(-yaw) R = Ry(pitch) Rx(roll)``, which is exact.
    """
    R = np.asarray(R, dtype=float)
    rpy = euler_from_matrix(R, "xyz")
    if np.abs(matrix_from_euler("xyz", rpy) - R).max() <= RPY_TOLERANCE:
        return rpy
    yaw = math.atan2(R[1, 0], R[0, 0])
    M = elementary_matrix(2, -yaw) @ R  # [[cp, sp sr, sp cr], [0, cr, -sr], [-sp, cp sr, cp cr]]
    return np.array([math.atan2(-M[1, 2], M[1, 1]), math.atan2(-M[2, 0], M[0, 0]), yaw])
