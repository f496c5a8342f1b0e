"""The ``fkcal`` command line: outputs, exit codes and the one-line error rule.

Exit codes: 0 success; 2 bad input (ONE line on stderr naming the file, row or key);
3 the solver did not converge (result.json still written, with converged: false).
Most tests call fkcal.cli.main in-process; Python warnings raised meanwhile are
counted as stderr lines, since the installed ``fkcal`` prints them there.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from calib.bench import bench_problem
from calib.data import measurements_to_csv
from calib.parameters import ParameterLayout
from calib.robot import robot_to_toml
from fkcal.cli import main

BENCH_FIXED = ["d1", "theta1", "d2"]
N_CAL = 162  # 18 configurations x 3 tools x 3 payloads; the other 9 configurations validate


@pytest.fixture(scope="module")
def problem(tmp_path_factory):
    """The seeded bench problem as files: robot.toml, cal.csv, val.csv."""
    robot, data, beta = bench_problem(0)
    d = tmp_path_factory.mktemp("fkcal")
    (d / "robot.toml").write_text(robot_to_toml(robot))
    (d / "cal.csv").write_text(measurements_to_csv(data.subset(np.arange(N_CAL)), robot))
    (d / "val.csv").write_text(measurements_to_csv(data.subset(np.arange(N_CAL, data.n_poses)), robot))
    layout = ParameterLayout.for_robot(robot)
    return {
        "dir": d,
        "robot": d / "robot.toml",
        "cal": d / "cal.csv",
        "val": d / "val.csv",
        "layout": layout,
        "truth": dict(zip(layout.names, beta, strict=True)),
        "robot_obj": robot,
        "data": data,
    }


def run(argv, capsys):
    """main(argv) in-process: (exit code, stdout, stderr lines incl. warnings)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            code = main([str(a) for a in argv])
        except SystemExit as exc:  # argparse
            code = exc.code
    out, err = capsys.readouterr()
    shown = [w for w in caught if not issubclass(w.category, (DeprecationWarning, PendingDeprecationWarning))]
    lines = err.splitlines() + [f"{w.category.__name__}: {w.message} ({w.filename}:{w.lineno})" for w in shown]
    assert "Traceback" not in err and "internal error" not in err, err
    return code, out, lines


def assert_bad_input(code, lines, *patterns):
    assert code == 2, lines
    assert len(lines) == 1, "stderr must be exactly one line:\n" + "\n".join(lines)
    line = lines[0]
    assert line.startswith("fkcal"), line
    for p in patterns:
        assert re.search(p, line), f"{p!r} not in {line!r}"
    return line


def _calibrate(problem, tmp_path, capsys, *extra, name="result.json"):
    out = tmp_path / name
    code, stdout, err = run(
        ["calibrate", "--robot", problem["robot"], "--data", problem["cal"], "--out", out, *extra], capsys
    )
    return code, stdout, err, out


@pytest.fixture(scope="module")
def default_result(problem, tmp_path_factory):
    """One default calibration with --validate, shared by the result.json tests."""
    out = tmp_path_factory.mktemp("default") / "result.json"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a warning would reach stderr
        code = main(["calibrate", "--robot", str(problem["robot"]), "--data", str(problem["cal"]),
                     "--validate", str(problem["val"]), "--out", str(out)])
    assert code == 0
    return json.loads(out.read_text())


# --------------------------------------------------------------------------- calibrate

def test_calibrate_exit_0_and_output(problem, tmp_path, capsys):
    code, out, err, path = _calibrate(problem, tmp_path, capsys, "--validate", problem["val"])
    assert code == 0
    assert err == []
    assert f"{N_CAL} poses" in out and "fixed at nominal: d1, theta1, d2" in out
    assert re.search(r"^\s*validation\s+81\s", out, re.M)
    assert path.exists()


def test_result_json_contract(default_result, problem):
    r = default_result
    layout = problem["layout"]
    assert r["scheme"] == "nested"
    assert r["measurement"] == "P"
    assert r["converged"] is True
    assert isinstance(r["iterations"], int) and not isinstance(r["iterations"], bool) and r["iterations"] >= 1
    assert isinstance(r["time_s"], float) and r["time_s"] > 0
    assert list(r["params"]) == list(layout.names)
    assert all(isinstance(v, float) and math.isfinite(v) for v in r["params"].values())
    assert r["fixed"] == BENCH_FIXED
    free = [n for n in layout.names if n not in BENCH_FIXED]
    assert sorted(r["std"]) == sorted(free)
    assert all(isinstance(v, float) and v > 0 and math.isfinite(v) for v in r["std"].values())
    for name in BENCH_FIXED:  # fixed parameters stay at nominal
        assert r["params"][name] == r["nominal"][name]
    T = np.array(r["T_cmm_base"])
    assert T.shape == (4, 4)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) > 0
    for which, n in (("calibration", N_CAL), ("validation", problem["data"].n_poses - N_CAL)):
        m = r["residuals"][which]
        assert m["n"] == n
        for key in ("position_rms_m", "position_max_m", "position_std_m"):
            assert isinstance(m[key], float) and m[key] >= 0
        assert 0 < m["position_rms_m"] <= m["position_max_m"]
        # noise is 2e-5 m per axis: |e| rms ~ 3.5e-5 m; a wrong model would be far off
        assert m["position_rms_m"] < 1e-4
    history = r["history"]
    assert isinstance(history, list) and len(history) >= 1
    for h in history:
        assert set(h) >= {"cost", "lambda", "step_norm", "time_s", "accepted"}
        assert h["cost"] >= 0 and h["step_norm"] >= 0 and h["time_s"] >= 0
    assert r["final_cost"] <= r["initial_cost"]


def test_result_without_validate_has_no_validation(problem, tmp_path, capsys):
    code, _, err, path = _calibrate(problem, tmp_path, capsys)
    assert code == 0 and err == []
    assert set(json.loads(path.read_text())["residuals"]) == {"calibration"}


def _wrapped(name, a, b):
    d = a - b
    if name.startswith("ct_r") or name.startswith("theta") or name.startswith("alpha") or name.startswith("beta"):
        d = (d + np.pi) % (2 * np.pi) - np.pi
    return d


def test_identified_parameters_match_truth(default_result, problem):
    r = default_result
    truth = problem["truth"]
    z = {n: _wrapped(n, r["params"][n], truth[n]) / r["std"][n] for n in r["std"]}
    worst = max(z, key=lambda n: abs(z[n]))
    assert abs(z[worst]) < 5.0, f"{worst}: {z[worst]:.2f} sigma from the truth"
    assert r["std"]["a2"] < 1e-5  # and the sigmas are those of a real calibration (< 10 um)


# Solvers and schemes agree to what the stopping rule guarantees. A stop by the
# error-change rule (2.26) at relative change eps_f leaves a cost excess over the optimum
# of about 2 eps_f S for a superlinearly converging run, and at most 2 eps_f S rho/(1-rho)
# for one converging linearly at rate rho (lambda*I damping in badly scaled directions);
# rho <= 0.99 gives a factor 100. A cost excess dS bounds every parameter's distance from
# the optimum in sigma units by sqrt(dS) (delta^T C^-1 delta >= delta_i^2 / C_ii, C the
# covariance at variance factor ~1), and two runs differ by at most the sum of theirs.
@pytest.mark.parametrize(
    "options",
    [["--solver", "gn"], ["--solver", "scipy"], ["--scheme", "generic", "--jacobian", "fd"], ["--scheme", "generic"],
     ["--jacobian", "fd"], ["--damping", "identity"]],
    ids=lambda o: " ".join(o),
)
def test_solvers_and_schemes_agree(problem, tmp_path, capsys, options, reference_tight):
    code, _, err, path = _calibrate(problem, tmp_path, capsys, "--eps-f", "1e-12", *options)
    assert code == 0 and err == []
    r = json.loads(path.read_text())
    assert r["converged"] is True
    assert r["scheme"] == ("generic" if "generic" in options else "nested")
    ref = reference_tight
    assert r["fixed"] == ref["fixed"]
    eps_f = 1e-12
    excess = [2 * eps_f * c * 100 for c in (r["final_cost"], ref["final_cost"])]
    bound = sum(math.sqrt(e) for e in excess)  # sigma units
    for n, s in ref["std"].items():
        assert abs(_wrapped(n, r["params"][n], ref["params"][n])) <= bound * s, n


@pytest.fixture(scope="module")
def reference_tight(problem, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "result.json"
    assert main(["calibrate", "--robot", str(problem["robot"]), "--data", str(problem["cal"]),
                 "--eps-f", "1e-12", "--out", str(out)]) == 0
    return json.loads(out.read_text())


def test_generic_scheme_with_ct_guess(problem, tmp_path, capsys, default_result):
    t = problem["truth"]
    guess = ",".join(repr(float(t[n]) + 0.01) for n in ("ct_x", "ct_y", "ct_z", "ct_r1", "ct_r2", "ct_r3"))
    code, _, err, path = _calibrate(problem, tmp_path, capsys, "--scheme", "generic", "--ct-guess", guess)
    assert code == 0 and err == []
    r = json.loads(path.read_text())
    for n, s in default_result["std"].items():
        assert abs(_wrapped(n, r["params"][n], default_result["params"][n])) <= 1e-3 * s, n


def test_not_converged_exit_3(problem, tmp_path, capsys):
    code, out, err, path = _calibrate(problem, tmp_path, capsys, "--max-iterations", "1")
    assert code == 3
    assert len(err) == 1, err
    assert re.match(r"^fkcal: the solver did not converge \(.*maximum of 1 iterations.*\)", err[0]), err[0]
    r = json.loads(path.read_text())
    assert r["converged"] is False
    assert r["iterations"] == 1
    assert set(r["params"]) == set(problem["layout"].names)
    assert f"wrote {path}" in out


# --------------------------------------------------------------------------- identifiability

def test_identifiability_json(problem, tmp_path, capsys):
    out = tmp_path / "ident.json"
    code, stdout, err = run(["identifiability", "--robot", problem["robot"], "--data", problem["cal"],
                             "--json", out], capsys)
    assert code == 0 and err == []
    r = json.loads(out.read_text())
    assert isinstance(r["redundant"], list)
    assert isinstance(r["dependent"], list) and r["dependent"]
    for g in r["dependent"]:
        assert set(g) >= {"names", "nullity", "cause", "fixed"}
    assert r["suggested_fixed"] == BENCH_FIXED
    s = r["singular_values"]
    assert isinstance(s, list) and len(s) > 0 and all(isinstance(v, float) for v in s)
    assert s == sorted(s, reverse=True) and s[-1] >= 0
    assert "suggested fixed: d1, theta1, d2" in stdout
    assert r["variance_bias"] is None
    free = [n for n in problem["layout"].names if n not in BENCH_FIXED]
    assert set(r["crb_std"]) == set(r["scaled_crb"]) == set(free)
    assert all(v >= 1 - 1e-9 for v in r["scaled_crb"].values())  # (3.39)
    assert sorted(r["structural_fixed"]) == sorted(BENCH_FIXED) and "beyond the robot's structure" not in stdout


def test_identifiability_names_the_d_a_near_parallel_pair_leaves_dependent(problem, tmp_path, capsys):
    """A calibrated robot file's parallel joints 2, 3 (alpha2 = 3.7e-4): the JSON's
    near_parallel_fixed and a note say what --fix auto holds beyond suggested_fixed."""
    text = problem["robot"].read_text()
    start = text.index("[[joint]]", text.index("[[joint]]") + 1)  # joint 2
    line = text.index("alpha = ", start)
    end = text.index("\n", line)
    path = tmp_path / "tilted.toml"
    path.write_text(text[:line] + "alpha = 3.7e-4" + text[end:])
    out = tmp_path / "ident.json"
    code, stdout, _ = run(["identifiability", "--robot", path, "--data", problem["cal"], "--json", out], capsys)
    r = json.loads(out.read_text())
    assert code == 0 and "d2" not in r["suggested_fixed"] and r["near_parallel_fixed"] == ["d2"]
    assert "note: d2 held at nominal (--fix auto): joints 2 and 3 are 0.021 deg from parallel" in stdout
    code, stdout, _ = run(["identifiability", "--robot", problem["robot"], "--data", problem["cal"], "--json", out],
                          capsys)
    assert json.loads(out.read_text())["near_parallel_fixed"] == [] and "held at nominal" not in stdout


def test_identifiability_names_what_the_data_add_to_the_structure(problem, tmp_path, capsys):
    text = problem["cal"].read_text().splitlines()
    k = text[0].split(",").index("q6")
    rows = [r.split(",") for r in text[1:]]
    for r in rows:
        r[k] = "0.25"  # joint 6 never moves
    path = tmp_path / "still.csv"
    path.write_text("\n".join([text[0]] + [",".join(r) for r in rows]) + "\n")
    out = tmp_path / "ident.json"
    code, stdout, err = run(["identifiability", "--robot", problem["robot"], "--data", path, "--json", out], capsys)
    r = json.loads(out.read_text())
    assert code == 0 and sorted(r["structural_fixed"]) == sorted(BENCH_FIXED)
    extra = [n for n in r["suggested_fixed"] if n not in BENCH_FIXED]
    assert extra and f"of them, {len(extra)} by these data beyond the robot's structure (which fixes 3: " in stdout
    assert f"): {', '.join(extra)}; more, and more varied, poses would identify them" in stdout


def test_identifiability_bias_and_joint_sigma(problem, tmp_path, capsys):
    out = tmp_path / "ident.json"
    code, _, err = run(["identifiability", "--robot", problem["robot"], "--data", problem["cal"],
                        "--joint-sigma", ",".join(["1e-5"] * 6), "--bias", "a2=1e-5,alpha2=1e-4", "--json", out],
                       capsys)
    assert code == 0 and err == []
    vb = json.loads(out.read_text())["variance_bias"]
    assert vb["names"] == ["a2", "alpha2"]
    assert isinstance(vb["fix_lowers_mse"], bool) and vb["value"] >= 0


def test_identifiability_bad_options(problem, capsys):
    base = ["identifiability", "--robot", problem["robot"], "--data", problem["cal"]]
    code, _, err = run(base + ["--joint-sigma", "1e-5,1e-5"], capsys)
    assert_bad_input(code, err, r"--joint-sigma: expected 6 comma-separated")
    code, _, err = run(base + ["--bias", "a2"], capsys)
    assert_bad_input(code, err, r"--bias: expected NAME=BOUND")
    code, _, err = run(base + ["--bias", "a2=-1"], capsys)
    assert_bad_input(code, err, r"--bias: expected NAME=BOUND with a finite bound >= 0, got 'a2=-1'")
    code, _, err = run(base + ["--bias", "bogus=1"], capsys)
    assert_bad_input(code, err, r"'bogus'")
    code, _, err = run(base + ["--bias", "a2=1e-3,a2=2e-3"], capsys)  # the last one silently won
    assert_bad_input(code, err, r"--bias: 'a2' is given twice")
    code, _, err = run(base + ["--bias", "a2=1e200"], capsys)  # printed numpy overflow warnings, then inf
    assert_bad_input(code, err, r"--bias: 'a2=1e200' is not a plausible SI bound \(<= 1e\+06 m or rad\)")


@pytest.mark.parametrize(("guess", "message"), [
    ("1e150,2,3,0,0,0", r"--ct-guess: translation 1e\+150, 2, 3 m is not a plausible SI value \(\|x\| <= 1e\+06 m\)"),
    ("0,0,0,1e300,0,0", r"--ct-guess: rotation 1e\+300, 0, 0 is not in radians \(\|x\| <= 2 pi\)$"),
    ("0,0,0,90,0,0", r"--ct-guess: rotation 90, 0, 0 is not in radians \(\|x\| <= 2 pi\): degrees\? 1.5708,0,0 rad"),
])
def test_an_implausible_ct_guess_is_bad_input(problem, tmp_path, capsys, guess, message):
    """A huge CT guess was an internal error (exit 1): chi-square tail of an infinite cost, sin of inf."""
    code, _, err, _ = _calibrate(problem, tmp_path, capsys, "--scheme", "generic", "--ct-guess", guess)
    assert_bad_input(code, err, message)


def test_a_diverged_generic_solve_is_not_an_internal_error(problem):
    """The local-minimum test took the chi-square tail of an infinite cost (ValueError)."""
    from calib.identify import _local_minimum

    class Sol:
        cost, converged = float("inf"), False

    class Solved:
        sol = Sol()

    assert _local_minimum(None, Solved(), 10, "generic")[0] is False  # type: ignore[arg-type]


# --------------------------------------------------------------------------- bad input

def _robot_text(problem):
    return problem["robot"].read_text()


def _csv_text(problem):
    return problem["cal"].read_text()


def _replace(text, old, new):
    assert old in text, old
    return text.replace(old, new, 1)


def _set_cell(text, line, column, value):
    rows = [r.split(",") for r in text.splitlines()]
    rows[line - 1][rows[0].index(column)] = value
    return "\n".join(",".join(r) for r in rows) + "\n"


def _drop_column(text, column):
    rows = [r.split(",") for r in text.splitlines()]
    k = rows[0].index(column)
    return "\n".join(",".join(r[:k] + r[k + 1 :]) for r in rows) + "\n"


BAD_ROBOTS = [
    ("joint-kind", lambda t: _replace(t, 'kind = "revolute"', 'kind = "spherical"'),
     r"joint\[0\]\.kind: unknown joint kind 'spherical'"),
    ("missing-d", lambda t: _replace(t, "d = 0.3415\n", ""), r"joint\[0\]: missing key 'd'"),
    ("limits-reversed", lambda t: _replace(t, "limits = [-1.9, 1.2]", "limits = [1.2, -1.9]"),
     r"joint\[1\]\.limits: lower limit 1\.2 must be below upper limit -1\.9"),
    ("euler", lambda t: _replace(t, 'euler = "ZYX"', 'euler = "ZZX"'), r"measurement\.euler: unknown Euler sequence 'ZZX'"),
    ("sigma", lambda t: _replace(t, "sigma_p = 2e-05", "sigma_p = -2e-05"), r"measurement\.sigma_p: expected a positive"),
    ("typo", lambda t: _replace(t, "compliance = true", "complience = true"), r"joint\[1\]: unknown key 'complience'"),
    ("nan", lambda t: _replace(t, "a = 0.275", "a = nan"), r"joint\[1\]\.a: expected a finite number"),
    ("not-toml", lambda t: t.replace("[[joint]]", "[[joint]", 1), r"not valid TOML \("),
]


@pytest.mark.parametrize("edit, pattern", [c[1:] for c in BAD_ROBOTS], ids=[c[0] for c in BAD_ROBOTS])
@pytest.mark.parametrize("command", ["calibrate", "identifiability"])
def test_bad_robot_file(problem, tmp_path, capsys, edit, pattern, command):
    path = tmp_path / "broken robot.toml"
    path.write_text(edit(_robot_text(problem)))
    code, _, err = run([command, "--robot", path, "--data", problem["cal"], *(["--out", tmp_path / "r.json"]
                        if command == "calibrate" else [])], capsys)
    assert_bad_input(code, err, "^fkcal: error: " + re.escape(str(path)) + ": " + pattern)
    assert not (tmp_path / "r.json").exists()


def test_missing_robot_file(problem, tmp_path, capsys):
    path = tmp_path / "nope.toml"
    code, _, err = run(["calibrate", "--robot", path, "--data", problem["cal"]], capsys)
    assert_bad_input(code, err, "^fkcal: error: " + re.escape(str(path)) + ": file not found$")


BAD_CSVS = [
    ("missing-q", lambda t: _drop_column(t, "q4"), r": missing column 'q4'"),
    ("extra-q7", lambda t: t.replace("\n", ",0.0\n").replace("pz,0.0\n", "pz,q7\n", 1), r": column 'q7' but the robot file has only 6"),
    ("missing-tau", lambda t: _drop_column(t, "tau2"), r": missing column 'tau2'"),
    ("non-number", lambda t: _set_cell(t, 17, "px", "1;5"), r", row 17, column px: expected a number, got '1;5'"),
    ("nan", lambda t: _set_cell(t, 9, "q3", "nan"), r", row 9, column q3: expected a finite number"),
    ("tool-range", lambda t: _set_cell(t, 30, "tool", "7"), r", row 30, column tool: index 7 out of range"),
    ("tool-int", lambda t: _set_cell(t, 31, "tool", "a"), r", row 31, column tool: expected an integer index"),
    ("limits", lambda t: _set_cell(t, 100, "q5", "2.5"), r", row 100, column q5: value 2\.5 outside the joint limits"),
    ("fields", lambda t: _replace(t, "\n", "\n1,2,3\n"), r", row 2: 3 fields, header has 16"),
    ("empty", lambda t: "", r": empty file"),
    ("header-only", lambda t: t.splitlines()[0] + "\n", r": no data rows"),
]


@pytest.mark.parametrize("edit, pattern", [c[1:] for c in BAD_CSVS], ids=[c[0] for c in BAD_CSVS])
@pytest.mark.parametrize("role", ["data", "validate"])
def test_bad_csv(problem, tmp_path, capsys, edit, pattern, role):
    path = tmp_path / "broken.csv"
    path.write_text(edit(_csv_text(problem)))
    data, val = (path, problem["val"]) if role == "data" else (problem["cal"], path)
    code, _, err = run(["calibrate", "--robot", problem["robot"], "--data", data, "--validate", val,
                        "--out", tmp_path / "r.json"], capsys)
    assert_bad_input(code, err, "^fkcal: error: " + re.escape(str(path)) + pattern)
    assert not (tmp_path / "r.json").exists()


def test_bad_csv_identifiability(problem, tmp_path, capsys):
    path = tmp_path / "broken.csv"
    path.write_text(_set_cell(_csv_text(problem), 5, "tool", "3"))
    code, _, err = run(["identifiability", "--robot", problem["robot"], "--data", path], capsys)
    assert_bad_input(code, err, "^fkcal: error: " + re.escape(str(path)) + r", row 5, column tool: index 3")


def test_missing_data_file(problem, tmp_path, capsys):
    path = tmp_path / "nope.csv"
    code, _, err = run(["calibrate", "--robot", problem["robot"], "--data", path], capsys)
    assert_bad_input(code, err, "^fkcal: error: " + re.escape(str(path)) + ": file not found$")


def _rows(problem, tmp_path, rows, name="few.csv"):
    lines = _csv_text(problem).splitlines()
    path = tmp_path / name
    path.write_text("\n".join([lines[0]] + [lines[r - 1] for r in rows]) + "\n")
    return path


FIVE_CONFIGS = [2, 11, 20, 29, 38]  # file lines of 5 poses in 5 different configurations


@pytest.mark.parametrize("scheme", ["nested", "generic"])
def test_too_few_poses(problem, tmp_path, capsys, scheme):
    path = _rows(problem, tmp_path, FIVE_CONFIGS)
    code, _, err = run(["calibrate", "--robot", problem["robot"], "--data", path, "--scheme", scheme,
                        "--fix", ",".join(BENCH_FIXED)], capsys)
    # 34 free of which the structure (on these data's tools and torques) leaves 3 unidentifiable: N_min
    # counts what any data could identify with a --fix list too (it counted all 34: N_min = 12).
    assert_bad_input(code, err, re.escape(str(path)), r"5 poses x 3 equations = 15 < 31 free parameters \(and 3 "
                     r"unidentifiable by structure\)", r"N_min = 11\b")


def test_too_few_poses_auto_fix(problem, tmp_path, capsys):
    path = _rows(problem, tmp_path, FIVE_CONFIGS)
    code, _, err = run(["calibrate", "--robot", problem["robot"], "--data", path], capsys)
    assert_bad_input(code, err, re.escape(str(path)), r"N_min = \d+")


def test_n_min_counts_the_parameters_any_data_could_identify(problem, tmp_path, capsys):
    # 4.10: N_min = ceil(n / r), n the identifiable parameters. Of the 37, d1, theta1 and d2
    # are unidentifiable by structure (5.3: base z offset and rotation, shared with CT), so
    # 34 / 3 -> 12 P poses suffice. The check counted all 37 and refused 12 (N_min = 13).
    lines = [2 + 9 * k + 4 * (k % 3) for k in range(12)]  # 12 configurations, tools and payloads 0, 1, 2 in turn
    path = _rows(problem, tmp_path, lines)
    out = tmp_path / "r.json"
    code, _, err = run(["calibrate", "--robot", problem["robot"], "--data", path, "--out", out], capsys)
    assert code in (0, 3) and not any("N_min" in e for e in err), err
    res = json.loads(out.read_text())
    assert sorted(res["fixed"]) == ["d1", "d2", "theta1"] and res["n_free"] == 34
    path = _rows(problem, tmp_path, lines[:11], "eleven.csv")
    code, _, err = run(["calibrate", "--robot", problem["robot"], "--data", path], capsys)
    assert_bad_input(code, err, re.escape(str(path)), r"11 poses x 3 equations = 33 < 34 free parameters \(and 3 "
                     r"unidentifiable by structure\); need at least N_min = 12 poses")


def test_data_that_fix_more_than_the_structure_say_so(problem, tmp_path, capsys):
    # Joint 6 at one angle in every pose: the last link and the tools turn as one rigid body,
    # so --fix auto holds 4 more parameters (d5, a5, alpha5, a6 here) at nominal, which moving
    # joint 6 would identify; the structure alone fixes only d1, theta1, d2. This was silent.
    text = problem["cal"].read_text().splitlines()
    header = text[0].split(",")
    k = header.index("q6")
    rows = [r.split(",") for r in text[1:]]
    for r in rows:
        r[k] = "0.25"
    path = tmp_path / "still.csv"
    path.write_text("\n".join([text[0]] + [",".join(r) for r in rows]) + "\n")
    out = tmp_path / "r.json"
    code, _, err = run(["calibrate", "--robot", problem["robot"], "--data", path, "--out", out], capsys)
    res = json.loads(out.read_text())
    extra = sorted(set(res["fixed"]) - {"d1", "d2", "theta1"})
    assert extra, res["fixed"]
    warn = [w for w in res["warnings"] if "more parameter(s) unidentifiable than the robot's structure" in w]
    assert len(warn) == 1 and all(n in warn[0] for n in extra) and str(path) in warn[0], res["warnings"]
    code, _, err = run(["calibrate", "--robot", problem["robot"], "--data", problem["cal"], "--out", out], capsys)
    assert not [w for w in json.loads(out.read_text())["warnings"] if "robot's structure" in w]


def test_registration_impossible(problem, tmp_path, capsys):
    path = _rows(problem, tmp_path, [2] * 40, name="same.csv")  # 40 identical poses: one point
    code, _, err = run(["calibrate", "--robot", problem["robot"], "--data", path], capsys)
    assert_bad_input(code, err, "^fkcal: error: " + re.escape(str(path)) + ": registration impossible")
    code, _, err = run(["identifiability", "--robot", problem["robot"], "--data", path], capsys)
    assert_bad_input(code, err, "registration impossible")


@pytest.mark.parametrize(
    "options, pattern",
    [
        (["--fix", "d1,bogus"], r"^fkcal: error: unknown parameter 'bogus'; this robot has d1, theta1, "),
        (["--fix", "d7"], r"unknown parameter 'd7'"),
        (["--fix", ","], r"--fix: expected auto, none or a comma-separated list of parameter names"),
        (["--scheme", "generic", "--ct-guess", "1,2,3,4,5"], r"--ct-guess: expected 6 comma-separated finite numbers, "
                                                             r"got '1,2,3,4,5'"),
        (["--scheme", "generic", "--ct-guess", "1,2,3,4,5,six"], r"--ct-guess: expected 6 comma-separated numbers"),
        (["--scheme", "generic", "--ct-guess", "1,2,3,4,5,nan"], r"--ct-guess: expected 6 comma-separated finite"),
        (["--fix", "d1,theta1,d2,ct_x"], r"nested scheme .* cannot hold 'ct_x' fixed; use the generic scheme"),
        (["--scheme", "nested", "--fix", "ct_r2"], r"cannot hold 'ct_r2' fixed"),
        # argparse errors follow the same rule: one line, exit 2
        (["--solver", "newton"], r"^fkcal calibrate: error: argument --solver: invalid choice: 'newton'"),
        (["--max-iterations", "0"], r"argument --max-iterations: expected a positive integer, got '0'"),
        (["--max-iterations", "ten"], r"argument --max-iterations: expected a positive integer, got 'ten'"),
        (["--eps-f", "nan"], r"argument --eps-f: expected a positive finite number, got 'nan'"),
        (["--eps-f=-1e-9"], r"argument --eps-f: expected a positive finite number"),
    ],
    ids=lambda v: " ".join(v) if isinstance(v, list) else None,
)
def test_bad_options(problem, tmp_path, capsys, options, pattern):
    out = tmp_path / "r.json"
    code, _, err = run(["calibrate", "--robot", problem["robot"], "--data", problem["cal"], "--out", out,
                        *options], capsys)
    assert_bad_input(code, err, pattern)
    assert not out.exists()


def test_usage_errors_are_one_line(problem, capsys):
    code, _, err = run(["calibrate", "--robot", problem["robot"]], capsys)
    assert_bad_input(code, err, r"the following arguments are required: --data")
    code, _, err = run([], capsys)
    assert_bad_input(code, err, r"^fkcal: error: ")
    code, _, err = run(["bench", "--repeats", "0"], capsys)
    assert_bad_input(code, err, r"--repeats: expected a positive integer")


def test_unwritable_out(problem, tmp_path, capsys):
    """--out naming a folder: exit 2, and the message names it (not a temporary file)."""
    code, _, err = run(["calibrate", "--robot", problem["robot"], "--data", problem["cal"], "--out", tmp_path],
                       capsys)
    assert_bad_input(code, err, "^fkcal: error: " + re.escape(str(tmp_path)) + ": ")
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- bench

def test_bench_json(tmp_path, capsys):
    path = tmp_path / "b.json"
    code, out, err = run(["bench", "--repeats", "1", "--json", path], capsys)
    assert code == 0 and err == []
    b = json.loads(path.read_text())
    assert list(b["cases"]) == ["nested_exact", "generic_exact", "nested_fd", "generic_fd", "scipy_2point"]
    assert list(b["default_threads"]["cases"]) == list(b["cases"])
    for name, c in b["cases"].items():
        assert isinstance(c["iterations"], int) and c["iterations"] >= 1, name
        for key in ("time_per_iteration_s", "total_s"):
            assert isinstance(c[key], float) and c[key] > 0, (name, key)
        assert c["total_s"] >= c["time_per_iteration_s"]
        assert c["converged"] is True, name
    for key in ("fd_over_exact_per_iteration", "generic_over_nested_total", "scipy_2point_over_nested_exact_total"):
        v = b["ratios"][key]
        assert isinstance(v, float) and v > 0 and math.isfinite(v), key
    assert b["problem"]["poses"] == 243 and b["problem"]["free_parameters"] == 34
    assert b["repeats"] == 1


# --------------------------------------------------------------------------- installed script

FKCAL = Path(sys.executable).with_name("fkcal")


@pytest.mark.skipif(not FKCAL.exists(), reason="fkcal script not installed in this environment")
def test_script_smoke(problem, tmp_path):
    out = tmp_path / "result.json"
    ok = subprocess.run([str(FKCAL), "calibrate", "--robot", str(problem["robot"]), "--data", str(problem["cal"]),
                         "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert ok.stderr == ""
    assert json.loads(out.read_text())["converged"] is True

    bad = tmp_path / "robot.toml"
    bad.write_text(_replace(_robot_text(problem), 'euler = "ZYX"', 'euler = "ABC"'))
    res = subprocess.run([str(FKCAL), "calibrate", "--robot", str(bad), "--data", str(problem["cal"])],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert res.stdout == ""
    lines = res.stderr.splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    assert re.match(r"^fkcal: error: " + re.escape(str(bad)) + r": measurement\.euler: unknown Euler sequence 'ABC'",
                    lines[0])


@pytest.mark.skipif(not FKCAL.exists(), reason="fkcal script not installed in this environment")
def test_a_reader_that_goes_away_does_not_stop_the_command(problem, tmp_path):
    """`fkcal calibrate ... | head -1`: the summary's reader leaves early. The command still
    writes its result and exits 0, without an error line (it printed "Broken pipe", exit 2,
    and wrote nothing)."""
    out = tmp_path / "result.json"
    p = subprocess.Popen([str(FKCAL), "calibrate", "--robot", str(problem["robot"]), "--data", str(problem["cal"]),
                          "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # before the first line (imports alone take longer than this)
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 0, err
    assert err == ""
    assert json.loads(out.read_text())["converged"] is True


def test_the_library_refuses_an_implausible_ct_guess_too():
    from calib.errors import ParameterError
    from calib.identify import CalibrationOptions

    with pytest.raises(ParameterError, match=r"ct_guess: 0, 0, 0, 1e\+300, 0, 0 is not a plausible CT"):
        CalibrationOptions(scheme="generic", ct_guess=np.array([0, 0, 0, 1e300, 0, 0.0]))
    with pytest.raises(ParameterError, match="6 finite numbers"):
        CalibrationOptions(scheme="generic", ct_guess=np.array([0, 0, np.nan, 0, 0, 0.0]))


def test_free_links_outside_the_parameter_set(problem, tmp_path, capsys):
    """--free-links 2 --params ct freed nothing and failed deep in the library; --free a2 --params ct
    was an internal error (exit 1, the CSV audit of 2026-12-24)."""
    code, _, err, _ = _calibrate(problem, tmp_path, capsys, "--free-links", "2", "--params", "ct")
    assert code == 2 and err == ["fkcal: error: --free-links: --params ct holds every parameter of links 2 at nominal"]
    code, _, err, _ = _calibrate(problem, tmp_path, capsys, "--free", "a2", "--params", "ct")
    assert code == 2 and len(err) == 1 and "free: a2 not in the parameter set 'ct'" in err[0]


def test_free_links_with_a_fix_list_holds_the_listed_names(problem, tmp_path, capsys):
    """--free-links 2 --fix a2 was refused as "a2 is both freed (--free) and fixed (--fix)", naming
    an option not given (audit M): the list now holds a2 and frees the rest of link 2."""
    code, _, err, out = _calibrate(problem, tmp_path, capsys, "--free-links", "2", "--fix", "a2")
    assert code == 0, err
    doc = json.loads(out.read_text())
    assert "a2" not in doc["free"] and {"d2", "theta2", "alpha2"} <= set(doc["free"])
    assert all(n.endswith("2") for n in doc["free"])
    code, _, err, _ = _calibrate(problem, tmp_path, capsys, "--free-links", "2", "--fix",
                                 ",".join(n for n in ("d2", "theta2", "a2", "alpha2", "C2")), name="r2.json")
    assert code == 2 and err == ["fkcal: error: --free-links: --fix d2,theta2,a2,alpha2,C2 holds every parameter "
                                 "of links 2"], err
