"""calib.rotations against scipy.spatial.transform.Rotation, whose conventions it reproduces."""

from __future__ import annotations

import itertools
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib.rotations import (
    euler_from_matrix,
    matrix_from_euler,
    matrix_from_quat,
    quat_from_euler,
    quat_from_matrix,
)

SEQUENCES = [s for s in ("".join(p) for p in itertools.product("xyz", repeat=3)) if s[0] != s[1] and s[1] != s[2]]
SEQUENCES += [s.upper() for s in SEQUENCES]


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _scipy_euler(R, seq):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # gimbal lock
        return Rotation.from_matrix(R).as_euler(seq)


def test_there_are_24_sequences():
    assert len(SEQUENCES) == 24 and len(set(SEQUENCES)) == 24


@pytest.mark.parametrize("seq", SEQUENCES)
def test_euler_angles_and_matrices_are_scipy_s(seq, rng):
    for R in Rotation.random(200, random_state=rng.integers(1 << 31)).as_matrix():
        ours = euler_from_matrix(R, seq)
        theirs = _scipy_euler(R, seq)
        np.testing.assert_allclose(_wrap(ours - theirs), 0.0, atol=1e-12)
        np.testing.assert_allclose(matrix_from_euler(seq, theirs), Rotation.from_euler(seq, theirs).as_matrix(),
                                   rtol=0, atol=1e-15)
        np.testing.assert_allclose(matrix_from_euler(seq, ours), R, rtol=0, atol=1e-14)
    angles = rng.uniform(-np.pi, np.pi, 3)
    np.testing.assert_allclose(quat_from_euler(seq, angles), Rotation.from_euler(seq, angles).as_quat(),
                               rtol=0, atol=1e-15)


@pytest.mark.parametrize("seq", SEQUENCES)
@pytest.mark.parametrize("offset", [0.0, 1e-9, 1e-8, 3e-7])
def test_gimbal_lock_is_handled_as_scipy_does(seq, offset, rng):
    """The second angle at (or within 1e-7 of) its singular value: the third angle is 0 and
    the first takes the whole turn; just outside the band the regular formula holds."""
    proper = seq[0].lower() == seq[2].lower()
    for singular in ((0.0, np.pi) if proper else (np.pi / 2, -np.pi / 2)):
        second = singular + (offset if singular <= 0 or not proper else -offset)
        angles = np.array([rng.uniform(-3, 3), second, rng.uniform(-3, 3)])
        R = Rotation.from_euler(seq, angles).as_matrix()
        ours, theirs = euler_from_matrix(R, seq), _scipy_euler(R, seq)
        np.testing.assert_allclose(_wrap(ours - theirs), 0.0, atol=1e-9)
        np.testing.assert_allclose(matrix_from_euler(seq, ours), R, rtol=0, atol=1e-6)  # a lock drops <= 1e-7 rad


def test_quaternions_and_nearly_orthogonal_input(rng):
    for R in Rotation.random(100, random_state=1).as_matrix():
        q = quat_from_matrix(R)
        np.testing.assert_allclose(q, Rotation.from_matrix(R).as_quat(), rtol=0, atol=1e-15)
        np.testing.assert_allclose(matrix_from_quat(q), R, rtol=0, atol=1e-15)
        bent = R + rng.normal(0, 1e-9, (3, 3))  # beyond 1e-12: replaced by its nearest rotation, as scipy does
        np.testing.assert_allclose(quat_from_matrix(bent), Rotation.from_matrix(bent).as_quat(), rtol=0, atol=1e-12)


def test_reflections_and_bad_sequences_are_errors():
    with pytest.raises(ValueError, match="non-positive determinant"):
        quat_from_matrix(np.diag([1.0, 1.0, -1.0]))
    for seq in ("ZZY", "xyZ", "XY", "abc", "ZYX "):
        with pytest.raises(ValueError, match="expected an Euler sequence"):
            matrix_from_euler(seq, [0.0, 0.0, 0.0])


def test_rotation_vectors_and_angles_are_scipy_s(rng):
    from calib.rotations import matrix_from_rotvec, rotation_angle

    for scale in (1e-9, 1e-4, 1e-3, 2e-3, 0.5, 3.0):
        for _ in range(50):
            v = rng.normal(size=3)
            v *= scale / np.linalg.norm(v)
            np.testing.assert_allclose(matrix_from_rotvec(v), Rotation.from_rotvec(v).as_matrix(), rtol=0, atol=1e-15)
            R = Rotation.from_rotvec(v).as_matrix()
            assert rotation_angle(R) == pytest.approx(Rotation.from_matrix(R).magnitude(), rel=1e-9, abs=1e-15)


@pytest.mark.parametrize("seq", SEQUENCES)
def test_conversions_are_scipy_s_to_the_last_bit(seq, rng):
    """Bit-identical, not only close: a calibration or a design that ends at the rounding
    floor reproduces its scipy-era result only so (a wrap by modulo and Python's own hypot
    moved the last bit of 3 in 4 Euler angles, which changed the regression sweep's D-optimal
    designs at N = 6)."""
    from calib.rotations import elementary_matrix, matrix_from_rotvec

    for R in Rotation.random(300, random_state=rng.integers(1 << 31)).as_matrix():
        assert np.array_equal(euler_from_matrix(R, seq), _scipy_euler(R, seq))
        assert np.array_equal(np.array(quat_from_matrix(R)), Rotation.from_matrix(R).as_quat())
    for _ in range(300):
        angles = rng.uniform(-np.pi, np.pi, 3)
        assert np.array_equal(matrix_from_euler(seq, angles), Rotation.from_euler(seq, angles).as_matrix())
        axis, angle = int(rng.integers(3)), float(rng.uniform(-4, 4))
        assert np.array_equal(elementary_matrix(axis, angle), Rotation.from_rotvec(angle * np.eye(3)[axis]).as_matrix())
        v = rng.normal(size=3)
        assert np.array_equal(matrix_from_rotvec(v), Rotation.from_rotvec(v).as_matrix())
