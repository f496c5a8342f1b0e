"""Input contracts at library level: robot.toml and the measurement CSV.

House rule: bad input raises the documented exception class (calib.errors) with ONE
line naming the file, the row/column or the key, and what was expected. Row numbers
are 1-based file lines, the header being line 1. Also: exact round trips of both
formats, and atomic writing.
"""

from __future__ import annotations

import copy
import io
import re
import tomllib
import warnings

import numpy as np
import pytest
from conftest import random_robot
from scipy.spatial.transform import Rotation

from calib.bench import BENCH_ROBOT, bench_problem
from calib.data import (
    Measurements,
    load_measurements,
    measurements_to_csv,
    parse_measurements,
    validate,
)
from calib.errors import CalibError, DataError, RobotFileError
from calib.robot import (
    Joint,
    MeasurementSpec,
    Robot,
    Tool,
    load_robot,
    robot_from_dict,
    robot_to_toml,
    transform_from_xyz_rpy,
)


def one_line(err: BaseException) -> str:
    msg = str(err)
    assert msg and "\n" not in msg and "\r" not in msg, f"message is not one line: {msg!r}"
    return msg


# --------------------------------------------------------------------------- robot.toml

def _set(path, value):
    """Mutation: set d[path...] = value (path of keys/indices)."""

    def mutate(d):
        target = d
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value

    return mutate


def _pop(path):
    def mutate(d):
        target = d
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]

    return mutate


def _both(*mutations):
    def mutate(d):
        for m in mutations:
            m(d)

    return mutate


# (id, mutation of BENCH_ROBOT, regex the message must match after "r.toml: ")
ROBOT_CASES = [
    ("d-1e300", _set(("joint", 0, "d"), 1e300), r"joint\[0\]\.d: 1e\+300 is not a plausible SI value"),
    ("limits-1e300", _set(("joint", 1, "limits"), [-1e300, 1e300]), r"joint\[1\]\.limits: -1e\+300 is not a plausible"),
    ("sigma_p-1e300", _set(("measurement", "sigma_p"), 1e300), r"measurement\.sigma_p: 1e\+300 is not a plausible"),
    ("sigma_p-1e-300", _set(("measurement", "sigma_p"), 1e-300),
     r"measurement\.sigma_p: expected a noise level in \[1e-12, 1\], got 1e-300$"),
    ("sigma_z-negative", _set(("measurement", "sigma_z"), -1e-3), r"measurement\.sigma_z: expected a positive noise level, got -0\.001$"),
    ("format-2", _set(("format",), 2), r"format: this fkcal reads format = 1, got 2$"),
    ("joint-kind-unknown", _set(("joint", 2, "kind"), "helical"),
     r"joint\[2\]\.kind: unknown joint kind 'helical'; expected one of \['revolute', 'prismatic'\]$"),
    ("joint-kind-missing", _pop(("joint", 2, "kind")), r"joint\[2\]\.kind: unknown joint kind None; expected one of"),
    ("missing-d", _pop(("joint", 2, "d")), r"joint\[2\]: missing key 'd'$"),
    ("missing-alpha", _pop(("joint", 0, "alpha")), r"joint\[0\]: missing key 'alpha'$"),
    ("missing-limits", _pop(("joint", 1, "limits")), r"joint\[1\]: missing key 'limits'$"),
    ("d-string", _set(("joint", 3, "d"), "0.28"), r"joint\[3\]\.d: expected a number, got '0\.28'$"),
    ("alpha-bool", _set(("joint", 0, "alpha"), True), r"joint\[0\]\.alpha: expected a number, got True$"),
    ("theta-nan", _set(("joint", 4, "theta"), float("nan")), r"joint\[4\]\.theta: expected a finite number, got nan$"),
    ("a-inf", _set(("joint", 2, "a"), float("inf")), r"joint\[2\]\.a: expected a finite number, got inf$"),
    ("C-neg-inf", _set(("joint", 1, "C"), float("-inf")), r"joint\[1\]\.C: expected a finite number, got -inf$"),
    ("C-negative", _set(("joint", 1, "C"), -1e-5), r"joint\[1\]\.C: expected a compliance >= 0 \[rad/\(N m\)\], got -1e-05$"),
    ("tool-name-twice", _set(("tool", 1, "name"), "smr-a"), r"tool\[1\]\.name: tool name 'smr-a' is used twice$"),
    ("limits-inf", _set(("joint", 2, "limits"), [float("-inf"), 1.0]), r"joint\[2\]\.limits: expected finite numbers"),
    ("limits-string", _set(("joint", 2, "limits"), [0.0, "1"]), r"joint\[2\]\.limits: expected finite numbers"),
    ("limits-reversed", _set(("joint", 2, "limits"), [1.2, -1.2]),
     r"joint\[2\]\.limits: lower limit 1\.2 must be below upper limit -1\.2$"),
    ("limits-equal", _set(("joint", 0, "limits"), [0.5, 0.5]), r"joint\[0\]\.limits: lower limit 0\.5 must be below"),
    ("limits-length", _set(("joint", 2, "limits"), [0.0, 1.0, 2.0]),
     r"joint\[2\]\.limits: expected a list of 2 numbers, got \[0\.0, 1\.0, 2\.0\]$"),
    ("euler-ZZX", _set(("measurement", "euler"), "ZZX"), r"measurement\.euler: unknown Euler sequence 'ZZX'; expected"),
    ("euler-ABC", _set(("measurement", "euler"), "ABC"), r"measurement\.euler: unknown Euler sequence 'ABC'; expected"),
    ("euler-XZZ", _set(("measurement", "euler"), "XZZ"), r"measurement\.euler: unknown Euler sequence 'XZZ'"),
    ("euler-mixed-case", _set(("measurement", "euler"), "Zyx"), r"measurement\.euler: unknown Euler sequence 'Zyx'"),
    ("euler-short", _set(("measurement", "euler"), "ZY"), r"measurement\.euler: unknown Euler sequence 'ZY'"),
    ("euler-number", _set(("measurement", "euler"), 123), r"measurement\.euler: unknown Euler sequence 123"),
    ("measurement-kind", _set(("measurement", "kind"), "PQ"),
     r"measurement\.kind: unknown kind 'PQ'; expected one of \['P', 'PZ', 'T'\]$"),
    ("measurement-kind-lower", _set(("measurement", "kind"), "p"), r"measurement\.kind: unknown kind 'p'"),
    ("sigma_p-zero", _set(("measurement", "sigma_p"), 0.0),
     r"measurement\.sigma_p: expected a positive noise level, got 0\.0$"),
    ("sigma_z-negative", _set(("measurement", "sigma_z"), -1e-4),
     r"measurement\.sigma_z: expected a positive noise level, got -0\.0001$"),
    ("sigma_p-string", _set(("measurement", "sigma_p"), "2e-5"), r"measurement\.sigma_p: expected a number"),
    ("sigma_z-nan", _set(("measurement", "sigma_z"), float("nan")), r"measurement\.sigma_z: expected a finite number"),
    ("b-without-beta", _pop(("joint", 5, "beta")), r"joint\[5\]: extended DH needs both 'b' and 'beta'$"),
    ("beta-without-b", _pop(("joint", 5, "b")), r"joint\[5\]: extended DH needs both 'b' and 'beta'$"),
    ("b-beta-not-last", _both(_set(("joint", 3, "b"), 0.0), _set(("joint", 3, "beta"), 0.0)),
     r"joint\[3\]: only the last joint may have extended-DH 'b' and 'beta'"),
    ("compliance-prismatic", _set(("joint", 2, "kind"), "prismatic"),
     r"joint\[2\]\.compliance: only revolute joints have a compliance model"),
    ("C-without-compliance", _set(("joint", 0, "C"), 1e-5), r"joint\[0\]\.C: given but compliance is not true$"),
    ("compliance-not-bool", _set(("joint", 1, "compliance"), "yes"),
     r"joint\[1\]\.compliance: expected true or false, got 'yes'$"),
    ("typo-joint-key", _set(("joint", 2, "alhpa"), 0.0), r"joint\[2\]: unknown key 'alhpa'; allowed keys are \["),
    ("typo-top-level", _set(("joints",), []), r"top level: unknown key 'joints'; allowed keys are"),
    ("typo-measurement", _set(("measurement", "sigmap"), 1e-5), r"measurement: unknown key 'sigmap'; allowed keys"),
    ("typo-tool", _set(("tool", 1, "xzy"), [0.0, 0.0, 0.0]), r"tool\[1\]: unknown key 'xzy'; allowed keys"),
    ("tool-xyz-short", _set(("tool", 0, "xyz"), [0.0, 0.0]), r"tool\[0\]\.xyz: expected a list of 3 numbers"),
    ("tool-rpy-nan", _set(("tool", 2, "rpy"), [0.0, float("nan"), 0.0]), r"tool\[2\]\.rpy: expected finite numbers"),
    ("tool-missing-xyz", _pop(("tool", 2, "xyz")), r"tool\[2\]: missing key 'xyz'$"),
    ("tool-not-table", _set(("tool",), [1]), r"tool\[0\]: expected a table$"),
    ("tools-empty", _set(("tool",), []), r"tool: expected a list of \[\[tool\]\] tables$"),
    ("joint-not-table", _set(("joint", 1), 7), r"joint\[1\]: expected a table$"),
    ("no-joints", _set(("joint",), []), r"joint: expected at least one \[\[joint\]\] table$"),
    ("convention", _set(("convention",), "mdh"), r"convention: unknown convention 'mdh'; expected 'dh'$"),
    ("name-not-string", _set(("name",), 5), r"name: expected a string, got 5$"),
    ("name-control-char", _set(("name",), "arm\u0001"), r"name: expected no control characters .* got 'arm\\x01'$"),
    ("tool-name-escape", _set(("tool", 1, "name"), "smr\u001bb"), r"tool\[1\]\.name: expected no control characters"),
    ("measurement-not-table", _set(("measurement",), "P"), r"measurement: expected a table$"),
]


def bench_dict() -> dict:
    return copy.deepcopy(BENCH_ROBOT)


def test_bench_dict_is_valid():
    robot = robot_from_dict(bench_dict(), source="r.toml")
    assert robot.n_joints == 6 and len(robot.tools) == 3 and robot.joints[5].extended


@pytest.mark.parametrize("mutate, pattern", [c[1:] for c in ROBOT_CASES], ids=[c[0] for c in ROBOT_CASES])
def test_robot_dict_errors(mutate, pattern):
    d = bench_dict()
    mutate(d)
    with pytest.raises(RobotFileError) as info:
        robot_from_dict(d, source="r.toml")
    assert isinstance(info.value, CalibError)
    msg = one_line(info.value)
    assert re.match(r"r\.toml: " + pattern, msg), msg


def _toml_text() -> str:
    robot = robot_from_dict(bench_dict())
    return robot_to_toml(robot)


def _edit(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


# (id, function of the valid TOML text, regex after "<path>: ")
FILE_CASES = [
    ("not-toml", lambda t: t + "\nthis is = = not toml\n", r"not valid TOML \(.*line \d+.*\)$"),
    ("unclosed-array", lambda t: _edit(t, "limits = [-2.96, 2.96]", "limits = [-2.96, 2.96"), r"not valid TOML \("),
    ("nan-literal", lambda t: _edit(t, "d = 0.3415", "d = nan"), r"joint\[0\]\.d: expected a finite number, got nan$"),
    ("inf-literal", lambda t: _edit(t, "a = 0.275", "a = -inf"), r"joint\[1\]\.a: expected a finite number, got -inf$"),
    ("string-value", lambda t: _edit(t, "d = 0.28", 'd = "0.28"'), r"joint\[3\]\.d: expected a number, got '0\.28'$"),
    ("limits-reversed", lambda t: _edit(t, "limits = [-1.2, 2.6]", "limits = [2.6, -1.2]"),
     r"joint\[2\]\.limits: lower limit 2\.6 must be below upper limit -1\.2$"),
    ("euler", lambda t: _edit(t, 'euler = "ZYX"', 'euler = "ABC"'), r"measurement\.euler: unknown Euler sequence 'ABC'"),
    ("typo", lambda t: _edit(t, "alpha = 0.0", "alhpa = 0.0"), r"joint\[1\]: unknown key 'alhpa'"),
    ("kind", lambda t: _edit(t, 'kind = "P"', 'kind = "XYZ"'), r"measurement\.kind: unknown kind 'XYZ'"),
]


@pytest.mark.parametrize("edit, pattern", [c[1:] for c in FILE_CASES], ids=[c[0] for c in FILE_CASES])
def test_robot_file_errors(tmp_path, edit, pattern):
    path = tmp_path / "robot.toml"
    path.write_text(edit(_toml_text()))
    with pytest.raises(RobotFileError) as info:
        load_robot(path)
    msg = one_line(info.value)
    assert re.match(re.escape(str(path)) + ": " + pattern, msg), msg


def test_robot_file_valid(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text(_toml_text())
    _assert_same_robot(load_robot(path), robot_from_dict(bench_dict()))


def test_robot_file_not_found(tmp_path):
    path = tmp_path / "nope" / "robot.toml"
    with pytest.raises(RobotFileError) as info:
        load_robot(path)
    assert one_line(info.value) == f"{path}: file not found"


def test_robot_file_not_utf8(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_bytes(b'name = "\xff\xfe"\n')
    with pytest.raises(RobotFileError) as info:
        load_robot(path)
    assert re.match(re.escape(str(path)) + r": not valid TOML \(", one_line(info.value))


def test_robot_file_is_a_directory(tmp_path):
    with pytest.raises(RobotFileError) as info:
        load_robot(tmp_path)
    assert re.match(re.escape(str(tmp_path)) + r": cannot read \(", one_line(info.value))


# --------------------------------------------------------------------------- CSV

@pytest.fixture(scope="module")
def bench():
    robot, data, _ = bench_problem(0)
    return robot, data


def _csv(bench, n=6):
    robot, data = bench
    sub = data.subset(np.arange(0, 9 * n, 9))  # one pose per configuration, tools 0
    return robot, measurements_to_csv(sub, robot)


def _table(text):
    return [line.split(",") for line in text.splitlines()]


def _join(rows):
    return "\n".join(",".join(r) for r in rows) + "\n"


def set_cell(text, line, column, value):
    rows = _table(text)
    rows[line - 1][rows[0].index(column)] = value
    return _join(rows)


def drop_column(text, column):
    rows = _table(text)
    k = rows[0].index(column)
    return _join([r[:k] + r[k + 1 :] for r in rows])


def add_column(text, column, value):
    rows = _table(text)
    return _join([rows[0] + [column]] + [r + [value] for r in rows[1:]])


def edit_row(text, line, fn):
    rows = _table(text)
    rows[line - 1] = fn(rows[line - 1])
    return _join(rows)


def _dirs(n, kind, rng):
    R = Rotation.random(n, random_state=rng).as_matrix()  # columns are the tool axes
    axes = {"PZ": [2], "T": [0, 1, 2]}[kind]
    return np.swapaxes(R[:, :, axes], 1, 2)


def _csv_kind(bench, kind, n=6):
    robot, data = bench
    robot = robot.with_measurement(kind=kind)
    sub = data.subset(np.arange(0, 9 * n, 9))
    sub = Measurements(sub.q, sub.tau, sub.tool, sub.p, _dirs(n, kind, np.random.default_rng(1)))
    return robot, measurements_to_csv(sub, robot)


CSV_CASES = [
    ("px-1e300", lambda t: set_cell(t, 4, "px", "1e300"), r"row 4: a value in p is not a plausible SI value"),
    ("tau2-1e300", lambda t: set_cell(t, 3, "tau2", "-1e300"), r"row 3: a value in tau is not a plausible SI value"),
    ("missing-q3", lambda t: drop_column(t, "q3"),
     r"missing column 'q3'; measurement kind P with 6 joints needs \['q1', 'q2', 'q3', 'q4', 'q5', 'q6', 'px', 'py', 'pz'\]$"),
    ("missing-q1", lambda t: drop_column(t, "q1"), r"missing column 'q1'"),
    ("missing-py", lambda t: drop_column(t, "py"), r"missing column 'py'"),
    ("extra-q7", lambda t: add_column(t, "q7", "0.0"), r"column 'q7' but the robot file has only 6 joints$"),
    ("missing-tau4", lambda t: drop_column(t, "tau4"), r"missing column 'tau4'; give all of tau1\.\.tau6 or none$"),
    ("missing-tau1", lambda t: drop_column(t, "tau1"), r"missing column 'tau1'; give all of tau1\.\.tau6 or none$"),
    ("extra-tau7", lambda t: add_column(t, "tau7", "0.0"), r"column 'tau7' but the robot file has only 6 joints$"),
    ("duplicate-px", lambda t: add_column(t, "px", "1.0"), r"column 'px' appears 2 times in the header$"),
    ("cell-text", lambda t: set_cell(t, 4, "py", "abc"), r"row 4, column py: expected a number, got 'abc'$"),
    ("cell-empty", lambda t: set_cell(t, 2, "q5", ""), r"row 2, column q5: expected a number, got ''$"),
    ("cell-comma-decimal", lambda t: set_cell(t, 7, "tau3", "1;5"), r"row 7, column tau3: expected a number, got '1;5'$"),
    ("cell-nan", lambda t: set_cell(t, 3, "q2", "nan"), r"row 3, column q2: expected a finite number, got 'nan'$"),
    ("cell-NaN-tau", lambda t: set_cell(t, 5, "tau5", "NaN"), r"row 5, column tau5: expected a finite number, got 'NaN'$"),
    ("cell-inf", lambda t: set_cell(t, 4, "pz", "inf"), r"row 4, column pz: expected a finite number, got 'inf'$"),
    ("cell-minus-infinity", lambda t: set_cell(t, 6, "px", "-Infinity"),
     r"row 6, column px: expected a finite number, got '-Infinity'$"),
    ("tool-out-of-range", lambda t: set_cell(t, 6, "tool", "3"),
     r"row 6, column tool: index 3 out of range; the robot file defines 3 tool\(s\), indexed 0\.\.2$"),
    ("tool-negative", lambda t: set_cell(t, 3, "tool", "-1"), r"row 3, column tool: index -1 out of range"),
    ("tool-fraction", lambda t: set_cell(t, 5, "tool", "1.5"), r"row 5, column tool: expected an integer index, got '1\.5'$"),
    ("tool-text", lambda t: set_cell(t, 2, "tool", "smr-a"), r"row 2, column tool: expected an integer index, got 'smr-a'$"),
    ("tool-point-id", lambda t: set_cell(t, 7, "tool", "9223372036854775808"),  # was an OverflowError
     r"row 7, column tool: expected an integer index, got '9223372036854775808'$"),
    ("q1-above-limit", lambda t: set_cell(t, 5, "q1", "3.5"),
     r"row 5, column q1: value 3\.5 outside the joint limits \[-2\.96, 2\.96\] of the robot file$"),
    ("q2-below-limit", lambda t: set_cell(t, 3, "q2", "-2.0"), r"row 3, column q2: value -2 outside the joint limits \[-1\.9, 1\.2\]"),
    ("too-many-fields", lambda t: edit_row(t, 3, lambda r: r + ["1.0"]), r"row 3: 17 fields, header has 16$"),
    ("too-few-fields", lambda t: edit_row(t, 4, lambda r: r[:-1]), r"row 4: 15 fields, header has 16$"),
    ("semicolons", lambda t: edit_row(t, 2, lambda r: [";".join(r)]), r"row 2: 1 fields, header has 16$"),
    ("empty-file", lambda t: "", r"empty file; expected a header row$"),
    ("header-only", lambda t: t.splitlines()[0] + "\n", r"no data rows$"),
    ("header-and-blank-lines", lambda t: t.splitlines()[0] + "\n\n\n", r"no data rows$"),
]


@pytest.mark.parametrize("edit, pattern", [c[1:] for c in CSV_CASES], ids=[c[0] for c in CSV_CASES])
def test_csv_errors(bench, edit, pattern):
    robot, text = _csv(bench)
    parse_measurements(text, robot, source="d.csv")  # the unedited file is fine
    with pytest.raises(DataError) as info:
        parse_measurements(edit(text), robot, source="d.csv")
    assert isinstance(info.value, CalibError)
    msg = one_line(info.value)
    assert re.match(r"d\.csv(: |, )" + pattern, msg), msg


def test_csv_row_numbers_are_file_lines(bench):
    """A blank line still counts: the bad cell on what becomes line 6 is reported as row 6."""
    robot, text = _csv(bench)
    lines = text.splitlines()
    bad = set_cell(text, 5, "q4", "oops").splitlines()
    shifted = "\n".join(bad[:2] + [""] + bad[2:]) + "\n"  # the bad row moves from line 5 to 6
    with pytest.raises(DataError, match=r"^d\.csv, row 6, column q4: expected a number, got 'oops'$"):
        parse_measurements(shifted, robot, source="d.csv")
    ok = "\n".join(lines[:2] + [""] + lines[2:]) + "\n"
    data = parse_measurements(ok, robot, source="d.csv")
    assert data.rows.tolist() == [2, 4, 5, 6, 7, 8]


def test_csv_extra_columns_ignored_and_bom(bench):
    robot, text = _csv(bench)
    ref = parse_measurements(text, robot)
    data = parse_measurements("\ufeff" + add_column(text, "note", "hello"), robot)
    np.testing.assert_array_equal(data.q, ref.q)
    np.testing.assert_array_equal(data.p, ref.p)


def test_csv_comment_lines_are_skipped_and_rows_stay_file_lines(bench):
    # A device's export preamble and notes between rows (first non-blank character #).
    robot, text = _csv(bench)
    ref = parse_measurements(text, robot)
    lines = text.splitlines()
    commented = "\n".join(["# Leica AT901 export, 2026-12-01", "  # station 3, 21.5 C"] + lines[:3]
                          + ["# re-seated the SMR here"] + lines[3:]) + "\n"
    data = parse_measurements(commented, robot, source="d.csv")
    np.testing.assert_array_equal(data.q, ref.q)
    np.testing.assert_array_equal(data.p, ref.p)
    assert data.rows.tolist() == [4, 5, 7, 8, 9, 10]
    bad = commented.replace(lines[4], lines[4].replace(lines[4].split(",")[3], "oops", 1))
    with pytest.raises(DataError, match=r"^d\.csv, row 8, column q4: expected a number, got 'oops'$"):
        parse_measurements(bad, robot, source="d.csv")


def test_csv_header_written_as_a_comment_by_numpy_savetxt(bench):
    robot, text = _csv(bench)
    ref = parse_measurements(text, robot)
    header, *rows = text.splitlines()
    table = np.array([[float(c) for c in row.split(",")] for row in rows])
    out = io.StringIO()
    np.savetxt(out, table, delimiter=",", header=header)  # "# q1,...", tool as 0.000000000000000000e+00
    assert out.getvalue().startswith("# q1,")
    data = parse_measurements(out.getvalue(), robot)
    np.testing.assert_array_equal(data.q, ref.q)
    np.testing.assert_array_equal(data.tool, ref.tool)
    assert data.rows.tolist() == [2, 3, 4, 5, 6, 7]
    # A comment that is not a header (it holds numbers) is not taken for one.
    with pytest.raises(DataError, match=r"missing column 'q1'"):
        parse_measurements("# 1,2,3\n" + "\n".join(rows) + "\n", robot)


@pytest.mark.parametrize("cell, tool", [("1.0", 1), ("1.000e+00", 1), ("0.0", 0)])
def test_csv_tool_written_as_an_integral_float(bench, cell, tool):
    robot, text = _csv(bench)
    data = parse_measurements(set_cell(text, 3, "tool", cell), robot)
    assert data.tool[1] == tool


@pytest.mark.parametrize("edit, hint", [
    (lambda t: t.replace(",", ";"), r"missing column 'q1' \(the header is one field holding ';': fkcal reads "
                                    r"comma-separated values\)"),
    (lambda t: t.replace(",", "\t"), r"missing column 'q1' \(the header is one field holding '\\t'"),
    (lambda t: t.replace("px", "PX", 1), r"missing column 'px' \(the header has 'PX': column names are "
                                         r"case-sensitive\); measurement kind P"),
    (lambda t: t.replace("q3,", "", 1), r"missing column 'q3'; measurement kind P"),  # before any row's count
])
def test_csv_missing_column_says_why(bench, edit, hint):
    robot, text = _csv(bench)
    with pytest.raises(DataError, match=hint) as err:
        parse_measurements(edit(text), robot, source="d.csv")
    one_line(err.value)


def test_csv_joint_angles_in_degrees_say_so(bench):
    # The limits message alone ("value 91.4 outside [-2.96, 2.96]") left the cause to guess.
    robot, text = _csv(bench)
    rows = _table(text)
    k = rows[0].index("q2")
    for r in rows[1:]:
        r[k] = repr(float(np.degrees(float(r[k]))))
    assert max(abs(float(r[k])) for r in rows[1:]) > 2 * np.pi  # the hint needs a value no radian has
    with pytest.raises(DataError, match=r"column q2: value .* of the robot file; the column reads as degrees "
                                        r"\(fkcal reads rad\)$") as err:
        parse_measurements(_join(rows), robot, source="d.csv")
    one_line(err.value)


def test_csv_without_tool_and_tau(bench):
    robot, text = _csv(bench)
    for c in ["tool"] + [f"tau{i}" for i in range(1, 7)]:
        text = drop_column(text, c)
    data = parse_measurements(text, robot)
    assert data.tau is None and data.tool.tolist() == [0] * 6


PZ_CASES = [
    ("non-unit", lambda t: set_cell(t, 3, "zz", "2.0"),
     r"row 3, columns zx,zy,zz: direction has norm [0-9.]+; expected a unit vector \(within 0\.0002\)$"),
    ("zero", lambda t: set_cell(set_cell(set_cell(t, 4, "zx", "0"), 4, "zy", "0"), 4, "zz", "0"),
     r"row 4, columns zx,zy,zz: direction has norm 0; expected a unit vector"),
    ("missing-zz", lambda t: drop_column(t, "zz"), r"missing column 'zz'; measurement kind PZ with 6 joints needs"),
    ("nan", lambda t: set_cell(t, 5, "zy", "nan"), r"row 5, column zy: expected a finite number"),
]


def _skew_y(text, line):
    """Tilt the y axis of one row towards x by 0.2 rad (kept unit): x.y = sin(0.2)."""
    rows = _table(text)
    h = rows[0]
    r = rows[line - 1]
    x = np.array([float(r[h.index(f"x{c}")]) for c in "xyz"])
    y = np.array([float(r[h.index(f"y{c}")]) for c in "xyz"])
    y2 = np.cos(0.2) * y + np.sin(0.2) * x
    for c, v in zip("xyz", y2, strict=True):
        r[h.index(f"y{c}")] = repr(float(v))
    return _join(rows)


T_CASES = [
    ("not-orthogonal", lambda t: _skew_y(t, 4), r"row 4: tool x and y axes are not orthogonal \(x\.y = 0\.199\)$"),
    ("x-non-unit", lambda t: set_cell(t, 6, "xx", "5"), r"row 6, columns xx,xy,xz: direction has norm [0-9.]+; expected"),
    ("y-non-unit", lambda t: set_cell(t, 2, "yz", "-3"), r"row 2, columns yx,yy,yz: direction has norm"),
    ("missing-yx", lambda t: drop_column(t, "yx"), r"missing column 'yx'; measurement kind T"),
]


DIRECTION_CASES = [("PZ", *c) for c in PZ_CASES] + [("T", *c) for c in T_CASES]


@pytest.mark.parametrize("kind, edit, pattern", [(c[0], *c[2:]) for c in DIRECTION_CASES],
                         ids=[f"{c[0]}-{c[1]}" for c in DIRECTION_CASES])
def test_csv_direction_errors(bench, kind, edit, pattern):
    robot, text = _csv_kind(bench, kind)
    parse_measurements(text, robot, source="d.csv")
    with pytest.raises(DataError) as info:
        parse_measurements(edit(text), robot, source="d.csv")
    msg = one_line(info.value)
    assert re.match(r"d\.csv(: |, )" + pattern, msg), msg


def test_csv_file_errors(bench, tmp_path):
    robot, text = _csv(bench)
    missing = tmp_path / "none.csv"
    with pytest.raises(DataError, match=r"^" + re.escape(str(missing)) + r": file not found$"):
        load_measurements(missing, robot)
    bad = tmp_path / "bad.csv"
    bad.write_text(set_cell(text, 3, "px", "x"))
    with pytest.raises(DataError) as info:
        load_measurements(bad, robot)
    assert one_line(info.value) == f"{bad}, row 3, column px: expected a number, got 'x'"
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"\xff\xfe\x00q1")
    with pytest.raises(DataError, match=r"^" + re.escape(str(binary)) + r": cannot read \("):
        load_measurements(binary, robot)
    with pytest.raises(DataError, match=r"^" + re.escape(str(tmp_path)) + r": cannot read \("):
        load_measurements(tmp_path, robot)


def test_validate_in_memory(bench):
    robot, data = bench
    sub = data.subset(np.arange(4))
    p = sub.p.copy()
    p[2, 1] = np.nan
    bad = Measurements(sub.q, sub.tau, sub.tool, p, sub.directions, source="mem")
    with pytest.raises(DataError, match=r"^mem, row 4: non-finite value in p$"):
        validate(bad, robot)
    with pytest.raises(DataError, match=r"^mem: expected 6 joint columns q1\.\.q6"):
        validate(Measurements(sub.q[:, :5], sub.tau[:, :5], sub.tool, sub.p, sub.directions, source="mem"), robot)
    # A tau of another width than q is the constructor's (before: an IndexError in calibrate).
    with pytest.raises(DataError, match=r"^mem: tau must have shape \(4, 6\)"):
        Measurements(sub.q, sub.tau[:, :5], sub.tool, sub.p, sub.directions, source="mem")


# --------------------------------------------------------------------------- round trips

def _assert_same_robot(r2: Robot, r: Robot):
    assert r2.name == r.name
    assert r2.convention == r.convention
    assert r2.joints == r.joints  # exact: floats are written with repr
    assert r2.measurement == r.measurement
    assert [t.name for t in r2.tools] == [t.name for t in r.tools]
    np.testing.assert_allclose(r2.tool_transforms, r.tool_transforms, rtol=0, atol=1e-15)


ROUND_TRIP_ROBOTS = [
    ("bench", lambda rng: robot_from_dict(bench_dict())),
    ("RRRRRR-P", lambda rng: random_robot(rng)),
    ("RPRRPR-PZ", lambda rng: random_robot(rng, kinds="RPRRPR", kind="PZ", euler="XYZ")),
    ("PRP-T-extrinsic", lambda rng: random_robot(rng, kinds="PRP", extended=False, kind="T", euler="zyz")),
    ("R-rigid", lambda rng: random_robot(rng, kinds="R", compliance=False, n_tools=1)),
]


@pytest.mark.parametrize("make", [c[1] for c in ROUND_TRIP_ROBOTS], ids=[c[0] for c in ROUND_TRIP_ROBOTS])
def test_robot_round_trip(make, rng, tmp_path):
    robot = make(rng)
    text = robot_to_toml(robot)
    _assert_same_robot(robot_from_dict(tomllib.loads(text)), robot)
    path = tmp_path / "robot.toml"
    path.write_text(text)
    _assert_same_robot(load_robot(path), robot)


def test_robot_round_trip_awkward_values():
    """Names that need TOML escaping, numpy scalars, a tool at gimbal lock (no warning)."""
    gimbal = transform_from_xyz_rpy([0.01, -0.02, 0.03], [0.3, np.pi / 2, -0.2])
    robot = Robot(
        name='cell "A" \\ 2\tx\u00e9',
        joints=(
            Joint("revolute", np.float64(0.1), np.float64(-0.3), 0.2, np.float64(1.1), (np.float64(-2.0), 2.0),
                  compliance=True, C=np.float64(3e-5)),
            Joint("prismatic", 0.0, 0.5, 0.1, -0.7, (-0.1, 0.25), b=np.float64(0.01), beta=-0.02),
        ),
        tools=(Tool('tip "1"', gimbal), Tool("flange", np.eye(4))),
        measurement=MeasurementSpec(kind="PZ", sigma_p=np.float64(1e-5), sigma_z=5e-4, euler="zxz"),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        text = robot_to_toml(robot)
    _assert_same_robot(robot_from_dict(tomllib.loads(text)), robot)


def _assert_bit_exact(a, b):
    if a is None or b is None:
        assert a is None and b is None
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype.kind == b.dtype.kind
    assert a.tobytes() == b.tobytes()


@pytest.mark.parametrize("kind", ["P", "PZ", "T"])
@pytest.mark.parametrize("with_tau", [True, False])
def test_csv_round_trip(bench, kind, with_tau):
    robot, data = bench
    robot = robot.with_measurement(kind=kind)
    rng = np.random.default_rng(7)
    n = data.n_poses
    dirs = _dirs(n, kind, rng) if kind != "P" else np.zeros((n, 0, 3))
    q = data.q.copy()
    q[0, 0] = -0.0  # sign of zero survives
    q[1, 1] = robot.joints[1].limits[0]
    tau = data.tau if with_tau else None
    m = Measurements(q, tau, data.tool, data.p * np.pi, dirs)  # p * pi: no short decimals
    extra = {"note": np.arange(n) * 0.1}
    text = measurements_to_csv(m, robot, extra=extra)
    back = parse_measurements(text, robot)
    for name in ("q", "tau", "p", "directions"):
        _assert_bit_exact(getattr(back, name), getattr(m, name))
    np.testing.assert_array_equal(back.tool, m.tool)
    assert back.rows.tolist() == list(range(2, n + 2))
    assert np.signbit(back.q[0, 0])




def test_rotations_rounded_to_four_decimals_are_read():
    """T rows rounded to 4 decimals (20 times below sigma_z) were refused: x . z = 1.01e-4 > 1e-4 (the CSV
    audit of 2026-12-24); the rounding bound is 5e-5 (|x|_1 + |z|_1) <= 1.7e-4."""
    from scipy.spatial.transform import Rotation

    from calib.data import Measurements, validate
    from calib.robot import MeasurementSpec, load_robot
    from scenes import scene_dir

    robot = load_robot(scene_dir("ar607") / "robot.toml")
    robot = robot.with_measurement(kind="T", sigma_z=2e-3)
    R = Rotation.random(2000, random_state=4).as_matrix()
    dirs = np.round(np.swapaxes(R, 1, 2), 4)  # rows x, y, z
    n = len(R)
    data = Measurements(np.zeros((n, 6)), None, np.zeros(n, dtype=int), np.zeros((n, 3)), dirs)
    assert isinstance(robot.measurement, MeasurementSpec) and robot.measurement.kind == "T"
    validate(data, robot)
    with pytest.raises(DataError, match="expected a unit vector"):
        validate(Measurements(np.zeros((1, 6)), None, np.zeros(1, dtype=int), np.zeros((1, 3)),
                          np.round(dirs[:1] * 1.001, 4)), robot)
