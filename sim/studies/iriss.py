"""``fkcal scenario iriss``: the thesis' chapter 7 end to end in the simulator.

Full calibration of the eye-surgery robot IRISS with 60 point-by-point D-optimal and 60
random points measured by the (synthetic) OCT (7.1), error against N over seeds (the
sweep engine), the tool exchange (Table 7.4's cartridge), and the in-situ partial
calibration of links 3-4 from the full result with optimal points carrying the spread
term (7.7, 7.8) and random points (7.2). Every number is computed in the run except the
thesis' own values, read from ``thesis_reference.toml``.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from calib.errors import CalibError
from scenes import scene_dir, scene_provenance
from sim.studies.output import check_output_folder, staged_folder

PARTIAL_FREE = ("d3", "a3", "alpha3", "a4", "alpha4", "b4", "beta4")  # 7.2.3: links 3-4 as the thesis frees them


def check_partial_robot(robot) -> None:
    """Refuse a robot the partial calibration (7.2.3) cannot free: it frees :data:`PARTIAL_FREE`,
    IRISS's cartridge links 3-4. A ``--scenes`` robot of another shape failed every sweep row
    silently (exit 0, rows of nan) and the scenario after its full half (audit O).

    Raises:
        ExperimentError: the robot lacks some of those parameters.
    """
    from calib.parameters import ParameterLayout
    from sim.world import ExperimentError

    names = set(ParameterLayout.for_robot(robot).names)
    missing = [n for n in PARTIAL_FREE if n not in names]
    if missing:
        raise ExperimentError(
            f"robot.toml: the partial calibration (7.2.3) frees {', '.join(PARTIAL_FREE)} (IRISS's cartridge, "
            f"links 3-4, extended DH on joint 4); robot {robot.name!r} has no {', '.join(missing)}"
        )


FULL_NS = (6, 8, 10, 15, 20, 30, 45, 60)
QUICK_NS = (6, 10, 20)


@dataclass(frozen=True)
class IrissScenarioOptions:
    """What ``fkcal scenario iriss`` runs.

    Attributes:
        seed: The world and every draw.
        quick: 20 + 20 points, 20 validation, a 4-seed sweep at N = 6, 10, 20 (for tests).
        cmm: "oct" (synthetic scans, the pipeline localizes the tip) or "ideal-pz".
        unmodeled: "default", "none" or "thesis-like".
        sweep_seeds: Seeds of the error-against-N sweeps (default 20, quick 4; 0 skips them).
        workers: Processes of the sweeps.
    """

    seed: int = 0
    quick: bool = False
    cmm: str = "oct"
    unmodeled: str = "default"
    sweep_seeds: int | None = None
    workers: int = field(default_factory=lambda: os.cpu_count() or 1)

    def __post_init__(self):
        if self.cmm not in ("oct", "ideal-pz"):
            raise CalibError(f"--cmm: scenario iriss measures with oct or ideal-pz, not {self.cmm!r}")

    @property
    def n_points(self) -> int:
        return 20 if self.quick else 60

    @property
    def n_validation(self) -> int:
        return 20 if self.quick else 60

    @property
    def seeds(self) -> int:
        """Sweep seeds; 0 (library only) skips the sweeps."""
        if self.sweep_seeds is not None:
            return self.sweep_seeds
        return 4 if self.quick else 20

    @property
    def ns(self) -> tuple[int, ...]:
        return QUICK_NS if self.quick else FULL_NS


def scenario_iriss(options: IrissScenarioOptions, out: str | Path, force: bool = False) -> tuple[dict, Path]:
    """Run the scenario into ``out`` (whole or not at all); returns (summary, report.html path)."""
    inputs = (scene_dir("iriss"),)  # an edited copy of the scene (--scenes) may lie in out
    check_output_folder(out, force, inputs)
    with staged_folder(out, force, inputs) as stage:
        summary = run_iriss(options, stage)
        write_iriss_report(summary, stage)
    return summary, Path(out) / "report.html"


def _steps(total: int):
    from tqdm import tqdm

    return tqdm(total=total, desc="scenario iriss", unit="step", leave=False, disable=None)


def run_iriss(options: IrissScenarioOptions, out: Path) -> dict:
    """Everything of the scenario; data sets under ``out/data``, sweeps under ``out/sweep_*``."""
    from calib.design import design
    from calib.identifiability import analyze
    from calib.identify import CalibrationOptions, calibrate, initial_parameters
    from calib.io import atomic_write_text
    from calib.model import CalibrationModel
    from calib.parameters import ParameterLayout, ct_from_transform
    from sim.studies.experiment import CubeCell, cube_constraints, cube_settings
    from sim.studies.simulate import SimulateOptions, load_scene
    from sim.studies.sweep import SweepOptions, result_prior, run_sweep
    from sim.world import Simulator

    t_start = time.perf_counter()
    steps = _steps(8)
    ref = _reference()
    n, n_val = options.n_points, options.n_validation
    data_dir = out / "data"
    data_dir.mkdir(parents=True, exist_ok=True)

    # 1. The full-calibration world: registration, 60 random, 60 validation, 60 optimal points (7.1.3).
    robot, world = load_scene(SimulateOptions("iriss", seed=options.seed, unmodeled=options.unmodeled,
                                              cmm=options.cmm))
    check_partial_robot(robot)
    rng = np.random.default_rng([options.seed, 0])
    sim = Simulator(robot, world, rng)
    cube = cube_settings(world)
    cell = CubeCell(robot, sim, rng, cube)
    cell.register()
    assert cell.T_est is not None
    layout = ParameterLayout.for_robot(robot)
    random_ds = cell.random_points("random", n)
    val_ds = cell.random_points("validation", n_val)
    steps.update()

    # 2. Identifiability at nominal on 30 random configurations (7.1.2).
    ident = random_ds.measurements("identifiability").subset(np.arange(min(30, n)))
    model = CalibrationModel(robot, ident)
    report = analyze(model, initial_parameters(model), list(layout.names))
    steps.update()

    # 3. The point-by-point D-optimal design at the prior (nominal, registered CT), measured.
    prior = layout.nominal(robot)
    prior[layout.ct] = ct_from_transform(cell.T_est, robot.measurement.euler)
    constraints = cube_constraints(scene_dir("iriss") / "design.toml", robot, cell.settings)
    t0 = time.perf_counter()
    opt_design = design(robot, n, method="point", criterion="D", constraints=constraints, prior=prior,
                        seed=options.seed)
    design_time = time.perf_counter() - t0
    opt_ds = cell.measure_poses("optimal", opt_design.poses.q, opt_design.poses.tool)
    steps.update()

    # 4. Full calibration from each design (nested, w = sigma_p / sigma_z, 7.6).
    cal = {"optimal": opt_ds.measurements("optimal.csv"), "random": random_ds.measurements("random.csv")}
    val = val_ds.measurements("validation.csv")
    full = {k: calibrate(robot, d, CalibrationOptions(), val) for k, d in cal.items()}
    _write_data(data_dir, robot, {"full_optimal": cal["optimal"], "full_random": cal["random"],
                                  "full_validation": val}, atomic_write_text)
    steps.update()

    # 5. Tool exchange (Table 7.4's cartridge) and in-situ partial calibration of links 3-4 (7.2).
    robot_x, world_x = load_scene(SimulateOptions("iriss", seed=options.seed, unmodeled=options.unmodeled,
                                                  cmm=options.cmm, cartridge="exchanged"))
    rng_x = np.random.default_rng([options.seed, 1])
    sim_x = Simulator(robot_x, world_x, rng_x)
    cell_x = CubeCell(robot_x, sim_x, rng_x, cube_settings(world_x))
    base = full["optimal"]
    cell_x.T_est = base.T_cmm_base  # CT is known from the full calibration (7.2.1)
    prior_full = result_prior(base, "full calibration (optimal points)")
    held = tuple(nm for nm in layout.names if nm not in PARTIAL_FREE)
    partial_con = cube_constraints(scene_dir("iriss") / "design-partial.toml", robot_x, cell_x.settings)
    spread_design = design(robot_x, n, method="point", criterion="D", constraints=partial_con, prior=base.beta,
                           fix=held, seed=options.seed)
    plain_design = design(robot_x, n, method="point", criterion="D", constraints=replace(partial_con, spread=None),
                          prior=base.beta, fix=held, seed=options.seed)
    random_x = cell_x.random_points("random", n)
    val_x_ds = cell_x.random_points("validation", n_val)
    opt_x = cell_x.measure_poses("optimal", spread_design.poses.q, spread_design.poses.tool)
    part_options = CalibrationOptions(scheme="generic", fix="none", prior=prior_full, free=PARTIAL_FREE)
    cal_x = {"optimal": opt_x.measurements("partial_optimal.csv"),
             "random": random_x.measurements("partial_random.csv")}
    val_x = val_x_ds.measurements("partial_validation.csv")
    partial = {k: calibrate(robot_x, d, part_options, val_x) for k, d in cal_x.items()}
    _write_data(data_dir, robot, {"partial_optimal": cal_x["optimal"], "partial_random": cal_x["random"],
                                  "partial_validation": val_x}, atomic_write_text)
    steps.update()

    # 6. Error against N over seeds (Figures 7.7-7.9, 7.14-7.16): the sweep engine, ideal PZ.
    sweeps = {}
    for kind in ("full", "partial") if options.seeds else ():
        so = SweepOptions(scene="iriss", designs=("random", "d-optimal"), ns=options.ns, seeds=options.seeds,
                          calibration=kind, cmm="ideal-pz", unmodeled=options.unmodeled,
                          n_validation=options.n_validation, workers=options.workers)
        sweeps[kind] = run_sweep(so, out / f"sweep_{kind}")
        (out / f"sweep_{kind}" / ".lock").unlink(missing_ok=True)  # the scenario's own folder: no sweep resumes it
        steps.update()

    # 7. Summary.
    truth_full, truth_x = sim.beta_true, sim_x.beta_true
    thesis_ct = ref["table_7_2"]
    summary: dict[str, Any] = {
        "scenario": "iriss",
        "seed": options.seed,
        "quick": options.quick,
        "cmm": options.cmm,
        "unmodeled": options.unmodeled,
        **scene_provenance("iriss"),  # world_sha256, scene_edited (an edited --scenes copy)
        "counts": {"points": n, "validation": n_val, "optimal_measured": len(opt_ds.q),
                   "partial_optimal_measured": len(opt_x.q)},
        "rejected": {k: dict(v) for k, v in cell.rejected.items()},
        "rejected_partial": {k: dict(v) for k, v in cell_x.rejected.items()},
        "unidentifiable": list(report.suggested_fixed),
        "redundant": list(report.redundant),
        "identifiability": report.to_json(),
        "design": {"full": _design_json(opt_design, design_time), "partial_spread": _design_json(spread_design),
                   "partial_plain": _design_json(plain_design)},
        "table_7_3": {k: {"validation": r.residuals["validation"], "calibration": r.residuals["calibration"]}
                      for k, r in full.items()},
        "table_7_5": {k: {"validation": r.residuals["validation"], "calibration": r.residuals["calibration"]}
                      for k, r in partial.items()},
        "ct_zyz": {k: _canonical_zyz(r.beta[layout.ct], thesis_ct["optimal"]) for k, r in full.items()}
        | {"true": _canonical_zyz(truth_full[layout.ct], thesis_ct["optimal"]), "thesis": thesis_ct},
        "parameters_full": _parameters(layout, full, truth_full, ref["table_7_1"], "full"),
        "parameters_partial": _parameters(layout, partial, truth_x, ref["table_7_4"], "partial"),
        "error_vs_n": {kind: _error_vs_n(sweeps[kind]) if kind in sweeps else {} for kind in ("full", "partial")},
        "sweeps": {kind: {"paired": sweeps[kind]["paired"] if kind in sweeps else {},
                          "left_out": sweeps[kind]["left_out"] if kind in sweeps else [],
                          "n_rows": sweeps[kind]["n_rows"] if kind in sweeps else 0,
                          "device_note": sweeps[kind]["device_note"] if kind in sweeps else "no sweep run",
                          "seeds": options.seeds} for kind in ("full", "partial")},
        "joint3_spread": {
            "random": {"std_m": float(np.std(np.array(random_x.q)[:, 2]))},
            "optimal_plain": {"std_m": float(np.std(plain_design.poses.q[:, 2]))},
            "optimal_spread": {"std_m": float(np.std(spread_design.poses.q[:, 2]))},
            # where the spread term (7.7) stops rewarding spread: sigma_th + r/2 of design-partial.toml [m]
            "term_limit_m": (None if partial_con.spread is None
                             else partial_con.spread.sigma_th + partial_con.spread.r / 2),
        },
        "converged": {f"full_{k}": r.converged for k, r in full.items()} | {f"partial_{k}": r.converged
                                                                            for k, r in partial.items()},
        "variance_factor": {f"full_{k}": r.variance_factor for k, r in full.items()}
        | {f"partial_{k}": r.variance_factor for k, r in partial.items()},
        "face_fraction": {k: _face_fraction(_planned_tips(robot, cell, ds), cube)
                          for k, ds in (("optimal", opt_ds), ("random", random_ds))},
        "points_m": {"full_optimal": np.array(opt_ds.p).tolist(), "full_random": np.array(random_ds.p).tolist(),
                     "partial_optimal": np.array(opt_x.p).tolist(), "partial_random": np.array(random_x.p).tolist()},
        "cube": {"center_m": list(cube.cube_center_m), "size_m": cube.cube_size_m},
        "thesis": {k: ref[k] for k in ("table_7_3", "table_7_5", "section_7_1", "section_7_2")},
        "time_s": time.perf_counter() - t_start,
    }
    steps.update()
    steps.close()
    return summary


def _reference() -> dict:
    import tomllib

    with (Path(__file__).with_name("thesis_reference.toml")).open("rb") as fh:
        return tomllib.load(fh)


def _write_data(folder: Path, robot, sets: dict, write) -> None:
    from calib.data import measurements_to_csv
    from calib.robot import robot_to_toml

    write(folder / "robot.toml", robot_to_toml(robot))
    for name, data in sets.items():
        write(folder / f"{name}.csv", measurements_to_csv(data, robot))


def _design_json(res, time_s: float | None = None) -> dict:
    out = {"log_det": res.log_det, "kw_gap": res.kw_gap, "d_efficiency": res.d_efficiency, "n": res.n,
           "n_min": res.n_min, "fixed": list(res.fixed), "constraints_satisfied": int(sum(res.constraints_satisfied))}
    if time_s is not None:
        out["time_s"] = time_s
    return out


def _canonical_zyz(ct: np.ndarray, thesis: list[float]) -> list[float]:
    """CT with the ZYZ angles on the thesis' branch: (a, b, c) and (a + pi, -b, c + pi) are
    the same rotation; keep the one nearest the thesis' angles (Table 7.2)."""
    a, b, c = ct[3:6]

    def wrap(x: float) -> float:
        return (x + math.pi) % (2 * math.pi) - math.pi

    branches = [(wrap(a), b, wrap(c)), (wrap(a + math.pi), -b, wrap(c + math.pi))]
    target = np.array(thesis[3:6])

    def dist(br) -> float:
        return float(np.sum(np.abs([wrap(x - t) for x, t in zip(br, target, strict=True)])))

    best = min(branches, key=dist)
    return [float(v) for v in ct[:3]] + [float(v) for v in best]


def _parameters(layout, results: dict, truth: np.ndarray, thesis: dict, which: str) -> dict:
    out = {}
    for k, name in enumerate(layout.names):
        kind = layout.kinds[k]
        if kind.startswith("ct_"):
            continue
        any_res = next(iter(results.values()))
        entry: dict[str, Any] = {"kind": kind, "nominal": float(any_res.nominal[k]), "true": float(truth[k])}
        for design_name, r in results.items():
            entry[f"identified_{design_name}"] = float(r.beta[k])
            entry[f"std_{design_name}"] = r.std.get(name)
            entry[f"fixed_{design_name}"] = name in r.fixed
        entry["std"] = entry.get("std_optimal")
        th = thesis.get("optimal", {})
        entry["thesis"] = float(any_res.nominal[k] + th[name]) if name in th else float(any_res.nominal[k])
        if which == "partial" and name not in PARTIAL_FREE:
            entry["thesis"] = None  # held at the full calibration's value
        out[name] = entry
    return out


def _error_vs_n(summary: dict) -> dict:
    out: dict = {}
    names = {"d-optimal": "optimal", "random": "random"}
    for design_name, per_n in summary["statistics"].items():
        out[names.get(design_name, design_name)] = {
            n: {"median_weighted_error_m": s["weighted_error_m"]["median"],
                "median_position_rms_m": s["validation_position_rms_m"]["median"],
                "median_direction_rms_rad": s["validation_direction_rms_rad"]["median"],
                "median_true_position_rms_m": s["true_position_rms_m"]["median"]}
            for n, s in per_n.items()}
    return out


def _planned_tips(robot, cell, ds) -> np.ndarray:
    """Where the poses were planned to put the tip: the nominal model through the registered CT,
    in the device frame (the frame of the cube the design and the random draws keep to), shape (N, 3) [m]."""
    from calib.kinematics import tool_poses

    q = np.array(ds.q, dtype=float).reshape(-1, robot.n_joints)
    tips_b = tool_poses(robot, cell.beta_nom, q, None, np.array(ds.tool, dtype=int)).p
    return tips_b @ cell.T_est[:3, :3].T + cell.T_est[:3, 3]


def _face_fraction(p_m: np.ndarray, exp, band_m: float = 0.3e-3) -> float:
    """Fraction of points within ``band_m`` of the cube's surface, inside or outside it (Figure 7.4:
    optimal points gather on the faces).

    Args:
        p_m: Points in the device frame, shape (N, 3) [m] (the planned tips: the measured ones lie off
            them by the robot's errors, up to ~2 mm on IRISS).
        exp: The cube experiment.
        band_m: Distance to the surface [m].
    """
    if p_m.size == 0:
        return float("nan")
    beyond = np.abs(p_m - np.array(exp.cube_center_m)) - exp.cube_size_m / 2  # per axis, > 0 outside
    signed = np.linalg.norm(np.maximum(beyond, 0.0), axis=1) + np.minimum(beyond.max(axis=1), 0.0)
    return float(np.mean(np.abs(signed) <= band_m))


# ----------------------------------------------------------------------------- report


def _figure_points(summary: dict, keys: tuple[str, str], title: str) -> bytes:
    import matplotlib.pyplot as plt

    from sim.studies.pages import png_bytes

    fig = plt.figure(figsize=(10, 4.6))
    c = np.array(summary["cube"]["center_m"]) * 1e3
    h = summary["cube"]["size_m"] / 2 * 1e3
    for k, key in enumerate(keys):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        p = np.array(summary["points_m"][key]) * 1e3
        if p.size:
            ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=10)
        for s1 in (-h, h):  # the cube's edges
            for s2 in (-h, h):
                ax.plot([c[0] - h, c[0] + h], [c[1] + s1] * 2, [c[2] + s2] * 2, color="grey", lw=0.5)
                ax.plot([c[0] + s1] * 2, [c[1] - h, c[1] + h], [c[2] + s2] * 2, color="grey", lw=0.5)
                ax.plot([c[0] + s1] * 2, [c[1] + s2] * 2, [c[2] - h, c[2] + h], color="grey", lw=0.5)
        ax.set_title(f"{key.split('_')[-1]} points")
        ax.set_xlabel("x [mm]")
        ax.set_ylabel("y [mm]")
        ax.set_zlabel("z [mm]")
    fig.suptitle(title)
    return png_bytes(fig)


def _figure_joint3(summary: dict) -> bytes:
    import matplotlib.pyplot as plt

    from sim.studies.pages import png_bytes

    labels = ["random", "optimal (no spread term)", "optimal (spread term 7.7)"]
    vals = [summary["joint3_spread"][k]["std_m"] * 1e3 for k in ("random", "optimal_plain", "optimal_spread")]
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.bar(labels, vals, color=["tab:blue", "tab:orange", "tab:green"])
    ax.axhline(summary["thesis"]["section_7_2"]["spread"]["sigma_th_m"] * 1e3, color="k", ls="--", lw=0.8,
               label="sigma_3,th (7.7)")
    ax.set_ylabel("std of joint 3 [mm]")
    ax.legend()
    return png_bytes(fig)


def _figure_error(summary: dict, kind: str) -> bytes:
    import matplotlib.pyplot as plt

    from sim.studies.pages import png_bytes

    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
    spec = [("median_weighted_error_m", 1e6, "e_w [um]"), ("median_position_rms_m", 1e6, "e_p [um]"),
            ("median_direction_rms_rad", 180 / math.pi, "e_z [deg]")]
    for ax, (key, scale, label) in zip(axes, spec, strict=True):
        for design_name, per_n in summary["error_vs_n"][kind].items():
            ns = sorted(int(n) for n in per_n if per_n[n][key] is not None)
            ax.plot(ns, [per_n[str(n)][key] * scale for n in ns], marker="o", label=design_name)
        ax.set_xlabel("N")
        ax.set_ylabel(label)
        ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle(f"{kind} calibration: median over {summary['sweeps'][kind]['seeds']} seeds' converged calibrations "
                 f"({'Figures 7.7-7.9' if kind == 'full' else 'Figures 7.14-7.16'})")
    return png_bytes(fig)


def _um(v) -> str:
    return "-" if v is None else f"{v * 1e6:.1f}"


def _deg(v) -> str:
    return "-" if v is None else f"{math.degrees(v):.3f}"


def iriss_markdown(summary: dict, figures: dict[str, str]) -> str:
    """The report text (Markdown)."""
    from calib.units import to_display, unit_of
    from sim.studies.report import edited_scene_note, not_converged_note
    from sim.studies.sweep import left_out_lines

    s = summary
    th = s["thesis"]
    lines = [f"# IRISS scenario (thesis chapter 7), seed {s['seed']}{', quick' if s['quick'] else ''}", "",
             f"Measuring device: {'synthetic OCT scans localized by the pipeline' if s['cmm'] == 'oct' else 'ideal PZ'}"
             f"; unmodeled errors: {s['unmodeled']}. {s['counts']['points']} calibration points per design"
             f"{_rejected_note(s)}, {s['counts']['validation']} validation points. Units: um, deg, mm as the thesis.",
             "",
             *edited_scene_note(s),
             *not_converged_note(s),
             *([("The synthetic OCT localizes the tip to about 1-2 um (fkcal oct-precision), far better than the "
                 "real device's 15 um and 0.035 deg (7.1.1): neither its speckle, nor its scanner's imperfections, "
                 "nor a tissue background under the tool (scenes/iriss/README.md) make its scans as noisy as the real "
                 "ones. The OCT-measured residuals below are therefore much smaller than the thesis'; the "
                 "error-against-N sweeps use an ideal PZ device with the thesis' noise model (7.1.3) instead."), ""]
               if s["cmm"] == "oct" else []),
             "## Identifiability at nominal (7.1.2)", "",
             f"Unidentifiable: {', '.join(s['unidentifiable'])} "
             f"(thesis: {', '.join(th['section_7_1']['unidentifiable'])}); redundant: "
             f"{', '.join(s['redundant']) or 'none'} (thesis: {', '.join(th['section_7_1']['redundant'])}).",
             ""]
    for g in s["identifiability"].get("dependent", []):
        lines.append(f"- dependent {{{', '.join(g['names'])}}}: {g['cause']}")
    lines += ["", "## Full calibration: validation residuals (Table 7.3)", "",
              *_residual_table(s, th, "table_7_3")]
    lines += ["", "## Full calibration: parameters (Tables 7.1, 7.2)", "",
              "Deviation from nominal, in mm and deg; the thesis column is the thesis' identified value (optimal "
              "rows; the simulated truth is Table 7.1's optimal rows, so 'true' and 'thesis' agree by construction).",
              "", "| parameter | unit | true | optimal | 1 sigma | random | 1 sigma | thesis |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, e in s["parameters_full"].items():
        lines.append(_param_row(name, e, to_display, unit_of))
    ct = s["ct_zyz"]
    lines += ["", "CT (Table 7.2), p_mb [mm] and ZYZ angles [deg] on the thesis' branch:", "",
              "| | p_x | p_y | p_z | r_z | r_y | r_z |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for k in ("true", "optimal", "random"):
        v = ct[k]
        lines.append(f"| {k} | " + " | ".join(f"{x * 1e3:.3f}" for x in v[:3]) + " | "
                     + " | ".join(f"{math.degrees(x):.3f}" for x in v[3:]) + " |")
    v = ct["thesis"]["optimal"]
    lines.append("| thesis (optimal) | " + " | ".join(f"{x * 1e3:.2f}" for x in v[:3]) + " | "
                 + " | ".join(f"{math.degrees(x):.2f}" for x in v[3:]) + " |")
    lines += ["", "## Calibration points (Figure 7.4)", "",
              f"Fraction within 0.3 mm of a cube face: optimal {s['face_fraction']['optimal']:.2f}, random "
              f"{s['face_fraction']['random']:.2f}.", "", f"![points]({figures['points_full']})", "",
              "## Error against N, full calibration (Figures 7.7-7.9)", "",
              s["sweeps"]["full"]["device_note"] + ".", "",
              f"![error full]({figures['error_full']})", ""]
    lines += _paired_lines(s["sweeps"]["full"]["paired"]) + left_out_lines(s["sweeps"]["full"])
    lines += ["## Tool exchange and partial calibration of links 3-4 (7.2)", "",
              "Validation residuals (Table 7.5):", "",
              *_residual_table(s, th, "table_7_5")]
    lines += ["", "Parameters (Table 7.4; the others held at the full calibration's values, sigma includes their "
              "propagated uncertainty):", "",
              "| parameter | unit | true | optimal | 1 sigma | random | 1 sigma | thesis |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, e in s["parameters_partial"].items():
        if name in PARTIAL_FREE:
            lines.append(_param_row(name, e, to_display, unit_of))
    j = s["joint3_spread"]
    lines += ["", "## Joint-3 spread (Figure 7.11)", "",
              f"std of joint 3: random {j['random']['std_m'] * 1e3:.3f} mm, optimal without the spread term "
              f"{j['optimal_plain']['std_m'] * 1e3:.3f} mm, with it {j['optimal_spread']['std_m'] * 1e3:.3f} mm. "
              + _spread_limit_text(j), "", f"![joint 3]({figures['joint3']})", "",
              f"![points partial]({figures['points_partial']})", "",
              "## Error against N, partial calibration (Figures 7.14-7.16)", "",
              f"![error partial]({figures['error_partial']})", ""]
    lines += _paired_lines(s["sweeps"]["partial"]["paired"]) + left_out_lines(s["sweeps"]["partial"])
    lines += _partial_finding(s)
    lines += ["## What the simulator does and does not reproduce", "",
              "Figure 7.14's crossover (optimal worse than random at large N) is attributed by the thesis to "
              "unmodeled behaviour of the real robot. The crossover N of the partial sweep above is "
              f"{s['sweeps']['partial']['paired'].get('d-optimal', {}).get('crossover_n') or 'not reached'}; "
              + {"none": "with no unmodeled errors in this run a crossover is not expected, and its absence is not a "
                         "failure of the design (see --unmodeled thesis-like for a larger error budget).",
                 "thesis-like": "this run has the thesis-like error budget, whose sources and magnitudes "
                                "scenes/iriss/README.md names (not tuned to reach a crossover)."}.get(
                  s["unmodeled"], "with the bench's smaller unmodeled errors a crossover is not expected, and its "
                  "absence is not a failure of the design (see --unmodeled thesis-like for a larger error budget)."),
              "",
              f"Run time {s['time_s']:.0f} s."]
    return "\n".join(lines)


def _rejected_note(s: dict) -> str:
    """The optimal designs' poses the device could not measure (random points are drawn until n are)."""
    c = s["counts"]
    notes = []
    for key, what, table in (("optimal_measured", "full", "rejected"),
                             ("partial_optimal_measured", "partial", "rejected_partial")):
        lost = c["points"] - c[key]
        if lost > 0:
            why = ", ".join(f"{k}: {v}" for k, v in sorted(s[table].get("optimal", {}).items()))
            notes.append(f"{what} optimal: {c[key]} measured, {lost} designed pose(s) rejected by the device ({why})")
    return f" ({'; '.join(notes)})" if notes else ""


def _spread_limit_text(j: dict) -> str:
    """Where the spread term stops rewarding spread, against the random points' spread (this run's design file)."""
    limit = j.get("term_limit_m")
    if limit is None:
        return ""
    side = "above" if limit > j["random"]["std_m"] else "below"
    return (f"The term stops rewarding spread at sigma_th + r/2 = {limit * 1e3:.3g} mm (design-partial.toml), {side} "
            f"the random points' {j['random']['std_m'] * 1e3:.3g} mm (uniform in the cube: L / sqrt(12)): with these "
            f"constants the term rewards spread only up to a value {side} the random points'.")


def _partial_finding(s: dict) -> list[str]:
    """What the partial sweep says about optimal against random design, in numbers."""
    part = s["error_vs_n"].get("partial", {})
    opt, rnd = part.get("optimal", {}), part.get("random", {})
    ns = [n for n in opt if n in rnd and opt[n]["median_weighted_error_m"] and rnd[n]["median_weighted_error_m"]]
    if not ns:
        return []
    ratios = {n: opt[n]["median_weighted_error_m"] / rnd[n]["median_weighted_error_m"] for n in ns}
    if min(ratios.values()) <= 1.0:
        return []
    shown = ", ".join(f"N = {n}: {r:.2f}" for n, r in sorted(ratios.items(), key=lambda kv: int(kv[0])))
    return [
        f"In the partial calibration the optimal points are worse than random ones at every N (ratio of the median "
        f"e_w, optimal over random: {shown}; the table's is the median of the per-seed ratios); the thesis saw "
        "the same direction at large N (Figure 7.14, ~7 um). The simulator shows why "
        "without unmodeled errors: the held parameters are the full calibration's estimates, and some of them "
        "(alpha1, alpha2: their sigma in the full calibration's parameter table) are individually less well "
        "determined, their errors "
        "compensated in the full model by the links 3-4 values the exchange replaces. The D-optimal design of the "
        "freed parameters alone (7.7) concentrates the points where those held errors are not re-absorbed; spread "
        "random points average them out. A design that also weighs the held parameters' covariance (the "
        "propagation of docs/partial-calibration.md) is the remedy this suggests: `fkcal sweep --calibration "
        "partial --design random,d-optimal,d-optimal-held` compares it (docs/design.md, 10).", ""]


def _residual_table(s: dict, th: dict, table: str) -> list[str]:
    """Validation residuals of both designs beside the thesis' (Tables 7.3, 7.5)."""
    lines = ["| points | position rms um | max um | std um | orientation rms deg | max deg | thesis rms um / deg |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for k in ("optimal", "random"):
        v = s[table][k]["validation"]
        t = th[table][k]
        lines.append(f"| {k} | {_um(v['position_rms_m'])} | {_um(v['position_max_m'])} | {_um(v['position_std_m'])} | "
                     f"{_deg(v.get('direction_rms_rad'))} | {_deg(v.get('direction_max_rad'))} | "
                     f"{_um(t['position_rms_m'])} / {_deg(t['direction_rms_rad'])} |")
    return lines


def _param_row(name: str, e: dict, to_display, unit_of) -> str:
    kind = e["kind"]
    nominal = e["nominal"]

    def dev(v):
        return "-" if v is None else f"{to_display(kind, v - nominal):.4f}"

    def sig(v, fixed):
        if fixed:
            return "fixed"
        return "unidentifiable" if v is None or not math.isfinite(v) else f"{to_display(kind, v):.4f}"

    return (f"| {name} | {unit_of(kind)} | {dev(e['true'])} | {dev(e['identified_optimal'])} | "
            f"{sig(e['std_optimal'], e['fixed_optimal'])} | {dev(e['identified_random'])} | "
            f"{sig(e['std_random'], e['fixed_random'])} | {dev(e['thesis'])} |")


def _paired_lines(paired: dict) -> list[str]:
    lines = ["| N | median e_w ratio optimal / random | seeds better | Wilcoxon p |", "| --- | --- | --- | --- |"]
    for n, e in paired.get("d-optimal", {}).items():
        if n != "crossover_n" and e.get("n_pairs"):
            lines.append(f"| {n} | {e['median_ratio']:.3f} | {e['wins']}/{e['n_pairs']} | {e['wilcoxon_p']:.3g} |")
    return [*lines, ""]


def write_iriss_report(summary: dict, out: Path) -> Path:
    """Figures, report.md, report.html, summary.json (``fkcal.summary/1``)."""
    from sim.studies.pages import write_pages

    pngs = {
        "points_full": _figure_points(summary, ("full_optimal", "full_random"), "full calibration points (Figure 7.4)"),
        "points_partial": _figure_points(summary, ("partial_optimal", "partial_random"),
                                         "partial calibration points (Figure 7.13)"),
        "joint3": _figure_joint3(summary),
        "error_full": _figure_error(summary, "full"),
        "error_partial": _figure_error(summary, "partial"),
    }
    return write_pages(out, "IRISS scenario", lambda figs: iriss_markdown(summary, figs), pngs, summary)
