"""The stated sigma_p / sigma_z ratio against the data's, and the chi-square p of a robust fit
(the uncertainty audit of 2026-12-24).

Before: with sigma_z stated 3 times too large on T data, the single variance factor left the
direction-borne parameters' std 2.2 times too large, with no word; under the Cauchy loss chi2_p
came from the weighted cost (median 0.97 on clean data; 0.02 where its own variance factor said
2.16 at 92 dof).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import perturbed_truth, random_configs, random_robot, synthesize

from calib.chisquare import chi2_sf
from calib.identify import CalibrationOptions, calibrate


@pytest.fixture(scope="module")
def t_data():
    rng = np.random.default_rng(21)
    robot = random_robot(rng, kind="T", n_tools=1, compliance=False)
    truth = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 60)
    data = synthesize(robot, truth, q, None, np.zeros(60, dtype=int), rng, noise=True)
    return robot, data


def test_a_misstated_direction_sigma_is_said(t_data):
    robot, data = t_data
    right = calibrate(robot, data, CalibrationOptions())
    assert not any(w.startswith("the position rows fit") for w in right.warnings)
    wrong = replace(robot, measurement=replace(robot.measurement, sigma_z=3 * robot.measurement.sigma_z))
    res = calibrate(wrong, data, CalibrationOptions())
    said = [w for w in res.warnings if w.startswith("the position rows fit the stated noise")]
    assert len(said) == 1 and "sigma_p and sigma_z" in said[0], res.warnings


def test_a_robust_fit_s_chi2_p_is_its_variance_factor_s(t_data):
    robot, data = t_data
    for loss in ("cauchy", "soft_l1", "huber"):
        res = calibrate(robot, data, CalibrationOptions(loss=loss))
        dof = data.n_poses * robot.measurement.effective_dimension - len(res.free)  # full rank: a generic arm
        assert res.chi2_p == pytest.approx(chi2_sf(res.variance_factor * dof, dof), rel=1e-12)
