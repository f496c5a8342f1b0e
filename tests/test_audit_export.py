"""Audit of fkcal export, import-urdf and compensate with robots and files unlike the scenes':
each test is a defect found through the documented commands or the library functions."""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import random_robot
from test_cli import assert_bad_input, run
from test_urdf_audit import _joint, _urdf

from calib.kinematics import tool_poses
from calib.parameters import ParameterLayout
from calib.robot import load_robot
from calib.urdf_import import UrdfError, import_urdf, urdf_fk

TOL = 1e-9  # m and rad: the FK agreement import-urdf and export promise (README)


def _fk_gap(urdf, base, tools, robot, T_base_frame0, joint_names, n=100, seed=0):
    """Largest position [m] and rotation-matrix entry gap between a robot file's tool poses
    (mapped by the fixed base transform) and yourdfpy's FK of the URDF at random joint values."""
    q = np.random.default_rng(seed).uniform(*robot.joint_limits.T, (n, robot.n_joints))
    ref = urdf_fk(urdf, base, list(tools.values()), joint_names, q)
    layout = ParameterLayout.for_robot(robot)
    beta = layout.nominal(robot)[layout.kinematic]
    gap_p = gap_r = 0.0
    for k in range(len(tools)):
        poses = tool_poses(robot, beta, q, None, np.full(n, k))
        p = poses.p @ T_base_frame0[:3, :3].T + T_base_frame0[:3, 3]
        gap_p = max(gap_p, float(np.abs(p - ref[:, k, :3, 3]).max()))
        gap_r = max(gap_r, float(np.abs(T_base_frame0[:3, :3] @ poses.R - ref[:, k, :3, :3]).max()))
    return gap_p, gap_r


# A pan-tilt laser pointer on a 1 m mast: pan about z, tilt about y through the same pivot, the
# beam's origin 2 mm in front of it. Perpendicular, intersecting axes, far from the base link's origin.
PAN_TILT = _urdf([
    _joint("pan", "revolute", "base", "yoke", "0 0 1.0"),
    _joint("tilt", "revolute", "yoke", "head", axis="0 1 0"),
    _joint("beam", "fixed", "head", "laser", "0.002 0 0"),
], ["base", "yoke", "head", "laser"])


def test_perpendicular_axes_far_from_the_base_origin_are_not_taken_for_nearly_parallel(tmp_path, capsys):
    """The near-parallel test measured the chain from joint 1's point only, so a small chain on a mast
    (d1 = 1 m, chain 2 mm) was refused as '1 rad from parallel', advising --parallel-tol 10."""
    (tmp_path / "pt.urdf").write_text(PAN_TILT)
    code, _, lines = run(["import-urdf", tmp_path / "pt.urdf", "--base", "base", "--tip", "laser",
                          "--out", tmp_path / "pt.toml"], capsys)
    assert code == 0, lines
    robot = load_robot(tmp_path / "pt.toml")
    assert robot.joints[0].d == pytest.approx(1.0, abs=1e-12)
    imp = import_urdf(tmp_path / "pt.urdf", "base", "laser")
    gap = _fk_gap(tmp_path / "pt.urdf", "base", {"laser": "laser"}, robot, imp.T_base_frame0, imp.joint_names)
    assert max(gap) < TOL
    # Axes really a rounding error from parallel on the same mast are still refused.
    tilted = _urdf([
        _joint("pan", "revolute", "base", "yoke", "0 0 1.0", axis="0 1 0"),
        _joint("tilt", "revolute", "yoke", "head", "0.3 0 0", f"0 0 {3e-8!r}", axis="0 1 0"),
        _joint("beam", "fixed", "head", "laser", "0.002 0 0"),
    ], ["base", "yoke", "head", "laser"])
    (tmp_path / "tilted.urdf").write_text(tilted)
    with pytest.raises(UrdfError, match=r"3e-08 rad from parallel.*--parallel-tol 1e-07"):
        import_urdf(tmp_path / "tilted.urdf", "base", "laser")


def _two_joints(origin2, axis2='<axis xyz="0 1 0"/>'):
    return ('<?xml version="1.0"?><robot name="v"><link name="base"/><link name="l1"/><link name="l2"/>'
            '<joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><origin xyz="0 0 0.3"/>'
            '<axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>'
            f'<joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>{origin2}{axis2}'
            '<limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>')


@pytest.mark.parametrize(("origin", "axis", "what"), [
    ('<origin xyz="0 0.1 0.2 0.3"/>', '<axis xyz="0 1 0"/>', "<origin xyz>"),  # was imported as 0 0.1 0.2
    ('<origin xyz="0 0 0.1" rpy="0.1 0.2 0.3 0.4"/>', '<axis xyz="0 1 0"/>', "<origin rpy>"),  # 0.4 dropped
    ('<origin xyz="0 0.1"/>', '<axis xyz="0 1 0"/>', "<origin xyz>"),
    ('<origin xyz="0 0 0.1" rpy="0.5 0.2"/>', '<axis xyz="0 1 0"/>', "<origin rpy>"),
    ('<origin xyz="0,0,0.1"/>', '<axis xyz="0 1 0"/>', "<origin xyz>"),
    ('<origin xyz="0 0 0.1"/>', '<axis xyz="0 1 0 0"/>', "<axis xyz>"),
])
def test_a_joint_vector_without_three_numbers_is_refused_naming_the_joint(tmp_path, capsys, origin, axis, what):
    """yourdfpy takes the first three numbers of a longer xyz or rpy (urdfdom refuses the file): a
    4-number origin was imported as another robot, with exit 0 and the FK check passing (it reads the
    URDF the same way); a short one failed with numpy's 'could not broadcast' or an IndexError."""
    (tmp_path / "v.urdf").write_text(_two_joints(origin, axis))
    code, _, lines = run(["import-urdf", tmp_path / "v.urdf", "--base", "base", "--tip", "l2",
                          "--out", tmp_path / "v.toml"], capsys)
    assert_bad_input(code, lines, r"v\.urdf: joint 'j2': " + re.escape(what) + " must be three numbers")
    assert not (tmp_path / "v.toml").exists()
    # The same joint written correctly imports.
    (tmp_path / "ok.urdf").write_text(_two_joints('<origin xyz="0 0.1 0.2" rpy="0.1 0.2 0.3"/>'))
    code, _, lines = run(["import-urdf", tmp_path / "ok.urdf", "--base", "base", "--tip", "l2",
                          "--out", tmp_path / "ok.toml"], capsys)
    assert code == 0, lines


def test_import_urdf_of_a_folder_raises_the_documented_error(tmp_path):
    """The library raised IsADirectoryError (not a CalibError) for a path that is a folder."""
    with pytest.raises(UrdfError, match=r"cannot read"):
        import_urdf(tmp_path, "base", "tip")


@pytest.mark.parametrize("fmt", ["toml", "urdf", "mjcf"])
def test_export_of_a_result_without_T_cmm_base_states_the_device_pose_of_its_ct(tmp_path, capsys, fmt):
    """A result.json without T_cmm_base (accepted: older and hand-written results) exported with the
    comment 'T_cmm_base = identity' beside its CT parameters, which say otherwise."""
    import json

    from calib.io import write_json
    from calib.parameters import transform_from_ct
    from calib.robot import robot_to_toml

    robot = random_robot(np.random.default_rng(4), "RPR", n_tools=1, euler="XYZ")
    (tmp_path / "robot.toml").write_text(robot_to_toml(robot))
    layout = ParameterLayout.for_robot(robot)
    beta = layout.nominal(robot)
    beta[layout.ct] = [1.2, -0.3, 0.4, 0.5, -0.2, 2.0]
    write_json(tmp_path / "result.json", "result", {"params": dict(zip(layout.names, beta.tolist(), strict=True))})
    code, _, lines = run(["export", tmp_path / "result.json", "--robot", tmp_path / "robot.toml", "--format", fmt,
                          "--out", tmp_path / f"c.{fmt}"], capsys)
    assert code == 0, lines
    text = (tmp_path / f"c.{fmt}").read_text()
    stated = np.array(json.loads(text.split("T_cmm_base = ")[1].split("\n")[0].removesuffix(" -->").strip()))
    np.testing.assert_allclose(stated, transform_from_ct(beta[layout.ct], "XYZ"), atol=1e-15)


NEAR_LOCK_TOOL = """name = "arm"
[[joint]]
kind = "revolute"
d = 0.3
theta = 0.0
a = 0.0
alpha = 1.5707963267948966
limits = [-3.0, 3.0]
[[joint]]
kind = "prismatic"
d = 0.1
theta = 0.2
a = 0.4
alpha = 0.0
limits = [-0.2, 0.3]
[[tool]]
name = "probe"
xyz = [0.0, 0.01, 0.2]
rpy = [0.3, 1.5707964, 0.2]
"""  # pitch: pi/2 written to 7 decimals, 7.3e-8 rad past the lock


def test_rpy_near_a_gimbal_lock_give_the_rotation_back():
    """scipy's Euler angles within 1e-7 of a gimbal lock set one angle to 0 and move the rotation by up to
    2e-7 rad; robot files and URDF origins written with them were that far off."""
    from calib.frames import rpy_of
    from calib.robot import transform_from_xyz_rpy

    rng = np.random.default_rng(0)
    for eps in (0.0, 1e-14, 1e-10, 2.7e-8, -7.3e-8, 1e-7, 3e-7, 1e-3):
        for sign in (1.0, -1.0):
            for _ in range(20):
                R = transform_from_xyz_rpy([0, 0, 0], [rng.uniform(-3, 3), sign * (np.pi / 2 - eps),
                                                       rng.uniform(-3, 3)])[:3, :3]
                back = transform_from_xyz_rpy([0, 0, 0], rpy_of(R))[:3, :3]
                assert np.abs(back - R).max() < 2e-13, eps  # RPY_TOLERANCE and rounding
    # Away from the lock, and at it, the angles are scipy's (the files' bytes stay as they were).
    from calib.rotations import euler_from_matrix

    for rpy in ([0.3, 0.2, 0.1], [0.3, np.pi / 2, 0.2], [-2.0, -np.pi / 2, 1.0]):
        R = transform_from_xyz_rpy([0, 0, 0], rpy)[:3, :3]
        np.testing.assert_array_equal(rpy_of(R), euler_from_matrix(R, "xyz"))


def test_export_keeps_a_tool_rotation_near_a_gimbal_lock(tmp_path, capsys):
    """A tool written rpy = [0.3, 1.5707964, 0.2] came out of fkcal export turned by 1.5e-7 rad, in the
    calibrated robot.toml and in the URDF (README: 1e-9 rad)."""
    import pinocchio as pin

    from calib.io import write_json

    (tmp_path / "robot.toml").write_text(NEAR_LOCK_TOOL)
    robot = load_robot(tmp_path / "robot.toml")
    layout = ParameterLayout.for_robot(robot)
    write_json(tmp_path / "result.json", "result", {"params": dict(zip(layout.names, layout.nominal(robot).tolist(),
                                                                       strict=True))})
    for fmt in ("toml", "urdf"):
        code, _, lines = run(["export", tmp_path / "result.json", "--robot", tmp_path / "robot.toml",
                              "--format", fmt, "--out", tmp_path / f"c.{fmt}"], capsys)
        assert code == 0, lines
    exported = load_robot(tmp_path / "c.toml").tools[0].T_flange_tool
    np.testing.assert_allclose(exported, robot.tools[0].T_flange_tool, atol=1e-15, rtol=0)
    model = pin.buildModelFromXML((tmp_path / "c.urdf").read_text())
    data = model.createData()
    q = np.random.default_rng(1).uniform(*robot.joint_limits.T, (20, 2))
    ref = tool_poses(robot, layout.nominal(robot)[layout.kinematic], q, None, np.zeros(20, dtype=int))
    for n, qn in enumerate(q):
        pin.framesForwardKinematics(model, data, qn)
        T = data.oMf[model.getFrameId("probe")]
        assert np.abs(T.rotation - ref.R[n]).max() < TOL and np.abs(T.translation - ref.p[n]).max() < TOL


@pytest.mark.parametrize("fmt", ["toml", "urdf", "mjcf"])
def test_an_implausible_result_value_is_refused_naming_the_result(tmp_path, capsys, fmt):
    """params.d2 = 5e7 m in a result.json: the toml export blamed its own output file
    ('c.toml: joint[1].d ...', a file that does not exist), URDF and MJCF wrote the 50,000 km link."""
    from calib.io import write_json

    (tmp_path / "robot.toml").write_text(NEAR_LOCK_TOOL)
    robot = load_robot(tmp_path / "robot.toml")
    layout = ParameterLayout.for_robot(robot)
    params = dict(zip(layout.names, layout.nominal(robot).tolist(), strict=True))
    params["d2"] = 5e7
    write_json(tmp_path / "result.json", "result", {"params": params})
    code, _, lines = run(["export", tmp_path / "result.json", "--robot", tmp_path / "robot.toml", "--format", fmt,
                          "--out", tmp_path / f"c.{fmt}"], capsys)
    assert_bad_input(code, lines, r"result\.json: params\.d2: 5e\+07 is not a plausible SI value")
    assert not (tmp_path / f"c.{fmt}").exists()


@pytest.mark.parametrize("tol", ["0.5", "10"])
def test_a_parallel_tolerance_that_is_no_small_angle_is_refused(tmp_path, capsys, tol):
    """--parallel-tol 10 (any positive value was taken) would import perpendicular axes as parallel,
    and the FK check then allows what the dropped tilt moves: up to 4 s times the chain's size."""
    (tmp_path / "pt.urdf").write_text(PAN_TILT)
    out = tmp_path / "pt.toml"
    code, _, lines = run(["import-urdf", tmp_path / "pt.urdf", "--base", "base", "--tip", "laser", "--out", out,
                          "--parallel-tol", tol], capsys)
    assert_bad_input(code, lines, r"--parallel-tol", r"at most 0\.1")
    assert not out.exists()
    with pytest.raises(UrdfError, match=r"parallel_tol: expected the sine of a small angle in \(0, 0\.1\]"):
        import_urdf(tmp_path / "pt.urdf", "base", "laser", parallel_tol=float(tol))
    assert run(["import-urdf", tmp_path / "pt.urdf", "--base", "base", "--tip", "laser", "--out", out,
                "--parallel-tol", "0.1"], capsys)[0] == 0


@pytest.mark.parametrize("fmt, kind", [("urdf", "link"), ("mjcf", "site")])
def test_a_tool_written_under_another_name_is_said(tmp_path, capsys, fmt, kind):
    """A tool named 'flange' became 'tool_flange' (the DH flange is 'flange') with nothing said."""
    from dataclasses import replace

    from calib.io import write_json
    from calib.robot import robot_to_toml

    robot = random_robot(np.random.default_rng(4), "RRR", n_tools=2, compliance=False)
    robot = replace(robot, tools=(replace(robot.tools[0], name="flange"), replace(robot.tools[1], name="probe tip")))
    (tmp_path / "robot.toml").write_text(robot_to_toml(robot))
    layout = ParameterLayout.for_robot(robot)
    write_json(tmp_path / "result.json", "result",
               {"params": dict(zip(layout.names, layout.nominal(robot).tolist(), strict=True))})
    code, _, lines = run(["export", tmp_path / "result.json", "--robot", tmp_path / "robot.toml", "--format", fmt,
                          "--out", tmp_path / f"c.{fmt}"], capsys)
    assert code == 0, lines
    assert f"note: tool 'flange' is written as {kind} 'tool_flange'" in "\n".join(lines)
    assert f"note: tool 'probe tip' is written as {kind} 'probe_tip'" in "\n".join(lines)
