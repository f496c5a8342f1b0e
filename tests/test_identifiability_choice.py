"""Which members of a dependent group --fix auto holds: the greedy order, unless another choice
leaves the group far better conditioned (calib.identifiability.CONDITIONING_GAIN;
docs/identifiability-choice.md).

The audit's case (audit N, 2026-12-25): a 6R arm with an extended last link measured at one SMR.
The group "partial measurement of the last link (5.3.4)" {d6, theta6, a6, alpha6, b6, beta6} has
nullity 3; the greedy order held d6, a6, alpha6, which is identifiable to first order at nominal
(scaled CRB of theta6 157, b6 149) but reaches a truth 1 mm / 2 mrad away only past a fold
(b6 = -t_y): the fit ended 17 times above the noise, "converged", exit 0.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import synthesize

from calib.identifiability import analyze
from calib.identify import CalibrationOptions, calibrate, initial_parameters
from calib.model import CalibrationModel
from calib.parameters import ParameterLayout, nominal_vector
from calib.robot import Joint, MeasurementSpec, Robot, Tool, transform_from_xyz_rpy

PI = np.pi
GROUP = ("d6", "theta6", "a6", "alpha6", "b6", "beta6")


def _robot() -> Robot:
    joints = (
        Joint("revolute", 0.35, 0.0, 0.04, -PI / 2, (-2.5, 2.5)),
        Joint("revolute", 0.0, -PI / 2, 0.40, 0.0, (-2.0, 2.0)),
        Joint("revolute", 0.0, 0.0, 0.05, -PI / 2, (-2.0, 2.0)),
        Joint("revolute", 0.38, 0.0, 0.0, PI / 2, (-2.5, 2.5)),
        Joint("revolute", 0.0, 0.0, 0.0, -PI / 2, (-2.0, 2.0)),
        Joint("revolute", 0.08, 0.0, 0.0, 0.0, (-3.0, 3.0), b=0.0, beta=0.0),
    )
    tool = Tool("smr", transform_from_xyz_rpy([0.04, 0.01, 0.08], [0.0, 0.0, 0.0]))
    return Robot("r6edh", joints, (tool,), MeasurementSpec(sigma_p=2e-5))


def _data(robot: Robot, seed: int):
    rng = np.random.default_rng(seed)
    layout = ParameterLayout.for_robot(robot)
    truth = nominal_vector(robot)
    for k, kind in enumerate(layout.kinds):
        if kind == "length":
            truth[k] += rng.normal(0, 1e-3)
        elif kind == "angle":
            truth[k] += rng.normal(0, 2e-3)
    truth[layout.ct] = [1.5, 0.4, -0.2, 0.2, 0.1, -2.5]
    lo, hi = robot.joint_limits.T
    q = rng.uniform(lo, hi, (25, robot.n_joints))
    return synthesize(robot, truth, q, None, np.zeros(25, int), rng, noise=True)


def test_the_held_members_leave_the_group_well_conditioned():
    robot = _robot()
    model = CalibrationModel(robot, _data(robot, 1))
    beta = initial_parameters(model)
    free = [n for n in model.layout.names if n[:3] != "ct_"]
    report = analyze(model, beta, free)
    (group,) = [g for g in report.dependent if set(g.names) == set(GROUP)]
    assert group.nullity == 3 and len(group.fixed) == 3
    assert set(group.fixed) != {"d6", "a6", "alpha6"}
    worst = max(report.scaled_crb[n] for n in GROUP if n not in group.fixed)
    assert worst < 10.0, report.scaled_crb  # the greedy choice left 157
    # The chosen set resolves the group: no null direction is left among the free parameters.
    again = analyze(model, beta, [n for n in free if n not in report.suggested_fixed])
    assert not again.suggested_fixed and not again.dependent


@pytest.mark.parametrize("seed", [6, 7])
def test_fix_auto_fits_the_noise_where_the_greedy_choice_ended_far_above_it(seed):
    """vf 106 (seed 6) and 1865 (seed 7) before. The noise is the stated noise, so the variance
    factor is chi-square / dof with dof = 75 - 26 = 49 (d1, theta1, d2 and the group's three
    held): 1 +- 0.2, and 2 is 5 sd away. Holding what the data cannot see costs no fit: the cost
    exceeds --fix none's (rank 27) by a chi-square with 1 dof, below 15.1 but for 1e-4."""
    robot = _robot()
    result = calibrate(robot, _data(robot, seed), CalibrationOptions())
    assert result.converged
    assert result.variance_factor < 2.0, (result.variance_factor, result.fixed)
    free = calibrate(robot, _data(robot, seed), CalibrationOptions(fix="none"))
    assert result.solve.cost - free.solve.cost < 15.1, (result.solve.cost, free.solve.cost)


def test_a_group_whose_choices_are_alike_keeps_the_greedy_members():
    """The base frame's group (5.3.3) and IRISS' d4/theta4 have no better choice: the thesis' fixes stand."""
    from calib.robot import load_robot

    for name, expected in (("ar607", {"d1", "theta1"}), ("iriss", {"d4", "theta4"})):
        robot = load_robot(f"scenes/{name}/robot.toml")
        layout = ParameterLayout.for_robot(robot)
        rng = np.random.default_rng(0)
        lo, hi = robot.joint_limits.T
        q = rng.uniform(lo, hi, (60, robot.n_joints))
        tau = rng.normal(0, 20.0, q.shape)
        tool = np.arange(60) % len(robot.tools)
        beta = nominal_vector(robot)
        beta[layout.ct] = [1.5, 0.4, -0.2, 0.2, 0.1, -2.5]
        model = CalibrationModel(robot, synthesize(robot, beta, q, tau, tool))
        report = analyze(model, initial_parameters(model), list(layout.names))
        assert expected <= set(report.suggested_fixed), report.suggested_fixed
