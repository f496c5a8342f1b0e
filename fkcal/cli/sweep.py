"""``fkcal sweep``: optimal vs random design over many seeds (sim.studies.sweep)."""

from __future__ import annotations

import argparse
import os

from fkcal.cli.common import MAX_POINTS, MAX_SEEDS, MAX_WORKERS, UsageError, bounded_int, scenes_option
from fkcal.cli.simulate import SCENES_HELP

DESIGNS = ("random", "d-optimal", "a-optimal", "e-optimal", "pool-d", "d-optimal-held")  # sim.studies.sweep's


def _ns(text: str) -> tuple[int, ...]:
    try:
        ns = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"--n: expected comma-separated whole numbers, got {text!r}") from None
    if any(n < 1 for n in ns):
        raise UsageError(f"--n: expected whole numbers >= 1, got {text!r}")
    if max(ns) > MAX_POINTS:
        raise UsageError(f"--n: {max(ns)} calibration points is not a plausible run; at most {MAX_POINTS}")
    return ns


def cmd_sweep(args: argparse.Namespace) -> int:
    if args.scenes is not None and args.scheduler is not None:
        raise UsageError("--scenes: with local workers only; a Dask cluster's workers read their own installed scenes")
    with scenes_option(args.scenes, args.scene):
        return _sweep(args)


def _sweep(args: argparse.Namespace) -> int:
    from sim.studies.sweep import SweepOptions, left_out_text, run_sweep, text_progress

    options = SweepOptions(
        scene=args.scene,
        designs=tuple(d.strip() for d in args.design.split(",") if d.strip()),
        ns=_ns(args.n),
        seeds=args.seeds,
        calibration=args.calibration,
        cmm=args.cmm,
        unmodeled=args.unmodeled,
        n_validation=args.n_validation,
        workers=args.workers,
        scheduler=args.scheduler,
    )
    if args.update_baseline:
        _check_baseline_options(options)
    summary = run_sweep(options, args.out, progress=text_progress())
    for design, per_n in summary["paired"].items():
        for n, e in per_n.items():
            if n != "crossover_n" and e.get("n_pairs"):
                print(f"{design} vs random, N = {n}: median e_w ratio {e['median_ratio']:.3f}, "
                      f"{e['wins']}/{e['n_pairs']} seeds better, Wilcoxon p {e['wilcoxon_p']:.3g}")
    if summary["left_out"]:
        print(left_out_text(summary, limit=5))
    print(f"{summary['n_rows']} rows of these seeds, designs and N used from {args.out}/results.csv; "
          f"report: {args.out}/report.html")
    if args.update_baseline:
        from sim.studies.regression import write_baseline

        print(f"wrote {write_baseline(summary, args.out)}")
    return 0


def _check_baseline_options(options) -> None:
    """--update-baseline records the committed baseline sweep only, in a clone of the repository.

    Raises:
        UsageError: another sweep's options, or no ``tests/regression`` folder to write to.
    """
    from sim.studies.regression import BASELINE, BASELINE_OPTIONS

    keys = ("scene", "designs", "ns", "seeds", "calibration", "cmm", "unmodeled", "n_validation")
    differ = [k for k in keys if getattr(options, k) != getattr(BASELINE_OPTIONS, k)]
    if differ:
        want = ", ".join(f"{k} {getattr(BASELINE_OPTIONS, k)!r}" for k in differ)
        raise UsageError(f"--update-baseline: the baseline is one sweep ({want}); this one differs in "
                         f"{', '.join(differ)}")
    if not BASELINE.parent.is_dir():
        raise UsageError(f"--update-baseline: {BASELINE.parent} does not exist; the baseline is updated in a clone "
                         "of the repository")


def register(sub) -> None:
    """Add ``sweep`` to the sub-command parsers."""
    s = sub.add_parser("sweep", help="optimal vs random design over many seeds, resumable, local or on Dask")
    s.add_argument("scene", choices=["iriss"])
    s.add_argument("--out", required=True, help="results folder (a rerun resumes it)")
    s.add_argument("--design", default="random,d-optimal", help=f"methods, from {', '.join(DESIGNS)}")
    s.add_argument("--n", default="6,8,10,15,20,30,45,60", help="numbers of calibration points")
    s.add_argument("--seeds", type=bounded_int(MAX_SEEDS, "seeds"), default=20, help="seeds 0..K-1, one world each")
    s.add_argument("--calibration", choices=["full", "partial"], default="full",
                   help="full (7.1) or partial: links 3-4 after the tool exchange, from the seed's full "
                        "calibration (7.2)")
    s.add_argument("--cmm", choices=["ideal-pz", "oct"], default="ideal-pz",
                   help="ideal-pz: the thesis' noise model (7.1.3) as Gaussian noise, or rendered OCT scans")
    s.add_argument("--unmodeled", choices=["default", "none", "thesis-like"], default="default")
    s.add_argument("--n-validation", type=bounded_int(MAX_POINTS, "validation points"), default=60,
                   help="validation points per seed")
    s.add_argument("--workers", type=bounded_int(MAX_WORKERS, "workers"), default=os.cpu_count() or 1,
                   help="local processes")
    s.add_argument("--scheduler", help="a Dask distributed scheduler, tcp://HOST:8786 (extra: cluster)")
    s.add_argument("--update-baseline", action="store_true",
                   help="write this sweep's bands as the regression baseline (tests/regression/)")
    s.add_argument("--scenes", metavar="DIR", help=SCENES_HELP)
    s.set_defaults(func=cmd_sweep)
