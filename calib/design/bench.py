"""Figures of docs/design.md: speed and quality of the IRISS designs.

``python -m calib.design.bench [--repeats 5]`` (run with OPENBLAS_NUM_THREADS=1). Prints
medians over the repeats of: per-pose information of 3,000 candidates; the pool design
N = 60 from 3,000 (relaxed + rounding + exchange, and the whole :func:`design` call);
the point-by-point design of 60 points; and the quality figures: D-efficiency, KW gap,
log det against the best of 100 random feasible designs, the fraction of points within
0.3 mm of a cube face, and sigma(q3) of the partial-calibration design (7.2.2) without and
with the spread term against random designs.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
import tomllib
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from calib.design.api import design
from calib.design.constraints import load_constraints
from calib.design.criteria import Criterion, d_efficiency, log_det, reference_scale
from calib.design.exact import exact_design
from calib.design.information import InformationModel
from calib.design.relaxed import solve_relaxed
from calib.design.sampler import sample_feasible
from calib.parameters import ParameterLayout, nominal_vector
from calib.robot import load_robot

SCENES = Path(__file__).resolve().parents[2] / "scenes"
FULL_FIXED = ("d1", "theta1", "a2", "theta3", "d4", "theta4")
PARTIAL_FIXED = tuple(
    "d1 theta1 a1 alpha1 d2 theta2 a2 alpha2 theta3 d4 theta4 ct_x ct_y ct_z ct_r1 ct_r2 ct_r3".split()
)


def _timed(fn, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quality-seeds", type=int, default=3)
    a = ap.parse_args(argv)
    robot = load_robot(SCENES / "iriss/robot.toml")
    dev = tomllib.loads((SCENES / "iriss/world.toml").read_text())["device"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler(robot.measurement.euler, dev["euler_angles"]).as_matrix()
    T[:3, 3] = dev["xyz"]
    beta = nominal_vector(robot, T)
    con = load_constraints(SCENES / "iriss/design.toml", robot)
    names = ParameterLayout.for_robot(robot).names
    info = InformationModel(robot, beta, tuple(n for n in names if n not in FULL_FIXED), np.array(con.joint_sigma))
    pool = sample_feasible(info, con, 3000, np.random.default_rng(0))
    t_fim, B = _timed(lambda: info.blocks(pool), a.repeats)
    print(f"FIM of 3000 candidates: {t_fim * 1e3:.1f} ms (median of {a.repeats})")
    Bs = B / reference_scale(B)

    def pool60():
        rel = solve_relaxed(Bs, Criterion.D)
        return rel, exact_design(Bs, rel.weights, 60)

    t_pool, (rel, idx) = _timed(pool60, a.repeats)
    eff = d_efficiency(np.einsum("kri,krj->ij", Bs[idx], Bs[idx]), 60 * rel.F)
    print(f"pool design N=60 of 3000 (relaxed + rounding + exchange): {t_pool:.2f} s; KW gap {rel.gap:.2e}; "
          f"D-efficiency {eff:.4f}")
    idx20 = exact_design(Bs, rel.weights, 20)
    eff20 = d_efficiency(np.einsum("kri,krj->ij", Bs[idx20], Bs[idx20]), 20 * rel.F)
    print(f"pool design N=20 of 3000: D-efficiency {eff20:.4f}")
    def full(N: int, method: str):
        return design(robot, N, method=method, constraints=con, prior=beta, fix=FULL_FIXED, seed=0)

    t_api, res = _timed(lambda: full(60, "pool"), a.repeats)
    print(f"design(method='pool', N=60), pool generation and fix included: {t_api:.2f} s")
    lo, hi = np.array(con.workspace.min), np.array(con.workspace.max)  # type: ignore[union-attr]
    for N in (10, 20, 60):
        t_pt, res = _timed(lambda N=N: full(N, "point"), 1 if N < 60 else a.repeats)
        rand = sample_feasible(info, con, 100 * N, np.random.default_rng(99))
        best = max(
            float(log_det(np.einsum("kri,krj->ij", *(2 * [info.blocks(rand.subset(np.arange(k * N, (k + 1) * N)))]))))
            for k in range(100)
        )
        p = info.features(res.poses).p_m
        face = float(np.mean(np.min(np.minimum(p - lo, hi - p), axis=1) <= 3e-4))
        print(f"point-by-point N={N}: {t_pt:.2f} s; log det {res.log_det:.3f} vs best of 100 random {best:.3f}; "
              f"{face:.0%} within 0.3 mm of a face; all constraints met: {all(res.constraints_satisfied)}")
    partial = load_constraints(SCENES / "iriss/design-partial.toml", robot)
    plain = dataclasses.replace(partial, spread=None)
    pinfo = InformationModel(robot, beta, tuple(n for n in names if n not in PARTIAL_FIXED), np.array(con.joint_sigma))
    q3_rand = sample_feasible(pinfo, plain, 6000, np.random.default_rng(5)).q[:, 2].reshape(100, 60)
    s_rand = float(np.median(q3_rand.std(axis=1)))
    r0: list[float] = []
    r1: list[float] = []
    for seed in range(a.quality_seeds):
        for c, acc in ((plain, r0), (partial, r1)):
            r = design(robot, 60, method="point", constraints=c, prior=beta, fix=PARTIAL_FIXED, seed=seed)
            acc.append(float(r.poses.q[:, 2].std()) / s_rand)
    print(f"partial calibration N=60, random sigma(q3) {s_rand * 1e3:.3f} mm: D-optimal / random "
          f"{', '.join(f'{x:.2f}' for x in r0)}; with the 7.7 term {', '.join(f'{x:.2f}' for x in r1)} "
          f"(seeds 0..{a.quality_seeds - 1})")


if __name__ == "__main__":
    main()
