"""URDF and MJCF: the exported calibrated model, and robot.toml from a URDF (fkcal import-urdf)."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from calib.bench import bench_problem
from calib.data import measurements_to_csv
from calib.kinematics import tool_poses
from calib.parameters import ParameterLayout
from calib.robot import load_robot, robot_to_toml
from calib.urdf_export import unknown_rates_note
from fkcal.cli import main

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
    # The springs are fkcal's compliance: with qpos_spring = encoder q and the link at q + C tau, the
    # passive torque -k (qpos - qpos_spring) is -tau, the load's torque held at static equilibrium.
    tau = np.random.default_rng(2).normal(0, 20, robot.n_joints)
    Cv = np.array([C.get(f"C{i}", 0.0) for i in range(1, robot.n_joints + 1)])
    m.qpos_spring[:] = q[0]
    data.qpos[:] = q[0] + Cv * tau
    data.qvel[:] = 0
    mujoco.mj_forward(m, data)
    compliant = Cv > 0
    np.testing.assert_allclose(data.qfrc_passive[compliant], -tau[compliant], rtol=1e-9)


def test_export_toml_is_still_the_default(calibrated):
    d = calibrated
    assert main(["export", str(d / "result.json"), "--robot", str(d / "robot.toml"),
                 "--out", str(d / "calibrated.toml")]) == 0
    assert (d / "calibrated.toml").read_text().startswith("# Calibrated by fkcal from")


# ---------------------------------------------------------------- import-urdf

def _joint(name, kind, parent, child, xyz, rpy="0 0 0", axis="0 0 1", limits=(-3.0, 3.0)):
    limit = "" if kind in ("fixed", "continuous") else (
        f'<limit lower="{limits[0]}" upper="{limits[1]}" effort="100" velocity="1"/>')
    ax = "" if kind == "fixed" else f'<axis xyz="{axis}"/>'
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="{rpy}"/>{ax}{limit}</joint>')


def _urdf(name, joints):
    links = sorted({j.split('link="')[1].split('"')[0] for j in joints}
                   | {j.split('link="')[2].split('"')[0] for j in joints})
    body = "".join(f'<link name="{ln}"/>' for ln in links) + "".join(joints)
    return f'<?xml version="1.0"?><robot name="{name}">{body}</robot>'


PI = np.pi
HALF = "1.570796327"  # as in ur_description
# UR10e: the joint origins and axes of ur_description's default kinematics (no download: written here).
UR10E = _urdf("ur10e", [
    _joint("base_link-base_link_inertia", "fixed", "base_link", "base_link_inertia", "0 0 0", f"0 0 {PI!r}"),
    _joint("shoulder_pan_joint", "revolute", "base_link_inertia", "shoulder_link", "0 0 0.1807",
           limits=(-2 * PI, 2 * PI)),
    _joint("shoulder_lift_joint", "revolute", "shoulder_link", "upper_arm_link", "0 0 0", f"{HALF} 0 0",
           limits=(-2 * PI, 2 * PI)),
    _joint("elbow_joint", "revolute", "upper_arm_link", "forearm_link", "-0.6127 0 0", limits=(-PI, PI)),
    _joint("wrist_1_joint", "revolute", "forearm_link", "wrist_1_link", "-0.57155 0 0.17415",
           limits=(-2 * PI, 2 * PI)),
    _joint("wrist_2_joint", "revolute", "wrist_1_link", "wrist_2_link", "0 -0.11985 -2.458164590756244e-11",
           f"{HALF} 0 0", limits=(-2 * PI, 2 * PI)),
    _joint("wrist_3_joint", "revolute", "wrist_2_link", "wrist_3_link", "0 0.11655 -2.390480459346185e-11",
           f"1.570796326589793 {PI!r} {PI!r}", limits=(-2 * PI, 2 * PI)),
    _joint("wrist_3-flange", "fixed", "wrist_3_link", "flange", "0 0 0", f"0 {-PI / 2!r} {-PI / 2!r}"),
    _joint("flange-tool0", "fixed", "flange", "tool0", "0 0 0", f"{PI / 2!r} 0 {PI / 2!r}"),
])
# A robot with a fixed, rotated base, a prismatic joint on a tilted axis, non-z axes, a parallel and a
# coincident pair of axes and two tool links.
ODD = _urdf("odd", [
    _joint("mount", "fixed", "world", "base", "0.1 0.2 0.3", "0.1 0.2 0.3"),
    _joint("j1", "revolute", "base", "l1", "0 0 0.4", limits=(-2.5, 2.5)),
    _joint("j2", "prismatic", "l1", "l2", "0.1 0 0", "0 0.3 0", "0.6 0 0.8", limits=(-0.2, 0.3)),
    _joint("j3", "revolute", "l2", "l3", "0 0.05 0.2", axis="0 1 0", limits=(-2.0, 2.0)),
    _joint("j4", "revolute", "l3", "l4", "0.3 0 0", axis="0 1 0", limits=(-2.0, 2.0)),  # parallel to j3
    _joint("j5", "continuous", "l4", "l5", "0 0 0", axis="1 0 0"),
    _joint("j6", "revolute", "l5", "l6", "0.1 0 0", "0 0 0", "1 0 0", limits=(-1.0, 1.5)),  # coincident with j5
    _joint("tip_joint", "fixed", "l6", "tip", "0.05 0.02 0.1", "0.2 -0.1 0.4"),
    _joint("pen_joint", "fixed", "tip", "pen", "0 0 0.15", "0 0.5 0"),
])


# A prismatic first joint on a tilted axis, an anti-parallel pair (alpha = pi) and a tip on the last axis.
LINEAR = _urdf("linear", [
    _joint("rail", "prismatic", "floor", "carriage", "0.2 0.1 0.05", "0 0 0.4", "1 0 0", limits=(0.0, 1.5)),
    _joint("turn", "revolute", "carriage", "arm", "0 0 0.3", "0.2 0 0", "0 0 1", limits=(-3.0, 3.0)),
    _joint("flip", "revolute", "arm", "forearm", "0.4 0 0", "0 0 0", "0 0 -1", limits=(-3.0, 3.0)),  # anti-parallel
    _joint("wrist", "revolute", "forearm", "hand", "0.25 0.03 -0.1", "0 1.2 0", "0 1 0", limits=(-2.0, 2.0)),
    _joint("hand_tcp", "fixed", "hand", "tcp", "0 0.2 0", "-1.5707963267948966 0 0"),
])


@pytest.mark.parametrize("case", [
    ("ur10e", UR10E, "base_link", "tool0", {"tool0": "tool0", "flange": "flange"}),
    ("odd", ODD, "world", "tip", {"tip": "tip", "pen": "pen"}),
    ("odd-from-mount", ODD, "base", "tip", {"pen": "pen"}),  # --base below the URDF root
    ("linear", LINEAR, "floor", "tcp", {"tcp": "tcp"}),
])
def test_imported_robot_reproduces_the_urdf_fk(case, tmp_path, capsys):
    name, text, base, tip, tools = case
    (tmp_path / "r.urdf").write_text(text)
    argv = ["import-urdf", str(tmp_path / "r.urdf"), "--base", base, "--tip", tip, "--out", str(tmp_path / "r.toml")]
    for tname, link in tools.items():
        argv += ["--tool", f"{tname}={link}"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "FK check against the URDF" in printed and "--ct-guess" in printed
    robot = load_robot(tmp_path / "r.toml")
    assert [t.name for t in robot.tools] == list(tools)
    content = (tmp_path / "r.toml").read_text()
    ct = [float(v) for v in content.split("--ct-guess ")[1].split("\n")[0].split(",")]
    from calib.parameters import transform_from_ct

    T0 = transform_from_ct(np.array(ct), robot.measurement.euler)  # the CT prior from the file's comment
    model = pin.buildModelFromXML(text)
    # Joint limits carried over (the continuous j5 gets [-2 pi, 2 pi]).
    lo, hi = robot.joint_limits.T
    cont = [k for k, jn in enumerate(model.names[1:]) if model.joints[k + 1].nq == 2]
    q = random_joints(robot, 60, 3)
    if not cont:
        np.testing.assert_array_equal(lo, model.lowerPositionLimit)
        np.testing.assert_array_equal(hi, model.upperPositionLimit)
        q_pin = q
    else:  # pinocchio's continuous joint is (cos, sin)
        q_pin = np.concatenate([np.column_stack([np.cos(q[:, k]), np.sin(q[:, k])]) if k in cont else q[:, [k]]
                                for k in range(q.shape[1])], axis=1)
    fk = pinocchio_fk(text, list(tools.values()), q_pin, base=base)
    beta = ParameterLayout.for_robot(robot).nominal(robot)[: ParameterLayout.for_robot(robot).n_kin]
    for k in range(len(tools)):
        poses = tool_poses(robot, beta, q, None, np.full(len(q), k))
        p = poses.p @ T0[:3, :3].T + T0[:3, 3]
        R = T0[:3, :3] @ poses.R
        np.testing.assert_allclose(p, fk[:, k, :3, 3], atol=TOL, rtol=0)
        assert rotation_angle(R, fk[:, k, :3, :3]).max() < TOL
    if name == "ur10e":  # the published DH table, recovered up to the sign conventions of the construction
        assert "parallel" in printed
        np.testing.assert_allclose([j.d for j in robot.joints][:1], [0.1807], atol=1e-9)
        np.testing.assert_allclose(sorted(abs(j.a) for j in robot.joints)[-2:], [0.57155, 0.6127], atol=1e-9)
    elif name == "linear":
        assert robot.joints[0].kind == "prismatic" and "parallel" in printed
        np.testing.assert_allclose(abs(robot.joints[1].alpha), PI, atol=1e-12)  # the anti-parallel pair
    else:
        assert "parallel" in printed and "coincident" in printed and "continuous" in printed
        assert robot.joints[1].kind == "prismatic"
        np.testing.assert_array_equal(robot.joint_limits[1], [-0.2, 0.3])
        np.testing.assert_allclose(robot.joint_limits[4], [-2 * PI, 2 * PI])


def test_import_urdf_errors_name_the_link(tmp_path, capsys):
    (tmp_path / "r.urdf").write_text(ODD)
    assert main(["import-urdf", str(tmp_path / "r.urdf"), "--base", "world", "--tip", "nope",
                 "--out", str(tmp_path / "r.toml")]) == 2
    assert "'nope' is not a link" in capsys.readouterr().err
    assert main(["import-urdf", str(tmp_path / "r.urdf"), "--base", "world", "--tip", "tip", "--tool", "x=l3",
                 "--out", str(tmp_path / "r.toml")]) == 2
    assert "not rigidly attached after the last joint" in capsys.readouterr().err
    (tmp_path / "bad.urdf").write_text("<robot><link")
    assert main(["import-urdf", str(tmp_path / "bad.urdf"), "--base", "a", "--tip", "b",
                 "--out", str(tmp_path / "r.toml")]) == 2
    assert "not a readable URDF" in capsys.readouterr().err
    assert not (tmp_path / "r.toml").exists()


# The UR10e's published DH table, written by hand (exact pi/2 where the URDF has 1.570796327).
UR10E_DH = {"name": "ur10e-dh", "joint": [
    {"kind": "revolute", "d": 0.1807, "theta": 0.0, "a": 0.0, "alpha": PI / 2, "limits": [-6.28, 6.28]},
    {"kind": "revolute", "d": 0.0, "theta": 0.0, "a": -0.6127, "alpha": 0.0, "limits": [-6.28, 6.28]},
    {"kind": "revolute", "d": 0.0, "theta": 0.0, "a": -0.57155, "alpha": 0.0, "limits": [-3.14, 3.14]},
    {"kind": "revolute", "d": 0.17415, "theta": 0.0, "a": 0.0, "alpha": PI / 2, "limits": [-6.28, 6.28]},
    {"kind": "revolute", "d": 0.11985, "theta": 0.0, "a": 0.0, "alpha": -PI / 2, "limits": [-6.28, 6.28]},
    {"kind": "revolute", "d": 0.11655, "theta": 0.0, "a": 0.0, "alpha": 0.0, "limits": [-6.28, 6.28]}]}


def test_calibrating_with_the_imported_ur10e_equals_the_hand_written_robot(tmp_path):
    """Same data, two robot files of the same robot: the same calibrated residuals (1e-6 relative)."""
    from dataclasses import replace

    from calib.data import Measurements
    from calib.identify import calibrate
    from calib.parameters import transform_from_ct
    from calib.robot import Tool, robot_from_dict, transform_from_xyz_rpy
    from calib.urdf_import import import_urdf

    (tmp_path / "ur10e.urdf").write_text(UR10E)
    imported = import_urdf(tmp_path / "ur10e.urdf", "base_link", "tool0").robot
    smrs = [Tool(n, transform_from_xyz_rpy(xyz, [0, 0, 0]))
            for n, xyz in (("a", [0.05, 0, 0.03]), ("b", [-0.03, 0.04, 0.02]), ("c", [-0.02, -0.05, 0.06]))]
    hand = replace(robot_from_dict(UR10E_DH), tools=tuple(smrs))
    # The imported flange is tool0 up to T_flange_tool0; the SMRs sit on tool0 in both files.
    T_f0 = imported.tools[0].T_flange_tool
    imported = replace(imported, tools=tuple(Tool(t.name, T_f0 @ t.T_flange_tool) for t in smrs))
    rng = np.random.default_rng(0)
    layout = ParameterLayout.for_robot(hand)
    beta = layout.nominal(hand)
    for k, kind in enumerate(layout.kinds):  # the true robot: the hand-written one, perturbed
        beta[k] += {"length": rng.normal(0, 4e-4), "angle": rng.normal(0, np.deg2rad(0.2))}.get(kind, 0.0)
    T = transform_from_ct(np.array([1.5, -0.4, 0.2, 0.3, -0.2, 0.1]), "ZYX")
    n = 80
    q = rng.uniform(-2.5, 2.5, (n, 6))
    tool = np.arange(n) % 3
    p = tool_poses(hand, beta[layout.kinematic], q, None, tool).p @ T[:3, :3].T + T[:3, 3]
    data = Measurements(q, None, tool, p + rng.normal(0, 2e-5, (n, 3)), np.zeros((n, 0, 3)))
    a, b = calibrate(hand, data), calibrate(imported, data)
    assert a.converged and b.converged
    for key in ("position_rms_m", "position_max_m", "position_std_m"):
        assert b.residuals["calibration"][key] == pytest.approx(a.residuals["calibration"][key], rel=1e-6)


def test_effort_and_velocity_limits_go_from_the_urdf_through_robot_toml_to_the_export(tmp_path, capsys):
    """ROS planners and simulators read <limit effort velocity>: an imported URDF's values stay in
    robot.toml (calibration ignores them) and come back in the exported URDF, per joint; a joint
    whose URDF has none (a continuous joint without <limit>) exports 0 as before."""
    rates = {"shoulder_pan_joint": (330.0, 2.0944), "elbow_joint": (150.0, 3.1416), "wrist_3_joint": (54.0, 6.2832)}
    text = UR10E
    for name, (effort, velocity) in rates.items():
        head, tail = text.split(f'<joint name="{name}"', 1)
        tail = tail.replace('effort="100" velocity="1"', f'effort="{effort}" velocity="{velocity}"', 1)
        text = f'{head}<joint name="{name}"{tail}'
    text = text.replace('<joint name="wrist_1_joint" type="revolute"', '<joint name="wrist_1_joint" type="continuous"')
    text = text.replace('<limit lower="-6.283185307179586" upper="6.283185307179586" effort="100" velocity="1"/>'
                        '</joint><joint name="wrist_2_joint"', '</joint><joint name="wrist_2_joint"')
    (tmp_path / "r.urdf").write_text(text)
    assert main(["import-urdf", str(tmp_path / "r.urdf"), "--base", "base_link", "--tip", "tool0",
                 "--out", str(tmp_path / "r.toml")]) == 0
    robot = load_robot(tmp_path / "r.toml")
    got = [(j.effort, j.velocity) for j in robot.joints]
    assert got == [rates["shoulder_pan_joint"], (100.0, 1.0), rates["elbow_joint"], (None, None), (100.0, 1.0),
                   rates["wrist_3_joint"]]
    layout = ParameterLayout.for_robot(robot)
    (tmp_path / "result.json").write_text(json.dumps({"format": "fkcal.result/1", "params": dict(zip(
        layout.names, layout.nominal(robot).tolist(), strict=True)), "free": []}))
    assert main(["export", str(tmp_path / "result.json"), "--robot", str(tmp_path / "r.toml"), "--format", "urdf",
                 "--out", str(tmp_path / "c.urdf")]) == 0
    model = pin.buildModelFromXML((tmp_path / "c.urdf").read_text())
    np.testing.assert_array_equal(model.effortLimit, [e or 0.0 for e, _ in got])
    np.testing.assert_array_equal(model.velocityLimit, [v or 0.0 for _, v in got])
    # The 0 a ROS planner reads as "may not move" is said, on stderr and in the file (it had been silent).
    said = "joint4: no effort/velocity limit in the robot file, written as effort=\"0\" velocity=\"0\""
    assert said in capsys.readouterr().err
    assert said in (tmp_path / "c.urdf").read_text()
    assert unknown_rates_note(replace(robot, joints=tuple(replace(j, effort=1.0, velocity=1.0)
                                                          for j in robot.joints))) is None
    for good, bad, message in (("effort = 330.0", "effort = -1.0", "joint[0].effort: expected a limit >= 0"),
                               ("velocity = 2.0944", 'velocity = "fast"', "joint[0].velocity: expected a number")):
        toml = (tmp_path / "r.toml").read_text()
        assert toml.count(good) == 1
        toml = toml.replace(good, bad)
        (tmp_path / "bad.toml").write_text(toml)
        assert main(["export", str(tmp_path / "result.json"), "--robot", str(tmp_path / "bad.toml"),
                     "--out", str(tmp_path / "x.urdf"), "--format", "urdf"]) == 2
        assert message in capsys.readouterr().err


# UR10e with its elbow tilted by a rounding-level angle about the upper arm's y (2.68e-8 rad, the error
# of pi/2 written to 7 decimals, 1.5707963, as hand-written and xacro files often have it): shoulder_lift
# and elbow, parallel in the design, are 2.68e-8 rad from parallel, DH's singular case (5.3.1).
UR10E_7 = UR10E.replace('"-0.6127 0 0" rpy="0 0 0"', f'"-0.6127 0 0" rpy="0 {np.pi / 2 - 1.5707963!r} 0"')
assert UR10E_7 != UR10E


def test_nearly_parallel_axes_are_refused_with_the_tolerance_that_imports_them(tmp_path, capsys):
    (tmp_path / "r.urdf").write_text(UR10E_7)
    argv = ["import-urdf", str(tmp_path / "r.urdf"), "--base", "base_link", "--tip", "tool0",
            "--out", str(tmp_path / "r.toml")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "internal error" not in err
    assert "joints 2 and 3 (shoulder_lift_joint, elbow_joint) are 2.68e-08 rad from parallel" in err
    assert "--parallel-tol 1e-07" in err and not (tmp_path / "r.toml").exists()
    assert main([*argv, "--parallel-tol", "1e-7"]) == 0
    printed = capsys.readouterr().out
    assert "taken as parallel (--parallel-tol 1e-07)" in printed
    robot = load_robot(tmp_path / "r.toml")
    assert max(abs(j.d) for j in robot.joints) < 1.0 and max(abs(j.a) for j in robot.joints) < 1.0
    # Against pinocchio's FK of the URDF: off by the dropped tilts only, within what the check allowed.
    allowed_m = float(printed.split("(allowed ")[1].split(" m")[0])
    text = (tmp_path / "r.toml").read_text()
    ct = np.array([float(v) for v in text.split("--ct-guess ")[1].split("\n")[0].split(",")])
    from calib.parameters import transform_from_ct

    T0 = transform_from_ct(ct, robot.measurement.euler)
    q = random_joints(robot, 100, 5)
    ref = pinocchio_fk(UR10E_7, ["tool0"], q, base="base_link")[:, 0]
    beta = ParameterLayout.for_robot(robot).nominal(robot)[: ParameterLayout.for_robot(robot).n_kin]
    p = tool_poses(robot, beta, q, None, np.zeros(len(q), dtype=int)).p @ T0[:3, :3].T + T0[:3, 3]
    err_m = np.abs(p - ref[:, :3, 3]).max()
    assert 1e-10 < err_m <= allowed_m < 1e-6  # the tilt is really dropped, and by what it moves


def test_the_cli_default_parallel_tolerance_is_the_library_s():
    from calib.urdf_import import PARALLEL_TOL
    from fkcal.cli.model import PARALLEL_TOL as CLI_DEFAULT

    assert CLI_DEFAULT == PARALLEL_TOL


def test_imported_values_carry_no_rounding_noise(tmp_path):
    """The construction's products of cosines leave ulps: d4 = 0.17414999999999997, theta =
    -1.2e-16, a = 3e-27 in robot.toml, printed as "-0.0000". They are the URDF's decimals and
    zeros, with the FK still exact."""
    from calib.urdf_import import import_urdf, urdf_fk

    (tmp_path / "ur10e.urdf").write_text(UR10E)
    imp = import_urdf(tmp_path / "ur10e.urdf", "base_link", "tool0")
    values = [(f"{k}{i}", getattr(j, k)) for i, j in enumerate(imp.robot.joints, 1) for k in ("d", "theta", "a", "alpha")]
    tool = imp.robot.tools[0].T_flange_tool  # tool0 is the flange: the identity
    values += [(f"tool {k}", v) for k, v in zip("xyz", tool[:3, 3], strict=True)]
    values += [(f"tool R{k}", v) for k, v in enumerate(tool[:3, :3].ravel())]
    for name, v in values:
        assert v == 0.0 and math.copysign(1.0, v) == 1.0 or abs(v) > 1e-9, (name, v)
        assert abs(v) < 1e-9 or float(f"{v:.12g}") == v or abs(abs(v) - math.pi) < 1e-15 \
            or abs(abs(v) - math.pi / 2) < 1e-15, (name, v)
    got = dict(values)
    assert (got["d1"], got["a2"], got["a3"], got["d4"], got["d5"], got["d6"]) == (0.1807, 0.6127, 0.57155, 0.17415,
                                                                                0.11985, 0.11655)
    assert got["alpha5"] == 1.570796327  # the URDF's own decimal (rpy="1.570796327 ...")
    layout = ParameterLayout.for_robot(imp.robot)
    q = np.random.default_rng(0).uniform(-3, 3, (50, 6))
    pose = tool_poses(imp.robot, layout.nominal(imp.robot)[layout.kinematic], q, None, np.zeros(50, dtype=int))
    ref = np.linalg.solve(imp.T_base_frame0, urdf_fk(tmp_path / "ur10e.urdf", "base_link", ["tool0"],
                                                      imp.joint_names, q)[:, 0])
    assert np.abs(pose.p - ref[:, :3, 3]).max() < 1e-12 and np.abs(pose.R - ref[:, :3, :3]).max() < 1e-12


def test_a_tool_nanometres_from_its_link_imports(tmp_path):
    """yourdfpy's scene graph (trimesh) drops a fixed transform within 1e-8 of identity, so the import's
    FK check, at 1e-9 m, refused a tcp 5e-9 m from the last link ("FK differs ... by 5e-09 m"; the robots
    audit). The check walks the URDF's joints itself now; pinocchio agrees with the imported model."""
    from calib.urdf_import import urdf_fk

    text = _urdf("nano", [
        _joint("j1", "revolute", "base", "l1", "0 0 0.3", limits=(-2.0, 2.0)),
        _joint("j2", "revolute", "l1", "l2", "0.4 0 0", "1.0 0 0", limits=(-2.0, 2.0)),
        _joint("tcp_joint", "fixed", "l2", "tcp", "0 0 5e-9"),
    ])
    path = tmp_path / "nano.urdf"
    path.write_text(text)
    assert main(["import-urdf", str(path), "--base", "base", "--tip", "tcp", "--out",
                 str(path.with_suffix(".toml"))]) == 0
    q = random_joints(load_robot(path.with_suffix(".toml")), 20, 1)
    np.testing.assert_allclose(urdf_fk(path, "base", ["tcp"], ("j1", "j2"), q)[:, 0],
                               pinocchio_fk(text, ["tcp"], q, base="base")[:, 0], atol=1e-15)
