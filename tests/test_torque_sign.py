"""Torques of the other sign convention (a controller's motor torque, not -qfrc_bias).

Before (the CSV audit of 2026-12-24): calibrate exited 0 with C2 = -2.0e-5 rad/(N m), 2237
sigma below zero, and no warning; export then called it "noise about a stiff joint" and
advised compliance = false, which would drop a real 8 mrad deflection from the model.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from calib.bench import bench_problem
from calib.export import calibrated_robot_toml
from calib.identify import CalibrationOptions, calibrate
from calib.io import write_json
from calib.prior import PriorError, load_prior


@pytest.fixture(scope="module")
def flipped():
    robot, data, _ = bench_problem(0)
    data = replace(data, tau=-data.tau)
    return robot, data, calibrate(robot, data, CalibrationOptions())


def test_a_negative_compliance_far_below_its_noise_is_named_with_the_torque_sign(flipped):
    _, _, res = flipped
    negative = [w for w in res.warnings if w.startswith("negative compliance far beyond its noise")]
    assert len(negative) == 1 and "negate the tau columns" in negative[0]
    assert all(res.params[n] < -5 * res.std[n] for n in ("C2", "C3"))


def test_the_export_gives_the_same_cause(flipped, tmp_path):
    robot, _, res = flipped
    write_json(tmp_path / "r.json", "result", res.to_json())
    with pytest.raises(PriorError, match=r"C\d = .* is negative by .* sigma.*negate the tau columns"):
        calibrated_robot_toml(robot, load_prior(tmp_path / "r.json", robot))


def test_the_right_sign_says_nothing():
    robot, data, _ = bench_problem(0)
    res = calibrate(robot, data, CalibrationOptions())
    assert not any(w.startswith("negative compliance") for w in res.warnings)
