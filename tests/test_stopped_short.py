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


def test_a_barely_seen_direction_is_left_where_the_solver_left_it(bench, monkeypatch):
    """With nothing fixed the bench's d2, d3 (and theta2, theta3) are barely seen (scaled CRB 7.6e11,
    5e6: a warning says their estimates are unreliable); the solve stops 0.46 of their sigma from the
    least-squares optimum along that direction. Polishing there walked a robot's d2 and d3 7 m along
    it (sigma 101 m), which made a2's sigma 15 times larger: what the data barely see is not chased."""
    robot, data, _ = bench
    default = calibrate(robot, data, CalibrationOptions(fix="none"))
    monkeypatch.setattr(calib.identify, "POLISH_STEPS", 0)
    plain = calibrate(robot, data, CalibrationOptions(fix="none"))
    assert default.converged and default.params == plain.params and default.std == plain.std
    assert any(w.startswith("ill-conditioned") and "d2" in w and "d3" in w for w in default.warnings)
    # The null-space group's kinematic members stay at nominal.
    for name in ("d1", "theta1"):
        assert math.isinf(default.std[name])
        assert default.params[name] == pytest.approx(default.nominal[default.names.index(name)], abs=1e-12)


def test_their_bootstrap_is_not_a_replicate_scatter_of_zero(bench):
    """std_bootstrap of the barely seen pair was 9.3e-6 m beside a std of 101 m (the CSV audit): the
    replicates, re-solved from the estimate, never moved along the pair's direction."""
    robot, data, _ = bench
    res = calibrate(robot, data, CalibrationOptions(fix="none", bootstrap=5))
    assert math.isinf(res.std_bootstrap["d2"]) and math.isinf(res.std_bootstrap["d3"])
    assert math.isfinite(res.std_bootstrap["a1"]) and 0.2 < res.std_bootstrap["a1"] / res.std["a1"] < 5
    assert any(w.startswith("std_bootstrap of d2") for w in res.warnings)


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


def test_the_generic_scheme_s_ct_takes_the_held_members_share(bench):
    """--scheme generic --fix none: a version of the polish that held d1, theta1 after the full step,
    with nothing to re-register CT, ended 'converged' with CT off its optimum (re-registering lowered
    the cost by 0.059: the convergence audit of 2026-12-24). The step is the held-out least-squares one,
    and the generic estimate's cost is the nested one's (CT in closed form)."""
    robot, data, _ = bench
    generic = calibrate(robot, data, CalibrationOptions(fix="none", scheme="generic"))
    nested = calibrate(robot, data, CalibrationOptions(fix="none", scheme="nested"))
    assert generic.converged and generic.solve.cost == pytest.approx(nested.solve.cost, rel=1e-8)


def test_a_sigma_stated_1000_times_too_large_is_still_tested(bench, monkeypatch):
    """The exact-data bound was relative to the stated sigma (s^2 < 1e-6): with sigma_p 1000 times too
    large a one-step solve was not tested at all (the convergence audit)."""
    from dataclasses import replace

    robot, data, _ = bench
    loud = replace(robot, measurement=replace(robot.measurement, sigma_p=3000 * robot.measurement.sigma_p))
    monkeypatch.setattr(calib.identify, "POLISH_STEPS", 0)
    res = calibrate(loud, data, CalibrationOptions(solver=SolverOptions(eps_f=0.99)))
    assert res.code is Status.STOPPED_SHORT
