"""OCT scanner imperfections (issue 12, sim/devices/oct_scan.py): each effect on a constructed
target against its predicted image, the ideal raster unchanged, and the settings' errors.

The targets are tilted plates: with the same seed and no jitter, an ideal and a distorted
render draw the same speckle and noise, so the difference of the extracted surface depths
is the geometric displacement alone and is checked against the formula to ~1 um.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from calib.oct.surface import extract_surface
from calib.robot import load_robot
from scenes import scene_dir
from sim.devices.oct import OCTDevice
from sim.devices.oct_render import OCTSettings, render_volume, tool_pose
from sim.devices.oct_scan import ScanImperfections, ScanSettingsError
from sim.devices.oct_tool import IA_TIP, ia_tip_mesh
from sim.studies.simulate import SimulateOptions, load_scene
from sim.world import WorldFileError, load_world

Z_FOCUS = 0.008
PLATE = OCTSettings(shape=(8, 64, 512), field_m=(3e-3, 3e-3), depth_m=4e-3, center_m=(0.0, 0.0, Z_FOCUS))
# sha256 of the fixed-seed render below, computed at 2dbf40c (before the scanner model existed)
IDEAL_HASH = "600f7f433e20d8e20698af686f5acca7bc7f06610de5b546622f60429a7a9a6c"


def _plate(slope: float, along: int, z_m: float) -> tuple[trimesh.Trimesh, np.ndarray]:
    """A 8 x 8 x 0.5 mm plate whose top face rises by ``slope`` per metre along x (0) or y (1)."""
    mesh = trimesh.creation.box(extents=(8e-3, 8e-3, 0.5e-3))
    angle = math.atan(slope)
    axis = [0.0, -1.0, 0.0] if along == 0 else [1.0, 0.0, 0.0]
    T = trimesh.transformations.rotation_matrix(angle, axis)
    T[:3, 3] = [0.0, 0.0, z_m + 0.25e-3]  # top face through (0, 0, z_m)
    return mesh, T


def _depths(settings: OCTSettings, mesh, T, seed: int = 3) -> dict[tuple[int, int], tuple[float, np.ndarray]]:
    """Extracted surface depth per A-line (i, j) -> (z [m], nominal (x, y) [m])."""
    vol = render_volume(mesh, T, settings, np.random.default_rng(seed))
    cloud = extract_surface(vol)
    return {(int(i), int(j)): (p[2], p[:2]) for (i, j, _), p in zip(cloud.index, cloud.points_m, strict=True)}


def _differences(scan: ScanImperfections, slope: float, along: int, z_m: float):
    mesh, T = _plate(slope, along, z_m)
    ideal = _depths(PLATE, mesh, T)
    real = _depths(replace(PLATE, scan=scan), mesh, T)
    keys = sorted(set(ideal) & set(real))
    assert len(keys) > 0.9 * PLATE.shape[0] * PLATE.shape[1]  # the plate fills the field
    uv = np.array([ideal[k][1] for k in keys])
    z_ideal = np.array([ideal[k][0] for k in keys])
    z_real = np.array([real[k][0] for k in keys])
    return keys, uv, z_ideal, z_real


def _assert_shift(measured: np.ndarray, predicted: np.ndarray) -> None:
    """The measured depth shifts follow the predicted ones (both (n,) [m]).

    Speckle and noise are common to the two renders; what differs is where the sampled
    PSF falls within its 7.8 um sample, so the parabolic peak refinement errs by a
    fraction of a sample (median well below 0.5 um), with a few A-lines, where a
    neighbour's speckle tips the peak, off by several um: a robust gain and a median.
    """
    gain = np.sum(measured * predicted) / np.sum(predicted**2)
    assert gain == pytest.approx(1.0, abs=0.06)
    assert np.median(np.abs(measured - predicted)) < 0.5e-6


def test_ideal_raster_renders_byte_identical_to_before():
    s = OCTSettings(shape=(64, 64, 256), field_m=(3e-3, 3e-3), depth_m=3e-3, center_m=(0.0, 0.0, Z_FOCUS))
    T = tool_pose(s.center_m, math.radians(60), math.radians(30))
    for settings in (s, replace(s, scan=ScanImperfections(focal_length_m=0.1))):  # ideal whatever the lens
        v = render_volume(ia_tip_mesh(IA_TIP), T, settings, np.random.default_rng(7))
        assert hashlib.sha256(v.volume.tobytes()).hexdigest() == IDEAL_HASH


def test_scan_nonlinearity_displaces_a_tilted_plate_by_the_cubic():
    # beam at u (1 + k (u/h)^2): a plate z = z0 + a x is seen deeper by a k u^3 / h^2
    k, h = 0.02, PLATE.field_m[1] / 2
    _, uv, z_ideal, z_real = _differences(ScanImperfections(distortion=(k, 0.0)), 0.3, 0, Z_FOCUS)
    a = np.polyfit(uv[:, 0], z_ideal, 1)[0]
    predicted = a * k * uv[:, 0] ** 3 / h**2  # up to 9 um at the edge
    assert abs(a - 0.3) < 0.01
    assert np.max(np.abs(predicted)) > 7e-6
    _assert_shift(z_real - z_ideal, predicted)


def test_fan_distortion_bends_and_scales_with_depth_as_newtons_equation():
    # mirror d before the front focal point: pivot image L = f^2 / d beyond the focal plane
    f, d = 0.054, 0.02
    L = f**2 / d
    z_plate = Z_FOCUS + 1e-3  # 1 mm below the focal plane: lateral scale 1 + 1 mm / L
    _, uv, z_ideal, z_real = _differences(ScanImperfections(f, (d, 0.0)), 0.3, 0, z_plate)
    a, z0 = np.polyfit(uv[:, 0], z_ideal, 1)
    u = uv[:, 0]
    s = u / L  # beam slope
    z_hit = (z0 + a * u - a * s * Z_FOCUS) / (1 - a * s)  # beam x = u + s (z - z_f) meets z = z0 + a x
    imaged = Z_FOCUS + u**2 / (2 * L) + (z_hit - Z_FOCUS) * np.sqrt(1 + s**2)
    shift = imaged - (z0 + a * u)
    assert np.max(np.abs(shift)) > 8e-6  # bend ~8 um at the edge, scale ~3 um
    _assert_shift(z_real - z_ideal, shift)


def test_bscan_jitter_moves_whole_bscans_by_the_galvo_repeatability():
    # a plate rising along y shows the y jitter of each B-scan as a depth offset a * e_y
    sigma, a = 10e-6, 0.3
    s = replace(PLATE, shape=(48, 32, 512))
    mesh, T = _plate(a, 1, Z_FOCUS)
    ideal = _depths(s, mesh, T)
    real = _depths(replace(s, scan=ScanImperfections(bscan_jitter_m=sigma)), mesh, T)
    # the jitter draw shifts the random stream, so the two renders' noise differs: the
    # median over a B-scan's 32 A-lines is its offset to ~0.2 um, far below a sigma = 3 um
    per_bscan = [np.median([real[k][0] - ideal[k][0] for k in ideal if k[0] == i and k in real])
                 for i in range(s.shape[0])]
    # the std of 48 Gaussian offsets is within 3 x 1/sqrt(2 * 47) = 31 % of sigma (3 sigma)
    assert np.std(per_bscan, ddof=1) == pytest.approx(a * sigma, rel=0.31)


def test_thesis_like_preset_gives_the_oct_its_scanner_and_default_stays_ideal():
    _, world = load_scene(SimulateOptions("iriss", cmm="oct", unmodeled="thesis-like"))
    assert isinstance(world.device, OCTDevice)
    scan = world.device.settings.scan
    assert scan == world.unmodeled.oct_scan and not scan.ideal
    assert scan.focal_length_m == 0.054 and scan.mirror_offset_m == (0.005, -0.005)
    for unmodeled in ("default", "none"):
        _, world = load_scene(SimulateOptions("iriss", cmm="oct", unmodeled=unmodeled))
        assert world.device.settings.scan.ideal and world.unmodeled.oct_scan is None


@pytest.mark.parametrize("text, pattern", [
    ("jitter = 1e-6", r"unmodeled\.thesis-like\.oct: unknown key 'jitter'"),
    ("bscan_jitter_m = -1e-6", r"bscan_jitter_m = -1e-06 must be >= 0"),
    ("distortion = [0.001]", r"oct\.distortion: expected a list of two numbers"),
    ("focal_length_m = 0.0", r"focal_length_m = 0.0 must be positive"),
    ('mirror_offset_m = "5 mm"', r"oct\.mirror_offset_m: expected a list of two numbers, got '5 mm'"),
], ids=["unknown-key", "negative-jitter", "short-pair", "zero-focal", "string"])
def test_bad_oct_settings_are_a_one_line_error(tmp_path, text, pattern):
    world_toml = (scene_dir("iriss") / "world.toml").read_text()
    start = world_toml.index("[unmodeled.thesis-like.oct]")
    end = world_toml.index("[random_sigma]")
    path = tmp_path / "world.toml"
    path.write_text(world_toml[:start] + f"[unmodeled.thesis-like.oct]\n{text}\n\n" + world_toml[end:])
    with pytest.raises(WorldFileError, match=pattern) as info:
        load_world(path, load_robot(scene_dir("iriss") / "robot.toml"))
    assert "\n" not in str(info.value)
    with pytest.raises(ScanSettingsError):
        ScanImperfections(bscan_jitter_m=math.nan)
