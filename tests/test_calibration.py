"""Identification end to end on synthetic data from calib's own model: exact recovery,
noise within the reported sigma, scheme agreement, efficiency (CRB) and robustness."""

import numpy as np
import pytest
from conftest import perturbed_truth, random_configs, random_robot, synthesize

from calib.bench import BENCH_FIXED, bench_problem
from calib.identify import CalibrationOptions, calibrate
from calib.model import CalibrationModel
from calib.parameters import ParameterLayout, nominal_vector
from calib.solvers import SolverOptions

TIGHT = SolverOptions(eps_f=1e-15, eps_beta=1e-15, eps_g=0.0, max_iterations=100)


def _problem(rng, kinds, kind, n_tools, n_poses, noise, euler="ZYX"):
    robot = random_robot(rng, kinds=kinds, kind=kind, n_tools=n_tools, euler=euler)
    truth = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, n_poses)
    tau = rng.uniform(-40, 40, q.shape)
    data = synthesize(robot, truth, q, tau, rng.integers(0, n_tools, n_poses), rng, noise=noise)
    return robot, truth, data


def _hold_fixed_at_nominal(robot, truth, names):
    layout = ParameterLayout.for_robot(robot)
    nominal = nominal_vector(robot)
    truth = truth.copy()
    for n in names:
        truth[layout.index[n]] = nominal[layout.index[n]]
    return truth


CASES = [("RRRRRR", "P", 3, "ZYX"), ("RRPR", "PZ", 2, "ZYZ"), ("RPRRR", "T", 1, "xyz")]


@pytest.mark.parametrize("kinds,kind,n_tools,euler", CASES)
@pytest.mark.parametrize("scheme", ["nested", "generic"])
def test_noise_free_recovery_is_exact(rng, kinds, kind, n_tools, euler, scheme):
    robot, truth, _ = _problem(rng, kinds, kind, n_tools, 50, noise=False, euler=euler)
    fixed = calibrate(robot, synthesize(robot, truth, *_inputs(robot, rng, 50, n_tools))).fixed
    truth = _hold_fixed_at_nominal(robot, truth, fixed)
    data = synthesize(robot, truth, *_inputs(robot, rng, 50, n_tools))
    res = calibrate(robot, data, CalibrationOptions(scheme=scheme, fix=fixed, solver=TIGHT))
    assert res.converged, res.status
    kin = ParameterLayout.for_robot(robot).kinematic
    np.testing.assert_allclose(res.beta[kin], truth[kin], rtol=0, atol=1e-9)
    model = CalibrationModel(robot, data)
    np.testing.assert_allclose(res.T_cmm_base, model.predict(truth).T_cmm_base, atol=1e-9)


def _inputs(robot, rng, n, n_tools):
    q = random_configs(robot, rng, n)
    return q, rng.uniform(-40, 40, q.shape), rng.integers(0, n_tools, n)


@pytest.mark.parametrize("kinds,kind,n_tools,euler", CASES)
def test_noisy_recovery_within_four_sigma_and_schemes_agree(rng, kinds, kind, n_tools, euler):
    robot, truth, data = _problem(rng, kinds, kind, n_tools, 80, noise=True, euler=euler)
    fixed = calibrate(robot, data).fixed
    truth = _hold_fixed_at_nominal(robot, truth, fixed)
    data = synthesize(robot, truth, *_inputs(robot, rng, 80, n_tools), rng=rng, noise=True)
    nested = calibrate(robot, data, CalibrationOptions(scheme="nested", fix=fixed, solver=TIGHT))
    generic = calibrate(robot, data, CalibrationOptions(scheme="generic", fix=fixed, solver=TIGHT))
    assert nested.converged and generic.converged
    layout = ParameterLayout.for_robot(robot)
    for name in nested.free:
        if name.startswith("ct_"):
            continue
        k = layout.index[name]
        z = (nested.beta[k] - truth[k]) / nested.std[name]
        assert abs(z) < 4.0, f"{name}: {z:.2f} sigma from the truth"
        # Same optimum: far below the estimate's own uncertainty.
        assert abs(nested.beta[k] - generic.beta[k]) <= 1e-8 * max(abs(nested.beta[k]), nested.std[name])
    np.testing.assert_allclose(nested.T_cmm_base, generic.T_cmm_base, atol=1e-10)
    # The variance factor of correctly weighted data is near 1 (chi-square / dof).
    dof = data.n_poses * robot.measurement.effective_dimension - len(nested.free)
    assert abs(nested.variance_factor - 1.0) < 5 * np.sqrt(2.0 / dof)


def test_nested_estimator_reaches_the_cramer_rao_bound():
    """3.29: with W = V_y^-1 the covariance of the estimate equals the CRB (J^T V^-1 J)^-1.

    1000 repetitions: the sampling error of a variance is sqrt(2/1000) = 4.5%, so a 20%
    band is 4.4 standard errors per diagonal entry.
    """
    rng = np.random.default_rng(7)
    robot = random_robot(rng, kinds="RRRR", kind="P", n_tools=3, compliance=False)
    truth = perturbed_truth(robot, rng)
    q, tau, tool = random_configs(robot, rng, 30), None, rng.integers(0, 3, 30)
    clean = synthesize(robot, truth, q, tau, tool)
    fixed = calibrate(robot, clean).fixed
    truth = _hold_fixed_at_nominal(robot, truth, fixed)
    clean = synthesize(robot, truth, q, tau, tool)
    options = CalibrationOptions(fix=fixed)
    layout = ParameterLayout.for_robot(robot)
    free = [n for n in layout.names if n not in fixed]
    idx = layout.indices(free)
    model = CalibrationModel(robot, clean)
    _, J = model.jacobian(truth, idx)
    crb = np.linalg.inv(J.T @ J)
    estimates = []
    for _ in range(1000):
        noisy = clean.__class__(q, tau, tool, clean.p + rng.normal(0, robot.measurement.sigma_p, clean.p.shape),
                                clean.directions)
        estimates.append(calibrate(robot, noisy, options).beta[idx])
    cov = np.cov(np.array(estimates).T)
    ratio = np.diag(cov) / np.diag(crb)
    assert np.all(np.abs(ratio - 1.0) < 0.2), dict(zip(free, np.round(ratio, 3), strict=True))


@pytest.mark.parametrize("seed", [0, 2])
def test_nested_is_robust_to_a_zero_ct_guess(seed):
    """Figure 6.7: from CT = 0 the generic scheme needs many more iterations (the
    thesis: 43 vs 8), or stalls in a local minimum; the nested scheme never sees CT."""
    robot, data, _ = bench_problem(seed)
    nested = calibrate(robot, data, CalibrationOptions(scheme="nested", fix=BENCH_FIXED))
    good = calibrate(robot, data, CalibrationOptions(scheme="generic", fix=BENCH_FIXED))
    zero = calibrate(robot, data, CalibrationOptions(scheme="generic", fix=BENCH_FIXED, ct_guess=np.zeros(6)))
    assert nested.converged and good.converged
    assert nested.iterations <= good.iterations
    kin = ParameterLayout.for_robot(robot).kinematic
    np.testing.assert_allclose(good.beta[kin], nested.beta[kin], atol=1e-8)
    at_optimum = zero.solve.cost <= nested.solve.cost * (1 + 1e-9)
    assert zero.iterations >= 5 * nested.iterations or not at_optimum
    if not at_optimum:
        assert any("variance factor" in w for w in zero.warnings)


@pytest.mark.parametrize("scheme", ["nested", "generic"])
def test_forward_differences_hold_what_the_data_cannot_see(scheme):
    """--jacobian fd --fix none: the nested scheme's theta1 column, absorbed by the registration, is
    rounding over the step (2e-9 of the largest), which LM scaled to unit length and walked along:
    theta1 moved 103 rad, "converged". It stays where the exact Jacobian keeps it."""
    robot, data, _ = bench_problem(3)
    layout = ParameterLayout.for_robot(robot)
    exact, fd = (calibrate(robot, data, CalibrationOptions(jacobian=j, fix="none", scheme=scheme))
                 for j in ("exact", "fd"))
    assert fd.converged and exact.converged
    k = layout.index["theta1"]
    assert abs(fd.beta[k] - exact.beta[k]) < 1e-6
    kin = [i for i, kind in enumerate(layout.kinds) if kind in ("length", "angle")]
    finite = [i for i in kin if np.isfinite(exact.std[layout.names[i]])]
    assert np.abs(fd.beta[finite] - exact.beta[finite]).max() < 1e-6
