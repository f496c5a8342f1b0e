"""The CSV and robot-file readers on files as other tools write them (the file-contract audit
of 2026-12-24): each test is a file that was read silently wrong, refused without saying
why, or refused although it is plain data."""

from __future__ import annotations

import numpy as np
import pytest

from calib.bench import bench_problem
from calib.compensation import parse_targets
from calib.data import load_measurements, measurements_to_csv, parse_measurements
from calib.design import load_pool
from calib.design.errors import DesignError
from calib.errors import DataError, RobotFileError
from calib.robot import load_robot, robot_to_toml


@pytest.fixture(scope="module")
def problem():
    robot, data, _ = bench_problem(0)
    text = measurements_to_csv(data.subset(np.arange(30)), robot)
    return robot, text


def _lines(text):
    return text.splitlines()


def test_an_unclosed_quote_is_refused_at_the_row_it_opens(problem):
    """Python's csv reads the rest of the file into the open field: 151 of 243 rows were
    calibrated, silently."""
    robot, text = problem
    lines = _lines(text)
    lines[0] += ",note"
    lines[1:] = [ln + "," for ln in lines[1:]]
    lines[12] += '"re-seated SMR'
    with pytest.raises(DataError, match=r"^m\.csv, row 13: a quoted field .* is not closed"):
        parse_measurements("\n".join(lines) + "\n", robot, "m.csv")


def test_a_data_row_whose_first_cell_starts_with_a_hash_is_data_not_a_comment(problem):
    """Excel's #N/A (or a point ID such as #10) in the first column made the row a comment:
    calibrate dropped it silently, and compensate wrote fewer rows than targets."""
    robot, text = problem
    lines = _lines(text)
    lines[5] = "#N/A" + lines[5][lines[5].index(","):]
    with pytest.raises(DataError, match=r"^m\.csv, row 6, column q1: expected a number, got '#N/A'"):
        parse_measurements("\n".join(lines) + "\n", robot, "m.csv")
    # A comment line (not a row of the header's width) is still a comment, before or after the header.
    lines = _lines(text)
    kept = "\n".join(["# tracker AT901, 2026-12-24", lines[0], lines[1], "# re-seated SMR b", *lines[2:]]) + "\n"
    assert parse_measurements(kept, robot, "m.csv").n_poses == 30
    q = ",".join(f"q{i}" for i in range(1, 7))
    targets = f"{q}\n#N/A,0,0,0,0,0\n0,0,0,0,0,0\n"
    with pytest.raises(DataError, match=r"row 2, column q1"):
        parse_targets(targets, robot, "t.csv")


def test_an_enormous_cell_is_bad_input_naming_the_row(problem):
    robot, text = problem
    lines = _lines(text)
    lines[3] = lines[3] + "," + "9" * 200_000
    lines[0] += ",blob"
    lines[1:3] = [ln + ",0" for ln in lines[1:3]]
    with pytest.raises(DataError, match=r"^m\.csv, row 4: "):
        parse_measurements("\n".join(lines[:4]) + "\n", robot, "m.csv")


def test_pool_header_is_checked_as_the_measurement_header(problem, tmp_path):
    """A second q1 column (zeros) was taken as q1: every designed pose had q1 = 0."""
    robot, _ = problem
    q = ",".join(f"q{i}" for i in range(1, 7))
    (tmp_path / "dup.csv").write_text(f"{q},q1\n0.1,0.2,0.3,0.1,0.2,0.3,0\n")
    with pytest.raises(DesignError, match=r"column 'q1' appears 2 times"):
        load_pool(tmp_path / "dup.csv", robot)
    (tmp_path / "q7.csv").write_text(f"{q},q7\n0.1,0.2,0.3,0.1,0.2,0.3,0\n")
    with pytest.raises(DesignError, match=r"column 'q7' but the robot file has only 6 joints"):
        load_pool(tmp_path / "q7.csv", robot)


@pytest.mark.parametrize("old,new", [("tool", "Tool"), ("tau1", "TAU1")])
def test_an_optional_column_in_another_case_is_named(problem, old, new):
    """'Tool' was ignored (every row tool 0, then exit 3 "local minimum" on a 3-tool robot)."""
    robot, text = problem
    lines = _lines(text)
    lines[0] = ",".join(new if c == old else c for c in lines[0].split(","))
    with pytest.raises(DataError, match=rf"column '{new}' is not read: column names are case-sensitive "
                                        rf"\(expected '{old}'\)"):
        parse_measurements("\n".join(lines) + "\n", robot, "m.csv")


def test_quoted_names_after_a_space_are_read(problem):
    """`"q1", "q2", ...` (a space after each comma) gave "missing column 'q2'"."""
    robot, text = problem
    lines = _lines(text)
    spaced = [", ".join(f'"{c}"' for c in lines[0].split(","))] + [", ".join(ln.split(",")) for ln in lines[1:]]
    a = parse_measurements(text, robot, "m.csv")
    b = parse_measurements("\n".join(spaced) + "\n", robot, "m.csv")
    assert np.array_equal(a.q, b.q) and np.array_equal(a.p, b.p)


def test_an_excel_separator_line_is_read(problem):
    robot, text = problem
    a = parse_measurements(text, robot, "m.csv")
    b = parse_measurements("sep=,\n" + text, robot, "m.csv")
    assert np.array_equal(a.p, b.p)
    with pytest.raises(DataError, match=r"sep=; .*fkcal reads comma-separated values"):
        parse_measurements("sep=;\n" + text.replace(",", ";"), robot, "m.csv")


def test_a_space_separated_file_and_decimal_commas_are_named(problem):
    robot, text = problem
    with pytest.raises(DataError, match=r"holding ' ': fkcal reads comma-separated values"):
        parse_measurements(text.replace(",", " "), robot, "m.csv")
    lines = _lines(text)
    lines[2] = lines[2].replace(".", ",")
    with pytest.raises(DataError, match=r"row 3: \d+ fields, header has \d+ \(decimal commas\?"):
        parse_measurements("\n".join(lines) + "\n", robot, "m.csv")


def test_a_file_not_in_utf8_names_its_line_and_the_remedy(problem, tmp_path):
    robot, text = problem
    (tmp_path / "latin1.csv").write_bytes(("# Temperatur 21 \u00b0C\n" + text).encode("latin-1"))
    with pytest.raises(DataError, match=r"latin1\.csv: cannot read \(row 1 is not UTF-8 text: byte 0xb0; save the "
                                        r"file as UTF-8"):
        load_measurements(tmp_path / "latin1.csv", robot)
    (tmp_path / "utf16.csv").write_bytes(text.encode("utf-16"))
    with pytest.raises(DataError, match=r"utf16\.csv: cannot read \(UTF-16 text.*save the file as UTF-8"):
        load_measurements(tmp_path / "utf16.csv", robot)
    for codec in ("utf-16-le", "utf-16-be"):  # no byte-order mark: it read as a header without "q1"
        (tmp_path / f"{codec}.csv").write_bytes(text.encode(codec))
        with pytest.raises(DataError, match=r"cannot read \(UTF-16 text.*save the file as UTF-8"):
            load_measurements(tmp_path / f"{codec}.csv", robot)


def test_a_binary_file_is_not_called_utf16(problem, tmp_path):
    """An executable given as the CSV was called "UTF-16 text, a spreadsheet's Unicode Text"."""
    robot, _ = problem
    (tmp_path / "prog.csv").write_bytes(b"\x7fELF\x02\x01\x01" + bytes(57) + bytes(range(256)) * 4)
    with pytest.raises(DataError, match=r"prog\.csv: cannot read \(a binary file, not CSV text\)$"):
        load_measurements(tmp_path / "prog.csv", robot)


def test_a_robot_file_with_a_byte_order_mark_is_read(problem, tmp_path):
    robot, _ = problem
    (tmp_path / "r.toml").write_bytes(b"\xef\xbb\xbf" + robot_to_toml(robot).encode())
    assert robot_to_toml(load_robot(tmp_path / "r.toml")) == robot_to_toml(robot)


def test_targets_pools_and_poses_give_the_degrees_hint(problem, tmp_path):
    robot, _ = problem
    q = ",".join(f"q{i}" for i in range(1, 7))
    deg = f"{q}\n10,-20,30,5,40,60\n-10,20,-30,-5,-40,-60\n"
    with pytest.raises(DataError, match=r"the column reads as degrees"):
        parse_targets(deg, robot, "t.csv")
    (tmp_path / "p.csv").write_text(deg)
    with pytest.raises(DesignError, match=r"the column reads as degrees"):
        load_pool(tmp_path / "p.csv", robot)


@pytest.mark.parametrize("key,value,match", [
    ("limits", "[-169.6, 169.6]", r"joint\[0\]\.limits: .* beyond \+-4 pi .*degrees\? \[-2\.96, 2\.96\] rad"),
    ("alpha", "-90.0", r"joint\[0\]\.alpha: -90 rad is not an angle in radians .*degrees\? -1\.5708 rad"),
    ("rpy", "[0.0, 0.0, 90.0]", r"tool\[0\]\.rpy: \[0\.0, 0\.0, 90\.0\] is not in radians .*degrees\? "
                                r"\[0\.0, 0\.0, 1\.5708\] rad"),
])
def test_robot_file_angles_in_degrees_are_refused(problem, tmp_path, key, value, match):
    """Limits of [-169.6, 169.6] (degrees) were accepted: design then planned |q| up to 333 rad."""
    robot, _ = problem
    text = robot_to_toml(robot)
    section = "[[tool]]" if key == "rpy" else "[[joint]]"
    head, rest = text.split(section, 1)
    lines = rest.split("\n")
    lines = [f"{key} = {value}" if ln.startswith(f"{key} = ") else ln for ln in lines[:12]] + lines[12:]
    (tmp_path / "r.toml").write_text(head + section + "\n".join(lines))
    with pytest.raises(RobotFileError, match=match):
        load_robot(tmp_path / "r.toml")


def test_a_value_a_whole_turn_off_is_not_called_degrees(problem):
    """Three rows with q4 + 2 pi among 147 in radians: 'the column reads as degrees' (the honesty audit)."""
    robot, text = problem
    lines = text.splitlines()
    header = lines[0].split(",")
    k = header.index("q4")
    row = lines[3].split(",")
    row[k] = repr(float(row[k]) + 2 * np.pi)
    lines[3] = ",".join(row)
    with pytest.raises(DataError, match=r"column q4: .* a whole turn off \(2 pi\)"):
        parse_measurements("\n".join(lines) + "\n", robot, "t.csv")
    row[k] = repr(robot.joints[k].limits[1] + 0.3)  # just beyond a limit, the rest in radians: no hint at all
    lines[3] = ",".join(row)
    with pytest.raises(DataError, match=r"column q4: value .* of the robot file$"):
        parse_measurements("\n".join(lines) + "\n", robot, "t.csv")
