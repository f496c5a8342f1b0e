"""``fkcal localize`` and ``fkcal oct-precision``: OCT tool localization (thesis 5.4, 7.1.1)."""

from __future__ import annotations

import argparse
import math

from fkcal.cli.common import UsageError, check_outputs, console, positive_float, seed, write_output_json


def _check_tool_size(vol, args: argparse.Namespace) -> None:
    """``--cap-length`` and ``--tool-radius`` [m] between a voxel and the scan's extent.

    Raises:
        UsageError: a length no tool in this scan can have (a unit mistake: mm or um given as m).
    """
    voxel = float(min(vol.spacing_m))
    extent = float(max(s * n for s, n in zip(vol.spacing_m, vol.shape, strict=True)))
    for option, value in (("--cap-length", args.cap_length), ("--tool-radius", args.tool_radius)):
        if value is not None and not voxel <= value <= extent:
            raise UsageError(f"{option} {value:g}: expected a length in metres between the scan's voxel "
                             f"({voxel * 1e6:.3g} um) and its extent ({extent * 1e3:.3g} mm); millimetres or "
                             "micrometres given as metres?")


def cmd_localize(args: argparse.Namespace) -> int:
    from calib.oct import LocalizationOptions, load_volume, localize

    if args.png == "-":
        raise UsageError("--png: expected a file path (the picture is not written to standard output)")
    check_outputs({"--png": args.png, "--json": args.json}, [args.scan])
    out = console(args.json)
    vol = load_volume(args.scan)
    if args.png and vol.volume.size == 0:
        raise UsageError(f"--png: {args.scan} holds no samples (shape {vol.shape}): no B-scan to draw")
    if args.cap_length is not None and args.tip_model != "hemisphere":
        raise UsageError("--cap-length: only with --tip-model hemisphere (the thesis' step 4 fits no rounded end)")
    _check_tool_size(vol, args)
    options = LocalizationOptions(tip_model=args.tip_model, cap_length_m=args.cap_length,
                                  expected_radius_m=args.tool_radius)
    loc = localize(vol, options)
    if loc.n_fixed_pattern_rows:
        print(f"fixed pattern: {loc.n_fixed_pattern_rows} depth rows bright in every A-line were corrected "
              "(docs/oct-localization.md, step 1a0)", file=out)
    if loc.n_saturated_lines:
        print(f"saturation: {loc.n_saturated_lines} A-lines bright at every depth were corrected "
              "(docs/oct-localization.md, step 1a0)", file=out)
    if loc.detected:
        tip = ", ".join(f"{v * 1e3:.4f}" for v in loc.tip_m)
        axis = ", ".join(f"{v:.6f}" for v in loc.axis_m)
        print(f"{args.scan}: tip [{tip}] mm, axis [{axis}] in the device frame ({args.tip_model} tip model)", file=out)
        if loc.n_background:
            print(f"background: {loc.n_background} of the {loc.n_surface} surface points lie on a smooth surface "
                  f"below the tool and were set aside", file=out)
        print(f"quality: {loc.n_surface} surface points, {loc.n_shaft} on the shaft, radius "
              f"{loc.radius_m * 1e3:.4f} mm, cylinder fit rms {loc.rms_m * 1e6:.1f} um"
              + (f"; POOR: {loc.reason}" if loc.poor else ""), file=out)
    else:
        print(f"{args.scan}: no tool detected ({loc.reason})", file=out)
    if args.png:
        from calib.oct.draw import bscan_overlay_png

        print(f"wrote {bscan_overlay_png(vol, loc, args.png, options)}", file=out)
    if args.json:  # with the options it ran with, so a row can be reproduced
        write_output_json(args.json, "localization", {**loc.to_dict(), "tip_model": args.tip_model,
                                                      "cap_length_m": args.cap_length,
                                                      "tool_radius_m": args.tool_radius}, out)
    return 0


def cmd_oct_precision(args: argparse.Namespace) -> int:
    from dataclasses import replace

    import numpy as np

    from sim.devices.oct import OCTDevice
    from sim.studies.precision import precision_test

    if not 2 <= args.n <= 10_000:
        raise UsageError(f"--n: expected 2 to 10,000 scans, got {args.n}")
    if not (math.isfinite(args.phi_deg) and 0 <= args.phi_deg <= 90):
        raise UsageError(f"--phi-deg: expected an angle in [0, 90] deg, got {args.phi_deg}")
    if args.json == "":
        raise UsageError("--json '': expected a file name (or - for stdout)")
    check_outputs({"--json": args.json}, [])  # before the scans: a folder, a path under a file
    out = console(args.json)
    device = OCTDevice()  # its localization's tool values (cap length, radius) with the tip model asked for
    device = replace(device, localization=replace(device.localization, tip_model=args.tip_model))
    if args.unmodeled != "default":  # the scanner of the IRISS scene's preset
        from sim.studies.simulate import SimulateOptions, load_scene

        _, world = load_scene(SimulateOptions("iriss", unmodeled=args.unmodeled))
        if world.unmodeled.oct_scan is not None:
            device = replace(device, settings=replace(device.settings, scan=world.unmodeled.oct_scan))
    result = precision_test(n=args.n, seed=args.seed, phi_deg=args.phi_deg, device=device, background=args.background)
    result["unmodeled"] = args.unmodeled
    for res in (result, result["other_tip_model"]):
        model = res.get("tip_model", args.tip_model)
        if res["n"] == 0:
            print(f"{model}: no detection in {res['n_scans']} scans"
                  + (f" that is not POOR ({res['n_poor']} POOR)" if res["n_poor"] else ""), file=out)
            continue
        left = f" ({res['n_poor']} POOR, left out)" if res["n_poor"] else ""
        print(f"{model} tip model, {res['n']}/{res['n_scans']} scans{left} at {args.phi_deg:g} deg"
              + (", over tissue" if args.background == "tissue" else "") + ": scatter rms tip "
              f"{res['tip_scatter_rms_m'] * 1e6:.1f} um, axis {np.rad2deg(res['axis_scatter_rms_rad']):.4f} deg; "
              f"bias tip {res['tip_bias_m'] * 1e6:.1f} um ({res['tip_bias_along_axis_m'] * 1e6:+.1f} along the "
              f"axis), axis {np.rad2deg(res['axis_bias_rad']):.4f} deg (thesis 7.1.1: 15 um, 0.035 deg rms)",
              file=out)
    if args.json:
        write_output_json(args.json, "oct-precision", result, out)
    return 0


def register(sub) -> None:
    """Add ``localize`` and ``oct-precision`` to the sub-command parsers."""
    lo = sub.add_parser("localize", help="tool tip and axis from an OCT volume scan (thesis 5.4)")
    lo.add_argument("scan", help="volume .npz (docs/oct-volume-format.md)")
    lo.add_argument("--png", help="draw the B-scan through the tip with the surface and the fitted axis")
    lo.add_argument("--tip-model", choices=["thesis", "hemisphere"], default="thesis",
                    help="tip from the thesis' step 4, or a hemisphere fit (unbiased on a rounded end)")
    lo.add_argument("--cap-length", type=positive_float, metavar="M",
                    help="with --tip-model hemisphere: the rounded end's length along the axis [m] (default: the "
                         "fitted radius, a hemisphere)")
    lo.add_argument("--tool-radius", type=positive_float, metavar="M",
                    help="the tool's known shaft radius [m]: a fitted radius further than 25 um from it marks the "
                         "scan POOR (default: not checked)")
    lo.add_argument("--json", help="write the localization here (- for stdout)")
    lo.set_defaults(func=cmd_localize)

    op = sub.add_parser("oct-precision", help="the OCT precision test of 7.1.1 on synthetic scans")
    op.add_argument("--n", type=int, default=30, help="number of scans (2 to 10,000)")
    op.add_argument("--seed", type=seed, default=0, help="seed of the scan noise")
    op.add_argument("--phi-deg", type=float, default=67.0, help="tool axis angle to the lens axis [deg]")
    op.add_argument("--tip-model", choices=["thesis", "hemisphere"], default="hemisphere",
                    help="tip from the thesis' step 4, or a hemisphere fit (the other is reported too)")
    op.add_argument("--unmodeled", choices=["default", "thesis-like"], default="default",
                    help="thesis-like: the OCT scanner imperfections of the IRISS scene's preset (world.toml)")
    op.add_argument("--background", choices=["none", "tissue"], default="none",
                    help="tissue: scan the tool 1 mm above a volume-scattering eye wall (sim/devices/oct_medium.py)")
    op.add_argument("--json", help="write the figures here (- for stdout)")
    op.set_defaults(func=cmd_oct_precision)
