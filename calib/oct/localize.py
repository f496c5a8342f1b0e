"""The tool localization pipeline (thesis 5.4, Figure 5.12): OCT volume -> PZ measurement.

0. Fixed-pattern lines and saturated A-lines of the OCT out (:mod:`calib.oct.fixed_pattern`, not in
   the thesis).
1. Surface cloud (:mod:`calib.oct.surface`), the tool apart from a background surface
   (:mod:`calib.oct.background`, not in the thesis) and PCA bounding box
   (:mod:`calib.oct.bbox`): outliers out, initial axis in.
2. Shaft / tip-feature split (:mod:`calib.oct.split`).
3. Cylinder fit of the shaft: the tool axis (:mod:`calib.oct.cylinder`); each half of the
   shaft fitted on its own checks that it is one cylinder (:mod:`calib.oct.bend`, not in the
   thesis).
4. Cumulative-percentage fit along the axis: the tip (:mod:`calib.oct.tip`).

A volume without a tool is a reported non-detection, not an exception.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from calib.oct.background import BackgroundOptions, separate_background
from calib.oct.bbox import BoxOptions, bounding_box
from calib.oct.bend import shaft_bend
from calib.oct.cap import hemisphere_tip, hidden_length
from calib.oct.cylinder import CylinderOptions, fit_cylinder
from calib.oct.errors import LocalizationError
from calib.oct.fixed_pattern import FixedPatternOptions, remove_fixed_pattern, remove_saturated_lines
from calib.oct.split import split_shaft
from calib.oct.surface import SurfaceOptions, extract_surface
from calib.oct.tip import TipOptions, estimate_tip
from calib.oct.volume import OCTVolume

NAN3 = np.full(3, np.nan)
TIP_MODELS = ("thesis", "hemisphere")


@dataclass(frozen=True)
class LocalizationOptions:
    """Settings of :func:`localize`, one group per step plus the quality limits.

    Attributes:
        fixed_pattern: Step 1a0, the removal of fixed-pattern lines.
        surface: Step 1a, surface extraction.
        background: Step 1a', the tool apart from a background surface.
        box: Step 1b, bounding box.
        split_m: Step 2, distance of the dividing plane from the outermost point [m]; with the
            hemisphere model at least the end's length (``cap_length_m``, else
            ``expected_radius_m``, else the fitted radius), so that the rounded end stays out of
            the cylinder fit.
        cylinder: Step 3, cylinder fit.
        tip: Step 4, tip estimate.
        min_points: Fewer surface points than this is a "sparse cloud" (no detection);
            so are fewer tool points above a background.
        min_shaft_points: Fewer shaft points than this is no detection.
        radius_range_m: A fitted radius outside (low, high) is not a tool shaft [m].
        max_rms_m: A cylinder fit RMS above this marks the result poor [m].
        min_tip_points: Fewer points in the tip line fit than this marks it poor.
        border_margin_m: A cloud end within this distance of a face of the scanned box
            (the lateral border, or the top or bottom of the depth range, which a steep
            shaft leaves through) is where the shaft enters the scan [m].
        tip_model: "thesis" (step 4 as published) or "hemisphere" (refine the apex of a
            rounded end of the shaft's radius, :mod:`calib.oct.cap`).
        cap_length_m: With "hemisphere": the end's length along the axis if it is a
            half-ellipsoid rather than a hemisphere [m]; None: the fitted radius.
        expected_radius_m: The tool's known shaft radius, or None. A fitted radius
            further than ``radius_tolerance_m`` from it marks the result poor: the fit
            locked onto something else than the shaft [m].
        radius_tolerance_m: See ``expected_radius_m`` [m].
        min_shaft_length_m: Shaft points spanning less than this along the axis mark
            the result poor: too short a shaft to fix its direction [m].
        max_tip_beyond_m: With "thesis": a tip further than this beyond the outermost
            point along the axis marks the result poor. The end cannot lie beyond every
            point of it seen; step 4 puts it there when an end face is seen nearly
            head-on, its points sharing one d (docs/oct-localization.md) [m].
        cap_tolerance_m: With "hemisphere": a cap fit RMS above this, or an apex further
            than this beyond the farthest cap point than the view can hide
            (:func:`calib.oct.cap.hidden_length`), marks the result poor: the end is not of
            the assumed shape (a flat end's apex lands up to its radius off) [m]. So does
            an apex that a fit of the end's length moves by more than this plus
            ``cap_shape_sigmas`` of its standard error: an end rounded longer or shorter
            than assumed (a 0.4 mm end on a 0.3 mm shaft fits as a hemisphere with 9-11 um
            rms and its apex 33-48 um short).
        cap_shape_sigmas: See ``cap_tolerance_m``: the apex shift must exceed the tolerance
            by this many standard errors, so a view that hardly shows the end's curvature
            (a steep one, a few cap points) does not mark a true end poor.
        max_shaft_bend_rad: The shaft's two halves, each fitted with a cylinder of its own
            (:mod:`calib.oct.bend`), whose axes differ by more than this and by more than
            ``bend_sigmas`` of their standard errors mark the result poor: the shaft is not one
            cylinder (a tapered end reaching into it, a bent tool) [rad].
        max_shaft_taper_m: Likewise halves whose radii differ by more than this and by more
            than ``bend_sigmas`` standard errors: a taper fills the view [m].
        bend_sigmas: See ``max_shaft_bend_rad``.
        max_hidden_share: A view that hides more than this share of the end's length
            (:func:`calib.oct.cap.hidden_length`: a tool within ~22 deg of the lens axis)
            marks the result poor, with either tip model: the hemisphere's apex is then
            extrapolated from the shaft's last points (rendered: 7-10 um off at 22 deg, 13 at
            20, 31 at 15), and the thesis' step 4 lands 380 um behind it at 20 deg.
        min_box_share: The bounding box keeping less than this share of the tool's points
            (those not set aside as background) marks the result poor: a second object in
            view, which the box cuts away (two tools: 47-49 % kept, and one of them returned;
            a single tool: 97.8-99.7 %).
    """

    fixed_pattern: FixedPatternOptions = FixedPatternOptions()
    surface: SurfaceOptions = SurfaceOptions()
    background: BackgroundOptions = BackgroundOptions()
    box: BoxOptions = BoxOptions()
    split_m: float = 0.5e-3
    cylinder: CylinderOptions = CylinderOptions()
    tip: TipOptions = TipOptions()
    min_points: int = 200
    min_shaft_points: int = 100
    radius_range_m: tuple[float, float] = (0.05e-3, 2.5e-3)
    max_rms_m: float = 25e-6
    min_tip_points: int = 20
    border_margin_m: float = 50e-6
    tip_model: str = "thesis"
    cap_length_m: float | None = None
    expected_radius_m: float | None = None
    radius_tolerance_m: float = 25e-6
    min_shaft_length_m: float = 1.0e-3
    max_tip_beyond_m: float = 10e-6
    cap_tolerance_m: float = 25e-6
    cap_shape_sigmas: float = 2.0
    max_hidden_share: float = 0.95
    min_box_share: float = 0.8
    max_shaft_bend_rad: float = math.radians(2.0)
    max_shaft_taper_m: float = 25e-6
    bend_sigmas: float = 5.0

    def __post_init__(self):
        if self.tip_model not in TIP_MODELS:
            raise LocalizationError(f"unknown tip model '{self.tip_model}'; expected one of {', '.join(TIP_MODELS)}")


@dataclass(frozen=True)
class Localization:
    """A PZ measurement from one volume scan, with its quality.

    Attributes:
        detected: A tool was found; otherwise ``tip_m`` and ``axis_m`` are NaN.
        tip_m: Tool tip in {m}, on the fitted axis, shape (3,) [m].
        axis_m: Unit tool axis in {m}, from the shaft towards the tip, shape (3,).
        poor: Detected, but a quality check failed (see ``reason``).
        reason: Why not detected or why poor; "" for a good measurement.
        n_surface: Surface points (step 1a).
        n_background: Of them, points of a background surface (step 1a'; 0 without one).
        n_inliers: Points inside the bounding box (step 1b).
        n_shaft: Shaft points (step 2).
        n_tip_fit: Points kept by the tip line fit (step 4).
        radius_m: Fitted shaft radius [m] (NaN if not fitted).
        rms_m: RMS residual of the cylinder fit [m] (NaN if not fitted).
        shaft_bend_rad: Angle between the axes of the shaft's two halves, each fitted on its
            own (:mod:`calib.oct.bend`) [rad] (NaN if not fitted).
        shaft_taper_m: How much wider the far half's fitted radius is than the near half's
            [m] (NaN likewise).
        d_tip_m: Tip relative to the outermost point along the axis [m] (NaN if none).
        cap_rms_m: With the hemisphere tip model, RMS residual of the cap fit [m] (NaN
            otherwise).
        cap_length_fit_m: With the hemisphere tip model, the end's length along the axis
            that fits its points best (:class:`calib.oct.cap.CapFit`) [m] (NaN otherwise,
            or when the view does not determine it).
        n_fixed_pattern_rows: Depth rows corrected as a fixed pattern (step 1a0).
        n_saturated_lines: A-lines corrected as saturated, bright at every depth (step 1a0).
    """

    detected: bool
    tip_m: np.ndarray = field(default_factory=NAN3.copy)
    axis_m: np.ndarray = field(default_factory=NAN3.copy)
    poor: bool = False
    reason: str = ""
    n_surface: int = 0
    n_background: int = 0
    n_inliers: int = 0
    n_shaft: int = 0
    n_tip_fit: int = 0
    radius_m: float = float("nan")
    rms_m: float = float("nan")
    shaft_bend_rad: float = float("nan")
    shaft_taper_m: float = float("nan")
    d_tip_m: float = float("nan")
    cap_rms_m: float = float("nan")
    cap_length_fit_m: float = float("nan")
    n_fixed_pattern_rows: int = 0
    n_saturated_lines: int = 0

    def to_dict(self) -> dict:
        """JSON-ready dict (arrays as lists, NaN as None)."""
        out = asdict(self)
        for k, v in out.items():
            if isinstance(v, np.ndarray):
                out[k] = [None if not np.isfinite(x) else float(x) for x in v]
            elif isinstance(v, float) and not np.isfinite(v):
                out[k] = None
        return out


def localize(vol: OCTVolume, options: LocalizationOptions = LocalizationOptions()) -> Localization:
    """Tool tip and tool axis in {m} from a volume scan (thesis 5.4).

    Args:
        vol: The volume scan.
        options: Settings.

    Returns:
        The localization; ``detected`` is False, with a reason, for an empty volume,
        a volume without a tool, or a cloud the steps cannot use.
    """
    return localize_each(vol, options, (options.tip_model,))[options.tip_model]


def corrected(vol: OCTVolume, options: LocalizationOptions) -> tuple[OCTVolume, int, int]:
    """The volume the surface is extracted from: fixed-pattern depth rows and saturated A-lines
    removed (step 0, docs/oct-localization.md); also the numbers of each removed."""
    vol, pattern = remove_fixed_pattern(vol, options.fixed_pattern, options.surface.threshold_factor)
    vol, saturated = remove_saturated_lines(vol, options.fixed_pattern)
    return vol, int(pattern.rows.size), len(saturated)


def localize_each(vol: OCTVolume, options: LocalizationOptions, tip_models: tuple[str, ...]) -> dict[str, Localization]:
    """:func:`localize` with each of several tip models, from one pass of the shared steps.

    Steps 1-3 and the thesis' step 4 do not depend on the tip model (``options.tip_model``
    is ignored here), so comparing models costs one pipeline run. A model whose own step
    fails (too few cap points for the hemisphere) is not detected; the others still are.

    Args:
        vol: The volume scan.
        options: Settings.
        tip_models: Names from :data:`TIP_MODELS`.

    Returns:
        One localization per tip model, as :func:`localize` gives it with that model.

    Raises:
        LocalizationError: an unknown tip model, or a volume whose third index (the A-line the
            steps read) is not along the lens axis z (``axes[2] != 2``).
    """
    for model in tip_models:
        if model not in TIP_MODELS:
            raise LocalizationError(f"unknown tip model '{model}'; expected one of {', '.join(TIP_MODELS)}")
    if int(vol.axes[2]) != 2:  # a depth-first volume localized 70 um off, flagged POOR only (the OCT audit)
        raise LocalizationError(f"axes {vol.axes.tolist()}: the localization reads the third index as depth, along "
                                "the lens axis z of the device frame (docs/oct-volume-format.md), so axes[2] must be "
                                "2; reorder the volume's indices")

    def each(loc: Localization) -> dict[str, Localization]:
        return dict.fromkeys(tip_models, loc)

    o = options
    vol, n_pattern, n_saturated = corrected(vol, o)
    counts: dict[str, Any] = dict(n_fixed_pattern_rows=n_pattern, n_saturated_lines=n_saturated)
    cloud = extract_surface(vol, o.surface)
    n_surface = cloud.n_points
    if n_surface == 0:
        if vol.volume.size == 0 or vol.volume.min() == vol.volume.max():
            return each(Localization(False, reason="empty volume: no contrast", **counts))
        reason = f"no tool: nothing above the noise floor (threshold {cloud.threshold:.1f})"
        return each(Localization(False, reason=reason, **counts))
    counts["n_surface"] = n_surface
    if n_surface < o.min_points:
        reason = f"sparse cloud: {n_surface} surface points (< {o.min_points})"
        return each(Localization(False, reason=reason, **counts))
    try:
        sep = separate_background(cloud.index, vol.spacing_m, vol.shape, o.background, o.min_points)
        counts["n_background"] = sep.n_background
        tool_m, tool_index = cloud.points_m[sep.tool], cloud.index[sep.tool]
        box = bounding_box(tool_m, o.box)
        pts, idx = tool_m[box.inliers], tool_index[box.inliers]
        counts["n_inliers"] = box.n_inliers
        margin = o.border_margin_m / vol.spacing_m
        axis, crosses = _orient_by_border(idx, pts, box.axis_guess, vol.shape, o.box.end_length_m, margin)
        # A rounded end reaches its length behind the apex: a split nearer the tip leaves part of it
        # in the cylinder fit (a 1.2 mm hemisphere at 80-90 deg: rms 33-46 um, poor, at the 0.5 mm
        # split; 2.5 um at 1.3 mm: the OCT length audit). With the hemisphere model (a rounded end)
        # the end's length as known, else the radius; the thesis' step 4 keeps its fixed split.
        rounded = "hemisphere" in tip_models
        known = (o.cap_length_m if o.cap_length_m is not None else o.expected_radius_m) if rounded else None
        split = split_shaft(pts, axis, max(o.split_m, known or 0.0))
        counts["n_shaft"] = n_shaft = int(split.shaft.sum())
        if n_shaft < o.min_shaft_points:
            reason = f"too few shaft points: {n_shaft} (< {o.min_shaft_points})"
            return each(Localization(False, reason=reason, **counts))
        cyl = fit_cylinder(pts[split.shaft], axis, o.cylinder)
        if rounded and known is None and cyl.radius_m > o.split_m:  # the same, from the fitted radius
            wider = split_shaft(pts, axis, cyl.radius_m)
            if int(wider.shaft.sum()) >= o.min_shaft_points:
                split = wider
                counts["n_shaft"] = int(split.shaft.sum())
                cyl = fit_cylinder(pts[split.shaft], axis, o.cylinder)
        counts.update(radius_m=cyl.radius_m, rms_m=cyl.rms_m)
        lo, hi = o.radius_range_m
        if not lo < cyl.radius_m < hi:
            reason = f"no tool: fitted radius {cyl.radius_m * 1e3:.3g} mm outside ({lo * 1e3:g}, {hi * 1e3:g}) mm"
            return each(Localization(False, reason=reason, **counts))
        tip = estimate_tip(pts, cyl.axis, cyl.point_m, o.tip)
        bend = shaft_bend(pts[split.shaft], cyl, o.cylinder)
        counts.update(shaft_bend_rad=bend.angle_rad, shaft_taper_m=bend.taper_m)
    except LocalizationError as err:
        return each(Localization(False, reason=str(err), **counts))

    problems = []
    if crosses:
        problems.append("tip at the scan border: the tool crosses the scan")
    if counts["n_inliers"] < o.min_box_share * len(tool_m):
        problems.append(f"the bounding box kept {counts['n_inliers']} of {len(tool_m)} tool points "
                        f"(< {100 * o.min_box_share:g} %): another object in view (a second instrument?)")
    if cyl.rms_m > o.max_rms_m:
        problems.append(f"high fit rms: {cyl.rms_m * 1e6:.1f} um (> {o.max_rms_m * 1e6:g} um)")
    if not cyl.success:
        problems.append("cylinder fit did not converge")
    if o.expected_radius_m is not None and abs(cyl.radius_m - o.expected_radius_m) > o.radius_tolerance_m:
        problems.append(
            f"fitted radius {cyl.radius_m * 1e3:.4f} mm is not the tool's {o.expected_radius_m * 1e3:.4f} mm"
        )
    if bend.exceeds(o.max_shaft_bend_rad, o.max_shaft_taper_m, o.bend_sigmas):
        problems.append(
            f"the shaft is not one cylinder: its halves' axes differ by {math.degrees(bend.angle_rad):.1f} deg "
            f"(limit {math.degrees(o.max_shaft_bend_rad):g}), their radii are {bend.radius_near_m * 1e6:.0f} um "
            f"near the end and {bend.radius_far_m * 1e6:.0f} um behind (limit {o.max_shaft_taper_m * 1e6:g} um "
            "apart): a tapered end reaching into the shaft, or a bent tool"
        )
    shaft_t = (pts[split.shaft] - cyl.point_m) @ cyl.axis
    if shaft_t.size and np.ptp(shaft_t) < o.min_shaft_length_m:
        problems.append(f"short shaft: {np.ptp(shaft_t) * 1e3:.2f} mm visible (< {o.min_shaft_length_m * 1e3:g} mm)")
    if tip.n_fit < o.min_tip_points:
        problems.append(f"few tip points: {tip.n_fit} (< {o.min_tip_points})")
    view = np.eye(3)[vol.axes[2]]  # the A-lines, from the lens into the sample
    hidden = hidden_length(cyl.axis, view, cyl.radius_m, o.cap_length_m)
    length = cyl.radius_m if o.cap_length_m is None else o.cap_length_m
    steep = np.degrees(np.arccos(np.clip(cyl.axis @ view, -1.0, 1.0)))
    out = {}
    for model in tip_models:
        tip_m, cap_rms, cap_length, own = tip.tip_m, float("nan"), float("nan"), []
        if model == "hemisphere":
            try:
                cap = hemisphere_tip(pts, cyl.axis, cyl.point_m, cyl.radius_m, tip.tip_m, o.cap_length_m)
            except LocalizationError as err:
                out[model] = Localization(False, reason=str(err), **counts)
                continue
            tip_m, cap_rms, cap_length = cap.apex_m, cap.rms_m, cap.length_fit_m
            if cap_rms > o.cap_tolerance_m:
                own.append(f"the end is not the assumed rounded shape: cap fit rms {cap_rms * 1e6:.1f} um "
                           f"(> {o.cap_tolerance_m * 1e6:g} um)")
            elif cap.beyond_m > hidden + o.cap_tolerance_m:
                own.append(f"the end is not the assumed rounded shape: the apex lies {cap.beyond_m * 1e6:.0f} um "
                           f"beyond the end seen, which this view hides {hidden * 1e6:.0f} um of (a flat end?)")
            elif abs(cap.apex_shift_m) > o.cap_tolerance_m + o.cap_shape_sigmas * cap.apex_shift_std_m:
                own.append(f"the end is not the assumed rounded shape: {cap.length_fit_m * 1e3:.3f} mm long "
                           f"fits it, not {length * 1e3:.3f} mm, and puts the apex {cap.apex_shift_m * 1e6:+.0f} "
                           f"+/- {cap.apex_shift_std_m * 1e6:.1f} um along the axis (> "
                           f"{o.cap_tolerance_m * 1e6:g} um + {o.cap_shape_sigmas:g} x "
                           f"{cap.apex_shift_std_m * 1e6:.1f} um)")
        elif tip.d_tip_m > o.max_tip_beyond_m:
            own.append(f"tip {tip.d_tip_m * 1e6:.1f} um beyond the outermost point (> {o.max_tip_beyond_m * 1e6:g} "
                       "um): an end face seen head-on biases step 4")
        if hidden > o.max_hidden_share * length:
            own.append(f"steep view: the tool axis {steep:.0f} deg from the lens axis shows "
                       f"{100 * (1 - hidden / length):.0f} % of the end's length (< "
                       f"{100 * (1 - o.max_hidden_share):g} %): the apex is extrapolated")
        out[model] = Localization(
            True,
            tip_m=tip_m,
            axis_m=cyl.axis,
            poor=bool(problems or own),
            reason="; ".join(problems + own),
            n_tip_fit=tip.n_fit,
            d_tip_m=tip.d_tip_m,
            cap_rms_m=cap_rms,
            cap_length_fit_m=cap_length,
            **counts,
        )
    return out


def _orient_by_border(
    index: np.ndarray,
    points: np.ndarray,
    axis: np.ndarray,
    shape: tuple[int, int, int],
    end_length_m: float,
    margin: np.ndarray,
) -> tuple[np.ndarray, bool]:
    """Point the axis away from the end where the shaft enters the scanned box.

    Args:
        index: Sample indices of the points, shape (n, 3) [samples].
        points: The points in {m}, shape (n, 3) [m].
        axis: Unit axis guess (oriented by density), shape (3,).
        shape: Volume shape (n_b, n_a, n_z).
        end_length_m: Length of the end segments tested [m].
        margin: Distance from each face that counts as touching, per index, shape (3,)
            [samples].

    Returns:
        The oriented axis; True if both ends touch the border (the tip is not in view).
    """
    s = points @ axis
    limit = np.array(shape, dtype=float) - 1 - margin
    at_border = np.any((index <= margin) | (index >= limit), axis=1)
    plus = bool(at_border[s > s.max() - end_length_m].any())
    minus = bool(at_border[s < s.min() + end_length_m].any())
    if plus and not minus:
        return -axis, False
    return axis, plus and minus
