"""End to end on the MuJoCo bench: simulate the thesis' experiments, calibrate with the
library, compare with the simulated truth (issue acceptance of the simulation bench)."""

import json

import numpy as np
import pytest

from calib.data import load_measurements
from calib.identifiability import analyze
from calib.identify import CalibrationOptions, calibrate, initial_parameters
from calib.model import CalibrationModel
from calib.parameters import ParameterLayout
from calib.robot import load_robot
from sim.studies.simulate import SimulateOptions, load_scene, simulate


@pytest.fixture(scope="module")
def ar607_clean(tmp_path_factory):
    out = tmp_path_factory.mktemp("ar607_clean")
    simulate(SimulateOptions("ar607", seed=3, unmodeled="none"), out)
    return out


@pytest.fixture(scope="module")
def ar607_default(tmp_path_factory):
    out = tmp_path_factory.mktemp("ar607_default")
    simulate(SimulateOptions("ar607", seed=4), out)
    return out


@pytest.fixture(scope="module")
def iriss_clean(tmp_path_factory):
    out = tmp_path_factory.mktemp("iriss_clean")
    simulate(SimulateOptions("iriss", seed=5, unmodeled="none"), out)
    return out


def _load(folder):
    robot = load_robot(folder / "robot.toml")
    return robot, load_measurements(folder / "calibration.csv", robot), load_measurements(
        folder / "validation.csv", robot), json.loads((folder / "truth.json").read_text())


def _assert_within_four_sigma(result, truth):
    for name in result.free:
        if name.startswith("ct_"):
            continue
        z = (result.params[name] - truth["params"][name]) / result.std[name]
        assert abs(z) < 4.0, f"{name}: {z:+.2f} sigma from the truth"
    T = np.array(truth["T_cmm_base"])
    dp = np.linalg.norm(result.T_cmm_base[:3, 3] - T[:3, 3])
    assert dp < 4.0 * np.sqrt(sum(result.std[n] ** 2 for n in ("ct_x", "ct_y", "ct_z")))


def test_ar607_recovers_the_truth_and_fixes_what_physics_hides(ar607_clean):
    robot, cal, val, truth = _load(ar607_clean)
    assert cal.n_poses == 243 and val.n_poses == 900
    result = calibrate(robot, cal, CalibrationOptions(scheme="nested", params="ct+dh+c", fix="auto"), val)
    assert result.converged
    assert set(result.fixed) == {"d1", "theta1", "d2", "C1"}  # thesis 6.2; C1 from tau1 = 0
    assert len(result.free) == 34
    _assert_within_four_sigma(result, truth)
    # Only noise is left: the validation rms is at the tracker's noise level (~15 um/axis).
    assert result.residuals["validation"]["position_rms_m"] < 40e-6


def test_ar607_model_ordering_with_unmodeled_errors(ar607_default):
    robot, cal, val, _ = _load(ar607_default)
    rms = {}
    for params in ("ct", "ct+dh", "ct+dh+c"):
        res = calibrate(robot, cal, CalibrationOptions(params=params), val)
        assert res.converged
        rms[params] = res.residuals["validation"]["position_rms_m"]
    assert rms["ct"] > rms["ct+dh"] > rms["ct+dh+c"], rms


def test_iriss_identifiability_and_recovery(iriss_clean):
    robot, cal, val, truth = _load(iriss_clean)
    model = CalibrationModel(robot, cal)
    report = analyze(model, initial_parameters(model), list(model.layout.names))
    assert set(report.suggested_fixed) == {"d1", "theta1", "theta3", "theta4", "d4", "a2"}  # 7.1.2
    assert set(report.redundant) == {"theta3", "theta4"}
    result = calibrate(robot, cal, CalibrationOptions(scheme="nested"), val)
    assert result.converged and set(result.fixed) == set(report.suggested_fixed)
    _assert_within_four_sigma(result, truth)


def test_random_truth_is_recovered_too(tmp_path):
    sim, _ = simulate(SimulateOptions("ar607", seed=11, truth="random", unmodeled="none"), tmp_path,
                      experiment_overrides={"n_calibration_configs": 12, "n_validation_configs": 3})
    robot, cal, val, truth = _load(tmp_path)
    used = dict(zip(ParameterLayout.for_robot(robot).names, sim.world.true_parameters(robot), strict=True))
    assert used == truth["params"]  # truth.json is what the simulator used
    assert any(v != 0 for k, v in sim.world.deviations.items())
    result = calibrate(robot, cal, CalibrationOptions(), val)
    assert set(result.fixed) == {"d1", "theta1", "d2", "C1"}
    _assert_within_four_sigma(result, truth)


def test_iriss_tool_exchange_changes_only_the_last_two_links(tmp_path):
    # The truth before the exchange is what truth.json would hold (Simulator.beta_true is
    # World.true_parameters, test_random_truth_is_recovered_too): no experiment needed.
    robot_a, world_a = load_scene(SimulateOptions("iriss", seed=2, unmodeled="none"))
    a = dict(zip(ParameterLayout.for_robot(robot_a).names, world_a.true_parameters(robot_a).tolist(), strict=True))
    simulate(SimulateOptions("iriss", seed=2, unmodeled="none", cartridge="exchanged"), tmp_path / "b",
             experiment_overrides={"n_calibration": 30, "n_validation": 5})
    b = json.loads((tmp_path / "b" / "truth.json").read_text())["params"]
    assert set(a) == set(b)
    changed = {n for n in a if a[n] != b[n]}
    assert changed == {"d3", "a3", "a4", "alpha3", "alpha4", "b4", "beta4"}  # Table 7.4's entries
    robot, cal, val, truth = _load(tmp_path / "b")
    _assert_within_four_sigma(calibrate(robot, cal, CalibrationOptions(), val), truth)


def test_free_links_3_4_free_what_a_tool_exchange_changes(tmp_path):
    """--free-links 3,4 on IRISS frees Table 7.4's seven. Since the weak-lever rule held theta4 in
    their dependent group at the prior, d4 (structurally dependent on d3 at nominal, joint 3's axis
    parallel to joint 4's) was freed with theta3: d3 was 0.27 mm uncertain against 0.03 mm, theta3 3.9 deg."""
    from calib.prior import Prior

    simulate(SimulateOptions("iriss", seed=2, unmodeled="none"), tmp_path / "a",
             experiment_overrides={"n_calibration": 60, "n_validation": 5})
    simulate(SimulateOptions("iriss", seed=2, unmodeled="none", cartridge="exchanged"), tmp_path / "b",
             experiment_overrides={"n_calibration": 60, "n_validation": 5})
    robot, cal, _, _ = _load(tmp_path / "a")
    full = calibrate(robot, cal, CalibrationOptions())
    prior = Prior(full.beta, full.free, np.nan_to_num(full.covariance, nan=0.0), full.T_cmm_base, "full")
    layout = ParameterLayout.for_robot(robot)
    links = tuple(n for n, j in zip(layout.names, layout.joint_of, strict=True) if j in (3, 4))
    robot_b, cal_b, _, truth = _load(tmp_path / "b")
    part = calibrate(robot_b, cal_b, CalibrationOptions(scheme="generic", prior=prior, free=links))
    assert set(part.free) == {"d3", "a3", "alpha3", "a4", "alpha4", "b4", "beta4"}
    assert part.std["d3"] < 1e-4
    for n in part.free:
        assert abs(part.params[n] - truth["params"][n]) < 4 * part.std[n], n
