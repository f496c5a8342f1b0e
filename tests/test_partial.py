"""Partial calibration (thesis 7.2): start from a previous result, identify only some links,
hold the rest at the prior's values, and say how uncertain the freed parameters really are."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from conftest import random_configs, random_robot, synthesize

from calib.errors import ParameterError
from calib.identify import CalibrationOptions, calibrate
from calib.parameters import ParameterLayout
from calib.prior import Prior, PriorError, load_prior

FREE = ("theta4", "a4", "alpha4", "b4", "beta4")  # the "cartridge": the last link
# DH parameters a PZ device cannot see (base frame 5.3.3, last link 5.3.4): the truth is
# expressed with them at nominal, as the bench's world files do ("canonical").
CANONICAL = ("d1", "theta1", "d4")


def _robot_and_truth(rng: np.random.Generator):
    robot = random_robot(rng, kinds="RRRR", compliance=False, n_tools=1, kind="PZ")
    robot = robot.with_measurement(sigma_p=20e-6, sigma_z=5e-4)
    layout = ParameterLayout.for_robot(robot)
    truth = layout.nominal(robot)
    for k, kind in enumerate(layout.kinds):
        if kind in ("length", "angle") and layout.names[k] not in CANONICAL:
            truth[k] += rng.normal(0, 5e-4 if kind == "length" else 2e-3)
    truth[layout.ct] = [0.3, -0.2, 0.5, 0.4, -0.3, 0.2]
    return robot, layout, truth


def _experiment(seed: int):
    rng = np.random.default_rng(seed)
    robot, layout, truth = _robot_and_truth(rng)
    tool = np.zeros(40, int)
    full = synthesize(robot, truth, random_configs(robot, rng, 40), None, tool, rng, noise=True)
    exchanged = truth.copy()
    for n in FREE:  # a tool exchange changes the last link only
        exchanged[layout.index[n]] += rng.normal(0, 5e-4 if n in ("a4", "b4") else 2e-3)
    after = synthesize(robot, exchanged, random_configs(robot, rng, 40), None, tool, rng, noise=True)
    return robot, layout, full, after, exchanged


def _prior(result, layout) -> Prior:
    return Prior(result.beta, result.free, np.nan_to_num(result.covariance, nan=0.0), result.T_cmm_base, "full")


@pytest.mark.parametrize("seed", [3, 4])
def test_partial_calibration_holds_the_prior_and_recovers_the_exchanged_link(seed):
    robot, layout, full_data, after, truth = _experiment(seed)
    full = calibrate(robot, full_data, CalibrationOptions())
    assert full.converged
    prior = _prior(full, layout)
    part = calibrate(robot, after, CalibrationOptions(scheme="generic", fix="none", prior=prior, free=FREE))
    assert part.converged, part.status
    assert part.free == FREE
    held = [k for k, n in enumerate(layout.names) if n not in FREE]
    np.testing.assert_array_equal(part.beta[held], full.beta[held])  # held at the prior, not at nominal
    assert set(part.held_at_prior) == set(full.free) - set(FREE)
    for n in FREE:
        # The propagated sigma includes the held parameters' prior uncertainty: never below the conditional one.
        assert part.std[n] >= part.std_conditional[n] * (1 - 1e-12)
        z = (part.beta[layout.index[n]] - truth[layout.index[n]]) / part.std[n]
        assert abs(z) < 4, (n, z)
    doc = part.to_json()
    assert doc["prior"] == "full" and doc["std_conditional"].keys() == set(FREE)
    json.dumps(doc)


def test_propagation_matters_when_the_prior_is_uncertain():
    """With a prior ten times less certain, the freed sigma grows; the conditional sigma does not (it
    is scaled by the noise net of the held errors' misfit, which a looser prior explains more of:
    calib.covariance.held_cost)."""
    robot, layout, full_data, after, _ = _experiment(3)
    full = calibrate(robot, full_data, CalibrationOptions())
    prior = _prior(full, layout)
    loose = Prior(prior.beta, prior.free, prior.covariance * 100, prior.T_cmm_base, "loose")
    a = calibrate(robot, after, CalibrationOptions(scheme="generic", fix="none", prior=prior, free=FREE))
    b = calibrate(robot, after, CalibrationOptions(scheme="generic", fix="none", prior=loose, free=FREE))
    for n in FREE:
        assert b.std_conditional[n] <= a.std_conditional[n] * (1 + 1e-9)
        assert b.std[n] > a.std[n]


def test_a_second_partial_calibration_keeps_the_first_prior_s_uncertainty(tmp_path):
    """Full -> partial (links freed) -> partial again from the partial's result.json: the second
    partial's result held most parameters at the first prior's values, but its covariance
    covered only what it freed, so the third run held them as exact: std == std_conditional,
    95 % coverage 0.73 in the uncertainty audit's Monte Carlo. The partial's result now carries
    the joint covariance of freed and held parameters (covariance_with_held)."""
    from calib.io import write_json

    robot, layout, full_data, after, _ = _experiment(3)
    full = calibrate(robot, full_data, CalibrationOptions())
    part = calibrate(robot, after, CalibrationOptions(scheme="generic", fix="none", prior=_prior(full, layout),
                                                      free=FREE))
    write_json(tmp_path / "part.json", "result", part.to_json())
    chained = load_prior(tmp_path / "part.json", robot)
    again = calibrate(robot, after, CalibrationOptions(scheme="generic", fix="none", prior=chained, free=FREE))
    assert set(again.held_at_prior) == set(part.held_at_prior)
    # The same data and the same held values: the same estimate, sigma and propagated sigma.
    for n in FREE:
        assert again.std_conditional[n] == pytest.approx(part.std_conditional[n], rel=1e-6)
        assert again.std[n] == pytest.approx(part.std[n], rel=1e-6), n
        assert again.std[n] > 1.5 * again.std_conditional[n] or part.std[n] < 1.5 * part.std_conditional[n]
    # The held block of the joint covariance is the full calibration's.
    doc = json.loads((tmp_path / "part.json").read_text())["covariance_with_held"]
    names = doc["names"]
    assert names[: len(FREE)] == list(FREE) and set(names[len(FREE):]) == set(part.held_at_prior)
    M = np.array(doc["matrix"], dtype=float)
    held = names[len(FREE):]
    np.testing.assert_allclose(M[len(FREE):, len(FREE):], _prior(full, layout).covariance_of(held), rtol=1e-12)
    np.testing.assert_allclose(np.sqrt(np.diag(M)[: len(FREE)]), [part.std[n] for n in FREE], rtol=1e-12)


def test_sandwich_and_bootstrap_of_a_partial_calibration_include_the_prior(tmp_path):
    """They were conditional on the held values (the audit: 95 % coverage 0.79 and 0.78 where the
    propagated std had 0.95). The prior's term A Sigma_h A^T adds to them as to std. The
    sandwich's middle term takes the residual less what the estimated held errors put in it
    (the misfit A Sigma_h A^T covers: counted twice, sd(z) 0.59-0.86, audit N), so its
    conditional part is close to, not equal to, the exact prior's."""
    robot, layout, full_data, after, _ = _experiment(3)
    full = calibrate(robot, full_data, CalibrationOptions())
    prior = _prior(full, layout)
    opts = CalibrationOptions(scheme="generic", fix="none", prior=prior, free=FREE, bootstrap=20)
    part = calibrate(robot, after, opts)
    alone = calibrate(robot, after, CalibrationOptions(scheme="generic", fix="none", free=FREE, bootstrap=20,
                                                       prior=Prior(prior.beta, (), np.zeros((0, 0)),
                                                                   prior.T_cmm_base, "exact")))
    for n in FREE:
        added = part.std[n] ** 2 - part.std_conditional[n] ** 2
        assert part.std_sandwich[n] ** 2 == pytest.approx(alone.std_sandwich[n] ** 2 + added, rel=0.1)
        assert part.std_sandwich[n] ** 2 > added
        assert part.std_bootstrap[n] ** 2 == pytest.approx(alone.std_bootstrap[n] ** 2 + added, rel=1e-9)


def test_what_a_prior_lacks_is_said_in_the_result_and_a_negative_variance_is_refused(tmp_path):
    """The partial audit: a non-converged prior, one without covariance and one calibrated from
    another robot file were taken silently (a stderr line at most, nothing in result.json); a
    negative variance was an internal error (math domain error)."""
    from calib.io import write_json

    robot, layout, full_data, after, _ = _experiment(3)
    full = calibrate(robot, full_data, CalibrationOptions())
    doc = full.to_json()
    opts = dict(scheme="generic", fix="none", free=FREE)

    def warnings_with(name: str, edit) -> list[str]:
        d = json.loads(json.dumps(doc))
        edit(d)
        write_json(tmp_path / name, "result", d)
        prior = load_prior(tmp_path / name, robot)
        return calibrate(robot, after, CalibrationOptions(prior=prior, **opts)).warnings

    assert not any("prior" in w for w in warnings_with("ok.json", lambda d: None))
    assert any("did not converge" in w for w in warnings_with("nc.json", lambda d: d.update(converged=False)))
    assert any("has no covariance" in w for w in warnings_with("nocov.json", lambda d: d.pop("covariance")))
    other = warnings_with("other.json", lambda d: d["nominal"].update(a2=d["nominal"]["a2"] + 0.1))
    assert any("another robot file" in w and "a2" in w for w in other)

    d = json.loads(json.dumps(doc))
    d["covariance"][1][1] = -1.0
    write_json(tmp_path / "neg.json", "result", d)
    with pytest.raises(PriorError, match=r"covariance\[1\]\[1\] .*must be >= 0"):
        load_prior(tmp_path / "neg.json", robot)


def test_an_undetermined_held_parameter_nulls_only_the_freed_ones_it_moves():
    """A held C3 with a null prior sigma (no torque on joint 3 in the prior's data) nulled every
    freed sigma, although with no torque on joint 3 in the new data either it moves none of them
    (0 x NaN); a held parameter that moves them still nulls them."""
    from dataclasses import replace

    from calib.bench import bench_problem
    from calib.covariance import uncertainty, with_prior_uncertainty
    from calib.model import CalibrationModel

    robot, data, beta = bench_problem(0)
    tau = data.tau.copy()
    tau[:, 2] = 0.0
    model = CalibrationModel(robot, replace(data, tau=tau))
    layout = model.layout
    free = ("d6", "a6", "alpha6", "b6", "beta6")
    J = model.jacobian(beta, layout.indices(free))[1]
    n_eq = data.n_poses * robot.measurement.effective_dimension
    unc = uncertainty(J, free, float(n_eq - len(free)), n_eq)

    def total(held, variances):
        cov = np.diag(variances)
        cov[~np.isfinite(cov.diagonal()), :] = np.nan
        cov[:, ~np.isfinite(cov.diagonal())] = np.nan
        return with_prior_uncertainty(model, beta, free, held, Prior(beta, held, cov, np.eye(4), "p"), unc)[0]

    alone = total(("a2",), [1e-10])
    with_c3 = total(("C3", "a2"), [np.nan, 1e-10])
    assert all(np.isfinite(list(with_c3.std.values())))
    for name in free:
        assert with_c3.std[name] == pytest.approx(alone.std[name], rel=1e-12)
    moving = total(("a3", "a2"), [np.nan, 1e-10])  # a3 does move the flange: its null sigma is theirs
    assert all(np.isinf(list(moving.std.values())))


def test_a_parameter_both_freed_and_fixed_is_refused():
    """--free d6,a6 --fix a6 held a6 without a word."""
    from calib.errors import ParameterError

    with pytest.raises(ParameterError, match="a6 is both freed \\(--free\\) and fixed \\(--fix\\)"):
        CalibrationOptions(scheme="generic", free=("d6", "a6"), fix=("a6",))


def test_a_prior_calibrated_with_other_tools_is_said():
    """A partial calibration from a prior fitted with another tool frame was silent (export refuses
    the same mismatch); the held parameters carry that frame's fit."""
    robot = random_robot(np.random.default_rng(5), kind="P")
    layout = ParameterLayout.for_robot(robot)
    beta = layout.nominal(robot)
    tools = tuple((t.name, t.T_flange_tool) for t in robot.tools)
    prior = Prior(beta, (), np.zeros((0, 0)), np.eye(4), "prior.json", tools=tools)
    assert not [n for n in prior.notes(robot, partial=True) if "other tools" in n]
    moved = robot.tools[0].T_flange_tool.copy()
    moved[0, 3] += 2e-3
    other = Prior(beta, (), np.zeros((0, 0)), np.eye(4), "prior.json",
                  tools=((robot.tools[0].name, moved), *tools[1:]))
    notes = [n for n in other.notes(robot, partial=True) if "other tools" in n]
    assert len(notes) == 1 and "2 mm apart" in notes[0]
    renamed = Prior(beta, (), np.zeros((0, 0)), np.eye(4), "prior.json", tools=(("x", moved),))
    assert [n for n in renamed.notes(robot, partial=True) if "x there" in n]


def test_freed_sigmas_a_null_prior_sigma_takes_away_are_explained():
    """The freed sigmas printed 'unidentifiable' with no warning at all, and a scaled CRB of 1.48
    beside them (the design audit's iiwa with a --fix none prior)."""
    robot, layout, full_data, after, _ = _experiment(3)
    full = calibrate(robot, full_data, CalibrationOptions(fix="none"))
    assert not np.isfinite(full.std["d1"])  # the prior cannot determine the base frame
    prior = Prior(full.beta, full.free, full.covariance, full.T_cmm_base, "fullnone.json")
    part = calibrate(robot, after, CalibrationOptions(scheme="generic", fix="none", prior=prior, free=FREE))
    assert all(not np.isfinite(part.std[n]) for n in FREE)
    assert all(np.isfinite(part.std_conditional[n]) for n in FREE)
    (said,) = [w for w in part.warnings if w.startswith("the prior fullnone.json could not determine")]
    assert "d1" in said and all(n in said for n in FREE)


def test_a_parameter_set_held_at_the_prior_carries_its_uncertainty():
    """--prior with --params ct holds the DH at the prior's values, as --free ct_* does, but counted them
    as exact: std ct_x 11 times smaller than the --free fit's, held_at_prior empty (the audit)."""
    robot, layout, full_data, after, _ = _experiment(3)
    full = calibrate(robot, full_data, CalibrationOptions())
    prior = _prior(full, layout)
    prior = Prior(prior.beta, prior.free, prior.covariance * 100, prior.T_cmm_base, "loose")
    ct = tuple(n for n in layout.names if n.startswith("ct_"))
    by_set = calibrate(robot, after, CalibrationOptions(scheme="generic", fix="none", prior=prior, params="ct"))
    by_free = calibrate(robot, after, CalibrationOptions(scheme="generic", fix="none", prior=prior, free=ct))
    np.testing.assert_array_equal(by_set.beta, by_free.beta)
    assert set(by_set.held_at_prior) == set(by_free.held_at_prior) == set(full.free) - set(ct)
    for n in ct:
        assert by_set.std[n] == pytest.approx(by_free.std[n], rel=1e-12)
        assert by_set.std_conditional[n] == pytest.approx(by_free.std_conditional[n], rel=1e-12)
    assert max(by_set.std[n] / by_set.std_conditional[n] for n in ct) > 1.2  # the prior's sigma matters here


def test_a_fix_list_held_at_a_prior_without_covariance_is_said():
    """--fix NAME,... holds those at the prior's values too: the note that a prior without a covariance
    counts them as exact was given for --free and --params only (the review)."""
    robot, layout, full_data, after, _ = _experiment(3)
    full = calibrate(robot, full_data, CalibrationOptions())
    bare = Prior(full.beta, full.free, np.zeros((len(full.free),) * 2), full.T_cmm_base, "bare", has_covariance=False)
    res = calibrate(robot, after, CalibrationOptions(prior=bare, fix=("d2", "a2", "theta2")))
    assert any("has no covariance" in w for w in res.warnings), res.warnings


def test_a_partial_calibration_needs_no_registration_at_nominal():
    """CT held at the prior's value: one PZ pose (5 equations for the 5 freed parameters) was
    refused as "registration impossible" by a registration at nominal the calibration does not
    use (audit L); it is an exact fit now, said to be one."""
    robot, layout, full_data, after, truth = _experiment(3)
    prior = _prior(calibrate(robot, full_data, CalibrationOptions()), layout)
    part = calibrate(robot, after.subset(np.array([0])),
                     CalibrationOptions(scheme="generic", fix="none", prior=prior, free=FREE))
    assert part.converged and part.to_json()["final_cost"] < 1e-12
    assert any(w.startswith("0 degrees of freedom: 5 equations") for w in part.warnings)


def test_a_ct_guess_that_would_replace_a_held_ct_is_refused():
    """--ct-guess replaced the CT held at the prior's values without a word, while the result said it was
    held (the partial-calibration audit: ct_x 3.5 prior sigma off, d3 moved 1.3 sigma); with only some
    ct_ names free too. It is refused, naming them; with all six free it is the start, as before."""
    robot, layout, full_data, after, truth = _experiment(3)
    full = calibrate(robot, full_data, CalibrationOptions())
    guess = full.beta[layout.ct] + [1e-4, 0, 0, 0, 0, 0]
    for free in (FREE, (*FREE, "ct_x", "ct_y")):
        with pytest.raises(ParameterError, match=r"ct_guess \(--ct-guess\): ct_(x|z), .* are held at the prior's "
                                                 r"values in this calibration"):
            calibrate(robot, after, CalibrationOptions(scheme="generic", fix="none", prior=_prior(full, layout),
                                                       free=free, ct_guess=guess))
    with pytest.raises(ParameterError, match="held at the registration at nominal"):
        calibrate(robot, after, CalibrationOptions(scheme="generic", fix=("ct_r3",), ct_guess=guess))
    ok = calibrate(robot, after, CalibrationOptions(scheme="generic", fix="none", prior=_prior(full, layout),
                                                    free=(*FREE, *layout.names[layout.ct]), ct_guess=guess))
    assert ok.converged, ok.status


def test_a_prior_of_a_robot_whose_joint_kinds_differ_is_refused(tmp_path):
    """A prismatic joint made revolute keeps every parameter name, and its result was taken as a prior and
    exported without a word (the partial-calibration audit): result.json says its joint kinds now, and a
    robot with others is refused (by calibrate and by export); a result without the key (an earlier fkcal's)
    is not."""
    from calib.export import calibrated_robot_toml

    robot, layout, full_data, after, truth = _experiment(3)
    doc = calibrate(robot, full_data, CalibrationOptions()).to_json()
    assert doc["joint_kinds"] == ["revolute"] * 4
    (tmp_path / "result.json").write_text(json.dumps(doc))
    other = replace(robot, joints=(*robot.joints[:2], replace(robot.joints[2], kind="prismatic"), robot.joints[3]))
    prior = load_prior(tmp_path / "result.json", other)
    message = r"calibrated for joints of kinds revolute, revolute, revolute, revolute, but robot .* has revolute, " \
              r"revolute, prismatic, revolute: the result is another robot's"
    with pytest.raises(PriorError, match=message):
        calibrate(other, after, CalibrationOptions(scheme="generic", fix="none", prior=prior, free=FREE))
    with pytest.raises(PriorError, match=message):
        calibrated_robot_toml(other, prior)
    del doc["joint_kinds"]
    (tmp_path / "old.json").write_text(json.dumps(doc))
    assert load_prior(tmp_path / "old.json", other).joint_kinds is None


def test_a_partial_calibration_on_an_uncertain_prior_fits_the_noise_and_its_sigma_the_scatter():
    """The variance factor with the held prior's errors in the residuals' covariance
    (calib.covariance.held_cost; audit N: a prior from 8 poses gave 4.5 and std 1.2-2 times the
    scatter). 20 replicates, prior from 8 poses (uncertain), partial on 40: the variance factor's mean is
    1 within 0.1 (PZ, dof 195: its sd is sqrt(2 / 195) = 0.10 per fit, 0.023 for the mean; before 3-5), and
    the freed parameters' z-scores have an rms within 0.65-1.45 (20 draws: 1 +- 0.16 per
    parameter; before 0.5-0.8 where the prior dominates)."""
    rng = np.random.default_rng(11)
    robot, layout, truth = _robot_and_truth(rng)
    vf, z, z_sandwich, p = [], [], [], []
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
        z_sandwich.append([(part.beta[layout.index[n]] - truth[layout.index[n]]) / part.std_sandwich[n]
                           for n in FREE])
    assert abs(np.mean(vf) - 1.0) < 0.1, vf
    assert np.mean(np.asarray(p) < 0.01) <= 0.15, p
    rms = np.sqrt(np.mean(np.square(z), axis=0))
    assert np.all((rms > 0.65) & (rms < 1.45)), dict(zip(FREE, rms, strict=True))
    rms = np.sqrt(np.mean(np.square(z_sandwich), axis=0))  # before: 0.5-0.8 too (the misfit twice)
    assert np.all((rms > 0.65) & (rms < 1.45)), dict(zip(FREE, rms, strict=True))


@pytest.mark.parametrize("seed", [11, 12])
def test_the_sandwich_of_a_partial_calibration_counts_the_held_misfit_once(seed):
    """The sandwich's middle term took the residuals with the held errors' misfit in them, and
    std_with then added A Sigma_h A^T for the same misfit: sd(z) 0.59-0.86 (audit N). It takes the
    residual less P J_h E[d_h | r] now, so its conditional part is the noise's: on 300
    configurations its variance is std_conditional^2 within its sampling error (sqrt(2 / 300) =
    8 %; 0.75-1.3 is 3 sigma). Before: 1.02-2.68 on these seeds."""
    rng = np.random.default_rng(seed)
    robot, layout, truth = _robot_and_truth(rng)
    full_data = synthesize(robot, truth, random_configs(robot, rng, 8), None, np.zeros(8, int), rng, noise=True)
    full = calibrate(robot, full_data, CalibrationOptions())
    after = synthesize(robot, truth, random_configs(robot, rng, 300), None, np.zeros(300, int), rng, noise=True)
    part = calibrate(robot, after, CalibrationOptions(scheme="generic", fix="none", prior=_prior(full, layout),
                                                      free=FREE))
    for n in FREE:
        added = part.std[n] ** 2 - part.std_conditional[n] ** 2
        assert 0.75 < (part.std_sandwich[n] ** 2 - added) / part.std_conditional[n] ** 2 < 1.3, n


def _pose_unlike_the_prior_s(seed: int, blunder_m: float = 0.0):
    """A prior from 12 poses within +-0.4 rad of zero, and a partial calibration on 39 such poses and
    one far from them (joints near +-2.3 rad), where the held errors the prior leaves weigh much
    more; ``blunder_m`` added to one ordinary row's x."""
    rng = np.random.default_rng(seed)
    robot, layout, truth = _robot_and_truth(rng)
    near = lambda n: rng.uniform(-0.4, 0.4, (n, robot.n_joints))  # noqa: E731
    full = calibrate(robot, synthesize(robot, truth, near(12), None, np.zeros(12, int), rng, noise=True),
                     CalibrationOptions())
    q = np.vstack([near(39), [[2.3, -2.3, 2.3, 1.0]]])
    after = synthesize(robot, truth, q, None, np.zeros(40, int), rng, noise=True)
    p = after.p.copy()
    p[5, 0] += blunder_m
    after = replace(after, p=p)
    return calibrate(robot, after, CalibrationOptions(scheme="generic", fix="none", prior=_prior(full, layout),
                                                      free=FREE))


def test_a_pose_unlike_the_prior_s_is_no_outlier_for_the_held_errors_misfit():
    """The standardized residuals of a partial calibration are those net of the held errors' estimate,
    over sqrt(r_eff - leverage - b_i G b_i^T) (calib.covariance.held_cost): the far pose, which the
    prior's errors move most, had been flagged an outlier in 4 of 5 seeds (t 3.6-15.8; the IRISS
    bench's poses on the other IK branch, at 36), with a false "position and direction rows" warning
    in 3. Over 20 seeds now no row is flagged, and its t^2 averages 1 (its r_eff - leverage is ~1.9:
    chi-square over 20 draws, 3 sigma 0.3-1.7); the other rows' too (0.9-1.1)."""
    far, other = [], []
    for seed in range(20):
        part = _pose_unlike_the_prior_s(seed)
        assert part.converged and not part.outliers, (seed, part.outliers)
        assert not any("position rows fit" in w for w in part.warnings), part.warnings
        t = np.array([row["standardized_residual"] for row in part.to_json()["rows"]])
        far.append(t[-1] ** 2)
        other.append(np.mean(t[:-1] ** 2))
    assert 0.3 < np.mean(far) < 1.7, far
    assert 0.9 < np.mean(other) < 1.1, other


def test_a_blunder_is_still_an_outlier_of_a_partial_calibration():
    """Net of the held errors, a 0.5 mm blunder (25 sigma_p) on an ordinary row is still flagged."""
    part = _pose_unlike_the_prior_s(0, blunder_m=0.5e-3)
    assert part.outliers == (7,), part.outliers  # file line 7: row 5, the header is line 1


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_a_robust_partial_fit_takes_the_held_misfit_out_of_its_scale(loss):
    """Under a robust loss the held errors' misfit had stayed in the scale (held_cost was least squares'),
    with a warning that std counted it twice: over 20 replicates as the least-squares test's (prior from 8
    configurations, partial on 40) the variance factor averaged 2.99 (Huber) and 2.94 (Cauchy) and the
    z-score rms was 0.62-0.94. Now the held errors' estimate is the IRLS-weighted fit's and the scale the
    loss's cost of the net residual plus the estimate's penalty (calib.covariance.with_prior_uncertainty):
    the mean is 1 within 0.15 (sd 0.023 of the mean, and Cauchy's M-scale reads a little high on clean
    data) and the rms within 0.65-1.45 (20 draws), with no warning; with three 2 mm blunders (100
    sigma_p) on each partial set, they are the rows flagged, and the variance factor is no more than the
    loss's own on such data (a full fit's: Huber 1.39-1.65, Cauchy 0.99-1.33; before, 3.56 for Huber)."""
    rng = np.random.default_rng(11)
    robot, layout, truth = _robot_and_truth(rng)
    vf, z, vf_blunders = [], [], []
    for _ in range(20):
        full_data = synthesize(robot, truth, random_configs(robot, rng, 8), None, np.zeros(8, int), rng, noise=True)
        full = calibrate(robot, full_data, CalibrationOptions())
        after = synthesize(robot, truth, random_configs(robot, rng, 40), None, np.zeros(40, int), rng, noise=True)
        options = CalibrationOptions(scheme="generic", fix="none", prior=_prior(full, layout), free=FREE, loss=loss)
        part = calibrate(robot, after, options)
        assert part.converged and not part.warnings, (part.status, part.warnings)
        vf.append(part.variance_factor)
        z.append([(part.beta[layout.index[n]] - truth[layout.index[n]]) / part.std[n] for n in FREE])
        p = after.p.copy()
        p[:3, 0] += 2e-3
        blundered = calibrate(robot, replace(after, p=p), options)
        assert blundered.converged and blundered.outliers == (2, 3, 4), blundered.outliers
        vf_blunders.append(blundered.variance_factor)
    assert abs(np.mean(vf) - 1.0) < 0.15, vf
    rms = np.sqrt(np.mean(np.square(z), axis=0))
    assert np.all((rms > 0.65) & (rms < 1.45)), dict(zip(FREE, rms, strict=True))
    assert np.mean(vf_blunders) < (1.8 if loss == "huber" else 1.4), vf_blunders
