"""Step 1a0: fixed-pattern lines of the OCT out, and nothing else."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from test_cli import run
from test_oct_localize import SHAPE, SPACING, angle_deg, first_hit, render_volume, unit_axis

from calib.oct import (
    FixedPatternOptions,
    LocalizationOptions,
    OCTVolume,
    localize,
    remove_fixed_pattern,
    save_volume,
)

R = 0.45e-3
AXIS = unit_axis(30, 67)
APEX = np.array([1.6e-3, 1.6e-3, 1.2e-3])


@pytest.fixture
def clean(rng):
    return render_volume(SHAPE, SPACING, APEX - R * AXIS, AXIS, "round", rng=rng)


def with_line(vol: OCTVolume, k0: float, level: float, width: float) -> OCTVolume:
    """``vol`` plus a line of Gaussian depth profile at depth index ``k0`` in every A-line."""
    k = np.arange(vol.shape[2])
    line = level * np.exp(-0.5 * ((k - k0) / width) ** 2)
    return OCTVolume(np.clip(vol.volume + line, 0, 255).astype(np.uint8), vol.spacing_m, vol.origin_m, vol.axes)


@pytest.mark.parametrize("k0, level, width, plain_fails", [(1.0, 120, 1.0, True), (1.0, 255, 0.7, True),
                                                           (60.0, 150, 2.0, True), (240.0, 200, 1.0, False)])
def test_a_line_in_every_a_line_is_removed_and_the_tool_found_as_without_it(clean, k0, level, width, plain_fails):
    # The tool's depth spans indices ~150-250 here: k0 = 240 crosses it near the tip. Below
    # the tool's top, the plain pipeline copes: the line is then the first return of the
    # A-lines that miss the tool, a background sheet that step 1a' separates.
    reference = localize(clean, LocalizationOptions(tip_model="hemisphere"))
    assert reference.detected and not reference.poor and reference.n_fixed_pattern_rows == 0
    for model in ("hemisphere", "thesis"):
        options = LocalizationOptions(tip_model=model)
        lined = with_line(clean, k0, level, width)
        # Without the step, a line above the tool defeats the noise floor or the cloud.
        plain = localize(lined, LocalizationOptions(tip_model=model,
                                                    fixed_pattern=FixedPatternOptions(enabled=False)))
        assert (not plain.detected or plain.poor) == plain_fails, plain.reason
        loc = localize(lined, options)
        ref = localize(clean, options)
        assert loc.detected and not loc.poor, loc.reason
        assert loc.n_fixed_pattern_rows >= 3
        # Only rows of the line change, by its median excess: the tool moves by a fraction of
        # a micrometre (its returns on those rows are dimmed where the line saturated them).
        assert np.linalg.norm(loc.tip_m - ref.tip_m) < 1e-6
        assert angle_deg(loc.axis_m, ref.axis_m) < 0.01


@pytest.mark.parametrize("excess, decay_rows", [(60.0, 30.0), (80.0, 60.0)])
def test_raised_noise_near_zero_delay_is_taken_out(rng, clean, excess, decay_rows):
    # Noise raised by ``excess`` gray levels (and twice as wide) at the top of the depth
    # range, decaying over ``decay_rows``: the pooled noise spread of step 1a rose until
    # the tool's returns fell below the threshold ("sparse cloud").
    k = np.arange(SHAPE[2])
    profile = excess * np.exp(-k / decay_rows)
    noisy = clean.volume + profile + rng.normal(0, 1, SHAPE) * (8.0 * profile / excess)
    vol = OCTVolume(np.clip(noisy, 0, 255).astype(np.uint8), clean.spacing_m, clean.origin_m, clean.axes)
    options = LocalizationOptions(tip_model="hemisphere")
    plain = localize(vol, replace(options, fixed_pattern=FixedPatternOptions(enabled=False)))
    assert not plain.detected, plain.reason
    loc, ref = localize(vol, options), localize(clean, options)
    assert loc.detected and not loc.poor, loc.reason
    assert loc.n_fixed_pattern_rows > decay_rows  # the raised run, from the top
    assert np.linalg.norm(loc.tip_m - ref.tip_m) < 1e-6 and angle_deg(loc.axis_m, ref.axis_m) < 0.01


def test_a_volume_without_a_pattern_is_returned_as_it_is(clean):
    out, pattern = remove_fixed_pattern(clean)
    assert out is clean and pattern.rows.size == 0


def test_the_correction_subtracts_the_median_excess_of_the_line_rows_only(clean):
    lined = with_line(clean, 60.0, 150, 2.0)
    out, pattern = remove_fixed_pattern(lined)
    assert set(range(57, 64)) <= set(pattern.rows.tolist()) <= set(range(50, 71))
    others = np.setdiff1d(np.arange(SHAPE[2]), pattern.rows)
    np.testing.assert_array_equal(out.volume[:, :, others], lined.volume[:, :, others])
    # The line's rows go back to the noise they held before the line (rounding: 1 gray).
    row = 60
    assert abs(np.median(out.volume[:, :, row]) - np.median(clean.volume[:, :, row])) <= 1.0


def test_a_thick_band_and_a_shadowed_level_surface_are_not_a_pattern(rng, clean):
    # A volume-scattering layer in every A-line, 400 um thick: a background, not a line.
    band = clean.volume.copy()
    band[:, :, 400:480] = np.clip(band[:, :, 400:480].astype(int) + 120, 0, 255)
    vol = OCTVolume(band, clean.spacing_m, clean.origin_m, clean.axes)
    assert remove_fixed_pattern(vol)[0] is vol
    # A level surface at one depth, shadowed under the tool: not in 99 % of the A-lines.
    n_b, n_a, _ = SHAPE
    i, j = np.meshgrid(np.arange(n_b), np.arange(n_a), indexing="ij")
    shadow = np.isfinite(first_hit(j * SPACING[1], i * SPACING[0], APEX - R * AXIS, AXIS, R, "round"))
    assert 0.02 < shadow.mean() < 0.5
    level = clean.volume.copy()
    level[~shadow, 450] = 250
    vol = OCTVolume(level, clean.spacing_m, clean.origin_m, clean.axes)
    assert remove_fixed_pattern(vol)[0] is vol
    # It is the coverage that tells them apart: at 50 % the shadowed surface would go.
    assert remove_fixed_pattern(vol, FixedPatternOptions(coverage=0.5))[1].rows.size > 0


def test_localize_says_it_corrected_a_pattern(tmp_path, capsys, clean):
    path = tmp_path / "scan.npz"
    save_volume(path, with_line(clean, 1.0, 120, 1.0))
    code, out, lines = run(["localize", path, "--json", tmp_path / "l.json"], capsys)
    assert code == 0 and lines == [], lines
    assert "fixed pattern: 3 depth rows bright in every A-line were corrected" in out
    assert "tip [" in out and "POOR" not in out
    save_volume(path, clean)
    assert "fixed pattern" not in run(["localize", path], capsys)[1]


def test_too_few_a_lines_to_judge_are_left_as_they_are(rng):
    # 4 B-scans x 4 sampled A-lines: a tool's return on them would be "in every A-line".
    small = np.clip(rng.normal(30, 8, (4, 64, 64)), 0, 255).astype(np.uint8)
    small[:, :, 10] = 200
    vol = OCTVolume(small, SPACING, np.zeros(3))
    assert remove_fixed_pattern(vol)[0] is vol
    wide = OCTVolume(np.repeat(small, 4, axis=0), SPACING, np.zeros(3))  # 16 x 4 = 64 sampled A-lines
    out, pattern = remove_fixed_pattern(wide)
    assert 10 in pattern.rows and np.median(out.volume[:, :, 10]) < 60
