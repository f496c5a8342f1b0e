"""`fkcal scenario ar607 --quick` end to end: the thesis' chapter 6 findings, read from
summary.json (issue acceptance of the scenario)."""

import argparse
import json
import re
from html.parser import HTMLParser

import numpy as np
import pytest

from fkcal.cli import main
from sim.studies.pages import markdown_to_html

# Issue 15 item 5: residual per point, QQ of whitened residuals, workspace error map,
# identified - true with 1-sigma bars.
FIGURES = ("residuals", "qq", "workspace", "parameters")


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
                 *(f"figure_{k}.png" for k in FIGURES), "data/calibration.csv", "data/validation.csv",
                 "data/truth.json"):
        assert (out / name).is_file(), name
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 3 + len(FIGURES)  # self-contained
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
    assert len(zs) == 34  # the CT parameters too (their z had been left out: the scenario audit)
    worst = max(zs, key=lambda n: abs(zs[n]))
    assert abs(zs[worst]) < 4.0, (worst, zs[worst])


class _StrictHTML(HTMLParser):
    """Every element closed in order, lists and table rows where HTML allows them."""

    VOID = {"meta", "img", "br", "hr", "link", "input"}
    PARENTS = {"li": {"ul", "ol"}, "tr": {"thead", "tbody", "table"}, "td": {"tr"}, "th": {"tr"},
               "thead": {"table"}, "tbody": {"table"}}

    def __init__(self):
        super().__init__()
        self.stack, self.problems, self.seen = [], [], set()

    def handle_starttag(self, tag, attrs):
        self.seen.add(tag)
        names = [a for a, _ in attrs]
        if len(names) != len(set(names)):
            self.problems.append(f"duplicate attribute in <{tag}>")
        if tag in self.PARENTS and (not self.stack or self.stack[-1] not in self.PARENTS[tag]):
            self.problems.append(f"<{tag}> inside <{self.stack[-1] if self.stack else None}>")
        if tag == "img" and "alt" not in names:
            self.problems.append("<img> without alt")
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.problems.append(f"</{tag}> closes <{self.stack[-1] if self.stack else None}>")
        else:
            self.stack.pop()


def _html_problems(text: str) -> list[str]:
    parser = _StrictHTML()
    parser.feed(text)
    parser.close()
    problems = parser.problems + [f"<{t}> not closed" for t in parser.stack]
    if not text.startswith("<!DOCTYPE html>\n<html lang="):
        problems.append("no doctype / language")
    if not {"html", "head", "title", "body", "meta"} <= parser.seen:
        problems.append(f"missing document elements: {parser.seen}")
    if "**" in text:
        problems.append("unrendered ** in the HTML")
    return problems


def test_the_html_checker_catches_broken_markup():
    assert _html_problems("<!DOCTYPE html>\n<html lang='en'><head><meta><title>x</title></head><body>"
                          "<li>a</li><p><b></p></body></html>")  # a bare li, misnested b
    md = "# T\n\n- one **two**\n- `three`\n\n| a | b |\n| --- | --- |\n| 1 | 2 |\n\n![f](x.png)\ntext"
    assert _html_problems(markdown_to_html(md, "t")) == []


def test_report_is_valid_html_with_the_new_figures_and_notes(quick):
    out, s = quick
    html = (out / "report.html").read_text()
    assert _html_problems(html) == []
    md = (out / "report.md").read_text()
    for key in FIGURES:
        assert f"(figure_{key}.png)" in md, key
    # The report's per-point data: one whitened residual per coordinate, one tool position per point.
    assert len(s["whitened_residuals"]["calibration"]) == 3 * s["counts"]["calibration"]
    assert len(s["whitened_residuals"]["validation"]) == 3 * s["counts"]["validation"]
    assert np.array(s["validation_tool_position_m"]).shape == (s["counts"]["validation"], 3)
    # CT sigma in mm and deg with significant digits, never 0.0000 m.
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in md.splitlines() if line.startswith("| ct_")}
    assert set(rows) == {"ct_x", "ct_y", "ct_z", "ct_r1", "ct_r2", "ct_r3"}
    for name, (unit, _true, _ident, sigma, _z, thesis) in rows.items():
        assert unit == ("mm" if name in ("ct_x", "ct_y", "ct_z") else "deg"), (name, unit)
        assert float(sigma) > 0 and not sigma.startswith("0.0000"), (name, sigma)
        assert thesis.endswith("(= true)"), (name, thesis)  # Table 6.2's CT is the simulator's tracker pose
    assert "the simulator's truth" in md
    # The default bench is several times cleaner than the real cell: the report says so, and why.
    assert "This bench is more ideal than the thesis' cell" in md and "--unmodeled default" in md


def test_help_of_the_bench_commands_lists_every_option_with_its_default():
    from fkcal.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for command in ("simulate", "scenario", "localize", "oct-precision"):
        p = sub.choices[command]
        text = p.format_help()
        for action in p._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help, (command, action.dest)
            if action.option_strings and action.default not in (None, False):
                assert f"(default: {action.default})" in " ".join(text.split()), (command, action.dest)


def test_no_option_states_its_default_twice():
    """The formatter adds "(default: X)"; a help text that already says "(default X)" showed both."""
    from fkcal.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for command, p in sub.choices.items():
        for action in p._actions:
            if not action.option_strings or isinstance(action, argparse._HelpAction):
                continue
            text = " ".join(p.formatter_class(command)._expand_help(action).split()) if action.help else ""
            assert len(re.findall(r"\(default\b", text)) <= 1, (command, action.option_strings, text)


def test_a_calibration_that_did_not_converge_is_said_and_exit_3(quick, monkeypatch, capsys, tmp_path):
    """With the tracker at 3 mm every calibration of the study ended 'local minimum suspected', yet the report
    showed Table 6.3 as results, said 'same optimum', and the scenario exited 0 (the scenario audit). The
    report now says which did not converge, and the command warns and exits 3."""
    import sim.studies.scenario as study
    from sim.studies.report import markdown

    _, s = quick
    figures = dict.fromkeys(("convergence", "payload", "scenarios", "residuals", "qq", "workspace", "parameters"),
                            "x.png")
    assert "Not converged" not in markdown(s, figures)
    bad = {**s, "converged": {**s["converged"], "ct+dh": False}}
    text = markdown(bad, figures)
    assert "**Not converged**: The calibration(s) ct+dh of this study did not converge" in text
    monkeypatch.setattr(study, "scenario_study", lambda options, out, force=False: (bad, tmp_path / "report.html"))
    assert main(["scenario", "ar607", "--out", str(tmp_path / "x"), "--quick"]) == 3
    assert "warning: the calibration(s) ct+dh of this study did not converge" in capsys.readouterr().err
