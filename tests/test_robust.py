"""Robust loss (IRLS), per-pose standardized residuals and outlier flags (issue 13, item 5).

docs/uncertainty-robust.md has the formulas and constants. The blunder tests use the
bench robot with 60 configurations x 9 rows = 540 P-type poses (tests/worlds.py), 1 %
of them (5 rows) moved by 20 mm or 2 mm in a random direction.
"""

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import perturbed_truth, random_configs, random_robot, synthesize
from scipy import stats
from worlds import FIXED, make_world

from calib.identify import CalibrationOptions, calibrate
from calib.model import CalibrationModel
from calib.parameters import ParameterLayout
from calib.robust import (
    LOSSES,
    OUTLIER_K,
    flag_outliers,
    loss_weights,
    standardized_residuals,
    threshold,
)
from calib.solvers import Status


def test_loss_weights_and_threshold():
    k = threshold(3)
    assert k == pytest.approx(np.sqrt(stats.chi2.ppf(0.99, 3)))
    s = np.array([0.0, 0.5 * k, k, 2 * k, 1000.0])
    np.testing.assert_array_equal(loss_weights(s, "linear", k), 1.0)
    np.testing.assert_allclose(loss_weights(s, "huber", k), [1, 1, 1, 0.5, k / 1000.0])
    np.testing.assert_allclose(loss_weights(s, "cauchy", k), 1 / (1 + (s / k) ** 2))
    np.testing.assert_allclose(loss_weights(s, "soft_l1", k), 1 / np.sqrt(1 + (s / k) ** 2))
    for loss in LOSSES:  # non-increasing in s, 1 at 0
        w = loss_weights(np.linspace(0, 50, 200), loss, k)
        assert w[0] == 1.0 and np.all(np.diff(w) <= 0)
    with pytest.raises(Exception, match="unknown loss"):
        CalibrationOptions(loss="l2")


def _blundered(seed, magnitude, unmodeled=False, n_configs=60):
    world = make_world(seed, unmodeled)
    rng = np.random.default_rng(300 + seed)
    data, val = world.measure(rng, n_configs), world.measure(rng, 60)
    # A CSV with a comment line skipped: file lines are not row index + 2.
    data = replace(data, rows=np.arange(3, data.n_poses + 3))
    n_bad = round(0.01 * data.n_poses)
    bad = rng.choice(data.n_poses, n_bad, replace=False)
    u = rng.normal(size=(n_bad, 3))
    p = data.p.copy()
    p[bad] += magnitude * u / np.linalg.norm(u, axis=1, keepdims=True)
    return world, data, replace(data, p=p), val, sorted(int(x) for x in data.rows[bad])


def _val(res):
    return res.residuals["validation"]["position_rms_m"]


@pytest.mark.parametrize("magnitude", [0.02, 0.002])
@pytest.mark.parametrize("unmodeled", [False, True])
def test_huber_survives_blunders_and_flags_exactly_them(magnitude, unmodeled):
    """1 % x 20 mm (2 mm) blunders: Huber's validation error within 10 % of the clean
    least-squares run, and the flagged rows are exactly the blundered ones. The linear
    loss is hurt (what makes this test fail if the loss were silently linear) and still
    flags them."""
    world, clean, dirty, val, bad_lines = _blundered(1, magnitude, unmodeled)
    ref = calibrate(world.robot, clean, CalibrationOptions(fix=FIXED), validation=val)
    huber = calibrate(world.robot, dirty, CalibrationOptions(fix=FIXED, loss="huber"), validation=val)
    linear = calibrate(world.robot, dirty, CalibrationOptions(fix=FIXED), validation=val)
    assert huber.converged and huber.loss == "huber"
    assert _val(huber) <= 1.10 * _val(ref), (_val(huber), _val(ref))
    assert sorted(huber.outliers) == bad_lines
    assert any("outlier" in w and str(bad_lines[0]) in w for w in huber.warnings)
    assert not any("--loss huber" in w for w in huber.warnings)  # no advice to use what is in use
    assert _val(linear) > 1.10 * _val(ref)  # 20 mm: ~6x; 2 mm: ~1.15x
    assert set(bad_lines) <= set(linear.outliers)
    weights = {r["line"]: r["weight"] for r in huber.rows}
    assert max(weights[ln] for ln in bad_lines) < 0.05  # k / s = 3.37 / 100 at 2 mm
    assert ref.outliers == ()
    # The blunders, not a local minimum, explain the linear run's cost: it says so.
    assert linear.code.value != "local_minimum_suspected"
    if magnitude == 0.02:
        assert any("flagged as outliers" in w and "--loss huber" in w for w in linear.warnings)


@pytest.mark.parametrize("loss", ["cauchy", "soft_l1"])
@pytest.mark.parametrize("scheme", ["nested", "generic"])
def test_other_losses_and_both_schemes_reach_the_same_robust_optimum(loss, scheme):
    world, clean, dirty, val, bad_lines = _blundered(2, 0.02)
    ref = calibrate(world.robot, clean, CalibrationOptions(fix=FIXED), validation=val)
    res = calibrate(world.robot, dirty, CalibrationOptions(scheme=scheme, fix=FIXED, loss=loss), validation=val)
    assert _val(res) <= 1.10 * _val(ref)
    assert sorted(res.outliers) == bad_lines
    other = calibrate(world.robot, dirty, CalibrationOptions(scheme="generic" if scheme == "nested" else "nested",
                                                             fix=FIXED, loss=loss))
    std = np.array([res.std[n] for n in res.free])
    idx = [res.names.index(n) for n in res.free]
    # One M-estimator, two parametrizations: far below the estimate's own uncertainty.
    assert np.max(np.abs(res.beta[idx] - other.beta[idx]) / std) < 1e-3


@pytest.mark.parametrize("loss", ["huber", "cauchy", "soft_l1"])
@pytest.mark.parametrize("scheme", ["nested", "generic"])
def test_one_gross_blunder_does_not_drag_the_robust_fit_away(loss, scheme):
    """One pose 1,000 m off among 60 (a missing-value sentinel): the first solve had been plain least
    squares, dragged metres away, after which every clean pose lay beyond k and IRLS never came back
    (local minimum suspected, variance factor 1e8, a2 -951 mm: the robust-loss audit). It starts at
    Huber's weights at the start's own scale now (calib.robust.start_weights): the fit is the clean
    least-squares one's within its sigma (0.5 at most here), and the blunder alone is flagged."""
    world, clean, dirty, val, bad_lines = _blundered(1, 1e3)
    ref = calibrate(world.robot, clean, CalibrationOptions(scheme=scheme, fix=FIXED))
    res = calibrate(world.robot, dirty, CalibrationOptions(scheme=scheme, fix=FIXED, loss=loss))
    assert res.converged, res.status
    assert list(res.outliers) == bad_lines
    idx = [res.names.index(n) for n in res.free]
    z = (res.beta[idx] - ref.beta[idx]) / np.array([ref.std[n] for n in res.free])
    # The blunder still pulls as a pose at k would (Huber's bounded influence): a fraction of a sigma; no angle
    # a turn off (calib.identify._within_half_a_turn)
    assert np.max(np.abs(z)) < 1.0, dict(zip(res.free, z.round(3), strict=True))
    assert res.variance_factor < 1.5, res.variance_factor
    assert res.to_json()["initial_cost"] > 1e12  # the cost before is least squares' at the start, blunder and all


@pytest.mark.parametrize("seed, magnitude", [(0, 1e3), (3, 3e4)])
def test_the_generic_scheme_s_start_is_not_dragged_by_a_gross_blunder(seed, magnitude):
    """The generic scheme starts from the registration at nominal, which a 1 km row dragged metres away
    (the regression hunt: every generic run of the AR-607 bench with one such row ended exit 3, and 9 of
    these 16 cases, seeds 0-7 at 1 and 30 km); the first solve's weights, at that start's own scale, then
    hardly set the row aside. Under a robust loss that registration is weighted as the first solve is
    (calib.identify._robust_start): the fit is the clean data's, at its validation rms."""
    world, clean, dirty, val, bad_lines = _blundered(seed, magnitude)
    ref = calibrate(world.robot, clean, CalibrationOptions(scheme="generic", fix=FIXED), validation=val)
    res = calibrate(world.robot, dirty, CalibrationOptions(scheme="generic", fix=FIXED, loss="huber"), validation=val)
    assert res.converged, res.status
    assert list(res.outliers) == bad_lines
    assert _val(res) < 1.1 * _val(ref), (_val(res), _val(ref))


def test_angles_a_turn_away_are_turned_back_and_the_others_kept_bit_for_bit():
    """A fit that ended a turn away (a 30 m blunder under Huber, the robust-loss audit) printed "theta5
    deviation 359.9291 deg" and exported theta = 6.28: each DH angle more than half a turn from the start
    and each CT angle beyond +-pi is moved back by whole turns; lengths, and angles within, are untouched."""
    from calib.identify import _within_half_a_turn

    robot = random_robot(np.random.default_rng(0))
    layout = ParameterLayout.for_robot(robot)
    start = layout.nominal(robot)
    start[layout.ct] = [0.1, 0.2, 0.3, 3.0, -0.2, 0.1]
    beta = start + np.random.default_rng(1).normal(0, 1e-3, start.size)
    assert _within_half_a_turn(layout, beta, start) is beta
    turned = beta.copy()
    turned[layout.index["theta5"]] += 2 * np.pi
    turned[layout.index["alpha2"]] -= 4 * np.pi
    turned[layout.index["d3"]] += 7.0  # a length: never turned
    turned[layout.index["ct_r1"]] = 3.5  # beyond pi: -2.78
    got = _within_half_a_turn(layout, turned, start)
    expected = turned.copy()
    expected[layout.index["theta5"]] -= 2 * np.pi
    expected[layout.index["alpha2"]] += 4 * np.pi
    expected[layout.index["ct_r1"]] = 3.5 - 2 * np.pi
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15)
    others = [k for k, n in enumerate(layout.names) if n not in ("theta5", "alpha2", "ct_r1")]
    assert np.array_equal(got[others], turned[others])
    # A CT angle past pi that the solve did not move (held at a prior's value) stays as held (the review).
    start[layout.index["ct_r3"]] = turned[layout.index["ct_r3"]] = 3.3
    assert _within_half_a_turn(layout, turned, start)[layout.index["ct_r3"]] == 3.3


def test_irls_solution_is_stationary_for_the_robust_objective():
    """At the IRLS fixed point sum_i w(s_i) J_i^T r_i = 0 (the M-estimator's equation),
    in the generic scheme's full Jacobian, for the nested scheme's solution too."""
    world, _, dirty, _, _ = _blundered(3, 0.02)
    res = calibrate(world.robot, dirty, CalibrationOptions(fix=FIXED, loss="huber"))
    model = CalibrationModel(world.robot, dirty)
    idx = np.array([res.names.index(n) for n in res.free])
    r, J = model.jacobian(res.beta, idx)
    w = np.repeat([row["weight"] for row in res.rows], 3)
    g = J.T @ (w * r)
    # Scale: the gradient one clean pose's 1-sigma residual would give per parameter.
    scale = np.sqrt(np.sum(w[:, None] * J**2, axis=0))
    assert np.max(np.abs(g) / scale) < 1e-3
    lin = calibrate(world.robot, dirty, CalibrationOptions(fix=FIXED))
    g_lin = J.T @ (w * model.residual(lin.beta))
    assert np.max(np.abs(g_lin) / scale) > 1.0  # the least-squares optimum is not one


@pytest.mark.parametrize("kind,n_tools", [("PZ", 2), ("T", 1)])
def test_weighted_nested_jacobian_matches_finite_differences(kind, n_tools):
    """The pose-weighted registration's implicit derivative (directions weighted too)."""
    rng = np.random.default_rng(11)
    robot = random_robot(rng, kinds="RRRRR", kind=kind, n_tools=n_tools)
    truth = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 30)
    data = synthesize(robot, truth, q, rng.uniform(-40, 40, q.shape), rng.integers(0, n_tools, 30), rng, noise=True)
    w = rng.uniform(0.01, 1.0, 30)
    model = CalibrationModel(robot, data, pose_weights=w)
    beta_kin = truth[: model.n_kin] + rng.normal(0, 1e-4, model.n_kin)
    free = np.arange(model.n_kin)
    _, J, _ = model.reduced_jacobian(beta_kin, free)
    h = 1e-7
    J_fd = np.empty_like(J)
    for j in free:
        b1, b0 = beta_kin.copy(), beta_kin.copy()
        b1[j] += h
        b0[j] -= h
        J_fd[:, j] = (model.reduced_residual(b0) - model.reduced_residual(b1)) / (2 * h)
    # Per-column scale; columns of the registration's null space (d1, theta1: zero up to
    # rounding) are left out.
    scale = np.max(np.abs(J), axis=0)
    live = scale > 1e-6 * scale.max()
    J, J_fd, scale = J[:, live], J_fd[:, live], scale[live]
    assert np.max(np.abs(J - J_fd) / scale) < 1e-6
    # The weights matter: the unweighted Jacobian differs.
    _, J1, _ = CalibrationModel(robot, data).reduced_jacobian(beta_kin, free)
    assert np.max(np.abs(J1[:, live] - J) / scale) > 1e-3


def test_standardized_residuals_have_unit_mean_square_on_clean_data():
    """E t_i^2 = 1 with the leverage correction: the mean of N values of chi2_3/3 has
    standard error sqrt(2 / (3 N)); 4 of them bound the test. Without the leverage term
    the mean square is (N r - n) / (N r) low: here 36/540 = 2.2 %, about 3.5 of them."""
    world = make_world(4, False)
    data = world.measure(np.random.default_rng(4), 60)
    res = calibrate(world.robot, data, CalibrationOptions(fix=FIXED))
    t = np.array([r["standardized_residual"] for r in res.rows])
    se = np.sqrt(2 / (3 * t.size))
    assert abs(np.mean(t**2) - 1) < 4 * se
    model = CalibrationModel(world.robot, data)
    idx = np.array([res.names.index(n) for n in res.free])
    r, J = model.jacobian(res.beta, idx)
    t_direct = standardized_residuals(r, J, 3, 3)
    np.testing.assert_allclose(t, t_direct)
    assert np.mean(np.sum(r.reshape(-1, 3) ** 2, axis=1) / 3) < np.mean(t**2)  # leverage raises it
    e = np.array([row["residual_norm_m"] for row in res.rows])
    np.testing.assert_allclose(e, np.linalg.norm(r.reshape(-1, 3), axis=1) * world.robot.measurement.sigma_p)


def test_clean_runs_flag_nothing():
    """Documented: k = 10 flags a clean pose with probability 3e-8 (P, chi2_3); over these
    5 x 540 poses the expected count is 1e-4, so none may be flagged. With unmodeled
    errors (default amplitudes) the distribution of t changes, but smoothly: still none."""
    for seed in range(5):
        world = make_world(seed, unmodeled=seed % 2 == 1)
        data = world.measure(np.random.default_rng(50 + seed), 60)
        res = calibrate(world.robot, data, CalibrationOptions(fix=FIXED))
        assert res.outliers == (), (seed, res.outliers)
        assert not any("outlier" in w for w in res.warnings)
    # The clean pose k = 8 flagged (t = 2.98 against a threshold of 2.96).
    world = make_world(9, False)
    res = calibrate(world.robot, world.measure(np.random.default_rng(109), 40), CalibrationOptions(fix=FIXED))
    assert res.outliers == ()
    assert max(r["standardized_residual"] for r in res.rows) > 2.9


def test_flag_rule_constant():
    rng = np.random.default_rng(0)
    t = np.sqrt(rng.chisquare(3, 100000) / 3)  # expected false flags: 100000 x 3e-8 = 0.003
    p_false = stats.chi2.sf(3 * (np.median(t) + OUTLIER_K * np.median(np.abs(t - np.median(t)))) ** 2, 3)
    assert p_false < 1e-7
    t[[5, 17]] = 20.0
    assert np.flatnonzero(flag_outliers(t)).tolist() == [5, 17]


def test_exact_data_have_no_outliers():
    """Residuals of noise-free data are rounding: median + 10 MAD of them flagged 126 of 900
    rows of calibrate's (audit H); the floor of 3 standardized units, as validate has."""
    world = make_world(0, False)
    data = world.measure(np.random.default_rng(2), 30, noise_scale=0.0)  # without the floor: 16 of 270 flagged
    res = calibrate(world.robot, data, CalibrationOptions(fix=FIXED))
    assert res.residuals["calibration"]["position_rms_m"] < 1e-12
    assert res.outliers == () and not any("outlier" in w for w in res.warnings)


def test_blunders_that_pull_the_whole_fit_are_not_said_to_leave_the_median_pose_at_the_noise():
    """5 blunders of 50 mm among 540 rows: the median pose is 19 times the noise; the warning had
    said it "fits the noise (its variance factor 2.73e+03)" (audit H)."""
    world, _, dirty, _, _ = _blundered(5, 0.05)
    res = calibrate(world.robot, dirty, CalibrationOptions(fix=FIXED))
    (warned,) = [w for w in res.warnings if "rows are flagged as outliers while" in w]
    assert "the median pose is 18.8 times the noise, so they pull the whole fit" in warned
    assert "fits the noise" not in warned


def test_blunders_in_the_validation_data_are_named_and_the_rms_without_them_given():
    """Four blunders among 90 validation rows had made calibrate's validation rms 0.53 mm against 0.035 mm
    without a word, where fkcal validate flagged them (the robust-loss audit). They are flagged now as validate
    flags them (calib.validate.prediction_outliers): result.json's validation_outliers gives their file lines
    and a warning the rms without them, which fits the noise; clean validation data flag nothing."""
    world, clean, _, val, _ = _blundered(3, 0.02)
    val = replace(val, rows=np.arange(5, val.n_poses + 5))  # a preamble: file lines are not row + 2
    plain = calibrate(world.robot, clean, CalibrationOptions(fix=FIXED), validation=val)
    assert plain.validation_outliers == () and not any("validation data" in w for w in plain.warnings)
    p = val.p.copy()
    p[[4, 17, 18, 40], 1] += [3e-3, -2e-3, 5e-3, 1e-3]
    res = calibrate(world.robot, clean, CalibrationOptions(fix=FIXED), validation=replace(val, p=p))
    assert res.to_json()["validation_outliers"] == [9, 22, 23, 45]
    said = [w for w in res.warnings if "outlier row(s) in the validation data" in w]
    assert len(said) == 1 and "file line(s) 9, 22, 23, 45" in said[0], res.warnings
    rest = float(said[0].split("position rms is ", 1)[1].split(" mm", 1)[0]) * 1e-3
    assert rest == pytest.approx(plain.residuals["validation"]["position_rms_m"], rel=0.05)
    assert res.residuals["validation"]["position_rms_m"] > 5 * rest


def test_result_json_keys():
    world, _, dirty, _, bad_lines = _blundered(5, 0.02)
    res = calibrate(world.robot, dirty, CalibrationOptions(fix=FIXED, loss="huber"))
    out = json.loads(json.dumps(res.to_json()))
    assert out["loss"] == "huber"
    assert out["outliers"] == sorted(out["outliers"]) and sorted(out["outliers"]) == bad_lines
    assert [r["line"] for r in out["rows"]] == dirty.rows.tolist()
    assert set(out["rows"][0]) == {"line", "residual_norm_m", "standardized_residual", "weight"}
    assert out["std_bootstrap"] is None and out["cross_validation"] is None
    assert set(out["std_sandwich"]) == set(res.free)


@pytest.mark.parametrize("kind,n_tools", [("PZ", 2), ("T", 1)])
def test_standardized_residuals_of_direction_devices(kind, n_tools):
    """PZ and T poses: E ||r_i||^2 = r_eff (5, 6), not the 6 or 12 rows of a pose block
    (a unit axis has 2 degrees of freedom). Mean t^2 within 4 standard errors
    sqrt(2 / (r_eff N)) of 1; nothing flagged."""
    rng = np.random.default_rng(31)
    robot = random_robot(rng, kinds="RRRRRR", kind=kind, n_tools=n_tools)
    truth = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 150)
    data = synthesize(robot, truth, q, rng.uniform(-40, 40, q.shape), rng.integers(0, n_tools, 150), rng, noise=True)
    res = calibrate(robot, data)
    t = np.array([r["standardized_residual"] for r in res.rows])
    r_eff = robot.measurement.effective_dimension
    assert abs(np.mean(t**2) - 1) < 4 * np.sqrt(2 / (r_eff * t.size))
    assert res.outliers == ()


def test_cross_validation_with_blunders_scores_only_unflagged_rows():
    """With 1 % x 20 mm blunders and Huber, the CV rms (flagged rows not scored, still in
    training) stays within +-25 % of the validation rms on clean fresh data; scoring the
    blunders would put it near sqrt(0.01) x 20 mm = 2 mm."""
    world, _, dirty, val, bad_lines = _blundered(6, 0.02)
    res = calibrate(world.robot, dirty, CalibrationOptions(fix=FIXED, loss="huber", cv=5), validation=val)
    cv = res.cross_validation
    assert cv.excluded == len(bad_lines) and res.to_json()["cross_validation"]["excluded_outlier_rows"] == 5
    assert abs(cv.position_rms_m / _val(res) - 1) < 0.25, (cv.position_rms_m, _val(res))


@pytest.mark.parametrize("loss", ["huber", "cauchy", "soft_l1"])
def test_a_robust_fit_s_sigma_is_the_noise_s_not_the_blunders(loss):
    """The a-posteriori sigma scaled (J^T J)^-1 by the weighted cost: a Huber blunder of s
    sigmas adds k s to it, so 1 % of 20 mm blunders made std ~20 times std_apriori (the
    uncertainty audit: 3.5 times too large with five 10 mm blunders; a Cauchy fit of clean
    data was ~18 % optimistic the other way). The M-estimator's cost (calib.robust.
    effective_cost) brings the variance factor of clean noise plus blunders back near 1."""
    world, clean, dirty, _, _ = _blundered(1, 0.02)
    res = calibrate(world.robot, dirty, CalibrationOptions(fix=FIXED, loss=loss))
    assert res.converged
    ratio = np.array([res.std[n] / res.std_apriori[n] for n in res.free])
    assert np.allclose(ratio, ratio[0])  # one variance factor
    assert 0.8 < ratio[0] < 1.25, (ratio[0], res.variance_factor)
    assert 0.64 < res.variance_factor < 1.56


@pytest.mark.parametrize("loss", ["huber", "cauchy", "soft_l1"])
def test_m_estimator_bread_is_the_derivative_of_the_estimating_equation(loss):
    """The sandwich's bread is d/dx sum_i J_i^T psi(r_i(x)) (r = y - J x): checked against central
    differences. IRLS's weighted normal matrix alone left out psi' and made the Cauchy
    sandwich ~15 % low (the uncertainty audit: z-rms 1.16 -> 0.99 with blunders, 1.17 -> 1.01 clean)."""
    from calib.robust import loss_weights, m_estimator_bread, pose_norms, threshold

    rng = np.random.default_rng(5)
    N, block, n = 40, 3, 5
    J = rng.normal(size=(N * block, n))
    y = rng.normal(size=N * block) * 2.0
    y[:6] += 25.0  # two poses far out: every branch of the weights
    k = threshold(block)

    def F(x):
        r = y - J @ x
        w = np.repeat(loss_weights(pose_norms(r, block), loss, k), block)
        return J.T @ (w * r)

    x0 = rng.normal(size=n) * 0.1
    eps = 1e-6
    fd = np.column_stack([(F(x0 + eps * e) - F(x0 - eps * e)) / (2 * eps) for e in np.eye(n)])
    B = m_estimator_bread(J, y - J @ x0, block, loss, k)
    np.testing.assert_allclose(B, -fd, rtol=1e-5, atol=1e-6 * np.abs(B).max())


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_a_stated_sigma_far_below_the_noise_scales_std_under_a_robust_loss(loss):
    """Noise 100 x the robot file's sigma_p: every pose lies beyond the loss's threshold and
    Cauchy fits a subset (the audit: variance factor 4.8, z rms 98). The data's own scale
    (median pose residual) then sizes std, with a warning; z rms over the free parameters
    stays within a factor 3 of 1 (was ~100 for Cauchy)."""
    rng = np.random.default_rng(21)
    robot = random_robot(rng, kinds="RRRRRR", kind="P", n_tools=3)
    truth = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 120)
    noisy = replace(robot, measurement=replace(robot.measurement, sigma_p=100 * robot.measurement.sigma_p))
    data = synthesize(noisy, truth, q, rng.uniform(-30, 30, q.shape), rng.integers(0, 3, 120), rng, noise=True)
    res = calibrate(robot, data, CalibrationOptions(loss=loss))
    assert res.variance_factor > 3e3  # ~1e4: the noise is 100 x the stated sigma
    assert any("times the stated noise" in w or "far above the noise model" in w for w in res.warnings)
    idx = {n: i for i, n in enumerate(res.names)}
    z = [(res.beta[idx[n]] - truth[idx[n]]) / s for n, s in res.std.items() if np.isfinite(s)]
    assert 0.3 < np.sqrt(np.mean(np.square(z))) < 3.0


def test_the_noise_ratio_warning_is_given_under_a_robust_loss_too():
    """sigma_z stated 3 times too large on clean T data: the linear loss warned that the position and
    direction rows fit the noise with factors apart, Huber (every weight 1, the same std) said nothing
    (the robust-loss audit: coverage 0.88, z rms up to 1.5, no warning)."""
    rng = np.random.default_rng(31)
    robot = random_robot(rng, kinds="RRRRRR", kind="T", n_tools=2, compliance=False)
    truth = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 60)
    data = synthesize(robot, truth, q, None, rng.integers(0, 2, 60), rng, noise=True)
    wrong = replace(robot, measurement=replace(robot.measurement, sigma_z=3 * robot.measurement.sigma_z))
    for loss in ("linear", "huber", "cauchy"):
        res = calibrate(wrong, data, CalibrationOptions(loss=loss))
        assert any(w.startswith("the position rows fit the stated noise") for w in res.warnings), (loss, res.warnings)


def test_a_stated_sigma_a_few_times_below_the_noise_sizes_cauchy_std_by_the_data():
    """Noise 8 times the stated sigma: Cauchy's M-estimator scale said a variance factor of ~40 where
    the noise's is 64, under the 100 from which the data's own scale took over (the robust-loss audit:
    coverage 0.70 at 2 sigma, no warning). From a data scale of 4 (twice the stated noise) up, the larger
    one sizes std, with a warning."""
    from calib.robust import robust_variance_factor

    rng = np.random.default_rng(32)
    robot = random_robot(rng, kinds="RRRRRR", kind="P", n_tools=3)
    truth = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 120)
    data = synthesize(robot, truth, q, rng.uniform(-30, 30, q.shape), rng.integers(0, 3, 120), rng, noise=True)
    small = replace(robot, measurement=replace(robot.measurement, sigma_p=robot.measurement.sigma_p / 8))
    res = calibrate(small, data, CalibrationOptions(loss="cauchy"))
    text = next(w for w in res.warnings if w.startswith("the median pose residual is"))
    assert "understates the noise" in text
    r = CalibrationModel(small, data).residual(res.beta)
    assert res.variance_factor == pytest.approx(robust_variance_factor(r, 3, 3), rel=1e-9)
    assert 40 < res.variance_factor < 90  # the noise's 64, a little less with the leverage
    clean = calibrate(robot, data, CalibrationOptions(loss="cauchy"))  # at the stated noise: no such warning
    assert not any(w.startswith("the median pose residual is") for w in clean.warnings)


def test_weights_that_do_not_settle_far_from_where_they_head_are_not_converged(tmp_path):
    """Cauchy, sigma stated 10 times too small, 10 % blunders (the robust-loss audit's data): the IRLS
    weights did not settle in 100 reweightings, the estimate still moving (d6 0.39-0.56 sigma more by
    1000), and the result said "converged", exit 0. The reweightings' geometric tail is measured in
    sigma; beyond the stopped-short bound (0.1) it is not converged, exit 3."""
    from calib.data import load_measurements
    from calib.robot import load_robot
    from fkcal.cli import main

    here = Path(__file__).parent / "data" / "robust_unsettled"
    robot = load_robot(here / "robot.toml")
    res = calibrate(robot, load_measurements(here / "cal.csv", robot), CalibrationOptions(loss="cauchy"))
    assert not res.converged and res.code is Status.MAX_ITERATIONS
    assert "the IRLS weights did not settle in 100 reweightings (their moves leave d6" in res.status
    moved = float(res.status.split("leave d6 ")[1].split(" sigma")[0])
    assert moved > 0.1
    assert main(["calibrate", "--robot", str(here / "robot.toml"), "--data", str(here / "cal.csv"), "--loss",
                 "cauchy", "--out", str(tmp_path / "r.json")]) == 3


def test_blunders_a_robust_loss_down_weights_neither_free_a_parameter_nor_blame_the_sigmas():
    """IRISS PZ data, theta3 true at nominal, 5 of 60 rows 2 mm off in x, Huber: the re-analysis at the
    estimate took B from the unweighted residual, which the blunders dominate, and freed theta3 (12 of 20
    replicates); the noise-ratio warning summed Huber-weighted rows (a blunder still adds k |r|) and blamed
    sigma_p / sigma_z in every replicate (the review audit). Both now read the data the M-estimator uses:
    IRLS-weighted rows for the re-analysis, the median pose of each kind for the ratio."""
    from calib.robot import load_robot
    from scenes import scene_dir

    robot = load_robot(scene_dir("iriss") / "robot.toml")
    layout = ParameterLayout.for_robot(robot)
    truth = perturbed_truth(robot, np.random.default_rng(7))
    truth[layout.index["theta3"]] = layout.nominal(robot)[layout.index["theta3"]]
    freed = warned = 0
    for k in range(20):
        rng = np.random.default_rng(200 + k)
        data = synthesize(robot, truth, random_configs(robot, rng, 60), None, np.zeros(60, int), rng, noise=True)
        p = data.p.copy()
        p[rng.choice(60, 5, replace=False), 0] += 2e-3
        res = calibrate(robot, replace(data, p=p), CalibrationOptions(loss="huber"))
        freed += "theta3" in res.refreed
        warned += any(w.startswith("the position rows fit the stated noise") for w in res.warnings)
        assert len(res.outliers) >= 5
    assert freed <= 2 and warned == 0, (freed, warned)
