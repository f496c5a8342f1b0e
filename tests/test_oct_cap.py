"""The hemispherical-end tip refinement (an extension of the thesis' step 4)."""

import numpy as np
import pytest
from test_oct_localize import SHAPE, SPACING, R, render_volume, unit_axis

from calib.oct import LocalizationOptions, localize
from calib.oct.cap import hemisphere_tip, hidden_length, length_jacobian, length_residual
from calib.oct.errors import LocalizationError


def _cap_cloud(rng, apex, axis, r, n=2000, noise=2e-6, visible=(0.0, np.pi / 2), c=None):
    """Points on the shaft (3 r long) and a half-ellipsoidal end (length c, default r),
    upper side only."""
    c = r if c is None else c
    u = axis / np.linalg.norm(axis)
    e1 = np.cross(u, [0, 0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    centre = apex - c * u
    pts = []
    for _ in range(n):
        ang = rng.uniform(*visible)
        if rng.uniform() < 0.5:  # shaft
            t = rng.uniform(-3 * r, 0.0)
            pts.append(centre + t * u + r * (np.cos(ang) * e1 + np.sin(ang) * e2))
        else:  # cap: polar angle from the axis
            pol = np.arccos(rng.uniform(0, 1))
            pts.append(centre + c * np.cos(pol) * u + r * np.sin(pol) * (np.cos(ang) * e1 + np.sin(ang) * e2))
    return np.array(pts) + rng.normal(0, noise, (n, 3))


@pytest.mark.parametrize("guess_offset", [-150e-6, -50e-6, 0.0, 30e-6])
def test_recovers_the_apex_from_a_biased_guess(guess_offset):
    rng = np.random.default_rng(1)
    apex, axis, r = np.array([1e-3, -0.5e-3, 8e-3]), np.array([0.3, 0.8, 0.5]), 0.45e-3
    u = axis / np.linalg.norm(axis)
    pts = _cap_cloud(rng, apex, axis, r)
    axis_point = apex - 2e-3 * u
    cap = hemisphere_tip(pts, u, axis_point, r, apex + guess_offset * u)
    # 2 um noise on ~1000 cap points: the centre is fixed to well under a micrometre.
    assert np.linalg.norm(cap.apex_m - apex) < 1e-6
    assert cap.n_points > 500
    # Distance-like residuals of 2 um noise in 3-D: rms near 2 um; the whole cap seen.
    assert 1.5e-6 < cap.rms_m < 2.5e-6
    assert abs(cap.beyond_m) < 10e-6


def test_recovers_the_apex_of_a_bullet_end():
    rng = np.random.default_rng(2)
    apex, u, r, c = np.array([0.0, 1e-3, 8e-3]), np.array([0.6, 0.0, 0.8]), 0.3e-3, 0.4e-3
    pts = _cap_cloud(rng, apex, u, r, c=c)
    tip = hemisphere_tip(pts, u, apex - 2e-3 * u, r, apex - 60e-6 * u, cap_length=c)
    assert np.linalg.norm(tip.apex_m - apex) < 1e-6
    wrong = hemisphere_tip(pts, u, apex - 2e-3 * u, r, apex - 60e-6 * u)  # as if a hemisphere
    assert np.linalg.norm(wrong.apex_m - apex) > 20e-6
    assert wrong.rms_m > 5 * tip.rms_m  # the shape misfit shows in the residuals


def test_length_jacobian_matches_finite_differences():
    rng = np.random.default_rng(4)
    t, rho = rng.uniform(-0.2, 1.3, 50), rng.uniform(0.0, 1.0, 50)
    x = np.array([0.1, 1.2])
    J = length_jacobian(x, t, rho)
    for k in range(2):
        dx = np.zeros(2)
        dx[k] = 1e-6
        fd = (length_residual(x + dx, t, rho) - length_residual(x - dx, t, rho)) / 2e-6
        np.testing.assert_allclose(J[:, k], fd, atol=1e-8)


@pytest.mark.parametrize("c", [0.2e-3, 0.4e-3])
def test_the_fitted_length_tells_how_far_a_wrong_length_moves_the_apex(c):
    """An end 0.4 (or 0.2) mm long on a 0.3 mm shaft, fitted as a hemisphere: the apex lands
    off by tens of micrometres while the residuals stay near the noise; fitting the length
    too recovers it and the apex, and says by how much the assumption moved the apex."""
    rng = np.random.default_rng(5)
    apex, u, r = np.array([0.0, 1e-3, 8e-3]), np.array([0.6, 0.0, 0.8]), 0.3e-3
    pts = _cap_cloud(rng, apex, u, r, c=c)
    wrong = hemisphere_tip(pts, u, apex - 2e-3 * u, r, apex - 60e-6 * u)
    off = (apex - wrong.apex_m) @ u
    assert abs(off) > 20e-6
    # ~1000 cap points with 2 um noise: the length and the shift to within a micrometre or two.
    assert wrong.length_fit_m == pytest.approx(c, abs=2e-6)
    assert wrong.apex_shift_m == pytest.approx(off, abs=2e-6)
    assert wrong.apex_shift_std_m < 1e-6
    right = hemisphere_tip(pts, u, apex - 2e-3 * u, r, apex - 60e-6 * u, cap_length=c)
    assert abs(right.apex_shift_m) < 3 * right.apex_shift_std_m + 0.2e-6


def test_the_apex_shift_standard_error_matches_its_scatter():
    """40 clouds of an end of the assumed shape, seen over 60 % of its polar angles: the shifts,
    zero in truth, have the scatter their standard errors claim (sd of shift / se within the
    chi-square bounds of 40 draws, 0.70-1.30 at about 99 %)."""
    rng = np.random.default_rng(6)
    apex, u, r = np.array([0.0, 1e-3, 8e-3]), np.array([0.0, 0.6, 0.8]), 0.3e-3
    z = []
    for _ in range(40):
        pts = _cap_cloud(rng, apex, u, r, n=300, noise=5e-6, visible=(0.0, 0.6 * np.pi))
        cap = hemisphere_tip(pts, u, apex - 2e-3 * u, r, apex - 60e-6 * u)
        z.append(cap.apex_shift_m / cap.apex_shift_std_m)
    assert 0.70 < np.std(z) < 1.30
    assert abs(np.mean(z)) < 3 / np.sqrt(40)


def test_too_few_cap_points_is_an_error():
    u = np.array([0, 0, 1.0])
    shaft_only = np.column_stack([np.full(50, 0.45e-3), np.zeros(50), np.linspace(-3e-3, -1e-3, 50)])
    with pytest.raises(LocalizationError, match="cap points"):
        hemisphere_tip(shaft_only, u, np.zeros(3), 0.45e-3, np.zeros(3))


def _visible_extent(axis, view, r, c, grazing):
    """Brute force: the largest t - centre of the points of the end (t, rho) = (c cos th,
    r sin th) whose outward normal faces the lens by more than ``grazing``."""
    u = axis / np.linalg.norm(axis)
    e1 = np.cross(u, [0.3, 0.5, 0.8])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    th, ps = np.meshgrid(np.linspace(0, np.pi / 2, 2001), np.linspace(0, 2 * np.pi, 361))
    radial = np.cos(ps)[..., None] * e1 + np.sin(ps)[..., None] * e2
    normal = (np.cos(th) / c)[..., None] * u + (np.sin(th) / r)[..., None] * radial
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    seen = normal @ view <= -np.sin(grazing)
    return float((c * np.cos(th))[seen].max()) if seen.any() else None


@pytest.mark.parametrize("polar_deg", [0.0, 20.0, 45.0, 67.0, 89.0, 100.0, 150.0])
@pytest.mark.parametrize("r, c", [(0.45e-3, 0.45e-3), (0.3e-3, 0.4e-3), (0.45e-3, 0.2e-3)])
@pytest.mark.parametrize("grazing_deg", [0.0, 20.0])
def test_hidden_length_is_what_the_view_does_not_show(polar_deg, r, c, grazing_deg):
    view = np.array([0.0, 0.0, 1.0])
    pol = np.deg2rad(polar_deg)
    axis = np.array([np.sin(pol) * np.cos(0.7), np.sin(pol) * np.sin(0.7), np.cos(pol)])
    hidden = hidden_length(axis, view, r, c, np.deg2rad(grazing_deg))
    extent = _visible_extent(axis, view, r, c, np.deg2rad(grazing_deg))
    if extent is None:  # nothing of the end seen
        assert hidden == c
    else:  # the 2001-step grid in th resolves the extent to ~c (pi/4000)^2 / 2
        assert abs(hidden - (c - extent)) < 1e-3 * c
    if grazing_deg == 0 and r == c and polar_deg <= 90:
        assert hidden == pytest.approx(c * (1 - np.sin(pol)), abs=1e-12)


@pytest.mark.parametrize("polar_deg", [67.0, 80.0])
def test_localize_marks_an_end_longer_than_assumed_poor(polar_deg):
    """A 0.9 mm tool ending in a 0.6 mm long half-ellipsoid, localized as a hemisphere: the cap
    fit's rms stays under its 25 um limit and no point lies past the apex, yet the apex lands
    53-62 um short; the fitted length gives it away. Told the right length, the result is good."""
    axis, centre, c = unit_axis(30, polar_deg), np.array([2.0e-3, 1.8e-3, 1.2e-3]), 0.6e-3
    vol = render_volume(SHAPE, SPACING, centre, axis, "round", rng=np.random.default_rng(7), cap_length=c)
    apex = centre + c * axis
    assumed = localize(vol, LocalizationOptions(tip_model="hemisphere", expected_radius_m=R))
    assert assumed.detected and assumed.cap_rms_m < 25e-6
    assert (apex - assumed.tip_m) @ axis > 50e-6
    assert assumed.poor and "mm long fits it" in assumed.reason, assumed.reason
    assert assumed.cap_length_fit_m == pytest.approx(c, abs=20e-6)
    told = localize(vol, LocalizationOptions(tip_model="hemisphere", expected_radius_m=R, cap_length_m=c))
    assert told.detected and not told.poor, told.reason
    assert np.linalg.norm(told.tip_m - apex) < 10e-6


def test_an_end_half_as_long_as_assumed_seen_steeply_is_poor():
    """A 0.225 mm end on the 0.9 mm tool at 35 deg, localized as a hemisphere: the apex lands 178 um
    beyond it. Fitting the end alone to the points in front of the hemisphere's centre (behind the
    true one) took the shaft between them for the end and stayed at a long end (the OCT length audit:
    2 of 20 scans flagged); the whole profile finds the length and flags it. Told the length, good."""
    axis, centre, c = unit_axis(30, 35.0), np.array([2.3e-3, 2.1e-3, 2.1e-3]), 0.225e-3
    vol = render_volume(SHAPE, SPACING, centre, axis, "round", rng=np.random.default_rng(1), cap_length=c)
    apex = centre + c * axis
    assumed = localize(vol, LocalizationOptions(tip_model="hemisphere", expected_radius_m=R))
    assert (assumed.tip_m - apex) @ axis > 150e-6
    assert assumed.poor and "mm long fits it" in assumed.reason, assumed.reason
    assert assumed.cap_length_fit_m == pytest.approx(c, abs=5e-6)
    told = localize(vol, LocalizationOptions(tip_model="hemisphere", expected_radius_m=R, cap_length_m=c))
    assert told.detected and not told.poor, told.reason
    assert np.linalg.norm(told.tip_m - apex) < 10e-6


@pytest.mark.parametrize("polar_deg", [80.0, 90.0])
@pytest.mark.parametrize("told", [False, True])
def test_a_wide_rounded_tool_keeps_its_end_out_of_the_shaft_fit(polar_deg, told):
    """A 2 mm tool (hemisphere of 1 mm): step 2's 0.5 mm split left half the end in the cylinder fit,
    rms 23-35 um, and at 90 deg a false "high fit rms" and "not one cylinder" (the OCT length audit:
    1.2 mm at 80-90 deg). The split is at least the end's length: as told, else the fitted radius."""
    r = 1.0e-3
    axis, centre = unit_axis(30, polar_deg), np.array([1.6e-3, 1.6e-3, 1.4e-3])
    vol = render_volume((160, 160, 512), SPACING, centre, axis, "round", rng=np.random.default_rng(2), radius=r)
    loc = localize(vol, LocalizationOptions(tip_model="hemisphere", expected_radius_m=r if told else None))
    assert loc.detected and not loc.poor, loc.reason
    assert loc.rms_m < 3e-6  # the renderer's depth rounding, not the end
    assert np.linalg.norm(loc.tip_m - (centre + r * axis)) < 3e-6
    # The thesis' step 4 assumes no rounded end: its split stays at 0.5 mm, more shaft points.
    thesis = localize(vol, LocalizationOptions(tip_model="thesis", expected_radius_m=r if told else None))
    assert thesis.n_shaft > loc.n_shaft
