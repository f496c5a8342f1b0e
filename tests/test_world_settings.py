"""world.toml's [experiment] and [device] values: each bad one is one line naming the key."""

from __future__ import annotations

import re
import tomllib

import pytest

from calib.robot import load_robot
from scenes import scene_dir
from sim.world import CubeExperiment, TrackerSectorExperiment, WorldFileError, load_world


def _world_with(tmp_path, scene: str, table: str, key: str, value: str):
    folder = scene_dir(scene)
    text = (folder / "world.toml").read_text()
    lines = text.splitlines()
    start = lines.index(next(line for line in lines if line.startswith(f"[{table}]")))
    for k in range(start + 1, len(lines)):
        if lines[k].startswith("["):
            lines.insert(k, f"{key} = {value}")
            break
        if re.match(rf"{key}\s*=", lines[k]):
            lines[k] = f"{key} = {value}"
            break
    else:
        lines.append(f"{key} = {value}")
    path = tmp_path / "world.toml"
    path.write_text("\n".join(lines) + "\n")
    tomllib.loads(path.read_text())  # still TOML
    return load_robot(folder / "robot.toml"), path


CASES = [
    ("iriss", "experiment", "n_calibration", '"60"', r"n_calibration must be a whole number >= 1, got '60'"),
    ("iriss", "experiment", "n_calibration", "0", r"n_calibration must be a whole number >= 1, got 0"),
    ("iriss", "experiment", "n_validation", "-3", r"n_validation must be a whole number >= 1, got -3"),
    ("iriss", "experiment", "n_calibration", "60.5", r"n_calibration must be a whole number >= 1, got 60\.5"),
    ("iriss", "experiment", "cube_size_m", "-0.004", r"cube_size_m must be > 0"),
    ("iriss", "experiment", "phi_th_deg", "95.0", r"phi_th_deg must be in \[0, 90\)"),
    ("iriss", "experiment", "jog_sigma", "[0.1, 0.1]", r"jog_sigma must have one entry per joint \(4\)"),
    ("iriss", "experiment", "n_calibraton", "60", r"unknown key 'n_calibraton' for a cube experiment"),
    ("ar607", "experiment", "radius_m", "[0.62, 0.35]", r"radius_m must be \[low, high\] with 0 <= low < high"),
    ("ar607", "experiment", "sector_deg", "0.0", r"sector_deg must be > 0"),
    ("ar607", "experiment", "kind", '"spiral"', r"kind must be one of tracker-sector, cube, got 'spiral'"),
    ("ar607", "device", "range_sigma_m", "-5e-6", r"device\.range_sigma_m: expected a value >= 0"),
    ("iriss", "device", "sigma_p", "-1e-6", r"device\.sigma_p: expected a value >= 0"),
]


@pytest.mark.parametrize("scene, table, key, value, pattern", CASES, ids=[f"{c[2]}={c[3]}" for c in CASES])
def test_bad_world_values_are_named(tmp_path, scene, table, key, value, pattern):
    robot, path = _world_with(tmp_path, scene, table, key, value)
    with pytest.raises(WorldFileError) as info:
        load_world(path, robot)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(str(path)), msg
    assert re.search(pattern, msg), msg


def test_scene_experiments_are_typed():
    for scene, cls in (("ar607", TrackerSectorExperiment), ("iriss", CubeExperiment)):
        robot = load_robot(scene_dir(scene) / "robot.toml")
        assert isinstance(load_world(scene_dir(scene) / "world.toml", robot).experiment, cls)
