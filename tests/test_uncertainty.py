"""Uncertainty under model error (issue 13, item 4): sandwich covariance (3.26),
bootstrap over configurations, leave-configurations-out cross-validation.

Worlds: the AR-607-size bench robot measured by calib's own model (tests/worlds.py),
9 rows (3 tools x 3 payloads) per configuration, optionally with the unmodeled errors of
scenes/ar607 (cyclic transmission error, tool-mount offsets); ``amplitude_scale`` 3
makes the model error dominate the noise. Tolerances are derived in each docstring.
"""

import json
import math

import numpy as np
import pytest
from conftest import perturbed_truth, random_configs, random_robot, synthesize
from worlds import FIXED, make_world

from calib.bench import bench_problem
from calib.errors import ParameterError
from calib.identify import CalibrationOptions, calibrate
from calib.metrics import direction_errors, position_errors
from calib.model import CalibrationModel
from calib.robust import normal_inverse
from calib.solvers import SolverOptions
from calib.uncertainty import Refit, configurations, cross_validate, fold_labels


def _free_kin(res):
    names = [n for n in res.free if not n.startswith("ct_")]
    return names, np.array([res.names.index(n) for n in names])


def test_configurations_and_folds_keep_rows_sharing_q_together():
    world = make_world(0, False)
    data = world.measure(np.random.default_rng(1), 23)
    groups = configurations(data.q)
    assert groups.max() + 1 == 23 and np.array_equal(groups, np.repeat(np.arange(23), 9))
    shuffled = data.subset(np.random.default_rng(2).permutation(data.n_poses))
    g = configurations(shuffled.q)
    for c in range(23):  # a label is exactly the rows with one q
        assert np.all(shuffled.q[g == c] == shuffled.q[g == c][0])
    folds = fold_labels(shuffled, 5, np.random.default_rng(3))
    for c in range(23):
        assert np.unique(folds[g == c]).size == 1
    sizes = np.bincount(folds) // 9
    assert sorted(sizes) == [4, 4, 5, 5, 5]
    np.testing.assert_array_equal(folds, fold_labels(shuffled, 5, np.random.default_rng(3)))
    assert not np.array_equal(folds, fold_labels(shuffled, 5, np.random.default_rng(4)))
    with pytest.raises(Exception, match="cv"):
        fold_labels(shuffled, 24, np.random.default_rng(3))


def test_sandwich_equals_crb_when_the_model_is_exact():
    """Exact model, Gaussian noise at the stated sigma: E[sandwich] = CRB (the leverage-
    corrected meat is unbiased, calib/uncertainty.py). Its sampling error per parameter
    j: the meat is a sum over configurations c of squares of Gaussians with variances
    v_cj = (A^-1 J_c^T J_c A^-1)_jj, so the relative sd of the variance is
    sqrt(2 sum_c v_cj^2) / sum_c v_cj = sqrt(2 / G_eff,j), half that for the std; 4 of
    them (plus 2 % for linearization) bound each parameter's ratio."""
    world = make_world(1, False)
    data = world.measure(np.random.default_rng(10), 120)
    res = calibrate(world.robot, data, CalibrationOptions(fix=FIXED))
    idx = np.array([res.names.index(n) for n in res.free])
    _, J = CalibrationModel(world.robot, data).jacobian(res.beta, idx)
    A_inv = normal_inverse(J.T @ J).inverse
    rows = np.repeat(configurations(data.q), 3)
    v = np.array([np.diag(A_inv @ J[rows == c].T @ J[rows == c] @ A_inv) for c in np.unique(rows)])
    g_eff = v.sum(0) ** 2 / (v**2).sum(0)
    tol = 4 * 0.5 * np.sqrt(2 / g_eff) + 0.02
    ratio = np.array([res.std_sandwich[n] / res.std_apriori[n] for n in res.free])
    assert np.all(np.abs(ratio - 1) < tol), dict(zip(res.free, np.round(ratio, 3), strict=True))
    assert abs(np.median(ratio) - 1) < 0.1


def _monte_carlo(world, experiments, options):
    """Calibrate on each data set; returns estimates and the sandwich/apriori/posteriori stds."""
    est, sw, ap, post = [], [], [], []
    for data in experiments:
        res = calibrate(world.robot, data, options)
        names, idx = _free_kin(res)
        est.append(res.beta[idx])
        sw.append([res.std_sandwich[n] for n in names])
        ap.append([res.std_apriori[n] for n in names])
        post.append([res.std[n] for n in names])
    rms = lambda s: np.sqrt(np.mean(np.square(s), axis=0))  # noqa: E731
    return np.std(est, axis=0, ddof=1), rms(sw), rms(ap), rms(post), names


M_MC = 150
# The Monte-Carlo std of M estimates has relative sd 1/sqrt(2 (M - 1)) = 5.8 %; 4 of
# them plus 5 % (finite-G bias of a sandwich from 40 configurations, linearization).
TOL_MC = 4 / np.sqrt(2 * (M_MC - 1)) + 0.05


def test_sandwich_tracks_the_spread_of_the_estimate_under_unmodeled_error():
    """Unmodeled errors 3x the AR-607 defaults: over M fresh experiments (new
    configurations, new noise, one world), the rms sandwich std matches the Monte-Carlo
    std of the estimate; the CRB sigma (stated noise) and the a-posteriori sigma do not:
    they cover the noise only (issue 13: 'sigma overconfident under model error')."""
    world = make_world(0, True, amplitude_scale=3.0)
    rng = np.random.default_rng(5)
    mc, sw, ap, post, names = _monte_carlo(world, (world.measure(rng, 40) for _ in range(M_MC)),
                                           CalibrationOptions(fix=FIXED))
    ratio = sw / mc
    assert np.all(np.abs(ratio - 1) < TOL_MC), dict(zip(names, np.round(ratio, 2), strict=True))
    assert abs(np.median(ratio) - 1) < 0.1
    assert np.median(ap / mc) < 0.5 and np.median(post / mc) < 0.75
    assert np.all(sw > ap)


def test_sandwich_tracks_heteroscedastic_noise():
    """Fixed configurations, fresh noise 3x the stated sigma on half of them: the
    sandwich follows the Monte-Carlo std (same tolerance as above); the CRB sigma,
    computed from the stated sigma, is about half of it."""
    world = make_world(2, False)
    G = 40
    base = world.measure(np.random.default_rng(11), G, noise_scale=0.0)
    scale = np.repeat(np.where(np.arange(G) < G // 2, 3.0, 1.0), 9)[:, None]
    rng = np.random.default_rng(6)
    sigma = world.robot.measurement.sigma_p
    experiments = (base.__class__(base.q, base.tau, base.tool, base.p + scale * rng.normal(0, sigma, base.p.shape),
                                  base.directions, base.source, base.rows) for _ in range(M_MC))
    mc, sw, ap, _, names = _monte_carlo(world, experiments, CalibrationOptions(fix=FIXED))
    ratio = sw / mc
    assert np.all(np.abs(ratio - 1) < TOL_MC), dict(zip(names, np.round(ratio, 2), strict=True))
    assert np.all(sw > 1.5 * ap)


def test_bootstrap_std_matches_monte_carlo_and_sandwich():
    """Model-exact world, 40 fixed configurations. Monte-Carlo std over M = 150 fresh
    noise draws vs the bootstrap (K = 200 replicates over configurations) of one data
    set. Relative sd of the comparison: 1/sqrt(2K) (bootstrap replicates) + 1/sqrt(2(M-1))
    (Monte Carlo) + the data set's own sampling error of a std, 1/sqrt(2 G_eff) with
    G_eff <= 40 configurations (as for the sandwich): per parameter the bound is 4 sd
    of the quadrature sum, the median over parameters within 15 %. Against the sandwich
    of the same data set the data-set error cancels: 4/sqrt(2K) + 10 % (the bootstrap
    re-solves the nonlinear problem; the sandwich is its linearization)."""
    world = make_world(3, False)
    G, K = 40, 200
    base = world.measure(np.random.default_rng(12), G, noise_scale=0.0)
    rng = np.random.default_rng(7)
    sigma = world.robot.measurement.sigma_p
    fresh = lambda: base.__class__(base.q, base.tau, base.tool, base.p + rng.normal(0, sigma, base.p.shape),  # noqa: E731
                                   base.directions, base.source, base.rows)
    mc, _, _, _, names = _monte_carlo(world, (fresh() for _ in range(M_MC)), CalibrationOptions(fix=FIXED))
    res = calibrate(world.robot, fresh(), CalibrationOptions(fix=FIXED, bootstrap=K, seed=1))
    boot = np.array([res.std_bootstrap[n] for n in names])
    sw = np.array([res.std_sandwich[n] for n in names])
    ratio = boot / mc
    tol = 4 * np.sqrt(1 / (2 * K) + 1 / (2 * (M_MC - 1)) + 1 / (2 * G))
    assert np.all(np.abs(ratio - 1) < tol), dict(zip(names, np.round(ratio, 2), strict=True))
    assert abs(np.median(ratio) - 1) < 0.15
    assert np.all(np.abs(boot / sw - 1) < 4 / np.sqrt(2 * K) + 0.10), np.round(boot / sw, 2)


def test_bootstrap_resamples_configurations_not_rows():
    """Under model error the 9 rows of a configuration share their unmodeled error: a
    row bootstrap would treat them as independent and shrink the std by up to sqrt(9).
    The configuration bootstrap matches the sandwich (clustered the same way) within the
    bootstrap's 4/sqrt(2K) + 10 %, and exceeds the a-posteriori sigma."""
    world = make_world(0, True, amplitude_scale=3.0)
    res = calibrate(world.robot, world.measure(np.random.default_rng(8), 40),
                    CalibrationOptions(fix=FIXED, bootstrap=100, seed=3))
    names, _ = _free_kin(res)
    boot = np.array([res.std_bootstrap[n] for n in names])
    sw = np.array([res.std_sandwich[n] for n in names])
    post = np.array([res.std[n] for n in names])
    assert np.all(np.abs(boot / sw - 1) < 4 / np.sqrt(200) + 0.10), np.round(boot / sw, 2)
    assert np.median(boot / post) > 1.3


def test_same_seed_same_numbers():
    world = make_world(4, True)
    data = world.measure(np.random.default_rng(9), 30)
    opts = dict(fix=FIXED, bootstrap=20, cv=4)
    a = calibrate(world.robot, data, CalibrationOptions(**opts, seed=5)).to_json()
    b = calibrate(world.robot, data, CalibrationOptions(**opts, seed=5)).to_json()
    c = calibrate(world.robot, data, CalibrationOptions(**opts, seed=6)).to_json()
    for key in ("std_bootstrap", "cross_validation", "std_sandwich", "rows"):
        assert a[key] == b[key]
    assert a["std_bootstrap"] != c["std_bootstrap"] and a["cross_validation"] != c["cross_validation"]
    assert a["cross_validation"]["folds"] == 4


@pytest.mark.parametrize("unmodeled", [True, False])
def test_cross_validation_predicts_the_validation_error(unmodeled):
    """5-fold leave-configurations-out CV on 40 configurations vs the rms on 60 fresh
    configurations from the same world: within +-25 % for every seed (issue 13)."""
    ratios = []
    for seed in range(5):
        world = make_world(seed, unmodeled)
        rng = np.random.default_rng(100 + seed)
        data, val = world.measure(rng, 40), world.measure(rng, 60)
        res = calibrate(world.robot, data, CalibrationOptions(fix=FIXED, cv=5, seed=seed), validation=val)
        cv = res.cross_validation
        assert cv.folds == 5 and cv.failed == 0 and cv.direction_rms_rad is None
        ratios.append(cv.position_rms_m / res.residuals["validation"]["position_rms_m"])
    assert np.all(np.abs(np.array(ratios) - 1) < 0.25), np.round(ratios, 3)


def test_each_fold_is_scored_with_its_own_training_calibration():
    """A PZ robot, one row per configuration: fold f's held-out rows are predicted with
    the CT and kinematics of a full calibration (from nominal, as a user would run it)
    on the other folds, not re-registered to the held-out rows; direction rms reported."""
    rng = np.random.default_rng(21)
    robot = random_robot(rng, kinds="RRRRR", kind="PZ", n_tools=2)
    truth = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 60)
    data = synthesize(robot, truth, q, rng.uniform(-40, 40, q.shape), rng.integers(0, 2, 60), rng, noise=True)
    res = calibrate(robot, data)
    spec = Refit(robot, np.array([res.names.index(n) for n in res.free]), "nested", "exact", SolverOptions())
    cv = cross_validate(spec, data, res.beta, 4, np.random.default_rng(0))
    folds = fold_labels(data, 4, np.random.default_rng(0))
    pos, ang = [], []
    for f in range(4):
        train, held = data.subset(folds != f), data.subset(folds == f)
        user = calibrate(robot, train, CalibrationOptions(fix=res.fixed))
        pred = CalibrationModel(robot, held).predict(user.beta)
        pos.append(position_errors(pred, held))
        ang.append(direction_errors(pred, held))
        assert cv.fold_position_rms_m[f] == pytest.approx(np.sqrt(np.mean(pos[-1] ** 2)), rel=1e-6)
    assert cv.position_rms_m == pytest.approx(np.sqrt(np.mean(np.concatenate(pos) ** 2)), rel=1e-6)
    assert cv.direction_rms_rad == pytest.approx(np.sqrt(np.mean(np.concatenate(ang) ** 2)), rel=1e-6)


def test_options_are_checked():
    for bad in (dict(bootstrap=-1), dict(cv=1), dict(bootstrap=1), dict(seed=-3), dict(cv=2.5), dict(bootstrap=True)):
        with pytest.raises(ParameterError):
            CalibrationOptions(**bad)


def test_null_space_parameters_get_no_finite_sandwich_or_bootstrap_std():
    """fix="none" on the bench robot: d1 with ct_z (and more) are exactly dependent; the
    pseudo-inverse would report a small finite std there (and 0.0 before it). They are
    inf (JSON null); identifiable parameters keep finite values."""
    robot, data, _ = bench_problem(0)
    res = calibrate(robot, data, CalibrationOptions(fix="none", bootstrap=5))
    out = json.loads(json.dumps(res.to_json(), allow_nan=False))
    assert out["std_sandwich"]["d1"] is None and out["std_bootstrap"]["d1"] is None
    assert out["std_sandwich"]["ct_z"] is None
    finite = [v for v in out["std_sandwich"].values() if v is not None]
    assert out["std_sandwich"]["a1"] is not None and min(finite) > 0


def test_sandwich_of_configurations_with_many_rows_is_the_cr2_formula_without_an_m_by_m_eigh(monkeypatch):
    """A tracker logging each static pose many times makes clusters of thousands of rows: one
    eigh of each (size x size) I - H_cc took 33 s and 1.6 GB for 20,000 rows and did not end
    for 100,000 (the file-contract audit). H_cc has rank <= n, so the correction comes from a
    thin SVD; it must equal the eigh formula (3.26 with CR2)."""
    from calib.robust import normal_inverse, weighted_normal_matrix
    from calib.uncertainty import sandwich

    rng = np.random.default_rng(3)
    n, block, G, per = 8, 3, 6, 20  # clusters of 60 rows > n
    J = rng.normal(size=(G * per * block, n))
    r = rng.normal(size=G * per * block)
    groups = np.repeat(np.arange(G), per)
    A_inv = normal_inverse(weighted_normal_matrix(J, block, None)).inverse
    B = np.zeros((n, n))
    for c in range(G):
        rows = np.flatnonzero(np.repeat(groups, block) == c)
        lam, V = np.linalg.eigh(np.eye(rows.size) - J[rows] @ A_inv @ J[rows].T)
        g = J[rows].T @ (V @ ((V.T @ r[rows]) / np.sqrt(np.where(lam > 1e-6, lam, 1.0))))
        B += np.outer(g, g)
    reference = A_inv @ B @ A_inv
    seen = []
    eigh = np.linalg.eigh
    monkeypatch.setattr(np.linalg, "eigh", lambda M: seen.append(M.shape[-1]) or eigh(M))
    got = sandwich(r, J, groups, block).covariance
    assert np.allclose(got, reference, rtol=1e-10, atol=0)
    assert max(seen) <= n, seen


def test_rows_of_each_configuration_are_found_by_one_sort():
    """_rows_of(groups)[c] is np.flatnonzero(groups == c) for every label, empty ones included
    (it was that scan per label: quadratic in the configurations)."""
    from calib.uncertainty import _rows_of

    rng = np.random.default_rng(0)
    g = rng.permutation(np.repeat(np.arange(300), 3))
    g[g == 7] = 0  # label 7 empty
    rows = _rows_of(g)
    assert len(rows) == 300
    for c in range(300):
        np.testing.assert_array_equal(rows[c], np.flatnonzero(g == c))


def test_an_ill_conditioned_parameter_has_a_sandwich_std_as_large_as_its_covariance_std():
    """At condition numbers between 1e6 and 1e9 the covariance (SVD of R, 1e-9) gave d2 and d3 of
    a calibrated AR-607 file a finite 21 m while the sandwich (eigenvalues of J^T J, 1e-12 ~ 1e-6
    of the singular values) dropped that direction: d2, d3 "unidentifiable" there, and theta2,
    theta3 a sandwich std of 25-42 urad against a covariance std of 28 mrad (the recalibration
    audit). The least-squares sandwich now takes the covariance's rank test."""
    from dataclasses import replace

    from calib.bench import BENCH_FIXED, bench_truth
    from calib.data import Measurements
    from calib.kinematics import tool_poses
    from calib.parameters import ParameterLayout, transform_from_ct

    rng = np.random.default_rng(5)
    robot, beta = bench_truth(rng)
    layout = ParameterLayout.for_robot(robot)
    beta[layout.index["alpha2"]] = 3.7e-4  # the calibrated pair: 0.02 deg from parallel
    tilted = replace(robot, joints=(robot.joints[0], replace(robot.joints[1], alpha=3.7e-4), *robot.joints[2:]))
    lo, hi = robot.joint_limits.T
    q = np.repeat(rng.uniform(0.6 * lo, 0.6 * hi, size=(27, 6)), 9, axis=0)
    tool = np.tile(np.repeat(np.arange(3), 3), 27)
    tau = 30.0 * rng.uniform(0.1, 0.6, size=q.shape) * np.cos(q)
    poses = tool_poses(tilted, beta[layout.kinematic], q, tau, tool)
    T = transform_from_ct(beta[layout.ct], robot.measurement.euler)
    p = poses.p @ T[:3, :3].T + T[:3, 3] + rng.normal(0, robot.measurement.sigma_p, (q.shape[0], 3))
    data = Measurements(q, tau, tool, p, np.zeros((q.shape[0], 0, 3)), source="tilted")
    res = calibrate(tilted, data, CalibrationOptions(fix=tuple(n for n in BENCH_FIXED if n != "d2")))
    assert 1e6 < res.conditioning["condition_number"] < 1e9
    assert np.isfinite(res.std["d2"]) and res.std["d2"] > 1.0  # metres: free, but only through the tilt
    for name, s in res.std.items():
        assert np.isfinite(s) == np.isfinite(res.std_sandwich[name]), name
        if np.isfinite(s):
            assert 0.2 < res.std_sandwich[name] / s < 5, (name, s, res.std_sandwich[name])


def test_the_r_factor_inverse_is_the_normal_matrix_s_where_both_see_full_rank(rng):
    from calib.identifiability import TOL_SINGULAR, r_factor
    from calib.robust import r_factor_inverse

    J = rng.normal(size=(200, 7)) * rng.uniform(0.01, 100.0, 7)
    a, b = r_factor_inverse(r_factor(J), TOL_SINGULAR), normal_inverse(J.T @ J)
    np.testing.assert_allclose(a.inverse, b.inverse, rtol=1e-9, atol=0)
    assert not a.null.any() and not b.null.any()
    wide = r_factor_inverse(J[:4], TOL_SINGULAR)  # fewer rows than columns: 3 directions unseen
    assert wide.null.sum() >= 3
    np.testing.assert_allclose(J[:4] @ wide.inverse @ J[:4].T, np.eye(4), atol=1e-9)  # a pseudo-inverse


def _six_joint_p(seed: int, n: int, scale: float = 1.0):
    """A 6R P robot, one row per configuration: 27 free parameters (N_min 9), no torques."""
    rng = np.random.default_rng(seed)
    robot = random_robot(rng, kinds="RRRRRR", kind="P", n_tools=1)
    truth = perturbed_truth(robot, rng, scale)
    q = random_configs(robot, rng, n)
    return robot, synthesize(robot, truth, q, None, np.zeros(n, int), rng, noise=True)


def test_folds_and_resamples_that_cannot_determine_the_model_are_not_scored():
    """10 poses, 30 equations for 27 parameters: a 2-fold training set has 15 and a resample
    about 20 (repeats). Re-solved from the estimate they kept what they cannot see, so the CV
    was the estimate fitted to the held-out rows (1e-15 m on exact-fit data, audit F) and the
    bootstrap 3-6 times too small (audit H): now the folds are not scored and the bootstrap
    is null, each with a warning; 60 poses are unaffected."""
    robot, data = _six_joint_p(31, 60)
    small = calibrate(robot, data.subset(np.arange(10)), CalibrationOptions(cv=2, bootstrap=20, seed=1))
    assert small.cross_validation is None and small.std_bootstrap is None
    assert any("none of the 2 folds" in w for w in small.warnings)
    assert any("20 of 20 replicates could not determine" in w and "std_bootstrap is null" in w
               for w in small.warnings)
    large = calibrate(robot, data, CalibrationOptions(cv=3, bootstrap=10, seed=1))
    assert large.cross_validation.undetermined == 0 and large.cross_validation.failed == 0
    assert large.to_json()["cross_validation"]["undetermined_folds"] == 0
    assert all(math.isfinite(v) for v in large.std_bootstrap.values())
    assert not any("could not determine" in w for w in large.warnings)


def test_an_exact_fit_has_no_sandwich_and_says_so():
    """0 dof (9 poses, 27 equations, 27 parameters): the residuals are rounding, so std_sandwich
    was 1e-16 m (audits F, H); now null with a warning. A cost above the noise there is a point
    the solver could not leave: a nominal 300 times Table 6.1's errors off ended "converged" at
    a cost of 1.9e3 over 27 equations; it is a suspected local minimum now."""
    robot, data = _six_joint_p(31, 9)
    res = calibrate(robot, data)
    assert res.converged and res.to_json()["final_cost"] < 1e-12
    assert all(v is None for v in res.to_json()["std_sandwich"].values())
    assert any(w.startswith("0 degrees of freedom: 27 equations") for w in res.warnings)
    robot, far = _six_joint_p(31, 9, scale=300)
    res = calibrate(robot, far)
    assert res.status.startswith("local minimum suspected") and not res.converged
    assert "0 degrees of freedom, where a regular estimate fits the data exactly" in res.status


def test_a_sandwich_of_one_or_two_configurations_is_null_and_of_few_rough():
    """The scores of the configurations add up to zero at the optimum: one configuration's is
    zero (std_sandwich 1.75e-7 m where std was 304 m, audit H), two are one score twice."""
    world = make_world(0, False)
    for G, null, rough in ((1, True, False), (2, True, False), (4, False, True), (20, False, False)):
        res = calibrate(world.robot, world.measure(np.random.default_rng(3), G), CalibrationOptions(params="ct"))
        assert all(math.isinf(v) for v in res.std_sandwich.values()) == null
        assert all(math.isfinite(v) for v in res.std_sandwich.values()) == (not null)
        assert any(w.startswith("std_sandwich is null") for w in res.warnings) == null
        assert any(w.startswith(f"std_sandwich rests on {G} configurations") for w in res.warnings) == rough


def test_a_subset_that_loses_only_what_the_data_barely_see_is_still_solved():
    """--fix none on the AR-607-like bench, 10 configurations: the parallel axes' d2, d3 (scaled
    CRB ~1e16) fell under the rank test in most folds and replicates, so the CV rested on one fold
    and std_bootstrap was null, though those folds' held-out errors equal --fix auto's (audit L)."""
    world = make_world(0, False)
    data = world.measure(np.random.default_rng(4), 10)
    res = calibrate(world.robot, data, CalibrationOptions(fix="none", cv=3, bootstrap=20, seed=0))
    assert res.cross_validation.undetermined == 0 and len(res.cross_validation.fold_position_rms_m) == 3
    assert res.std_bootstrap is not None and not any("could not determine" in w for w in res.warnings)
    assert any(w.startswith("std_bootstrap rests on 10 configurations") for w in res.warnings)
    auto = calibrate(world.robot, data, CalibrationOptions(fix=FIXED, cv=3, bootstrap=20, seed=0))
    np.testing.assert_allclose(res.cross_validation.fold_position_rms_m, auto.cross_validation.fold_position_rms_m,
                               rtol=1e-4)
