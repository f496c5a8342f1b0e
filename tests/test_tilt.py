"""The score test of a tilt across the common normal of parallel axes (calib/tilt.py, 5.3.1)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import perturbed_truth, random_configs, random_robot, synthesize, urdf_measurements

from calib.frames import rot_x, rot_y, rot_z, trans
from calib.model import CalibrationModel
from calib.parameters import ParameterLayout, transform_from_ct
from calib.tilt import tilt_columns


def _fk(robot, beta, q, tau, tool, tilt_at=None, tilt=0.0):
    """The DH chain written out (5.11, 5.12, 5.17), with Ry(tilt) after A_i if asked, in the device frame."""
    layout = ParameterLayout.for_robot(robot)
    v = dict(zip(layout.names, beta, strict=True))
    T = transform_from_ct(beta[layout.ct], robot.measurement.euler)
    for i, j in enumerate(robot.joints, start=1):
        angle = v[f"theta{i}"] + (q[i - 1] if j.kind == "revolute" else 0.0)
        if j.compliance and tau is not None:
            angle += v[f"C{i}"] * tau[i - 1]
        d = v[f"d{i}"] + (q[i - 1] if j.kind == "prismatic" else 0.0)
        T = T @ rot_z(angle) @ trans(z=d) @ trans(x=v[f"a{i}"]) @ rot_x(v[f"alpha{i}"])
        if j.extended:
            T = T @ trans(y=v[f"b{i}"]) @ rot_y(v[f"beta{i}"])
        if i == tilt_at:
            T = T @ rot_y(tilt)
    return T @ robot.tools[tool].T_flange_tool


@pytest.mark.parametrize("kind", ["P", "PZ", "T"])
def test_tilt_columns_match_finite_differences(kind):
    rng = np.random.default_rng(4)
    robot = random_robot(rng, "RRPRRR", n_tools=2, kind=kind)
    beta = perturbed_truth(robot, rng)
    n = 12
    q = random_configs(robot, rng, n)
    tau = rng.normal(0, 20, q.shape)
    tool = np.arange(n) % 2
    data = synthesize(robot, beta, q, tau, tool, rng, noise=False)
    model = CalibrationModel(robot, data)
    axes = list(robot.measurement.kind.axis_columns)

    def measured(tilt_at, tilt):
        out = []
        for k in range(n):
            T = _fk(robot, beta, q[k], tau[k], tool[k], tilt_at, tilt)
            out.append(np.concatenate([T[:3, 3], *[T[:3, c] for c in axes]]))
        return np.concatenate(out)

    f0 = measured(None, 0.0)
    assert np.abs(f0 - model._y).max() < 1e-12  # the written-out chain is the model's
    joints = [1, 2, 4, 5]
    G = tilt_columns(model, beta, joints)
    eps = 1e-6
    for k, i in enumerate(joints):
        fd = (measured(i, eps) - measured(i, -eps)) / (2 * eps) / model.sigma
        scale = np.abs(fd).max()
        assert np.abs(G[:, k] - fd).max() < 1e-6 * scale, i


def _arm_urdf(tilt_rad: float) -> str:
    """A 3R arm whose joints 2 and 3 are parallel (y axes), joint 3's axis tilted by ``tilt_rad``
    across their common normal (the normal runs along x: the tilt is about z)."""
    def joint(name, parent, child, xyz, rpy="0 0 0", axis="0 1 0"):
        return (f'<joint name="{name}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
                f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>'
                '<limit lower="-3" upper="3" effort="1" velocity="1"/></joint>')
    links = "".join(f'<link name="{n}"/>' for n in ("base", "l1", "l2", "l3", "tip"))
    return (f'<?xml version="1.0"?><robot name="arm">{links}'
            + joint("j1", "base", "l1", "0 0 0.5", axis="0 0 1")
            + joint("j2", "l1", "l2", "0 0.1 0.2")
            + joint("j3", "l2", "l3", "0.4 0 0", rpy=f"0 0 {tilt_rad!r}")
            + '<joint name="ee" type="fixed"><parent link="l3"/><child link="tip"/>'
              '<origin xyz="0.3 0.05 0.1" rpy="0 0 0"/></joint></robot>')


@pytest.mark.parametrize("tilt", [0.0, 1e-3])
def test_a_tilt_across_the_common_normal_of_parallel_axes_is_named(tmp_path, tilt):
    """DH cannot represent it: the calibration converges, residuals ~5x the noise, and nothing
    said why (the URDF audit's UR5 with a 1 mrad elbow tilt: variance factor 66, no warning).
    Without the tilt the same robot fits to the noise and nothing is said."""
    from calib.identify import CalibrationOptions, calibrate
    from calib.urdf_import import import_urdf

    (tmp_path / "nominal.urdf").write_text(_arm_urdf(0.0))
    (tmp_path / "true.urdf").write_text(_arm_urdf(tilt))
    imp = import_urdf(tmp_path / "nominal.urdf", "base", "tip")
    data = urdf_measurements(tmp_path / "true.urdf", "base", "tip", imp.joint_names, 80, 2e-5)
    result = calibrate(imp.robot, data, CalibrationOptions(fix="auto"))
    assert result.converged
    said = [w for w in result.warnings if "across their common normal" in w]
    (test,) = [t for t in result.parallel_tilt if t.joint == 2]
    if tilt == 0.0:
        assert said == [] and not test.significant and result.variance_factor < 1.5
    else:
        assert len(said) == 1 and "joints 2 and 3 are parallel" in said[0], result.warnings
        assert test.significant and test.cost_share > 0.5
        assert abs(abs(test.tilt_rad) - tilt) < 0.3 * tilt, test  # one Gauss-Newton step from the estimate


def test_a_real_tilt_is_reported_with_sigma_stated_ten_times_too_large(tmp_path):
    """A cost drop limited against the stated noise missed a real tilt when sigma was overstated
    (the false-alarm audit: score 335, 79 % of the cost, not significant)."""
    from calib.identify import CalibrationOptions, calibrate
    from calib.urdf_import import import_urdf

    (tmp_path / "nominal.urdf").write_text(_arm_urdf(0.0))
    (tmp_path / "true.urdf").write_text(_arm_urdf(5e-4))
    imp = import_urdf(tmp_path / "nominal.urdf", "base", "tip")
    data = urdf_measurements(tmp_path / "true.urdf", "base", "tip", imp.joint_names, 80, 2e-5)
    robot = imp.robot.with_measurement(sigma_p=10 * imp.robot.measurement.sigma_p)
    result = calibrate(robot, data, CalibrationOptions(fix="auto"))
    (test,) = [t for t in result.parallel_tilt if t.joint == 2]
    assert result.variance_factor < 1 and test.significant  # the stated sigma above the data's, the tilt seen


@pytest.mark.parametrize("loss", ["huber", "soft_l1"])
def test_a_real_tilt_is_reported_through_a_robust_loss_s_outliers(tmp_path, loss):
    """25 % of the rows 1-50 mm off: the weighted cost was mostly the outliers' k s, and a real 0.5 mrad
    tilt explained 0.3 % of it, unreported (the false-alarm audit). The inliers' cost is the measure."""
    from dataclasses import replace

    from calib.identify import CalibrationOptions, calibrate
    from calib.urdf_import import import_urdf

    (tmp_path / "nominal.urdf").write_text(_arm_urdf(0.0))
    imp = import_urdf(tmp_path / "nominal.urdf", "base", "tip")
    rng = np.random.default_rng(1)
    rows = rng.choice(120, 30, replace=False)
    blunder = rng.normal(0, 1, (30, 3)) * rng.uniform(1e-3, 50e-3, (30, 1))
    for tilt, said in ((5e-4, True), (0.0, False)):
        (tmp_path / "true.urdf").write_text(_arm_urdf(tilt))
        data = urdf_measurements(tmp_path / "true.urdf", "base", "tip", imp.joint_names, 120, 2e-5)
        p = data.p.copy()
        p[rows] += blunder
        result = calibrate(imp.robot, replace(data, p=p), CalibrationOptions(fix="auto", loss=loss))
        (test,) = [t for t in result.parallel_tilt if t.joint == 2]
        assert test.significant is said, (tilt, test)
        if said:
            assert abs(abs(test.tilt_rad) - tilt) < 0.3 * tilt


def test_exact_data_raise_no_tilt_warning():
    """Noise-free readings: the residuals are rounding (variance factor ~1e-11), and a tilt of
    ~1e-10 rad took all of them, a score of m - n (325 here) and a warning with nothing behind it
    (12 of 12 seeds before)."""
    from dataclasses import replace

    from conftest import perturbed_truth, random_configs, random_robot, synthesize

    from calib.identify import CalibrationOptions, calibrate

    for seed in range(3):
        rng = np.random.default_rng(seed)
        robot = random_robot(rng, n_tools=3)
        joints = list(robot.joints)
        joints[1] = replace(joints[1], alpha=0.0)  # joints 2 and 3 parallel by design
        robot = replace(robot, joints=tuple(joints))
        truth = perturbed_truth(robot, rng)
        q = random_configs(robot, rng, 120)
        data = synthesize(robot, truth, q, rng.uniform(-40, 40, q.shape), rng.integers(0, 3, len(q)))
        result = calibrate(robot, data, CalibrationOptions())
        assert result.variance_factor < 1e-6
        assert [t.joint for t in result.parallel_tilt] == [2]
        assert not any("across their common normal" in w for w in result.warnings)
        assert not result.parallel_tilt[0].significant
