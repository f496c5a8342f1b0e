"""``fkcal import-urdf``, ``import-mjcf``, ``validate`` and ``compensate``: a robot model in, checked, used."""

from __future__ import annotations

import argparse
import math
import re
import sys

from calib.errors import CalibError
from fkcal.cli.common import (
    EXIT_NOT_CONVERGED,
    MAX_STARTS,
    UsageError,
    bounded_int,
    check_outputs,
    check_parallel_tol,
    console,
    existing_file,
    model_inputs,
    positive_float,
    seed,
    write_output_json,
    write_output_text,
)

# calib.validate.REFIT_CHOICES and calib.compensation.MATCH_CHOICES, written here so that --help
# imports no numerics (tests/test_validate.py checks they agree).
REFIT_CHOICES = ("ct", "ct+tools")
MATCH_CHOICES = ("auto", "P", "PZ", "T")


class UrdfCheckError(CalibError):
    """The imported robot file does not reproduce the URDF's FK (nothing is written)."""


def _residual_line(m: dict) -> str:
    import numpy as np

    text = (f"{m['n']} points: position rms {m['position_rms_m'] * 1e3:.4f} mm, "
            f"max {m['position_max_m'] * 1e3:.4f} mm, std {m['position_std_m'] * 1e3:.4f} mm")
    if "direction_rms_rad" in m:
        text += (f"; tool axis rms {np.rad2deg(m['direction_rms_rad']):.4f} deg, "
                 f"max {np.rad2deg(m['direction_max_rad']):.4f} deg")
    return text


def cmd_validate(args: argparse.Namespace) -> int:
    import numpy as np

    from calib.data import load_measurements
    from calib.identify import spread_warning
    from calib.parameters import ct_from_transform
    from calib.robot import load_robot
    from calib.validate import VALIDATION_FORMAT, validate_model

    check_outputs({"--out": args.out}, [args.model, args.data])
    out = console(args.out)
    existing_file(args.model, "--model")
    robot = load_robot(args.model)
    data = load_measurements(args.data, robot)
    v = validate_model(robot, data, args.refit)
    for warning in (*v.warnings, spread_warning(robot, data)):
        if warning:
            print(f"warning: {warning}", file=sys.stderr)
    print(f"model {args.model} on {args.data} (measurement {robot.measurement.kind}), re-fitted: {args.refit}",
          file=out)
    print("validation " + _residual_line(v.metrics), file=out)
    ct = ct_from_transform(v.T_cmm_base, robot.measurement.euler)
    print(f"re-registered T_cmm_base: translation {', '.join(f'{x:.6f}' for x in ct[:3])} m, "
          f"rotation ({robot.measurement.euler}) {', '.join(f'{np.rad2deg(x):.4f}' for x in ct[3:])} deg", file=out)
    for name in v.refitted_tools:
        std = v.tool_shift_std_m.get(name, math.nan)
        print(f"tool {name}: moved {v.tool_shift_m[name] * 1e3:.4f} mm (offset standard error {std * 1e3:.2g} mm), "
              "turned "
              f"{np.rad2deg(v.tool_rotation_rad[name]):.4f} deg from the model's", file=out)
    if args.out:
        write_output_json(args.out, VALIDATION_FORMAT, v.to_json(robot, str(args.model), str(args.data)), out)
    return 0


FK_CHECK_SAMPLES = 200
FK_CHECK_TOL = 1e-9  # m and rad
PARALLEL_TOL = 1e-9  # calib.urdf_import.PARALLEL_TOL (not imported: the parser is built without numpy)


def tool_option(items: list[str] | None) -> dict[str, str]:
    """``--tool NAME=LINK`` (repeatable) as {name: link}."""
    out: dict[str, str] = {}
    for item in items or []:
        name, sep, link = item.partition("=")
        if not sep or not name.strip() or not link.strip():
            raise UsageError(f"--tool: expected NAME=LINK, got {item!r}")
        if name.strip() in out:
            raise UsageError(f"--tool: tool name {name.strip()!r} given twice")
        out[name.strip()] = link.strip()
    return out


def compliance_option(text: str) -> tuple[int, ...] | str:
    """``--compliance``: none, all (every revolute joint) or 1-based joint numbers J,J,..."""
    if text in ("none", "all"):
        return text
    try:
        return tuple(int(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"--compliance: expected none, all or joint numbers like 2,3,4; got {text!r}") from None


def cmd_import_urdf(args: argparse.Namespace) -> int:
    return _import_chain(args, "urdf")


def cmd_import_mjcf(args: argparse.Namespace) -> int:
    return _import_chain(args, "mjcf")


def _import_chain(args: argparse.Namespace, source_format: str) -> int:
    """``import-urdf`` / ``import-mjcf``: the robot file, checked against the source's own FK
    (yourdfpy, MuJoCo) before it is written."""
    import tomllib

    import numpy as np

    from calib.kinematics import tool_poses
    from calib.parameters import ParameterLayout, ct_from_transform
    from calib.robot import MeasurementSpec, robot_from_dict, robot_to_toml

    source = args.urdf if source_format == "urdf" else args.mjcf
    check_outputs({"--out": args.out}, [source, *model_inputs(source, source_format)])  # its meshes too
    check_parallel_tol(args.parallel_tol)
    out = console(args.out)
    existing_file(source, source_format)
    choice = compliance_option(args.compliance)
    tools = tool_option(args.tool)
    options = dict(name=args.name, extended=args.extended, measurement=MeasurementSpec(kind=args.measurement),
                   parallel_tol=args.parallel_tol, hayati=args.hayati)

    def load(compliance: tuple[int, ...]):
        if source_format == "urdf":
            from calib.urdf_import import import_urdf, urdf_fk

            imported = import_urdf(source, args.base, args.tip, tools, compliance=compliance, **options)
            links = list(tools.values()) or [args.tip]
            return imported, lambda q: urdf_fk(source, args.base, links, imported.joint_names, q)
        from calib.mjcf_import import frame_poses, import_mjcf

        imported, chain, frames = import_mjcf(source, args.base, args.tip, tools, compliance=compliance, **options)
        return imported, lambda q: frame_poses(chain, frames, q)

    first, fk = load(())
    if choice == "all":
        comp = tuple(i for i, j in enumerate(first.robot.joints, start=1) if j.kind == "revolute")
    else:
        comp = () if isinstance(choice, str) else choice
    imp, fk = (first, fk) if not comp else load(comp)
    euler = imp.robot.measurement.euler
    ct = ct_from_transform(imp.T_base_frame0, euler)
    ct_text = ",".join(repr(float(v)) for v in ct)
    base_kind, joint_kind = ("link", "URDF joint") if source_format == "urdf" else ("body", "MJCF joint")
    header = [
        f"# Imported by fkcal import-{source_format} from {source}: chain {args.base} -> {args.tip}, "
        f"joints q1..q{len(imp.joint_names)} = {', '.join(imp.joint_names)}.",
        f"# Fixed base transform T_{args.base}_frame0 ({source_format.upper()} base {base_kind} -> DH frame 0) = "
        + str([[float(v) for v in row] for row in imp.T_base_frame0]),
        f"# If the device frame is the {source_format.upper()} base {base_kind}, the CT prior is: --ct-guess {ct_text}",
        *[f"# {note}" for note in imp.notes],
        "",
    ]
    # URDF/MJCF names and paths may hold control characters (a newline would end the comment): escaped
    header = [re.sub(r"[\x00-\x1f\x7f]", lambda m: f"\\x{ord(m.group()):02x}", line) for line in header]
    text = "\n".join(header) + robot_to_toml(imp.robot)
    robot = robot_from_dict(tomllib.loads(text), source=f"the robot file of {source}")  # what we write reads back
    # The check: FK of the written robot file against the source's own FK (yourdfpy, MuJoCo).
    rng = np.random.default_rng(0)
    lo, hi = robot.joint_limits.T
    q = rng.uniform(lo, hi, (FK_CHECK_SAMPLES, robot.n_joints))
    ref = fk(q)
    beta = ParameterLayout.for_robot(robot).nominal(robot)[: ParameterLayout.for_robot(robot).n_kin]
    err_p = err_r = 0.0
    for k in range(len(robot.tools)):
        poses = tool_poses(robot, beta, q, None, np.full(len(q), k))
        p = poses.p @ imp.T_base_frame0[:3, :3].T + imp.T_base_frame0[:3, 3]
        R = imp.T_base_frame0[:3, :3] @ poses.R
        err_p = max(err_p, float(np.abs(p - ref[:, k, :3, 3]).max()))
        dR = np.linalg.norm(R - ref[:, k, :3, :3], axis=(1, 2)) / np.sqrt(8)
        err_r = max(err_r, float((2 * np.arcsin(np.clip(dR, 0, 1))).max()))
    print(f"robot {robot.name}: {robot.n_joints} joints ({', '.join(j.kind for j in robot.joints)}) from "
          f"{source}, {args.base} -> {args.tip}", file=out)
    tilted = any(j.hayati for j in robot.joints)  # a beta column for Hayati's tilts (--hayati)
    rows = [[f"{i}", name, j.kind, f"{j.d:.6f}", f"{np.rad2deg(j.theta):.4f}", f"{j.a:.6f}",
             f"{np.rad2deg(j.alpha):.4f}",
             *([f"{np.rad2deg(j.beta):.4f}" if j.beta is not None and j.hayati else ""] if tilted else []),
             f"[{j.limits[0]:.4g}, {j.limits[1]:.4g}]"]
            for i, (name, j) in enumerate(zip(imp.joint_names, robot.joints, strict=True), start=1)]
    from calib.units import format_table

    print(format_table(["i", joint_kind, "kind", "d m", "theta deg", "a m", "alpha deg",
                        *(["beta deg"] if tilted else []), "limits"], rows), file=out)
    for note in imp.notes:
        print(f"note: {note}", file=out)
    frames = "the links after the last joint" if source_format == "urdf" else "the sites/bodies after the last joint"
    print(f"tools: {', '.join(t.name for t in robot.tools)} ({frames})", file=out)
    print(f"fixed base transform {args.base} -> DH frame 0: translation "
          f"{', '.join(f'{v:.6f}' for v in ct[:3])} m, rotation ({euler}) "
          f"{', '.join(f'{np.rad2deg(v):.4f}' for v in ct[3:])} deg", file=out)
    print(f"  the CT prior when the device frame is {args.base}: --ct-guess {ct_text}", file=out)
    tol_p, tol_r = FK_CHECK_TOL + imp.approximation[0], FK_CHECK_TOL + imp.approximation[1]
    allowed = "" if imp.approximation == (0.0, 0.0) else (f" (allowed {tol_p:.2e} m, {tol_r:.2e} rad: axes taken "
                                                         f"as parallel within --parallel-tol {args.parallel_tol:g})")
    checker = "yourdfpy" if source_format == "urdf" else "MuJoCo"
    print(f"FK check against the {source_format.upper()} ({checker}, {FK_CHECK_SAMPLES} random joint values): "
          f"max position error {err_p:.2e} m, max rotation error {err_r:.2e} rad{allowed}", file=out)
    if not (err_p <= tol_p and err_r <= tol_r):
        raise UrdfCheckError(f"{source}: the imported robot's FK differs from the {source_format.upper()}'s by "
                             f"{err_p:.3g} m / {err_r:.3g} rad (> {tol_p:.3g} m / {tol_r:.3g} rad); not written")
    write_output_text(args.out, text, out)
    return 0


def cmd_compensate(args: argparse.Namespace) -> int:
    import numpy as np

    from calib.compensation import compensate, compensation_csv, far_from_nominal, load_targets
    from calib.robot import load_robot

    check_outputs({"--out": args.out}, [args.model, args.nominal, args.targets])
    out = console(args.out)
    existing_file(args.model, "--model")
    existing_file(args.nominal, "--nominal")
    model = load_robot(args.model)
    nominal = load_robot(args.nominal)
    targets = load_targets(args.targets, nominal)
    comp = compensate(model, nominal, targets, args.match, n_starts=args.starts, seed=args.seed,
                      position_tol=args.position_tol, angle_tol=args.angle_tol)
    what = "joint values of the nominal model" if targets.kind == "joints" else "Cartesian poses (base frame)"
    print(f"{targets.n} targets ({what}) from {args.targets}; matched: {comp.match}; "
          f"calibrated model {args.model}", file=out)
    if comp.uncompensated_error_m is not None:
        e = comp.uncompensated_error_m
        print(f"uncompensated (nominal joint values on the calibrated model): tool position error rms "
              f"{np.sqrt(np.mean(e**2)) * 1e3:.4f} mm, max {e.max() * 1e3:.4f} mm", file=out)
    print(f"compensated: IK reached {int(comp.success.sum())}/{targets.n}; residual max "
          f"{comp.position_error_m.max():.3g} m, {comp.angle_error_rad.max():.3g} rad", file=out)
    failed = np.flatnonzero(~comp.success)
    if failed.size:
        lines = ", ".join(str(r) for r in targets.lines[failed[:10]])
        rank = 6
        if comp.match == "T" and args.match == "auto" and targets.q is not None:
            from calib.compensation import pose_rank

            rank = pose_rank(nominal)
        hint = ("" if rank == 6 else
                f"; the nominal chain's pose Jacobian has rank {rank} at random joint values, below 6 (dependent "
                f"axes), so it reaches no full pose: --match auto chose T for its {model.n_joints} joints; --match PZ "
                "or P matches what it can")
        print(f"warning: IK missed its tolerance at target row(s) {lines}"
              f"{' ...' if failed.size > 10 else ''} (see the success column){hint}", file=sys.stderr)
    far, dq = far_from_nominal(comp, targets, model)
    if far.any():
        k = int(np.argmax(np.where(far, np.abs(dq).max(axis=1), -1.0)))
        j = int(np.argmax(np.abs(dq[k])))
        unit = "m" if model.joints[j].kind == "prismatic" else "rad"
        rows = ", ".join(str(r) for r in targets.lines[np.flatnonzero(far)[:10]])
        print(f"warning: the compensated joints are far from the nominal ones at target row(s) {rows}"
              f"{' ...' if far.sum() > 10 else ''} (up to {abs(dq[k, j]):.3g} {unit} on q{j + 1}, row "
              f"{targets.lines[k]}): a target near a singularity of the calibrated model, or another IK "
              f"branch; check them before commanding the robot", file=sys.stderr)
    text = compensation_csv(comp, targets)
    write_output_text(args.out, text, out)
    if failed.size:
        print(f"fkcal: {failed.size} of {targets.n} targets not reached (success 0 in {args.out})", file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return 0


def _chain_options(parser, default_name: str) -> None:
    """The options import-urdf and import-mjcf share."""
    parser.add_argument("--name", help=f"robot name (default: {default_name})")
    parser.add_argument("--extended", action="store_true",
                        help="give the last joint extended-DH b = beta = 0 (5.12), for calibration (default: off)")
    parser.add_argument("--compliance", default="none",
                        help="compliant revolute joints: none, all, or joint numbers like 2,3,4")
    parser.add_argument("--measurement", choices=["P", "PZ", "T"], default="P",
                        help="measurement kind of the device (noise levels at the robot file's defaults)")
    parser.add_argument("--parallel-tol", type=positive_float, default=PARALLEL_TOL, metavar="SINE",
                        help="take joint axes whose angle's sine is below this as parallel, at most 0.1 (DH is "
                             "singular near parallel axes); their tilt across the common normal is then dropped "
                             "from the model, and the FK check allows what it moves (default: %(default)g, exact)")
    parser.add_argument("--hayati", action="store_true",
                        help="give every joint whose axis and the next's are within 0.05 (sine) of parallel "
                             "Hayati's beta (d = 0 there), exact: their tilt can then be calibrated (default: off)")
    parser.add_argument("--out", required=True, help="robot.toml to write (- for stdout)")


def register(sub) -> None:
    """Add ``import-urdf``, ``import-mjcf``, ``validate`` and ``compensate`` to the sub-command parsers."""
    u = sub.add_parser("import-urdf", help="a robot.toml from a URDF chain (common-normal DH construction)")
    u.add_argument("urdf", help="the URDF file (meshes are not loaded)")
    u.add_argument("--base", required=True, help="the base link (the DH chain starts at its first moving joint)")
    u.add_argument("--tip", required=True, help="the link at the end of the chain")
    u.add_argument("--tool", action="append", metavar="NAME=LINK",
                   help="a tool frame: a link rigidly attached after the last joint (repeatable; "
                        "default: one tool at --tip)")
    _chain_options(u, "the URDF's")
    u.set_defaults(func=cmd_import_urdf)

    m = sub.add_parser("import-mjcf", help="a robot.toml from an MJCF (MuJoCo) chain (common-normal DH construction)")
    m.add_argument("mjcf", help="the MJCF file (compiled by MuJoCo: its meshes and includes must be readable)")
    m.add_argument("--base", required=True, help="the base body (the DH chain starts at its first moving joint)")
    m.add_argument("--tip", required=True, help="the body at the end of the chain")
    m.add_argument("--tool", action="append", metavar="NAME=FRAME",
                   help="a tool frame: a site (else a body) rigidly attached after the last joint (repeatable; "
                        "default: one tool at --tip)")
    _chain_options(m, "the model's")
    m.set_defaults(func=cmd_import_mjcf)

    v = sub.add_parser("validate", help="check a calibrated model on data from another set-up (CT re-registered)")
    v.add_argument("--model", required=True, help="calibrated robot.toml (fkcal export)")
    v.add_argument("--data", required=True, help="measurements from the new set-up (CSV)")
    v.add_argument("--refit", choices=REFIT_CHOICES, default="ct",
                   help="ct: device transform in closed form; ct+tools: also the tool frames the data uses "
                        "(position; PZ adds the z-axis tilt, T the full rotation)")
    v.add_argument("--out", help="write the validation JSON (fkcal.validation/1) here (- for stdout)")
    v.set_defaults(func=cmd_validate)

    c = sub.add_parser("compensate", help="joint values on the calibrated model that reach the nominal targets")
    c.add_argument("--model", required=True, help="calibrated robot.toml (fkcal export)")
    c.add_argument("--nominal", required=True, help="the nominal robot.toml the controller runs")
    c.add_argument("--targets", required=True,
                   help="CSV: q1..qh (nominal joint values) or px,py,pz [zx,zy,zz [xx,xy,xz]] (base frame); "
                        "optional tau1..tauh, tool")
    c.add_argument("--match", choices=MATCH_CHOICES, default="auto",
                   help="joint targets: reach the nominal tool point (P), point and z axis (PZ) or full pose (T); "
                        "auto: T with >= 6 joints, PZ with 5, else P")
    c.add_argument("--starts", type=bounded_int(MAX_STARTS, "starts"), default=8, help="IK starts per target")
    c.add_argument("--seed", type=seed, default=0, help="seed of the random IK starts")
    c.add_argument("--position-tol", type=positive_float, default=1e-9, help="IK success tolerance [m]")
    c.add_argument("--angle-tol", type=positive_float, default=1e-9, help="IK success tolerance [rad]")
    c.add_argument("--out", required=True, help="joints CSV to write (- for stdout)")
    c.set_defaults(func=cmd_compensate)
