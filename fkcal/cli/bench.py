"""``fkcal bench``: solver (and with ``--sim`` simulator) speed figures."""

from __future__ import annotations

import argparse
import resource

from fkcal.cli.common import bounded_int, check_outputs, console, seed, write_output_json


def cmd_bench(args: argparse.Namespace) -> int:
    from calib.bench import run_bench
    from calib.units import format_table

    check_outputs({"--json": args.json}, [])
    out = console(args.json)
    result = run_bench(repeats=args.repeats, seed=args.seed)
    rows = [
        [name, str(c["iterations"]), f"{c['time_per_iteration_s'] * 1e3:.3f}", f"{c['total_s'] * 1e3:.2f}",
         f"{c['jacobian_share'] * 100:.0f}%", str(c["converged"])]
        for name, c in result["cases"].items()
    ]
    p = result["problem"]
    print(f"AR-607-size problem: {p['poses']} P-type points, {p['free_parameters']} free parameters, "
          f"eps_f = {p['eps_f']:g}; medians of {result['repeats']} runs", file=out)
    print(format_table(["case", "iterations", "ms/iteration", "total ms", "jacobian", "converged"], rows), file=out)
    r = result["ratios"]
    print(f"fd/exact per iteration: nested {r['fd_over_exact_per_iteration']:.1f}x, "
          f"generic {r['fd_over_exact_per_iteration_generic']:.1f}x; "
          f"generic/nested total {r['generic_over_nested_total']:.2f}", file=out)
    if args.sim:
        from sim.studies.sim_bench import run_sim_bench

        result["simulation"] = run_sim_bench(seed=args.seed)
        s = result["simulation"]
        print(f"simulation: static equilibrium median {s['statics_median_s'] * 1e3:.3f} ms per pose "
              f"(max {s['statics_max_s'] * 1e3:.3f}); simulate ar607 ({s['simulate_ar607_poses']} poses) "
              f"{s['simulate_ar607_s']:.1f} s", file=out)
        result["peak_memory_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"peak memory {result['peak_memory_mb']:.0f} MB; {result['machine']}; {result['date']}", file=out)
    if args.json:
        write_output_json(args.json, "bench", result, out)
    return 0


def register(sub) -> None:
    """Add ``bench`` to the sub-command parsers."""
    b = sub.add_parser("bench", help="solver benchmark on an AR-607-size problem")
    b.add_argument("--json", help="write the figures here (- for stdout)")
    b.add_argument("--repeats", type=bounded_int(1000, "repeats"), default=5)
    b.add_argument("--seed", type=seed, default=0)
    b.add_argument("--sim", action="store_true", help="also time the MuJoCo bench (simulate ar607, statics)")
    b.set_defaults(func=cmd_bench)
