"""Audit of ``fkcal design``: contracts of README's "fkcal design" on robots the suite has not seen."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import random_robot

from calib.robot import Robot, robot_to_toml
from fkcal.cli import main


def _files(tmp_path: Path, robot: Robot, rng, n: int = 200, tau: bool = True) -> tuple[str, str]:
    """robot.toml and a pool CSV (q, tool and optionally tau columns) in tmp_path."""
    h = robot.n_joints
    (tmp_path / "robot.toml").write_text(robot_to_toml(robot))
    q = rng.uniform(*robot.joint_limits.T, size=(n, h))
    cols = [f"q{i}" for i in range(1, h + 1)] + ["tool"] + ([f"tau{i}" for i in range(1, h + 1)] if tau else [])
    lines = [",".join(cols)]
    for k in range(n):
        row = [repr(float(v)) for v in q[k]] + [str(k % len(robot.tools))]
        if tau:
            row += [repr(float(v)) for v in rng.normal(0, 20, h)]
        lines.append(",".join(row))
    (tmp_path / "pool.csv").write_text("\n".join(lines) + "\n")
    return str(tmp_path / "robot.toml"), str(tmp_path / "pool.csv")


@pytest.fixture
def prismatic5(tmp_path, rng):
    """A compliant 5-joint robot with a prismatic first joint, P measurements, 2 tools, a torque pool."""
    robot = random_robot(rng, kinds="PRRRR", n_tools=2, kind="P")
    return robot, *_files(tmp_path, robot, rng)


def test_stdout_outputs_keep_the_summary_on_stderr(tmp_path, prismatic5, capsys, monkeypatch):
    robot, robot_file, pool = prismatic5
    monkeypatch.chdir(tmp_path)
    base = ["design", "--robot", robot_file, "--pool", pool, "--n", "12"]
    assert main(base + ["--out", "-"]) == 0
    cap = capsys.readouterr()
    assert not (tmp_path / "-").exists()
    lines = cap.out.splitlines()
    assert lines[0] == ",".join([f"q{i}" for i in range(1, 6)] + ["tool"]) and len(lines) == 13
    assert "poses by pool design" in cap.err
    assert main(base + ["--out", str(tmp_path / "p.csv"), "--json", "-"]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["format"] == "fkcal.design/1" and "poses by pool design" in cap.err
    assert main(base + ["--out", "-", "--json", "-"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "--out" in err and "--json" in err


def test_point_design_from_a_torque_pool(tmp_path, prismatic5, capsys):
    """The point search moves q continuously, so the pool's torques cannot follow: it designs
    the rigid model (compliance fixed, said so) instead of failing as singular."""
    robot, robot_file, pool = prismatic5
    out, js = tmp_path / "p.csv", tmp_path / "d.json"
    argv = ["design", "--robot", robot_file, "--pool", pool, "--method", "point", "--n", "12", "--out", str(out)]
    assert main(argv + ["--json", str(js)]) == 0, capsys.readouterr().err
    doc = json.loads(js.read_text())
    assert {"C2", "C3", "C4", "C5"} <= set(doc["fixed"]) and doc["method"] == "point"
    assert any("torque" in w for w in doc["warnings"])


@pytest.mark.parametrize("source", ["generated", "pool without tau"])
def test_compliance_held_for_want_of_torques_is_said(tmp_path, rng, capsys, source):
    """Poses without torques carry no information on C: the auto analysis holds every C,
    which the design must say (and why), not list among the unidentifiable parameters."""
    robot = random_robot(rng, kinds="PRRRR", n_tools=2, kind="P")
    robot_file, pool = _files(tmp_path, robot, rng, tau=False)
    (tmp_path / "design.toml").write_text("format = 1\n")
    given = ["--constraints", str(tmp_path / "design.toml")] if source == "generated" else ["--pool", pool]
    js = tmp_path / "d.json"
    assert main(["design", "--robot", robot_file, *given, "--n", "12", "--out", str(tmp_path / "p.csv"),
                 "--json", str(js)]) == 0, capsys.readouterr().err
    doc = json.loads(js.read_text())
    held = [n for n in doc["fixed"] if n.startswith("C")]
    assert held == [f"C{j}" for j in range(2, 6)]
    said = [w for w in doc["warnings"] if "torque" in w]
    assert len(said) == 1 and "C2, C3, C4, C5" in said[0] and "tau1..tau5" in said[0], doc["warnings"]
    assert f"warning: {said[0]}" in capsys.readouterr().out


def test_infeasible_workspace_fails_fast(prismatic5, monkeypatch):
    """A box no pose reaches is a one-line error after a few batches, not minutes of IK."""
    import calib.design.sampler as sampler
    from calib.design import DesignError, InformationModel, constraints_from_dict, sample_feasible
    from calib.parameters import nominal_vector

    robot = prismatic5[0]
    calls = []
    ik = sampler._ik_batch

    def counted(*args):
        calls.append(1)
        assert len(calls) <= 10, "the sampler keeps trying an infeasible workspace"
        return ik(*args)

    monkeypatch.setattr(sampler, "_ik_batch", counted)
    con = constraints_from_dict({"workspace": {"frame": "base", "min": [5, 5, 5], "max": [6, 6, 6]}}, robot)
    info = InformationModel(robot, nominal_vector(robot), (), None)
    with pytest.raises(DesignError, match="found only 0 feasible poses of 3000"):
        sample_feasible(info, con, 3000, np.random.default_rng(0))


@pytest.mark.parametrize(
    ("toml", "option", "where"),
    [
        ("format = true\n", [], "format"),
        ("[noise]\njoint_sigma = [0, 0, 0, 0, 2.0]\n", [], "noise.joint_sigma"),
        ("", ["--joint-sigma", "0,0,0,0,2"], "--joint-sigma"),
        ("", ["--joint-sigma", "0,0,0,0,-1e-3"], "--joint-sigma"),
        # The point method's objective overflowed to inf (numpy warnings, "value": null).
        ("[spread]\njoint = 3\nh = 1e308\nsigma_th = 1e-3\nr = 1e-4\n", ["--method", "point"], "spread"),
        ("[spread]\njoint = 3\nh = 0.04\nsigma_th = 1e-300\nr = 0.0\n", ["--method", "point"], "spread"),
        # "found only 0 feasible poses" (the safety audit): an unbounded axis written as 1e300.
        ("[workspace]\nmin = [-1e300, -1, -1]\nmax = [1e300, 1, 1]\n", [], "workspace.min"),
    ],
)
def test_bad_values_name_their_key_or_option(tmp_path, prismatic5, capsys, toml, option, where):
    _, robot_file, pool = prismatic5
    (tmp_path / "d.toml").write_text(toml)
    argv = ["design", "--robot", robot_file, "--pool", pool, "--constraints", str(tmp_path / "d.toml"), "--n", "12",
            "--out", str(tmp_path / "p.csv")]
    assert main(argv + option) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and where in err
    assert not (tmp_path / "p.csv").exists()


def test_duplicate_pool_rows_are_one_candidate(tmp_path, prismatic5, capsys):
    """A pose is measured once (4.7): a pool that repeats its rows gives distinct poses."""
    _, robot_file, pool = prismatic5
    lines = Path(pool).read_text().splitlines()
    (tmp_path / "dup.csv").write_text("\n".join([lines[0]] + lines[1:41] * 4) + "\n")
    argv = ["design", "--robot", robot_file, "--pool", str(tmp_path / "dup.csv"), "--out", str(tmp_path / "p.csv")]
    assert main(argv + ["--n", "38", "--json", str(tmp_path / "d.json")]) == 0
    rows = (tmp_path / "p.csv").read_text().splitlines()[1:]
    assert len(rows) == 38 and len(set(rows)) == 38
    doc = json.loads((tmp_path / "d.json").read_text())
    assert doc["n_candidates"] == 40 and any("duplicate" in w for w in doc["warnings"])
    capsys.readouterr()
    assert main(argv + ["--n", "41"]) == 2
    assert "40" in capsys.readouterr().err


def test_outputs_may_not_share_a_file(tmp_path, prismatic5, capsys):
    _, robot_file, pool = prismatic5
    same = str(tmp_path / "o.csv")
    assert main(["design", "--robot", robot_file, "--pool", pool, "--n", "12", "--out", same, "--json", same]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "--json" in err and "--out" in err
    assert not Path(same).exists()
    argv = ["design", "--robot", robot_file, "--pool", pool, "--n", "12", "--out", "/dev/null", "--json", "/dev/null"]
    assert main(argv) == 0


# ------------------------------------------------------------------ fkcal sweep options
def test_sweep_refuses_a_repeated_n():
    from sim.studies.sweep import SweepError, SweepOptions

    with pytest.raises(SweepError, match="--n: 6 is listed twice"):
        SweepOptions(ns=(6, 10, 6))


@pytest.mark.parametrize("text", ["not json\n", "[1]\n"])
def test_sweep_folder_with_a_foreign_settings_file(tmp_path, capsys, text):
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "sweep.json").write_text(text)
    assert main(["sweep", "iriss", "--out", str(tmp_path / "s"), "--n", "6", "--seeds", "1", "--design", "random"]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "sweep.json" in err


def test_sweep_results_file_with_a_bad_row(tmp_path):
    from sim.studies.sweep import COLUMNS, SweepError, read_results

    path = tmp_path / "results.csv"
    path.write_text(",".join(COLUMNS) + "\n" + ",".join(["x"] * len(COLUMNS)) + "\n")
    with pytest.raises(SweepError, match="results.csv, row 2"):
        read_results(path)


def test_sweep_scheduler_address_is_named(tmp_path, capsys):
    pytest.importorskip("distributed")
    argv = ["sweep", "iriss", "--out", str(tmp_path / "s"), "--n", "6", "--seeds", "1", "--design", "random",
            "--scheduler", "notanaddress"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "--scheduler" in err


def test_sweep_too_few_points_for_a_design_names_n(tmp_path, capsys):
    argv = ["sweep", "iriss", "--out", str(tmp_path / "s"), "--design", "d-optimal", "--n", "2,3", "--seeds", "1",
            "--n-validation", "2", "--workers", "1"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("fkcal: error: --n:") and "N_min" in err
    # A sweep that failed before its first row binds nothing: the corrected command may use the folder.
    assert not (tmp_path / "s" / "sweep.json").exists()


def test_pool_torque_out_of_range_names_file_row_and_column(tmp_path, prismatic5, capsys):
    _, robot_file, pool = prismatic5
    lines = Path(pool).read_text().splitlines()
    cells = lines[2].split(",")
    cells[-1] = "1e9"
    lines[2] = ",".join(cells)
    Path(pool).write_text("\n".join(lines) + "\n")
    assert main(["design", "--robot", robot_file, "--pool", pool, "--n", "12", "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err
    assert f"{pool}, row 3, column tau5" in err and "1e+06" in err


def test_pool_smaller_than_n_is_named_before_the_analysis(tmp_path, prismatic5, capsys):
    _, robot_file, pool = prismatic5
    lines = Path(pool).read_text().splitlines()
    Path(pool).write_text("\n".join(lines[:2]) + "\n")
    assert main(["design", "--robot", robot_file, "--pool", pool, "--n", "12", "--out", str(tmp_path / "p.csv")]) == 2
    assert "12 poses wanted from a pool of 1" in capsys.readouterr().err


@pytest.mark.parametrize("method", ["pool", "point"])
def test_design_toml_tools_restrict_a_given_pool(tmp_path, prismatic5, method):
    _, robot_file, pool = prismatic5
    (tmp_path / "d.toml").write_text("tools = [1]\n")
    js = tmp_path / "d.json"
    assert main(["design", "--robot", robot_file, "--pool", pool, "--constraints", str(tmp_path / "d.toml"),
                 "--method", method, "--n", "12", "--out", str(tmp_path / "p.csv"), "--json", str(js)]) == 0
    doc = json.loads(js.read_text())
    assert set(doc["tool"]) == {1} and doc["n_candidates"] == 100


def test_pool_size_sets_what_the_point_method_screens(tmp_path, prismatic5):
    """--pool-size was ignored without --pool by the default (point) method: 50, 3000 and 20000 gave
    the same bytes."""
    _, robot_file, _ = prismatic5
    (tmp_path / "d.toml").write_text("format = 1\n")
    outs = []
    for size in ("50", "300", None):
        out = tmp_path / f"p{size}.csv"
        argv = ["design", "--robot", robot_file, "--constraints", str(tmp_path / "d.toml"), "--n", "8",
                "--out", str(out), *(["--pool-size", size] if size else [])]
        assert main(argv) == 0
        outs.append(out.read_bytes())
    assert outs[0] != outs[1] and outs[1] == outs[2]  # 300: the point method's default screen


def test_a_small_screen_does_not_hold_identifiable_parameters(prismatic5):
    """--fix auto analysed only the poses screened: with --pool-size 10 a 7-dof arm's a1 and alpha1
    were held, though the point-by-point search reaches every feasible pose (the audit's iiwa; with
    5 screened, 15 of 32 were left). Now the analysis sees at least the default screen's 300."""
    from calib.design.api import SingularDesignError, design
    from calib.design.constraints import Constraints

    robot, _, _ = prismatic5
    con = Constraints.for_robot(robot)
    full = design(robot, 8, constraints=con, seed=0)
    assert design(robot, 8, constraints=con, seed=0, pool_size=8).fixed == full.fixed
    # Too few screened for the free set (before: 14 of the 32 held, a2, alpha2, d3... among them, silently).
    with pytest.raises(SingularDesignError, match=r"screen more poses \(--pool-size, now 6\)"):
        design(robot, 8, constraints=con, seed=0, pool_size=6)
    assert design(robot, 8, constraints=con, seed=0, pool_size=300).poses.q.tolist() == full.poses.q.tolist()


@pytest.mark.parametrize("criterion, seed", [("D", 0), ("E", 0)])
def test_a_pool_design_of_n_min_poses_that_cannot_determine_the_parameters_is_refused(
        tmp_path, capsys, criterion, seed):
    """A SCARA (PZ, 15 free, r = 5): N_min = 3, but every 3 poses have rank 13. The pool method's D
    crashed in a Cholesky (exit 1); A and E wrote the design with exit 0, "criterion inf" and finite
    CRB stds up to 2216 rad (the design audit of 2026-12-24); 4 poses design."""
    from pathlib import Path

    folder = Path(__file__).parent / "data" / "design_scara"
    args = ["design", "--robot", str(folder / "scara.toml"), "--constraints", str(folder / "scara_design.toml"),
            "--ct=0.05,-0.02,0.1,0.2,0.05,-0.1", "--method", "pool", "--criterion", criterion, "--seed", str(seed),
            "--pool-size", "400"]
    assert main([*args, "--n", "3", "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err
    assert "the 3 designed poses leave the Fisher information singular" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "p.csv").exists()
    if criterion == "D":
        assert main([*args, "--n", "4", "--out", str(tmp_path / "p4.csv")]) == 0


def test_a_pool_size_beyond_memory_is_named(tmp_path, capsys):
    """--pool-size 1000000000 was an internal MemoryError (29.8 GiB, exit 1: the design audit)."""
    from pathlib import Path

    folder = Path(__file__).parent / "data" / "design_scara"
    code = main(["design", "--robot", str(folder / "scara.toml"), "--constraints", str(folder / "scara_design.toml"),
                 "--n", "6", "--pool-size", "1000000000", "--out", str(tmp_path / "p.csv")])
    err = capsys.readouterr().err
    assert code == 2 and "--pool-size: 1000000000 candidates; expected at most 1000000" in err


def test_a_point_design_from_poses_on_a_bound_is_not_one_pose_repeated(tmp_path, capsys):
    """A measured pool with the prismatic q3 at its limit in every row: the screen (constraints tightened
    by 1e-9) found no pose feasible and the first one was returned for every point (4 distinct of 12,
    D-efficiency 0.33, exit 0: the design audit of 2026-12-24)."""
    import json
    from pathlib import Path

    rng = np.random.default_rng(0)
    q = rng.uniform([-2, -2, 0.0, -3], [2, 2, 0.2, 3], (400, 4))
    q[:, 2] = 0.0
    (tmp_path / "pool.csv").write_text("q1,q2,q3,q4\n" + "".join(",".join(repr(float(x)) for x in r) + "\n" for r in q))
    folder = Path(__file__).parent / "data" / "design_scara"
    assert main(["design", "--robot", str(folder / "scara.toml"), "--pool", str(tmp_path / "pool.csv"), "--method",
                 "point", "--ct=0.05,-0.02,0.1,0.2,0.05,-0.1", "--n", "8", "--out", str(tmp_path / "d.csv"),
                 "--json", str(tmp_path / "d.json")]) == 0
    d = json.loads((tmp_path / "d.json").read_text())
    assert len(np.unique(np.array(d["q"]), axis=0)) == 8 and d["d_efficiency"] > 0.9
