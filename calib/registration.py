"""Closed-form registration of point and vector fields (thesis 5.5.2).

Given model tool points ``p_b`` and axes ``u_b`` in the robot base frame and their
measurements ``p_m``, ``u_m`` in the device frame, find the T_cmm_base minimizing

    S = sum_i |p_m,i - R p_b,i - t|^2 / sigma_p^2 + sum_i,k |u_m,ik - R u_b,ik|^2 / sigma_z^2

which is (5.32), (5.38) or (5.27)/(5.41) divided by sigma_p^2 (w = sigma_p / sigma_z).
The translation follows from the centroids (5.35); the rotation is the weighted
Wahba problem max tr(R^T M) with M of (5.36), (5.40) or (5.41). We solve it by the
3x3 SVD of M (Kabsch/Umeyama): M = U S V^T, R = U diag(1, 1, det(U V^T)) V^T, which is
(5.37) when det(M) > 0 and the best proper rotation otherwise (never a reflection) --
the optimum scipy's ``Rotation.align_vectors`` returned, bit for bit, at a quarter of
its cost;
:func:`thesis_rotation` is (5.37) itself, kept for comparison.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calib.errors import RegistrationError
from calib.rotations import matrix_from_quat, quat_from_rotation

# Smallest eigenvalue of H = tr(K) I - K, relative to tr(K), below which the optimal
# rotation is not unique (collinear points and no usable directions).
DEGENERACY_TOLERANCE = 1e-10


@dataclass(frozen=True)
class Registration:
    """Optimal T_cmm_base for fixed kinematics, with what its derivative needs.

    Attributes:
        T_cmm_base: The transform, shape (4, 4).
        K: M R^T, symmetric at the optimum, shape (3, 3).
        H: tr(K) I - K, positive definite when the optimum is unique, shape (3, 3).
        p_b_mean: Centroid of the model points in {b}, shape (3,) [m].
        p_m_mean: Centroid of the measured points in {m}, shape (3,) [m].
    """

    T_cmm_base: np.ndarray
    K: np.ndarray
    H: np.ndarray
    p_b_mean: np.ndarray
    p_m_mean: np.ndarray

    @property
    def R(self) -> np.ndarray:
        return self.T_cmm_base[:3, :3]


def register(
    p_m: np.ndarray,
    p_b: np.ndarray,
    u_m: np.ndarray | None = None,
    u_b: np.ndarray | None = None,
    sigma_p: float = 1.0,
    sigma_z: float = 1.0,
) -> Registration:
    """Weighted closed-form registration (5.33-5.41).

    Args:
        p_m: Measured points in {m}, shape (N, 3) [m].
        p_b: Model points in {b}, shape (N, 3) [m].
        u_m: Measured unit axes in {m}, shape (N, nd, 3), or None.
        u_b: Model unit axes in {b}, shape (N, nd, 3), or None.
        sigma_p: Position noise [m].
        sigma_z: Direction noise [rad].

    Returns:
        The registration.

    Raises:
        RegistrationError: the data cannot fix the rotation (e.g. collinear points and
            no directions), or arrays of other shapes than these, non-finite values or a
            noise level that is not positive.
    """
    try:
        p_m, p_b = np.asarray(p_m, dtype=float), np.asarray(p_b, dtype=float)
        u_m = None if u_m is None else np.asarray(u_m, dtype=float)
        u_b = None if u_b is None else np.asarray(u_b, dtype=float)
    except (TypeError, ValueError):
        raise RegistrationError("register: the points and axes must be arrays of numbers") from None
    if p_m.ndim != 2 or p_m.shape[1] != 3 or p_b.shape != p_m.shape:
        raise RegistrationError(f"register: p_m and p_b must both have shape (N, 3), got {p_m.shape} and {p_b.shape}")
    arrays = [p_m, p_b]
    if u_m is not None or u_b is not None:
        if u_m is None or u_b is None or u_m.ndim != 3 or u_m.shape[0] != p_m.shape[0] or u_m.shape[2] != 3 \
                or u_b.shape != u_m.shape:
            raise RegistrationError(f"register: u_m and u_b must both be None or have shape (N, nd, 3) with N = "
                                    f"{p_m.shape[0]}")
        arrays += [u_m, u_b]
    if not all(np.isfinite(a).all() for a in arrays):
        raise RegistrationError("register: non-finite point or axis")
    for key, value in (("sigma_p", sigma_p), ("sigma_z", sigma_z)):
        if not (isinstance(value, (int, float, np.floating, np.integer)) and math.isfinite(value) and value > 0):
            raise RegistrationError(f"register: {key} must be a positive noise level, got {value!r}")
    p_m_mean = p_m.mean(axis=0)
    p_b_mean = p_b.mean(axis=0)
    M = (p_m - p_m_mean).T @ (p_b - p_b_mean) / sigma_p**2  # (5.36), scaled by 1/sigma_p^2
    if u_m is not None and u_m.shape[1] > 0:
        assert u_b is not None  # the model's axes come with the measured ones
        M = M + u_m.reshape(-1, 3).T @ u_b.reshape(-1, 3) / sigma_z**2  # (5.40), (5.41)
    return register_moment(M, p_m_mean, p_b_mean, p_m.shape[0], 0 if u_m is None else u_m.shape[1])


def register_moment(M: np.ndarray, p_m_mean: np.ndarray, p_b_mean: np.ndarray, n_points: int,
                    n_directions: int = 0) -> Registration:
    """Registration from the weighted moment matrix M = sum_i w_i a_i b_i^T.

    The Wahba cost depends on the data only through M, so the optimal rotation comes
    from M's 3x3 SVD alone (:func:`kabsch_rotation`).

    Args:
        M: Weighted moment matrix, shape (3, 3) [m^2 / sigma^2].
        p_m_mean: Centroid of the measured points in {m}, shape (3,) [m].
        p_b_mean: Centroid of the model points in {b}, shape (3,) [m].
        n_points: Number of points (for the error message).
        n_directions: Directions per point (0: P data; for the error message).

    Returns:
        The registration.

    Raises:
        RegistrationError: the optimum is not unique.
    """
    R, s = kabsch_rotation(M)
    K = M @ R.T
    K = 0.5 * (K + K.T)
    H = -K
    H.reshape(-1)[::4] += K[0, 0] + K[1, 1] + K[2, 2]  # tr(K) I - K, without np.trace and np.eye
    # K = U diag(s) U^T with s = (s1, s2, det * s3), so H's smallest eigenvalue is
    # tr(K) - s1 = s2 + det * s3: no eigen-decomposition needed.
    trace = s[0] + s[1] + s[2]
    eig_min = s[1] + s[2]
    if not (trace > 0 and eig_min > DEGENERACY_TOLERANCE * trace):
        if n_directions == 0:
            raise RegistrationError(
                f"registration impossible: the {n_points} points are collinear (or coincide) and no directions fix "
                "the rotation about their line; measure non-collinear points or use a PZ/T device"
            )
        raise RegistrationError(
            f"registration impossible: the {n_points} point{'s are' if n_points > 1 else ' is'} collinear (or "
            "coincide) and the measured tool axes leave a rotation free (one pose with one axis, or axes along the "
            "points' line); measure more poses, with the tool turned and the points off one line"
        )
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p_m_mean - R @ p_b_mean  # (5.35)
    return Registration(T, K, H, p_b_mean, p_m_mean)


def kabsch_rotation(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotation maximizing tr(R^T M) (Kabsch/Umeyama), with the reflection guard.

    Args:
        M: Moment matrix, shape (3, 3).

    Returns:
        R, a proper rotation, shape (3, 3); the signed singular values
        (s1, s2, d s3) with d = det(U V^T) = +-1, descending s1 >= s2 >= s3 >= 0,
        shape (3,): the eigenvalues of K = M R^T.
    """
    U, s, Vt = np.linalg.svd(M)
    R = U @ Vt
    if _det3(R) < 0:  # an orthogonal matrix: det is +-1, the sign is never in doubt
        U = U.copy()
        U[:, 2] = -U[:, 2]
        s = s * np.array([1.0, 1.0, -1.0])
        R = U @ Vt
    return matrix_from_quat(quat_from_rotation(R)), s


def _det3(A: np.ndarray) -> float:
    """Determinant of a 3x3 matrix on Python floats (np.linalg.det's call costs ~15 us)."""
    (a, b, c), (d, e, f), (g, h, i) = A.tolist()
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def thesis_rotation(M: np.ndarray) -> np.ndarray:
    """R* = M (M^T M)^(-1/2), thesis (5.37): the polar factor of M.

    It maximizes tr(R^T M) over orthogonal matrices, so it returns a reflection
    (det = -1) when det(M) < 0; :func:`register` does not.
    """
    U, _, Vt = np.linalg.svd(M)
    return U @ Vt
