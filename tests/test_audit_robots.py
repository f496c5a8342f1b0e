"""Audit of the CLI on robots and data sets unlike the scenes' (7-DOF, prismatic, SCARA-like,
1-2 joints, no tools, many tools, P/PZ/T, every Euler sequence): each test is a defect found
through the documented commands, small data, well under 2 s."""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import perturbed_truth, random_configs, random_robot, synthesize
from test_cli import run

from calib.data import measurements_to_csv
from calib.robot import robot_to_toml


def write_problem(tmp_path, robot, n=40, seed=1, torques=True, zero_torques=False, name="cal"):
    """robot.toml and a noisy CSV measured from a perturbed truth (calib's own model)."""
    rng = np.random.default_rng(seed)
    beta = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, n)
    tau = None
    if torques:
        tau = np.zeros(q.shape) if zero_torques else rng.normal(0, 20, q.shape)
    tool = rng.integers(0, len(robot.tools), n)
    data = synthesize(robot, beta, q, tau, tool, rng, noise=True)
    (tmp_path / "robot.toml").write_text(robot_to_toml(robot))
    (tmp_path / f"{name}.csv").write_text(measurements_to_csv(data, robot))
    return tmp_path / "robot.toml", tmp_path / f"{name}.csv"


def points_in_mm(csv: Path, out: Path) -> Path:
    """``csv`` with its px, py, pz in mm (the unit mistake), written to ``out``."""
    rows = [ln.split(",") for ln in csv.read_text().splitlines()]
    cols = [rows[0].index(c) for c in ("px", "py", "pz")]
    for r in rows[1:]:
        for c in cols:
            r[c] = repr(float(r[c]) * 1000.0)
    out.write_text("\n".join(",".join(r) for r in rows) + "\n")
    return out


def test_unidentifiable_parameter_gets_no_finite_sandwich_or_bootstrap_sigma(tmp_path, capsys):
    # 7R, --fix none, torques all zero: the C's, d1/theta1 (base) and the extended last link's
    # group are in the null space. std was null for all of them, but std_sandwich (and
    # std_bootstrap) used another null-space rule and gave alpha7 a finite sigma.
    robot = random_robot(np.random.default_rng(1), "RRRRRRR", n_tools=2)
    robot_path, csv = write_problem(tmp_path, robot, zero_torques=True)
    out = tmp_path / "result.json"
    code, _, _ = run(["calibrate", "--robot", robot_path, "--data", csv, "--fix", "none",
                      "--bootstrap", "3", "--out", out], capsys)
    assert code in (0, 3)
    res = json.loads(out.read_text())
    unknown = [n for n, s in res["std"].items() if s is None]
    assert "alpha7" in unknown
    for key in ("std_apriori", "std_sandwich", "std_bootstrap"):
        finite = [n for n in unknown if res[key][n] is not None]
        assert not finite, f"{key} finite for unidentifiable {finite}"


def one_line_error(code, lines, *patterns):
    assert code == 2, lines
    assert len(lines) == 1, "stderr must be exactly one line:\n" + "\n".join(lines)
    for p in patterns:
        assert re.search(p, lines[0]), f"{p!r} not in {lines[0]!r}"
    return lines[0]


@pytest.mark.parametrize("kinds", ["R", "RP"])
def test_validate_refit_tools_refuses_a_tool_frame_the_data_cannot_determine(tmp_path, capsys, kinds):
    # One joint (a circle) or a revolute + a prismatic joint with one tool: CT and the tool
    # offset are not separable; the re-fit reported "tool t0: moved 1.97 mm" for a tool that
    # had not moved (an arbitrary point of the null space), exit 0.
    robot = random_robot(np.random.default_rng(1), kinds, n_tools=1, compliance=False, extended=False)
    robot_path, csv = write_problem(tmp_path, robot, n=30, torques=False)
    code, _, lines = run(["validate", "--model", robot_path, "--data", csv, "--refit", "ct+tools"], capsys)
    one_line_error(code, lines, re.escape(str(csv)), "ct\\+tools", "t0", "--refit ct")
    # --refit ct on the same data is fine
    code, out, lines = run(["validate", "--model", robot_path, "--data", csv], capsys)
    assert code == 0, lines


def test_export_and_prior_of_a_result_that_did_not_converge_say_so(tmp_path, capsys):
    # calibrate exits 3 ("the result is not a calibration"), but export turned that result
    # into a calibrated robot file, URDF or MJCF with exit 0 and not a word about it.
    robot = random_robot(np.random.default_rng(2), "RRRR", n_tools=2, compliance=False)
    robot_path, csv = write_problem(tmp_path, robot, n=30, torques=False)
    res = tmp_path / "result.json"
    code, _, _ = run(["calibrate", "--robot", robot_path, "--data", csv, "--max-iterations", "1",
                      "--out", res], capsys)
    assert code == 3 and json.loads(res.read_text())["converged"] is False
    for fmt in ("toml", "urdf", "mjcf"):
        code, _, lines = run(["export", res, "--robot", robot_path, "--format", fmt,
                              "--out", tmp_path / f"cal.{fmt}"], capsys)
        assert code == 0, lines
        assert any(re.search(f"warning: {re.escape(str(res))}.*did not converge", ln) for ln in lines), lines
    code, _, lines = run(["calibrate", "--robot", robot_path, "--data", csv, "--prior", res, "--free", "a2"], capsys)
    assert code == 0, lines
    assert any(re.search(f"warning: {re.escape(str(res))}.*did not converge", ln) for ln in lines), lines


@pytest.mark.parametrize(("column", "value"), [("q2", "1e7"), ("tau3", "-2e6"), ("py", "1e7"), ("zz", "1e300")])
def test_an_implausible_csv_value_names_its_column(tmp_path, capsys, column, value):
    # "row 4: a value in q is not a plausible SI value" named the row but not the column.
    robot = random_robot(np.random.default_rng(3), "RRPRR", n_tools=2, kind="PZ")
    robot_path, csv = write_problem(tmp_path, robot, n=20)
    lines = csv.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[3].split(",")
    cells[header.index(column)] = value
    lines[3] = ",".join(cells)
    csv.write_text("\n".join(lines) + "\n")
    code, _, err = run(["calibrate", "--robot", robot_path, "--data", csv], capsys)
    one_line_error(code, err, re.escape(str(csv)), "row 4", f"column {column}\\b", "1e\\+06")


def test_calibrate_warns_about_rows_that_repeat_an_earlier_row_exactly(tmp_path, capsys):
    # A copied row (same joints, tool and reading to the last digit) counted as an independent
    # measurement: every sigma shrank by sqrt(2) for a doubled file without a word (and a file of
    # one row copied 30 times, T device, gave exit 0 with no warning and CT "known" to 1e-15 m).
    robot = random_robot(np.random.default_rng(4), "RRRRR", n_tools=2, compliance=False, kind="T")
    robot_path, csv = write_problem(tmp_path, robot, n=20, torques=False)
    lines = csv.read_text().splitlines()
    doubled = tmp_path / "doubled.csv"
    doubled.write_text("\n".join(lines + lines[1:4]) + "\n")  # rows 22-24 repeat rows 2-4
    out = tmp_path / "result.json"
    code, stdout, err = run(["calibrate", "--robot", robot_path, "--data", doubled, "--out", out], capsys)
    assert code == 0, err
    warn = [w for w in json.loads(out.read_text())["warnings"] if "repeat" in w]
    assert len(warn) == 1 and re.search(r"3 row\(s\).*22, 23, 24", warn[0]), warn
    assert "warning: " + warn[0] in stdout
    # the original file has no such warning
    code, stdout, err = run(["calibrate", "--robot", robot_path, "--data", csv, "--out", out], capsys)
    assert code == 0 and not [w for w in json.loads(out.read_text())["warnings"] if "repeat" in w]


def test_torque_columns_all_zero_on_a_compliant_robot_are_treated_as_missing_torques(tmp_path, capsys):
    # Without torque columns, a compliant robot warns that C cannot act, and --params ct+dh+c
    # is exit 2 (README). Torque columns that are zero in every row (a logging failure) are
    # the same data, but C was fixed silently and --params ct+dh+c went on with exit 0.
    robot = random_robot(np.random.default_rng(5), "RRRR", n_tools=2)
    robot_path, csv = write_problem(tmp_path, robot, n=30, zero_torques=True)
    out = tmp_path / "result.json"
    code, stdout, err = run(["calibrate", "--robot", robot_path, "--data", csv, "--out", out], capsys)
    assert code == 0, err
    warn = [w for w in json.loads(out.read_text())["warnings"] if "torque" in w]
    assert len(warn) == 1 and str(csv) in warn[0] and "C1, C2, C3, C4" in warn[0], warn
    code, _, err = run(["calibrate", "--robot", robot_path, "--data", csv, "--params", "ct+dh+c"], capsys)
    one_line_error(code, err, re.escape(str(csv)), "tau1..tau4", "zero", "ct\\+dh\\+c")
    code, _, err = run(["identifiability", "--robot", robot_path, "--data", csv, "--json", out], capsys)
    assert code == 0, err
    causes = json.dumps(json.loads(out.read_text())["redundant_causes"])
    assert "parallel to gravity" not in causes and "zero in every row" in causes


@pytest.mark.parametrize("T", ["x", [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, "a"]], [[1, 2], [3]]])
def test_export_of_a_result_with_a_non_numeric_T_cmm_base_is_bad_input(tmp_path, capsys, T):
    # load_prior converted T_cmm_base with np.array(..., dtype=float) unguarded:
    # "fkcal: internal error (ValueError: could not convert string to float: 'x')", exit 1.
    robot = random_robot(np.random.default_rng(6), "RR", n_tools=1, compliance=False)
    robot_path, csv = write_problem(tmp_path, robot, n=20, torques=False)
    res = tmp_path / "result.json"
    code, _, err = run(["calibrate", "--robot", robot_path, "--data", csv, "--out", res], capsys)
    assert code == 0, err
    doc = json.loads(res.read_text())
    doc["T_cmm_base"] = T
    res.write_text(json.dumps(doc))
    code, _, err = run(["export", res, "--robot", robot_path, "--out", tmp_path / "cal.toml"], capsys)
    one_line_error(code, err, re.escape(str(res)), "T_cmm_base")


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_a_failed_write_names_the_output_file(tmp_path, capsys):
    # "fkcal: error: No space left on device": which file? (a special file is written in place,
    # and its write error carried no file name; a temporary file's error named the temporary.)
    robot = random_robot(np.random.default_rng(6), "RR", n_tools=1, compliance=False)
    robot_path, csv = write_problem(tmp_path, robot, n=20, torques=False)
    code, _, err = run(["calibrate", "--robot", robot_path, "--data", csv, "--out", "/dev/full"], capsys)
    one_line_error(code, err, "/dev/full", "No space left")


def test_calibrate_warns_when_the_residuals_are_far_below_the_stated_noise(tmp_path, capsys):
    # sigma_p written 1000x too large (0.02: "20 um" in mm): the positions no longer count and the
    # variance factor falls to 0.3 (PZ; 1e-6 with a P device), chi-square lower tail ~1e-13, exit 0
    # and no warning; std_apriori is 1000x too large and the weighting w = sigma_p / sigma_z wrong.
    # Far above the noise warned (and exit 3); far below said nothing.
    robot = random_robot(np.random.default_rng(7), "RRRRR", n_tools=2, compliance=False, kind="PZ")
    robot_path, csv = write_problem(tmp_path, robot, n=30, torques=False)
    out = tmp_path / "result.json"
    code, _, err = run(["calibrate", "--robot", robot_path, "--data", csv, "--out", out], capsys)
    assert code == 0, err
    assert not [w for w in json.loads(out.read_text())["warnings"] if "far below" in w]
    robot_path.write_text(robot_path.read_text().replace("sigma_p = 2e-05", "sigma_p = 0.02"))
    code, stdout, err = run(["calibrate", "--robot", robot_path, "--data", csv, "--out", out], capsys)
    res = json.loads(out.read_text())
    assert code == 0 and res["variance_factor"] < 0.5, err
    warn = [w for w in res["warnings"] if "far below the noise model" in w]
    assert len(warn) == 1 and "sigma_p" in warn[0] and "unit" in warn[0], res["warnings"]
    assert "warning: " + warn[0] in stdout


def test_calibrate_names_a_unit_mistake_in_the_measured_points(tmp_path, capsys):
    # Points in mm: exit 3 with "local minimum suspected ... the nested scheme avoids it" (the nested
    # scheme was in use) and not a word about units; a validation set in mm: exit 0, no warning.
    robot = random_robot(np.random.default_rng(8), "RRRR", n_tools=2, compliance=False)
    robot_path, csv = write_problem(tmp_path, robot, n=30, torques=False)
    _, val = write_problem(tmp_path, robot, n=20, seed=2, torques=False, name="val")
    mm = points_in_mm(val, tmp_path / "mm.csv")
    out = tmp_path / "result.json"
    code, stdout, err = run(["calibrate", "--robot", robot_path, "--data", csv, "--validate", mm, "--out", out], capsys)
    assert code == 0, err
    warn = [w for w in json.loads(out.read_text())["warnings"] if "unit" in w]
    assert len(warn) == 1 and str(mm) in warn[0] and re.search(r"\b1e\+03 times|\b1000 times", warn[0]), warn
    code, stdout, err = run(["calibrate", "--robot", robot_path, "--data", mm, "--out", out], capsys)
    assert code == 3, err
    warn = [w for w in json.loads(out.read_text())["warnings"] if "unit" in w]
    assert len(warn) == 1 and str(mm) in warn[0], json.loads(out.read_text())["warnings"]


@pytest.mark.parametrize("command, robot_option", [("validate", "--model"), ("identifiability", "--robot")])
def test_validate_and_identifiability_name_a_unit_mistake_in_the_measured_points(tmp_path, capsys, command,
                                                                                 robot_option):
    # Points in mm: validate said "position rms 957534 mm", exit 0, no hint at the cause;
    # identifiability analysed them without a word (calibrate warns).
    robot = random_robot(np.random.default_rng(8), "RRRR", n_tools=2, compliance=False)
    robot_path, csv = write_problem(tmp_path, robot, n=20, torques=False)
    mm = points_in_mm(csv, tmp_path / "mm.csv")
    code, _, err = run([command, robot_option, robot_path, "--data", csv], capsys)
    assert code == 0 and not err, err
    code, _, err = run([command, robot_option, robot_path, "--data", mm], capsys)
    assert code == 0 and len(err) == 1 and re.search(f"^warning: {re.escape(str(mm))}: .*unit", err[0]), err


def test_local_minimum_advice_does_not_recommend_the_scheme_in_use(tmp_path, capsys):
    # A cost far above the stated noise (sigma_p 1 nm for 20 um data) with the default nested
    # scheme: the warning advised "the nested scheme (CT in closed form) ... avoids it".
    robot = random_robot(np.random.default_rng(8), "RRRR", n_tools=2, compliance=False)
    robot_path, csv = write_problem(tmp_path, robot, n=30, torques=False)
    robot_path.write_text(robot_to_toml(replace(robot, measurement=replace(robot.measurement, sigma_p=1e-9))))
    out = tmp_path / "result.json"
    code, _, err = run(["calibrate", "--robot", robot_path, "--data", csv, "--out", out], capsys)
    res = json.loads(out.read_text())
    assert code == 3 and res["scheme"] == "nested" and res["status"] == "local_minimum_suspected", err
    warn = [w for w in res["warnings"] if w.startswith("local minimum suspected")]
    assert len(warn) == 1 and "nested scheme (CT in closed form) was used" in warn[0] and "avoids it" not in warn[0]


def test_a_joint_that_never_moves_is_named_as_the_cause(tmp_path, capsys):
    # The group of a joint held still in every pose read "no known structural case".
    robot = random_robot(np.random.default_rng(3), "RRRRRR", compliance=False)
    rng = np.random.default_rng(4)
    beta = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 60)
    q[:, 2] = 0.3  # joint 3 locked
    tool = rng.integers(0, len(robot.tools), 60)
    (tmp_path / "robot.toml").write_text(robot_to_toml(robot))
    csv = tmp_path / "cal.csv"
    csv.write_text(measurements_to_csv(synthesize(robot, beta, q, None, tool, rng, noise=True), robot))
    code, stdout, err = run(["identifiability", "--robot", tmp_path / "robot.toml", "--data", csv], capsys)
    assert code == 0, err
    groups = [ln for ln in stdout.splitlines() if ln.startswith("dependent")]
    assert any("joint 3 never moves in the data (q3 = 0.3 rad in every row)" in g for g in groups), stdout
    assert not any("no known structural case" in g and "joint 3" in g for g in groups), groups


@pytest.mark.parametrize(("name", "what"), [("foo", "not a parameter of this robot"), ("d2", None)])
def test_a_bias_bound_on_a_parameter_not_free_names_the_option(tmp_path, capsys, name, what):
    # "bias bound for 'foo', which is not a free parameter": no option, no list of the free ones.
    robot = random_robot(np.random.default_rng(8), "RRRR", n_tools=2, compliance=False)
    robot_path, csv = write_problem(tmp_path, robot, n=30, torques=False)
    argv = ["identifiability", "--robot", robot_path, "--data", csv, "--bias", f"{name}=1e-3"]
    if what is None:  # a parameter held fixed
        argv += ["--params", "ct"]
        what = "fixed"
    code, stdout, err = run(argv, capsys)
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith(f"fkcal: error: --bias: '{name}' is {what}; the variance-bias test bounds free"), err



def test_data_of_one_tool_on_a_robot_of_several_say_so(tmp_path, capsys):
    """A CSV without its tool column (or with it misnamed) reads every row as tool 0: on a
    3-tool robot the fit then ends as "local minimum suspected" (variance factor 2e6) with
    nothing about the tool column (the file-contract audit)."""
    robot = random_robot(np.random.default_rng(6), "RRRRRR", n_tools=3)
    robot_path, csv = write_problem(tmp_path, robot, n=40)
    lines = csv.read_text().splitlines()
    k = lines[0].split(",").index("tool")
    csv.write_text("\n".join(",".join(c for i, c in enumerate(ln.split(",")) if i != k) for ln in lines) + "\n")
    out = tmp_path / "result.json"
    code, stdout, err = run(["calibrate", "--robot", robot_path, "--data", csv, "--out", out], capsys)
    said = [w for w in json.loads(out.read_text())["warnings"] if "tool 0" in w]
    names = ", ".join(t.name for t in robot.tools)
    assert len(said) == 1 and f"every row is tool 0 ({robot.tools[0].name}) of the robot file's 3 tools ({names})" \
        in said[0] and "tool column" in said[0], json.loads(out.read_text())["warnings"]


def test_validation_data_from_a_moved_device_get_a_pointer_to_fkcal_validate(tmp_path, capsys):
    """`calibrate --validate` uses the calibration's CT: data measured after the tracker moved
    gave 2.69 m rms with no word (the identifiability audit)."""
    from calib.data import load_measurements
    from calib.robot import load_robot

    robot = random_robot(np.random.default_rng(7), "RRRRRR", n_tools=3)
    robot_path, cal = write_problem(tmp_path, robot, n=40, seed=1)
    data = load_measurements(cal, load_robot(robot_path))
    moved = tmp_path / "moved.csv"
    (moved).write_text(measurements_to_csv(replace(data, p=data.p + np.array([0.5, -0.2, 0.1])), robot))
    out = tmp_path / "result.json"
    code, _, err = run(["calibrate", "--robot", robot_path, "--data", cal, "--validate", moved, "--out", out], capsys)
    assert code == 0, err
    said = [w for w in json.loads(out.read_text())["warnings"] if "fkcal validate" in w]
    assert len(said) == 1 and str(moved) in said[0], json.loads(out.read_text())["warnings"]
    code, _, err = run(["calibrate", "--robot", robot_path, "--data", cal, "--validate", cal, "--out", out], capsys)
    assert not [w for w in json.loads(out.read_text())["warnings"] if "fkcal validate" in w]
