"""Honest answers (issue 13 items 1, 2, 3, 6, 7): no finite sigma for what the data
cannot determine, a warning for ill-conditioned designs, no "converged" for a local
minimum, re-analysis at the estimate, and no silent model changes."""

import dataclasses
import json
import math

import numpy as np
import pytest
from conftest import perturbed_truth, random_configs, random_robot, synthesize

from calib.bench import BENCH_FIXED, bench_problem
from calib.data import Measurements, parse_measurements
from calib.errors import DataError, ParameterError
from calib.identify import (
    LOCAL_MINIMUM_FACTOR,
    SCALED_CRB_WARNING,
    CalibrationOptions,
    calibrate,
    check_joint_sigma,
)
from calib.parameters import ParameterLayout
from calib.solvers import SolverOptions, Status


@pytest.fixture(scope="module")
def bench():
    return bench_problem(0)


@pytest.fixture(scope="module")
def auto_result(bench):
    robot, data, _ = bench
    return calibrate(robot, data, CalibrationOptions())


# ----------------------------------------------------------------- item 1: singular covariance
def test_fix_none_gives_infinite_sigma_to_the_base_group(bench, auto_result):
    """AR-607-like data with nothing fixed: d1 and theta1 slide/turn with the base frame
    (5.3.3), so their CRB is infinite (3.40); d2 is nearly dependent on d3 (parallel
    axes, 5.3.1; alpha2 of the truth 0.2 deg off zero) and must be flagged too."""
    robot, data, _ = bench
    res = calibrate(robot, data, CalibrationOptions(fix="none"))
    assert res.converged, res.status
    for name in ("d1", "theta1"):
        assert res.std[name] == math.inf and res.std_apriori[name] == math.inf
    # d2: infinite, or finite and flagged ill-conditioned with a sigma of metres.
    assert res.std["d2"] == math.inf or res.conditioning["scaled_crb"]["d2"] > SCALED_CRB_WARNING
    assert any("d2" in w and "ill-conditioned" in w for w in res.warnings) or res.std["d2"] == math.inf
    text = next(w for w in res.warnings if "cannot determine" in w)
    assert "d1" in text and "theta1" in text and "{d1, ct_x, ct_y, ct_z}" in text and "theta1, ct_r1" in text
    # Never an exactly-zero sigma for a free parameter (the old pseudo-inverse gave them).
    assert all(s > 0 for s in res.std_apriori.values())
    # The estimate does not run off along the null direction (d1 = 3e7 m before).
    layout = ParameterLayout.for_robot(robot)
    assert res.beta[layout.index["d1"]] == pytest.approx(res.nominal[layout.index["d1"]], abs=1e-9)
    out = json.loads(json.dumps(res.to_json(), allow_nan=False))
    assert out["std"]["d1"] is None and out["std_apriori"]["theta1"] is None
    assert out["conditioning"]["condition_number"] is None  # singular
    k = res.free.index("d1")
    assert all(v is None for v in out["covariance"][k])
    assert set(out["conditioning"]["unidentifiable"]) >= {"d1", "theta1"}


def test_identifiable_sigma_does_not_depend_on_how_the_null_space_is_removed(bench, auto_result):
    """Fixing only d2 leaves {d1, theta1} with CT in the null space. The kinematic
    parameters are estimable functions: their estimate and sigma equal those of the
    fix=auto run (which fixes d1, theta1, d2) to rounding, since the degrees of freedom
    count the rank, not the free names."""
    robot, data, _ = bench
    res = calibrate(robot, data, CalibrationOptions(fix=("d2",)))
    a = auto_result
    kin = [n for n in a.free if not n.startswith("ct_")]
    for n in kin:
        assert math.isfinite(res.std[n])
        assert res.std[n] == pytest.approx(a.std[n], rel=1e-9), n
        assert abs(res.params[n] - a.params[n]) < 1e-6 * a.std[n], n
    assert res.variance_factor == pytest.approx(a.variance_factor, rel=1e-9)


# ----------------------------------------------------------------- item 2: conditioning
def _jittered(robot, truth, rng, n=60, eps=1e-4):
    q0 = 0.5 * random_configs(robot, rng, 1)
    q = q0 + rng.normal(0, eps, (n, robot.n_joints))
    return synthesize(robot, truth, q, rng.uniform(-40, 40, q.shape), rng.integers(0, len(robot.tools), n), rng,
                      noise=True)


def test_jittered_poses_trigger_the_conditioning_warning(bench):
    robot, _, truth = bench
    rng = np.random.default_rng(5)
    res = calibrate(robot, _jittered(robot, truth, rng))
    c = res.to_json()["conditioning"]
    assert c["scaled_crb_max"] > SCALED_CRB_WARNING and c["scaled_crb_worst"] in res.free
    assert c["condition_number"] > 1e3
    text = next(w for w in res.warnings if w.startswith("ill-conditioned"))
    assert "fix them, or measure more spread poses" in text and c["scaled_crb_worst"] in text


def test_spread_poses_do_not_trigger_it(auto_result):
    c = auto_result.to_json()["conditioning"]
    assert 1.0 <= c["scaled_crb_max"] < SCALED_CRB_WARNING / 100  # 3.39: >= 1
    assert 1.0 <= c["condition_number"] < 1e3
    assert not any("ill-conditioned" in w for w in auto_result.warnings)


# ----------------------------------------------------------------- item 3: local minimum
def test_generic_from_zero_ct_is_a_suspected_local_minimum(bench):
    robot, data, _ = bench
    res = calibrate(robot, data, CalibrationOptions(scheme="generic", fix=BENCH_FIXED, ct_guess=np.zeros(6)))
    assert res.solve.converged  # a stopping rule was met ...
    assert res.code is Status.LOCAL_MINIMUM_SUSPECTED and not res.converged  # ... but it is no calibration
    assert res.variance_factor > LOCAL_MINIMUM_FACTOR and res.chi2_p < 1e-6
    assert res.to_json()["status"] == "local_minimum_suspected" and res.to_json()["converged"] is False
    assert any("nested scheme" in w and "registration" in w for w in res.warnings)


@pytest.mark.parametrize("loss", ["huber", "cauchy", "soft_l1"])
def test_a_robust_loss_does_not_hide_a_local_minimum(bench, loss):
    """The robust (weighted) cost grows only linearly or logarithmically with the residuals, so the
    chi-square test on it never tripped: a CT guess 2 rad off 'converged' 58 mm from the truth (the
    honesty audit). The median pose's residual decides."""
    robot, data, _ = bench
    res = calibrate(robot, data, CalibrationOptions(scheme="generic", fix=BENCH_FIXED, ct_guess=np.zeros(6), loss=loss))
    assert res.code is Status.LOCAL_MINIMUM_SUSPECTED and not res.converged
    assert "the median pose's residual is" in res.status
    assert calibrate(robot, data, CalibrationOptions(fix=BENCH_FIXED, loss=loss)).converged  # from a good start


def test_outlier_rows_do_not_hide_a_local_minimum(bench):
    """Any flagged row took a rejected chi-square test for blunders: a CT guess 2 rad off with four
    blunders in the data ended 'converged' (cost 2.35e9 against the optimum's 1.40e6)."""
    from dataclasses import replace

    robot, data, _ = bench
    p = data.p.copy()
    p[[5, 40, 90]] += np.array([0.5, -0.5, 0.5])  # three gross blunders, flagged even in the stuck fit
    blundered = replace(data, p=p)
    stuck = calibrate(robot, blundered, CalibrationOptions(scheme="generic", fix=BENCH_FIXED, ct_guess=np.zeros(6)))
    assert stuck.to_json()["outliers"]  # rows flagged ...
    assert stuck.code is Status.LOCAL_MINIMUM_SUSPECTED and not stuck.converged  # ... and still no calibration
    p = data.p.copy()
    p[[5, 40, 90, 150]] += np.array([0.02, -0.01, 0.005])  # 5-20 mm blunders on four rows, a good start
    fine = calibrate(robot, replace(data, p=p), CalibrationOptions(fix=BENCH_FIXED))
    assert fine.converged and fine.code is not Status.LOCAL_MINIMUM_SUSPECTED  # the blunders, said as such
    assert sum("their blunders dominate the cost" in w for w in fine.warnings) == 1
    p[[5, 40, 90, 150]] += np.array([0.03, -0.03, 0.03])  # 50 mm: past the chi-square limit, exempted, said once
    gross = calibrate(robot, replace(data, p=p), CalibrationOptions(fix=BENCH_FIXED))
    assert gross.converged and gross.variance_factor > LOCAL_MINIMUM_FACTOR
    assert sum("their blunders dominate the cost" in w for w in gross.warnings) == 1


@pytest.mark.parametrize("scheme", ["nested", "generic"])
def test_normal_runs_are_not_flagged(bench, scheme):
    robot, data, _ = bench
    res = calibrate(robot, data, CalibrationOptions(scheme=scheme))
    assert res.converged and res.code is not Status.LOCAL_MINIMUM_SUSPECTED


def test_model_error_of_ten_times_the_noise_is_not_a_local_minimum(bench):
    """Stated sigma_p 10x too small: variance factor ~100, as real data with model error
    can have. The chi-square test rejects, but the fit is honest: not flagged."""
    robot, data, _ = bench
    small = robot.with_measurement(sigma_p=robot.measurement.sigma_p / 10)
    res = calibrate(small, data, CalibrationOptions())
    assert 50 < res.variance_factor < 200 and res.chi2_p < 1e-6
    assert res.converged and res.code is not Status.LOCAL_MINIMUM_SUSPECTED


@pytest.mark.parametrize("factor, warned", [(1.0, False), (1.2, False), (3.0, True)])
def test_residuals_above_the_noise_model_are_said(bench, factor, warned):
    """Stated sigma_p 3x too small: variance factor ~9, chi2_p ~0. Between 2 and 100 nothing had been
    said (the tracker-data audit: a compliance held at 0 by --fix left vf 35.7 with no warning). The
    stated noise, or 1.2x too small (vf ~1.4, under the factor 2), says nothing."""
    robot, data, _ = bench
    res = calibrate(robot.with_measurement(sigma_p=robot.measurement.sigma_p / factor), data, CalibrationOptions())
    said = [w for w in res.warnings if w.startswith("residuals are above the noise model")]
    assert bool(said) == warned, (res.variance_factor, res.warnings)
    if warned:
        assert 5 < res.variance_factor < 15 and res.chi2_p < 1e-6 and res.converged


# ----------------------------------------------------------------- item 6: re-analysis at the estimate
def test_a_parameter_at_nominal_is_not_freed_again_on_noise():
    """IRISS's theta3 (redundant at nominal: it turns the tool about its own axis) with a truth at
    nominal: the re-analysis freed it when (3.50)'s (B / sigma)^2 exceeded the variance factor, which
    noise alone does a third of the time (chi2_1 > 1): 12 of 40 replicates, each then worse than holding
    it (the identifiability audit). With the 99 % point (REFREE_CHI2) noise frees about 1 %."""
    from calib.robot import load_robot
    from scenes import scene_dir

    robot = load_robot(scene_dir("iriss") / "robot.toml")
    layout = ParameterLayout.for_robot(robot)
    truth = perturbed_truth(robot, np.random.default_rng(7))
    truth[layout.index["theta3"]] = layout.nominal(robot)[layout.index["theta3"]]
    freed = 0
    for k in range(40):
        rng = np.random.default_rng(100 + k)
        data = synthesize(robot, truth, random_configs(robot, rng, 60), None, np.zeros(60, int), rng, noise=True)
        freed += "theta3" in calibrate(robot, data, CalibrationOptions()).refreed
    assert freed <= 4  # binomial(40, 0.01): P(> 4) < 1e-4; at the old rule's 0.3, P(<= 4) = 0.002


def test_parameter_fixed_by_the_nominal_symmetry_is_freed_at_the_estimate():
    """Nominal alpha4 = 0 makes joints 4 and 5 parallel, {d4, d5} dependent at nominal
    (5.3.1), so fix=auto fixes d4. The truth has alpha4 = 0.1 rad and d4 4 mm off:
    at the estimate d4 is identifiable and freeing it lowers the MSE (3.50)."""
    rng = np.random.default_rng(100)
    robot = random_robot(rng, kinds="RRRRR", extended=False, kind="P", n_tools=3)
    joints = list(robot.joints)
    joints[3] = dataclasses.replace(joints[3], alpha=0.0)
    robot = dataclasses.replace(robot, joints=tuple(joints))
    layout = ParameterLayout.for_robot(robot)
    truth = perturbed_truth(robot, rng)
    truth[layout.index["alpha4"]] = 0.1
    truth[layout.index["d4"]] += 0.004
    q, qv = random_configs(robot, rng, 60), random_configs(robot, rng, 60)
    data = synthesize(robot, truth, q, rng.uniform(-40, 40, q.shape), rng.integers(0, 3, 60), rng, noise=True)
    val = synthesize(robot, truth, qv, rng.uniform(-40, 40, qv.shape), rng.integers(0, 3, 60), rng, noise=True)
    before = calibrate(robot, data, CalibrationOptions(refree=False), val)
    after = calibrate(robot, data, CalibrationOptions(), val)
    assert "d4" in before.fixed and "d4" in before.identifiability.suggested_fixed
    assert after.refreed == ("d4",) and "d4" in after.free
    k = layout.index["d4"]
    assert abs(after.beta[k] - truth[k]) < 4 * after.std["d4"]
    assert after.residuals["validation"]["position_rms_m"] < 0.9 * before.residuals["validation"]["position_rms_m"]
    out = after.to_json()
    assert out["refreed"] == ["d4"] and out["identifiability_at_estimate"] is not None
    assert "d4" in out["identifiability"]["suggested_fixed"]  # the first analysis is kept
    assert any(w.startswith("d4 freed again") for w in after.warnings)


def test_structural_dependencies_stay_fixed(auto_result):
    """The bench's base frame {d1, theta1} and near-parallel d2 are not freed again."""
    assert auto_result.refreed == () and {"d1", "theta1", "d2"} <= set(auto_result.fixed)


# ----------------------------------------------------------------- item 7: silent model changes
def _without_tau(data):
    return Measurements(data.q, None, data.tool, data.p, data.directions, source="cal.csv")


def test_compliant_robot_without_torques_warns_naming_the_file(bench):
    robot, data, _ = bench
    res = calibrate(robot, _without_tau(data))
    assert any(w.startswith("cal.csv has no torque columns") and "C2" in w for w in res.warnings)
    with pytest.raises(DataError, match=r"^cal\.csv: no torque columns tau1\.\.tau6, but --params ct\+dh\+c"):
        calibrate(robot, _without_tau(data), CalibrationOptions(params="ct+dh+c"))
    # --free naming a C is the same request (it had been exit 0 with a null sigma: the partial-calibration audit)
    with pytest.raises(DataError, match=r"^cal\.csv: no torque columns tau1\.\.tau6, but --free asks for C2; add"):
        calibrate(robot, _without_tau(data), CalibrationOptions(scheme="generic", fix="none", free=("a2", "C2")))


def test_ct_only_is_one_true_statement(bench):
    robot, data, _ = bench
    res = calibrate(robot, data, CalibrationOptions(params="ct"))
    assert res.n_free == 6 and res.iterations == 0 and res.n_iterated == 0
    assert res.code is Status.NO_FREE_PARAMETERS and res.converged
    assert "6 CT parameters are solved in closed form" in res.status
    out = res.to_json()
    assert out["n_free"] == 6 and out["iterations"] == 0


def test_fix_none_counts_only_what_data_could_identify_in_n_min(bench):
    """N_min (4.10) counts what any data could identify: with --fix none (or a list) the structure's
    unidentifiable stay free but use no equations. They were counted: 6 gantry poses that --fix auto
    calibrates were refused under --fix none (the identifiability audit)."""
    from calib.errors import InsufficientDataError
    from calib.identifiability import structural_suggested_fixed
    from calib.model import CalibrationModel

    robot, data, _ = bench
    layout = ParameterLayout.for_robot(robot)
    structural = structural_suggested_fixed(CalibrationModel(robot, data), list(layout.names))
    assert structural == ("d1", "theta1", "d2")
    n_min = math.ceil((layout.n - len(structural)) / 3)
    res = calibrate(robot, data.subset(np.arange(n_min)), CalibrationOptions(fix="none", refree=False,
                                                                               solver=SolverOptions(max_iterations=5)))
    assert res.n_free == layout.n
    with pytest.raises(InsufficientDataError, match=rf"< {layout.n - 3} free parameters \(and 3 unidentifiable by "
                                                    rf"structure\); need at least N_min = {n_min} poses"):
        calibrate(robot, data.subset(np.arange(n_min - 1)), CalibrationOptions(fix="none"))


@pytest.mark.parametrize("scheme", ["nested", "generic"])
def test_scipy_backend_with_fix_none_stays_off_the_null_directions(bench, scheme):
    """``--fix none --solver scipy``: scipy's steps walked the null directions (nested:
    d1 by -5.5e6 m, theta1 by 4.8e7 rad; generic: d2 to 0.49 m along the d2/d3 pair,
    which is exactly dependent at the nominal's parallel axes), costing digits; the
    backend keeps to the row space at the start, as LM does, and so meets LM's answer."""
    robot, data, _ = bench
    layout = ParameterLayout.for_robot(robot)
    lm = calibrate(robot, data, CalibrationOptions(fix="none", scheme=scheme))
    sp = calibrate(robot, data, CalibrationOptions(fix="none", scheme=scheme, solver=SolverOptions(method="scipy")))
    assert sp.converged, sp.status
    for name in ("d1", "theta1", "d2"):
        i = layout.index[name]
        assert sp.beta[i] == pytest.approx(lm.beta[i], abs=1e-6), name
    assert sp.solve.cost == pytest.approx(lm.solve.cost, rel=1e-8)
    assert sp.std["a2"] == pytest.approx(lm.std["a2"], rel=1e-4)


def test_scipy_backend_honours_max_iterations(bench):
    robot, data, _ = bench
    res = calibrate(robot, data, CalibrationOptions(solver=SolverOptions(method="scipy", max_iterations=2)))
    assert res.code is Status.MAX_ITERATIONS and not res.converged and res.iterations <= 2


@pytest.mark.parametrize("sigma", [1e300, -1e-3, float("nan"), 2.0])
def test_joint_sigma_out_of_range_is_rejected(bench, sigma):
    robot, data, _ = bench
    js = np.full(robot.n_joints, 1e-5)
    js[2] = sigma
    with pytest.raises(ParameterError, match=r"^joint sigma of joint 3: expected a finite value in \[0, 1\] rad"):
        calibrate(robot, data, CalibrationOptions(joint_sigma=js))
    with pytest.raises(ParameterError, match="joint sigma: expected 6 values"):
        check_joint_sigma(np.ones(3) * 1e-5, robot)
    np.testing.assert_array_equal(check_joint_sigma(np.full(6, 1e-5), robot), np.full(6, 1e-5))


def _t_csv(rows):
    header = "q1,q2,q3,q4,px,py,pz,zx,zy,zz,xx,xy,xz,yx,yy,yz"
    return header + "\n" + "\n".join(",".join(repr(float(v)) for v in r) for r in rows) + "\n"


@pytest.mark.parametrize(
    "z,what",
    [((1.0, 0.0, 0.0), r"tool x and z axes are not orthogonal \(x\.z = 1\)"),  # z = x
     ((0.0, 0.0, -1.0), r"tool axes x, y, z are not a right-handed frame \(det -1, ")],  # left-handed
)
def test_t_rows_must_be_rotations(z, what):
    rng = np.random.default_rng(1)
    robot = random_robot(rng, kinds="RRRR", kind="T", n_tools=1, compliance=False, extended=False)
    good = [0.1, 0.2, 0.3, 0.4, 1.0, 2.0, 3.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    bad = good[:7] + list(z) + good[10:]
    parse_measurements(_t_csv([good, good]), robot, source="t.csv")
    with pytest.raises(DataError, match=r"^t\.csv, row 3: " + what):
        parse_measurements(_t_csv([good, bad]), robot, source="t.csv")


def test_the_advice_fits_the_scheme_that_ran(bench):
    """A nested run was told to try the nested scheme; a generic run from the registration-based guess
    was told that guess would avoid its local minimum."""
    robot, data, _ = bench
    small = robot.with_measurement(sigma_p=robot.measurement.sigma_p / 30)  # variance factor ~900
    nested = calibrate(small, data, CalibrationOptions())
    (far,) = [w for w in nested.warnings if w.startswith("residuals are far above")]
    assert "try the nested scheme" not in far and "nominal geometry" in far
    stuck = calibrate(robot, data, CalibrationOptions(scheme="generic", fix=BENCH_FIXED, ct_guess=np.zeros(6)))
    (lm,) = [w for w in stuck.warnings if w.startswith("local minimum suspected")]
    assert "registration-based CT guess (the default: no --ct-guess) avoids it" in lm


def test_an_estimate_far_from_the_nominal_is_said(bench):
    """A fit on an equivalent DH branch (a2 -599.5 mm, alpha1 +180 deg) or from a nominal 20 cm off
    wrote its values into the calibrated robot without a word (the honesty audit)."""
    from dataclasses import replace

    robot, data, _ = bench
    joints = list(robot.joints)
    joints[1] = replace(joints[1], a=joints[1].a + 0.2)
    off = replace(robot, joints=tuple(joints))
    res = calibrate(off, data, CalibrationOptions(fix=BENCH_FIXED))
    (far,) = [w for w in res.warnings if w.startswith("estimated far from the robot file's nominal")]
    assert "a2 -200.0 mm" in far
    assert not any(w.startswith("estimated far") for w in calibrate(robot, data, CalibrationOptions()).warnings)


def test_a_robust_fit_with_many_one_sided_outliers_is_no_local_minimum(bench):
    """30 % of the rows 1-50 mm off in +z (a reflector off its nest): the robust nested fit is right,
    but the test read an unweighted registration the outliers pull away and said 'local minimum'
    (the false-alarm audit: median 231 times the noise; the generic scheme, same estimate, passed)."""
    from dataclasses import replace

    robot, data, truth = bench
    rng = np.random.default_rng(7)
    rows = rng.choice(data.n_poses, int(0.3 * data.n_poses), replace=False)
    p = data.p.copy()
    p[rows, 2] += rng.uniform(1e-3, 50e-3, rows.size)
    for scheme in ("nested", "generic"):
        res = calibrate(robot, replace(data, p=p), CalibrationOptions(scheme=scheme, fix=BENCH_FIXED, loss="huber"))
        assert res.converged and res.code is not Status.LOCAL_MINIMUM_SUSPECTED, (scheme, res.status)


def test_tool_axes_reported_the_other_way_are_named():
    """A device reporting the tool axis negated cannot be absorbed by the CT (no rotation negates
    every axis): IRISS's data so ended "converged" at variance factor 508, the warnings blaming the
    nominal and the sigmas (audit H). The registration at nominal of both readings tells them
    apart; the right reading has no such warning."""
    rng = np.random.default_rng(12)
    robot = random_robot(rng, kinds="RRRRR", kind="PZ", n_tools=2)
    truth = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 60)
    data = synthesize(robot, truth, q, rng.uniform(-30, 30, q.shape), rng.integers(0, 2, 60), rng, noise=True)
    flipped = dataclasses.replace(data, directions=-data.directions)
    res = calibrate(robot, flipped)
    assert res.variance_factor > 100  # what the CT cannot absorb
    (said,) = [w for w in res.warnings if "better negated" in w]
    assert "Negate the zx, zy, zz columns" in said
    assert not any("better negated" in w for w in calibrate(robot, data).warnings)


def test_std_sandwich_is_null_where_single_configurations_determine_the_fit():
    """6 configurations x 2 tools of P data (6 rows each) against 30 free parameters: each
    configuration alone determines directions of the fit, where its residuals are zero whatever the
    noise. CR2 could not correct them, and on this data every std_sandwich was 4e-8 to 1.5e-7 of
    std_apriori (the uncertainty audit's arm: up to 3000 times below the CRB): now all null, and said.
    At 30 configurations nothing is nulled."""
    from calib.identify import CalibrationOptions, calibrate

    rng = np.random.default_rng(1047)
    robot = random_robot(rng, "RRRRRR", n_tools=2, kind="P")
    truth = perturbed_truth(robot, rng)
    for n_configs, expect_null in ((6, True), (30, False)):
        q = np.repeat(random_configs(robot, rng, n_configs), 2, axis=0)
        tau = np.repeat(rng.uniform(-30, 30, (n_configs, robot.n_joints)), 2, axis=0)
        tool = np.tile([0, 1], n_configs)
        data = synthesize(robot, truth, q, tau, tool, rng, noise=True)
        result = calibrate(robot, data, CalibrationOptions(fix="auto"))
        finite = {n: s for n, s in result.std_sandwich.items() if math.isfinite(s)}
        said = [w for w in result.warnings if "std_sandwich is null for" in w]
        if expect_null:
            assert finite == {} and said, (finite, result.warnings)
        else:
            assert len(finite) == len(result.free) and not said


@pytest.mark.parametrize("repeats", [1, 10])
def test_a_robust_loss_s_bread_is_no_configuration_determining_the_fit(repeats):
    """Cauchy's bread (from psi') gives H_cc eigenvalues above 1, which the rule above read as
    directions single configurations determine: 31 of 36 std_sandwich nulled on clean data at 10
    configurations (the statistics audit), and 22 of 36 on a log of 12 poses x 10 rows here. The test reads the
    IRLS hat matrix: none nulled, as under least squares."""
    from calib.identify import CalibrationOptions, calibrate

    rng = np.random.default_rng(2)
    robot = random_robot(rng, "RRRRRR", n_tools=3, kind="P")
    truth = perturbed_truth(robot, rng)
    n_configs = 10 if repeats == 1 else 12
    q = np.repeat(random_configs(robot, rng, n_configs), 3 * repeats, axis=0)
    tau = np.repeat(rng.uniform(-30, 30, (n_configs, robot.n_joints)), 3 * repeats, axis=0)
    tool = np.tile(np.arange(3), n_configs * repeats)
    data = synthesize(robot, truth, q, tau, tool, rng, noise=True)
    for loss in ("linear", "cauchy"):
        result = calibrate(robot, data, CalibrationOptions(fix="auto", loss=loss))
        nulled = [n for n, s in result.std_sandwich.items() if not math.isfinite(s) and math.isfinite(result.std[n])]
        assert nulled == [], (loss, nulled)
