"""The design-sweep regression baseline: a small committed sweep whose medians must stay
within bands, so that a change to the design, the solver or the simulator that makes
designs worse fails CI.

The baseline (``tests/regression/iriss_full.json``) holds, per design and N, the median
weighted error over the seeds and its band, and per N the sign of the paired comparison
where it is significant. The band is the median +- 4 standard errors of the median,
SE = 1.2533 * s / sqrt(K) with s = IQR / 1.349 (the normal-consistent spread): a rerun of
the same seeds reproduces the median exactly unless the code changed, and a change that
moves it by more than 4 SE of the seed-to-seed spread is a regression (or an improvement
to record with ``fkcal sweep ... --update-baseline``).
"""

from __future__ import annotations

import math
from pathlib import Path

from calib.io import write_json
from sim.studies.sweep import SweepOptions

BASELINE = Path(__file__).resolve().parents[2] / "tests" / "regression" / "iriss_full.json"
# The baseline sweep: IRISS full calibration, model-exact world, ideal PZ (the OCT's figures).
BASELINE_OPTIONS = SweepOptions(scene="iriss", designs=("random", "d-optimal"), ns=(6, 10, 20), seeds=8,
                                unmodeled="none", n_validation=30, workers=2)
SE_MEDIAN = 1.2533  # standard error of a normal sample's median, in units of s / sqrt(K)
BAND_SE = 4.0
SIGNIFICANT_P = 0.05


def baseline_from(summary: dict) -> dict:
    """The baseline document of a sweep summary."""
    k = summary["options"]["seeds"]
    bands: dict = {}
    for design, per_n in summary["statistics"].items():
        bands[design] = {}
        for n, s in per_n.items():
            q = s["weighted_error_m"]
            if q["median"] is None:
                continue
            spread = (q["q3"] - q["q1"]) / 1.349
            half = BAND_SE * SE_MEDIAN * spread / math.sqrt(k)
            bands[design][n] = {"median_m": q["median"], "low_m": q["median"] - half, "high_m": q["median"] + half}
    signs: dict = {}
    for design, per_n in summary["paired"].items():
        signs[design] = {n: (1 if e["median_difference_m"] > 0 else -1)
                         for n, e in per_n.items()
                         if n != "crossover_n" and e.get("n_pairs") and e["wilcoxon_p"] < SIGNIFICANT_P}
    return {"options": summary["options"], "bands": bands, "significant_signs": signs,
            "rule": f"median weighted error within +-{BAND_SE:g} SE of the median "
                    f"(SE = {SE_MEDIAN} IQR/1.349/sqrt(K)); "
                    f"paired sign kept where Wilcoxon p < {SIGNIFICANT_P}",
            "update": "fkcal sweep iriss --design random,d-optimal --n 6,10,20 --seeds 8 --unmodeled none "
                      "--n-validation 30 --out runs/baseline --update-baseline"}


def write_baseline(summary: dict, out: str | Path | None = None) -> Path:
    """Write the baseline of ``summary`` to the committed file (``out`` is not used for it)."""
    return write_json(BASELINE, "sweep-baseline", baseline_from(summary))


def regressions(summary: dict, baseline: dict) -> list[str]:
    """What left the baseline: a median outside its band, or a significant paired sign flipped."""
    problems = []
    for design, per_n in baseline["bands"].items():
        for n, band in per_n.items():
            q = summary["statistics"].get(design, {}).get(n, {}).get("weighted_error_m", {})
            med = q.get("median")
            if med is None or not band["low_m"] <= med <= band["high_m"]:
                problems.append(f"{design} N = {n}: median weighted error {med} m outside the baseline band "
                                f"[{band['low_m']:.4g}, {band['high_m']:.4g}] m")
    for design, per_n in baseline["significant_signs"].items():
        for n, sign in per_n.items():
            e = summary["paired"].get(design, {}).get(n, {})
            if not e.get("n_pairs"):
                problems.append(f"{design} N = {n}: no paired comparison")
                continue
            now = 1 if e["median_difference_m"] > 0 else -1
            if now != sign:
                problems.append(f"{design} N = {n}: paired comparison with random changed sign "
                                f"({'worse' if now > 0 else 'better'} now)")
    return problems
