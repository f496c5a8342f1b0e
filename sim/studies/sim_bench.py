"""Simulation-bench figures for ``fkcal bench --sim``: the whole AR-607 experiment and
the static equilibrium per pose."""

from __future__ import annotations

import tempfile
import time

import numpy as np

from sim.studies.simulate import SimulateOptions, load_scene, simulate
from sim.world import Simulator


def run_sim_bench(seed: int = 0, n_statics: int = 500) -> dict:
    """Median static-equilibrium time over random poses and payloads, and one full
    ``simulate ar607`` (1151 poses: IK, statics, visibility) timed end to end."""
    robot, world = load_scene(SimulateOptions("ar607", seed=seed))
    sim = Simulator(robot, world, np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
    times = []
    for _ in range(n_statics):
        q = rng.uniform(lo, hi)
        w = float(rng.choice(world.payload_weights_n))
        t0 = time.perf_counter()
        sim.pose(q, w)
        times.append(time.perf_counter() - t0)
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        _, exp = simulate(SimulateOptions("ar607", seed=seed), out)
        total = time.perf_counter() - t0
    n = sum(getattr(exp, k).n_poses for k in ("registration", "calibration", "validation"))
    return {
        "statics_median_s": float(np.median(times)),
        "statics_max_s": float(np.max(times)),
        "simulate_ar607_s": total,
        "simulate_ar607_poses": n,
    }
