"""URDF and MJCF: the exported calibrated model, and robot.toml from a URDF (fkcal import-urdf)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calib.bench import bench_problem
from calib.data import measurements_to_csv
from calib.kinematics import tool_poses
from calib.parameters import ParameterLayout
from calib.robot import load_robot, robot_to_toml
from fkcal.cli import main

pin = pytest.importorskip("pinocchio")
mujoco = pytest.importorskip("mujoco")

TOL = 1e-9  # m and rad: the acceptance


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """A calibration of the AR-607-size bench problem (extended last link, 3 tools, compliance)."""
    robot, data, _ = bench_problem(2)
    d = tmp_path_factory.mktemp("urdf_export")
    (d / "robot.toml").write_text(robot_to_toml(robot))
    (d / "cal.csv").write_text(measurements_to_csv(data, robot))
    assert main(["calibrate", "--robot", str(d / "robot.toml"), "--data", str(d / "cal.csv"),
                 "--out", str(d / "result.json")]) == 0
    return d


def calibrated_model(d):
    """(robot, beta_kin) of the calibration result: the reference FK."""
    robot = load_robot(d / "robot.toml")
    layout = ParameterLayout.for_robot(robot)
    params = json.loads((d / "result.json").read_text())["params"]
    return robot, np.array([params[n] for n in layout.names])[layout.kinematic]


def random_joints(robot, n, seed):
    lo, hi = robot.joint_limits.T
    return np.random.default_rng(seed).uniform(lo, hi, (n, robot.n_joints))


def rotation_angle(Ra, Rb):
    """Angle of Ra^T Rb [rad], shape (N,): |Ra - Rb|_F = 2 sqrt(2) sin(angle / 2), exact near 0."""
    return 2 * np.arcsin(np.clip(np.linalg.norm(Ra - Rb, axis=(-2, -1)) / np.sqrt(8), 0, 1))


def pinocchio_fk(urdf_text, frames, q, base=None):
    """T_base_frame of each frame name at each q, by pinocchio, shape (N, len(frames), 4, 4)."""
    model = pin.buildModelFromXML(urdf_text)
    assert model.nq == q.shape[1]
    data = model.createData()
    out = np.empty((q.shape[0], len(frames), 4, 4))
    for k, qk in enumerate(q):
        pin.framesForwardKinematics(model, data, qk)
        T0 = np.eye(4) if base is None else data.oMf[model.getFrameId(base)].homogeneous
        for f, name in enumerate(frames):
            out[k, f] = np.linalg.solve(T0, data.oMf[model.getFrameId(name)].homogeneous)
    return out


def test_exported_urdf_reproduces_the_calibrated_rigid_model(calibrated, capsys):
    d = calibrated
    assert main(["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--format", "urdf",
                 "--out", str(d / "calibrated.urdf")]) == 0
    captured = capsys.readouterr()
    assert "URDF cannot carry joint compliance" in captured.err
    text = (d / "calibrated.urdf").read_text()
    assert "URDF cannot carry joint compliance" in text and "C2 = " in text
    robot, beta_kin = calibrated_model(d)
    q = random_joints(robot, 40, 0)
    names = [t.name for t in robot.tools]
    fk = pinocchio_fk(text, names, q)
    for k in range(len(names)):
        # URDF has no compliance: compare with the rigid calibrated model (tau = None).
        ref = tool_poses(robot, beta_kin, q, None, np.full(len(q), k))
        np.testing.assert_allclose(fk[:, k, :3, 3], ref.p, atol=TOL, rtol=0)
        assert rotation_angle(fk[:, k, :3, :3], ref.R).max() < TOL
    model = pin.buildModelFromXML(text)
    np.testing.assert_allclose(model.lowerPositionLimit, robot.joint_limits[:, 0])
    np.testing.assert_allclose(model.upperPositionLimit, robot.joint_limits[:, 1])


def test_exported_mjcf_reproduces_the_calibrated_model_and_its_springs(calibrated, capfd):
    d = calibrated
    assert main(["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--format", "mjcf",
                 "--out", str(d / "calibrated.xml")]) == 0
    capfd.readouterr()
    m = mujoco.MjModel.from_xml_path(str(d / "calibrated.xml"))
    assert capfd.readouterr() == ("", "")  # loads without a warning
    robot, beta_kin = calibrated_model(d)
    C = dict(zip(ParameterLayout.for_robot(robot).names[: beta_kin.size], beta_kin, strict=True))
    for i, j in enumerate(robot.joints, start=1):
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"joint{i}")
        expected = 1.0 / C[f"C{i}"] if j.compliance else 0.0
        assert m.jnt_stiffness[jid] == pytest.approx(expected, rel=1e-12)
        np.testing.assert_array_equal(m.jnt_range[jid], j.limits)
    data = mujoco.MjData(m)
    q = random_joints(robot, 40, 1)
    for k, tool in enumerate(robot.tools):
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, tool.name)
        assert sid >= 0
        p, R = np.empty((len(q), 3)), np.empty((len(q), 3, 3))
        for n, qn in enumerate(q):
            data.qpos[:] = qn  # link angles: the rigid FK of the compliant model
            mujoco.mj_kinematics(m, data)
            p[n], R[n] = data.site_xpos[sid], data.site_xmat[sid].reshape(3, 3)
        ref = tool_poses(robot, beta_kin, q, None, np.full(len(q), k))
        np.testing.assert_allclose(p, ref.p, atol=TOL, rtol=0)
        assert rotation_angle(R, ref.R).max() < TOL


def test_export_toml_is_still_the_default(calibrated):
    d = calibrated
    assert main(["export", str(d / "result.json"), "--robot", str(d / "robot.toml"),
                 "--out", str(d / "calibrated.toml")]) == 0
    assert (d / "calibrated.toml").read_text().startswith("# Calibrated by fkcal from")
