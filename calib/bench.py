"""``fkcal bench``: solver speed on a problem the size of the thesis' AR-607 case.

6 joints with an extended last link, 3 SMR mounts, compliance on joints 2-6, 27
configurations x 3 tools x 3 payloads = 243 P-type points, 34 free parameters (d1,
theta1 and d2 fixed as in 6.2). The data come from calib's own model with seeded
noise: this measures the solvers, not the physics (the MuJoCo bench does that).
It times nested/generic x exact/forward-difference Jacobians to eps_f = 1e-9, and the
peer a user would write without fkcal's solver: scipy ``least_squares`` (Levenberg-
Marquardt, 2-point differences) on the same nested residual from the same start.

Every case runs with one BLAS thread (``threadpoolctl``) and again with the library
default (as many threads as cores), in the same process; figures are medians.
"""

from __future__ import annotations

import os
import platform
import resource
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from calib.data import Measurements
from calib.identify import CalibrationOptions, calibrate, initial_parameters
from calib.kinematics import tool_poses
from calib.model import CalibrationModel
from calib.parameters import ParameterLayout, nominal_vector, transform_from_ct
from calib.robot import robot_from_dict
from calib.threads import blas_info, blas_threads

BENCH_ROBOT = {
    "name": "ar607-like",
    "joint": [
        {"kind": "revolute", "d": 0.3415, "theta": 0.0, "a": 0.04, "alpha": -np.pi / 2, "limits": [-2.96, 2.96]},
        {"kind": "revolute", "d": 0.0, "theta": -np.pi / 2, "a": 0.275, "alpha": 0.0, "limits": [-1.9, 1.2],
         "compliance": True},
        {"kind": "revolute", "d": 0.0, "theta": 0.0, "a": 0.025, "alpha": -np.pi / 2, "limits": [-1.2, 2.6],
         "compliance": True},
        {"kind": "revolute", "d": 0.28, "theta": 0.0, "a": 0.0, "alpha": np.pi / 2, "limits": [-3.3, 3.3],
         "compliance": True},
        {"kind": "revolute", "d": 0.0, "theta": 0.0, "a": 0.0, "alpha": -np.pi / 2, "limits": [-2.0, 2.0],
         "compliance": True},
        {"kind": "revolute", "d": 0.0865, "theta": 0.0, "a": 0.0, "alpha": 0.0, "b": 0.0, "beta": 0.0,
         "limits": [-6.2, 6.2], "compliance": True},
    ],
    "tool": [
        {"name": "smr-a", "xyz": [0.05, 0.0, 0.08], "rpy": [0.0, 0.0, 0.0]},
        {"name": "smr-b", "xyz": [-0.025, 0.043, 0.06], "rpy": [0.0, 0.0, 0.0]},
        {"name": "smr-c", "xyz": [-0.025, -0.043, 0.04], "rpy": [0.0, 0.0, 0.0]},
    ],
    "measurement": {"kind": "P", "sigma_p": 2.0e-5, "sigma_z": 6.1e-4, "euler": "ZYX"},
}
BENCH_FIXED = ("d1", "theta1", "d2")
CASES = ("nested_exact", "generic_exact", "nested_fd", "generic_fd")
PEER = "scipy_2point"


@dataclass(frozen=True)
class BenchCase:
    """Medians of one case.

    Attributes:
        iterations: Solver iterations (trial steps) of the last run.
        time_per_iteration_s: Wall time per iteration, the initial residual and
            Jacobian excluded [s].
        total_s: Wall time of the whole call [s].
        converged: Whether the last run met a stopping rule.
        jacobian_share: Fraction of the solve spent on residual+Jacobian evaluations.
    """

    iterations: int
    time_per_iteration_s: float
    total_s: float
    converged: bool
    jacobian_share: float

    def to_json(self) -> dict:
        return {
            "iterations": self.iterations,
            "time_per_iteration_s": self.time_per_iteration_s,
            "total_s": self.total_s,
            "converged": self.converged,
            "jacobian_share": self.jacobian_share,
        }


def bench_truth(rng: np.random.Generator):
    """The AR-607-like robot and a seeded true parameter vector (Table 6.1/6.2 magnitudes)."""
    robot = robot_from_dict(BENCH_ROBOT, source="bench")
    layout = ParameterLayout.for_robot(robot)
    beta = nominal_vector(robot)
    for k, kind in enumerate(layout.kinds):
        if layout.names[k] in BENCH_FIXED:
            continue
        if kind == "length":
            beta[k] += rng.normal(0, 4e-4)
        elif kind == "angle":
            beta[k] += rng.normal(0, np.deg2rad(0.2))
        elif kind == "compliance":
            beta[k] = np.deg2rad(rng.uniform(0.5, 10.0) * 1e-3)  # Table 6.1 magnitudes
    beta[layout.ct] = [2.6789, 2.0020, -0.4973, np.deg2rad(-178.41), np.deg2rad(-3.57), np.deg2rad(1.16)]  # Table 6.2
    return robot, beta


def bench_problem(seed: int = 0):
    """The seeded AR-607-size problem: (robot, data, true parameter vector)."""
    rng = np.random.default_rng(seed)
    robot, beta = bench_truth(rng)
    layout = ParameterLayout.for_robot(robot)
    lo, hi = robot.joint_limits.T
    configs = rng.uniform(0.6 * lo, 0.6 * hi, size=(27, 6))
    q = np.repeat(configs, 9, axis=0)
    tool = np.tile(np.repeat(np.arange(3), 3), 27)
    payload = np.tile([0.0, 14.0, 28.0], 81)
    # Plausible gravity torques: a configuration-dependent part plus the payload's.
    lever = rng.uniform(0.1, 0.6, size=(27, 6)).repeat(9, axis=0) * np.cos(q)
    tau = (20.0 + payload[:, None]) * lever
    tau[:, 0] = 0.0  # joint 1 is vertical
    poses = tool_poses(robot, beta[layout.kinematic], q, tau, tool)
    T = transform_from_ct(beta[layout.ct], robot.measurement.euler)
    p = poses.p @ T[:3, :3].T + T[:3, 3] + rng.normal(0, robot.measurement.sigma_p, (q.shape[0], 3))
    data = Measurements(q, tau, tool, p, np.zeros((q.shape[0], 0, 3)), source="bench")
    return robot, data, beta


def scipy_2point(robot, data, fixed=BENCH_FIXED, eps_f: float = 1e-9):
    """The peer baseline: scipy LM with 2-point differences on fkcal's nested residual.

    What a user would write around :class:`calib.model.CalibrationModel`: the same free
    kinematic parameters and start as ``calibrate`` (nominal, CT by registration),
    ``least_squares(method="lm", jac="2-point", ftol=eps_f)``. MINPACK's difference
    Jacobian perturbs one parameter at a time from the current point, so an evaluation
    differing from the last non-difference one in exactly one parameter is counted as
    Jacobian work.

    Args:
        robot, data: The problem (:func:`bench_problem`).
        fixed: Names held at nominal.
        eps_f: Relative cost tolerance (``ftol``).

    Returns:
        (BenchCase, final cost S, scipy's result).
    """
    t0 = time.perf_counter()
    model = CalibrationModel(robot, data)
    layout = model.layout
    beta_kin = initial_parameters(model)[: model.n_kin].copy()
    free = np.array([k for k in range(model.n_kin) if layout.names[k] not in fixed])
    x_ref = [None]
    calls: dict[str, Any] = {"f": 0, "jac": 0, "jac_s": 0.0, "f_s": 0.0, "setup_end": None}

    def fun(x):
        tc = time.perf_counter()
        b = beta_kin.copy()
        b[free] = x
        r = model.reduced_residual(b)
        dt = time.perf_counter() - tc
        if x_ref[0] is not None and np.count_nonzero(x != x_ref[0]) == 1:
            calls["jac"] += 1
            calls["jac_s"] += dt
            if calls["jac"] == free.size and calls["setup_end"] is None:
                calls["setup_end"] = time.perf_counter()  # initial residual and Jacobian done
        else:
            x_ref[0] = np.array(x)
            calls["f"] += 1
            calls["f_s"] += dt
        return r

    t_solve = time.perf_counter()
    res = least_squares(fun, beta_kin[free], jac="2-point", method="lm", ftol=eps_f)
    t_end = time.perf_counter()
    steps = max(calls["f"] - 1, 1)  # every non-difference evaluation after the first is a trial step
    setup_end = calls["setup_end"] if calls["setup_end"] is not None else t_end
    case = BenchCase(
        iterations=steps,
        time_per_iteration_s=(t_end - setup_end) / steps,
        total_s=t_end - t0,
        converged=bool(res.status > 0),
        jacobian_share=calls["jac_s"] / (t_end - t_solve),
    )
    return case, float(res.fun @ res.fun), res


def _time_cases(robot, data, repeats: int) -> tuple[dict, dict, int]:
    cases: dict[str, BenchCase] = {}
    costs: dict[str, float] = {}
    n_free = 0
    for name in CASES:
        scheme, jac = name.split("_")
        opts = CalibrationOptions(scheme=scheme, jacobian=jac, fix=BENCH_FIXED)
        totals, per_iter, shares = [], [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = calibrate(robot, data, opts)
            totals.append(time.perf_counter() - t0)
            per_iter.append(res.solve.time_per_iteration_s)
            shares.append(res.jacobian_time_s / res.time_s if res.time_s > 0 else 0.0)
        n_free = len(res.free)
        costs[name] = res.solve.cost
        cases[name] = BenchCase(res.iterations, float(np.median(per_iter)), float(np.median(totals)),
                                res.converged, float(np.median(shares)))
    runs = [scipy_2point(robot, data) for _ in range(repeats)]
    last, cost, _ = runs[-1]
    costs[PEER] = cost
    cases[PEER] = BenchCase(last.iterations, float(np.median([c.time_per_iteration_s for c, _, _ in runs])),
                            float(np.median([c.total_s for c, _, _ in runs])), last.converged,
                            float(np.median([c.jacobian_share for c, _, _ in runs])))
    return cases, costs, n_free


def _ratios(cases: dict) -> dict:
    nested, peer = cases["nested_exact"], cases[PEER]
    return {
        "scipy_2point_over_nested_exact_total": peer.total_s / nested.total_s,
        "scipy_2point_over_nested_exact_per_iteration": peer.time_per_iteration_s / nested.time_per_iteration_s,
        # For information only (no target: the ratio rewards a slow residual).
        "fd_over_exact_per_iteration": cases["nested_fd"].time_per_iteration_s / nested.time_per_iteration_s,
        "fd_over_exact_per_iteration_generic": cases["generic_fd"].time_per_iteration_s
        / cases["generic_exact"].time_per_iteration_s,
        "generic_over_nested_total": cases["generic_exact"].total_s / nested.total_s,
    }


def run_bench(repeats: int = 5, seed: int = 0) -> dict:
    """Time every case; medians over ``repeats`` runs of one process.

    The cases run once with one BLAS thread (``cases``, ``ratios``: the reference
    figures) and once with the library default of as many threads as cores
    (``default_threads``), in the same process.

    Returns:
        The JSON-ready report: ``problem``, ``cases`` (name -> BenchCase fields),
        ``ratios``, ``default_threads`` ({threads, cases, ratios}), ``costs`` (final S
        of each case: the peer must reach fkcal's optimum), ``blas``, memory, machine, date.
    """
    robot, data, _ = bench_problem(seed)
    cores = os.cpu_count() or 1
    with blas_threads(1):
        blas = blas_info()
        cases, costs, n_free = _time_cases(robot, data, repeats)
    with blas_threads(cores):
        cases_default, _, _ = _time_cases(robot, data, repeats)
    return {
        "problem": {"poses": data.n_poses, "free_parameters": n_free, "measurement": "P", "eps_f": 1e-9},
        "cases": {k: v.to_json() for k, v in cases.items()},
        "ratios": _ratios(cases),
        "costs": costs,
        "blas_threads": 1,
        "default_threads": {
            "blas_threads": cores,
            "cases": {k: v.to_json() for k, v in cases_default.items()},
            "ratios": _ratios(cases_default),
        },
        "blas": [{k: p.get(k) for k in ("internal_api", "version", "threading_layer", "filepath")} for p in blas],
        "peak_memory_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "repeats": repeats,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip()
        + f", {cores} cores, python {platform.python_version()}",
        "date": time.strftime("%Y-%m-%d"),
    }
