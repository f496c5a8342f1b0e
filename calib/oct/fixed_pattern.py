"""Step 1a0 of the tool localization (not in the thesis): fixed-pattern lines and the raised
noise near zero delay out.

A spectral-domain OCT often shows bright lines at fixed depths in every A-line: the DC
term and the autocorrelation of reflections inside the system, left over after
background subtraction. They are not in the sample: the same depth is bright in every
A-line, in front of the tool and behind it alike. Left in, such a line is the brightest
return of the A-lines that miss the tool: the noise floor of step 1a, sampled in front
of each A-line's brightest return, then misses the noise (the threshold rose above 255 on
a 120-gray line at the top), or the first return of every A-line is the line and the cloud
a plane.

A depth row is a fixed pattern when a return stands there in almost every A-line: its
``coverage`` low quantile over sampled A-lines lies above the rows' typical median by one
noise spread (99 % quantile minus median, the median over rows). No surface of a sample
does that: a level surface under a tool is shadowed by it. Two kinds of run are taken:

- A line inside the depth range: thinner than ``max_thickness_m`` (the band of a
  volume-scattering background is thicker) and somewhere ``threshold_factor`` spreads
  (step 1a's) above the typical median.
- The run at the top of the depth range, of any height: the raised noise near zero delay
  (the DC term's residue), which lifts step 1a's noise spread until the tool's returns fall
  below the threshold (a 60-gray excess decaying over 150 um: no detection).

Each run, grown while the neighbouring rows' median stays a spread above the typical one
(the line's flanks), has its median excess subtracted from every A-line. A volume without
one is returned as it is (the same object).

The transposed artifact, an A-line bright at every depth, is a saturated one
(:func:`remove_saturated_lines`): a specular return at near-normal incidence (the top of a
nearly horizontal shaft) clips the spectrometer's interferogram, and the A-line shows a
bright vertical line over the whole depth range. Left in, the lifted A-lines (a strip of
3.7 % of a rendered scan's field) lift the noise floor of step 1a until only the strip
passes the threshold (a 60-gray lift: 601 of 3905 surface points, a tip 0.38 mm off),
or nothing does (a 120-gray lift).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.oct.volume import OCTVolume

SAMPLE_BSCANS = 16
SATURATION_ROWS = 16  # consecutive mid-depth samples of every A-line screened for saturation
SAMPLE_STRIDE = 16  # every 16th A-line of the sampled B-scans
MIN_SAMPLE_LINES = 32  # fewer sampled A-lines cannot tell "every A-line" from "the tool's"


@dataclass(frozen=True)
class FixedPatternOptions:
    """Settings of the fixed-pattern removal.

    Attributes:
        enabled: False leaves the volume as it is (the thesis' pipeline).
        coverage: A row is bright in at least this share of the sampled A-lines.
        max_thickness_m: Runs of bright rows inside the depth range thicker than this are
            a background band, not a fixed pattern [m].
        saturated_lines: Also correct A-lines bright at every depth
            (:func:`remove_saturated_lines`).
        line_coverage: A saturated A-line has at least this share of its samples a
            spread above the typical level.
    """

    enabled: bool = True
    coverage: float = 0.99
    max_thickness_m: float = 100e-6
    saturated_lines: bool = True
    line_coverage: float = 0.85


@dataclass(frozen=True)
class FixedPattern:
    """What :func:`remove_fixed_pattern` found.

    Attributes:
        rows: Depth indices corrected, shape (n,) [samples].
        excess: Gray levels subtracted from each of them, shape (n,) [gray level].
    """

    rows: np.ndarray
    excess: np.ndarray


def remove_fixed_pattern(
    vol: OCTVolume, options: FixedPatternOptions = FixedPatternOptions(), threshold_factor: float = 3.0
) -> tuple[OCTVolume, FixedPattern]:
    """The volume without its fixed-pattern lines and raised noise at zero delay.

    Args:
        vol: The volume scan.
        options: Settings.
        threshold_factor: Noise spreads (99 % quantile minus median) a line inside the depth
            range must stand above the typical row median (step 1a's threshold factor).

    Returns:
        The corrected volume (``vol`` itself when there is nothing to correct, or fewer
        than :data:`MIN_SAMPLE_LINES` A-lines to judge by) and the rows corrected.
    """
    none = FixedPattern(np.zeros(0, np.int64), np.zeros(0))
    n_b, n_a, n_z = vol.shape
    if not options.enabled or vol.volume.size == 0:
        return vol, none
    bscans = np.unique(np.linspace(0, n_b - 1, SAMPLE_BSCANS).round().astype(int))
    lines = np.arange(0, n_a, SAMPLE_STRIDE)
    sample = np.ascontiguousarray(vol.volume[bscans[:, None], lines[None, :]].reshape(-1, n_z).T)  # (n_z, m)
    m = sample.shape[1]
    if m < MIN_SAMPLE_LINES:
        return vol, none
    k_low, k_mid, k_high = int((1 - options.coverage) * (m - 1)), (m - 1) // 2, int(round(0.99 * (m - 1)))
    part = np.partition(sample, (k_low, k_mid, k_high), axis=1).astype(np.float64)
    low, mid, high = part[:, k_low], part[:, k_mid], part[:, k_high]
    typical = float(np.median(mid))
    spread = max(float(np.median(high - mid)), 1.0)
    bright = low - typical > spread
    if not bright.any():
        return vol, none
    flank = mid - typical > spread
    max_rows = options.max_thickness_m / vol.spacing_m[2]
    rows: list[int] = []
    for start, stop in _runs(bright):
        line = stop - start <= max_rows and bool((low[start:stop] - typical > threshold_factor * spread).any())
        if start > 0 and not line:
            continue
        while start > 0 and flank[start - 1]:
            start -= 1
        while stop < n_z and flank[stop]:
            stop += 1
        rows.extend(range(start, stop))
    if not rows:
        return vol, none
    at = np.unique(rows)
    excess = np.maximum(np.round(mid[at] - typical), 0.0)
    out = vol.volume.copy()
    out[:, :, at] = np.clip(out[:, :, at].astype(np.int16) - excess.astype(np.int16), 0, 255).astype(np.uint8)
    return OCTVolume(out, vol.spacing_m, vol.origin_m, vol.axes), FixedPattern(at, excess)


def remove_saturated_lines(
    vol: OCTVolume, options: FixedPatternOptions = FixedPatternOptions()
) -> tuple[OCTVolume, np.ndarray]:
    """The volume without the lift of its saturated A-lines (bright at every depth).

    A saturated strip may be one A-line wide, so every A-line is screened, on
    :data:`SATURATION_ROWS` consecutive samples at mid-depth (one cache line each: a few ms
    for a 256 x 256 x 1024 scan). The typical level is their median over every 4th
    A-line; the spread is their 99 % quantile minus it, over the A-lines whose least
    sample lies at or below the typical level (a lifted A-line's do not, so a strip of them
    cannot raise the spread that finds it). An A-line whose screened samples all lie more
    than a spread above the typical level, and ``line_coverage`` of all its samples too, is
    saturated: no surface does that (the first return of an opaque tool, the band of a
    volume-scattering background a few attenuation lengths deep, leave most of the depth
    range at the noise). Each such A-line has its median excess over the typical level
    subtracted; its return, saturated, stays far above the noise.

    Args:
        vol: The volume scan.
        options: Settings.

    Returns:
        The corrected volume (``vol`` itself when no A-line is saturated) and the (i, j)
        index of each corrected A-line, shape (n, 2).
    """
    none = np.zeros((0, 2), np.int64)
    n_b, n_a, n_z = vol.shape
    if not (options.enabled and options.saturated_lines) or vol.volume.size == 0:
        return vol, none
    k0 = max(0, n_z // 2 - SATURATION_ROWS // 2)
    screen = np.ascontiguousarray(vol.volume[:, :, k0 : k0 + SATURATION_ROWS])  # (n_b, n_a, m)
    least = screen[..., 0].copy()
    for c in range(1, screen.shape[2]):  # column by column: ~4x faster than min(axis=2) on 16 samples
        np.minimum(least, screen[..., c], out=least)
    every4 = screen.reshape(n_b * n_a, -1)[::4]
    typical = _level_quantile(every4, 0.5)
    quiet = every4[least.reshape(-1)[::4] <= typical]
    if quiet.size == 0:
        return vol, none
    level = typical + max(_level_quantile(quiet, 0.99) - typical, 1)
    lines = np.argwhere(least > level)
    if lines.size == 0:
        return vol, none
    a_lines = vol.volume[lines[:, 0], lines[:, 1]].astype(np.int16)  # (n, n_z)
    keep = np.mean(a_lines > level, axis=1) >= options.line_coverage
    lines, a_lines = lines[keep], a_lines[keep]
    if lines.size == 0:
        return vol, none
    excess = np.maximum(np.round(np.median(a_lines, axis=1) - typical), 0).astype(np.int16)
    out = vol.volume.copy()
    out[lines[:, 0], lines[:, 1]] = np.clip(a_lines - excess[:, None], 0, 255).astype(np.uint8)
    return OCTVolume(out, vol.spacing_m, vol.origin_m, vol.axes), lines


def _level_quantile(values: np.ndarray, q: float) -> int:
    """The smallest gray level at or below which a share ``q`` of ``values`` (uint8) lie."""
    counts = np.cumsum(np.bincount(values.ravel(), minlength=256))
    return int(np.searchsorted(counts, q * counts[-1]))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of each run of True in a 1-D mask."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))
