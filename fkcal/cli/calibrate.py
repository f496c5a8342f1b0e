"""``fkcal calibrate`` and ``fkcal identifiability``: the calibration library's commands."""

from __future__ import annotations

import argparse
import os
import sys
import tomllib
from typing import TYPE_CHECKING

from fkcal.cli.common import (
    EXIT_NOT_CONVERGED,
    UsageError,
    check_outputs,
    check_parallel_tol,
    console,
    ct_option,
    existing_file,
    floats,
    model_inputs,
    positive_float,
    positive_int,
    seed,
    write_output_json,
)
from fkcal.cli.model import PARALLEL_TOL

if TYPE_CHECKING:
    from calib.identify import CalibrationResult
    from calib.parameters import ParameterLayout

# calib.parameters.PARAMETER_SETS, written here so that --help imports no numerics (a test
# checks they agree).
PARAMETER_SETS = ("ct", "ct+dh", "ct+dh+c")


def fix_option(text: str) -> str | tuple[str, ...]:
    """``--fix``: auto, none, or a comma-separated list of names."""
    if text in ("auto", "none"):
        return text
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise UsageError("--fix: expected auto, none or a comma-separated list of parameter names")
    return names


def bias_option(text: str | None) -> dict[str, float] | None:
    """``--bias NAME=BOUND,...`` [SI] for the variance-bias test (3.50)."""
    import numpy as np

    from calib.robot import MAX_ABS

    if text is None:
        return None
    out = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        if name.strip() in out:
            raise UsageError(f"--bias: {name.strip()!r} is given twice")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise UsageError(f"--bias: expected NAME=BOUND,... in SI units, got {item!r}") from None
        if not sep or not np.isfinite(out[name.strip()]) or out[name.strip()] < 0:
            raise UsageError(f"--bias: expected NAME=BOUND with a finite bound >= 0, got {item!r}")
        if out[name.strip()] > MAX_ABS:
            raise UsageError(f"--bias: {item!r} is not a plausible SI bound (<= {MAX_ABS:g} m or rad)")
    return out


def _sigma(kind: str, std: float | None, digits: int) -> str:
    import numpy as np

    from calib.units import to_display

    if std is None or not np.isfinite(std):
        return "unidentifiable"
    return f"{to_display(kind, std):.{digits}f}"


def parameter_table(result: CalibrationResult, layout: ParameterLayout) -> str:
    """Identified deviations from nominal in the thesis' units (Tables 6.1, 6.2), with the
    CRB-based sigma, the sandwich sigma and (when computed) the bootstrap sigma."""
    from calib.units import format_table, to_display, unit_of

    rows = []
    for name, kind in zip(layout.names, layout.kinds, strict=True):
        k = layout.index[name]
        value, nominal = result.beta[k], result.nominal[k]
        unit = unit_of(kind)
        if kind.startswith("ct_"):
            shown, label = to_display(kind, value), "value"
        else:
            shown, label = to_display(kind, value - nominal), "deviation"
        std = result.std.get(name)
        digits = 6 if unit == "m" else 4
        if name in result.fixed:
            sigmas = ["fixed"] * (3 if result.std_bootstrap is not None else 2)
        else:
            sigmas = [_sigma(kind, std, digits), _sigma(kind, result.std_sandwich.get(name), digits)]
            if result.std_bootstrap is not None:
                sigmas.append(_sigma(kind, result.std_bootstrap.get(name), digits))
        rows.append([name, label, f"{shown:.{digits}f}", *sigmas, unit])
    header = ["param", "", "identified", "1 sigma", "sandwich"]
    if result.std_bootstrap is not None:
        header.append("bootstrap")
    return format_table([*header, "unit"], rows)


def residual_table(result: CalibrationResult) -> str:
    """Residual errors in mm and deg (Tables 6.3, 7.3)."""
    import numpy as np

    from calib.units import format_table

    rows = []
    for which, m in result.residuals.items():
        row = [which, str(m["n"]), f"{m['position_rms_m'] * 1e3:.4f}", f"{m['position_max_m'] * 1e3:.4f}",
               f"{m['position_std_m'] * 1e3:.4f}"]
        if "direction_rms_rad" in m:
            row += [f"{np.rad2deg(m['direction_rms_rad']):.4f}", f"{np.rad2deg(m['direction_max_rad']):.4f}"]
        rows.append(row)
    header = ["points", "n", "rms mm", "max mm", "std mm"]
    if any("direction_rms_rad" in m for m in result.residuals.values()):
        header += ["rms deg", "max deg"]
    return format_table(header, rows)


def free_option(args: argparse.Namespace, robot) -> tuple[str, ...] | None:
    """``--free NAMES`` or ``--free-links L,...`` (every DH/EDH and C parameter of those links)."""
    from calib.parameters import ParameterLayout

    if args.free is not None and args.free_links is not None:
        raise UsageError("--free and --free-links: give one of them")
    if args.free is not None:
        names = tuple(n.strip() for n in args.free.split(",") if n.strip())
        if not names:
            raise UsageError("--free: expected a comma-separated list of parameter names")
        ParameterLayout.for_robot(robot).indices(names)  # names the unknown one
        return names
    if args.free_links is not None:
        try:
            links = {int(v) for v in args.free_links.split(",")}
        except ValueError:
            raise UsageError(f"--free-links: expected comma-separated link numbers, got {args.free_links!r}") from None
        bad = sorted(k for k in links if not 1 <= k <= robot.n_joints)
        if bad:
            raise UsageError(f"--free-links: link {bad[0]} does not exist; this robot has links 1..{robot.n_joints}")
        layout = ParameterLayout.for_robot(robot)
        held = set(layout.parameter_set_fixed(args.params)) if getattr(args, "params", None) else set()
        # A --fix list holds its names among the links' (it was refused as "both freed (--free) and
        # fixed", naming an option not given: audit M).
        listed = getattr(args, "fix", None) not in (None, "auto", "none")
        if listed:
            held |= {n.strip() for n in args.fix.split(",") if n.strip()}
        names = tuple(n for n, j in zip(layout.names, layout.joint_of, strict=True) if j in links and n not in held)
        if not names:
            by = f"--fix {args.fix}" if listed else f"--params {args.params}"
            at = " at the prior's values" if getattr(args, "prior", None) else " at nominal"
            raise UsageError(f"--free-links: {by} holds every parameter of links "
                             f"{','.join(map(str, sorted(links)))}{'' if listed else at}")
        return names
    return None


def cmd_calibrate(args: argparse.Namespace) -> int:
    import numpy as np

    from calib.data import load_measurements
    from calib.identify import CalibrationOptions, calibrate
    from calib.parameters import CT_NAMES, ParameterLayout
    from calib.prior import load_prior
    from calib.robot import load_robot
    from calib.solvers import SolverOptions, Status

    check_outputs({"--out": args.out}, [args.robot, args.data, args.validate, args.prior])
    out = console(args.out)
    robot = load_robot(args.robot)
    data = load_measurements(args.data, robot)
    validation = load_measurements(args.validate, robot) if args.validate else None
    free = free_option(args, robot)
    prior = None if args.prior is None else load_prior(args.prior, robot)
    said = prior.not_converged_warning() if prior is not None else None
    if said:  # before the run, on stderr as well (result.json's warnings carry it too)
        print(f"warning: {said}", file=sys.stderr)
    # A partial calibration holds CT at the prior's value: the generic scheme (7.2.3).
    scheme = args.scheme or ("generic" if free is not None and not all(n in free for n in CT_NAMES) else "nested")
    fix = args.fix if args.fix is not None else ("none" if args.free is not None else "auto")
    options = CalibrationOptions(
        scheme=scheme,
        params=args.params,
        fix=fix_option(fix),
        prior=prior,
        free=free,
        ct_guess=None if args.ct_guess is None else np.array(ct_option(args.ct_guess, "--ct-guess")),
        jacobian=args.jacobian,
        solver=SolverOptions(method=args.solver, damping=args.damping, eps_f=args.eps_f,
                             max_iterations=args.max_iterations),
        loss=args.loss,
        bootstrap=args.bootstrap,
        cv=args.cv,
        seed=args.seed,
    )
    result = calibrate(robot, data, options, validation)
    layout = ParameterLayout.for_robot(robot)
    print(f"robot {robot.name}: {data.n_poses} poses, measurement {robot.measurement.kind}, "
          f"scheme {result.scheme}, {len(result.free)} free parameters", file=out)
    if result.held_at_prior:
        print(f"held at the values of {result.prior_source}: " + ", ".join(result.held_at_prior), file=out)
        print("1 sigma includes their prior uncertainty (std_conditional in result.json: without it)", file=out)
    at_nominal = [n for n in result.fixed if n not in result.held_at_prior]
    if at_nominal:
        print(("held at the prior's values" if result.prior_source else "fixed at nominal") + ": "
              + ", ".join(at_nominal), file=out)
    print(file=out)
    print(parameter_table(result, layout), file=out)
    print(file=out)
    print(residual_table(result), file=out)
    print(file=out)
    print(f"{result.iterations} iterations, {result.time_s * 1e3:.1f} ms ({result.status}); "
          f"variance factor {result.variance_factor:.3g}", file=out)
    c = result.conditioning
    if c.get("scaled_crb_max") is not None:
        cond = c.get("condition_number")
        print(f"conditioning: largest scaled CRB (3.39) {c['scaled_crb_max']:.3g} ({c.get('scaled_crb_worst')}), "
              f"condition number {'singular' if cond is None else f'{cond:.3g}'}", file=out)
    cv = result.cross_validation
    if cv is not None:
        line = f"cross-validation ({cv.folds} folds by configuration): position rms {cv.position_rms_m * 1e3:.4f} mm"
        if cv.direction_rms_rad is not None:
            line += f", direction rms {np.rad2deg(cv.direction_rms_rad):.4f} deg"
        print(line, file=out)
    for warning in result.warnings:
        if warning != said:
            print(f"warning: {warning}", file=out)
    if args.out:
        write_output_json(args.out, "result", result.to_json(), out, n_rows=data.n_poses)
    if result.code is Status.LOCAL_MINIMUM_SUSPECTED:
        print(f"fkcal: local minimum suspected ({result.status}); the result is not a calibration",
              file=sys.stderr)
        return EXIT_NOT_CONVERGED
    if not result.converged:
        print(f"fkcal: the solver did not converge ({result.status}); the result is not a calibration",
              file=sys.stderr)
        return EXIT_NOT_CONVERGED
    return 0


def cmd_identifiability(args: argparse.Namespace) -> int:
    import numpy as np

    from calib.covariance import SCALED_CRB_WARNING
    from calib.data import load_measurements
    from calib.identifiability import analyze, near_parallel_fixed, structural_suggested_fixed, with_symmetry_causes
    from calib.identify import CalibrationOptions, check_joint_sigma, initial_parameters, select_fixed, spread_warning
    from calib.model import CalibrationModel
    from calib.robot import load_robot

    check_outputs({"--json": args.json}, [args.robot, args.data])
    out = console(args.json)
    robot = load_robot(args.robot)
    data = load_measurements(args.data, robot)
    model = CalibrationModel(robot, data)
    layout = model.layout
    nominal_poses = model.poses(layout.nominal_kinematic(robot))
    beta0 = initial_parameters(model, nominal_poses)
    unit = spread_warning(robot, data, nominal_poses)
    if unit:
        print(f"warning: {unit}", file=sys.stderr)
    fixed, _ = select_fixed(model, beta0, CalibrationOptions(params=args.params, fix="none"))
    free = [n for n in layout.names if n not in fixed]
    joint_sigma = None
    if args.joint_sigma is not None:
        joint_sigma = check_joint_sigma(np.array(floats(args.joint_sigma, robot.n_joints, "--joint-sigma")), robot)
    bias = bias_option(args.bias)
    for name in bias or {}:
        if name not in free:
            what = "fixed" if name in fixed else "not a parameter of this robot"
            raise UsageError(f"--bias: '{name}' is {what}; the variance-bias test bounds free parameters "
                             f"({', '.join(free)})")
    structural = structural_suggested_fixed(model, free)
    report = with_symmetry_causes(analyze(model, beta0, free, joint_sigma=joint_sigma, bias_bounds=bias), structural)
    print(f"robot {robot.name}: {data.n_poses} poses, measurement {robot.measurement.kind}, "
          f"{len(free)} parameters analysed", file=out)
    for name, cause in report.redundant.items():
        print(f"redundant  {name}: {cause}", file=out)
    for g in report.dependent:
        print(f"dependent  {{{', '.join(g.names)}}} (nullity {g.nullity}): {g.cause}; fix {', '.join(g.fixed) or '-'}",
              file=out)
    for text in report.unresolved:
        print(f"unresolved {{{text}}}: only CT parameters could be fixed, which is never done automatically", file=out)
    for note in report.notes:
        print(f"note: {note}", file=out)
    print("suggested fixed: " + (", ".join(report.suggested_fixed) or "none"), file=out)
    near, near_notes = near_parallel_fixed(model, beta0, [n for n in free if n not in report.suggested_fixed],
                                           crb_limit=SCALED_CRB_WARNING, joint_sigma=joint_sigma,
                                           scaled_crb=report.scaled_crb)
    for note in near_notes:
        print(f"note: {note}", file=out)
    if len(report.suggested_fixed) > len(structural):
        extra = [n for n in report.suggested_fixed if n not in structural]
        print(f"of them, {len(report.suggested_fixed) - len(structural)} by these data beyond the robot's structure "
              f"(which fixes {len(structural)}: {', '.join(structural) or 'none'}): {', '.join(extra)}; more, and more "
              "varied, poses would identify them", file=out)
    s = report.singular_values
    if s.size:
        print(f"scaled-Jacobian singular values: max {s[0]:.4g}, min {s[-1]:.4g}", file=out)
    worst = sorted(report.scaled_crb.items(), key=lambda kv: -kv[1])[:5]
    if worst:
        print("largest scaled CRB (3.39): " + ", ".join(f"{n} {v:.3g}" for n, v in worst), file=out)
    if report.variance_bias is not None:
        vb = report.variance_bias
        verdict = "lowers" if vb.fix_lowers_mse else "is not shown to lower"
        print(f"variance-bias (3.50): fixing {', '.join(vb.names)} {verdict} every MSE (value {vb.value:.3g})",
              file=out)
    if args.json:
        write_output_json(args.json, "identifiability", {**report.to_json(), "structural_fixed": list(structural),
                                                         "near_parallel_fixed": list(near)}, out)
    return 0


EXPORT_FORMATS = ("toml", "urdf", "mjcf")


def _check_template_options(args: argparse.Namespace) -> None:
    """``--template`` goes with ``--format urdf|mjcf``, ``--base`` and ``--tip``, and they with it.

    Raises:
        UsageError: naming the missing or stray option.
    """
    given = [f"--{k.replace('_', '-')}" for k in ("base", "tip", "parallel_tol") if getattr(args, k) is not None]
    if args.template is None:
        if given:
            raise UsageError(f"{given[0]}: only with --template (the URDF or MJCF to write the calibration into)")
        return
    if args.format not in ("urdf", "mjcf"):
        raise UsageError(f"--template: a template is written with --format urdf or mjcf, not {args.format}")
    if args.base is None or args.tip is None:
        what = "links" if args.format == "urdf" else "bodies"
        raise UsageError(f"--template: needs --base and --tip, the chain's {what} as given to fkcal "
                         f"import-{args.format}")
    if args.parallel_tol is not None:
        check_parallel_tol(args.parallel_tol)
    existing_file(args.template, "--template")


def cmd_export(args: argparse.Namespace) -> int:
    from calib.export import calibrated_robot_mjcf, calibrated_robot_toml, calibrated_robot_urdf, export_notes
    from calib.io import atomic_write_text
    from calib.prior import check_calibrated_from, load_prior
    from calib.robot import load_robot, robot_from_dict

    _check_template_options(args)
    # The template's includes and meshes are inputs too: the output must not replace one.
    template_inputs = model_inputs(args.template, args.format) if args.template else []
    check_outputs({"--out": args.out}, [args.result, args.robot, args.template, *template_inputs])
    out = console(args.out)
    robot = load_robot(args.robot)
    prior = load_prior(args.result, robot)
    check_calibrated_from(prior, robot, args.robot)
    if unconverged := prior.not_converged_warning():
        print(f"warning: {unconverged}", file=sys.stderr)
    for note in export_notes(robot, prior):  # a compliance below zero within the noise, exported as 0
        print(f"note: {args.result}: {note}", file=sys.stderr)
    if args.format == "toml":
        text = calibrated_robot_toml(robot, prior)
        robot_from_dict(tomllib.loads(text), source=args.out)  # what we write reads back
        what = f"robot '{robot.name}' with the DH/EDH and C values of {args.result}"
    elif args.template:
        from calib.export import calibrated_template_mjcf, calibrated_template_urdf

        into = calibrated_template_urdf if args.format == "urdf" else calibrated_template_mjcf
        # Written elsewhere than the template, its relative paths (meshes, includes) are rebased there.
        folder = None if args.out == "-" else os.path.dirname(os.path.abspath(args.out))  # as the user will load it
        exported = into(robot, prior, args.template, args.base, args.tip,
                        PARALLEL_TOL if args.parallel_tol is None else args.parallel_tol, folder)
        for note in exported.notes:
            print(f"note: {note}", file=sys.stderr)
        text = exported.text
        moved = "origins of" if args.format == "urdf" else "poses of"
        what = (f"{args.template} with the DH/EDH values of {args.result}: {moved} "
                f"{', '.join(exported.changed)} rewritten; its FK is the model's within {exported.deviation[0]:.1g} m, "
                f"{exported.deviation[1]:.1g} rad")
    elif args.format == "urdf":
        from calib.urdf_export import unknown_rates_note

        text = calibrated_robot_urdf(robot, prior)
        if (rates := unknown_rates_note(robot)) is not None:
            print(f"note: {args.robot}: {rates}", file=sys.stderr)
        what = f"URDF of robot '{robot.name}' with the DH/EDH values of {args.result}, tools as fixed links"
    else:
        import mujoco

        text = calibrated_robot_mjcf(robot, prior)
        mujoco.MjModel.from_xml_string(text)  # what we write compiles
        what = (f"MJCF of robot '{robot.name}' with the DH/EDH values of {args.result}, tools as sites, "
                "compliance as joint springs (stiffness = 1/C), placeholder inertials")
    if args.out == "-":
        sys.stdout.write(text)
    else:
        atomic_write_text(args.out, text)
        print(f"wrote {args.out} ({what})", file=out)
    if args.format in ("urdf", "mjcf") and not args.template:
        from calib.urdf_export import link_names

        kind = "link" if args.format == "urdf" else "site"
        for tool, name in link_names(robot).items():
            if name != tool:  # a generated name (base, link<i>, flange) or a character a name cannot hold
                print(f"note: tool {tool!r} is written as {kind} {name!r} (base, flange and link1..link"
                      f"{robot.n_joints} name the chain; other characters than letters, digits, '_', '.' and '-' "
                      "become '_')", file=sys.stderr)
    if any(j.compliance for j in robot.joints) and (args.format == "urdf" or args.template):
        fmt = "URDF cannot carry joint compliance" if args.format == "urdf" else "the template's joints are kept"
        print(f"note: {fmt}; the {args.format.upper()} is the rigid calibrated model "
              f"(C is in a comment; use --format {'mjcf' if args.format == 'urdf' else 'mjcf without --template'} "
              "or toml for the compliant model)", file=sys.stderr)
    return 0


def register(sub) -> None:
    """Add ``calibrate`` and ``identifiability`` to the sub-command parsers."""
    c = sub.add_parser("calibrate", help="identify DH, compliance and CT parameters from measured data")
    c.add_argument("--robot", required=True, help="robot.toml")
    c.add_argument("--data", required=True, help="calibration measurements (CSV)")
    c.add_argument("--validate", help="validation measurements (CSV)")
    c.add_argument("--scheme", choices=["nested", "generic"], default=None,
                   help="default nested; generic for a partial calibration that holds CT (--free, --free-links)")
    c.add_argument("--params", choices=list(PARAMETER_SETS), default=None,
                   help="parameter set of Table 6.3 (default: every parameter the robot file defines)")
    c.add_argument("--fix", default=None,
                   help="auto | none | NAME,NAME,... held at nominal (default auto; none with --free)")
    c.add_argument("--prior", help="a previous result.json to start from; with --free, the others are held at its "
                                   "values (partial calibration, 7.2)")
    c.add_argument("--free", help="identify only these parameters: NAME,NAME,...")
    c.add_argument("--free-links", help="identify only the DH/EDH and C parameters of these links: L,L,... "
                                        "(the unidentifiable among them are fixed, --fix auto)")
    c.add_argument("--ct-guess", help="generic scheme: initial CT X,Y,Z,R1,R2,R3 [m, rad]")
    c.add_argument("--solver", choices=["lm", "gn", "scipy"], default="lm")
    c.add_argument("--damping", choices=["marquardt", "identity"], default="marquardt",
                   help="LM damping: lambda*diag(J^T J) (2.37) or lambda*I (2.27)")
    c.add_argument("--jacobian", choices=["exact", "fd"], default="exact")
    c.add_argument("--eps-f", type=positive_float, default=1e-9, help="error-change tolerance (2.26)")
    c.add_argument("--max-iterations", type=positive_int, default=200)
    c.add_argument("--loss", choices=["linear", "huber", "cauchy", "soft_l1"], default="linear",
                   help="robust loss on each pose's residual, scale from the stated sigma (IRLS)")
    c.add_argument("--bootstrap", type=int, default=0, metavar="K",
                   help="bootstrap replicates over configurations for std_bootstrap (0: none)")
    c.add_argument("--cv", type=int, default=0, metavar="K",
                   help="leave-configurations-out K-fold cross-validation of the prediction error (0: none)")
    c.add_argument("--seed", type=seed, default=0, help="seed of the bootstrap and the folds")
    c.add_argument("--out", help="write result.json here (- for stdout)")
    c.set_defaults(func=cmd_calibrate)

    i = sub.add_parser("identifiability", help="find unidentifiable parameters (chapter 3)")
    i.add_argument("--robot", required=True)
    i.add_argument("--data", required=True, help="measured poses (CSV with the measurement columns)")
    i.add_argument("--params", choices=list(PARAMETER_SETS), default=None)
    i.add_argument("--joint-sigma", help="encoder noise per joint q1..qh [rad or m], for V_e (3.3)")
    i.add_argument("--bias", help="variance-bias test (3.50): NAME=BOUND,... [SI]")
    i.add_argument("--json", help="write the report here (- for stdout)")
    i.set_defaults(func=cmd_identifiability)

    e = sub.add_parser("export", help="the calibrated robot (robot.toml, URDF or MJCF) from a result.json")
    e.add_argument("result", help="result.json of fkcal calibrate")
    e.add_argument("--robot", required=True, help="the robot.toml it was calibrated from")
    e.add_argument("--format", choices=EXPORT_FORMATS, default="toml",
                   help="toml: calibrated robot.toml; urdf: rigid kinematics, tools as fixed links; "
                        "mjcf: MuJoCo model, compliance as joint stiffness 1/C")
    e.add_argument("--template", help="with --format urdf|mjcf: the URDF or MJCF the robot file was imported from; "
                                      "only its chain's joint origins / body poses change (names, meshes and the "
                                      "rest kept)")
    e.add_argument("--base", help="with --template: the chain's base link or body (as for import-urdf/-mjcf)")
    e.add_argument("--tip", help="with --template: the chain's last link or body (as for import-urdf/-mjcf)")
    e.add_argument("--parallel-tol", type=positive_float, metavar="SINE",
                   help=f"with --template: as import-urdf's (axes whose angle's sine is below this are parallel; "
                        f"default {PARALLEL_TOL:g})")
    e.add_argument("--out", required=True, help="output file (- for stdout)")
    e.set_defaults(func=cmd_export)
