"""Never lose a user's data: outputs never replace inputs, links or special files."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from calib.bench import bench_problem
from calib.data import measurements_to_csv
from calib.io import atomic_write_text, write_json
from calib.robot import robot_to_toml
from fkcal.cli import main


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    robot, data, _ = bench_problem(0)
    d = tmp_path_factory.mktemp("outputs")
    (d / "robot.toml").write_text(robot_to_toml(robot))
    (d / "cal.csv").write_text(measurements_to_csv(data.subset(np.arange(120)), robot))
    return d


@pytest.mark.parametrize("which", ["robot.toml", "cal.csv"])
def test_output_naming_an_input_is_refused(files, tmp_path, capsys, which):
    before = (files / which).read_bytes()
    link = tmp_path / "alias"
    link.symlink_to(files / which)  # the same file under another name
    for target in (files / which, link):
        code = main(["calibrate", "--robot", str(files / "robot.toml"), "--data", str(files / "cal.csv"),
                     "--out", str(target)])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and "is the input" in err[0], err
        assert (files / which).read_bytes() == before


def test_identifiability_json_naming_its_data_is_refused(files, capsys):
    before = (files / "cal.csv").read_bytes()
    assert main(["identifiability", "--robot", str(files / "robot.toml"), "--data", str(files / "cal.csv"),
                 "--json", str(files / "cal.csv")]) == 2
    assert "is the input" in capsys.readouterr().err
    assert (files / "cal.csv").read_bytes() == before


def test_dash_writes_the_json_to_stdout_and_the_text_to_stderr(files, capsys):
    assert main(["calibrate", "--robot", str(files / "robot.toml"), "--data", str(files / "cal.csv"),
                 "--out", "-"]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert result["format"] == "fkcal.result/1" and result["converged"] is True
    assert "free parameters" in captured.err
    assert not os.path.exists("-")


def test_a_symlink_is_written_through_not_replaced(tmp_path):
    target = tmp_path / "real.json"
    target.write_text("old\n")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    atomic_write_text(link, "new\n")
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert target.read_text() == "new\n"


def test_special_files_are_written_in_place(tmp_path):
    atomic_write_text("/dev/null", "discarded\n")
    assert os.path.exists("/dev/null") and not os.path.isfile("/dev/null")  # still the device
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    r = os.open(fifo, os.O_RDONLY | os.O_NONBLOCK)
    try:
        write_json(fifo, "test", {"a": 1})
        data = os.read(r, 1000)
    finally:
        os.close(r)
    assert json.loads(data) == {"format": "fkcal.test/1", "a": 1}
    assert fifo.is_fifo()


def test_json_documents_say_what_they_are_and_have_no_nan(tmp_path):
    path = write_json(tmp_path / "x.json", "result", {"std": {"d1": float("inf"), "a1": 1e-3}, "v": float("nan")})
    text = path.read_text()
    doc = json.loads(text)
    assert list(doc)[0] == "format" and doc["format"] == "fkcal.result/1"
    assert doc["std"] == {"d1": None, "a1": 1e-3} and doc["v"] is None
    assert "NaN" not in text and "Infinity" not in text


def test_simulate_refuses_a_non_empty_folder(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    assert main(["simulate", "ar607", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not empty; use --force" in err[0]
    assert (out / "notes.txt").read_text() == "mine\n"


def test_a_dash_output_is_not_announced_as_a_file(files, tmp_path, capsys):
    """``--out -`` / ``--json -`` print the JSON on stdout and never say "wrote -" on the console."""
    robot, data = str(files / "robot.toml"), str(files / "cal.csv")
    model = tmp_path / "calibrated.toml"
    result = tmp_path / "result.json"
    assert main(["calibrate", "--robot", robot, "--data", data, "--out", str(result)]) == 0
    assert main(["export", str(result), "--robot", robot, "--format", "toml", "--out", str(model)]) == 0
    capsys.readouterr()
    for argv in (["calibrate", "--robot", robot, "--data", data, "--out", "-"],
                 ["identifiability", "--robot", robot, "--data", data, "--json", "-"],
                 ["validate", "--model", str(model), "--data", data, "--out", "-"]):
        assert main(argv) == 0, argv
        captured = capsys.readouterr()
        assert json.loads(captured.out)["format"].startswith("fkcal."), argv
        assert "wrote" not in captured.err + captured.out.splitlines()[-1], (argv, captured.err)


def _without_wall_times(doc: dict) -> dict:
    doc = {k: v for k, v in doc.items() if k not in ("time_s", "jacobian_time_s")}
    doc["history"] = [{k: v for k, v in h.items() if k != "time_s"} for h in doc["history"]]
    return doc


def test_the_same_seed_gives_the_same_result_but_for_the_wall_times(files, tmp_path, capsys):
    """README "Reproducibility": with a bootstrap and folds drawn from --seed, two runs differ
    only in the documented wall-time keys; another seed draws other resamples."""
    texts = []
    for name, s in (("a", 5), ("b", 5), ("c", 6)):
        out = tmp_path / f"{name}.json"
        assert main(["calibrate", "--robot", str(files / "robot.toml"), "--data", str(files / "cal.csv"),
                     "--bootstrap", "8", "--cv", "3", "--seed", str(s), "--out", str(out)]) == 0
        texts.append(out.read_text())
    capsys.readouterr()
    a, b, c = (_without_wall_times(json.loads(t)) for t in texts)
    assert json.dumps(a) == json.dumps(b)
    assert a["std_bootstrap"] != c["std_bootstrap"] and a["params"] == c["params"]


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="Linux /proc: a folder no file can be created in")
def test_an_output_that_cannot_be_created_is_refused_before_any_work(files, tmp_path, capsys):
    robot, data = str(files / "robot.toml"), str(files / "cal.csv")
    assert main(["calibrate", "--robot", robot, "--data", data, "--out", "/proc/fkcal-result.json"]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fkcal: error: --out /proc/fkcal-result.json: cannot create a file in /proc")
    assert captured.out == ""  # refused before the calibration (it prints its table first)
    # what can be written still is: a device in place, a new folder's file, no probe left behind
    assert main(["calibrate", "--robot", robot, "--data", data, "--out", "/dev/null"]) == 0
    out = tmp_path / "new" / "deeper" / "result.json"
    assert main(["calibrate", "--robot", robot, "--data", data, "--out", str(out)]) == 0
    assert json.loads(out.read_text())["format"] == "fkcal.result/1"
    assert sorted(p.name for p in out.parent.iterdir()) == ["result.json"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".fkcal-probe")]


def test_a_hard_link_of_an_input_is_the_input(files, tmp_path, capsys):
    """Paths were compared, not files: --out at a hard link of the data replaced the data (the
    determinism audit), and two outputs hard-linked to each other were both written."""
    hard = tmp_path / "hard.csv"
    os.link(files / "cal.csv", hard)
    before = (files / "cal.csv").read_bytes()
    for data, out in ((files / "cal.csv", hard), (hard, files / "cal.csv")):
        code = main(["calibrate", "--robot", str(files / "robot.toml"), "--data", str(data), "--out", str(out)])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and "is the input" in err[0], err
    assert (files / "cal.csv").read_bytes() == before and os.stat(hard).st_nlink == 2
    from fkcal.cli.common import UsageError, check_outputs

    (tmp_path / "a.json").write_text("{}")
    os.link(tmp_path / "a.json", tmp_path / "b.json")
    with pytest.raises(UsageError, match="--out writes there too"):
        check_outputs({"--out": str(tmp_path / "a.json"), "--json": str(tmp_path / "b.json")}, [])


def test_design_refuses_to_write_over_its_collision_scene_or_meshes(tmp_path, capsys):
    """The [collision] scene and the meshes it loads are inputs of design (the determinism
    audit: --out scene.xml replaced the scene with the poses CSV)."""
    import shutil
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    scene = tmp_path / "iriss"
    shutil.copytree(root / "scenes/iriss", scene)
    (scene / "dcol.toml").write_text((scene / "design.toml").read_text() + '\n[collision]\nscene = "scene.xml"\n')
    mesh = scene / "assets" / "ia_tip.stl"  # scene.xml: meshdir="assets", file="ia_tip.stl"
    for target in (scene / "scene.xml", mesh):
        before = target.read_bytes()
        code = main(["design", "--robot", str(scene / "robot.toml"), "--constraints", str(scene / "dcol.toml"),
                     "--ct", "0,0,0,0,0,0", "--n", "8", "--pool-size", "50", "--out", str(target)])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and "is the input" in err[0], err
        assert target.read_bytes() == before


def test_an_empty_output_name_says_so(files, capsys):
    """--out "" said ': is a folder' (the current folder)."""
    code = main(["calibrate", "--robot", str(files / "robot.toml"), "--data", str(files / "cal.csv"), "--out", ""])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "--out: empty; expected a file name" in err[0], err


def test_an_immutable_output_is_refused_before_any_work(files, tmp_path, capsys):
    """chattr +i: the work was done, then the write failed (the determinism audit)."""
    import shutil
    import subprocess

    target = tmp_path / "imm.json"
    target.write_text("{}")
    chattr = shutil.which("chattr")
    if chattr is None or subprocess.run([chattr, "+i", str(target)], capture_output=True).returncode != 0:
        pytest.skip("chattr +i is not available here (needs root and a file system that supports it)")
    try:
        code = main(["calibrate", "--robot", str(files / "robot.toml"), "--data", str(files / "cal.csv"),
                     "--out", str(target)])
        captured = capsys.readouterr()
        assert code == 2 and "cannot be replaced" in captured.err
        assert "iterations" not in captured.out  # refused before the calibration ran
    finally:
        subprocess.run([chattr, "-i", str(target)], capture_output=True)


def test_a_dotdot_after_a_missing_folder_is_refused(files, tmp_path, capsys, monkeypatch):
    """--out ny/../r.json wrote r.json and left an empty folder ny behind (mkdir of the parents made it)."""
    monkeypatch.chdir(tmp_path)
    robot, data = files / "robot.toml", files / "cal.csv"
    assert main(["calibrate", "--robot", str(robot), "--data", str(data), "--out", "ny/../r.json"]) == 2
    assert "ny/.. is no folder: ny does not exist" in capsys.readouterr().err
    assert not (tmp_path / "ny").exists() and not (tmp_path / "r.json").exists()
    (tmp_path / "ny").mkdir()
    assert main(["calibrate", "--robot", str(robot), "--data", str(data), "--out", "ny/../r.json"]) == 0
    assert (tmp_path / "r.json").is_file()
    from calib.io import parent_in_the_way

    (tmp_path / "afile").write_text("")
    os.symlink(tmp_path / "nothing", tmp_path / "dangling")
    assert parent_in_the_way("afile/../r.json") == "afile is a file, not a folder"
    assert "dangling is a symbolic link to" in parent_in_the_way("dangling/../r.json")
    assert parent_in_the_way("nx/sub/../../r.json") == "nx/sub/.. is no folder: nx does not exist"


def test_a_name_too_long_for_the_writer_s_temporary_file_is_refused_before_the_work(files, tmp_path, capsys):
    """A 250-byte name the file system takes: the atomic writer's temporary name is 14 bytes longer,
    and the calibration ran to its end before "File name too long" (the file-contracts audit)."""
    name = str(tmp_path / ("a" * 245 + ".json"))
    (tmp_path / ("a" * 245 + ".json")).touch()  # a legal name
    (tmp_path / ("a" * 245 + ".json")).unlink()
    code = main(["calibrate", "--robot", str(files / "robot.toml"), "--data", str(files / "cal.csv"), "--out", name])
    out, err = capsys.readouterr()
    assert code == 2 and out == "", out  # refused before any work: nothing printed of a calibration
    assert err.count("\n") == 1 and "the name is too long to be written" in err, err
    assert list(tmp_path.iterdir()) == []


def test_a_ctrl_c_that_an_extension_turned_into_an_import_error_is_an_interrupt(monkeypatch, capsys):
    """mujoco's pybind11 modules turn a Ctrl-C during their import into ImportError("initialization
    failed") from KeyboardInterrupt: that was "internal error", exit 1 (the file-contracts audit)."""
    import fkcal.cli.bench as bench

    def interrupted_import(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as err:
            raise ImportError("initialization failed") from err

    monkeypatch.setattr(bench, "cmd_bench", interrupted_import)
    assert main(["bench", "--repeats", "1"]) == 130
    assert capsys.readouterr().err.strip() == "fkcal: interrupted"
