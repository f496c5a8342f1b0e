"""``fkcal simulate`` and ``fkcal scenario``: the MuJoCo bench's commands (MuJoCo imported on use)."""

from __future__ import annotations

import argparse
import math
import os

from fkcal.cli.common import UsageError, positive_int, seed
from scenes import SCENES


def cmd_simulate(args: argparse.Namespace) -> int:
    from sim.studies.simulate import SimulateOptions, simulate

    options = SimulateOptions(scene=args.scene, seed=args.seed, truth=args.truth, unmodeled=args.unmodeled,
                              cmm=args.cmm, cartridge=args.cartridge, keep_volumes=args.keep_volumes,
                              poses=args.poses)
    _, exp = simulate(options, args.out, force=args.force)
    counts = ", ".join(f"{getattr(exp, n).n_poses} {n}" for n in ("registration", "calibration", "validation"))
    rejected = sum(sum(v.values()) for v in exp.rejected.values())
    print(f"simulated {args.scene} (seed {args.seed}, truth {args.truth}, unmodeled {args.unmodeled}): {counts} "
          f"poses; {rejected} candidate poses rejected (see manifest.json)")
    print(f"wrote {args.out}/")
    return 0


def cmd_scenario(args: argparse.Namespace) -> int:
    if args.robot == "iriss":
        return _scenario_iriss(args)
    if args.cmm is not None:
        raise UsageError("--cmm: scenario ar607 measures with the laser tracker; --cmm is for scenario iriss")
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
    return 0


def _scenario_iriss(args: argparse.Namespace) -> int:
    from calib.units import format_table
    from sim.studies.iriss import IrissScenarioOptions, scenario_iriss

    options = IrissScenarioOptions(seed=args.seed, quick=args.quick, cmm=args.cmm or "oct", unmodeled=args.unmodeled,
                                   sweep_seeds=args.sweep_seeds, workers=args.workers)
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
        print(f"optimal vs random at N = {first} over {options.seeds} seeds: median weighted-error ratio "
              f"{e[first]['median_ratio']:.3f} (Wilcoxon p {e[first]['wilcoxon_p']:.3g})")
    print(f"report: {path}")
    return 0


def register(sub) -> None:
    """Add ``simulate`` and ``scenario`` to the sub-command parsers."""
    s = sub.add_parser("simulate", help="simulate a scene's calibration experiment in MuJoCo")
    s.add_argument("scene", choices=list(SCENES))
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--seed", type=seed, default=0)
    s.add_argument("--truth", choices=["table", "random"], default="table")
    s.add_argument("--unmodeled", choices=["default", "none", "thesis-like"], default="default")
    s.add_argument("--cmm", choices=["tracker", "ideal-pz", "oct"], default=None,
                   help="measuring device (default: the scene's: tracker for ar607, ideal-pz for iriss)")
    s.add_argument("--keep-volumes", action="store_true", help="with --cmm oct: keep every scan in OUT/volumes/")
    s.add_argument("--cartridge", help="iriss: simulate after a tool exchange to this cartridge (e.g. exchanged)")
    s.add_argument("--poses", help="poses.csv (q1..qh[,tool], e.g. from fkcal design): measure these as the "
                                   "calibration set, each at each of the scene's payloads")
    s.add_argument("--force", action="store_true", help="replace an existing non-empty --out folder as a whole")
    s.set_defaults(func=cmd_simulate)

    sc = sub.add_parser("scenario", help="reproduce the thesis' chapter 6 in the simulator, with a report")
    sc.add_argument("robot", choices=["ar607", "iriss"])
    sc.add_argument("--out", required=True, help="output folder")
    sc.add_argument("--seed", type=seed, default=0)
    sc.add_argument("--quick", action="store_true", help="a smaller run (for tests)")
    sc.add_argument("--unmodeled", choices=["default", "none", "thesis-like"], default="default")
    sc.add_argument("--cmm", choices=["oct", "ideal-pz"], default=None,
                    help="iriss: the measuring device (default oct: synthetic scans localized by the pipeline)")
    sc.add_argument("--sweep-seeds", type=positive_int, default=None,
                    help="iriss: seeds of the error-vs-N sweeps (default 20, 4 with --quick)")
    sc.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1, help="iriss: sweep processes")
    sc.add_argument("--force", action="store_true", help="replace an existing non-empty --out folder as a whole")
    sc.set_defaults(func=cmd_scenario)
