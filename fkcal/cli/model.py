"""``fkcal import-urdf``, ``fkcal validate`` and ``fkcal compensate``: a robot model in, checked, used."""

from __future__ import annotations

import argparse

import numpy as np

from calib.robot import load_robot
from fkcal.cli.common import check_outputs, console, existing_file, write_output_json


def _residual_line(m: dict) -> str:
    text = (f"{m['n']} points: position rms {m['position_rms_m'] * 1e3:.4f} mm, "
            f"max {m['position_max_m'] * 1e3:.4f} mm, std {m['position_std_m'] * 1e3:.4f} mm")
    if "direction_rms_rad" in m:
        text += (f"; tool axis rms {np.rad2deg(m['direction_rms_rad']):.4f} deg, "
                 f"max {np.rad2deg(m['direction_max_rad']):.4f} deg")
    return text


def cmd_validate(args: argparse.Namespace) -> int:
    from calib.data import load_measurements
    from calib.parameters import ct_from_transform
    from calib.validate import VALIDATION_FORMAT, validate_model

    check_outputs({"--out": args.out}, [args.model, args.data])
    out = console(args.out)
    existing_file(args.model, "--model")
    robot = load_robot(args.model)
    data = load_measurements(args.data, robot)
    v = validate_model(robot, data, args.refit)
    print(f"model {args.model} on {args.data} (measurement {robot.measurement.kind}), re-fitted: {args.refit}",
          file=out)
    print("validation " + _residual_line(v.metrics), file=out)
    ct = ct_from_transform(v.T_cmm_base, robot.measurement.euler)
    print(f"re-registered T_cmm_base: translation {', '.join(f'{x:.6f}' for x in ct[:3])} m, "
          f"rotation ({robot.measurement.euler}) {', '.join(f'{np.rad2deg(x):.4f}' for x in ct[3:])} deg", file=out)
    for name in v.refitted_tools:
        print(f"tool {name}: moved {v.tool_shift_m[name] * 1e3:.4f} mm, turned "
              f"{np.rad2deg(v.tool_rotation_rad[name]):.4f} deg from the model's", file=out)
    if args.out:
        write_output_json(args.out, VALIDATION_FORMAT, v.to_json(robot, str(args.model), str(args.data)))
        print(f"wrote {args.out}", file=out)
    return 0


def register(sub) -> None:
    """Add ``import-urdf``, ``validate`` and ``compensate`` to the sub-command parsers."""
    from calib.validate import REFIT_CHOICES

    v = sub.add_parser("validate", help="check a calibrated model on data from another set-up (CT re-registered)")
    v.add_argument("--model", required=True, help="calibrated robot.toml (fkcal export)")
    v.add_argument("--data", required=True, help="measurements from the new set-up (CSV)")
    v.add_argument("--refit", choices=REFIT_CHOICES, default="ct",
                   help="ct: device transform in closed form (default); ct+tools: also the tool frames the data uses "
                        "(position; PZ adds the z-axis tilt, T the full rotation)")
    v.add_argument("--out", help="write the validation JSON (fkcal.validation/1) here (- for stdout)")
    v.set_defaults(func=cmd_validate)
