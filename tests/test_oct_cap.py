"""The hemispherical-end tip refinement (an extension of the thesis' step 4)."""

import numpy as np
import pytest

from calib.oct.cap import hemisphere_tip, hidden_length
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
