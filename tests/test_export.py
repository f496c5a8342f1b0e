"""fkcal export: the calibrated robot file reproduces the calibrated model."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib.bench import bench_problem
from calib.data import measurements_to_csv
from calib.export import calibrated_robot
from calib.kinematics import tool_poses
from calib.parameters import ParameterLayout
from calib.prior import PriorError, load_prior
from calib.robot import load_robot, robot_to_toml
from fkcal.cli import main


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    robot, data, _ = bench_problem(1)
    d = tmp_path_factory.mktemp("export")
    (d / "robot.toml").write_text(robot_to_toml(robot))
    (d / "cal.csv").write_text(measurements_to_csv(data, robot))
    assert main(["calibrate", "--robot", str(d / "robot.toml"), "--data", str(d / "cal.csv"),
                 "--out", str(d / "result.json")]) == 0
    return d


def test_exported_robot_reproduces_the_calibrated_kinematics(calibrated, capsys):
    d = calibrated
    assert main(["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--out",
                 str(d / "calibrated.toml")]) == 0
    robot = load_robot(d / "robot.toml")
    exported = load_robot(d / "calibrated.toml")
    result = json.loads((d / "result.json").read_text())
    layout = ParameterLayout.for_robot(robot)
    beta = np.array([result["params"][n] for n in layout.names])
    rng = np.random.default_rng(0)
    lo, hi = robot.joint_limits.T
    q = rng.uniform(lo, hi, (50, robot.n_joints))
    tau = rng.normal(0, 20, q.shape)
    tool = rng.integers(0, len(robot.tools), 50)
    a = tool_poses(robot, beta[layout.kinematic], q, tau, tool)
    b = tool_poses(exported, ParameterLayout.for_robot(exported).nominal(exported)[layout.kinematic], q, tau, tool)
    np.testing.assert_allclose(b.p, a.p, atol=1e-12)
    np.testing.assert_allclose(b.R, a.R, atol=1e-12)
    text = (d / "calibrated.toml").read_text()
    assert text.startswith("# Calibrated by fkcal from") and "T_cmm_base" in text


def test_calibrated_robot_changes_only_kinematics(calibrated):
    robot = load_robot(calibrated / "robot.toml")
    out = calibrated_robot(robot, load_prior(calibrated / "result.json", robot))
    assert out.tools == robot.tools and out.measurement == robot.measurement
    assert [j.limits for j in out.joints] == [j.limits for j in robot.joints]


def test_a_result_of_another_robot_is_refused(calibrated, tmp_path, capsys):
    doc = json.loads((calibrated / "result.json").read_text())
    del doc["params"]["beta6"]
    (tmp_path / "r.json").write_text(json.dumps(doc))
    assert main(["export", str(tmp_path / "r.json"), "--robot", str(calibrated / "robot.toml"),
                 "--out", str(tmp_path / "x.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "params has no 'beta6'" in err[0]
    (tmp_path / "s.json").write_text(json.dumps({"format": "fkcal.summary/1"}))
    with pytest.raises(PriorError, match="format 'fkcal.summary/1'"):
        load_prior(tmp_path / "s.json", load_robot(calibrated / "robot.toml"))


@pytest.mark.parametrize("fmt", ["toml", "urdf", "mjcf"])
def test_export_with_another_robot_file_than_the_calibrated_one_is_refused(calibrated, tmp_path, capsys, fmt):
    """The robot file gives the export its tools, limits and names, the result its values: a
    file whose nominal geometry is not the result's (d1 in mm) was exported silently."""
    from dataclasses import replace

    robot = load_robot(calibrated / "robot.toml")
    other = replace(robot, joints=(replace(robot.joints[0], d=robot.joints[0].d * 1000), *robot.joints[1:]))
    (tmp_path / "other.toml").write_text(robot_to_toml(other))
    assert main(["export", str(calibrated / "result.json"), "--robot", str(tmp_path / "other.toml"),
                 "--format", fmt, "--out", str(tmp_path / f"x.{fmt}")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert (f"result.json: calibrated from another robot file: nominal d1 = {robot.joints[0].d!r} there, "
            f"{other.joints[0].d!r} in {tmp_path / 'other.toml'}") in err[0]
    assert not (tmp_path / f"x.{fmt}").exists()


@pytest.mark.parametrize("change", ["fewer", "moved", "renamed"])
def test_export_with_other_tools_than_the_calibrated_ones_is_refused(calibrated, tmp_path, capsys, change):
    """The compensation audit: a robot file with a tool removed or moved 10 cm was exported
    with exit 0, carrying a tool that was never calibrated. result.json now records the tools."""
    from dataclasses import replace

    robot = load_robot(calibrated / "robot.toml")
    tools = list(robot.tools)
    if change == "fewer":
        tools = tools[:-1]
    elif change == "moved":
        T = tools[0].T_flange_tool.copy()
        T[0, 3] += 0.1
        tools[0] = replace(tools[0], T_flange_tool=T)
    else:
        tools[0] = replace(tools[0], name="other")
    (tmp_path / "other.toml").write_text(robot_to_toml(replace(robot, tools=tuple(tools))))
    doc = json.loads((calibrated / "result.json").read_text())
    assert [t["name"] for t in doc["tools"]] == [t.name for t in robot.tools]
    assert main(["export", str(calibrated / "result.json"), "--robot", str(tmp_path / "other.toml"),
                 "--out", str(tmp_path / "x.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tool" in err[0] and "give the robot.toml the result was calibrated from" in err[0]
    assert not (tmp_path / "x.toml").exists()
    # A result without "tools" (an earlier fkcal) is not checked for them.
    del doc["tools"]
    (tmp_path / "old.json").write_text(json.dumps(doc))
    assert main(["export", str(tmp_path / "old.json"), "--robot", str(tmp_path / "other.toml"),
                 "--out", str(tmp_path / "y.toml")]) == 0


@pytest.mark.parametrize("fmt", ["toml", "urdf", "mjcf"])
def test_a_compliance_below_zero_within_the_noise_is_exported_as_zero(calibrated, tmp_path, capsys, fmt):
    """A stiff joint's C is 0 within its sigma and half the time below: README's AR-607 example (seed 0)
    identified C6 = -1.8e-6 +- 6.7e-5 rad/(N m), and every export of it was exit 2, which broke README's
    chain (the README walk-through audit). Within 5 sigma it is exported as 0, and the file and stderr
    say so; beyond, it is still refused (tests/test_torque_sign.py)."""
    result = json.loads((calibrated / "result.json").read_text())
    name = next(n for n in result["free"] if n.startswith("C") and result["std"][n])
    result["params"][name] = -0.2 * result["std"][name]
    (tmp_path / "result.json").write_text(json.dumps(result))
    out = tmp_path / f"calibrated.{fmt}"
    assert main(["export", str(tmp_path / "result.json"), "--robot", str(calibrated / "robot.toml"),
                 "--format", fmt, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"note: {tmp_path / 'result.json'}: Compliance exported as 0: {name} = " in err and f"{name} = 0" in err, err
    text = out.read_text()
    assert "Compliance exported as 0" in text and "(within the noise)" in text
    if fmt == "toml":
        j = load_robot(out).joints[int(name[1:]) - 1]
        assert j.compliance and j.C == 0.0
    result["params"][name] = -6 * result["std"][name]
    (tmp_path / "result.json").write_text(json.dumps(result))
    assert main(["export", str(tmp_path / "result.json"), "--robot", str(calibrated / "robot.toml"),
                 "--format", fmt, "--out", str(tmp_path / f"again.{fmt}")]) == 2
    assert "is negative by 6 sigma" in capsys.readouterr().err



def test_a_negative_compliance_without_a_sigma_is_refused(calibrated, tmp_path, capsys):
    """Without a covariance nothing says a negative C is noise: still exit 2, naming the result."""
    result = json.loads((calibrated / "result.json").read_text())
    name = next(n for n in result["free"] if n.startswith("C"))
    result["params"][name] = -1e-6
    del result["covariance"]
    (tmp_path / "result.json").write_text(json.dumps(result))
    assert main(["export", str(tmp_path / "result.json"), "--robot", str(calibrated / "robot.toml"),
                 "--out", str(tmp_path / "c.toml")]) == 2
    err = capsys.readouterr().err
    assert f"{name} = -1e-06 rad/(N m) is negative and the result has no sigma for it" in err, err


def test_the_exported_as_zero_note_is_replaced_by_a_later_export_into_a_template():
    """A template export replaces the comment lines an earlier export wrote (PROVENANCE_STARTS): the
    new note had no such start, so a stale one stayed (the diff review)."""
    from calib.export import EXPORTED_AS_ZERO, PROVENANCE_STARTS

    assert EXPORTED_AS_ZERO in PROVENANCE_STARTS
