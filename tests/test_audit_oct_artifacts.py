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
