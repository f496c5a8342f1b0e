"""Defects found by the data-in / model-out audit (calibrate, validate, compensate, identifiability, export)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import perturbed_truth, random_configs, random_robot, synthesize

from calib.compensation import parse_targets
from calib.data import measurements_to_csv
from calib.errors import DataError
from calib.io import write_json
from calib.parameters import ParameterLayout
from calib.robot import robot_to_toml
from fkcal.cli import main


@pytest.fixture
def robot6(rng):
    return random_robot(rng, n_tools=2)


def _joint_rows(robot, n, seed=0):
    lo, hi = robot.joint_limits.T
    q = np.random.default_rng(seed).uniform(0.5 * lo, 0.5 * hi, (n, robot.n_joints))
    return [",".join(repr(float(v)) for v in row) for row in q]


def test_target_errors_name_the_file_line_after_blank_lines(robot6):
    """Row numbers are file lines (README): blank lines before a bad target count."""
    header = ",".join(f"q{i}" for i in range(1, 7))
    rows = _joint_rows(robot6, 3)
    bad = "3.0," + rows[2].split(",", 1)[1]  # q1 = 3 is outside [-2.5, 2.5]
    text = "\n".join([header, rows[0], "", "", rows[1], bad]) + "\n"
    with pytest.raises(DataError, match=r"row 6, column q1"):
        parse_targets(text, robot6, "t.csv")
    pose = "px,py,pz,zx,zy,zz\n0.3,0.2,0.4,0,0,1\n\n0.3,0.2,0.4,0,0,2\n"
    with pytest.raises(DataError, match=r"row 4, columns zx,zy,zz"):
        parse_targets(pose, robot6, "t.csv")


def test_compensate_warns_of_missed_targets_by_file_line(robot6, tmp_path, capsys):
    """The IK-miss warning names file lines too: a blank line shifts them. (The model differs
    from the nominal robot, so no IK reaches the tolerance of 1e-300 m; on the nominal itself
    the start is exact.)"""
    (tmp_path / "robot.toml").write_text(robot_to_toml(robot6))
    moved = replace(robot6, joints=(replace(robot6.joints[0], d=robot6.joints[0].d + 1e-3), *robot6.joints[1:]))
    (tmp_path / "model.toml").write_text(robot_to_toml(moved))
    header = ",".join(f"q{i}" for i in range(1, 7))
    (tmp_path / "targets.csv").write_text("\n".join([header, "", *_joint_rows(robot6, 2)]) + "\n")
    code = main(["compensate", "--model", str(tmp_path / "model.toml"), "--nominal", str(tmp_path / "robot.toml"),
                 "--targets", str(tmp_path / "targets.csv"), "--out", str(tmp_path / "j.csv"),
                 "--position-tol", "1e-300", "--starts", "1"])
    assert code == 3  # targets not reached (exit 0 until the compensation audit)
    assert "target row(s) 3, 4 " in capsys.readouterr().err


def test_export_of_a_negative_compliance_names_the_result_and_the_remedy(robot6, tmp_path, capsys):
    """A stiff joint declared compliant can be identified with C slightly below 0: export says so
    about the result (not about the file it would write) and how to get a robot file."""
    (tmp_path / "robot.toml").write_text(robot_to_toml(robot6))
    layout = ParameterLayout.for_robot(robot6)
    params = dict(zip(layout.names, (float(v) for v in layout.nominal(robot6)), strict=True))
    params["C2"] = -1.7e-7
    write_json(tmp_path / "result.json", "result", {"params": params, "free": [], "covariance": []})
    code = main(["export", str(tmp_path / "result.json"), "--robot", str(tmp_path / "robot.toml"),
                 "--out", str(tmp_path / "calibrated.toml")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and "result.json: C2 = -1.7e-07" in err and "joint 2 compliance = false" in err
    assert not (tmp_path / "calibrated.toml").exists()


def test_a_prior_calibrated_in_another_euler_sequence_is_refused(rng, tmp_path, capsys):
    """--prior: CT angles of a result calibrated with measurement.euler = "XYZ" mean another rotation
    in a "ZYX" robot; held at their values (partial calibration) they would be read wrongly."""
    robot = random_robot(rng, n_tools=2)
    beta = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 40)
    data = synthesize(robot, beta, q, rng.uniform(-50, 50, q.shape), rng.integers(0, 2, 40), rng, noise=True)
    xyz = replace(robot, measurement=replace(robot.measurement, euler="XYZ"))
    (tmp_path / "xyz.toml").write_text(robot_to_toml(xyz))
    (tmp_path / "zyx.toml").write_text(robot_to_toml(robot))
    (tmp_path / "cal.csv").write_text(measurements_to_csv(data, robot))
    assert main(["calibrate", "--robot", str(tmp_path / "xyz.toml"), "--data", str(tmp_path / "cal.csv"),
                 "--out", str(tmp_path / "result.json")]) == 0
    capsys.readouterr()
    free = ",".join(n for n in ParameterLayout.for_robot(robot).names if n.endswith("5"))
    code = main(["calibrate", "--robot", str(tmp_path / "zyx.toml"), "--data", str(tmp_path / "cal.csv"),
                 "--prior", str(tmp_path / "result.json"), "--free", free])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert "result.json: its ct_r1..ct_r3 read in this robot's Euler sequence 'ZYX'" in err
    # The same result with its own robot file is a valid prior.
    assert main(["calibrate", "--robot", str(tmp_path / "xyz.toml"), "--data", str(tmp_path / "cal.csv"),
                 "--prior", str(tmp_path / "result.json"), "--free", free]) == 0


def test_a_prior_at_a_gimbal_lock_of_its_own_sequence_is_accepted(rng, tmp_path):
    """The check above must not refuse a result whose CT sits within scipy's gimbal-lock band
    (ZYZ with ct_r2 = 1e-8: a device nearly aligned with the base), where the angles give back
    the rotation to ~2e-8 only."""
    from calib.parameters import ct_from_transform, transform_from_ct
    from calib.prior import load_prior

    robot = random_robot(rng, n_tools=1, euler="ZYZ")
    layout = ParameterLayout.for_robot(robot)
    T = transform_from_ct(np.array([0.1, 0.2, 0.3, 0.7, 1e-8, -0.4]), "ZYZ")
    beta = layout.nominal(robot)
    beta[layout.ct] = ct_from_transform(T, "ZYZ")
    params = dict(zip(layout.names, (float(v) for v in beta), strict=True))
    write_json(tmp_path / "result.json", "result", {"params": params, "T_cmm_base": T.tolist()})
    np.testing.assert_array_equal(load_prior(tmp_path / "result.json", robot).T_cmm_base, T)


@pytest.mark.parametrize("column", ["q2", "px", "tool"])
def test_a_digit_separator_is_not_a_number(rng, column):
    """float() and numpy read "1_0" as 10 and int() does too: a CSV cell like that is refused,
    naming the row and column; underscores elsewhere (an extra column, its header) are fine."""
    from calib.data import parse_measurements

    robot = random_robot(rng, n_tools=2)
    beta = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 12)
    data = synthesize(robot, beta, q, rng.uniform(-50, 50, q.shape), rng.integers(0, 2, 12), rng, noise=True)
    text = measurements_to_csv(data, robot, extra={"pose_id": np.arange(12)})
    lines = text.splitlines()
    header = lines[0].split(",")
    lines[0] = lines[0].replace("pose_id", "pose_id_2")
    assert parse_measurements("\n".join(lines) + "\n", robot, "m.csv").n_poses == 12  # "_" in the text is fine
    cells = lines[5].split(",")
    cells[header.index(column)] = "1_0"
    lines[5] = ",".join(cells)
    with pytest.raises(DataError, match=rf"m.csv, row 6, column {column}: expected a.* got '1_0'"):
        parse_measurements("\n".join(lines) + "\n", robot, "m.csv")


def test_a_digit_separator_in_targets_and_pools_is_refused(robot6, tmp_path):
    from calib.design.errors import DesignError
    from calib.design.io import load_pool

    rows = _joint_rows(robot6, 2)
    header = ",".join(f"q{i}" for i in range(1, 7))
    with pytest.raises(DataError, match=r"row 3, column q1: expected a number, got '1_0'"):
        parse_targets("\n".join([header, rows[0], "1_0," + rows[1].split(",", 1)[1]]) + "\n", robot6, "t.csv")
    with pytest.raises(DataError, match=r"row 2, column tool: expected an integer index, got '0_1'"):
        parse_targets(f"{header},tool\n{rows[0]},0_1\n", robot6, "t.csv")
    (tmp_path / "pool.csv").write_text(f"{header},tool\n{rows[0]},1_0\n")
    with pytest.raises(DesignError, match=r"row 2, column tool: expected an integer index, got '1_0'"):
        load_pool(tmp_path / "pool.csv", robot6)


def test_an_output_that_is_a_folder_is_refused_before_the_work(rng, tmp_path, capsys, monkeypatch):
    """--out DIR: one line naming the option, before the calibration runs (not after it)."""
    import calib.identify

    robot = random_robot(rng, n_tools=2)
    data = synthesize(robot, perturbed_truth(robot, rng), random_configs(robot, rng, 30),
                      rng.uniform(-50, 50, (30, 6)), rng.integers(0, 2, 30), rng, noise=True)
    (tmp_path / "robot.toml").write_text(robot_to_toml(robot))
    (tmp_path / "cal.csv").write_text(measurements_to_csv(data, robot))
    (tmp_path / "out").mkdir()
    monkeypatch.setattr(calib.identify, "calibrate", lambda *a, **k: pytest.fail("calibrated before refusing --out"))
    code = main(["calibrate", "--robot", str(tmp_path / "robot.toml"), "--data", str(tmp_path / "cal.csv"),
                 "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and f"{tmp_path / 'out'}: is a folder; --out expects a file name" in err


def test_targets_csv_checks_its_header_and_values_as_the_measurement_csv(robot6):
    """Duplicated or extra joint columns and implausible values are refused; axes rounded to a few
    digits (|norm - 1| <= 2e-4, as measured directions) are accepted and made orthonormal."""
    header = ",".join(f"q{i}" for i in range(1, 7))
    row = _joint_rows(robot6, 1)[0]
    with pytest.raises(DataError, match=r"t.csv: column 'q2' appears 2 times"):
        parse_targets(f"{header},q2\n{row},0.1\n", robot6, "t.csv")
    with pytest.raises(DataError, match=r"t.csv: column 'q7' but the robot file has only 6 joints"):
        parse_targets(f"{header},q7\n{row},0.1\n", robot6, "t.csv")
    with pytest.raises(DataError, match=r"t.csv, row 2, column py: 2e\+07 is not a plausible SI value"):
        parse_targets("px,py,pz\n0.3,2e7,0.4\n", robot6, "t.csv")
    t = parse_targets("px,py,pz,zx,zy,zz,xx,xy,xz\n0.3,0.2,0.4,0.7071,0,0.7071,0.7071,0,-0.70712\n", robot6, "t.csv")
    assert t.z is not None and t.x is not None
    np.testing.assert_allclose(np.linalg.norm(t.z, axis=1), 1.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(t.x, axis=1), 1.0, rtol=0, atol=1e-15)
    assert abs(float(t.x[0] @ t.z[0])) < 1e-15
    np.testing.assert_allclose(t.z[0], [np.sqrt(0.5), 0, np.sqrt(0.5)], atol=1e-15)
    with pytest.raises(DataError, match=r"row 2, columns zx,zy,zz: norm 0.9\d+; expected a unit vector"):
        parse_targets("px,py,pz,zx,zy,zz\n0.3,0.2,0.4,0.705,0,0.705\n", robot6, "t.csv")


def test_targets_and_pools_read_comments_and_say_why_a_column_is_missing(robot6, tmp_path):
    from calib.design.errors import DesignError
    from calib.design.io import load_pool

    rows = _joint_rows(robot6, 3)
    header = ",".join(f"q{i}" for i in range(1, 7))
    text = "\n".join(["# targets for run 7", header, rows[0], "# the next two from the planner", rows[1], rows[2]])
    targets = parse_targets(text + "\n", robot6, "t.csv")
    assert targets.rows.tolist() == [3, 5, 6]
    bad = text.replace(rows[2], "x," + rows[2].split(",", 1)[1])
    with pytest.raises(DataError, match=r"^t\.csv, row 6, column q1: expected a number"):
        parse_targets(bad + "\n", robot6, "t.csv")
    with pytest.raises(DataError, match=r"missing column 'q1' \(the header has 'Q1': column names are "
                                        r"case-sensitive\); give all of q1,"):
        parse_targets(text.replace("q1", "Q1") + "\n", robot6, "t.csv")
    pose = "PX,PY,PZ\n0.3,0.2,0.4\n"
    with pytest.raises(DataError, match=r"not both \(the header has 'PX': column names are case-sensitive\)$"):
        parse_targets(pose, robot6, "t.csv")
    with pytest.raises(DataError, match=r"^t\.csv: expected either .* not both$"):
        parse_targets(f"{header},px,py,pz\n{rows[0]},0,0,0\n", robot6, "t.csv")
    (tmp_path / "pool.csv").write_text(text + "\n")
    pool = load_pool(tmp_path / "pool.csv", robot6)
    assert pool.q.shape == (3, 6)
    (tmp_path / "pool.csv").write_text(text.replace(",", ";") + "\n")
    with pytest.raises(DesignError, match=r"missing column 'q1' \(the header is one field holding ';'"):
        load_pool(tmp_path / "pool.csv", robot6)
