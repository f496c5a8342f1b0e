"""``fkcal simulate`` and ``fkcal scenario``: the MuJoCo bench's commands (MuJoCo imported on use)."""

from __future__ import annotations

import argparse
import math
import os
import sys

from fkcal.cli.common import MAX_SEEDS, MAX_WORKERS, UsageError, bounded_int, scenes_option, seed
from scenes import SCENES

# One kept scan on disk: a 256 x 256 x 1024 OCTDevice volume written by calib.oct.save_volume
# (zlib level 1) is 31.5 MB (measured 2026-12-15 at 70 and 40 deg; docs/benchmarks.md: 30.0 MiB;
# 27 MB at the former level 6); the raw volume is 64 MiB.
SCAN_BYTES_ON_DISK = 31.5e6
# With --background tissue the eye wall's speckle band compresses less: 38.2 MB (measured at 67 deg).
TISSUE_SCAN_BYTES_ON_DISK = 38.2e6


def keep_volumes_estimate(options) -> tuple[int, float]:
    """Scans an ``--keep-volumes`` run writes at least, and their size on disk [bytes]:
    every measured pose (registration, calibration, validation) is one scan; candidates
    the device rejects are scanned (and kept) too, so the real count is higher."""
    from calib.design import load_pool
    from sim.devices.oct import OCTDevice
    from sim.studies.experiment import cube_settings
    from sim.studies.simulate import load_scene

    robot, world = load_scene(options)
    exp = cube_settings(world)  # --cmm oct is IRISS's
    assert isinstance(world.device, OCTDevice)
    n_cal = exp.n_calibration
    if options.poses is not None:
        n_cal = len(load_pool(options.poses, robot).q) * max(len(world.payload_weights_n), 1)
    n = exp.n_registration + n_cal + exp.n_validation
    scale = world.device.settings.volume_nbytes / (256 * 256 * 1024)
    per_scan = TISSUE_SCAN_BYTES_ON_DISK if options.background == "tissue" else SCAN_BYTES_ON_DISK
    return n, n * per_scan * scale


def cmd_simulate(args: argparse.Namespace) -> int:
    with scenes_option(args.scenes, args.scene):
        return _simulate(args)


def _simulate(args: argparse.Namespace) -> int:
    from sim.studies.simulate import SimulateOptions, simulate

    options = SimulateOptions(scene=args.scene, seed=args.seed, truth=args.truth, unmodeled=args.unmodeled,
                              cmm=args.cmm, cartridge=args.cartridge, keep_volumes=args.keep_volumes,
                              poses=args.poses, tip_model=args.tip_model, background=args.background)
    if args.keep_volumes and args.cmm == "oct":
        from sim.studies.output import check_output_folder

        check_output_folder(args.out, args.force, () if args.poses is None else (args.poses,))  # before the estimate
        n, size = keep_volumes_estimate(options)
        print(f"--keep-volumes: at least {n} scans of ~{size / n / 1e6:.0f} MB each, ~{size / 1e9:.1f} GB "
              f"in {args.out}/volumes/ (more for candidates the device rejects)", file=sys.stderr, flush=True)
    _, exp = simulate(options, args.out, force=args.force)
    counts = ", ".join(f"{getattr(exp, n).n_poses} {n}" for n in ("registration", "calibration", "validation"))
    rejected = sum(sum(v.values()) for v in exp.rejected.values())
    lost = exp.rejected.get("calibration")
    n_lost = 0 if lost is None else sum(int(v) for v in lost.values())
    if args.poses is not None and lost and n_lost:  # the user's poses, not random candidates: said
        why = ", ".join(f"{k}: {v}" for k, v in sorted(lost.items()))
        print(f"warning: --poses {args.poses}: {n_lost} measurements of its poses could not be made "
              f"({why}); calibration.csv has {exp.calibration.n_poses} rows", file=sys.stderr)
    print(f"simulated {args.scene} (seed {args.seed}, truth {args.truth}, unmodeled {args.unmodeled}): {counts} "
          f"poses; {rejected} candidate poses rejected (see manifest.json)")
    print(f"wrote {args.out}/")
    return 0


def cmd_scenario(args: argparse.Namespace) -> int:
    with scenes_option(args.scenes, args.robot):
        return _scenario(args)


def _scenario(args: argparse.Namespace) -> int:
    if args.robot == "iriss":
        return _scenario_iriss(args)
    if args.cmm is not None:
        raise UsageError("--cmm: scenario ar607 measures with the laser tracker; --cmm is for scenario iriss")
    for option, value in (("--sweep-seeds", args.sweep_seeds), ("--workers", args.workers)):
        if value is not None:  # was ignored silently
            raise UsageError(f"{option}: scenario ar607 runs no sweep; {option} is for scenario iriss")
    from calib.units import format_table
    from sim.studies.scenario import ScenarioOptions, scenario_study

    options = ScenarioOptions(seed=args.seed, quick=args.quick, unmodeled=args.unmodeled)
    summary, path = scenario_study(options, args.out, force=args.force)
    rows = []
    for p in ("ct", "ct+dh", "ct+dh+c"):
        t = summary["table_6_3"][p]
        by = summary["validation_by_payload"][p]
        rows.append([p, f"{t['calibration']['position_rms_m'] * 1e3:.3f}",
                     f"{t['validation']['position_rms_m'] * 1e3:.3f}"]
                    + [f"{v['position_rms_m'] * 1e3:.3f}" for v in by.values()])
    weights = list(summary["validation_by_payload"]["ct"])
    print(f"AR-607 scenario (seed {args.seed}{', quick' if args.quick else ''}): unidentifiable "
          f"{', '.join(summary['unidentifiable'])}; {summary['n_identified']} parameters identified")
    print(format_table(["parameters", "cal rms mm", "val rms mm"] + [f"val {w} N" for w in weights], rows))
    nvg = summary["nested_vs_generic"]
    rob = summary["robustness"]
    print(f"nested {nvg['nested']['iterations']} vs generic {nvg['generic']['iterations']} iterations "
          f"(CT = 0: generic {rob['very_bad']['generic_iterations']}, at optimum "
          f"{rob['very_bad']['generic_reached_optimum']}); max parameter difference "
          f"{nvg['max_abs_param_difference']:.1e}")
    print(f"report: {path}")
    return _converged_or_3(summary)


def _converged_or_3(summary: dict) -> int:
    """0, or 3 with a warning naming the study's calibrations that did not converge (sim.studies.report)."""
    from sim.studies.report import not_converged_text

    if text := not_converged_text(summary):
        print(f"warning: {text}", file=sys.stderr)
        return 3
    return 0


def _scenario_iriss(args: argparse.Namespace) -> int:
    from calib.units import format_table
    from sim.studies.iriss import IrissScenarioOptions, scenario_iriss
    from sim.studies.sweep import left_out_text

    options = IrissScenarioOptions(seed=args.seed, quick=args.quick, cmm=args.cmm or "oct", unmodeled=args.unmodeled,
                                   sweep_seeds=args.sweep_seeds, workers=args.workers or os.cpu_count() or 1)
    summary, path = scenario_iriss(options, args.out, force=args.force)
    rows = []
    for table, label in (("table_7_3", "full"), ("table_7_5", "partial")):
        for k in ("optimal", "random"):
            v = summary[table][k]["validation"]
            rows.append([label, k, f"{v['position_rms_m'] * 1e6:.1f}", f"{math.degrees(v['direction_rms_rad']):.3f}"])
    print(f"IRISS scenario (seed {args.seed}{', quick' if args.quick else ''}, {options.cmm}): unidentifiable "
          f"{', '.join(summary['unidentifiable'])}")
    print(format_table(["calibration", "points", "val rms um", "val rms deg"], rows))
    e = summary["sweeps"]["full"]["paired"].get("d-optimal", {})
    first = str(options.ns[0])
    if first in e and e[first].get("n_pairs"):
        print(f"optimal vs random at N = {first} over {e[first]['n_pairs']} of {options.seeds} seeds (pairs of "
              f"converged calibrations): median weighted-error ratio {e[first]['median_ratio']:.3f} (Wilcoxon p "
              f"{e[first]['wilcoxon_p']:.3g})")
        if text := left_out_text(summary["sweeps"]["full"], limit=5):
            print(text)
    print(f"report: {path}")
    return _converged_or_3(summary)


SCENES_HELP = ("a folder holding a copy of the scene folders (ar607/, iriss/), edited, to read instead of the "
               "installed ones")


def register(sub) -> None:
    """Add ``simulate`` and ``scenario`` to the sub-command parsers."""
    s = sub.add_parser("simulate", help="simulate a scene's calibration experiment in MuJoCo")
    s.add_argument("scene", choices=list(SCENES), help="scene folder under scenes/")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--seed", type=seed, default=0, help="seed of the noise, the poses and (--truth random) the truth")
    s.add_argument("--truth", choices=["table", "random"], default="table",
                   help="true parameters: the thesis' table, or drawn around nominal")
    s.add_argument("--unmodeled", choices=["default", "none", "thesis-like"], default="default",
                   help="error sources the model lacks: world.toml [unmodeled], none, or the sourced thesis-like set")
    s.add_argument("--cmm", choices=["tracker", "ideal-pz", "oct"], default=None,
                   help="measuring device (default: the scene's: tracker for ar607, ideal-pz for iriss)")
    s.add_argument("--keep-volumes", action="store_true",
                   help=f"with --cmm oct: keep every scan in OUT/volumes/ (~{SCAN_BYTES_ON_DISK / 1e6:.0f} MB a scan; "
                        "the total is printed before the run)")
    s.add_argument("--cartridge", help="iriss: simulate after a tool exchange to this cartridge (e.g. exchanged)")
    s.add_argument("--poses", help="poses.csv (q1..qh[,tool], e.g. from fkcal design): measure these as the "
                                   "calibration set, each at each of the scene's payloads")
    s.add_argument("--tip-model", choices=["hemisphere", "thesis"], default="hemisphere",
                   help="with --cmm oct: the tip estimate of the localization (thesis: step 4 of 5.4 as printed, "
                        "50-175 um behind a rounded apex depending on the view; hemisphere: the apex refined)")
    s.add_argument("--background", choices=["none", "tissue"], default="none",
                   help="with --cmm oct: tissue puts a volume-scattering eye wall 1.2 mm below the cube "
                        "(sim/devices/oct_medium.py); poses that put the tool into it give no reading")
    s.add_argument("--force", action="store_true", help="replace an existing non-empty --out folder as a whole")
    s.add_argument("--scenes", metavar="DIR", help=SCENES_HELP)
    s.set_defaults(func=cmd_simulate)

    sc = sub.add_parser("scenario", help="reproduce the thesis' chapter 6 in the simulator, with a report")
    sc.add_argument("robot", choices=["ar607", "iriss"], help="the thesis' chapter 6 cell or chapter 7 robot")
    sc.add_argument("--out", required=True, help="output folder")
    sc.add_argument("--seed", type=seed, default=0, help="seed of the noise and the poses")
    sc.add_argument("--quick", action="store_true",
                    help="a smaller run (ar607: 12 + 20 configurations; iriss: 20 + 20 points; for tests)")
    sc.add_argument("--unmodeled", choices=["default", "none", "thesis-like"], default="default",
                    help="error sources the model lacks: world.toml [unmodeled], none, or the sourced thesis-like set")
    sc.add_argument("--cmm", choices=["oct", "ideal-pz"], default=None,
                    help="iriss: the measuring device (default oct: synthetic scans localized by the pipeline)")
    sc.add_argument("--sweep-seeds", type=bounded_int(MAX_SEEDS, "seeds"), default=None,
                    help="iriss: seeds of the error-vs-N sweeps (default 20, 4 with --quick)")
    sc.add_argument("--workers", type=bounded_int(MAX_WORKERS, "workers"), default=None,
                    help="iriss: sweep processes (default: the CPU count)")
    sc.add_argument("--force", action="store_true", help="replace an existing non-empty --out folder as a whole")
    sc.add_argument("--scenes", metavar="DIR", help=SCENES_HELP)
    sc.set_defaults(func=cmd_scenario)
