"""Audit of fkcal export (URDF, MJCF) and import-urdf: inputs that once gave a wrong or unreadable file."""

from __future__ import annotations

import json
import subprocess
import sys
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from calib.kinematics import tool_poses
from calib.parameters import ParameterLayout, transform_from_ct
from calib.robot import load_robot, robot_from_dict, robot_to_toml
from fkcal.cli import main

TOL = 1e-12  # m and rad


def _joint(name, kind, parent, child, xyz="0 0 0", rpy="0 0 0", axis="0 0 1", limits=(-3.0, 3.0), extra=""):
    limit = "" if kind == "fixed" else f'<limit lower="{limits[0]}" upper="{limits[1]}" effort="1" velocity="1"/>'
    ax = "" if kind == "fixed" else f'<axis xyz="{axis}"/>'
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="{xyz}" rpy="{rpy}"/>{ax}{limit}{extra}</joint>')


def _urdf(joints, links):
    body = "".join(f'<link name="{ln}"/>' for ln in links) + "".join(joints)
    return f'<?xml version="1.0"?><robot name="audit">{body}</robot>'


ARM = [
    _joint("j1", "revolute", "base", "l1", "0 0 0.5"),
    _joint("j2", "revolute", "l1", "l2", "0 0 0.2", axis="0 1 0"),
    _joint("j3", "revolute", "l2", "l3", "0.3 0 0.2", axis="0 1 0"),
]
ARM_LINKS = ["base", "l1", "l2", "l3"]


def _import(tmp_path, text, tip="l3", base="base"):
    (tmp_path / "r.urdf").write_text(text)
    return main(["import-urdf", str(tmp_path / "r.urdf"), "--base", base, "--tip", tip,
                 "--out", str(tmp_path / "r.toml")])


def _one_line_error(capsys, *words):
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("fkcal: error: ") and "internal error" not in err, err
    for w in words:
        assert w in err, err
    return err


def test_a_malformed_urdf_is_refused_not_recovered(tmp_path, capsys):
    """lxml's recovering parser once dropped j2's origin and imported a wrong chain with exit 0."""
    text = _urdf(ARM, ARM_LINKS).replace('<origin xyz="0 0 0.2" rpy="0 0 0"/>',
                                         '<origin xyz="0 0 0.2" rpy="0 0 0" & />', 1)
    assert _import(tmp_path, text) == 2
    _one_line_error(capsys, "r.urdf", "not well-formed XML", "line 1")
    assert not (tmp_path / "r.toml").exists()
    truncated = _urdf(ARM, ARM_LINKS)[:-40]
    assert _import(tmp_path, truncated, tip="l2") == 2
    _one_line_error(capsys, "r.urdf", "not well-formed XML")


def test_a_loop_of_joints_is_refused(tmp_path):
    """A loop l2 -> l3 -> l2 once sent import-urdf into an endless walk up the tree."""
    text = _urdf([ARM[0], _joint("j2", "revolute", "l2", "l3", axis="0 1 0"),
                  _joint("j3", "revolute", "l3", "l2", "0.3 0 0")], ARM_LINKS)
    (tmp_path / "r.urdf").write_text(text)
    p = subprocess.run([sys.executable, "-m", "fkcal", "import-urdf", str(tmp_path / "r.urdf"), "--base", "base",
                        "--tip", "l3", "--out", str(tmp_path / "r.toml")], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert "loop" in p.stderr and ("'l2'" in p.stderr or "'l3'" in p.stderr), p.stderr


def test_a_link_with_two_parents_is_refused(tmp_path, capsys):
    """The last of two joints into l2 was once taken silently (and yourdfpy's FK check crashed)."""
    text = _urdf([*ARM, _joint("j4", "revolute", "l1", "l2", "0 0 0.4")], ARM_LINKS)
    assert _import(tmp_path, text) == 2
    _one_line_error(capsys, "r.urdf", "'l2'", "'j2'", "'j4'")
    off_chain = _urdf([*ARM, _joint("j4", "fixed", "l1", "x"), _joint("j5", "fixed", "l2", "x")], [*ARM_LINKS, "x"])
    assert _import(tmp_path, off_chain) == 2
    _one_line_error(capsys, "'x'", "'j4'", "'j5'")


def test_a_joint_name_used_twice_is_refused(tmp_path, capsys):
    """Two joints named j2 once gave a misleading "FK differs by 2.98 rad"."""
    text = _urdf([*ARM[:2], ARM[2].replace('name="j3"', 'name="j2"')], ARM_LINKS)
    assert _import(tmp_path, text) == 2
    _one_line_error(capsys, "r.urdf", "joint name 'j2'", "twice")


def _imported_fk_error(tmp_path, text, tip):
    """Largest difference of the imported robot's tool pose from pinocchio's FK of the URDF [m or rad]."""
    robot = load_robot(tmp_path / "r.toml")
    content = (tmp_path / "r.toml").read_text()
    T0 = transform_from_ct(np.array([float(v) for v in content.split("--ct-guess ")[1].split("\n")[0].split(",")]),
                           robot.measurement.euler)
    lo, hi = robot.joint_limits.T
    q = np.random.default_rng(0).uniform(lo, hi, (30, robot.n_joints))
    beta = ParameterLayout.for_robot(robot).nominal(robot)[: ParameterLayout.for_robot(robot).n_kin]
    poses = tool_poses(robot, beta, q, None, np.zeros(len(q), dtype=int))
    model = pin.buildModelFromXML(text)
    data = model.createData()
    err = 0.0
    for k, qk in enumerate(q):
        pin.framesForwardKinematics(model, data, qk)
        T = data.oMf[model.getFrameId(tip)].homogeneous
        err = max(err, np.abs(T0[:3, :3] @ poses.p[k] + T0[:3, 3] - T[:3, 3]).max(),
                  np.abs(T0[:3, :3] @ poses.R[k] - T[:3, :3]).max())
    return err


def test_an_unnormalized_prismatic_axis_imports_exactly(tmp_path, capsys):
    """URDF axes are directions (urdfdom, KDL, pinocchio and MuJoCo normalize them); yourdfpy's check did not
    for a prismatic joint, so a valid file was refused with "FK differs by 2.19 m"."""
    text = _urdf([
        _joint("j1", "revolute", "base", "l1", "0.1 0.2 0.3", "0.3 0.2 0.1", axis="0 0 2"),
        _joint("j2", "prismatic", "l1", "l2", "0.1 0 0.2", "0.5 0 0", axis="0 3 4", limits=(-0.1, 0.5)),
        _joint("j3", "revolute", "l2", "l3", "0 0.1 0.2", axis="1 1 0"),
        _joint("j4", "prismatic", "l3", "l4", "0.2 0 0", "0 0.4 0", axis="0 0 -7", limits=(-0.1, 0.2)),
        _joint("tip_joint", "fixed", "l4", "tip", "0.1 0 0", "0.1 0.2 0.3"),
    ], ["base", "l1", "l2", "l3", "l4", "tip"])
    assert _import(tmp_path, text, tip="tip") == 0
    capsys.readouterr()
    assert _imported_fk_error(tmp_path, text, "tip") < TOL


def test_bad_axis_origin_and_limit_values_name_the_joint(tmp_path, capsys):
    """Once an internal error (a 2-vector axis, a NaN origin), a "zero axis" (NaN) or a message naming the
    output file's joint[1] (infinite or implausible limits)."""
    cases = [
        ('<axis xyz="0 1 0"/>', '<axis xyz="0 1"/>', "axis"),
        ('<axis xyz="0 1 0"/>', '<axis xyz="nan 1 0"/>', "axis"),
        ('xyz="0 0 0.2"', 'xyz="0 nan 0.2"', "origin"),
        ('lower="-3.0" upper="3.0"', 'lower="-inf" upper="3.0"', "limit"),
        ('lower="-3.0" upper="3.0"', 'lower="-3.0" upper="1e7"', "limit"),
    ]
    for old, new, what in cases:
        text = _urdf(ARM, ARM_LINKS)
        j2 = text.index('<joint name="j2"')
        text = text[:j2] + text[j2:].replace(old, new, 1)
        assert _import(tmp_path, text) == 2, new
        _one_line_error(capsys, "r.urdf", "'j2'", what)


# ---------------------------------------------------------------- export

def _exported(tmp_path, robot, result_name="result.json"):
    """Write robot.toml and a result.json with every parameter slightly off nominal; export URDF and MJCF."""
    layout = ParameterLayout.for_robot(robot)
    beta = layout.nominal(robot) + np.random.default_rng(0).normal(0, 1e-3, layout.n)
    beta[[k for k, n in enumerate(layout.names) if n.startswith("C")]] = 2e-4
    (tmp_path / "robot.toml").write_text(robot_to_toml(robot))
    (tmp_path / result_name).write_text(json.dumps({"format": "fkcal.result/1", "params": dict(
        zip(layout.names, beta.tolist(), strict=True)), "free": list(layout.names),
        "T_cmm_base": transform_from_ct(beta[layout.ct], robot.measurement.euler).tolist()}))
    for fmt, out in (("urdf", "c.urdf"), ("mjcf", "c.xml")):
        assert main(["export", str(tmp_path / result_name), "--robot", str(tmp_path / "robot.toml"),
                     "--format", fmt, "--out", str(tmp_path / out)]) == 0
    return beta[layout.kinematic]


def _robot(name="arm", tools=("tcp",)):
    return robot_from_dict({"name": name, "joint": [
        {"kind": "revolute", "d": 0.3, "theta": 0.1, "a": 0.05, "alpha": -1.5, "limits": [-3, 3]},
        {"kind": "revolute", "d": 0.0, "theta": -0.2, "a": 0.4, "alpha": 0.0, "limits": [-2, 2], "compliance": True,
         "C": 1e-4},
        {"kind": "prismatic", "d": 0.1, "theta": 0.3, "a": 0.0, "alpha": 1.6, "limits": [-0.1, 0.2], "b": 0.01,
         "beta": 0.02}],
        "tool": [{"name": t, "xyz": [0.01 * k, 0.02, 0.1], "rpy": [0.1 * k, 1.5707963267948966, 0]}
                 for k, t in enumerate(tools)]})


def test_exported_comments_keep_the_xml_well_formed(tmp_path, capsys):
    """'--' is not allowed inside an XML comment: a result path or robot name with it made both files
    malformed XML (lxml, ElementTree and yourdfpy's strict parse refused them)."""
    _exported(tmp_path, _robot(name="arm--v2"), "result--v2.json")
    capsys.readouterr()
    for out in ("c.urdf", "c.xml"):
        ET.parse(tmp_path / out)
        assert "result--v2.json" in (tmp_path / out).read_text().replace("- -", "--")


def test_tool_links_and_sites_have_unique_names(tmp_path, capsys):
    """A tool named 'flange' became 'tool_flange', the name of the next tool: two URDF links of one name and an
    MJCF that did not compile (internal error)."""
    from calib.urdf_export import link_names

    robot = _robot(tools=("tool_flange", "flange", "smr a", "smr_a", "base"))
    beta_kin = _exported(tmp_path, robot)
    capsys.readouterr()
    names = link_names(robot)
    assert len(set(names.values())) == len(robot.tools)
    links = [el.get("name") for el in ET.parse(tmp_path / "c.urdf").getroot().iter("link")]
    assert len(links) == len(set(links))
    m = mujoco.MjModel.from_xml_path(str(tmp_path / "c.xml"))
    data = mujoco.MjData(m)
    lo, hi = robot.joint_limits.T
    q = np.random.default_rng(1).uniform(lo, hi, (20, robot.n_joints))
    for k, tool in enumerate(robot.tools):
        ref = tool_poses(robot, beta_kin, q, None, np.full(len(q), k))
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, names[tool.name])
        for n, qn in enumerate(q):
            data.qpos[:] = qn
            mujoco.mj_kinematics(m, data)
            assert np.abs(data.site_xpos[sid] - ref.p[n]).max() < 1e-9
            assert np.abs(data.site_xmat[sid].reshape(3, 3) - ref.R[n]).max() < 1e-9


def test_a_negative_identified_compliance_is_refused_by_every_format(tmp_path, capsys):
    """A result with C2 < 0 was exported to MJCF without a spring for joint 2 (a rigid joint, exit 0), while
    toml refused it naming the output's joint[1].C."""
    robot = _robot()
    _exported(tmp_path, robot)
    doc = json.loads((tmp_path / "result.json").read_text())
    doc["params"]["C2"] = -1e-5
    (tmp_path / "neg.json").write_text(json.dumps(doc))
    capsys.readouterr()
    for fmt in ("toml", "urdf", "mjcf"):
        assert main(["export", str(tmp_path / "neg.json"), "--robot", str(tmp_path / "robot.toml"),
                     "--format", fmt, "--out", str(tmp_path / f"neg.{fmt}")]) == 2
        _one_line_error(capsys, "neg.json", "C2", "-1e-05")
        assert not (tmp_path / f"neg.{fmt}").exists()


def test_a_newline_in_a_urdf_name_keeps_the_robot_file_readable(tmp_path, capsys):
    """Joint names go into robot.toml's header comment: a name with a newline (&#10;) broke
    the comment and the command died with an internal TOMLDecodeError, exit 1."""
    arm = [ARM[0].replace('name="j1"', 'name="j1&#10;name = 1"'), *ARM[1:]]
    assert _import(tmp_path, _urdf(arm, ARM_LINKS)) == 0, capsys.readouterr().err
    text = (tmp_path / "r.toml").read_text()
    assert "j1\\x0aname = 1" in text
    assert load_robot(tmp_path / "r.toml").n_joints == 3


def test_import_messages_name_the_option_and_the_expected_input(tmp_path, capsys):
    (tmp_path / "r.urdf").write_text(_urdf(ARM, ARM_LINKS))
    argv = ["import-urdf", str(tmp_path / "r.urdf"), "--base", "base", "--out", str(tmp_path / "r.toml")]
    assert main([*argv, "--tip", "nolink"]) == 2
    _one_line_error(capsys, "--tip 'nolink' is not a link of this URDF")
    assert main([*argv, "--tip", "l3", "--tool", "x=nolink"]) == 2
    _one_line_error(capsys, "--tool x=nolink: 'nolink' is not a link of this URDF")
    (tmp_path / "noname.urdf").write_text(_urdf(ARM, ARM_LINKS).replace(' name="audit"', ""))
    assert main(["import-urdf", str(tmp_path / "noname.urdf"), "--base", "base", "--tip", "l3",
                 "--out", str(tmp_path / "r.toml")]) == 2
    _one_line_error(capsys, "noname.urdf: the root element <robot> has no name attribute")
    assert main(["import-urdf", str(tmp_path), "--base", "base", "--tip", "l3", "--out", str(tmp_path / "r.toml")]) == 2
    _one_line_error(capsys, f"urdf {tmp_path}: a folder; expected a file")
    still = [*ARM[:2], _joint("j3", "revolute", "l2", "l3", "0.3 0 0.2", axis="0 1 0", limits=(0, 0))]
    assert _import(tmp_path, _urdf(still, ARM_LINKS)) == 2
    _one_line_error(capsys, "joint 'j3': lower limit 0.0 must be below upper 0.0 (a placeholder? give the joint's "
                            "travel in the URDF's <limit>, or make it continuous)")


def test_a_stray_mimic_on_a_fixed_joint_is_ignored(tmp_path, capsys):
    """A fixed joint cannot follow another (talos_left_arm.urdf has one): it was refused as
    "mimics another"."""
    arm = [*ARM, _joint("f", "fixed", "l3", "tip", "0.1 0 0", extra='<mimic joint="j1"/>')]
    assert _import(tmp_path, _urdf(arm, [*ARM_LINKS, "tip"]), tip="tip") == 0, capsys.readouterr().err


def test_the_flange_x_axis_points_at_an_off_axis_tip_so_its_radius_can_be_calibrated(tmp_path, capsys):
    """Frame h's x axis is free in DH. Taken along the tip link's x, a tip off the last axis
    came out along flange y (the TwoDofs URDF: xyz = [0, 0.122, 0]): a_h then moves it
    tangentially and no parameter moves it radially, so a 1 mm radial error of the real
    robot left ~1 mm residuals. Pointed at the tip, a_h carries the radius."""
    from conftest import urdf_measurements

    from calib.identify import CalibrationOptions, calibrate
    from calib.urdf_import import import_urdf

    arm = [*ARM, _joint("ee", "fixed", "l3", "tip", "0 0 0.15")]
    (tmp_path / "r.urdf").write_text(_urdf(arm, [*ARM_LINKS, "tip"]))
    imp = import_urdf(tmp_path / "r.urdf", "base", "tip")
    xyz = imp.robot.tools[0].T_flange_tool[:3, 3]
    assert abs(xyz[0] - 0.15) < 1e-12 and abs(xyz[1]) < 1e-12, xyz
    # The real robot: the tip 1 mm further from joint 3's axis.
    (tmp_path / "true.urdf").write_text(_urdf([*ARM, _joint("ee", "fixed", "l3", "tip", "0 0 0.151")],
                                              [*ARM_LINKS, "tip"]))
    sigma = 2e-5
    data = urdf_measurements(tmp_path / "true.urdf", "base", "tip", imp.joint_names, 60, sigma)
    result = calibrate(imp.robot, data, CalibrationOptions(fix="auto"))
    assert result.converged
    rms = result.residuals["calibration"]["position_rms_m"] / np.sqrt(3)  # per coordinate
    assert rms < 1.3 * sigma, rms


def test_mjcf_tools_a_hair_off_the_flange_keep_their_pose(tmp_path):
    """MuJoCo's compiler takes a site within ~1e-6 m / ~2e-5 rad of its body frame as the body
    frame (site_sameframe) and drops the offset: a tool at rpy = [1e-6, 0, 0] came out 1e-6 rad
    off, one at xyz = [5e-7, 0, 0] 5e-7 m off (the 1e-9 contract)."""
    from dataclasses import replace

    from conftest import random_robot

    from calib.mjcf_export import robot_to_mjcf
    from calib.robot import Tool, transform_from_xyz_rpy

    robot = random_robot(np.random.default_rng(2), "RRRR", n_tools=1)
    tools = (Tool("rot", transform_from_xyz_rpy([0.0, 0.0, 0.0], [1e-6, 0.0, 0.0])),
             Tool("pos", transform_from_xyz_rpy([5e-7, 0.0, 0.0], [0.0, 0.0, 0.0])),
             Tool("both", transform_from_xyz_rpy([0.0, 3e-7, 0.0], [0.0, 4e-6, 0.0])),
             Tool("far", transform_from_xyz_rpy([0.05, 0.0, 0.1], [0.3, 0.0, 0.0])))
    robot = replace(robot, tools=tools)
    m = mujoco.MjModel.from_xml_string(robot_to_mjcf(robot))
    data = mujoco.MjData(m)
    layout = ParameterLayout.for_robot(robot)
    q = np.random.default_rng(0).uniform(-1, 1, (10, 4))
    for k, tool in enumerate(tools):
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, tool.name)
        ref = tool_poses(robot, layout.nominal(robot)[layout.kinematic], q, None, np.full(10, k))
        for n, qn in enumerate(q):
            data.qpos[:] = qn
            mujoco.mj_kinematics(m, data)
            assert np.abs(data.site_xpos[sid] - ref.p[n]).max() < TOL, tool.name
            assert np.abs(data.site_xmat[sid].reshape(3, 3) - ref.R[n]).max() < TOL, tool.name


def test_a_tool_on_the_last_axis_is_named_a_symmetry_not_a_lack_of_poses(tmp_path, capsys):
    """UR tool0 lies on the last axis: {d5, alpha5}, {theta5, a5}-like groups were "practical
    non-identifiability; spread the poses", although any poses leave them (structural_fixed)."""
    from conftest import urdf_measurements
    from test_urdf import UR10E

    from calib.data import measurements_to_csv

    (tmp_path / "ur.urdf").write_text(UR10E)
    assert main(["import-urdf", str(tmp_path / "ur.urdf"), "--base", "base_link", "--tip", "tool0",
                 "--out", str(tmp_path / "r.toml")]) == 0
    robot = load_robot(tmp_path / "r.toml")
    from calib.urdf_import import import_urdf

    names = import_urdf(tmp_path / "ur.urdf", "base_link", "tool0").joint_names
    data = urdf_measurements(tmp_path / "ur.urdf", "base_link", "tool0", names, 60, 2e-5)
    (tmp_path / "d.csv").write_text(measurements_to_csv(data, robot))
    capsys.readouterr()
    assert main(["identifiability", "--robot", str(tmp_path / "r.toml"), "--data", str(tmp_path / "d.csv"),
                 "--json", str(tmp_path / "id.json")]) == 0
    doc = json.loads((tmp_path / "id.json").read_text())
    causes = [g["cause"] for g in doc["dependent"] if set(g["fixed"]) <= set(doc["structural_fixed"])]
    assert causes and not [c for c in causes if "spread the poses" in c], doc["dependent"]
    assert any("a symmetry of the nominal geometry" in c for c in causes), causes


def test_a_joint_to_an_undeclared_link_is_refused(tmp_path, capsys):
    """A child link with no <link> element passed the import's parse and failed in yourdfpy's scene
    graph at the FK check: an internal error (exit 1)."""
    text = _urdf([*ARM, _joint("cam_joint", "fixed", "l1", "camera")], ARM_LINKS)
    assert _import(tmp_path, text) == 2
    _one_line_error(capsys, "joint 'cam_joint': its child link 'camera' has no <link name='camera'> element")


def test_a_link_declared_twice_is_refused(tmp_path, capsys):
    """urdfdom and pinocchio refuse a file with two <link name="l2">; the import took it (the import audit)."""
    assert _import(tmp_path, _urdf(ARM, [*ARM_LINKS, "l2"])) == 2
    _one_line_error(capsys, "link 'l2' is declared twice; link names must be unique")


@pytest.mark.parametrize("attr", ['xyz="inf 0 0.2" rpy="0 0 0"', 'xyz="0 0 0.2" rpy="nan 0 0"'])
def test_a_non_finite_origin_is_one_line(tmp_path, capsys, attr):
    """An <origin> with inf was refused after yourdfpy had printed four numpy RuntimeWarnings (the import audit)."""
    text = _urdf(ARM, ARM_LINKS).replace('<origin xyz="0 0 0.2" rpy="0 0 0"/>', f"<origin {attr}/>", 1)
    assert _import(tmp_path, text) == 2
    _one_line_error(capsys, "must be finite numbers, got")


@pytest.mark.parametrize("tilt", ["9e-10", "5e-10"])
def test_parallel_axes_a_fraction_of_a_nanoradian_apart_import(tmp_path, capsys, tilt):
    """j2 and j3 (parallel y axes) with j3's origin rolled by 9e-10 rad: a pair within PARALLEL_TOL is taken
    as parallel and its tilt dropped, but the FK check did not allow for it (1.8e-9 rad against 1e-9), so no
    --parallel-tol imported it (the import audit, on example-robot-data's UR5)."""
    arm = [*ARM[:2], _joint("j3", "revolute", "l2", "l3", "0.3 0 0.2", rpy=f"0 0 {tilt}", axis="0 1 0")]
    assert _import(tmp_path, _urdf(arm, ARM_LINKS)) == 0, capsys.readouterr().err


def test_an_axis_without_xyz_is_refused(tmp_path, capsys):
    """<axis/> was imported as yourdfpy's 1 0 0; urdfdom (ROS, pinocchio) reads a zero axis."""
    text = _urdf(ARM, ARM_LINKS).replace('<axis xyz="0 1 0"/>', "<axis/>", 1)
    assert _import(tmp_path, text) == 2
    _one_line_error(capsys, "joint 'j2': <axis> has no xyz; urdfdom (ROS, pinocchio) reads it as a zero axis")


def test_limits_in_degrees_name_the_urdf_joint(tmp_path, capsys):
    """They were reported as the output robot.toml's joint[0].limits."""
    text = _urdf(ARM, ARM_LINKS).replace('lower="-3.0" upper="3.0"', 'lower="-20" upper="20"', 1)
    assert _import(tmp_path, text) == 2
    err = _one_line_error(capsys, "r.urdf: joint 'j1': <limit lower upper> -20, 20 reaches beyond +-4 pi rad")
    assert "r.toml" not in err
