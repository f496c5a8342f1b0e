"""Every scene folder has what it must, in the spirit of MuJoCo Menagerie."""

from __future__ import annotations

import re

import pytest

from calib.robot import load_robot
from scenes import SCENES, scene_dir, scenes_dir
from sim.world import load_world

REQUIRED = ("README.md", "robot.toml", "world.toml", "scene.xml")


def test_scenes_are_package_data():
    assert scenes_dir().is_dir()
    assert sorted(p.name for p in scenes_dir().iterdir() if (p / "robot.toml").is_file()) == sorted(SCENES)


@pytest.mark.parametrize("scene", SCENES)
def test_scene_folder_has_every_file_and_the_readme_names_them(scene):
    folder = scene_dir(scene)
    for name in REQUIRED:
        assert (folder / name).is_file(), f"{folder}/{name} is missing"
    readme = (folder / "README.md").read_text()
    for name in REQUIRED[1:]:
        assert f"`{name}`" in readme, f"{scene}/README.md does not describe {name}"
    assert re.search(r"where every number comes from", readme, re.IGNORECASE)


@pytest.mark.parametrize("scene", SCENES)
def test_scene_robot_and_world_load(scene):
    robot = load_robot(scene_dir(scene) / "robot.toml")
    world = load_world(scene_dir(scene) / "world.toml", robot)
    assert world.experiment is not None and len(world.links) == robot.n_joints
    if world.tool_mesh is not None:
        assert (scene_dir(scene) / "assets" / world.tool_mesh).is_file()
