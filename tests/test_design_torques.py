"""``fkcal design --gravity``: joint torques of generated and moved poses from a MuJoCo model's load.

The reference torques are the closed-form gravity torques of a three-joint arm (a vertical joint,
then two horizontal ones carrying point masses), not MuJoCo's.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib.data import Measurements
from calib.design.torques import gravity_torques
from calib.identifiability import analyze
from calib.model import CalibrationModel
from calib.parameters import ParameterLayout
from calib.robot import load_robot
from fkcal.cli import main

G = 9.81  # MuJoCo's default gravity [m/s^2]
M2, L2C, L2 = 4.0, 0.2, 0.45  # link 2: mass [kg], its centre of mass and length along its x [m]
M3, L3C, L3 = 2.5, 0.15, 0.35
ARM = f"""<mujoco model="rrr">
  <compiler angle="radian"/>
  <worldbody>
    <body name="base">
      <body name="link1">
        <joint name="j1" axis="0 0 1" range="-3 3"/>
        <inertial pos="0 0 0.1" mass="6" diaginertia="0.1 0.1 0.1"/>
        <body name="link2" pos="0 0 0.3">
          <joint name="j2" axis="{{A2}}" range="-2 2"/>
          <inertial pos="{L2C} 0 0" mass="{M2}" diaginertia="0.01 0.05 0.05"/>
          <body name="link3" pos="{L2} 0 0">
            <joint name="j3" axis="0 1 0" range="-2.5 2.5"/>
            <inertial pos="{L3C} 0 0" mass="{M3}" diaginertia="0.01 0.03 0.03"/>
            <body name="flange" pos="{L3} 0 0">
              <site name="a" pos="0.05 0 0.02"/>
              <site name="b" pos="0 0.06 -0.03"/>
              <site name="c" pos="-0.02 -0.05 0.07"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def analytic_torques(q: np.ndarray) -> np.ndarray:
    """tau = the load's torque on each joint: -dV/dq of the point masses (turning by q about +y
    takes x to (cos q, 0, -sin q))."""
    p2, p3 = q[:, 1], q[:, 1] + q[:, 2]
    tau = np.zeros_like(q)
    tau[:, 1] = G * (M2 * L2C * np.cos(p2) + M3 * (L2 * np.cos(p2) + L3C * np.cos(p3)))
    tau[:, 2] = G * M3 * L3C * np.cos(p3)
    return tau


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    d = tmp_path_factory.mktemp("gravity")
    (d / "arm.xml").write_text(ARM.format(A2="0 1 0"))
    assert main(["import-mjcf", str(d / "arm.xml"), "--base", "base", "--tip", "flange", "--tool", "a=a",
                 "--tool", "b=b", "--tool", "c=c", "--compliance", "all", "--out", str(d / "robot.toml")]) == 0
    (d / "design.toml").write_text("[joints]\nlimits = [[-3.0, 3.0], [-2.0, 2.0], [-2.5, 2.5]]\n")
    return d


def test_the_torques_are_the_load_s_gravity_torques(arm):
    torques = gravity_torques(arm / "arm.xml", "base", "flange", load_robot(arm / "robot.toml"))
    q = np.random.default_rng(0).uniform(-2, 2, (30, 3))
    np.testing.assert_allclose(torques(q), analytic_torques(q), rtol=1e-12, atol=1e-12)


def test_a_compliance_design_from_the_model_s_torques(arm, capsys):
    out = arm / "poses.csv"
    argv = ["design", "--robot", str(arm / "robot.toml"), "--constraints", str(arm / "design.toml"), "--n", "12",
            "--ct", "1.0,0.5,0.2,0.1,0.0,0.0", "--out", str(out), "--json", str(arm / "design.json")]
    assert main(argv) == 0
    rigid = json.loads((arm / "design.json").read_text())
    assert {"C2", "C3"} <= set(rigid["fixed"])  # generated poses have no torques: every C held
    capsys.readouterr()
    assert main([*argv, "--gravity", str(arm / "arm.xml"), "--base", "base", "--tip", "flange"]) == 0
    printed = capsys.readouterr().out
    assert "torques: gravity load of" in printed and "tau1 (at most" in printed  # the vertical joint: no torque
    doc = json.loads((arm / "design.json").read_text())
    assert "C1" in doc["fixed"] and "C2" in doc["free"] and "C3" in doc["free"]
    # The CRB of the designed poses with the closed-form torques, by calib's identifiability analysis.
    robot = load_robot(arm / "robot.toml")
    q, tool = np.array(doc["q"]), np.array(doc["tool"])
    data = Measurements(q, analytic_torques(q), tool, np.zeros((len(q), 3)), np.zeros((len(q), 0, 3)))
    layout = ParameterLayout.for_robot(robot)
    beta = layout.nominal(robot)
    beta[layout.ct] = [1.0, 0.5, 0.2, 0.1, 0.0, 0.0]
    report = analyze(CalibrationModel(robot, data), beta, tuple(doc["free"]))
    for name in doc["free"]:
        assert doc["crb_std"][name] == pytest.approx(report.crb_std[name], rel=1e-6), name


def test_a_model_of_another_robot_is_refused(arm, tmp_path, capsys):
    (tmp_path / "turned.xml").write_text(ARM.format(A2="0 -1 0"))  # joint 2 turns the other way
    capsys.readouterr()
    assert main(["design", "--robot", str(arm / "robot.toml"), "--constraints", str(arm / "design.toml"), "--n", "8",
                 "--gravity", str(tmp_path / "turned.xml"), "--base", "base", "--tip", "flange",
                 "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err
    assert "are not the robot file's" in err and "--gravity must be a model of this robot" in err, err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "p.csv").exists()


@pytest.mark.parametrize(("extra", "message"), [
    (["--base", "base"], "--base: only with --gravity"),
    (["--gravity", "{d}/arm.xml", "--base", "base"], "--gravity: needs --base and --tip"),
    (["--gravity", "{d}/arm.xml", "--base", "base", "--tip", "nowhere"], "--tip 'nowhere' is not a body"),
    (["--gravity", "{d}/arm.xml", "--base", "base", "--tip", "flange", "--pool", "{d}/pool.csv"],
     "the pool has torque columns and a torque model is given"),
])
def test_gravity_option_mistakes_are_one_line_and_exit_2(arm, capsys, extra, message):
    (arm / "pool.csv").write_text("q1,q2,q3,tool,tau1,tau2,tau3\n" + "".join(
        f"{a},{b},{c},{k % 3},0,{a + b},{b - c}\n" for k, (a, b, c) in
        enumerate(np.random.default_rng(1).uniform(-1, 1, (40, 3)))))
    capsys.readouterr()
    argv = ["design", "--robot", str(arm / "robot.toml"), "--constraints", str(arm / "design.toml"), "--n", "8",
            "--out", str(arm / "x.csv"), *[e.format(d=arm) for e in extra]]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


def test_a_scara_s_vertical_axes_carry_no_torque(tmp_path, capsys):
    """Every axis along gravity: the model's torques are rounding noise (~1e-15 N m), not
    information on C; relative to the largest of them they looked like a signal."""
    scara = ARM.format(A2="0 0 1").replace('<joint name="j3" axis="0 1 0"', '<joint name="j3" axis="0 0 1"')
    (tmp_path / "scara.xml").write_text(scara)
    assert main(["import-mjcf", str(tmp_path / "scara.xml"), "--base", "base", "--tip", "flange", "--tool", "a=a",
                 "--tool", "b=b", "--tool", "c=c", "--compliance", "all", "--out", str(tmp_path / "robot.toml")]) == 0
    (tmp_path / "d.toml").write_text("format = 1\n")
    capsys.readouterr()
    assert main(["design", "--robot", str(tmp_path / "robot.toml"), "--constraints", str(tmp_path / "d.toml"),
                 "--n", "8", "--gravity", str(tmp_path / "scara.xml"), "--base", "base", "--tip", "flange",
                 "--out", str(tmp_path / "p.csv"), "--json", str(tmp_path / "d.json")]) == 0
    assert "tau1 (at most" in capsys.readouterr().out
    assert {"C1", "C2", "C3"} <= set(json.loads((tmp_path / "d.json").read_text())["fixed"])


ARM6 = """<mujoco model="arm6">
  <compiler angle="radian"/>
  <option gravity="0 0 -9.81"/>
  <worldbody>
    <body name="base" pos="0.2 -0.1 0.5" euler="0.6 -0.3 0.2">
      <inertial pos="0 0 0.05" mass="20" diaginertia="1 1 1"/>
      <body name="link1" pos="0 0 0.1">
        <joint name="j1" axis="0 0 1" range="-3 3"/>
        <inertial pos="0.02 0.01 0.1" mass="6" diaginertia="0.1 0.1 0.1"/>
        <body name="link2" pos="0.05 0 0.25" euler="-1.5707963267948966 0 0">
          <joint name="j2" axis="0 0 1" range="-2 2"/>
          <inertial pos="0.2 0.01 0.03" mass="4" diaginertia="0.01 0.05 0.05"/>
          <body name="link3" pos="0.45 0 0">
            <joint name="j3" axis="0 0 1" range="-2.5 2.5"/>
            <inertial pos="0.1 -0.02 0.0" mass="2.5" diaginertia="0.01 0.03 0.03"/>
            <body name="link4" pos="0.05 0.35 0" euler="-1.5707963267948966 0 0">
              <joint name="j4" axis="0 0 1" range="-3 3"/>
              <inertial pos="0 0.01 -0.05" mass="1.5" diaginertia="0.01 0.01 0.01"/>
              <body name="link5" pos="0 0 0" euler="1.5707963267948966 0 0">
                <joint name="j5" axis="0 0 1" range="-2 2"/>
                <inertial pos="0 0.03 0.01" mass="1.0" diaginertia="0.005 0.005 0.005"/>
                <body name="flange" pos="0 0.1 0" euler="-1.5707963267948966 0 0">
                  <joint name="j6" axis="0 0 1" range="-3 3"/>
                  <inertial pos="0 0 0.01" mass="0.4" diaginertia="0.001 0.001 0.001"/>
                  <site name="a" pos="0.05 0 0.08"/>
                  <site name="b" pos="0 0.06 0.1"/>
                  <site name="c" pos="-0.04 -0.05 0.07"/>
                  <body name="payload" pos="0.03 0.02 0.12">
                    <inertial pos="0.01 0 0" mass="2.0" diaginertia="0.01 0.01 0.01"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def test_a_calibrated_robot_file_of_the_model_is_accepted(tmp_path):
    """At some joint values axes 2 and 5 pass within a degree of parallel; there a 2 mrad change of
    alpha3 (a calibrated robot file) moved their skew distance by 2 cm and was refused."""
    import tomllib

    from calib.robot import robot_from_dict, robot_to_toml

    (tmp_path / "arm6.xml").write_text(ARM6)
    assert main(["import-mjcf", str(tmp_path / "arm6.xml"), "--base", "base", "--tip", "flange",
                 "--out", str(tmp_path / "robot.toml")]) == 0
    doc = tomllib.loads((tmp_path / "robot.toml").read_text())
    doc["joint"][2]["alpha"] += 2e-3  # a calibration's deviation
    (tmp_path / "calibrated.toml").write_text(robot_to_toml(robot_from_dict(doc)))
    nominal = gravity_torques(tmp_path / "arm6.xml", "base", "flange", load_robot(tmp_path / "robot.toml"))
    calibrated = gravity_torques(tmp_path / "arm6.xml", "base", "flange", load_robot(tmp_path / "calibrated.toml"))
    q = np.random.default_rng(2).uniform(-2, 2, (5, 6))
    np.testing.assert_array_equal(calibrated(q), nominal(q))  # the model's torques, whichever file named it
