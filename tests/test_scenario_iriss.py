"""fkcal scenario iriss (quick): chapter 7's findings that are stable in the simulator."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from fkcal.cli import main
from sim.studies.iriss import PARTIAL_FREE, IrissScenarioOptions, run_iriss

UNIDENTIFIABLE = {"d1", "theta1", "theta3", "theta4", "d4", "a2"}  # 7.1.2


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("iriss")
    # One worker: under pytest -n 2 a process pool only oversubscribes the two cores (the pool
    # itself is tested in test_sweep.py); the summary is the same (measured: 22.6 -> 18.6 s CPU).
    assert main(["scenario", "iriss", "--out", str(out), "--quick", "--cmm", "ideal-pz", "--sweep-seeds", "2",
                 "--workers", "1"]) == 0
    return out, json.loads((out / "summary.json").read_text())


def test_report_files_and_contract_keys(default_run):
    out, s = default_run
    assert s["format"] == "fkcal.summary/1"
    for f in ("report.md", "report.html", "figure_points_full.png", "figure_joint3.png", "figure_error_full.png",
              "figure_error_partial.png", "data/full_optimal.csv", "data/partial_random.csv", "sweep_full/results.csv"):
        assert (out / f).is_file(), f
    assert not list(out.glob("sweep_*/.lock"))  # a finished scenario leaves no sweep lock behind
    for key in ("unidentifiable", "redundant", "table_7_3", "table_7_5", "error_vs_n", "joint3_spread",
                "parameters_full", "parameters_partial"):
        assert key in s
    for table in ("table_7_3", "table_7_5"):
        for design in ("optimal", "random"):
            v = s[table][design]["validation"]
            for k in ("position_rms_m", "position_max_m", "position_std_m", "direction_rms_rad", "direction_max_rad"):
                assert k in v
    for kind in ("full", "partial"):
        for design in ("optimal", "random"):
            for e in s["error_vs_n"][kind][design].values():
                assert {"median_weighted_error_m", "median_position_rms_m", "median_direction_rms_rad"} <= set(e)
    for name in PARTIAL_FREE:
        e = s["parameters_partial"][name]
        assert {"true", "identified_optimal", "identified_random", "std", "thesis"} <= set(e)


def test_identifiability_and_accuracy_as_the_thesis(default_run):
    _, s = default_run
    assert set(s["unidentifiable"]) == UNIDENTIFIABLE
    assert set(s["redundant"]) == {"theta3", "theta4"}
    for design in ("optimal", "random"):
        full = s["table_7_3"][design]["validation"]
        part = s["table_7_5"][design]["validation"]
        assert full["position_rms_m"] < 60e-6 and full["direction_rms_rad"] < math.radians(0.3)  # thesis 44 um, 0.23
        assert part["position_rms_m"] < 80e-6 and part["direction_rms_rad"] < math.radians(0.3)  # thesis 59 um, 0.22
    assert all(s["converged"].values())


def test_joint3_spread_behaves_as_figure_7_11(default_run):
    """Without the spread term the optimal points bunch joint 3 (< half the random spread);
    with the thesis' term it is clipped at sigma_th + r/2 = 1.4 mm (c of 7.8)."""
    _, s = default_run
    j = s["joint3_spread"]
    assert j["optimal_plain"]["std_m"] < 0.5 * j["random"]["std_m"]
    assert 1.2e-3 <= j["optimal_spread"]["std_m"] <= 1.4e-3 + 1e-6
    assert s["face_fraction"]["optimal"] > s["face_fraction"]["random"]  # Figure 7.4


def test_every_freed_parameter_within_four_sigma_without_unmodeled_errors(tmp_path):
    s = run_iriss(IrissScenarioOptions(quick=True, cmm="ideal-pz", unmodeled="none", sweep_seeds=0), tmp_path)
    for which in ("parameters_full", "parameters_partial"):
        for name, e in s[which].items():
            for design in ("optimal", "random"):
                if e[f"fixed_{design}"]:
                    continue
                z = (e[f"identified_{design}"] - e["true"]) / e[f"std_{design}"]
                assert abs(z) < 4, (which, design, name, z)


def test_the_design_obeys_the_world_s_cube_and_tool_angle():
    """scenario iriss and sweep read the optimal design's cube and tool angle from design.toml's
    copies: a world.toml edited to phi_th_deg = 70 left 14 of 20 optimal points below 70 deg (the
    bench audit), while the random points obeyed it."""
    from dataclasses import replace

    from calib.design import load_constraints
    from scenes import scene_dir
    from sim.studies.experiment import cube_constraints, cube_settings
    from sim.studies.simulate import SimulateOptions, load_scene

    robot, world = load_scene(SimulateOptions("iriss", seed=0))
    settings = cube_settings(world)
    for name in ("design.toml", "design-partial.toml"):
        plain = load_constraints(scene_dir("iriss") / name, robot)
        same = cube_constraints(scene_dir("iriss") / name, robot, settings)  # the copies agree: unchanged
        assert (same.workspace, same.tool_angle, same.spread) == (plain.workspace, plain.tool_angle, plain.spread)
        edited = cube_constraints(scene_dir("iriss") / name, robot,
                                  replace(settings, phi_th_deg=70.0, cube_center_m=(0.001, 0.0, 0.008)))
        assert edited.tool_angle.min_deg == 70.0 and edited.tool_angle.axis == plain.tool_angle.axis
        assert edited.workspace.min == pytest.approx((-0.001, -0.002, 0.006)) and edited.workspace.frame == "cmm"
        assert edited.spread == plain.spread and edited.joint_sigma == plain.joint_sigma


def test_the_partial_finding_names_its_ratio_apart_from_the_table_s():
    """The table gives the median of per-seed ratios, the text a ratio of medians, both as "median e_w
    ratio": 2.647 and 2.49 for the same N (the bench audit of 2026-12-24)."""
    from sim.studies.iriss import _partial_finding

    part = {d: {"10": {"median_weighted_error_m": v}} for d, v in (("optimal", 2.49e-5), ("random", 1e-5))}
    text = _partial_finding({"error_vs_n": {"partial": part}})[0]
    assert "ratio of the median e_w, optimal over random: N = 10: 2.49; the table's is the median of the per-seed" \
        in text


def test_face_fraction_counts_points_near_the_surface_not_everything_outside():
    """Figure 7.4's fraction within 0.3 mm of a face counted every point outside the cube, however far
    (the report audit: "optimal 1.00" where 45 % of the points were within 0.3 mm of the surface)."""
    from types import SimpleNamespace

    from sim.studies.iriss import _face_fraction

    cube = SimpleNamespace(cube_center_m=(0.01, 0.0, -0.02), cube_size_m=4e-3)
    c = np.array(cube.cube_center_m)
    points = c + np.array([[0.0, 0.0, 0.0],            # the centre: 2 mm from every face
                           [1.8e-3, 0.0, 0.0],         # inside, 0.2 mm from a face
                           [2.25e-3, 0.0, 0.0],        # outside, 0.25 mm from a face
                           [3.7e-3, 0.0, 0.0],         # outside, 1.7 mm from it
                           [2.2e-3, 2.2e-3, 2.2e-3],   # outside a corner, sqrt(3) 0.2 = 0.35 mm from it
                           [1.0e-3, -1.95e-3, 0.5e-3]])
    assert _face_fraction(points, cube) == pytest.approx(3 / 6)
    assert math.isnan(_face_fraction(np.zeros((0, 3)), cube))


def test_the_report_says_which_designed_poses_the_device_rejected():
    from sim.studies.iriss import _rejected_note

    s = {"counts": {"points": 20, "optimal_measured": 19, "partial_optimal_measured": 20},
         "rejected": {"optimal": {"poor scan (few tip points: 19 (< 20))": 1}}, "rejected_partial": {}}
    assert _rejected_note(s) == (" (full optimal: 19 measured, 1 designed pose(s) rejected by the device (poor "
                                 "scan (few tip points: 19 (< 20)): 1))")
    s["counts"]["optimal_measured"] = 20
    assert _rejected_note(s) == ""
