"""Step 1a of the tool localization (thesis 5.4): the tool surface as a point cloud.

Per B-scan: Gaussian denoising along depth, a threshold above the noise floor,
removal of small connected components, then the first strong return along depth on every A-line,
refined to the peak of that return with sub-sample (parabolic) interpolation. The
A-lines run along depth (index 2), so the cloud is the part of the tool that faces the
lens: for a shaft, its upper half at most.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from calib.oct.volume import OCTVolume

NOISE_SAMPLE_STRIDE = 4  # every 4th A-line of the noise B-scans
# 8-bit blur vs float32 blur, beyond 255/256 a tap: its final rounding (0.5), with as much
# again to spare [gray level] (candidate_lines)
BLUR8_MARGIN = 1.0
# Candidate A-lines blurred and labelled at once: 2 MiB of float32 at 1024 samples (in cache)
BATCH_LINES = 512


@dataclass(frozen=True)
class SurfaceOptions:
    """Settings of the surface extraction.

    Attributes:
        blur_ksize: Gaussian kernel size (along A-lines, along depth) [samples]; odd.
            1 along A-lines: mixing neighbouring A-lines puts returns of a sloped
            surface onto A-lines that miss it, which widens the shaft (biases the
            radius up by ~15 um at 20 um pitch).
        threshold_factor: Threshold = noise median + this factor times the noise spread
            (``noise_quantile`` minus median) of the blurred B-scans. A quantile, not a
            standard deviation, because log-scaled speckle is skewed and clipped at 0:
            for Gaussian noise 3 x (q99 - median) is 7 sigma; for log-scaled fully
            developed speckle it is ~10 dB above the 99 % level, where the exponential
            tail leaves ~1e-6 of the samples. What survives is removed as small
            components.
        noise_quantile: Upper quantile defining the spread, taken away from each
            A-line's brightest return (where the tool is).
        threshold: A fixed threshold on the blurred intensity [gray level], or None for
            the noise-floor threshold.
        min_spread: Floor on the noise spread [gray level], so a noise-free or constant
            volume does not threshold at its own level.
        min_component_area: Connected components (8-connected, per B-scan) with fewer
            above-threshold samples than this are removed [samples].
        bridge_depth: Components are labelled after dilating the mask by this many
            samples along depth on each side, so the returns of neighbouring A-lines on
            a steep surface (up to 2 * bridge_depth samples apart) stay one component
            instead of falling apart into small pieces [samples].
        bridge_min_m: ... and by at least this depth on each side [m]: the gap between
            neighbouring returns on a steep surface is a length, not a number of samples.
            40 um is 8 samples at 5 um, so at 5 um and coarser ``bridge_depth`` decides;
            at 2 um, 8 samples bridged 32 um and the steep flanks and end of a tool at
            67 deg fell apart into small components (4 % of its points dropped, the
            thesis' tip 53 um further behind).
        peak_window_m: Depth after the threshold crossing searched for the peak of the
            first return [m]. A surface of slope s spreads its return over about s times
            the lateral pitch (more with the lateral PSF), so the crossing comes early on
            the shaft's sides; 80 um covers slope 3 at a 25 um pitch. Too short widens
            the shaft (radius up 15-20 um on speckle renders with 4 samples).
        noise_bscans: Number of evenly spaced B-scans the noise floor is estimated from
            (every 4th A-line of each, the samples in front of each A-line's maximum up to
            2 ``peak_window_m`` before it).
    """

    blur_ksize: tuple[int, int] = (1, 5)
    threshold_factor: float = 3.0
    noise_quantile: float = 0.99
    threshold: float | None = None
    min_spread: float = 1.0
    min_component_area: int = 10
    bridge_depth: int = 8
    bridge_min_m: float = 40e-6
    peak_window_m: float = 80e-6
    noise_bscans: int = 16


@dataclass(frozen=True)
class SurfaceCloud:
    """The first strong return of every A-line that sees the tool.

    Attributes:
        points_m: Surface points in {m}, shape (n, 3) [m].
        index: Their fractional sample indices (i, j, k), shape (n, 3) [samples].
        threshold: Threshold used on the blurred intensity [gray level].
        noise_median: Median of the blurred intensity [gray level].
        noise_spread: Its ``noise_quantile`` minus its median [gray level].
        n_removed_components: Components removed as too small.
    """

    points_m: np.ndarray
    index: np.ndarray
    threshold: float
    noise_median: float
    noise_spread: float
    n_removed_components: int

    @property
    def n_points(self) -> int:
        return self.points_m.shape[0]


def extract_surface(vol: OCTVolume, options: SurfaceOptions = SurfaceOptions()) -> SurfaceCloud:
    """The tool surface seen by the A-lines of a volume scan.

    Only the A-lines whose blurred intensity may exceed the threshold are blurred in
    floating point (:func:`candidate_lines`): on a scan of a tool in air, a few per cent
    of them, thresholded and labelled :data:`BATCH_LINES` at a time (:func:`_stacked`).
    The cloud is the one of blurring, thresholding and labelling every B-scan on its own.

    Args:
        vol: The volume.
        options: Settings.

    Returns:
        The surface cloud; empty (n = 0) when nothing rises above the threshold.
    """
    if vol.volume.size == 0:
        empty = np.zeros((0, 3))
        return SurfaceCloud(empty, empty.copy(), float("nan"), float("nan"), float("nan"), 0)
    ksize = (int(options.blur_ksize[1]), int(options.blur_ksize[0]))  # cv2: (width=depth, height=A-lines)
    dz = vol.spacing_m[2]
    window = max(1, int(round(min(options.peak_window_m, vol.shape[2] * dz) / dz)))  # at most the depth range
    # bridge_min_m in samples, rounded up (less 1e-9: 40 um / 4 um is 10.000000000000002)
    bridge = max(options.bridge_depth, math.ceil(min(options.bridge_min_m, vol.shape[2] * dz) / dz - 1e-9))
    median, spread = _noise_floor(vol.volume, ksize, options.noise_bscans, options.noise_quantile, 2 * window)
    spread = max(spread, options.min_spread)
    thr = options.threshold if options.threshold is not None else median + options.threshold_factor * spread
    thr32 = np.float32(thr)  # float32 data against a float32 threshold, as cv2.compare does

    bscans, lines = candidate_lines(vol.volume, ksize, thr)
    found = [np.zeros((0, 3))]
    n_removed = 0
    for run in _runs(bscans, BATCH_LINES):
        b = blur_lines(vol.volume, bscans[run], lines[run], ksize)
        above = b > thr32
        if not above.any():
            continue
        mask, row = _stacked(above, bscans[run], lines[run])
        hit, k_hit, removed = _first_returns(mask, options.min_component_area, bridge)
        n_removed += removed
        t = np.searchsorted(row, hit)  # the hit A-lines among the run's
        found.append(np.column_stack([bscans[run][t], lines[run][t], _refine_peak(b, t, k_hit, window)]))
    index = np.concatenate(found)
    return SurfaceCloud(vol.to_m(index), index, float(thr), median, spread, n_removed)


def blur_lines(volume: np.ndarray, bscans: np.ndarray, lines: np.ndarray, ksize: tuple[int, int]) -> np.ndarray:
    """Some A-lines of the Gaussian-blurred B-scans, bit for bit those of blurring each whole.

    Args:
        volume: uint8, shape (n_b, n_a, n_z).
        bscans: B-scan of each A-line, shape (m,).
        lines: A-line index in its B-scan, shape (m,); sorted by (B-scan, A-line).
        ksize: OpenCV kernel size (along depth, along A-lines) [samples]; odd.

    Returns:
        ``GaussianBlur(volume[i] as float32)[j]`` of each (i, j), float32, shape (m, n_z)
        [gray level].
    """
    if ksize[1] == 1:  # along depth only: each A-line is blurred on its own
        return cv2.GaussianBlur(volume[bscans, lines].astype(np.float32), ksize, 0)
    return np.concatenate([cv2.GaussianBlur(volume[i].astype(np.float32), ksize, 0)[lines[bscans == i]]
                           for i in np.unique(bscans)])


def candidate_lines(volume: np.ndarray, ksize: tuple[int, int], threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """The A-lines whose blurred intensity may exceed ``threshold``.

    OpenCV blurs 8-bit images in fixed point with 8 fractional bits: the weights of the
    tabulated kernels of up to 7 samples (the default among them) are exact, any other
    within 2^-8, so the 8-bit blur is within 255/256 a tap plus its final rounding of the
    float32 one: :data:`BLUR8_MARGIN` plus the number of taps [gray level]. An A-line
    whose 8-bit blur stays at or below ``threshold`` minus that margin cannot exceed
    ``threshold``. The 8-bit blur costs less than half the float32 one (no conversion, a
    quarter of the bytes).

    Args:
        volume: uint8, shape (n_b, n_a, n_z).
        ksize: OpenCV kernel size (along depth, along A-lines) [samples]; odd.
        threshold: Threshold on the float32 blur [gray level].

    Returns:
        The B-scan of each candidate A-line and its index in it, shapes (m,), sorted by
        (B-scan, A-line).
    """
    floor = threshold - (BLUR8_MARGIN + ksize[0] * ksize[1])
    n_b, n_a, n_z = volume.shape
    # B-scans blurred as one image, 4 MiB at a time, when the kernel stays on its A-line
    per = max(1, (1 << 22) // (n_a * n_z)) if ksize[1] == 1 else 1
    b8 = np.empty((min(per, n_b) * n_a, n_z), np.uint8)
    bscans, lines = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for i in range(0, n_b, per):
        block = volume[i : i + per].reshape(-1, n_z)  # (A-lines, n_z)
        blurred = b8[: block.shape[0]]
        cv2.GaussianBlur(block, ksize, 0, dst=blurred)
        j = np.flatnonzero(blurred.max(axis=1) > floor)
        bscans.append(i + j // n_a)
        lines.append(j % n_a)
    return np.concatenate(bscans), np.concatenate(lines)


def _runs(bscans: np.ndarray, limit: int) -> Iterator[slice]:
    """Runs of consecutive whole B-scans of at most ``limit`` A-lines (one B-scan may exceed it).

    Args:
        bscans: B-scan of each A-line, sorted, shape (m,).
        limit: A-lines a run should not exceed.

    Yields:
        Slices of the m A-lines, in order, together covering all of them.
    """
    ends = np.append(np.flatnonzero(np.diff(bscans)) + 1, bscans.size)  # end of each B-scan's A-lines
    begin = 0
    while begin < bscans.size:
        fits = ends[(ends > begin) & (ends <= begin + limit)]
        end = int(fits[-1]) if fits.size else int(ends[ends > begin][0])
        yield slice(begin, end)
        begin = end


def _stacked(above: np.ndarray, bscans: np.ndarray, lines: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A-lines of several B-scans as one image to label, no component joining two B-scans.

    Each B-scan's span of A-lines (those not given empty) is followed by an empty row.
    Labelling the stack gives each B-scan the components of labelling it alone: the
    dilation along depth and 8-connectivity join the same samples whatever the crop.

    Args:
        above: Thresholded A-lines, bool, shape (m, n_z).
        bscans: B-scan of each A-line, shape (m,).
        lines: A-line index in its B-scan, shape (m,); sorted by (B-scan, A-line).

    Returns:
        The image, uint8 (1 above the threshold), shape (rows, n_z), and the row of each
        A-line in it, increasing, shape (m,).
    """
    first = np.append(True, bscans[1:] != bscans[:-1])  # first A-line of its B-scan
    scan = np.cumsum(first) - 1
    lo = lines[first]
    height = lines[np.append(first[1:], True)] - lo + 2  # span and the empty row
    row = (np.cumsum(height) - height)[scan] + lines - lo[scan]
    mask = np.zeros((int(height.sum()), above.shape[1]), np.uint8)
    mask[row] = above
    return mask, row


def _noise_floor(
    volume: np.ndarray, ksize: tuple[int, int], n_bscans: int, quantile: float, exclude: int
) -> tuple[float, float]:
    """Median and spread (``quantile`` minus median) of the blurred intensity [gray level].

    From every 4th A-line of ``n_bscans`` evenly spaced B-scans, the samples in front of
    each A-line's maximum, up to ``exclude`` samples before it. The OCT looks through air
    (or a clear medium) down to the first surface, so in front of the brightest return
    there is only noise; behind it there may be more than noise: the band of a
    volume-scattering background (tissue) under the tool (docs/oct-localization.md).
    On an A-line of noise alone the maximum falls anywhere, so the front is a random
    share of plain noise.
    """
    idx = np.unique(np.linspace(0, volume.shape[0] - 1, max(1, n_bscans)).round().astype(int))
    lines = np.arange(0, volume.shape[1], NOISE_SAMPLE_STRIDE)
    b = blur_lines(volume, np.repeat(idx, lines.size), np.tile(lines, idx.size), ksize)  # (lines, n_z)
    k = np.arange(b.shape[1])
    front = k[None, :] < b.argmax(axis=1)[:, None] - exclude
    sample = b[front]
    if sample.size == 0:
        sample = b.ravel()
    median, upper = quantiles(sample, (0.5, quantile))
    return float(median), float(upper - median)


def quantiles(sample: np.ndarray, qs: tuple[float, ...]) -> np.ndarray:
    """``np.quantile(sample, qs)`` bit for bit (its default, linear method), in a few passes.

    Non-negative float32 numbers sort as their bit patterns do, so a histogram of the upper
    16 bits (bins 1/128 of their value wide) finds the bin of each order statistic the
    quantiles interpolate between, and only that bin is partitioned: a fifth of the cost
    of partitioning the ~500,000 noise samples whole. numpy interpolates the two order
    statistics itself (``np.quantile`` of the pair at the fractional part of the rank is
    the same arithmetic on the same numbers).

    Args:
        sample: Non-negative float32 values (a blur of 8-bit data), shape (n,), n >= 1.
        qs: Quantiles in [0, 1].

    Returns:
        The quantiles, float64, shape (len(qs),).
    """
    n = sample.size
    key = sample.view(np.int32) >> 16
    counts = np.bincount(key)
    end = np.cumsum(counts)  # samples in the bins up to each
    members: dict[int, np.ndarray] = {}

    def order_statistic(rank: int) -> np.float32:
        b = int(np.searchsorted(end, rank, side="right"))  # the bin holding it
        if b not in members:
            members[b] = sample[key == b]
        r = rank - int(end[b] - counts[b])
        return np.partition(members[b], r)[r]

    out = []
    for q in qs:
        v = (n - 1) * q  # numpy's rank, computed as numpy does
        j = min(math.floor(v), n - 1)
        pair = np.array([order_statistic(j), order_statistic(min(j + 1, n - 1))], dtype=sample.dtype)
        out.append(np.quantile(pair, np.array([v - math.floor(v) if j < n - 1 else 0.0]))[0])
    return np.array(out)


def _first_returns(mask: np.ndarray, min_area: int, bridge: int) -> tuple[np.ndarray, np.ndarray, int]:
    """First above-threshold sample of each A-line after small-component removal.

    Args:
        mask: Thresholded A-lines as in their B-scan, uint8 (nonzero above the threshold),
            shape (rows, n_z): a B-scan, or B-scans stacked by :func:`_stacked`.
        min_area: Smallest kept component [above-threshold samples].
        bridge: Depth dilation before labelling [samples].

    Returns:
        Rows with a return, shape (m,); their first depth index, shape (m,); number of
        components removed.
    """
    x, y, w, h = cv2.boundingRect(mask)  # crop: labelling the full B-scan costs ~10x more
    crop = mask[y : y + h, x : x + w]
    joined = cv2.dilate(crop, np.ones((1, 2 * bridge + 1), np.uint8)) if bridge > 0 else crop
    n_labels, labels = cv2.connectedComponents(joined, connectivity=8)
    on = crop > 0
    label_on = labels[on].astype(np.intp, copy=False)  # cv2's int32 labels, typed as an index
    area = np.bincount(label_on, minlength=n_labels)
    keep = area >= min_area
    keep[0] = False  # background
    removed = int(n_labels - 1 - keep[1:].sum())
    if removed:
        on[on] = keep[label_on]  # the samples above the threshold only, not the whole crop
    first = on.argmax(axis=1)
    has = on[np.arange(h), first]
    return y + np.flatnonzero(has), x + first[has], removed


def _refine_peak(b: np.ndarray, a: np.ndarray, k0: np.ndarray, window: int) -> np.ndarray:
    """Sub-sample depth of the intensity peak within ``window`` samples of ``k0``.

    Args:
        b: Blurred A-lines, shape (n, n_z).
        a: Rows of ``b``, shape (m,).
        k0: Threshold crossing depth indices, shape (m,).
        window: Samples searched [samples].

    Returns:
        Peak depth indices, shape (m,) [samples].
    """
    n_z = b.shape[1]
    ks = np.minimum(k0[:, None] + np.arange(max(1, window)), n_z - 1)
    k = ks[np.arange(a.size), b[a[:, None], ks].argmax(axis=1)]
    y0 = b[a, k].astype(float)
    ym = b[a, np.maximum(k - 1, 0)].astype(float)
    yp = b[a, np.minimum(k + 1, n_z - 1)].astype(float)
    curv = ym - 2 * y0 + yp
    with np.errstate(divide="ignore", invalid="ignore"):
        delta = np.where(curv < 0, 0.5 * (ym - yp) / curv, 0.0)  # vertex of the parabola
    return k + np.clip(delta, -0.5, 0.5)
