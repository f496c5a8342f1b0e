"""Closed-form registration (5.33-5.41) against known transforms and brute force."""

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calib.errors import RegistrationError
from calib.registration import register, thesis_rotation


def _random_transform(rng):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-3, 3, 3)
    return T


@pytest.mark.parametrize("nd", [0, 1, 3])
def test_recovers_known_transform_without_noise(rng, nd):
    T = _random_transform(rng)
    p_b = rng.uniform(-0.5, 0.5, (12, 3))
    u_b = np.stack([Rotation.random(12, random_state=rng).as_matrix()[:, :, a] for a in range(nd)], axis=1) if nd else None
    p_m = p_b @ T[:3, :3].T + T[:3, 3]
    u_m = u_b @ T[:3, :3].T if nd else None
    reg = register(p_m, p_b, u_m, u_b, sigma_p=2e-5, sigma_z=5e-4)
    np.testing.assert_allclose(reg.T_cmm_base, T, atol=1e-12)


@pytest.mark.parametrize("nd", [0, 1, 3])
def test_matches_brute_force_minimum_of_weighted_objective(rng, nd):
    T = _random_transform(rng)
    N, sp, sz = 15, 1e-3, 2e-2  # large noise so the weighting matters
    p_b = rng.uniform(-0.3, 0.3, (N, 3))
    u_b = np.stack([Rotation.random(N, random_state=rng).as_matrix()[:, :, a] for a in range(nd)], axis=1) if nd else None
    p_m = p_b @ T[:3, :3].T + T[:3, 3] + rng.normal(0, sp, (N, 3))
    u_m = u_b @ T[:3, :3].T + rng.normal(0, sz, u_b.shape) if nd else None
    reg = register(p_m, p_b, u_m, u_b, sigma_p=sp, sigma_z=sz)

    def residual(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        r = [((p_m - p_b @ R.T - x[3:]) / sp).ravel()]
        if nd:
            r.append(((u_m - u_b @ R.T) / sz).ravel())
        return np.concatenate(r)

    x0 = np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])
    sol = least_squares(residual, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    np.testing.assert_allclose(reg.R, Rotation.from_rotvec(sol.x[:3]).as_matrix(), atol=1e-9)
    np.testing.assert_allclose(reg.T_cmm_base[:3, 3], sol.x[3:], atol=1e-9)
    x_reg = np.concatenate([Rotation.from_matrix(reg.R).as_rotvec(), reg.T_cmm_base[:3, 3]])
    assert np.sum(residual(x_reg) ** 2) <= np.sum(residual(sol.x) ** 2) * (1 + 1e-12)


def test_never_returns_a_reflection(rng):
    """Mirrored data: the thesis' polar factor (5.37) is a reflection, ours is not."""
    p_b = rng.uniform(-0.5, 0.5, (10, 3))
    mirror = np.diag([1.0, 1.0, -1.0])
    p_m = p_b @ mirror.T
    M = (p_m - p_m.mean(0)).T @ (p_b - p_b.mean(0))
    assert np.linalg.det(thesis_rotation(M)) == pytest.approx(-1.0)
    reg = register(p_m, p_b)
    assert np.linalg.det(reg.R) == pytest.approx(1.0)
    np.testing.assert_allclose(reg.R @ reg.R.T, np.eye(3), atol=1e-12)


def test_agrees_with_thesis_formula_when_proper(rng):
    T = _random_transform(rng)
    p_b = rng.uniform(-0.5, 0.5, (10, 3))
    p_m = p_b @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 1e-4, (10, 3))
    M = (p_m - p_m.mean(0)).T @ (p_b - p_b.mean(0))
    np.testing.assert_allclose(register(p_m, p_b).R, thesis_rotation(M), atol=1e-12)


def test_collinear_points_without_directions_are_rejected(rng):
    t = rng.uniform(-1, 1, (8, 1))
    p_b = t * np.array([[0.3, -0.2, 0.5]]) + 0.1
    with pytest.raises(RegistrationError, match="collinear"):
        register(p_b + 1.0, p_b)
    with pytest.raises(RegistrationError, match="registration impossible"):
        register(np.ones((5, 3)), np.zeros((5, 3)))


def test_collinear_points_with_directions_register(rng):
    T = _random_transform(rng)
    t = rng.uniform(-1, 1, (8, 1))
    p_b = t * np.array([[0.3, -0.2, 0.5]])
    u_b = Rotation.random(8, random_state=rng).as_matrix()[:, None, :, 2]
    reg = register(p_b @ T[:3, :3].T + T[:3, 3], p_b, u_b @ T[:3, :3].T, u_b, 2e-5, 5e-4)
    np.testing.assert_allclose(reg.T_cmm_base, T, atol=1e-10)


def test_one_pose_with_one_axis_is_not_told_to_use_a_pz_device():
    """It was: "... no directions fix the rotation ...; use a PZ/T device", to PZ data."""
    p = np.array([[0.1, 0.2, 0.3]])
    u = np.array([[[0.0, 0.0, 1.0]]])
    with pytest.raises(RegistrationError, match="the measured tool axes leave a rotation free") as err:
        register(p, p, u, u)
    assert "PZ/T device" not in str(err.value)
