"""Is the shaft one cylinder? (calib.oct.bend): a tapered end that step 2 sends into the
shaft, and a bent shaft, are flagged poor; a straight shaft is not.

Scans are the bench's renderer (sim.devices.oct_render) of needles with conical points, at 80
deg from the lens axis (docs/oct-localization.md, "Tapered ends").
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from test_oct_localize import angle_deg, surface_cloud, unit_axis

from calib.oct import CylinderOptions, LocalizationOptions, OCTVolume, fit_cylinder, localize, split_shaft
from calib.oct.bend import shaft_bend
from sim.devices.oct_render import OCTSettings, render_volume, tool_pose
from sim.devices.oct_tool import ia_tip_mesh


def needle(radius_m: float, half_angle_deg: float, length_m: float = 6e-3) -> trimesh.Trimesh:
    """A shaft of ``radius_m`` ending in a cone of ``half_angle_deg``, its point at the origin and
    its axis along +z of the tool frame (as :func:`sim.devices.oct_tool.ia_tip_mesh`)."""
    taper = radius_m / math.tan(math.radians(half_angle_deg))
    profile = np.array([[0.0, -length_m], [radius_m, -length_m], [radius_m, -taper], [0.0, 0.0]])
    mesh = trimesh.creation.revolve(profile, sections=128)
    mesh.merge_vertices()
    mesh.fix_normals()
    return mesh


# A 3.2 mm x 3.2 mm raster of 128 x 128 A-lines, 512 samples over 3 mm: the bench's optics.
SETTINGS = OCTSettings(shape=(128, 128, 512), field_m=(3.2e-3, 3.2e-3), depth_m=3e-3, center_m=(0.0, 0.0, 8e-3))
TIP = np.array([1.0e-3, 0.0, 7.5e-3])


def scan(mesh: trimesh.Trimesh, phi_deg: float = 80.0) -> tuple[OCTVolume, np.ndarray]:
    """The bench's rendering of ``mesh`` with its point at TIP, ``phi_deg`` from the lens axis;
    also the true axis."""
    T = tool_pose(TIP, math.radians(phi_deg))
    return render_volume(mesh, T, SETTINGS, np.random.default_rng(0)), T[:3, 2]


@pytest.mark.parametrize("radius_m, half_angle_deg", [
    (0.45e-3, 10.0),  # the taper (2.6 mm) fills the view: the halves tilt alike, their radii differ
    (0.3e-3, 7.0),  # 2.4 mm of taper: both
])
def test_a_long_taper_in_the_shaft_is_flagged(radius_m, half_angle_deg):
    """Before the check both passed every other one, 434 um / 10.6 deg and 168 um / 3.0 deg off."""
    vol, axis = scan(needle(radius_m, half_angle_deg))
    loc = localize(vol)
    assert loc.detected
    assert angle_deg(loc.axis_m, axis) > 1.0  # what the check is for
    assert loc.poor and "the shaft is not one cylinder" in loc.reason
    assert loc.shaft_taper_m > 25e-6
    out = loc.to_dict()
    assert out["shaft_taper_m"] == pytest.approx(loc.shaft_taper_m)
    assert out["shaft_bend_rad"] == pytest.approx(loc.shaft_bend_rad)


@pytest.mark.parametrize("phi_deg", [60.0, 80.0])
def test_a_straight_rounded_tool_is_one_cylinder(phi_deg):
    """The bench's I/A tip: its halves agree (a 1.2 mm shaft at 60 deg is the hardest case seen)."""
    vol, axis = scan(ia_tip_mesh(), phi_deg)
    loc = localize(vol)
    assert loc.detected and not loc.poor, loc.reason
    assert abs(loc.shaft_taper_m) < 5e-6
    assert math.degrees(loc.shaft_bend_rad) < 1.5


def test_a_short_cone_leaves_the_shaft_straight():
    """A 45 deg cone ends within step 2's 0.5 mm: the shaft is one cylinder, no flag (its tip is
    step 4's business, docs/oct-localization.md)."""
    vol, axis = scan(needle(0.3e-3, 45.0))
    loc = localize(vol)
    assert loc.detected and "not one cylinder" not in loc.reason
    assert math.degrees(loc.shaft_bend_rad) < 0.2
    assert angle_deg(loc.axis_m, axis) < 0.1


def test_halves_of_a_straight_shaft_agree_within_their_noise():
    rng = np.random.default_rng(1)
    axis = unit_axis(30.0, 75.0)
    cloud = surface_cloud([1.0e-3, 1.0e-3, 1.5e-3], axis, 10e-6, (-2e-3, 1.5e-3), (-1e-3, 3e-3), "round",
                          noise_m=3e-6, rng=rng)
    pts = cloud[split_shaft(cloud, axis, 0.5e-3).shaft]
    fit = fit_cylinder(pts, axis)
    bend = shaft_bend(pts, fit, CylinderOptions())
    assert bend.angle_sigmas < 3.0  # chi with 2 degrees of freedom: 99 % below 3.03
    assert math.degrees(bend.angle_rad) < 0.05
    assert bend.radius_near_m == pytest.approx(0.45e-3, abs=3e-6)
    assert bend.radius_far_m == pytest.approx(0.45e-3, abs=3e-6)


def test_a_kinked_shaft_shows_its_kink():
    """Two straight pieces meeting at 3 deg: the halves' axes are 3 deg apart (each half is
    mostly one piece), far beyond their standard error."""
    rng = np.random.default_rng(2)
    a1 = unit_axis(0.0, 80.0)
    a2 = unit_axis(0.0, 83.0)
    kink = np.array([0.0, 1.0e-3, 1.2e-3])
    near = surface_cloud(kink + 1.5e-3 * a2, a2, 10e-6, (-0.5e-3, 2.5e-3), (0.5e-3, 1.5e-3), "flat",
                         noise_m=2e-6, rng=rng, length=1.5e-3)
    far = surface_cloud(kink, a1, 10e-6, (-2.5e-3, 0.5e-3), (0.5e-3, 1.5e-3), "flat", noise_m=2e-6, rng=rng,
                        length=1.5e-3)
    pts = np.vstack([near, far])
    fit = fit_cylinder(pts, a1)
    bend = shaft_bend(pts, fit, CylinderOptions())
    assert math.degrees(bend.angle_rad) == pytest.approx(3.0, abs=0.5)
    assert bend.angle_sigmas > 20


def test_halves_too_small_to_fit_give_no_figure():
    pts = np.random.default_rng(3).normal(size=(8, 3)) * 1e-4
    fit = fit_cylinder(surface_cloud([0.0, 0.0, 1e-3], unit_axis(0, 80), 20e-6, (-1e-3, 0), (-0.5e-3, 0.5e-3)),
                       unit_axis(0, 80))
    bend = shaft_bend(pts, fit, CylinderOptions())
    assert math.isnan(bend.angle_rad) and math.isnan(bend.angle_sigmas)


def test_the_limits_are_options():
    vol, _ = scan(needle(0.45e-3, 10.0))
    loc = localize(vol, LocalizationOptions(max_shaft_bend_rad=math.radians(60.0), max_shaft_taper_m=1e-3))
    assert "not one cylinder" not in loc.reason


def test_the_axis_covariance_predicts_the_axis_scatter():
    """The cylinder fit's axis_cov against 40 fits of fresh noise (3 um): the scatter in the
    plane across the axis, per direction, within the sampling error of 40 draws."""
    axis = unit_axis(30.0, 75.0)
    fits = []
    for seed in range(40):
        cloud = surface_cloud([1.0e-3, 1.0e-3, 1.5e-3], axis, 20e-6, (-2e-3, 1.5e-3), (-1e-3, 3e-3), "round",
                              noise_m=3e-6, rng=np.random.default_rng(seed))
        fits.append(fit_cylinder(cloud[split_shaft(cloud, axis, 0.5e-3).shaft], axis))
    basis = np.linalg.svd(np.eye(3) - np.outer(axis, axis))[0][:, :2]
    tilt = np.array([basis.T @ (f.axis - axis) for f in fits])
    predicted = np.mean([basis.T @ f.axis_cov @ basis for f in fits], axis=0)
    w, V = np.linalg.eigh(predicted)
    seen = np.var(tilt @ V, axis=0)  # the truth is known: about the true axis
    assert np.all((seen / w > 0.55) & (seen / w < 1.6))


def test_a_shaft_wider_towards_the_tip_is_flagged_too():
    """The taper test was one-sided: a far half 41 um narrower than the near one (a bulb, a collar;
    the OCT audit's dr/ds = -0.02) at 100 standard errors was not flagged. Here 3 % per mm."""
    rng = np.random.default_rng(4)
    axis = unit_axis(0.0, 80.0)
    t = rng.uniform(-3e-3, -0.5e-3, 4000)  # along the axis, behind the apex at 0
    phi = rng.uniform(-1.2, 1.2, 4000)  # the side the lens sees
    radius = 0.45e-3 + 0.03 * (t + 3e-3)  # wider towards the tip: 0.45 mm at the back, 0.525 mm at the front
    e1 = np.cross(axis, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    pts = t[:, None] * axis + radius[:, None] * (np.cos(phi)[:, None] * -e1 + np.sin(phi)[:, None] * e2)
    pts += rng.normal(0, 2e-6, pts.shape)
    fit = fit_cylinder(pts, axis)
    bend = shaft_bend(pts, fit, CylinderOptions())
    assert bend.taper_m < -25e-6 and bend.taper_sigmas < -5
    options = LocalizationOptions()
    assert bend.exceeds(options.max_shaft_bend_rad, options.max_shaft_taper_m, options.bend_sigmas)


def test_a_missing_tip_mesh_is_named(tmp_path, monkeypatch):
    """simulate iriss --cmm oct --cartridge exchanged on a scene copy without ia_tip_exchanged.stl was an
    internal AttributeError (trimesh read the missing path as mesh data; the bench audit of 2026-12-24)."""
    import shutil

    from scenes import SCENES_ENV, scenes_dir
    from sim.devices.oct_tool import ToolGeometryError, load_tip

    shutil.copytree(scenes_dir() / "iriss", tmp_path / "iriss")
    (tmp_path / "iriss" / "assets" / "ia_tip_exchanged.stl").unlink()
    monkeypatch.setenv(SCENES_ENV, str(tmp_path))
    assert len(load_tip("ia_tip").vertices) > 0  # the copy's own
    with pytest.raises(ToolGeometryError, match=r"iriss/assets/ia_tip_exchanged\.stl: no such file"):
        load_tip("ia_tip_exchanged")
