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
from scenes import SCENES_ENV, scenes_dir


def _copy(tmp_path):
    root = tmp_path / "myscenes"
    shutil.copytree(scenes_dir() / "ar607", root / "ar607")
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
