"""``--unmodeled thesis-like`` (issue 12): the AR-607 bench with an error budget like the real
cell's. Units and sources of every magnitude: scenes/ar607/README.md.

The end-to-end checks run the quick scenario over three seeds and assert what the sourced
magnitudes honestly reach (see the numbers in each test); where they fall short of the
issue's targets the test says so instead of widening the physics.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from calib.robot import load_robot
from fkcal.cli import main
from scenes import scene_dir
from sim.studies.simulate import SimulateOptions, load_scene, simulate
from sim.world import Simulator, WorldFileError, load_world
from sim.world.statics import SpringLaw

SEEDS = (0, 1, 2)
REDUCED = {"n_registration": 6, "n_calibration_configs": 2, "n_validation_configs": 1}


@pytest.fixture(scope="module")
def summaries(tmp_path_factory):
    out = {}
    for seed in SEEDS:
        folder = tmp_path_factory.mktemp(f"thesis_like_{seed}")
        assert main(["scenario", "ar607", "--out", str(folder), "--quick", "--seed", str(seed),
                     "--unmodeled", "thesis-like"]) == 0
        out[seed] = json.loads((folder / "summary.json").read_text())
    return out


def _rms(s: dict, params: str, which: str) -> float:
    return s["table_6_3"][params][which]["position_rms_m"]


def _medians(s: dict, params: str) -> np.ndarray:
    return np.array([s["validation_by_payload"][params][w]["position_median_m"] for w in ("0", "14", "28")])


def test_summary_names_the_preset_and_the_identifiability_is_unchanged(summaries):
    for s in summaries.values():
        assert s["unmodeled"] == "thesis-like"
        assert set(s["unidentifiable"]) == {"C1", "d1", "theta1", "d2"}
        assert s["n_identified"] == 34


def test_full_calibration_error_is_several_times_the_default(summaries):
    # Measured (quick, seeds 0-2): 0.132, 0.124, 0.129 mm; default preset ~0.04 mm; thesis 0.490 mm.
    # The 0.2-0.6 mm is NOT reached with the sourced magnitudes (README: error budget).
    for s in summaries.values():
        assert 0.1e-3 < _rms(s, "ct+dh+c", "validation") < 0.6e-3


def test_validation_error_exceeds_calibration_error(summaries):
    # Measured val/cal (CT+DH+C rms): 1.85, 1.64, 1.84 (mean 1.78); thesis 3.2. The issue's >= 2 is NOT
    # reached on these seeds since the bench's lost-motion flank and torque-friction signs (and the SMR
    # holder's strong-axis stiffness) were corrected (2026-12-25: before, 2.30, 1.98, 1.88, mean 2.05).
    # Both signs flipped together, so the distribution is similar (not the same: the flank follows the
    # acquisition order) and the draw another: seeds 3-5 give 1.98, 2.28, 2.45 now (before 1.72, 2.04,
    # 2.40), the mean over 0-5 2.01 (before 2.05); the full runs (27 calibration configurations) 1.24-1.46.
    # So the target is not asserted; what is, is the gap the budget opens over the default preset, whose
    # quick runs give 1.65, 1.19, 1.31 on these seeds (mean 1.38; the review of 2026-12-25).
    ratios = [_rms(s, "ct+dh+c", "validation") / _rms(s, "ct+dh+c", "calibration") for s in summaries.values()]
    assert min(ratios) > 1.5
    assert np.mean(ratios) > 1.6  # between the default's 1.38 and this preset's 1.78


def test_compliance_model_still_helps(summaries):
    # Measured CT+DH / CT+DH+C: 2.64, 3.03, 2.34; thesis 1.31. The upper bound 1.6 is
    # NOT reached: the simulated compliance effect is large next to the unmodeled errors.
    for s in summaries.values():
        ratio = _rms(s, "ct+dh", "validation") / _rms(s, "ct+dh+c", "validation")
        assert ratio > 1.15


def test_payload_trend_without_compliance_and_flat_with_it(summaries):
    pooled = {p: np.mean([_medians(s, p) for s in summaries.values()], axis=0) for p in ("ct+dh", "ct+dh+c")}
    # What is stable: with C the payload hardly matters, without it it does, on every seed.
    # Not asserted: a CT+DH error that *rises* with payload (Figure 6.5). Seeds 0-2 show it
    # (pooled medians 0.266, 0.266, 0.349 mm), but seeds 3-10 do not in 5 of 8 and their
    # pooled 28 N median is below the 0 N one: the CT+DH fit absorbs the mean load, so the
    # trend is U-shaped or rising by chance of the draw (issue 12's note).
    for s in summaries.values():
        assert np.ptp(_medians(s, "ct+dh+c")) < np.ptp(_medians(s, "ct+dh"))
    assert np.ptp(pooled["ct+dh+c"]) < 0.25 * np.ptp(pooled["ct+dh"])


def test_thesis_like_simulation_is_deterministic(tmp_path):
    options = SimulateOptions("ar607", seed=4, unmodeled="thesis-like")
    simulate(options, tmp_path / "a", experiment_overrides=REDUCED)
    simulate(options, tmp_path / "b", experiment_overrides=REDUCED)
    for name in ("calibration.csv", "validation.csv", "registration.csv", "truth.json", "scene.xml"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    manifest = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert manifest["options"]["unmodeled"] == "thesis-like"


def test_thesis_like_world_has_its_hidden_joints_holder_and_tracker_noise():
    robot, world = load_scene(SimulateOptions("ar607", unmodeled="thesis-like"))
    sim = Simulator(robot, world, np.random.default_rng(0))
    assert sim.scene.hidden_qpos_adr.size == 5  # 3 in the upper arm, 2 in the SMR holder
    assert world.device.transverse_sigma_per_m == 6e-6  # AT901 MPE
    _, default = load_scene(SimulateOptions("ar607"))
    assert Simulator(robot, default, np.random.default_rng(0)).scene.hidden_qpos_adr.size == 0


def test_thermal_drift_grows_the_arm_along_the_acquisition():
    robot, world = load_scene(SimulateOptions("ar607", unmodeled="thesis-like"))
    sim = Simulator(robot, world, np.random.default_rng(0))
    q = np.array([0.3, -0.4, 0.5, 0.2, 0.6, 0.1])
    sim.pose(q)
    p0 = sim.data.site_xpos[sim.scene.site_ids[0]].copy()
    sim.n_accepted = 100_000  # long after the warm-up: the full rise
    sim._set_geometry(0)
    sim.pose(q)
    grown = np.linalg.norm(sim.data.site_xpos[sim.scene.site_ids[0]]) / np.linalg.norm(p0) - 1.0
    un = world.unmodeled
    assert sim.delta_t_k == pytest.approx(un.thermal_rise_k)
    assert grown == pytest.approx(un.thermal_alpha_per_k * un.thermal_rise_k, rel=0.3)


def test_spring_law_three_slopes_and_lost_motion_flanks():
    C = np.array([1e-4, 1e-4])
    law = SpringLaw(compliance=C, lost_motion=np.array([2e-4, 2e-4]), t1=np.array([10.0, 0.0]),
                    t2=np.array([40.0, 0.0]), ratio=np.array([0.5, 2.0]), flank_torque=np.array([1.0, 1.0]))
    flank = law.flanks(np.array([20.0, 0.2]), np.array([-1.0, -1.0]))
    # the torque's sign above the flank torque; below it the link trails the motor that drove it: -approach
    assert flank.tolist() == [1.0, 1.0]
    for tau, slope_part in ((5.0, 5.0 / 0.5), (20.0, 10.0 / 0.5 + 10.0), (60.0, 10.0 / 0.5 + 30.0 + 20.0 / 2.0)):
        f = law.deflection(np.array([tau, tau]), np.array([1.0, 1.0]))
        assert f[0] == pytest.approx(C[0] * slope_part + 1e-4)
        assert f[1] == pytest.approx(C[1] * tau + 1e-4)  # t2 = 0: linear
    f = law.deflection(np.array([-20.0, -20.0]), np.array([-1.0, -1.0]))
    assert f[0] == pytest.approx(-(C[0] * 30.0 + 1e-4))  # odd


def test_statics_converges_with_the_nonlinear_springs_and_holds_the_deflection_law():
    robot, world = load_scene(SimulateOptions("ar607", unmodeled="thesis-like"))
    sim = Simulator(robot, world, np.random.default_rng(0))
    q = np.array([0.1, -0.6, 0.9, 0.4, -0.8, 0.3])
    for weight in (0.0, 28.0):
        q_link, tau = sim.pose(q, weight)
        flank = sim.law.flanks(tau, sim.approach)
        expected = q + sim.transmission_error(q) + sim.law.deflection(tau, flank)
        np.testing.assert_allclose(q_link, expected, atol=1e-10)


def test_torque_reading_has_friction_of_the_approach_direction():
    robot, world = load_scene(SimulateOptions("ar607", unmodeled="thesis-like"))
    world = dataclasses.replace(world, unmodeled=dataclasses.replace(world.unmodeled, torque_gain_sigma=0.0))
    sim = Simulator(robot, world, np.random.default_rng(0))
    q = np.array([0.0, -0.5, 0.8, 0.0, 0.7, 0.0])
    sim.measure(q - 0.01, 0)
    up = sim.measure(q, 0)
    sim.measure(q + 0.01, 0)
    down = sim.measure(q, 0)
    mu = world.unmodeled.torque_friction
    _, tau = sim.pose(q)
    # up: every joint approached from below (s = +1), down: from above; the true torques differ
    # only by the lost-motion flank of the unloaded joints, far below the friction share. The motor
    # that moved up also works against that motion's friction: the load reads smaller by mu |tau|
    # (the sign had been +: the bench audit).
    np.testing.assert_allclose((down.tau - up.tau)[1:3], 2 * mu[1:3] * np.abs(tau[1:3]), rtol=2e-2)


def test_an_unloaded_joint_trails_the_motor_that_drove_it():
    """Below the flank torque the link rests on the flank the last motion left it on: moved up, the
    output trails the input by half the lost motion (it had been ahead: the bench audit)."""
    robot, world = load_scene(SimulateOptions("ar607", unmodeled="thesis-like"))
    sim = Simulator(robot, world, np.random.default_rng(0))
    q = np.array([0.2, -0.5, 0.8, 0.1, 0.7, 0.3])
    for step in (-0.01, 0.01):  # approached from below, then from above
        sim.measure(q + step, 0)
        m = sim.measure(q, 0)
        _, tau = sim.pose(q)
        b = world.unmodeled.lost_motion_rad[5]
        assert abs(tau[5]) < world.unmodeled.flank_torque_nm[5]  # joint 6, unloaded
        spring = sim.law.deflection(tau, np.zeros(6))[5]
        assert m.q_link[5] - q[5] - sim.transmission_error(q)[5] - spring == pytest.approx(np.sign(step) * b / 2,
                                                                                             rel=1e-6)


def _world_text(extra: str) -> str:
    return (scene_dir("ar607") / "world.toml").read_text() + "\n" + extra


@pytest.mark.parametrize("extra, pattern", [
    ("[unmodeled.thesis-lik]\nthermal_rise_k = 1.0\n", "unmodeled.thesis-lik: unknown preset"),
    ("[unmodeled.thesis-like.extra]\n", "unknown key 'extra'"),
    ('[[unmodeled.thesis-like.error_motion]]\nlink = 3\nkind = "screw"\naxis = [1.0, 0.0, 0.0]\njoint = 3\n'
     'shape = "bow"\namplitude = 1e-5\n', r"error_motion\[0\]\.kind: expected 'slide' or 'hinge', got 'screw'"),
    ('[[unmodeled.thesis-like.error_motion]]\nlink = 9\nkind = "slide"\naxis = [1.0, 0.0, 0.0]\njoint = 3\n'
     'shape = "bow"\namplitude = 1e-5\n', r"error_motion\.link: expected 1\.\.6, got 9"),
    ("[[unmodeled.thesis-like.bending]]\nlink = 2\npos = [0.0, 0.0, 0.0]\naxis = [0.0, 0.0, 0.0]\nstiffness = 1e5\n",
     r"bending\[5\]\.axis: expected a nonzero axis"),
], ids=["unknown-preset", "unknown-subtable", "error-motion-kind", "error-motion-link", "bending-axis"])
def test_bad_preset_tables_are_named(tmp_path, extra, pattern):
    path = tmp_path / "world.toml"
    path.write_text(_world_text(extra))
    with pytest.raises(WorldFileError, match=pattern) as info:
        load_world(path, load_robot(scene_dir("ar607") / "robot.toml"))
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("key, value, pattern", [
    ("thermal_rise_k", "-1.0", r"unmodeled\.thesis-like\.thermal_rise_k: expected a value >= 0"),
    ("lost_motion_rad", "[1e-4, 1e-4]", r"unmodeled\.thesis-like\.lost_motion_rad: expected a list of 6"),
    ("stiffness_ratio", "[0.0, 1.0]", r"unmodeled\.thesis-like\.stiffness_ratio: expected"),
    ("thermal_readings", "0.0", r"unmodeled\.thesis-like\.thermal_readings: expected a time constant > 0"),
    ("torque_frictoin", "0.1", r"unmodeled\.thesis-like: unknown key 'torque_frictoin'"),
])
def test_bad_preset_values_are_named(tmp_path, key, value, pattern):
    text = (scene_dir("ar607") / "world.toml").read_text()
    lines = text.splitlines()
    start = lines.index("[unmodeled.thesis-like]")
    for k in range(start + 1, len(lines)):
        if lines[k].startswith(f"{key} ="):
            lines[k] = f"{key} = {value}"
            break
        if lines[k].startswith("["):
            lines.insert(k, f"{key} = {value}")
            break
    path = tmp_path / "world.toml"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(WorldFileError, match=pattern) as info:
        load_world(path, load_robot(scene_dir("ar607") / "robot.toml"))
    assert "\n" not in str(info.value)


def test_default_table_rejects_preset_keys(tmp_path):
    text = (scene_dir("ar607") / "world.toml").read_text()
    text = text.replace("torque_gain_sigma = 0.02         # motor-current torque estimate gain error\n\n",
                        "torque_gain_sigma = 0.02\nthermal_rise_k = 3.0\n\n", 1)
    path = tmp_path / "world.toml"
    path.write_text(text)
    with pytest.raises(WorldFileError, match=r"unmodeled: unknown key 'thermal_rise_k'"):
        load_world(path, load_robot(scene_dir("ar607") / "robot.toml"))


def test_a_world_without_the_preset_says_so():
    robot, world = load_scene(SimulateOptions("ar607"))
    with pytest.raises(WorldFileError, match="unmodeled preset 'thesis-like' is not defined"):
        dataclasses.replace(world, presets={}).with_preset("thesis-like")


def test_iriss_error_motions_move_the_tool_by_their_amplitudes():
    robot, world = load_scene(SimulateOptions("iriss", unmodeled="thesis-like"))
    sim = Simulator(robot, world, np.random.default_rng(0))
    rigid = Simulator(robot, dataclasses.replace(world, unmodeled=dataclasses.replace(world.unmodeled,
                                                                                     error_motions=())),
                      np.random.default_rng(0))
    lo, hi = robot.joint_limits[2]
    for q3, lead, bow in ((lo, 0.0, 0.0), ((lo + hi) / 2, 7.5e-6, 1e-5), (hi, 1.5e-5, 0.0)):
        q = np.array([0.2, -0.3, q3, 0.0])
        values = sim.error_motion_values(q)
        assert values[:2] == pytest.approx([lead, bow])
        sim.pose(q)
        rigid.pose(q)
        site = sim.scene.site_ids[0]
        moved = np.linalg.norm(sim.data.site_xpos[site] - rigid.data.site_xpos[site])
        expected = np.linalg.norm([lead, bow, bow / 2])  # lead, straightness x and y, before run-out
        assert abs(moved - expected) < 1.2e-5  # the run-out adds at most ~10 um at the tip
    assert sim.scene.prescribed_qpos_adr.size == 5


def test_iriss_thesis_like_simulates(tmp_path):
    simulate(SimulateOptions("iriss", seed=1, unmodeled="thesis-like"), tmp_path / "x",
             experiment_overrides={"n_calibration": 5, "n_validation": 3})
    assert json.loads((tmp_path / "x" / "manifest.json").read_text())["options"]["unmodeled"] == "thesis-like"
