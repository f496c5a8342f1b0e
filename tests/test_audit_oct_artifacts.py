"""Audit of the OCT localization on volumes as a real OCT saves them: artifacts that gave
a wrong answer without a flag, or no answer where the tool is plain to see.

Each test renders the tool with tests/test_oct_localize.py's analytic renderer, adds the
artifact, and compares with the renderer's truth and with the clean scan.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_oct_localize import SHAPE, SPACING, angle_deg, first_hit, render_volume, unit_axis

from calib.oct import LocalizationOptions, OCTVolume, localize_each

R = 0.45e-3
MODELS = ("thesis", "hemisphere")


def top_lines(shape, spacing, end_m, axis, cos_min):
    """A-lines (i, j) whose first hit on a rounded tool faces the lens within acos(cos_min), and its depth index."""
    n_b, n_a, _ = shape
    i, j = np.meshgrid(np.arange(n_b), np.arange(n_a), indexing="ij")
    x, y = j * spacing[1], i * spacing[0]
    z = first_hit(x, y, end_m, axis, R, "round")
    w = np.stack([x, y, z], -1) - end_m
    t = w @ axis
    normal = np.where((t > 0)[..., None], w, w - t[..., None] * axis)  # cap: from the centre; shaft: radial
    cos = -normal[..., 2] / np.linalg.norm(normal, axis=-1)
    top = np.isfinite(z) & (cos > cos_min)
    return np.nonzero(top), z[top] / spacing[2]


def with_saturation_streaks(vol: OCTVolume, end_m, axis, lift: int, cos_min: float = 0.985) -> tuple[OCTVolume, int]:
    """``vol`` with the spectrometer saturated where the shaft's top faces the lens.

    A specular return at near-normal incidence clips the interferogram: the return is a
    plateau of 255 and the whole A-line is lifted by ``lift`` gray levels (the bright
    vertical line of a saturated SD-OCT A-line).
    """
    (ii, jj), k = top_lines(vol.shape, vol.spacing_m, end_m, axis, cos_min)
    v = vol.volume.copy()
    k0 = np.round(k).astype(int)
    for dk in range(-2, 6):
        v[ii, jj, np.clip(k0 + dk, 0, vol.shape[2] - 1)] = 255
    v[ii, jj, :] = np.clip(v[ii, jj, :].astype(np.int16) + lift, 0, 255).astype(np.uint8)
    return OCTVolume(v, vol.spacing_m, vol.origin_m, vol.axes), ii.size


@pytest.mark.parametrize("polar, lift", [(90.0, 60), (90.0, 120), (87.0, 90)])
def test_saturated_a_lines_along_the_top_of_the_shaft_do_not_mislead(rng, polar, lift):
    # A nearly horizontal shaft faces the lens along its top: the A-lines there saturate.
    # Before: the lifted A-lines (3.7 % of the field) took the noise floor to a threshold of
    # ~210 at a lift of 60, so only the saturated strip was left (601 of 3905 points) and
    # the thesis' tip landed 382 um off, not flagged; at a lift of 120 the threshold
    # reached 395, above every sample ("nothing above the noise floor").
    axis = unit_axis(30, polar)
    center = np.array([1.6e-3, 1.6e-3, 1.5e-3]) + 0.5e-3 * np.array([axis[0], axis[1], 0.0])
    apex = center + R * axis
    clean = render_volume(SHAPE, SPACING, center, axis, "round", rng=rng)
    vol, n_streaks = with_saturation_streaks(clean, center, axis, lift)
    assert n_streaks > 300
    ref = localize_each(clean, LocalizationOptions(), MODELS)
    locs = localize_each(vol, LocalizationOptions(), MODELS)
    for model in MODELS:
        loc = locs[model]
        assert loc.detected and not loc.poor, loc.reason
        assert loc.n_surface > 0.95 * ref[model].n_surface
        # The strip's returns are a saturated plateau (its peak 1.5 samples deep): the axis
        # stays within 0.01 deg, the tip within 2 um of the clean scan's.
        assert angle_deg(loc.axis_m, ref[model].axis_m) < 0.01
        assert np.linalg.norm(loc.tip_m - ref[model].tip_m) < 2e-6
    assert np.linalg.norm(locs["hemisphere"].tip_m - apex) < 3e-6


def render_physical_psf(shape, spacing, end_m, axis, psf_sigma_m, rng, noise=8.0, bg=30.0, peak=170.0):
    """render_volume's rounded tool with an axial PSF of fixed width in metres.

    render_volume's return is one depth sample wide whatever the spacing; an OCT's is its
    axial resolution (sigma 4 um: a 9.4 um FWHM), sampled by more samples at a finer spacing.
    """
    n_b, n_a, n_z = shape
    i, j = np.meshgrid(np.arange(n_b), np.arange(n_a), indexing="ij")
    kz = first_hit(j * spacing[1], i * spacing[0], np.asarray(end_m, float), axis, R, "round") / spacing[2]
    vol = rng.normal(bg, noise, shape).astype(np.float32)
    hit = np.isfinite(kz) & (kz >= 0) & (kz < n_z)
    ii, jj, k0 = *np.nonzero(hit), kz[hit]
    sigma = psf_sigma_m / spacing[2]
    for dk in range(-int(np.ceil(4 * sigma)), int(np.ceil(4 * sigma)) + 1):
        kk = np.round(k0).astype(int) + dk
        ok = (kk >= 0) & (kk < n_z)
        vol[ii[ok], jj[ok], kk[ok]] += peak * np.exp(-0.5 * ((kk[ok] - k0[ok]) / sigma) ** 2)
    return OCTVolume(np.clip(np.round(vol), 0, 255).astype(np.uint8), spacing, np.zeros(3), (1, 0, 2))


@pytest.mark.parametrize("dz", [2e-6, 2.5e-6, 3.4e-6])
def test_a_finer_depth_sampling_sees_the_same_surface(rng, dz):
    # The same tool and optics (axial PSF sigma 4 um), the 2.56 mm depth range sampled at
    # 5 um (the reference) and finer, as high-resolution OCTs do (3.4 um: a Telesto's 1024
    # samples over 3.5 mm). Components were bridged over 8 samples along depth whatever
    # the spacing: at 2 um (32 um between neighbouring returns) the returns of the steep
    # flanks and the end fell apart into small components and were dropped (3104 surface
    # points against 3224), and the thesis' tip moved 53 um further behind the apex
    # (141 um against 88 um at 67 deg), without a flag; 124 um at 2.5 um, 97 um at 3.4 um.
    axis = unit_axis(30, 67)
    center = np.array([1.6e-3, 1.6e-3, 1.2e-3]) + 0.5e-3 * np.array([axis[0], axis[1], 0.0])
    seed = int(rng.integers(1 << 31))
    ref_vol = render_physical_psf((128, 128, 512), SPACING, center, axis, 4e-6, np.random.default_rng(seed))
    n_z = int(round(512 * SPACING[2] / dz))
    vol = render_physical_psf((128, 128, n_z), np.array([25e-6, 25e-6, dz]), center, axis, 4e-6,
                              np.random.default_rng(seed))
    ref = localize_each(ref_vol, LocalizationOptions(), MODELS)
    locs = localize_each(vol, LocalizationOptions(), MODELS)
    for model in MODELS:
        assert locs[model].detected and not locs[model].poor, locs[model].reason
        assert abs(locs[model].n_surface - ref[model].n_surface) < 0.01 * ref[model].n_surface
        assert angle_deg(locs[model].axis_m, ref[model].axis_m) < 0.01
    # The thesis' tip is where the window's points say the end is: the same points, the
    # same tip to a few um (its clip may keep a few points more or fewer).
    assert np.linalg.norm(locs["thesis"].tip_m - ref["thesis"].tip_m) < 12e-6
    assert np.linalg.norm(locs["hemisphere"].tip_m - (center + R * axis)) < 2e-6
