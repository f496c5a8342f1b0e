"""A compliant joint whose torque is the same in every row: C tau is a fixed offset of the joint
angle, dependent on theta. The group's cause was "a symmetry of the nominal geometry ... more poses
do not help" (the calibration audit's tau2 = 10 N m), though poses under other loads separate them.
"""

from __future__ import annotations

from conftest import perturbed_truth, random_configs, random_robot, synthesize

from calib.identify import calibrate


def test_a_constant_torque_is_named_as_the_cause_of_its_group(rng):
    robot = random_robot(rng, n_tools=3)
    truth = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 60)
    tau = rng.uniform(-40, 40, q.shape)
    tau[:, 1] = 10.0
    data = synthesize(robot, truth, q, tau, rng.integers(0, 3, len(q)), rng, noise=True)
    res = calibrate(robot, data)
    assert "C2" in res.fixed or "theta2" in res.fixed
    groups = [g for g in res.identifiability.dependent if "C2" in g.names]
    assert len(groups) == 1 and "theta2" in groups[0].names
    assert "joint 2's torque is the same in every row (tau2 = 10 N m)" in groups[0].cause
    assert "more poses do not help" not in groups[0].cause


def test_coinciding_tools_are_named_in_the_cause(rng):
    """Three SMR mounts defined at one point: "a P device with 3 tool(s) cannot place the flange frame",
    though three distinct tools can; the cause is that they coincide (the honesty audit)."""
    from dataclasses import replace

    robot = random_robot(rng, n_tools=3)
    same = robot.tools[0].T_flange_tool
    robot = replace(robot, tools=tuple(replace(t, T_flange_tool=same) for t in robot.tools))
    truth = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 60)
    data = synthesize(robot, truth, q, rng.uniform(-40, 40, q.shape), rng.integers(0, 3, len(q)), rng, noise=True)
    res = calibrate(robot, data)
    causes = [g.cause for g in res.identifiability.dependent if "partial measurement of the last link" in g.cause]
    assert causes and all("3 tool(s) at 1 distinct point(s): the tool definitions coincide" in c for c in causes)


def test_a_freed_compliance_under_a_constant_torque_is_estimated_with_its_theta_held(rng):
    """--prior --free C4 on data whose tau4 is 3 N m in every row: theta4 is held at the prior, so
    C4 tau4 is no longer theta4's offset and C4 is identifiable (--fix none estimates it, within 4
    sigma of the truth). The structural analysis drew torques of the data's spread only, zero here, and held C4
    as the structure's: 0 free parameters, exit 0, no word (audit N)."""
    import numpy as np

    from calib.identify import CalibrationOptions
    from calib.prior import Prior

    robot = random_robot(rng, kinds="RRRRR", n_tools=2)
    truth = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 40)
    full = synthesize(robot, truth, q, rng.uniform(-30, 30, q.shape), rng.integers(0, 2, 40), rng, noise=True)
    first = calibrate(robot, full)
    prior = Prior(first.beta, first.free, np.nan_to_num(first.covariance, nan=0.0), first.T_cmm_base, "full")
    q = random_configs(robot, rng, 12)
    tau = rng.uniform(-30, 30, q.shape)
    tau[:, 3] = 3.0
    part = synthesize(robot, truth, q, tau, rng.integers(0, 2, 12), rng, noise=True)
    auto = calibrate(robot, part, CalibrationOptions(scheme="generic", fix="auto", prior=prior, free=("C4",)))
    none = calibrate(robot, part, CalibrationOptions(scheme="generic", fix="none", prior=prior, free=("C4",)))
    assert auto.free == ("C4",) and "C4" not in auto.structural_fixed
    k = list(auto.names).index("C4")
    assert auto.beta[k] == none.beta[k]
    assert np.isfinite(auto.std["C4"])
    # Held parameters off by the prior's errors bias it a little: within 4 sigma of the truth.
    assert abs(auto.beta[k] - truth[k]) < 4 * auto.std["C4"], (auto.beta[k], truth[k], auto.std["C4"])
