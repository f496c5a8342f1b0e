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
    # 1e11 ran silently for minutes (the safety audit of 2026-12-25).
    ("iriss", "experiment", "n_calibration", "100000000000", r"n_calibration = 100000000000 is not plausible"),
    ("ar607", "experiment", "n_validation_configs", "20000", r"n_validation_configs = 20000 is not plausible"),
    ("iriss", "experiment", "cube_size_m", "-0.004", r"cube_size_m must be > 0"),
    ("iriss", "experiment", "phi_th_deg", "95.0", r"phi_th_deg must be in \[0, 90\)"),
    ("iriss", "experiment", "jog_sigma", "[0.1, 0.1]", r"jog_sigma must have one entry per joint \(4\)"),
    ("iriss", "experiment", "n_calibraton", "60", r"unknown key 'n_calibraton' for a cube experiment"),
    ("ar607", "experiment", "radius_m", "[0.62, 0.35]", r"radius_m must be \[low, high\] with 0 <= low < high"),
    ("ar607", "experiment", "sector_deg", "0.0", r"sector_deg must be > 0"),
    ("ar607", "experiment", "kind", '"spiral"', r"kind must be one of tracker-sector, cube, got 'spiral'"),
    ("ar607", "device", "range_sigma_m", "-5e-6", r"device\.range_sigma_m: expected a value >= 0"),
    ("iriss", "device", "sigma_p", "-1e-6", r"device\.sigma_p: expected a value >= 0"),
    # Absurd values the simulation-bench audit found accepted (exit 0, or exit 1 for a negative sigma).
    ("ar607", "device", "acceptance_deg", "400.0", r"device\.acceptance_deg: expected an angle in \(0, 90\] deg, got 400"),
    ("ar607", "device", "acceptance_deg", "-5.0", r"device\.acceptance_deg: expected an angle in \(0, 90\] deg, got -5"),
    ("ar607", "unmodeled", "torque_gain_sigma", "50.0", r"unmodeled\.torque_gain_sigma: 50\.0 is not plausible"),
    ("ar607", "unmodeled", "tool_offset_sigma_m", "-2e-5", r"unmodeled\.tool_offset_sigma_m: -2e-05 is not plausible"),
    ("ar607", "unmodeled", "transmission_harmonic", "[-1e9, 2.0, 2.0, 1.0, 1.0, 1.0]",
     r"unmodeled\.transmission_harmonic: \[-1000000000\.0, .* is not plausible; expected 0 <= x <= 10000"),
    ("ar607", "unmodeled.thesis-like", "transmission_amplitude", "[8e3, 5e-5, 5e-5, 8e-5, 8e-5, 8e-5]",
     r"unmodeled\.thesis-like\.transmission_amplitude: \[8000\.0, .* not plausible"),
    ("ar607", "random_sigma", "angle", "1e9", r"random_sigma\.angle: 1000000000\.0 is not plausible"),
    ("iriss", "random_sigma", "length", "-0.0005", r"random_sigma\.length: -0\.0005 is not plausible; expected 0 <= x"),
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


@pytest.mark.parametrize("old, new, pattern", [
    ("radius = 0.07", "radius = 70.0", r"link\[0\]\.radius: 70\.0 is not plausible; expected 0 <= x <= 1 \[m\]"),
    ("com = [0.0, 0.12, 0.0]", "com = [0.0, 1e7, 0.0]", r"link\[0\]\.com: \[0\.0, 10000000\.0, 0\.0\] is not plausible"),
    ("weights_n = [0.0, 14.0, 28.0]", "weights_n = [0.0, 14.0, 28000.0]", r"payload\.weights_n: .* 0 <= x <= 20000"),
    ("mass = 9.0", "mass = 9000.0", r"link\[0\]\.mass: 9000\.0 is not plausible"),
    ("thermal_rise_k = 3.0", "thermal_rise_k = 3000.0", r"thermal_rise_k: 3000\.0 is not plausible"),
    ("holder_mass_kg = 1.0", "holder_mass_kg = 1000.0", r"holder_mass_kg: 1000\.0 is not plausible"),
])
def test_absurd_link_values_are_named(tmp_path, old, new, pattern):
    """A 70 m capsule and a centre of mass 1e7 m away were simulated (MuJoCo warned of a singular inertia);
    so were a 9 t link and 3000 K, and a 28 kN payload failed as "static equilibrium did not converge"."""
    folder = scene_dir("ar607")
    text = (folder / "world.toml").read_text()
    assert old in text
    path = tmp_path / "world.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(WorldFileError, match=pattern):
        load_world(path, load_robot(folder / "robot.toml"))


@pytest.mark.parametrize("scene, key", [("ar607", "payload"), ("ar607", "random_sigma"), ("iriss", "cartridge"),
                                        ("iriss", "tool_shaft"), ("ar607", "truth")])
def test_a_table_given_as_a_number_is_named(scene, key):
    """"payload = 5" in place of the [payload] table was an internal error (exit 1, a TypeError)."""
    from sim.world.world import world_from_dict

    robot = load_robot(scene_dir(scene) / "robot.toml")
    data = tomllib.loads((scene_dir(scene) / "world.toml").read_text())
    data[key] = 5
    with pytest.raises(WorldFileError, match=rf"^w\.toml: {key}: expected a table"):
        world_from_dict(data, robot, source="w.toml")


@pytest.mark.parametrize("scene, key, value, pattern", [
    ("ar607", "gravity", [0.0, 0.0, -9810.0], r"top level\.gravity: .* not plausible"),
    ("ar607", "truth", {"a2": 2.2}, r"truth\.a2: 2\.2 is not plausible; expected -0\.1 <= x <= 0\.1 \[m\]"),
    ("ar607", "compliance", {"C3": 0.5}, r"compliance\.C3: 0\.5 is not plausible"),
])
def test_top_level_values_no_robot_comes_near_are_named(scene, key, value, pattern):
    from sim.world.world import world_from_dict

    robot = load_robot(scene_dir(scene) / "robot.toml")
    data = tomllib.loads((scene_dir(scene) / "world.toml").read_text())
    data[key] = value if not isinstance(value, dict) else {**data.get(key, {}), **value}
    with pytest.raises(WorldFileError, match=pattern):
        world_from_dict(data, robot, source="w.toml")


def test_oct_scanner_settings_in_a_tracker_scene_are_refused():
    """[unmodeled.thesis-like.oct] in the AR-607 world was accepted and changed nothing."""
    from sim.world.world import world_from_dict

    robot = load_robot(scene_dir("ar607") / "robot.toml")
    data = tomllib.loads((scene_dir("ar607") / "world.toml").read_text())
    data["unmodeled"]["thesis-like"]["oct"] = {"mirror_offset_m": [0.005, -0.005]}
    world = world_from_dict(data, robot, source="w.toml")
    with pytest.raises(WorldFileError, match=r"unmodeled\.thesis-like\.oct: OCT scanner imperfections apply"):
        world.with_preset("thesis-like")


@pytest.mark.parametrize("scene, old, new, pattern", [
    ("ar607", "xyz = [2.6789, 2.0020, -0.4973]", "xyz = [2678.9, 2002.0, -497.3]",
     r"device\.xyz: \[2678\.9, 2002\.0, -497\.3\] is not plausible; expected -100 <= x <= 100 \[m\]"),
    ("iriss", "euler_angles = [0.46059238960130355, -1.5538666330505517, -3.1278045524990383]",
     "euler_angles = [26.39, -89.03, -179.21]", r"device\.euler_angles: .* is not plausible.*\[rad\]"),
    ("ar607", "holder_com = [0.0, 0.0, 0.05]", "holder_com = [0.0, 0.0, 50.0]",
     r"unmodeled\.thesis-like\.holder_com: \[0\.0, 0\.0, 50\.0\] is not plausible"),
    ("ar607", "pos = [-0.275, 0.0, 0.0]", "pos = [-275.0, 0.0, 0.0]",
     r"unmodeled\.thesis-like\.bending\[0\]\.pos: \[-275\.0, 0\.0, 0\.0\] is not plausible"),
    ("iriss", "d3 = -0.00042", "d3 = -0.42", r"cartridge\.exchanged\.d3: -0\.42 is not plausible; expected -0\.1"),
    ("ar607", "radius_m = [0.35, 0.62]", "radius_m = [350, 620]", r"radius_m = \[350\.0, 620\.0\] is not plausible"),
])
def test_a_unit_typo_in_the_world_is_named(tmp_path, scene, old, new, pattern):
    """In mm or degrees these ran (a tracker 3.4 km away, a bending hinge 275 m out: 58 mm residuals) or
    failed as "registration gave up", "outside the field of view", "inverse kinematics", naming no key
    (the bench audit of 2026-12-24)."""
    from sim.world.settings import ExperimentError

    folder = scene_dir(scene)
    text = (folder / "world.toml").read_text()
    assert old in text
    path = tmp_path / "world.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises((WorldFileError, ExperimentError), match=pattern):
        load_world(path, load_robot(folder / "robot.toml"))


def test_a_fine_prismatic_lead_is_plausible(tmp_path):
    """A 0.5 mm-lead joint 3 (harmonic 12566 per m) was refused as implausible against a per-radian bound."""
    folder = scene_dir("iriss")
    text = (folder / "world.toml").read_text()
    assert "6283.185307179586, 1.0]  # per" in text
    from sim.world.world import world_from_dict

    world = world_from_dict(tomllib.loads(text.replace("6283.185307179586, 1.0]  # per", "12566.37, 1.0]  # per", 1)),
                            load_robot(folder / "robot.toml"), source="w.toml")
    assert world.unmodeled.transmission_harmonic[2] == pytest.approx(12566.37)
