"""``fkcal scenario ar607``: the thesis' chapter 6 reproduced end to end in the simulator.

Simulate the AR-607 cell, analyse identifiability at nominal, calibrate the three
parameter sets of Table 6.3, compare nested and generic schemes and their robustness to
the CT initial guess (6.3.3), split the validation error by payload (6.3.2), and collect
every number in one summary (``summary.json``) that the report is rendered from.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calib.identifiability import analyze
from calib.identify import CalibrationOptions, CalibrationResult, calibrate, initial_parameters
from calib.metrics import position_errors
from calib.model import CalibrationModel
from calib.parameters import ParameterLayout
from scenes import scene_provenance
from scenes import scenes_dir as current_scenes_dir
from sim.studies.output import check_output_folder, staged_folder
from sim.studies.progress import progress
from sim.studies.simulate import SimulateOptions, simulate

REFERENCE = Path(__file__).with_name("thesis_reference.toml")
PARAM_SETS = ("ct", "ct+dh", "ct+dh+c")
QUICK = {"n_calibration_configs": 12, "n_validation_configs": 20}


@dataclass(frozen=True)
class ScenarioOptions:
    seed: int = 0
    quick: bool = False
    unmodeled: str = "default"


def load_reference() -> dict:
    with REFERENCE.open("rb") as fh:
        return tomllib.load(fh)


def _history(res: CalibrationResult) -> list[float]:
    return [res.solve.initial_cost] + [h.cost for h in res.solve.history]


def scenario_study(
    options: ScenarioOptions, out: str | Path, scenes_dir: Path | None = None, force: bool = False
) -> tuple[dict, Path]:
    """Run the scenario and write the whole report folder, whole or not at all.

    Returns:
        The summary and the path of ``report.html`` (in ``out``).

    Raises:
        OutputError: ``out`` is not empty and ``force`` is not set (checked first).
    """
    from sim.studies.report import write_report

    inputs = ((scenes_dir or current_scenes_dir()) / "ar607",)  # an edited copy of the scene may lie in out
    check_output_folder(out, force, inputs)
    with staged_folder(out, force, inputs) as stage:
        summary = run_scenario(options, stage, scenes_dir)
        write_report(summary, stage)
    return summary, Path(out) / "report.html"


def run_scenario(options: ScenarioOptions, out: str | Path, scenes_dir: Path | None = None) -> dict:
    """Run everything; write the data sets under ``out/data`` and return the summary."""
    out = Path(out)
    steps = progress(6, "scenario ar607", "step", every_s=0.0)
    sim_options = SimulateOptions("ar607", seed=options.seed, unmodeled=options.unmodeled)
    sim, exp = simulate(sim_options, out / "data", scenes_dir=scenes_dir,
                        experiment_overrides=QUICK if options.quick else None)
    robot = sim.robot
    steps.update(what="simulated the cell")
    ref = load_reference()
    truth = sim.beta_true
    layout = ParameterLayout.for_robot(robot)
    cal, val = exp.calibration, exp.validation

    # 2. Identifiability at nominal on the calibration poses (6.2).
    model = CalibrationModel(robot, cal)
    beta0 = initial_parameters(model)
    report = analyze(model, beta0, list(layout.names))
    steps.update(what="identifiability at nominal")

    # 3-4. Table 6.3 and the identified parameters.
    results = {p: calibrate(robot, cal, CalibrationOptions(params=p), val) for p in PARAM_SETS}
    steps.update(what="calibrated CT, CT+DH, CT+DH+C")
    full = results["ct+dh+c"]

    # 5. Nested versus generic on the same data, and robustness to the CT guess.
    generic = calibrate(robot, cal, CalibrationOptions(scheme="generic", fix=full.fixed), val)
    good = beta0[layout.ct]
    guesses = {
        "good": good,
        "bad": good + np.array([1e-3, 0.0, 0.0, np.radians(10.0), 0.0, 0.0]),  # Figure 6.6b
        "very_bad": np.zeros(6),  # Figure 6.7
    }
    robustness, curves = {}, {}
    for name, guess in guesses.items():
        # The good guess is the default (registration at nominal): that run is `generic`.
        g = generic if name == "good" else calibrate(
            robot, cal, CalibrationOptions(scheme="generic", fix=full.fixed, ct_guess=guess))
        same = bool(np.max(np.abs(g.beta[layout.kinematic] - full.beta[layout.kinematic])) < 1e-6)
        robustness[name] = {
            "ct_guess": guess.tolist(),
            "nested_iterations": full.iterations,
            "generic_iterations": g.iterations,
            "generic_converged": g.converged,
            "generic_reached_optimum": same,
            "generic_final_cost": g.solve.cost,
        }
        curves[name] = {"nested": _history(full), "generic": _history(g)}
    steps.update(what="nested vs generic, CT guesses")

    # 6. Validation error by payload (Figures 6.4, 6.5).
    by_payload, errors = {}, {}
    payload = exp.payload_n["validation"]
    cal_payload = exp.payload_n["calibration"]
    for p in PARAM_SETS:
        res = results[p]
        e_val = position_errors(CalibrationModel(robot, val).predict(res.beta), val)
        e_cal = position_errors(CalibrationModel(robot, cal).predict(res.beta), cal)
        errors[p] = {"validation": e_val.tolist(), "calibration": e_cal.tolist()}
        by_payload[p] = {
            f"{w:g}": {
                "position_rms_m": float(np.sqrt(np.mean(e_val[payload == w] ** 2))),
                "position_median_m": float(np.median(e_val[payload == w])),
                "position_max_m": float(np.max(e_val[payload == w])),
                "n": int(np.sum(payload == w)),
            }
            for w in sim.world.payload_weights_n
        }
    # Per point, for the report: whitened residuals (QQ plot) and where the tool was (error map).
    val_model, cal_model = CalibrationModel(robot, val), CalibrationModel(robot, cal)
    whitened = {"calibration": cal_model.residual(full.beta).tolist(),
                "validation": val_model.residual(full.beta).tolist()}
    tool_position = val_model.poses(full.beta[layout.kinematic]).p  # base frame, calibrated model [m]
    steps.update(what="validation by payload")

    parameters = {}
    thesis = ref["table_6_1"]
    nominal = full.nominal
    for k, name in enumerate(layout.names):
        entry: dict[str, Any] = {
            "kind": layout.kinds[k],
            "nominal": float(nominal[k]),
            "true": float(truth[k]),
            "identified": float(full.beta[k]),
            "std": full.std.get(name),
            "fixed": name in full.fixed,
        }
        if name in thesis:
            entry["thesis"] = float(nominal[k] + thesis[name]) if layout.kinds[k] != "compliance" else thesis[name]
        elif name.startswith("ct_"):
            entry["thesis"] = ref["table_6_2"]["calibrated"][layout.ct_indices.tolist().index(k)]
        elif name in full.fixed:
            entry["thesis"] = float(nominal[k])
        if entry["std"] is not None:  # CT too: the truth's base parameters are canonical, so its CT is comparable
            error = entry["identified"] - entry["true"]
            entry["z"] = (math.remainder(error, 2 * math.pi) if layout.kinds[k] in ("angle", "ct_angle")
                          else error) / entry["std"]
        parameters[name] = entry

    nvg = {
        "nested": _scheme_figures(full),
        "generic": _scheme_figures(generic),
        "max_abs_param_difference": float(np.max(np.abs(full.beta - generic.beta))),
        "thesis": ref["section_6_3_3"],
    }
    scale = np.array([full.std.get(n) or 1.0 for n in layout.names])
    rel = np.abs(full.beta - generic.beta) / scale
    nvg["max_difference_in_sigma"] = float(np.max(rel))
    summary = {
        "scenario": "ar607",
        "seed": options.seed,
        "quick": options.quick,
        "unmodeled": options.unmodeled,
        "truth": sim_options.truth,  # "table": the world is the thesis' identified cell (Tables 6.1, 6.2)
        **scene_provenance("ar607", scenes_dir),  # world_sha256, scene_edited (an edited --scenes copy)
        "counts": {"registration": exp.registration.n_poses if exp.registration else 0, "calibration": cal.n_poses,
                   "validation": val.n_poses},
        "rejected": exp.rejected,
        "unidentifiable": list(report.suggested_fixed),
        "identifiability": report.to_json(),
        "n_identified": len(full.free),
        "fixed": list(full.fixed),
        "table_6_3": {p: {k: v for k, v in results[p].residuals.items()} for p in PARAM_SETS},
        "validation_by_payload": by_payload,
        "nested_vs_generic": nvg,
        "robustness": robustness,
        "convergence": curves,
        "parameters": parameters,
        "converged": {p: results[p].converged for p in PARAM_SETS},
        "variance_factor": {p: results[p].variance_factor for p in PARAM_SETS},
        "thesis": {"table_6_3": ref["table_6_3"], "section_6_2": ref["section_6_2"]},
        "errors": errors,
        "calibration_payload_n": cal_payload.tolist(),
        "validation_payload_n": payload.tolist(),
        "whitened_residuals": whitened,  # CT+DH+C, (y - f) / sigma a priori, per coordinate
        "validation_tool_position_m": tool_position.tolist(),  # base frame, CT+DH+C model
    }
    steps.update(what="summary")
    steps.close()
    return summary


def _scheme_figures(res: CalibrationResult) -> dict:
    s = res.solve
    return {
        "iterations": res.iterations,
        "time_per_iteration_s": s.time_per_iteration_s,
        "total_s": s.time_s,
        "jacobian_share": s.jacobian_time_s / s.time_s if s.time_s > 0 else 0.0,
        "converged": res.converged,
        "final_cost": s.cost,
    }
