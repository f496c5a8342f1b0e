"""``fkcal design``: optimal experiment design (thesis chapter 4, 7.1, 7.2.2; docs/design.md).

``register(subparsers)`` adds the sub-command; ``run(args)`` designs, writes ``poses.csv``
(``q1..qh,tool``) and optionally ``design.json``, prints a short summary and returns 0.
Bad input raises :class:`calib.errors.CalibError` subclasses (the caller exits with 2).
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from fkcal.cli.calibrate import fix_option
from fkcal.cli.common import (
    MAX_POINTS,
    UsageError,
    bounded_int,
    check_outputs,
    console,
    ct_option,
    floats,
    model_inputs,
    nonnegative_int,
    positive_int,
    seed,
    write_output_json,
    write_output_text,
)

if TYPE_CHECKING:
    import numpy as np

    from calib.robot import Robot


def register(subparsers) -> None:
    """Add the ``design`` sub-command to an argparse sub-parser collection."""
    p = subparsers.add_parser(
        "design",
        help="optimal calibration poses (D/A/E-optimal, pool or point-by-point)",
        description="Design N calibration poses: relaxed pool design with rounding and exchange, or the thesis' "
        "point-by-point search under design.toml constraints (docs/design.md).",
    )
    p.add_argument("--robot", required=True, help="robot.toml")
    p.add_argument("--pool", help="candidate CSV: q1..qh[,tool][,tau1..tauh]; extra columns ignored")
    p.add_argument("--constraints", help="design.toml: joint limits, workspace box, tool angle, facing, spread")
    p.add_argument("--pool-size", type=positive_int,
                   help="candidates generated without --pool: the pool method's pool, the poses the point "
                        "method screens for its starts (default: 3000 and 300)")
    p.add_argument("--n", type=bounded_int(MAX_POINTS, "poses"), required=True, help="number of poses N")
    p.add_argument("--method", choices=("pool", "point"), help="default: pool with --pool, else point")
    p.add_argument("--criterion", choices=("D", "A", "E"), default="D", help="optimality criterion")
    prior = p.add_mutually_exclusive_group()
    prior.add_argument("--prior", help="result.json of a previous calibration (params by name)")
    prior.add_argument("--ct", help="X,Y,Z,R1,R2,R3: CT [m, rad] with nominal kinematics")
    prior.add_argument("--registration", help="measurement CSV; CT by registration at nominal kinematics")
    p.add_argument("--fix", default="auto", help="auto | none | NAME,... held at nominal")
    p.add_argument("--held-prior", action="store_true",
                   help="with --prior and the point method: score the free parameters' total covariance, the "
                        "prior's uncertainty of the held ones propagated (a partial calibration's design; "
                        "docs/design.md, 10)")
    p.add_argument("--joint-sigma", help="s1,...,sh: encoder noise per joint [rad or m]")
    p.add_argument("--gravity", metavar="MODEL.xml",
                   help="MJCF with the robot's masses and payload: the joint torques (tau = -qfrc_bias at rest) "
                        "of generated and moved poses, so the compliance can be designed for (with --base, --tip)")
    p.add_argument("--base", help="with --gravity: the model's base body (as for import-mjcf)")
    p.add_argument("--tip", help="with --gravity: the model's last chain body (as for import-mjcf)")
    p.add_argument("--exchange-passes", type=nonnegative_int, default=0, metavar="K",
                   help="point method: after the search, up to K passes re-optimizing every pose against the "
                        "others (coordinate exchange; each pass costs about one search; stops when a pass moves "
                        "no pose; default 0: the thesis' search, its seed re-optimized once)")
    p.add_argument("--seed", type=seed, default=0, help="random seed")
    p.add_argument("--out", required=True, help="poses.csv to write (q1..qh,tool)")
    p.add_argument("--json", help="design.json to write (- for stdout)")
    p.set_defaults(func=run)


def joint_sigma_option(text: str, robot: Robot) -> np.ndarray:
    """``--joint-sigma s1,...,sh``: encoder noise per joint [rad or m], each in [0, JOINT_SIGMA_MAX].

    Raises:
        UsageError: naming the option.
    """
    import numpy as np

    from calib.errors import CalibError
    from calib.identify import check_joint_sigma

    values = np.array(floats(text, robot.n_joints, "--joint-sigma"))
    try:
        check_joint_sigma(values, robot)
    except CalibError as err:
        raise UsageError(f"--joint-sigma: {err}") from None
    return values


def _gravity_option(args: argparse.Namespace, robot: Robot):
    """``--gravity MODEL.xml --base B --tip T``: the torque model, or None.

    Raises:
        UsageError: --base/--tip without --gravity, or --gravity without them.
    """
    gravity, base, tip = (getattr(args, k, None) for k in ("gravity", "base", "tip"))
    if gravity is None:
        if base is not None or tip is not None:
            raise UsageError(f"{'--base' if base is not None else '--tip'}: only with --gravity (the MJCF whose "
                             "chain gives the torques)")
        return None
    if base is None or tip is None:
        raise UsageError("--gravity: needs --base and --tip, the model's chain bodies (as for fkcal import-mjcf)")
    from calib.design.torques import gravity_torques

    return gravity_torques(gravity, base, tip, robot)


def run(args: argparse.Namespace) -> int:
    """Run ``fkcal design``; returns 0 (errors raise CalibError subclasses)."""
    import numpy as np

    from calib.design import (
        Constraints,
        DesignError,
        design,
        load_constraints,
        load_pool,
        poses_csv,
        prior_from_ct,
        prior_from_registration,
        prior_from_result,
    )
    from calib.robot import load_robot

    inputs = [getattr(args, k, None) for k in ("robot", "pool", "constraints", "prior", "registration", "gravity")]
    if getattr(args, "gravity", None):  # its includes and meshes too
        inputs += model_inputs(args.gravity, "mjcf")
    json_path = getattr(args, "json", None)
    check_outputs({"--out": args.out, "--json": json_path}, inputs)
    out = console(args.out, json_path)
    robot = load_robot(args.robot)
    if args.pool is None and args.constraints is None:
        raise DesignError("design: give --pool P.csv, --constraints design.toml, or both")
    # Command-line values first (cheap, and their errors name the option), then files.
    ct = None if getattr(args, "ct", None) is None else np.array(ct_option(args.ct, "--ct"))
    sigma_text = getattr(args, "joint_sigma", None)
    js = None if sigma_text is None else joint_sigma_option(sigma_text, robot)
    fix = fix_option(getattr(args, "fix", "auto"))
    pool_size = getattr(args, "pool_size", None)
    if pool_size is not None and pool_size < 1:
        raise DesignError(f"--pool-size: expected a positive integer, got {pool_size}")
    from calib.design.api import MAX_EXCHANGE_PASSES, MAX_POOL_SIZE

    if pool_size is not None and pool_size > MAX_POOL_SIZE:
        raise DesignError(f"--pool-size: {pool_size} candidates; expected at most {MAX_POOL_SIZE}")
    passes = getattr(args, "exchange_passes", 0)
    if passes > MAX_EXCHANGE_PASSES:
        raise DesignError(f"--exchange-passes: {passes}; expected at most {MAX_EXCHANGE_PASSES} (passes stop by "
                          "themselves once one moves no pose)")
    con = load_constraints(args.constraints, robot) if args.constraints else Constraints.for_robot(robot)
    if con.collision is not None:  # its scene and meshes are inputs too
        check_outputs({"--out": args.out, "--json": json_path}, [*inputs, *con.collision.files])
    pool = load_pool(args.pool, robot) if args.pool else None
    torques = _gravity_option(args, robot)
    method = args.method or ("pool" if pool is not None else "point")
    if passes and method == "pool":
        raise UsageError("--exchange-passes: applies to --method point only (the pool method always ends with its "
                         "own Fedorov exchange)")
    held_prior = None
    if getattr(args, "held_prior", False):
        if not getattr(args, "prior", None):
            raise UsageError("--held-prior: needs --prior result.json (whose covariance the held parameters take)")
        from calib.prior import load_prior

        prior = load_prior(args.prior, robot)
        held_prior = (prior.uncertain, prior.covariance_of(prior.uncertain))
    if getattr(args, "prior", None):
        beta = prior_from_result(args.prior, robot)
    elif ct is not None:
        beta = prior_from_ct(ct, robot)
    elif getattr(args, "registration", None):
        beta = prior_from_registration(args.registration, robot)
    else:
        beta = None
    result = design(
        robot,
        args.n,
        method=method,
        criterion=getattr(args, "criterion", "D"),
        constraints=con,
        pool=pool,
        prior=beta,
        fix=fix,
        joint_sigma=js,
        seed=getattr(args, "seed", 0),
        pool_size=pool_size,
        torques=torques,
        held_prior=held_prior,
        exchange_passes=passes,
    )
    print(f"{robot.name}: {result.n} poses by {result.method} design from {result.n_candidates} candidates "
          f"(N_min {result.n_min}, {len(result.free)} free parameters)", file=out)
    print(f"{result.criterion}-criterion {result.value:.6g} (relaxed optimum x N: {result.relaxed_value:.6g}); "
          f"log det F {result.log_det:.6g}", file=out)
    print(f"Kiefer-Wolfowitz gap {result.kw_gap:.3g}; D-efficiency {result.d_efficiency:.4f}; "
          f"constraints met at {sum(result.constraints_satisfied)}/{result.n} poses", file=out)
    if result.exchange_passes:
        print(f"coordinate exchange: {result.exchange_passes} pass(es) over every pose lowered the criterion by "
              f"{result.exchange_gain:.6g}", file=out)
    print("fixed: " + (", ".join(result.fixed) or "none"), file=out)
    if torques is not None:
        print(f"torques: gravity load of {torques.source} ({args.base} -> {args.tip})", file=out)
    if result.held_prior:
        print(f"criterion on the total covariance, the prior's uncertainty of {len(result.held_prior)} held "
              f"parameters propagated ({', '.join(result.held_prior)})", file=out)
    for w in result.warnings:
        print(f"warning: {w}", file=out)
    write_output_text(args.out, poses_csv(result.poses, robot), out)
    if json_path:
        write_output_json(json_path, "design", result.to_json(), out)
    return 0
