"""A converged solve that stopped short of its optimum (docs/uncertainty.md, "Stopped short").

Before: Levenberg-Marquardt's damping all but stopped it along a weakly seen direction and
the error change (2.26) met its tolerance there: the bench's ``--fix none`` solve ended
"converged" 0.46 sigma from its optimum (d2, d3, a2, theta3); a loose ``eps_f`` (1 or more)
ended after one step, 2.3 sigma off, "converged", exit 0 (the CSV audit).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import calib.identify
from calib.bench import bench_problem
from calib.covariance import gauss_newton_step
from calib.identify import CalibrationOptions, calibrate
from calib.solvers import SolverOptions, Status


@pytest.fixture(scope="module")
def bench():
    return bench_problem(0)


def _sigmas_apart(a, b, names):
    return max(abs(a.params[n] - b.params[n]) / b.std[n] for n in names if math.isfinite(b.std[n]))


def test_gauss_newton_step_is_the_least_squares_step_over_the_rank():
    rng = np.random.default_rng(3)
    J = rng.normal(size=(40, 5)) * [1.0, 10.0, 1e-3, 1.0, 5.0]
    r = rng.normal(size=40)
    # J = -dr/dbeta: the step that minimizes |r - J dx| (the solvers' convention).
    assert np.allclose(gauss_newton_step(J, J.T @ r), np.linalg.lstsq(J, r, rcond=None)[0], rtol=1e-10, atol=0)
    # A column that repeats another: the step is the minimum-norm one in the scaled columns, none along the null.
    Jd = np.column_stack([J, J[:, 0]])
    step = gauss_newton_step(Jd, Jd.T @ r)
    assert np.allclose(Jd @ step, J @ np.linalg.lstsq(J, r, rcond=None)[0], rtol=1e-9, atol=1e-12)
    assert step[0] == pytest.approx(step[5], rel=1e-9)


def test_a_weakly_seen_direction_is_solved_to_its_optimum(bench):
    robot, data, _ = bench
    default = calibrate(robot, data, CalibrationOptions(fix="none"))
    tight = calibrate(robot, data, CalibrationOptions(fix="none", solver=SolverOptions(eps_f=1e-13)))
    assert default.converged and tight.converged, (default.status, tight.status)
    assert _sigmas_apart(default, tight, default.free) < 0.02  # 0.46 (d3) before
    # The null-space group's kinematic members stay where the solve left them (at nominal).
    for name in ("d1", "theta1"):
        assert math.isinf(default.std[name])
        assert default.params[name] == pytest.approx(default.nominal[default.names.index(name)], abs=1e-12)


def test_a_loose_tolerance_is_polished_or_said(bench, monkeypatch):
    robot, data, _ = bench
    best = calibrate(robot, data, CalibrationOptions())
    loose = CalibrationOptions(solver=SolverOptions(eps_f=0.99))  # one step: ends 2.3 sigma off
    polished = calibrate(robot, data, loose)
    assert polished.converged and _sigmas_apart(polished, best, best.free) < 0.02
    monkeypatch.setattr(calib.identify, "POLISH_STEPS", 0)
    short = calibrate(robot, data, loose)
    assert short.code is Status.STOPPED_SHORT and not short.converged
    assert short.status.startswith("stopped short of the optimum after error change (2.26): a Gauss-Newton step")
    assert any(w.startswith("stopped short of the optimum") and "--eps-f" in w for w in short.warnings)
    assert _sigmas_apart(short, best, best.free) > 0.1
