"""``--scenes DIR``: simulate, scenario and sweep read an edited copy of the scene folders.

Before, the commands took only the installed scenes: a copy could be run only through the
Python API (scenes_dir=) or a PYTHONPATH trick, though scenes/iriss/README.md says "fkcal simulate
iriss ... from a copy of scenes/" (the bench audit).
"""

from __future__ import annotations

import json
import os
import shutil

from fkcal.cli import main
from scenes import SCENES_ENV, scene_digest, scenes_dir


def _copy(tmp_path):
    """A copy of the AR-607 scene with a small experiment (4 + 3 configurations: seconds, not minutes)."""
    root = tmp_path / "myscenes"
    shutil.copytree(scenes_dir() / "ar607", root / "ar607")
    world = root / "ar607" / "world.toml"
    world.write_text(world.read_text().replace("n_calibration_configs = 27", "n_calibration_configs = 4", 1)
                     .replace("n_validation_configs = 100", "n_validation_configs = 3", 1))
    return root


def test_simulate_reads_the_copy(tmp_path, capsys):
    root = _copy(tmp_path)
    world = root / "ar607" / "world.toml"
    world.write_text(world.read_text().replace("weights_n = [0.0, 14.0, 28.0]", "weights_n = [0.0, 20.0]", 1))
    args = ["simulate", "ar607", "--seed", "3", "--unmodeled", "none"]
    assert main([*args, "--scenes", str(root), "--out", str(tmp_path / "a")]) == 0
    manifest = json.loads((tmp_path / "a" / "manifest.json").read_text())
    payloads = {line.split(",")[-1] for line in (tmp_path / "a" / "calibration.csv").read_text().splitlines()[1:]}
    assert payloads == {"0.0", "20.0"}, manifest
    assert SCENES_ENV not in os.environ  # set for the command only
    # The manifest says the world was an edited copy (it did not: the bench audit of 2026-12-24).
    assert manifest["scene_edited"] is True and manifest["world_sha256"] == scene_digest("ar607", root)
    assert main(["simulate", "ar607", "--seed", "3", "--unmodeled", "none", "--out", str(tmp_path / "b")]) == 0
    installed = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert installed["scene_edited"] is False and installed["world_sha256"] != manifest["world_sha256"]


def test_the_ar607_report_says_its_world_was_edited():
    from sim.studies.report import _thesis_column_note, edited_scene_note

    summary = {"scene_edited": True, "world_sha256": "ab" * 32, "unmodeled": "default", "truth": "table"}
    assert edited_scene_note(summary)[0].startswith("**Edited scene**")
    assert "edited scene's" in _thesis_column_note(summary)[0]
    assert not edited_scene_note(summary | {"scene_edited": False})


def test_a_folder_without_the_scene_is_named(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["simulate", "ar607", "--scenes", str(tmp_path / "empty"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--scenes" in err and "no ar607/robot.toml there" in err and len(err.strip().splitlines()) == 1
    assert main(["sweep", "iriss", "--scenes", str(tmp_path / "empty"), "--scheduler", "tcp://h:8786",
                 "--out", str(tmp_path / "s")]) == 2
    assert "local workers only" in capsys.readouterr().err


def test_an_output_inside_the_copied_scene_holds_an_input(tmp_path, capsys):
    root = _copy(tmp_path)
    assert main(["simulate", "ar607", "--scenes", str(root), "--out", str(root / "ar607"), "--force"]) == 2
    assert (root / "ar607" / "world.toml").is_file()


def test_poses_of_the_user_that_cannot_be_measured_are_said(tmp_path, capsys):
    """--poses rows the tracker could not see were folded into the candidates' rejected count, silently
    (the bench audit: 3 of 12 poses dropped)."""
    rows = ["q1,q2,q3,q4,q5,q6,tool",
            "0.5409701530090488,0.42436284697241483,-0.43401302478140846,0.6686462083815558,0.15993274521318573,"
            "1.081143670528615,0",
            "0,0,0,0,0,0,0", "2.9,0,0,0,0,0,0", "-2.9,0.5,0.5,0,1,0,1"]
    (tmp_path / "poses.csv").write_text("\n".join(rows) + "\n")
    capsys.readouterr()
    assert main(["simulate", "ar607", "--poses", str(tmp_path / "poses.csv"), "--scenes", str(_copy(tmp_path)),
                 "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    (said,) = [line for line in err.splitlines() if line.startswith("warning: --poses")]
    manifest = json.loads((tmp_path / "o" / "manifest.json").read_text())
    lost = sum(manifest["rejected"]["calibration"].values())
    assert lost > 0 and f"{lost} measurements of its poses could not be made" in said


def test_a_failed_run_leaves_no_folders_it_made(tmp_path, capsys):
    """--out zz/yy/out with a bad --poses: exit 2, and an empty zz/yy was left behind."""
    (tmp_path / "poses.csv").write_text("q1,q2,q3,q4,q5,q6\nnan,0,0,0,0,0\n")
    out = tmp_path / "zz" / "yy" / "out"
    assert main(["simulate", "ar607", "--poses", str(tmp_path / "poses.csv"), "--out", str(out)]) == 2
    assert not (tmp_path / "zz").exists()


def test_scenario_force_keeps_a_copied_scene_that_lies_in_out(tmp_path, capsys):
    """``scenario --force --scenes OUT/myscenes`` replaced OUT as a whole and deleted the edited scene
    with it, exit 0 (simulate refused the same: the bench audit of 2026-12-24)."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "summary.json").write_text("{}")  # a folder fkcal wrote: --force may replace it
    root = _copy(out)
    shutil.copytree(scenes_dir() / "iriss", root / "iriss")
    for scene in ("ar607", "iriss"):
        code = main(["scenario", scene, "--quick", "--scenes", str(root), "--out", str(out), "--force"])
        err = capsys.readouterr().err
        assert code == 2, err
        assert f"holds the input {root / scene}, which --force would delete" in err and len(err.strip().splitlines()) == 1
        assert (root / scene / "world.toml").is_file() and (root / scene / "robot.toml").is_file()


def test_an_output_inside_the_scenes_folder_is_refused(tmp_path, capsys):
    """simulate --scenes S --out S/ar607/run ran, and its manifest said "scene_edited": true of an unedited
    copy (the digest took in the run's own staging folder); a sweep there could never resume (its rows
    changed world_sha256). An output in the scenes folder in use, or the installed one, is exit 2."""
    root = tmp_path / "copy"
    shutil.copytree(scenes_dir() / "ar607", root / "ar607")
    before = scene_digest("ar607", root)
    for out in (root / "ar607" / "run", scenes_dir() / "ar607" / "run"):
        assert main(["simulate", "ar607", "--scenes", str(root), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert "lies in the scene folder" in err and len(err.strip().splitlines()) == 1
        assert not out.exists()
    assert scene_digest("ar607", root) == before
    assert main(["sweep", "iriss", "--out", str(scenes_dir() / "iriss" / "sw"), "--seeds", "1"]) == 2
    assert "lies in the scene folder" in capsys.readouterr().err
    # Beside the scene folders (a project folder holding a scene copy and its runs): not fingerprinted.
    from sim.studies.output import check_folder_path

    assert check_folder_path(root / "runs" / "sim1") == root / "runs" / "sim1"


def test_a_robot_file_asking_more_than_the_device_reads_is_refused_first(tmp_path, capsys):
    """kind = "T" in the tracker scene's robot.toml: every pose was simulated, then the CSV writer
    ended in an internal error (exit 1; audit I). A P file with a PZ device stays fine."""
    root = _copy(tmp_path)
    robot = root / "ar607" / "robot.toml"
    robot.write_text(robot.read_text().replace('kind = "P"', 'kind = "T"', 1))
    assert main(["simulate", "ar607", "--scenes", str(root), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "robot.toml: measurement.kind 'T'" in err[0] and "reads P only" in err[0]
    assert not (tmp_path / "o").exists()


def test_a_workspace_out_of_reach_fails_fast_and_names_the_keys(tmp_path, capsys):
    """height_m = [5, 6] for an arm reaching 0.7 m: 1,451 inverse-kinematics failures (3-4 minutes)
    before a message that named no key (audit I), then 100 failures (14 s). Now the workspace is
    refused before any pose: its nearest point is beyond the nominal chain's reach bound."""
    import re
    import time

    root = _copy(tmp_path)
    world = root / "ar607" / "world.toml"
    text, n = re.subn(r"height_m = \[[^\]]*\]", "height_m = [5.0, 6.0]", world.read_text(), count=1)
    assert n == 1
    world.write_text(text)
    start = time.perf_counter()
    assert main(["simulate", "ar607", "--scenes", str(root), "--out", str(tmp_path / "o")]) == 2
    assert time.perf_counter() - start < 30  # no inverse kinematics at all (100 failures took 14 s)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "world.toml [experiment]: the workspace (radius_m = [0.35, 0.62], height_m = [5.0, 6.0]) is at least " \
           "5.012 m from the robot's base, out of the reach of its tool" in err[0]
    assert "(at most 1.105 m on the nominal model)" in err[0]
    assert not (tmp_path / "o").exists()


def test_a_cube_out_of_reach_is_refused_before_the_jog(tmp_path, capsys):
    """The IRISS cube 0.5 m from a robot reaching 22 mm: the jog into view silently kept a failed
    solution and the registration gave up on 100 "collision" rejections, naming no key."""
    import re

    root = tmp_path / "myscenes"
    shutil.copytree(scenes_dir() / "iriss", root / "iriss")
    world = root / "iriss" / "world.toml"
    text, n = re.subn(r"cube_center_m = \[[^\]]*\]", "cube_center_m = [0.0, 0.0, 0.5]", world.read_text(), count=1)
    assert n == 1
    world.write_text(text)
    assert main(["simulate", "iriss", "--scenes", str(root), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "the workspace (cube_center_m = [0.0, 0.0, 0.5], cube_size_m = 0.004) is at least 0.4" in err[0]
    assert "(at most 0.022 m on the nominal model)" in err[0]
    assert not (tmp_path / "o").exists()


def test_a_robot_without_the_cartridge_parameters_is_refused_by_the_partial_studies(tmp_path, capsys):
    """An IRISS copy whose joint 4 has no extended DH (no b4, beta4): `sweep --calibration partial`
    wrote rows of nan, "the calibration failed", and exited 0; `scenario iriss` failed after its
    full half with a line naming no file (audit O). Both are now exit 2 before any pose."""
    import re

    root = tmp_path / "myscenes"
    shutil.copytree(scenes_dir() / "iriss", root / "iriss")
    robot = root / "iriss" / "robot.toml"
    text, n = re.subn(r"^b = 0\.0\s*\nbeta = 0\.0\s*\n", "", robot.read_text(), count=1, flags=re.M)
    assert n == 1
    robot.write_text(text)
    world = root / "iriss" / "world.toml"
    text, n = re.subn(r"^(b4|beta4) = .*\n", "", world.read_text(), flags=re.M)
    assert n == 4
    world.write_text(text)
    expected = "robot.toml: the partial calibration (7.2.3) frees d3, a3, alpha3, a4, alpha4, b4, beta4"
    assert main(["sweep", "iriss", "--scenes", str(root), "--out", str(tmp_path / "sw"), "--calibration", "partial",
                 "--design", "random", "--n", "6", "--seeds", "1", "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expected in err[0] and "has no b4, beta4" in err[0], err
    assert not (tmp_path / "sw").exists()
    assert main(["scenario", "iriss", "--scenes", str(root), "--out", str(tmp_path / "sc"), "--quick",
                 "--cmm", "ideal-pz", "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert expected in err[-1] and "has no b4, beta4" in err[-1], err
    assert not (tmp_path / "sc").exists()
    # The full sweep does not need them.
    assert main(["sweep", "iriss", "--scenes", str(root), "--out", str(tmp_path / "full"), "--design", "random",
                 "--n", "6", "--seeds", "1", "--workers", "1", "--n-validation", "5"]) == 0
