"""A CT at or near its Euler sequence's gimbal lock (5.1.2): the first and third angles turn
about one axis and only their combination is determined, so neither gets a finite sigma.

A level tracker in ZYZ sits at the lock (ct_r2 = 0). Before, noisy data put the estimate
1.7 sigma from it and r1, r3 each got 29.7 deg (the audit's ABB-like arm); exact data got the
advice "fix one member per group (--fix auto does)", which cannot fix a CT angle.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import perturbed_truth, random_configs, random_robot, synthesize

from calib.covariance import GIMBAL_SIGMAS
from calib.identify import calibrate
from calib.parameters import ParameterLayout


def _level(rng, euler: str, r2: float, noise: bool):
    robot = random_robot(rng, n_tools=2, euler=euler)
    truth = perturbed_truth(robot, rng)
    layout = ParameterLayout.for_robot(robot)
    truth[layout.index["ct_r1"]], truth[layout.index["ct_r2"]], truth[layout.index["ct_r3"]] = 0.7, r2, -0.4
    q = random_configs(robot, rng, 80)
    tau = rng.uniform(-40, 40, q.shape)
    data = synthesize(robot, truth, q, tau, rng.integers(0, 2, len(q)), rng, noise=noise)
    return calibrate(robot, data)


@pytest.mark.parametrize("noise", [True, False])
def test_a_level_tracker_in_zyz_leaves_r1_and_r3_undetermined(noise):
    res = _level(np.random.default_rng(5), "ZYZ", 0.0, noise)
    assert math.isinf(res.std["ct_r1"]) and math.isinf(res.std["ct_r3"])
    assert math.isfinite(res.std["ct_r2"])
    assert res.std["ct_x"] < 1e-3  # the rest of the CT is as determined as ever
    lock = [w for w in res.warnings if w.startswith("gimbal lock")]
    assert len(lock) == 1 and "ct_r1 and ct_r3" in lock[0] and "measurement.euler" in lock[0]
    assert not any("fix one member per group" in w and "ct_r1" in w for w in res.warnings)
    if noise:  # the estimate lies within its sigma of the lock: the linearized sigma does not hold
        assert abs(math.sin(res.params["ct_r2"])) < GIMBAL_SIGMAS * res.std["ct_r2"]


def test_the_same_pose_in_zyx_is_far_from_its_lock():
    """ZYX's lock is at r2 = +-90 deg: the level pose is determined angle by angle."""
    res = _level(np.random.default_rng(5), "ZYX", 0.0, True)
    assert all(math.isfinite(res.std[n]) for n in ("ct_r1", "ct_r2", "ct_r3"))
    assert not any(w.startswith("gimbal lock") for w in res.warnings)


def test_a_zyz_ct_well_away_from_the_lock_keeps_its_sigmas():
    res = _level(np.random.default_rng(5), "ZYZ", 0.3, True)
    assert all(math.isfinite(res.std[n]) for n in ("ct_r1", "ct_r2", "ct_r3"))
    assert not any(w.startswith("gimbal lock") for w in res.warnings)


def test_a_rotation_the_data_do_not_fix_is_no_gimbal_lock():
    """Three nearly collinear points (one pose, three payloads; --params ct): ct_r2 = -0.255 rad
    had a sigma of 90 rad, so it lay "0.011 sigma from its lock" 1.3 rad away and the warning
    blamed a gimbal lock (audit H). Where GIMBAL_SIGMAS sigma reach 1 the angle is simply not
    determined: the ill-conditioning warning says so."""
    from calib.identify import CalibrationOptions

    rng = np.random.default_rng(3)
    robot = random_robot(rng, n_tools=1, euler="ZYX")
    truth = perturbed_truth(robot, rng)
    q = np.repeat(random_configs(robot, rng, 1), 3, axis=0)
    tau = np.outer([0.0, 1.0, 2.0], rng.uniform(-40, 40, robot.n_joints))
    data = synthesize(robot, truth, q, tau, np.zeros(3, int), rng, noise=True)
    res = calibrate(robot, data, CalibrationOptions(params="ct"))
    assert GIMBAL_SIGMAS * res.std["ct_r2"] >= 1.0  # the rotation is not fixed at all
    assert not any(w.startswith("gimbal lock") for w in res.warnings)
    assert any(w.startswith("ill-conditioned") for w in res.warnings)
