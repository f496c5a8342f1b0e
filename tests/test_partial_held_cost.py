"""A partial calibration's variance factor and chi-square with the held parameters' prior
uncertainty in the residuals' covariance (calib.covariance.held_cost; docs/partial-calibration.md).

Audit N (2026-12-25): a prior from 8 configurations, a correct model and noise, and the partial
fit's variance factor averaged 4.5 with chi2_p < 0.01 in every replicate: S / dof counted the held
errors' misfit as noise, and std (that scale times the CRB plus the propagated prior term) counted
it twice, 1.6-2 times the Monte-Carlo scatter.
"""

from __future__ import annotations

import numpy as np
from conftest import random_configs, random_robot, synthesize

from calib.covariance import held_cost
from calib.identifiability import r_factor
from calib.identify import CalibrationOptions, calibrate
from calib.parameters import ParameterLayout
from calib.prior import Prior

FREE = ("theta4", "a4", "alpha4", "b4", "beta4")
CANONICAL = ("d1", "theta1", "d4")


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
        got = held_cost(R, nf, nf, Sigma, float(r @ r))
        assert abs(got - expected) < 1e-9 * expected
        assert got < r @ r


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
    assert abs(held_cost(R, 5, 3, Sigma, float(r @ r)) - expected) < 1e-9 * expected


def test_a_partial_calibration_on_an_uncertain_prior_fits_the_noise_and_its_sigma_the_scatter():
    """20 replicates, prior from 8 poses (uncertain), partial on 40: the variance factor's mean is
    1 within 0.1 (its sd is sqrt(2 / 115) = 0.13 per fit, 0.03 for the mean; before 3-5), and
    the freed parameters' z-scores have an rms within 0.65-1.45 (20 draws: 1 +- 0.16 per
    parameter; before 0.5-0.8 where the prior dominates)."""
    rng = np.random.default_rng(11)
    robot = random_robot(rng, kinds="RRRR", compliance=False, n_tools=1, kind="PZ")
    robot = robot.with_measurement(sigma_p=20e-6, sigma_z=5e-4)
    layout = ParameterLayout.for_robot(robot)
    truth = layout.nominal(robot)
    for k, kind in enumerate(layout.kinds):
        if kind in ("length", "angle") and layout.names[k] not in CANONICAL:
            truth[k] += rng.normal(0, 5e-4 if kind == "length" else 2e-3)
    truth[layout.ct] = [0.3, -0.2, 0.5, 0.4, -0.3, 0.2]
    vf, z, p = [], [], []
    for _ in range(20):
        full_data = synthesize(robot, truth, random_configs(robot, rng, 8), None, np.zeros(8, int), rng, noise=True)
        full = calibrate(robot, full_data, CalibrationOptions())
        prior = Prior(full.beta, full.free, np.nan_to_num(full.covariance, nan=0.0), full.T_cmm_base, "full")
        after = synthesize(robot, truth, random_configs(robot, rng, 40), None, np.zeros(40, int), rng, noise=True)
        part = calibrate(robot, after, CalibrationOptions(scheme="generic", fix="none", prior=prior, free=FREE))
        assert part.converged, part.status
        vf.append(part.variance_factor)
        p.append(part.chi2_p)
        z.append([(part.beta[layout.index[n]] - truth[layout.index[n]]) / part.std[n] for n in FREE])
    assert abs(np.mean(vf) - 1.0) < 0.1, vf
    assert np.mean(np.asarray(p) < 0.01) <= 0.15, p
    rms = np.sqrt(np.mean(np.square(z), axis=0))
    assert np.all((rms > 0.65) & (rms < 1.45)), dict(zip(FREE, rms, strict=True))
