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
    # Each panel its own y axis: CT+DH errors are several times CT+DH+C's (a shared axis
    # flattened the CT+DH+C boxes to a line).
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    payload = np.array(summary["validation_payload_n"])
    weights = sorted(set(payload.tolist()))
    for ax, p in zip(axes, ("ct+dh", "ct+dh+c"), strict=True):
        e = np.array(summary["errors"][p]["validation"]) * 1e3
        ax.boxplot([e[payload == w] for w in weights], tick_labels=[f"{w:g} N" for w in weights])
        ax.set_title(f"{PARAM_LABEL[p]}: validation points")
        ax.set_xlabel("payload")
        ax.set_ylabel("position error [mm]")
        ax.set_ylim(bottom=0.0)
        ax.grid(True, axis="y", alpha=0.3)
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


PAYLOAD_COLORS = ("tab:blue", "tab:orange", "tab:red", "tab:green", "tab:purple")


def residuals_figure(summary: dict) -> bytes:
    """Position error of every calibration and validation point (CT+DH+C), by payload."""
    fig, axes = plt.subplots(1, 2, figsize=(13, 3.8), gridspec_kw={"width_ratios": [1, 2]})
    for ax, which in zip(axes, ("calibration", "validation"), strict=True):
        e = np.array(summary["errors"]["ct+dh+c"][which]) * 1e3
        payload = np.array(summary[f"{which}_payload_n"])
        for k, w in enumerate(sorted(set(payload.tolist()))):
            idx = np.flatnonzero(payload == w)
            ax.plot(idx, e[idx], "o", ms=2.5, color=PAYLOAD_COLORS[k % len(PAYLOAD_COLORS)], label=f"{w:g} N")
        rms = float(np.sqrt(np.mean(e**2)))
        ax.axhline(rms, color="k", ls="--", lw=1, label=f"rms {rms:.3f} mm")
        ax.set_title(f"CT+DH+C: {which} points")
        ax.set_xlabel("point (file row)")
        ax.set_ylabel("position error [mm]")
        ax.set_ylim(bottom=0.0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    return png_bytes(fig)


# Parameter kinds in the report: (label, factor from SI, unit). CT lengths in mm, so that
# their sigma reads as a number (it was 0.0000 m).
REPORT_UNITS = {
    "length": ("DH lengths", 1e3, "mm"),
    "angle": ("DH angles", np.rad2deg(1.0), "deg"),
    "compliance": ("compliance", np.rad2deg(1.0) * 1e3, "1e-3 deg/(N m)"),
    "ct_length": ("CT position", 1e3, "mm"),
    "ct_angle": ("CT angles", np.rad2deg(1.0), "deg"),
}


def parameter_error_figure(summary: dict) -> bytes:
    """Identified minus true value of every identified parameter, with its 1-sigma bar
    (simulation: the truth is known); one panel per kind, each in its own unit."""
    groups: dict[str, list] = {}
    for name, e in summary["parameters"].items():
        if e["fixed"] or e["std"] is None or not np.isfinite(e["std"]):
            continue
        groups.setdefault(e["kind"], []).append((name, e["identified"] - e["true"], e["std"]))
    kinds = [k for k in REPORT_UNITS if k in groups]
    widths = [max(len(groups[k]), 3) for k in kinds]
    fig, axes = plt.subplots(1, len(kinds), figsize=(15, 4.2), gridspec_kw={"width_ratios": widths}, squeeze=False,
                             layout="constrained")
    for ax, kind in zip(axes[0], kinds, strict=True):
        label, factor, unit = REPORT_UNITS[kind]
        names, diff, std = zip(*groups[kind], strict=True)
        x = np.arange(len(names))
        ax.errorbar(x, np.array(diff) * factor, yerr=np.array(std) * factor, fmt="o", ms=4, capsize=3)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xticks(x, names, rotation=90, fontsize=8)
        ax.set_title(f"{label} [{unit}]", fontsize=10)
        ax.grid(True, axis="y", alpha=0.3)
    fig.suptitle("CT+DH+C: identified - true value, bars 1 sigma (each panel in its unit)", fontsize=11)
    return png_bytes(fig)


def workspace_figure(summary: dict) -> bytes:
    """Validation error (CT+DH+C) against where the tool was, base frame: top and side views."""
    p = np.array(summary["validation_tool_position_m"])
    e = np.array(summary["errors"]["ct+dh+c"]["validation"]) * 1e3
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    order = np.argsort(e)  # the largest errors drawn last, on top
    views = ((p[:, 0], p[:, 1], "x [m]", "y [m]", "top view"),
             (np.hypot(p[:, 0], p[:, 1]), p[:, 2], "distance from the joint-1 axis [m]", "z [m]", "side view"))
    for ax, (u, v, xl, yl, title) in zip(axes, views, strict=True):
        sc = ax.scatter(u[order], v[order], c=e[order], s=12, cmap="viridis", vmin=0.0, vmax=float(e.max()))
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_title(f"validation points, {title} (base frame)", fontsize=10)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    fig.colorbar(sc, ax=axes, label="CT+DH+C validation position error [mm]")
    return png_bytes(fig)


def qq_figure(summary: dict) -> bytes:
    """Normal QQ plot of the whitened residuals (y - f) / sigma of CT+DH+C, per coordinate."""
    from scipy.stats import norm

    vf = summary["variance_factor"]["ct+dh+c"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for ax, which in zip(axes, ("calibration", "validation"), strict=True):
        r = np.sort(np.array(summary["whitened_residuals"][which]))
        q = norm.ppf((np.arange(1, r.size + 1) - 0.5) / r.size)
        ax.plot(q, r, ".", ms=3, label=f"{which} ({r.size} coordinates)")
        lim = float(max(abs(q).max(), 1.0))
        ax.plot([-lim, lim], [-lim, lim], "k--", lw=1, label="N(0, 1): the a priori sigma")
        if which == "calibration" and np.isfinite(vf) and vf > 0:
            s = float(np.sqrt(vf))
            ax.plot([-lim, lim], [-lim * s, lim * s], "r:", lw=1, label=f"slope sqrt(variance factor) = {s:.2f}")
        ax.set_xlabel("standard normal quantile")
        ax.set_ylabel("whitened residual")
        ax.set_title(f"CT+DH+C: {which}", fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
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


def _sigma(v: float) -> str:
    """A 1-sigma value with three significant digits (never 0.0000)."""
    return f"{v:#.3g}"


def _same(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-12 * max(abs(a), abs(b), 1e-300)


def edited_scene_note(summary: dict) -> list[str]:
    """A report's warning that its world was an edited scene folder (``--scenes``), or nothing.

    The reports' descriptions of the world (its error sources and their magnitudes, the truth
    from the thesis' tables) are the shipped scene's; an edited copy's differ.
    """
    if not summary.get("scene_edited"):
        return []
    return [f"**Edited scene**: this run read a scene folder that differs from the installed one (`--scenes`; "
            f"world sha256 {summary['world_sha256'][:12]}...). Every number below is this run's, but where the text "
            "describes the world (its error sources and their magnitudes, a truth from the thesis' tables) it "
            "describes the shipped scene: see the copy's world.toml.", ""]


def not_converged_text(summary: dict) -> str:
    """One sentence naming the calibrations (``summary["converged"]`` keys) that did not converge, or ""
    (a study had shown their tables as results, with exit 0: the scenario audit, a tracker at 3 mm)."""
    if not (names := [name for name, ok in summary.get("converged", {}).items() if not ok]):
        return ""
    return (f"the calibration(s) {', '.join(names)} of this study did not converge (their status in summary.json; "
            "fkcal calibrate on the same data exits 3): the tables and figures that rest on them are not calibrations")


def not_converged_note(summary: dict) -> list[str]:
    """A report's warning that some of its calibrations did not converge, or nothing."""
    text = not_converged_text(summary)
    return [f"**Not converged**: {text[0].upper()}{text[1:]}.", ""] if text else []


def _thesis_column_note(summary: dict) -> list[str]:
    """What the thesis column is in this run."""
    if summary.get("scene_edited"):
        return ["The thesis column holds the thesis' identified values (Tables 6.1, 6.2). This world is an edited "
                "scene's, so where it says (= true) the number equals this world's truth, and elsewhere the "
                "thesis' value is not the truth here.", ""]
    if summary.get("truth", "table") != "table":
        return ["The thesis column holds the thesis' identified values (Tables 6.1, 6.2); this world's truth "
                "was drawn at random around nominal, so they are not the true values here.", ""]
    return ["The thesis column holds the thesis' identified values (Tables 6.1, 6.2; its nominal where the "
            "thesis fixed a parameter). In this simulated world they are **the simulator's truth**: the cell "
            "was built from Table 6.1's deviations and compliance, with Table 6.2's calibrated CT as the "
            "tracker's pose (`scenes/ar607/world.toml`), so the thesis column equals the true column wherever "
            "it says (= true); the exceptions are the canonical parameters (d1, theta1, d2, held at nominal) "
            "and C1, which the thesis does not report (the simulator assumes it equal to C2).", ""]


# Why the simulated cell is cleaner than the real one, per --unmodeled preset.
MORE_IDEAL_WHY = {
    "none": "This run has no error source outside the calibration model (`--unmodeled none`): what remains is "
            "the tracker's noise, so the fit reaches the noise floor.",
    "default": "The simulated world contains only a few error sources the model lacks (`--unmodeled default`: a "
               "transmission error of 0.003-0.005 deg per joint, 20 um SMR mount machining, a 2 % torque-gain "
               "error); the real cell also had, for example, reducer lost motion, link bending, thermal drift and "
               "tracker errors at its specification. `--unmodeled thesis-like` adds a sourced budget of these "
               "(scenes/ar607/README.md).",
    "thesis-like": "Even the thesis-like error budget (every magnitude sourced in scenes/ar607/README.md, none "
                   "tuned) leaves the simulated cell more accurate than the real one; what else the real cell had "
                   "is not known from the thesis.",
}


def _more_ideal_note(summary: dict) -> list[str]:
    """A sentence when this bench's CT+DH+C validation error is well below the thesis' (and why)."""
    ours = summary["table_6_3"]["ct+dh+c"]["validation"]["position_rms_m"]
    ref = summary["thesis"]["table_6_3"].get("ct+dh+c.validation", {}).get("position_rms_m")
    if ref is None or ours >= ref / 1.5:
        return []
    why = "" if summary.get("scene_edited") else MORE_IDEAL_WHY.get(summary["unmodeled"], "")
    return ["", f"**This bench is more ideal than the thesis' cell**: CT+DH+C validation rms {ours * 1e3:.3f} mm "
                f"against the thesis' {ref * 1e3:.3f} mm ({ref / ours:.1f} times lower). {why}"]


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
        "this run; the thesis' values come from `sim/studies/thesis_reference.toml`.",
        "",
        *edited_scene_note(summary),
        *not_converged_note(summary),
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
    lines += _more_ideal_note(summary)
    lines += ["", f"![position errors]({figures['scenarios']})", "",
              "### Residual per point", "",
              "The position error of every calibration and validation point with CT+DH+C, in file order "
              "(`data/calibration.csv`, `data/validation.csv`), coloured by payload.", "",
              f"![residual per point]({figures['residuals']})", "",
              "### Whitened residuals", "",
              "Normal QQ plot of (measured - model) / sigma per coordinate with CT+DH+C, sigma the tracker's a priori "
              f"noise model; variance factor of the fit {summary['variance_factor']['ct+dh+c']:.3g}. On the dashed "
              "line the residuals are the noise the model assumes; a steeper slope means errors the model does not "
              "contain, curved tails non-Gaussian ones.", "",
              f"![QQ plot]({figures['qq']})", "",
              "## Validation error by payload (6.3.2, Figure 6.5), rms in mm", "",
              "| parameters | " + " | ".join(f"{w} N" for w in summary["validation_by_payload"]["ct+dh"]) + " |",
              "| --- | " + " | ".join("---" for _ in summary["validation_by_payload"]["ct+dh"]) + " |"]
    for p in ("ct+dh", "ct+dh+c"):
        row = summary["validation_by_payload"][p]
        lines.append(f"| {PARAM_LABEL[p]} | " + " | ".join(_mm(v["position_rms_m"]) for v in row.values()) + " |")
    lines += ["", f"![payload]({figures['payload']})", "",
              "## Validation error over the workspace", "",
              "Position error of each validation point with CT+DH+C against where the tool was (base frame, "
              "calibrated model), seen from above and from the side.", "",
              f"![workspace error map]({figures['workspace']})", "",
              "## Identified parameters (CT+DH+C, Tables 6.1 and 6.2)", "",
              "DH and compliance values are deviations from nominal; CT values are absolute (position of the "
              "base in the tracker frame in mm, ZYX angles in deg); 1 sigma in the same unit; "
              "z = (identified - true) / sigma."
              + ("" if summary["unmodeled"] == "none" else
                 f" With unmodeled errors (this run's preset: {summary['unmodeled']}) the estimates absorb part of "
                 "them, so z holds that bias as well as the noise: only --unmodeled none is a recovery test "
                 "(every z within 4)."), ""]
    lines += _thesis_column_note(summary)
    lines += ["| parameter | unit | true | identified | 1 sigma | z | thesis |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    as_truth = summary.get("truth", "table") == "table"
    for name, e in summary["parameters"].items():
        kind = e["kind"]
        base = 0.0 if kind.startswith("ct_") else e["nominal"]
        _, factor, unit = REPORT_UNITS[kind]

        def show(v, factor=factor, base=base):
            return "–" if v is None else f"{(v - base) * factor:.4f}"

        if e["fixed"]:
            std = "fixed"
        elif e["std"] is None or not np.isfinite(e["std"]):
            std = "unidentifiable"
        else:
            std = _sigma(e["std"] * factor)
        z = f"{e['z']:+.2f}" if "z" in e else ""
        thesis = show(e.get("thesis"))
        if as_truth and e.get("thesis") is not None and _same(e["thesis"], e["true"]):
            thesis += " (= true)"
        lines.append(f"| {name} | {unit} | {show(e['true'])} | {show(e['identified'])} | {std} | {z} | {thesis} |")
    lines += ["", "Identified minus true, with 1-sigma bars (the simulation knows the truth); about 68 % of the "
              "bars should cross zero when the noise model is right and nothing unmodeled biases the fit.", "",
              f"![identified minus true]({figures['parameters']})"]
    nvg = summary["nested_vs_generic"]
    t = nvg["thesis"]
    lines += [
        "", "## Nested versus generic scheme (6.3.3)", "",
        f"Same optimum: largest parameter difference {nvg['max_abs_param_difference']:.2e} (SI), "
        f"{nvg['max_difference_in_sigma']:.2e} of the parameter's sigma.", "",
        "| scheme | iterations | ms per iteration | Jacobian share | thesis iterations | thesis s per iteration |",
        "| --- | --- | --- | --- | --- | --- |",
        f"| nested | {nvg['nested']['iterations']} | {nvg['nested']['time_per_iteration_s'] * 1e3:.2f} | "
        f"{nvg['nested']['jacobian_share'] * 100:.0f}% | {t['nested_iterations']} | "
        f"{t['nested_time_per_iteration_s']} |",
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
            "scenarios": scenario_figure(summary), "residuals": residuals_figure(summary),
            "qq": qq_figure(summary), "workspace": workspace_figure(summary),
            "parameters": parameter_error_figure(summary)}
    return write_pages(out, "AR-607 scenario", lambda figs: markdown(summary, figs), pngs, summary)
