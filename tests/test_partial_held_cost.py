"""A partial calibration's variance factor and chi-square with the held parameters' prior
uncertainty in the residuals' covariance (calib.covariance.held_cost; docs/partial-calibration.md).

Audit N (2026-12-25): a prior from 8 configurations, a correct model and noise, and the partial
fit's variance factor averaged 4.5 with chi2_p < 0.01 in every replicate: S / dof counted the held
errors' misfit as noise, and std (that scale times the CRB plus the propagated prior term) counted
it twice, 1.2-2 times the Monte-Carlo scatter. The Monte Carlo of the calibration itself is in
tests/test_partial.py.
"""

from __future__ import annotations

import numpy as np

from calib.covariance import held_cost
from calib.identifiability import r_factor


def test_held_cost_is_the_residual_tested_against_its_covariance():
    """r^T (P V P)^+ r with V = I + J_h Sigma_h J_h^T, by brute force, for a singular Sigma_h too."""
    rng = np.random.default_rng(0)
    m, nf, nh = 40, 5, 4
    Jf, Jh = rng.normal(size=(m, nf)), rng.normal(size=(m, nh))
    for Sigma in (np.cov(rng.normal(size=(nh, 10))), np.diag([0.3, 0.0, 1.2, 0.0])):
        u = rng.normal(size=m) + Jh @ rng.multivariate_normal(np.zeros(nh), Sigma)
        P = np.eye(m) - Jf @ np.linalg.pinv(Jf)
        r = P @ u  # the least-squares residual: orthogonal to J_f
        V = np.eye(m) + Jh @ Sigma @ Jh.T
        expected = r @ np.linalg.pinv(P @ V @ P, rcond=1e-10) @ r
        R = r_factor(np.column_stack([Jf, Jh, r]))
        got = held_cost(R, nf, nf, Sigma, float(r @ r))[0]
        assert abs(got - expected) < 1e-9 * expected
        assert got < r @ r


def test_the_net_residual_has_the_covariance_p_less_b_g_bt():
    """n = rho - B E[d_h | rho] with E[d_h | rho] = G B^T rho (held_cost's estimate and G): its
    covariance, from rho's P + B Sigma_h B^T, is P - B G B^T (docs/partial-calibration.md), whose
    diagonal the standardized residuals divide by; and the estimate held_cost returns is G B^T rho."""
    rng = np.random.default_rng(2)
    m, nf, nh = 30, 4, 3
    Jf, Jh = rng.normal(size=(m, nf)), rng.normal(size=(m, nh))
    Sigma = np.cov(rng.normal(size=(nh, 8)))
    P = np.eye(m) - Jf @ np.linalg.pinv(Jf)
    B = P @ Jh
    r = P @ (rng.normal(size=m) + Jh @ rng.multivariate_normal(np.zeros(nh), Sigma))
    fit = held_cost(r_factor(np.column_stack([Jf, Jh, r])), nf, nf, Sigma, float(r @ r))
    d_h, G = fit.errors, fit.gain
    np.testing.assert_allclose(d_h, G @ B.T @ r, rtol=1e-9, atol=1e-12)
    N = np.eye(m) - B @ G @ B.T
    np.testing.assert_allclose(N @ (P + B @ Sigma @ B.T) @ N.T, P - B @ G @ B.T, atol=1e-10)


def test_held_cost_with_freed_parameters_the_data_cannot_all_determine():
    """J_f of rank 3 in 5 columns (two dependent): a QR's first 5 directions spanned more than
    J_f's range, and the cost came out 1.05-1.5 times the statistic's (audit R)."""
    rng = np.random.default_rng(1)
    m, nh = 40, 4
    base = rng.normal(size=(m, 3))
    Jf = np.column_stack([base, base[:, 0] + base[:, 1], 2.0 * base[:, 2]])
    Jh = rng.normal(size=(m, nh))
    Sigma = np.cov(rng.normal(size=(nh, 10)))
    u = rng.normal(size=m) + Jh @ rng.multivariate_normal(np.zeros(nh), Sigma)
    P = np.eye(m) - Jf @ np.linalg.pinv(Jf, rcond=1e-10)
    r = P @ u
    expected = r @ np.linalg.pinv(P @ (np.eye(m) + Jh @ Sigma @ Jh.T) @ P, rcond=1e-10) @ r
    R = r_factor(np.column_stack([Jf, Jh, r]))
    assert abs(held_cost(R, 5, 3, Sigma, float(r @ r))[0] - expected) < 1e-9 * expected


def test_the_registration_test_compares_the_fits_own_cost():
    """With a held prior the chi-square takes held_cost, which may lie below the registration's
    r^T r; the registration test (generic scheme, CT free) compared that with r^T r and missed
    a CT off its optimum (review V)."""
    from types import SimpleNamespace

    from conftest import perturbed_truth, random_configs, random_robot, synthesize

    from calib.identify import _local_minimum
    from calib.model import CalibrationModel

    rng = np.random.default_rng(4)
    robot = random_robot(rng, compliance=False, n_tools=3)
    truth = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 30)
    model = CalibrationModel(robot, synthesize(robot, truth, q, None, rng.integers(0, 3, 30), rng, noise=True))
    beta = truth.copy()
    beta[model.layout.ct.start + 3] += 1e-3  # a CT angle 1 mrad off its optimum
    S_fit = float(np.sum(model.residual(beta) ** 2))
    r_reg = model.reduced_residual(beta[: model.n_kin])
    S_reg = float(r_reg @ r_reg)
    assert S_fit > 2 * S_reg
    solved = SimpleNamespace(beta=beta, sol=SimpleNamespace(cost=S_fit, converged=True))
    dof = 30 * 3 - len(model.layout.names)
    suspected, _, reason = _local_minimum(model, solved, dof, "generic", tuple(model.layout.names), "linear",
                                          cost=0.5 * S_reg)  # type: ignore[arg-type]
    assert suspected and "CT is not at its optimum" in reason and f"{S_fit:.6g}" in reason
    # Under a robust loss the residual net of the held errors' misfit is for the median pose only: it had
    # replaced the fit's own in the registration test too, and a net residual below the registration's hid
    # the CT off its optimum (the review of the session's diff).
    solved = SimpleNamespace(beta=beta, sol=solved.sol, robust=SimpleNamespace(weights=np.ones(30)))
    net = 0.1 * model.residual(beta)
    suspected, _, reason = _local_minimum(model, solved, dof, "generic", tuple(model.layout.names), "huber",
                                          net_residual=net)  # type: ignore[arg-type]
    assert suspected and "CT is not at its optimum" in reason and f"{S_fit:.6g}" in reason


def test_held_cost_is_the_net_residual_s_square_plus_the_estimate_s_penalty():
    """cost = |rho - B d_h|^2 + d_h^T Sigma_h^+ d_h (the minimum of the penalized fit, at d_h), the form a
    robust loss's cost of the net residual takes (calib.covariance.with_prior_uncertainty); for a singular
    Sigma_h too, whose penalty is on its range."""
    rng = np.random.default_rng(4)
    m, nf, nh = 30, 4, 3
    Jf, Jh = rng.normal(size=(m, nf)), rng.normal(size=(m, nh))
    P = np.eye(m) - Jf @ np.linalg.pinv(Jf)
    for Sigma in (np.cov(rng.normal(size=(nh, 8))), np.diag([0.5, 0.0, 2.0])):
        r = P @ (rng.normal(size=m) + Jh @ rng.multivariate_normal(np.zeros(nh), Sigma))
        fit = held_cost(r_factor(np.column_stack([Jf, Jh, r])), nf, nf, Sigma, float(r @ r))
        net = r - P @ Jh @ fit.errors
        penalty = fit.errors @ np.linalg.pinv(Sigma) @ fit.errors
        assert abs(fit.penalty - penalty) < 1e-9 * max(penalty, 1.0)
        assert abs(fit.cost - (net @ net + fit.penalty)) < 1e-9 * fit.cost
