"""design -> simulate --poses -> calibrate: the designed poses are what MuJoCo measures."""

from __future__ import annotations

import json

import numpy as np

from calib.data import load_measurements
from calib.design import load_pool
from calib.robot import load_robot
from fkcal.cli import main
from scenes import scene_dir

# CT of the IRISS scene's device pose (world.toml [device]), ZYX Euler angles.
CT = "0.00596,0.01116,0.00264,0.46059238960130355,-1.5538666330505517,-3.1278045524990383"


def test_designed_poses_are_measured_as_the_calibration_set(tmp_path, capsys):
    robot_path = scene_dir("iriss") / "robot.toml"
    poses = tmp_path / "poses.csv"
    assert main(["design", "--robot", str(robot_path), "--constraints", str(scene_dir("iriss") / "design.toml"),
                 "--n", "10", "--ct", CT, "--seed", "1", "--out", str(poses)]) == 0
    out = tmp_path / "run"
    assert main(["simulate", "iriss", "--out", str(out), "--poses", str(poses), "--unmodeled", "none"]) == 0
    robot = load_robot(out / "robot.toml")
    designed = load_pool(poses, robot)
    measured = load_measurements(out / "calibration.csv", robot)
    # Every designed pose meets the constraints at the prior, so the device sees all of them.
    np.testing.assert_array_equal(measured.q, designed.q)
    np.testing.assert_array_equal(measured.tool, designed.tool)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["options"]["poses"] == "poses.csv" and manifest["counts"]["calibration"] == 10
    assert manifest["options"]["keep_volumes"] is False  # recorded (it was not: the bench audit)
    assert main(["calibrate", "--robot", str(out / "robot.toml"), "--data", str(out / "calibration.csv"),
                 "--validate", str(out / "validation.csv")]) == 0
    assert "validation" in capsys.readouterr().out
