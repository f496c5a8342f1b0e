"""The synthetic OCT (sim/devices/oct_render.py) and the I/A tip meshes (sim/devices/oct_tool.py)."""

from __future__ import annotations

import math
import tracemalloc
from dataclasses import replace

import cv2
import numpy as np
import pytest
import trimesh

from calib.oct import OCTVolume, VolumeError, save_volume
from calib.oct.volume import DEFAULT_AXES as AXES
from sim.devices.oct_render import OCTSettings, OCTSimError, bscan_png, gray_level, render_volume, tool_pose
from sim.devices.oct_tool import IA_TIP, TIPS, IATip, ToolGeometryError, ia_tip_mesh, load_tip

CENTER = (0.0, 0.0, 0.008)
# small rasters at the device's depth sampling (5.86 um) and near its lateral pitch
SURFACE = OCTSettings(shape=(64, 96, 512), field_m=(1.25e-3, 2.4e-3), depth_m=3e-3, center_m=CENTER)
SMALL = OCTSettings(shape=(96, 96, 512), field_m=(3e-3, 3e-3), depth_m=3e-3, center_m=CENTER)
SMALL_DEEP = replace(SMALL, shape=(96, 96, 1024), depth_m=6e-3)  # the default depth
TINY = replace(SMALL, shape=(24, 32, 256))  # for file formats


@pytest.fixture(scope="module")
def tip_mesh() -> trimesh.Trimesh:
    return ia_tip_mesh(IA_TIP)


def _grid(s: OCTSettings) -> tuple[np.ndarray, np.ndarray]:
    """x of the A-lines and y of the B-scans in {m}."""
    o, d = s.origin_m, s.spacing_m
    return o[0] + np.arange(s.shape[1]) * d[1], o[1] + np.arange(s.shape[0]) * d[0]


def _flat_tool() -> tuple[np.ndarray, np.ndarray]:
    """A tool lying across the field along +x (phi = 90 deg), port facing away from the lens."""
    tip = np.array([1.0e-3, 0.0, CENTER[2]])
    return tip, tool_pose(tip, math.pi / 2, roll_rad=math.pi)


# --- meshes -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(TIPS))
def test_committed_mesh_is_closed_and_matches_generator(name):
    tip = TIPS[name]
    mesh = load_tip(name)
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    built = ia_tip_mesh(tip)
    assert len(mesh.faces) == len(built.faces)
    # STL stores float32: relative 1e-7 of the 10 mm extent
    assert np.allclose(mesh.bounds, built.bounds, atol=1e-9)
    assert mesh.volume == pytest.approx(built.volume, rel=1e-6)
    # the metal: a thin-walled tube, so about pi (R^2 - Ri^2) per metre of shaft
    R, Ri = tip.radius_m, tip.inner_diameter_m / 2
    assert mesh.volume == pytest.approx(math.pi * (R**2 - Ri**2) * tip.shaft_length_m, rel=0.05)


@pytest.mark.parametrize("name", sorted(TIPS))
def test_mesh_diameter_tip_and_port_recess(name):
    tip = TIPS[name]
    mesh = load_tip(name)
    R, Ri = tip.radius_m, tip.inner_diameter_m / 2
    assert mesh.bounds[1, 2] == pytest.approx(0.0, abs=1e-9)  # apex at the origin
    assert mesh.bounds[0, 2] == pytest.approx(-tip.shaft_length_m, abs=1e-9)  # shaft along -z
    # rays from far out towards the axis, at a plain part of the shaft: hits at radius R
    z = -3e-3
    ang = np.linspace(0, 2 * math.pi, 12, endpoint=False)
    dirs = np.column_stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)])
    _, ray, loc = mesh.ray.intersects_id(-5e-3 * dirs + [0, 0, z], dirs, multiple_hits=False, return_locations=True)
    assert len(ray) == len(ang)
    np.testing.assert_allclose(np.hypot(loc[:, 0], loc[:, 1]), R, rtol=2e-3)  # facets: R cos(pi/n)
    # a ray into the port passes the wall and the lumen and meets the lumen's far side
    u = np.array([math.cos(tip.port_azimuth_rad), math.sin(tip.port_azimuth_rad), 0.0])
    o = 5e-3 * u + [0, 0, -tip.port_offset_m]
    _, _, loc = mesh.ray.intersects_id(o[None], -u[None], multiple_hits=False, return_locations=True)
    assert loc[0] @ u == pytest.approx(-Ri, rel=2e-3)
    # ... while a ray just beside the port meets the outer skin
    o_shaft = 5e-3 * u + [0, 0, -tip.port_offset_m - tip.port_diameter_m]
    _, _, loc = mesh.ray.intersects_id(o_shaft[None], -u[None], multiple_hits=False, return_locations=True)
    assert loc[0] @ u == pytest.approx(R, rel=2e-3)


def test_exchanged_tip_differs():
    a, b = TIPS["ia_tip"], TIPS["ia_tip_exchanged"]
    assert a.outer_diameter_m != b.outer_diameter_m and a.port_offset_m != b.port_offset_m


def test_impossible_tip_is_rejected():
    with pytest.raises(ToolGeometryError, match="port diameter"):
        ia_tip_mesh(IATip("bad", 0.9e-3, 0.7e-3, 0.45e-3, port_diameter_m=0.8e-3, port_offset_m=1.5e-3))


# --- rendering --------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(TIPS))
def test_brightest_sample_is_on_the_cylinder_top(name):
    s = SURFACE
    geometry = TIPS[name]
    tip, T = _flat_tool()
    v = render_volume(load_tip(name), T, s, np.random.default_rng(3))
    x, y = _grid(s)
    R = geometry.radius_m
    # the top of the shaft (|y| <= 0.3 R: slope <= 0.31), away from the closed end
    rows = np.abs(y) <= 0.3 * R
    cols = x <= tip[0] - geometry.cap_length_m - 0.05e-3
    sub = v.volume[np.ix_(rows, cols)]
    z_top = tip[2] - np.sqrt(R**2 - y[rows] ** 2)  # analytic cylinder top
    z = s.origin_m[2] + sub.argmax(axis=2) * s.spacing_m[2]
    err = (z - z_top[:, None]) / s.spacing_m[2]  # [depth samples]
    assert sub.shape[0] * sub.shape[1] > 500
    # sampling alone puts the brightest sample within half a sample; speckle of the
    # neighbouring A-lines under the 25 um beam (surface up to ~1 sample deeper there)
    # moves a few percent of the peaks by one more
    assert np.mean(np.abs(err) <= 1.0) >= 0.9
    assert np.max(np.abs(err)) <= 3.0
    # no bias: quantization and speckle are symmetric to within ~0.1 sample here, while a
    # misplaced origin or PSF would shift every line
    assert abs(err.mean()) <= 0.25
    # and the surface is bright: over 30 dB above the noise for 90 % of the lines (the
    # peak is 45 dB; Rayleigh speckle is below -15 dB of its mean 3 % of the time)
    assert np.mean(sub.max(axis=2) >= gray_level(30, s)) >= 0.9


def test_beside_the_shaft_is_noise_only(tip_mesh):
    s = SURFACE
    tip, T = _flat_tool()
    v = render_volume(tip_mesh, T, s, np.random.default_rng(4))
    x, y = _grid(s)
    # 3 sigma of the lateral PSF (25 um FWHM) beyond the silhouette: no light from the tool;
    # detection noise alone exceeds 20 dB with probability exp(-100)
    rows = np.abs(y) >= IA_TIP.radius_m + 3 * 25e-6 / 2.355
    assert rows.any()
    assert v.volume[rows].max() < gray_level(20, s)


def test_metal_shadows_everything_below_its_surface(tip_mesh):
    s = SURFACE
    tip, T = _flat_tool()
    plate_top = tip[2] + 0.6e-3  # 0.15 mm below the shaft
    plate = trimesh.creation.box(extents=(6e-3, 6e-3, 0.2e-3))
    plate.apply_translation([0, 0, plate_top + 0.1e-3])
    v = render_volume(tip_mesh, T, s, np.random.default_rng(5), background=plate)
    x, y = _grid(s)
    k_plate = round((plate_top - s.origin_m[2]) / s.spacing_m[2])
    near = slice(k_plate - 10, k_plate + 11)
    R = IA_TIP.radius_m
    shaft = x <= tip[0] - IA_TIP.cap_length_m
    beside = np.abs(y) >= R + 0.05e-3
    under = np.abs(y) <= 0.8 * R
    # beside the tool the plate faces the beam: bright (45 dB peak; see the test above)
    assert np.mean(v.volume[np.ix_(beside, shaft)][..., near].max(axis=2) >= gray_level(30, s)) >= 0.9
    # under the shaft (top at least 0.6 R = 46 samples above the axis, past the PSF):
    # nothing from the axis down, neither the lumen, the lower wall nor the plate
    k_axis = round((tip[2] - s.origin_m[2]) / s.spacing_m[2])
    below = v.volume[np.ix_(under, shaft)][..., k_axis:]
    assert below.max() < gray_level(20, s)


def _footprint(mesh: trimesh.Trimesh, T: np.ndarray, s: OCTSettings) -> np.ndarray:
    """(n_b, n_a) bool: A-lines whose first hit on the tool lies inside the imaged depth."""
    x, y = _grid(s)
    X, Y = np.meshgrid(x, y)
    posed = mesh.copy()
    posed.apply_transform(T)
    o = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
    _, ray, loc = posed.ray.intersects_id(o, np.tile([0.0, 0.0, 1.0], (X.size, 1)), multiple_hits=False,
                                          return_locations=True)
    z = np.full(X.size, np.inf)
    z[ray] = loc[:, 2]
    return ((z >= s.origin_m[2]) & (z <= s.origin_m[2] + s.depth_m)).reshape(X.shape)


def test_near_lens_axis_scans_are_sparse_because_of_incidence(tip_mesh):
    """Thesis Figure 7.6: phi = 15 deg gives a sparse point cloud, phi = 80 deg a dense one.

    At phi = 15 deg every shaft normal is at least 75 deg from the beam: the specular lobe
    (15 deg wide) gives exp(-(75/15)^2 / 2) = -54 dB, the diffuse part 30 dB + 10 lg cos 75
    = 24 dB, spread in depth over tan 75 x pitch (~5 x the PSF, -7 dB) and shared with
    the neighbouring A-lines (-2.7 dB): a mean peak below ~15 dB, so a 20 dB threshold is
    passed with speckle probability < exp(-3) = 0.05 per A-line of the footprint. At
    phi = 80 deg the shaft top is within 30 deg of normal over half its width (>= 33 dB,
    passed with probability > 0.95).
    """
    s = SMALL_DEEP
    threshold = gray_level(20, s)

    def density(settings: OCTSettings, phi_deg: float) -> tuple[int, float]:
        T = tool_pose(CENTER, math.radians(phi_deg))
        v = render_volume(tip_mesh, T, settings, np.random.default_rng(6))
        bright = v.volume.max(axis=2) >= threshold  # first-return points above threshold
        foot = _footprint(tip_mesh, T, settings)
        return int(bright.sum()), float(bright[foot].mean())

    (n80, d80), (n15, d15) = density(s, 80.0), density(s, 15.0)
    assert n80 > 500
    assert d80 > 0.5 and d15 < 0.1
    assert n15 < 0.1 * n80  # much sparser: density (< 0.1 / 0.5) times a footprint no larger
    # the cause is the incidence angle: a (unphysical) surface returning the same power at
    # every angle shows the near-axis tool as densely as the tilted one
    flat = replace(s, specular_width_rad=100.0, diffuse_exponent=0.0)
    assert density(flat, 15.0)[1] > 0.8 and density(flat, 80.0)[1] > 0.8


def test_same_seed_same_volume(tip_mesh):
    T = tool_pose(CENTER, math.radians(67))
    a = render_volume(tip_mesh, T, SMALL, np.random.default_rng(11))
    b = render_volume(tip_mesh, T, SMALL, np.random.default_rng(11))
    c = render_volume(tip_mesh, T, SMALL, np.random.default_rng(12))
    np.testing.assert_array_equal(a.volume, b.volume)
    assert not np.array_equal(a.volume, c.volume)


def test_output_layout_dtype_and_geometry(tip_mesh):
    s = SMALL
    v = render_volume(tip_mesh, tool_pose(CENTER, math.radians(67)), s, np.random.default_rng(0))
    assert v.volume.dtype == np.uint8 and v.volume.shape == s.shape and v.volume.flags.c_contiguous
    assert isinstance(v, OCTVolume)  # the one volume type (calib.oct)
    arrays = {"volume": v.volume, "spacing_m": v.spacing_m, "origin_m": v.origin_m, "axes": v.axes}
    assert arrays["spacing_m"].dtype == np.float64 and arrays["spacing_m"].shape == (3,)
    assert arrays["origin_m"].dtype == np.float64 and arrays["origin_m"].shape == (3,)
    assert arrays["axes"].dtype == np.int64 and tuple(arrays["axes"]) == AXES
    # the raster is centred on center_m and spans field_m x depth_m
    corners = v.to_m(np.array([[0, 0, 0], np.array(s.shape) - 1]))
    np.testing.assert_allclose(corners.mean(axis=0), CENTER, atol=1e-12)
    extent = np.array([s.field_m[1], s.field_m[0], s.depth_m])  # x, y, z
    n_xyz = np.array(s.shape)[[1, 0, 2]]
    np.testing.assert_allclose(corners[1] - corners[0], extent * (1 - 1 / n_xyz))  # first to last sample centre


def test_full_size_volume_fits_64_mib(tip_mesh):
    s = OCTSettings()
    assert s.shape == (256, 256, 1024) and s.volume_nbytes <= 64 * 2**20
    T = tool_pose(s.center_m, math.radians(90))  # the largest footprint: most computed samples
    tracemalloc.start()
    try:
        v = render_volume(tip_mesh, T, s, np.random.default_rng(0))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert v.volume.nbytes == s.volume_nbytes
    assert peak <= s.volume_nbytes + 32 * 2**20  # the volume plus bounded work buffers


def test_save_npz_round_trip(tip_mesh, tmp_path):
    v = render_volume(tip_mesh, tool_pose(CENTER, math.radians(67)), TINY, np.random.default_rng(0))
    path = tmp_path / "scan.npz"
    save_volume(path, v)
    with np.load(path, allow_pickle=False) as f:
        for key in ("volume", "spacing_m", "origin_m", "axes"):
            arr = getattr(v, key)
            np.testing.assert_array_equal(f[key], arr)
            assert f[key].dtype == arr.dtype
    assert [p.name for p in tmp_path.iterdir()] == ["scan.npz"]  # no temporary left
    with pytest.raises(VolumeError, match="OCTVolume"):
        save_volume(tmp_path / "bad.npz", {"volume": np.array([None])})
    assert not (tmp_path / "bad.npz").exists()


def test_bscan_png(tip_mesh, tmp_path):
    s = TINY
    v = render_volume(tip_mesh, tool_pose(CENTER, math.radians(67)), s, np.random.default_rng(0))
    img = cv2.imread(str(bscan_png(v, s.shape[0] // 2, tmp_path / "b.png")), cv2.IMREAD_GRAYSCALE)
    width = round(s.shape[1] * s.spacing_m[1] / s.spacing_m[2])  # square pixels in metres
    assert img.shape == (s.shape[2], width)
    raw = cv2.imread(str(bscan_png(v.volume, 3, tmp_path / "raw.png")), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(raw, v.volume[3].T)
    with pytest.raises(OCTSimError, match="out of range"):
        bscan_png(v, s.shape[0], tmp_path / "x.png")


def test_bad_settings_are_reported():
    with pytest.raises(OCTSimError, match="display_db"):
        OCTSettings(display_db=(60.0, 0.0))
    with pytest.raises(OCTSimError, match="shape"):
        OCTSettings(shape=(0, 256, 1024))
