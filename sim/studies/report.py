"""The scenario report: figures (matplotlib, headless), ``report.md``, a self-contained
``report.html`` (figures embedded) and ``summary.json``. Every number comes from the
summary computed in the run; the thesis' figures come from ``thesis_reference.toml``.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from calib.units import to_display, unit_of  # noqa: E402
from sim.studies.pages import png_bytes, write_pages  # noqa: E402

PARAM_LABEL = {"ct": "CT", "ct+dh": "CT+DH", "ct+dh+c": "CT+DH+C"}


def convergence_figure(summary: dict) -> bytes:
    """Figures 6.6 and 6.7: cost per iteration, nested vs generic, for three CT guesses."""
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8), sharey=True)
    titles = {"good": "good CT guess (6.6a)", "bad": "r_mb,z off by 10 deg (6.6b)", "very_bad": "CT = 0 (6.7)"}
    for ax, (name, curves) in zip(axes, summary["convergence"].items(), strict=True):
        for scheme, style in (("nested", "o-"), ("generic", "s--")):
            cost = np.maximum(np.array(curves[scheme]), 1e-300)
            ax.semilogy(np.arange(cost.size), cost, style, ms=3, label=scheme)
        ax.set_title(titles[name])
        ax.set_xlabel("iteration")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("cost S = sum r^2 (whitened)")
    axes[0].legend()
    return png_bytes(fig)


def payload_figure(summary: dict) -> bytes:
    """Figure 6.5: validation position error per payload, CT+DH vs CT+DH+C."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    payload = np.array(summary["validation_payload_n"])
    weights = sorted(set(payload.tolist()))
    for ax, p in zip(axes, ("ct+dh", "ct+dh+c"), strict=True):
        e = np.array(summary["errors"][p]["validation"]) * 1e3
        ax.boxplot([e[payload == w] for w in weights], tick_labels=[f"{w:g} N" for w in weights])
        ax.set_title(f"{PARAM_LABEL[p]}: validation points")
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].set_ylabel("position error [mm]")
    return png_bytes(fig)


def scenario_figure(summary: dict) -> bytes:
    """Figure 6.4: position error of calibration and validation points per parameter set."""
    fig, ax = plt.subplots(figsize=(9, 3.8))
    data, labels = [], []
    for p in ("ct", "ct+dh", "ct+dh+c"):
        for which in ("calibration", "validation"):
            data.append(np.array(summary["errors"][p][which]) * 1e3)
            labels.append(f"{PARAM_LABEL[p]}\n{which}")
    ax.boxplot(data, tick_labels=labels)
    ax.set_yscale("log")
    ax.set_ylabel("position error [mm]")
    ax.grid(True, axis="y", which="both", alpha=0.3)
    return png_bytes(fig)


def _mm(v) -> str:
    return "–" if v is None else f"{v * 1e3:.3f}"


def _thesis_like_ratios(summary: dict) -> list[str]:
    """The ratios the thesis-like error budget is judged by (issue 12), beside the thesis'."""
    t, th = summary["table_6_3"], summary["thesis"]["table_6_3"]

    def rms(table, key):
        return table[key]["position_rms_m"] if isinstance(table.get(key), dict) else None

    ours = (t["ct+dh+c"]["validation"]["position_rms_m"] / t["ct+dh+c"]["calibration"]["position_rms_m"],
            t["ct+dh"]["validation"]["position_rms_m"] / t["ct+dh+c"]["validation"]["position_rms_m"])
    theirs = (rms(th, "ct+dh+c.validation") / rms(th, "ct+dh+c.calibration"),
              rms(th, "ct+dh.validation") / rms(th, "ct+dh+c.validation"))
    return [f"Thesis-like error budget (scenes/ar607/README.md): validation / calibration rms with CT+DH+C "
            f"{ours[0]:.2f} (thesis {theirs[0]:.2f}); CT+DH / CT+DH+C validation rms {ours[1]:.2f} "
            f"(thesis {theirs[1]:.2f})."]


def markdown(summary: dict, figures: dict[str, str]) -> str:
    """The report in Markdown; ``figures`` maps figure keys to image references."""
    th = summary["thesis"]
    lines = [
        "# AR-607 calibration in the simulator (thesis chapter 6)",
        "",
        f"Seed {summary['seed']}{', quick run' if summary['quick'] else ''}, unmodeled errors: "
        f"{summary['unmodeled']}. Data: {summary['counts']['registration']} registration, "
        f"{summary['counts']['calibration']} calibration and {summary['counts']['validation']} validation points "
        "(27 x 3 SMR mounts x 3 payloads and 100 x 3 x 3 in the thesis, 6.1). Every number below was computed in "
        "this run; the thesis' values come from `sim/thesis_reference.toml`.",
        "",
        "## Identifiability at nominal (6.2)",
        "",
        f"Unidentifiable: **{', '.join(summary['unidentifiable'])}** "
        f"(thesis: {', '.join(th['section_6_2']['unidentifiable'])}); "
        f"{summary['n_identified']} parameters identified (thesis: {th['section_6_2']['n_identified']}).",
        "",
    ]
    ident = summary["identifiability"]
    for name, cause in ident["redundant_causes"].items():
        lines.append(f"- {name}: redundant: {cause}")
    for g in ident["dependent"]:
        lines.append(f"- {{{', '.join(g['names'])}}}: {g['cause']}; fixed {', '.join(g['fixed'])}")
    lines += ["", "## Residual position error (Table 6.3), mm", "",
              "| points | parameters | rms | max | std | thesis rms | thesis max | thesis std |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for which in ("calibration", "validation"):
        for p in ("ct", "ct+dh", "ct+dh+c"):
            m = summary["table_6_3"][p][which]
            t = th["table_6_3"].get(f"{p}.{which}", {})
            lines.append(
                f"| {which} | {PARAM_LABEL[p]} | {_mm(m['position_rms_m'])} | {_mm(m['position_max_m'])} | "
                f"{_mm(m['position_std_m'])} | {_mm(t.get('position_rms_m'))} | {_mm(t.get('position_max_m'))} | "
                f"{_mm(t.get('position_std_m'))} |"
            )
    if summary["unmodeled"] == "thesis-like":
        lines += ["", *_thesis_like_ratios(summary)]
    lines += ["", f"![position errors]({figures['scenarios']})", "",
              "## Validation error by payload (6.3.2, Figure 6.5), rms in mm", "",
              "| parameters | " + " | ".join(f"{w} N" for w in summary["validation_by_payload"]["ct+dh"]) + " |",
              "| --- | " + " | ".join("---" for _ in summary["validation_by_payload"]["ct+dh"]) + " |"]
    for p in ("ct+dh", "ct+dh+c"):
        row = summary["validation_by_payload"][p]
        lines.append(f"| {PARAM_LABEL[p]} | " + " | ".join(_mm(v["position_rms_m"]) for v in row.values()) + " |")
    lines += ["", f"![payload]({figures['payload']})", "",
              "## Identified parameters (CT+DH+C, Tables 6.1 and 6.2)", "",
              "Deviations from nominal in mm, deg and 1e-3 deg/(N m); CT values in m and deg; "
              "z = (identified - true) / sigma.", "",
              "| parameter | unit | true | identified | 1 sigma | z | thesis |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for name, e in summary["parameters"].items():
        kind = e["kind"]
        base = 0.0 if kind.startswith("ct_") else e["nominal"]
        def show(v, kind=kind, base=base):
            return "–" if v is None else f"{to_display(kind, v - base):.4f}"

        if e["fixed"]:
            std = "fixed"
        elif e["std"] is None or not np.isfinite(e["std"]):
            std = "unidentifiable"
        else:
            std = f"{to_display(kind, e['std']):.4f}"
        z = f"{e['z']:+.2f}" if "z" in e else ""
        lines.append(f"| {name} | {unit_of(kind)} | {show(e['true'])} | {show(e['identified'])} | {std} | {z} | "
                     f"{show(e.get('thesis'))} |")
    nvg = summary["nested_vs_generic"]
    t = nvg["thesis"]
    lines += [
        "", "## Nested versus generic scheme (6.3.3)", "",
        f"Same optimum: largest parameter difference {nvg['max_abs_param_difference']:.2e} (SI), "
        f"{nvg['max_difference_in_sigma']:.2e} of the parameter's sigma.", "",
        "| scheme | iterations | ms per iteration | Jacobian share | thesis iterations | thesis s per iteration |",
        "| --- | --- | --- | --- | --- | --- |",
        f"| nested | {nvg['nested']['iterations']} | {nvg['nested']['time_per_iteration_s'] * 1e3:.2f} | "
        f"{nvg['nested']['jacobian_share'] * 100:.0f}% | {t['nested_iterations']} | {t['nested_time_per_iteration_s']} |",
        f"| generic | {nvg['generic']['iterations']} | {nvg['generic']['time_per_iteration_s'] * 1e3:.2f} | "
        f"{nvg['generic']['jacobian_share'] * 100:.0f}% | {t['generic_iterations_good']} | "
        f"{t['generic_time_per_iteration_s']} |",
        "", "The thesis spent 96% of each iteration on a finite-difference Jacobian; here it is analytic.", "",
        "### Robustness to the CT initial guess (Figures 6.6, 6.7)", "",
        "| CT guess | nested iterations | generic iterations | generic converged | generic at the optimum |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, r in summary["robustness"].items():
        lines.append(f"| {name.replace('_', ' ')} | {r['nested_iterations']} | {r['generic_iterations']} | "
                     f"{r['generic_converged']} | {r['generic_reached_optimum']} |")
    lines += ["", f"![convergence]({figures['convergence']})", ""]
    return "\n".join(lines)


def write_report(summary: dict, out: str | Path) -> Path:
    """Write figures, report.md, report.html and summary.json into ``out``."""
    pngs = {"convergence": convergence_figure(summary), "payload": payload_figure(summary),
            "scenarios": scenario_figure(summary)}
    return write_pages(out, "AR-607 scenario", lambda figs: markdown(summary, figs), pngs, summary)
