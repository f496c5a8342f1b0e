"""The CR2 correction (I - H)^(-1/2) r by a Chebyshev interpolant against the eigendecomposition."""

import numpy as np
import pytest

import calib.uncertainty
from calib.leverage import H_GRID, chebyshev_coefficients, inverse_sqrt_apply


def _hat_blocks(rng, G, s, top):
    """G symmetric blocks with eigenvalues uniform in [0, top], shape (G, s, s)."""
    Q = np.linalg.qr(rng.normal(size=(G, s, s)))[0]
    lam = rng.uniform(0, top, (G, s))
    lam[:, 0] = top
    return np.einsum("gij,gj,gkj->gik", Q, lam, Q)


def _exact(H, r):
    lam, V = np.linalg.eigh(np.eye(H.shape[1]) - H)
    return np.einsum("gij,gj->gi", V, np.einsum("gji,gj->gi", V, r) / np.sqrt(lam))


@pytest.mark.parametrize("s", [1, 3, 27, 40])
@pytest.mark.parametrize("top", [0.05, 0.5, 0.75, 0.9])
def test_chebyshev_matches_the_eigendecomposition(s, top):
    rng = np.random.default_rng(s)
    H = _hat_blocks(rng, 12, s, top)
    r = rng.normal(size=(12, s))
    got = inverse_sqrt_apply(H, r)
    if got is None:  # only where the spectral bound (tr H^8)^(1/8) is above 0.97 (many large eigenvalues)
        lam = np.linalg.eigvalsh(H)
        assert np.max(np.sum(lam**8, axis=1)) ** 0.125 > 0.97
        return
    np.testing.assert_allclose(got, _exact(H, r), rtol=0, atol=1e-12 * np.abs(_exact(H, r)).max())


def test_a_block_near_singular_is_left_to_the_eigendecomposition():
    rng = np.random.default_rng(1)
    H = _hat_blocks(rng, 5, 9, 0.5)
    H[2] = _hat_blocks(rng, 1, 9, 0.99)[0]
    assert inverse_sqrt_apply(H, rng.normal(size=(5, 9))) is None


@pytest.mark.parametrize("h", H_GRID)
def test_the_interpolant_s_error_holds_between_its_check_points(h):
    c = chebyshev_coefficients(h)
    x = np.random.default_rng(3).uniform(0, h, 20000)
    f = 1 / np.sqrt(1 - x)
    assert np.max(np.abs(np.polynomial.chebyshev.chebval(2 * x / h - 1, c) - f) / f) < 2e-13


def test_the_sandwich_is_the_same_by_either_route(monkeypatch):
    from calib.bench import BENCH_FIXED, bench_problem
    from calib.identify import CalibrationOptions, calibrate
    from calib.model import CalibrationModel
    from calib.uncertainty import configurations, sandwich

    robot, data, _ = bench_problem(0)
    res = calibrate(robot, data, CalibrationOptions(scheme="nested", jacobian="exact", fix=BENCH_FIXED))
    r, J = CalibrationModel(robot, data).jacobian(res.beta, np.array([res.names.index(n) for n in res.free]))
    groups = configurations(data.q)
    fast = sandwich(r, J, groups, 3).covariance
    monkeypatch.setattr(calib.uncertainty, "inverse_sqrt_apply", lambda H, r: None)
    exact = sandwich(r, J, groups, 3).covariance
    np.testing.assert_allclose(np.sqrt(np.diag(fast)), np.sqrt(np.diag(exact)), rtol=1e-10)
