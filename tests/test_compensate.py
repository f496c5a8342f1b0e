"""fkcal compensate: joint values on the calibrated model that reach what the nominal model would."""

from __future__ import annotations

import numpy as np
import pytest

from calib.bench import bench_problem
from calib.data import measurements_to_csv
from calib.export import calibrated_robot
from calib.kinematics import tool_poses
from calib.parameters import ParameterLayout
from calib.prior import Prior
from calib.robot import load_robot, robot_to_toml
from fkcal.cli import main

REACH_TOL = 1e-6  # m: the acceptance for the compensated joints on the true robot


def read_csv(path):
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    rows = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    return {name: rows[:, k] for k, name in enumerate(header)}


def beta_kin(robot):
    layout = ParameterLayout.for_robot(robot)
    return layout.nominal(robot)[layout.kinematic]


@pytest.fixture(scope="module")
def robots(tmp_path_factory):
    """The bench's nominal robot and its 'true' (perturbed, compliant) robot as the calibrated model."""
    nominal, _, beta = bench_problem(7)
    true = calibrated_robot(nominal, Prior(beta, (), np.zeros((0, 0)), np.eye(4), "truth"))
    d = tmp_path_factory.mktemp("compensate")
    (d / "robot.toml").write_text(robot_to_toml(nominal))
    (d / "true.toml").write_text(robot_to_toml(true))
    return d, load_robot(d / "robot.toml"), load_robot(d / "true.toml")


def joint_targets(robot, n, seed):
    rng = np.random.default_rng(seed)
    lo, hi = robot.joint_limits.T
    q = rng.uniform(0.5 * lo, 0.5 * hi, (n, robot.n_joints))
    tau = rng.normal(0, 20, q.shape)
    tool = rng.integers(0, len(robot.tools), n)
    return q, tau, tool


def write_targets(path, columns):
    names = list(columns)
    rows = zip(*(columns[n] for n in names), strict=True)
    cell = lambda v: str(int(v)) if isinstance(v, np.integer) else repr(float(v))  # noqa: E731
    path.write_text(",".join(names) + "\n" + "\n".join(",".join(cell(v) for v in r) for r in rows) + "\n")


def test_compensated_joints_reach_the_nominal_targets_on_the_true_robot(robots, capsys):
    d, nominal, true = robots
    q, tau, tool = joint_targets(nominal, 12, 0)
    cols = {f"q{i + 1}": q[:, i] for i in range(6)} | {f"tau{i + 1}": tau[:, i] for i in range(6)} | {"tool": tool}
    write_targets(d / "targets.csv", cols)
    assert main(["compensate", "--model", str(d / "true.toml"), "--nominal", str(d / "robot.toml"),
                 "--targets", str(d / "targets.csv"), "--out", str(d / "joints.csv")]) == 0
    assert "IK reached 12/12" in capsys.readouterr().out
    out = read_csv(d / "joints.csv")
    q_comp = np.column_stack([out[f"q{i + 1}"] for i in range(6)])
    assert out["success"].all()
    want = tool_poses(nominal, beta_kin(nominal), q, tau, tool)
    reached = tool_poses(true, beta_kin(true), q_comp, tau, tool)  # the real robot, with its compliance
    uncompensated = tool_poses(true, beta_kin(true), q, tau, tool)
    before = np.linalg.norm(uncompensated.p - want.p, axis=1)
    after = np.linalg.norm(reached.p - want.p, axis=1)
    assert before.min() > 3e-4  # the uncalibrated error: ~mm
    assert after.max() < REACH_TOL
    np.testing.assert_allclose(out["uncompensated_error_m"], before, rtol=1e-9)
    # Full pose matched (6 joints): the tool axes too.
    assert np.abs(reached.R - want.R).max() < 1e-6


def test_cartesian_targets(robots, tmp_path):
    d, nominal, true = robots
    q, _, tool = joint_targets(nominal, 6, 1)
    want = tool_poses(nominal, beta_kin(nominal), q, None, tool)
    for kind in ("P", "PZ", "T"):
        cols = {"px": want.p[:, 0], "py": want.p[:, 1], "pz": want.p[:, 2], "tool": tool}
        if kind in ("PZ", "T"):
            cols |= {f"z{c}": want.R[:, k, 2] for k, c in enumerate("xyz")}
        if kind == "T":
            cols |= {f"x{c}": want.R[:, k, 0] for k, c in enumerate("xyz")}
        write_targets(tmp_path / f"{kind}.csv", cols)
        assert main(["compensate", "--model", str(d / "true.toml"), "--nominal", str(d / "robot.toml"),
                     "--targets", str(tmp_path / f"{kind}.csv"), "--out", str(tmp_path / f"{kind}_q.csv")]) == 0
        out = read_csv(tmp_path / f"{kind}_q.csv")
        q_comp = np.column_stack([out[f"q{i + 1}"] for i in range(6)])
        reached = tool_poses(true, beta_kin(true), q_comp, None, tool)
        assert out["success"].all(), kind
        assert np.linalg.norm(reached.p - want.p, axis=1).max() < REACH_TOL, kind
        if kind != "P":
            assert np.abs(reached.R[:, :, 2] - want.R[:, :, 2]).max() < 1e-6, kind
        if kind == "T":
            assert np.abs(reached.R - want.R).max() < 1e-6


def test_compensation_with_a_real_calibration_reaches_the_validation_level(robots, tmp_path):
    """The AR-607-size bench: calibrate, export, compensate; the true robot then errs at the calibration's level."""
    _, nominal, _ = robots
    robot, data, beta = bench_problem(7)
    (tmp_path / "robot.toml").write_text(robot_to_toml(robot))
    (tmp_path / "cal.csv").write_text(measurements_to_csv(data, robot))
    assert main(["calibrate", "--robot", str(tmp_path / "robot.toml"), "--data", str(tmp_path / "cal.csv"),
                 "--out", str(tmp_path / "result.json")]) == 0
    assert main(["export", str(tmp_path / "result.json"), "--robot", str(tmp_path / "robot.toml"),
                 "--out", str(tmp_path / "calibrated.toml")]) == 0
    q, tau, tool = joint_targets(robot, 12, 2)
    cols = {f"q{i + 1}": q[:, i] for i in range(6)} | {f"tau{i + 1}": tau[:, i] for i in range(6)} | {"tool": tool}
    write_targets(tmp_path / "targets.csv", cols)
    assert main(["compensate", "--model", str(tmp_path / "calibrated.toml"), "--nominal",
                 str(tmp_path / "robot.toml"), "--targets", str(tmp_path / "targets.csv"),
                 "--out", str(tmp_path / "joints.csv")]) == 0
    out = read_csv(tmp_path / "joints.csv")
    q_comp = np.column_stack([out[f"q{i + 1}"] for i in range(6)])
    layout = ParameterLayout.for_robot(robot)
    want = tool_poses(robot, beta_kin(robot), q, tau, tool).p
    before = np.linalg.norm(tool_poses(robot, beta[layout.kinematic], q, tau, tool).p - want, axis=1)
    after = np.linalg.norm(tool_poses(robot, beta[layout.kinematic], q_comp, tau, tool).p - want, axis=1)
    # The truth's base frame is the calibration's only up to the fixed d1, theta1, d2 (held at nominal, as
    # in the bench): the residual is the calibration error, 20 um noise on 243 points -> tens of um at most.
    assert np.sqrt(np.mean(before**2)) > 1e-3 and after.max() < 1e-4


def test_targets_errors(robots, tmp_path, capsys):
    d, *_ = robots
    (tmp_path / "t.csv").write_text("q1,q2,px,py,pz\n0,0,0,0,0\n")
    assert main(["compensate", "--model", str(d / "true.toml"), "--nominal", str(d / "robot.toml"),
                 "--targets", str(tmp_path / "t.csv"), "--out", str(tmp_path / "j.csv")]) == 2
    err = capsys.readouterr().err
    assert "missing column 'q3'" in err
    (tmp_path / "t.csv").write_text("px,py,pz,zx,zy,zz\n0.5,0,0.5,0,0,2\n")
    assert main(["compensate", "--model", str(d / "true.toml"), "--nominal", str(d / "robot.toml"),
                 "--targets", str(tmp_path / "t.csv"), "--out", str(tmp_path / "j.csv")]) == 2
    assert "expected a unit vector" in capsys.readouterr().err


def test_the_api_example_in_docs_runs(tmp_path, monkeypatch, capsys):
    import re
    from pathlib import Path

    text = (Path(__file__).parent.parent / "docs" / "api.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "docs/api.md", "exec"), {})
    out = capsys.readouterr().out
    assert "True ('d1', 'theta1', 'd2')" in out and "[ True  True]" in out
    for name in ("result.json", "calibrated.toml", "calibrated.urdf", "calibrated.xml"):
        assert (tmp_path / name).is_file()


@pytest.mark.parametrize("change", ["order", "name"])
def test_a_nominal_robot_whose_tools_differ_from_the_model_s_is_refused(robots, tmp_path, capsys, change):
    """Targets index the nominal robot's tools and the IK runs on the model's same index: tools
    in another order (or other tools) would silently compensate for the wrong tool."""
    from dataclasses import replace

    d, nominal, true = robots
    tools = list(nominal.tools)[::-1] if change == "order" else [replace(nominal.tools[0], name="probe"),
                                                                 *nominal.tools[1:]]
    (tmp_path / "other.toml").write_text(robot_to_toml(replace(nominal, tools=tuple(tools))))
    q, tau, tool = joint_targets(nominal, 3, 0)
    write_targets(tmp_path / "t.csv", {**{f"q{i + 1}": q[:, i] for i in range(6)}, "tool": tool})
    assert main(["compensate", "--model", str(d / "true.toml"), "--nominal", str(tmp_path / "other.toml"),
                 "--targets", str(tmp_path / "t.csv"), "--out", str(tmp_path / "j.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    names = ", ".join(t.name for t in true.tools)
    assert f"--nominal: tools {names} expected (the calibrated model's, in its order)" in err
    assert not (tmp_path / "j.csv").exists()


def test_a_compensation_far_from_the_nominal_joints_is_warned_of(robots, tmp_path, capsys):
    """Near a singularity the exact compensation of a few mm is a large joint motion: here the
    tool point passes 2 cm from joint 1's axis and q1 must turn 0.39 rad. The IK is right (the
    nearest solution), but a user about to command it must be told."""
    d, nominal, true = robots
    q = np.array([[0.8909, -0.5719, -0.4836, 0.336, -0.707, -2.7725],   # tool near the q1 axis
                  [0.3, -0.4, 0.5, 0.2, 0.9, 0.1]])                     # an ordinary pose
    write_targets(tmp_path / "t.csv", {f"q{i + 1}": q[:, i] for i in range(6)})
    assert main(["compensate", "--model", str(d / "true.toml"), "--nominal", str(d / "robot.toml"),
                 "--targets", str(tmp_path / "t.csv"), "--out", str(tmp_path / "j.csv")]) == 0
    err = capsys.readouterr().err
    got = read_csv(tmp_path / "j.csv")
    dq = np.column_stack([got[f"q{i + 1}"] for i in range(6)]) - q
    assert abs(dq[0, 0]) > 0.3 and np.abs(dq[1]).max() < 0.05  # the premise
    warned = [ln for ln in err.splitlines() if "far from the nominal" in ln]
    assert len(warned) == 1, err
    assert "row(s) 2 " in warned[0] and f"{abs(dq[0, 0]):.3g} rad on q1" in warned[0]


def test_compensated_revolute_joints_stay_within_a_turn_of_the_nominal_ones(robots):
    """q and q + 2 pi k are one pose: the value nearest the nominal joints within the limits is
    returned (the audit: whole-turn jumps on a UR5 joint at its +-2 pi limit). Joint 6 turns
    within +-6.2 rad, the others less than a turn."""
    from calib.compensation import nearest_turns

    _, nominal, _ = robots
    q_ref = np.array([[0.1, -0.2, 0.3, 0.4, -0.5, 0.6],
                      [0.0, 0.0, 0.0, 0.0, 0.0, 6.1]])
    q = np.array([[0.1, -0.2, 0.3, 0.4, -0.5, 0.6 - 4 * np.pi + 0.02],  # two turns off: back to 0.62
                  [0.0, 0.0, 0.0, 0.0, 0.0, 6.1 - 2 * np.pi]])           # 6.1 + 0 is inside: back to 6.1
    got = nearest_turns(q, q_ref, nominal)
    np.testing.assert_allclose(got[:, :5], q[:, :5], rtol=0, atol=0)
    np.testing.assert_allclose(got[:, 5], [0.62, 6.1], atol=1e-12)
    # A turn that would leave the limits is not taken: 6.1 - 2 pi stays when the nominal is -6.1.
    edge = nearest_turns(np.array([[0, 0, 0, 0, 0, 6.1 - 2 * np.pi]]), np.array([[0, 0, 0, 0, 0, -6.1]]), nominal)
    assert edge[0, 5] == pytest.approx(6.1 - 2 * np.pi)


def test_targets_not_reached_are_exit_3_with_the_joints_written(robots, tmp_path, capsys):
    """A target beyond the reach: success 0 in its row, the file still written, and exit 3 (was 0:
    a script checking the exit code would command the failed row's joints)."""
    d, nominal, true = robots
    write_targets(tmp_path / "t.csv", {"px": np.array([0.3, 5.0]), "py": np.array([0.2, 0.0]),
                                       "pz": np.array([0.4, 0.0]), "tool": np.array([0, 0])})
    code = main(["compensate", "--model", str(d / "true.toml"), "--nominal", str(d / "robot.toml"),
                 "--targets", str(tmp_path / "t.csv"), "--out", str(tmp_path / "j.csv")])
    assert code == 3
    got = read_csv(tmp_path / "j.csv")
    assert got["success"][1] == 0
    assert "1 of 2 targets not reached" in capsys.readouterr().err


def test_match_with_cartesian_targets_other_than_theirs_is_refused(robots, tmp_path, capsys):
    d, nominal, true = robots
    write_targets(tmp_path / "t.csv", {"px": np.array([0.3]), "py": np.array([0.2]), "pz": np.array([0.4])})
    args = ["compensate", "--model", str(d / "true.toml"), "--nominal", str(d / "robot.toml"),
            "--targets", str(tmp_path / "t.csv"), "--out", str(tmp_path / "j.csv")]
    assert main([*args, "--match", "T"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "match T" in err[0] and "Cartesian" in err[0] and "(P)" in err[0]
    assert main([*args, "--match", "P"]) == 0  # what they give: accepted


def test_a_correction_past_a_joint_limit_is_reached_a_turn_inward(robots, tmp_path):
    """Joint 6 turns within +-6.2 rad; at 6.1999 the calibrated model needs q6 ~1.5 mrad beyond
    the limit. The same pose a turn inward is within it: from the start a turn inward the IK
    reaches it (the audit: a UR5 at its 2 pi limit went to another arm configuration or failed)."""
    d, nominal, true = robots
    q = np.array([[0.3, -0.4, 0.5, 0.2, 0.9, 6.1999]])
    write_targets(tmp_path / "t.csv", {f"q{i + 1}": q[:, i] for i in range(6)})
    assert main(["compensate", "--model", str(d / "true.toml"), "--nominal", str(d / "robot.toml"),
                 "--targets", str(tmp_path / "t.csv"), "--out", str(tmp_path / "j.csv"), "--starts", "2"]) == 0
    got = read_csv(tmp_path / "j.csv")
    dq = np.column_stack([got[f"q{i + 1}"] for i in range(6)])[0] - q[0]
    assert got["success"][0] == 1
    assert np.abs(dq[:5]).max() < 0.02  # the same arm configuration
    assert 6.2 - 2 * np.pi < q[0, 5] + dq[5] < 0  # q6 a turn inward, past where 6.2 would be
    assert abs(dq[5] + 2 * np.pi) < 0.01


def test_joint_targets_built_in_code_are_checked_as_a_file_s():
    """Targets built in code: a NaN joint value was named as the computed target_p, and values
    beyond the joint limits came back success=False where load_targets refuses them (the library
    audit). Both are a DataError naming the row and column."""
    from calib.compensation import Targets, compensate
    from calib.errors import DataError

    robot = bench_problem(0)[0]
    with pytest.raises(DataError, match=r"row 2: q: expected finite numbers"):
        Targets("joints", tool=np.array([0]), q=np.full((1, 6), np.nan))
    with pytest.raises(DataError, match=r"row 2, column q1: 10 outside the nominal joint limits"):
        compensate(robot, robot, Targets("joints", tool=np.array([0]), q=np.full((1, 6), 10.0)))


def test_targets_rows_of_another_length_are_refused():
    from calib.compensation import Targets
    from calib.errors import DataError

    with pytest.raises(DataError, match=r"rows must give one file line per target \(3\)"):
        Targets("joints", np.zeros(3, int), q=np.zeros((3, 6)), rows=np.array([5]))


def test_a_chain_that_reaches_no_full_pose_is_said_to_when_auto_chose_t(robots, tmp_path, capsys):
    """Six joints, the last two axes collinear (alpha5 = 0, a5 = 0): the pose Jacobian has rank 5 at
    every configuration, so --match auto's T (by the joint count) misses nearly every target. The
    warning said only "IK missed its tolerance" (audit B); it now names the rank and --match PZ or P. A
    regular 6R chain has rank 6 away from its singularities."""
    from dataclasses import replace

    from calib.compensation import pose_rank

    d, nominal, true = robots
    assert pose_rank(nominal) == 6 and pose_rank(true) == 6
    joints = list(nominal.joints)
    joints[4] = replace(joints[4], alpha=0.0, a=0.0)
    flat = replace(nominal, joints=tuple(joints))
    assert pose_rank(flat) == 5
    joints[1] = replace(joints[1], a=joints[1].a + 1e-3, alpha=2e-3)
    (tmp_path / "robot.toml").write_text(robot_to_toml(flat))
    (tmp_path / "model.toml").write_text(robot_to_toml(replace(flat, joints=tuple(joints))))
    q, _, tool = joint_targets(flat, 6, 3)
    write_targets(tmp_path / "t.csv", {**{f"q{i + 1}": q[:, i] for i in range(6)}, "tool": tool})
    args = ["compensate", "--model", str(tmp_path / "model.toml"), "--nominal", str(tmp_path / "robot.toml"),
            "--targets", str(tmp_path / "t.csv"), "--out", str(tmp_path / "j.csv")]
    assert main(args) == 3
    err = capsys.readouterr().err
    assert "pose Jacobian has rank 5 at random joint values" in err and "--match PZ or P" in err, err
    assert main([*args[:-1], str(tmp_path / "p.csv"), "--match", "P"]) == 0
    assert "rank" not in capsys.readouterr().err
