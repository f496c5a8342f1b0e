"""`fkcal scenario ar607 --quick` end to end: the thesis' chapter 6 findings, read from
summary.json (issue acceptance of the scenario)."""

import json

import numpy as np
import pytest

from fkcal.cli import main


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("scenario")
    assert main(["scenario", "ar607", "--out", str(out), "--quick", "--seed", "0"]) == 0
    return out, json.loads((out / "summary.json").read_text())


@pytest.fixture(scope="module")
def quick_clean(tmp_path_factory):
    out = tmp_path_factory.mktemp("scenario_clean")
    assert main(["scenario", "ar607", "--out", str(out), "--quick", "--unmodeled", "none"]) == 0
    return json.loads((out / "summary.json").read_text())


def test_report_files_and_contract_keys(quick):
    out, s = quick
    for name in ("report.md", "report.html", "summary.json", "figure_convergence.png", "figure_payload.png",
                 "data/calibration.csv", "data/validation.csv", "data/truth.json"):
        assert (out / name).is_file(), name
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 3  # self-contained
    assert isinstance(s["n_identified"], int)
    for p in ("ct", "ct+dh", "ct+dh+c"):
        for which in ("calibration", "validation"):
            for key in ("position_rms_m", "position_max_m", "position_std_m"):
                assert s["table_6_3"][p][which][key] > 0
        assert set(s["validation_by_payload"][p]) == {"0", "14", "28"}
    for scheme in ("nested", "generic"):
        assert {"iterations", "time_per_iteration_s"} <= set(s["nested_vs_generic"][scheme])
    assert "max_abs_param_difference" in s["nested_vs_generic"]
    for guess in ("good", "bad", "very_bad"):
        assert {"nested_iterations", "generic_iterations", "generic_converged"} <= set(s["robustness"][guess])
    for name, e in s["parameters"].items():
        assert {"true", "identified", "std", "thesis"} <= set(e), name


def test_unidentifiable_set_and_model_ordering(quick):
    _, s = quick
    assert set(s["unidentifiable"]) == {"d1", "theta1", "d2", "C1"}
    assert s["n_identified"] == 34
    rms = {p: s["table_6_3"][p]["validation"]["position_rms_m"] for p in ("ct", "ct+dh", "ct+dh+c")}
    assert rms["ct"] > rms["ct+dh"] > rms["ct+dh+c"]


def test_compliance_model_removes_the_payload_dependence(quick):
    _, s = quick
    by = s["validation_by_payload"]
    with_c = np.array([by["ct+dh+c"][w]["position_rms_m"] for w in ("0", "14", "28")])
    without = np.array([by["ct+dh"][w]["position_rms_m"] for w in ("0", "14", "28")])
    # CT+DH+C: within 15 % across payloads; CT+DH: the payload changes the error far more.
    assert with_c.max() / with_c.min() < 1.15
    assert without.max() / without.min() > 1.3
    assert without.min() > 2 * with_c.max()


def test_nested_and_generic_agree_and_nested_is_robust(quick):
    _, s = quick
    nvg = s["nested_vs_generic"]
    assert nvg["max_difference_in_sigma"] < 1e-3
    assert nvg["nested"]["iterations"] <= nvg["generic"]["iterations"]
    rob = s["robustness"]
    assert rob["good"]["nested_iterations"] <= rob["good"]["generic_iterations"]
    very_bad = rob["very_bad"]
    assert (very_bad["generic_iterations"] >= 3 * very_bad["nested_iterations"]
            or not very_bad["generic_reached_optimum"])


def test_every_identified_parameter_within_four_sigma_without_unmodeled_errors(quick_clean):
    zs = {n: e["z"] for n, e in quick_clean["parameters"].items() if "z" in e}
    assert len(zs) == 28  # 34 identified minus the 6 CT parameters
    worst = max(zs, key=lambda n: abs(zs[n]))
    assert abs(zs[worst]) < 4.0, (worst, zs[worst])
