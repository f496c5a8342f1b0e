"""``fkcal export --format urdf --template``: the calibration written into the URDF it was imported from.

The reference is pinocchio's FK of the written file at the template's own link names, against
fkcal's calibrated model placed by the import's fixed base transform.
"""

from __future__ import annotations

import json
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from test_urdf import ODD, TOL, UR10E, _joint, _urdf, pinocchio_fk, random_joints

from calib.data import Measurements, measurements_to_csv
from calib.kinematics import tool_poses
from calib.parameters import ParameterLayout, transform_from_ct
from calib.robot import load_robot
from calib.urdf_import import import_urdf
from fkcal.cli import main

# UR10e with what a ROS description has besides the chain: a namespace, a mesh, a comment, a camera on the wrist.
UR_ROS = UR10E.replace(
    '<robot name="ur10e">',
    '<robot name="ur10e" xmlns:xacro="http://www.ros.org/wiki/xacro"><xacro:property name="r" value="1"/>',
).replace(
    '<link name="wrist_3_link"/>',
    '<link name="wrist_3_link"><visual><geometry><mesh filename="package://ur/wrist3.dae"/></geometry></visual>'
    '</link><!-- wrist mesh -->',
).replace(
    "</robot>",
    '<link name="camera"/><joint name="cam_mount" type="fixed"><parent link="wrist_3_link"/>'
    '<child link="camera"/><origin xyz="0.05 0 0.02" rpy="0 0.3 0"/></joint></robot>',
)


def homogeneous(poses):
    """(N, 4, 4) of a ToolPoses."""
    T = np.tile(np.eye(4), (len(poses.p), 1, 1))
    T[:, :3, :3], T[:, :3, 3] = poses.R, poses.p
    return T


def calibrate_synthetic(d, robot_file, seed=1):
    """A result.json of P data made from a perturbed truth of ``robot_file`` (1 um noise)."""
    robot = load_robot(robot_file)
    layout = ParameterLayout.for_robot(robot)
    rng = np.random.default_rng(seed)
    beta = layout.nominal(robot)
    for k, kind in enumerate(layout.kinds):
        beta[k] += {"length": rng.normal(0, 1e-3), "angle": rng.normal(0, np.deg2rad(0.3))}.get(kind, 0.0)
    n = 40 * robot.n_joints
    q = random_joints(robot, n, seed)
    tool = np.arange(n) % len(robot.tools)
    T = transform_from_ct(np.array([1.5, -0.4, 0.2, 0.3, -0.2, 0.1]), "ZYX")
    p = tool_poses(robot, beta[layout.kinematic], q, None, tool).p @ T[:3, :3].T + T[:3, 3]
    data = Measurements(q, None, tool, p + rng.normal(0, 1e-6, (n, 3)), np.zeros((n, 0, 3)))
    (d / "cal.csv").write_text(measurements_to_csv(data, robot))
    assert main(["calibrate", "--robot", str(robot_file), "--data", str(d / "cal.csv"), "--params", "ct+dh",
                 "--out", str(d / "result.json")]) == 0


def calibrated_fk(d, robot_file, q):
    """T_frame0_tool of every tool of the calibrated model, shape (N, n_tools, 4, 4)."""
    robot = load_robot(robot_file)
    layout = ParameterLayout.for_robot(robot)
    params = json.loads((d / "result.json").read_text())["params"]
    beta = np.array([params[n] for n in layout.names])[layout.kinematic]
    return np.stack([homogeneous(tool_poses(robot, beta, q, None, np.full(len(q), t)))
                     for t in range(len(robot.tools))], axis=1)


def pinocchio_links(urdf_text, links, q, base):
    """pinocchio's T_base_link, its continuous joints given (cos, sin)."""
    import pinocchio as pin

    model = pin.buildModelFromXML(urdf_text)
    pairs = [k for k in range(q.shape[1]) if model.joints[k + 1].nq == 2]
    q_pin = np.concatenate([np.column_stack([np.cos(q[:, k]), np.sin(q[:, k])]) if k in pairs else q[:, [k]]
                            for k in range(q.shape[1])], axis=1)
    return pinocchio_fk(urdf_text, links, q_pin, base=base)


def assert_same_fk(got, want):
    assert np.abs(got[..., :3, 3] - want[..., :3, 3]).max() < TOL
    assert np.abs(got[..., :3, :3] - want[..., :3, :3]).max() < TOL


def export(d, template, base, tip, out="cal.urdf", robot="robot.toml"):
    return main(["export", str(d / "result.json"), "--robot", str(d / robot), "--format", "urdf",
                 "--template", str(template), "--base", base, "--tip", tip, "--out", str(d / out)])


@pytest.fixture(scope="module")
def ur(tmp_path_factory):
    d = tmp_path_factory.mktemp("template_ur")
    (d / "ur.urdf").write_text(UR_ROS)
    assert main(["import-urdf", str(d / "ur.urdf"), "--base", "base_link", "--tip", "tool0", "--tool", "tool0=tool0",
                 "--tool", "cam=camera", "--extended", "--out", str(d / "robot.toml")]) == 0
    calibrate_synthetic(d, d / "robot.toml")
    return d


def test_the_template_keeps_its_names_and_parts_and_its_links_follow_the_calibration(ur, capsys):
    capsys.readouterr()
    assert export(ur, ur / "ur.urdf", "base_link", "tool0") == 0
    err = capsys.readouterr().err
    text = (ur / "cal.urdf").read_text()
    q = random_joints(load_robot(ur / "robot.toml"), 40, 7)
    T0 = import_urdf(ur / "ur.urdf", "base_link", "tool0").T_base_frame0
    want = T0 @ calibrated_fk(ur, ur / "robot.toml", q)
    assert_same_fk(pinocchio_fk(text, ["tool0", "camera"], q, base="base_link"), want)
    before = pinocchio_fk(UR_ROS, ["tool0", "camera"], q, base="base_link")
    assert np.abs(before[..., :3, 3] - want[..., :3, 3]).max() > 1e-3  # the calibration moved the tool by mm
    # Every link and joint of the template, by name, with its mesh and comment; axes and limits untouched.
    old, new = ET.fromstring(UR_ROS), ET.fromstring(text)
    assert [el.get("name") for el in old.iter("link")] == [el.get("name") for el in new.iter("link")]
    assert [el.get("name") for el in old.iter("joint")] == [el.get("name") for el in new.iter("joint")]
    assert 'filename="package://ur/wrist3.dae"' in text and "<!-- wrist mesh -->" in text
    assert 'xmlns:xacro="http://www.ros.org/wiki/xacro"' in text and "ns0" not in text
    for a, b in zip(old.iter("joint"), new.iter("joint"), strict=True):
        for tag in ("axis", "limit", "parent", "child"):
            assert (a.find(tag) is None) == (b.find(tag) is None)
            if a.find(tag) is not None:
                assert a.find(tag).attrib == b.find(tag).attrib, (a.get("name"), tag)
    changed = {a.get("name") for a, b in zip(old.iter("joint"), new.iter("joint"), strict=True)
               if a.find("origin").attrib != b.find("origin").attrib}
    # Joint 1 sits on the fixed base; joints 2..6 carry A_1..A_5; the wrist's children carry A_6.
    assert changed == {"shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint",
                       "wrist_3-flange", "cam_mount"}
    assert "Calibrated by fkcal from" in text and "note:" not in err
    # Imported again, the written file is the calibrated robot (the import's own FK check passed).
    again = import_urdf(ur / "cal.urdf", "base_link", "tool0", {"tool0": "tool0", "cam": "camera"})
    np.testing.assert_allclose(again.T_base_frame0, T0, atol=1e-12)
    beta = ParameterLayout.for_robot(again.robot).nominal_kinematic(again.robot)
    got = np.stack([homogeneous(tool_poses(again.robot, beta, q, None, np.full(len(q), t))) for t in range(2)], axis=1)
    assert_same_fk(T0 @ got, want)


def test_the_header_gives_the_device_pose_of_the_template_s_base_link(ur):
    """The header's T_cmm_base is DH frame 0's; a user placing the template's base link there was off by
    its fixed base transform (the audit's iiwa on 'world': 0.22 m). A second line gives the base link's."""
    assert export(ur, ur / "ur.urdf", "base_link", "tool0", out="pose.urdf") == 0
    text = (ur / "pose.urdf").read_text()
    line = next(ln for ln in text.splitlines() if "T_cmm_link['base_link'] = " in ln)
    T_cmm_link = np.array(json.loads(line.split("T_cmm_link['base_link'] = ")[1].removesuffix(" -->").strip()))
    T_cmm_base = np.array(json.loads((ur / "result.json").read_text())["T_cmm_base"])
    q = random_joints(load_robot(ur / "robot.toml"), 10, 8)
    in_device = T_cmm_link @ pinocchio_fk(text, ["tool0"], q, base="base_link")
    assert_same_fk(in_device, T_cmm_base @ calibrated_fk(ur, ur / "robot.toml", q)[:, :1])
    assert text.count("T_cmm_link['base_link'] = ") == 1


def test_a_tool_on_the_last_joint_s_link_or_outside_the_template_is_added_as_a_link(tmp_path, capsys):
    (tmp_path / "odd.urdf").write_text(ODD)
    assert main(["import-urdf", str(tmp_path / "odd.urdf"), "--base", "world", "--tip", "l6", "--tool", "l6=l6",
                 "--tool", "pen=pen", "--out", str(tmp_path / "robot.toml")]) == 0
    robot_text = (tmp_path / "robot.toml").read_text()  # and an SMR the URDF does not have
    (tmp_path / "robot.toml").write_text(robot_text + '\n[[tool]]\nname = "smr"\nxyz = [0.01, 0.02, 0.03]\n')
    calibrate_synthetic(tmp_path, tmp_path / "robot.toml", seed=3)
    capsys.readouterr()
    assert export(tmp_path, tmp_path / "odd.urdf", "world", "l6") == 0
    err = capsys.readouterr().err
    assert "note: tool 'l6' is 'l6', the link of the last joint, whose frame stays on the joint axis: added as " \
           "link 'l6_calibrated' (fixed on 'l6')" in err
    assert "note: tool 'smr' is no link of the template: added as link 'smr' (fixed on 'l6')" in err
    text = (tmp_path / "cal.urdf").read_text()
    q = random_joints(load_robot(tmp_path / "robot.toml"), 40, 8)
    T0 = import_urdf(tmp_path / "odd.urdf", "world", "l6").T_base_frame0
    want = T0 @ calibrated_fk(tmp_path, tmp_path / "robot.toml", q)
    assert_same_fk(pinocchio_links(text, ["l6_calibrated", "pen", "smr"], q, "world"), want)


def test_a_nominal_from_an_earlier_calibration_is_noted_and_exported_exactly(ur, tmp_path, capsys):
    """Calibrating again from the exported robot.toml: the template's DH is not that nominal."""
    assert main(["export", str(ur / "result.json"), "--robot", str(ur / "robot.toml"),
                 "--out", str(tmp_path / "robot.toml")]) == 0
    calibrate_synthetic(tmp_path, tmp_path / "robot.toml", seed=4)
    capsys.readouterr()
    assert export(tmp_path, ur / "ur.urdf", "base_link", "tool0") == 0
    assert re.search(r"note: the robot file's nominal is not the template's DH \(largest difference: \w+ = ", 
                     capsys.readouterr().err)
    q = random_joints(load_robot(tmp_path / "robot.toml"), 40, 9)
    T0 = import_urdf(ur / "ur.urdf", "base_link", "tool0").T_base_frame0
    want = T0 @ calibrated_fk(tmp_path, tmp_path / "robot.toml", q)
    assert_same_fk(pinocchio_fk((tmp_path / "cal.urdf").read_text(), ["tool0", "camera"], q, base="base_link"), want)


@pytest.mark.parametrize(("args", "message"), [
    (["--format", "toml", "--template", "{d}/ur.urdf", "--base", "base_link", "--tip", "tool0"],
     "--template: a template is written with --format urdf or mjcf, not toml"),
    (["--format", "urdf", "--base", "base_link"], "--base: only with --template (the URDF or MJCF to write the "
                                                  "calibration into)"),
    (["--format", "urdf", "--parallel-tol", "1e-6"], "--parallel-tol: only with --template (the URDF or MJCF to "
                                                     "write the calibration into)"),
    (["--format", "urdf", "--template", "{d}/ur.urdf", "--base", "base_link"],
     "--template: needs --base and --tip, the chain's links as given to fkcal import-urdf"),
    (["--format", "urdf", "--template", "{d}/missing.urdf", "--base", "base_link", "--tip", "tool0"],
     "--template {d}/missing.urdf: no such file"),
    (["--format", "urdf", "--template", "{d}/ur.urdf", "--base", "base_link", "--tip", "flange"],
     "{d}/ur.urdf: the last link (joint wrist_3_joint) puts the flange 0 m / 3.14 rad from the robot file's: "
     "--template must be the URDF the robot file was imported from (fkcal import-urdf), with the same --base and "
     "--tip"),
    (["--format", "urdf", "--template", "{d}/ur.urdf", "--base", "shoulder_link", "--tip", "tool0"],
     "{d}/ur.urdf: the chain 'shoulder_link' -> 'tool0' has 5 moving joints (shoulder_lift_joint, elbow_joint, "
     "wrist_1_joint, wrist_2_joint, wrist_3_joint); the robot file has 6"),
    (["--format", "urdf", "--template", "{d}/ur.urdf", "--base", "base_link", "--tip", "tool0", "--parallel-tol",
      "0.5"], "--parallel-tol: expected the sine of a small angle, at most 0.1, got 0.5"),
])
def test_template_mistakes_are_one_line_and_exit_2(ur, capsys, args, message):
    capsys.readouterr()
    argv = ["export", str(ur / "result.json"), "--robot", str(ur / "robot.toml"), "--out", str(ur / "bad.urdf")]
    assert main(argv + [a.format(d=ur) for a in args]) == 2
    err = capsys.readouterr().err
    assert message.format(d=ur) in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (ur / "bad.urdf").exists()


def test_the_template_is_an_input_and_is_never_replaced(ur, capsys):
    before = (ur / "ur.urdf").read_text()
    assert export(ur, ur / "ur.urdf", "base_link", "tool0", out="ur.urdf") == 2
    assert "is the input" in capsys.readouterr().err
    assert (ur / "ur.urdf").read_text() == before


@pytest.mark.parametrize("mesh", ["meshes/wrist3.stl", "file://{d}/meshes/wrist3.stl"])
def test_a_mesh_the_template_names_is_an_input_too(ur, tmp_path, capsys, mesh):
    """--out onto a mesh of the template replaced the mesh with the URDF (exit 0)."""
    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "wrist3.stl").write_bytes(b"solid x\nendsolid x\n")
    text = (ur / "ur.urdf").read_text().replace("package://ur/wrist3.dae", mesh.format(d=tmp_path))
    (tmp_path / "ur.urdf").write_text(text)
    for name in ("result.json", "robot.toml"):
        (tmp_path / name).write_text((ur / name).read_text())
    assert export(tmp_path, tmp_path / "ur.urdf", "base_link", "tool0", out="meshes/wrist3.stl") == 2
    assert "is the input" in capsys.readouterr().err
    assert (tmp_path / "meshes" / "wrist3.stl").read_bytes() == b"solid x\nendsolid x\n"
    assert export(tmp_path, tmp_path / "ur.urdf", "base_link", "tool0", out="cal.urdf") == 0


def test_written_elsewhere_a_relative_mesh_path_still_names_the_mesh(ur, tmp_path, capsys):
    (tmp_path / "model" / "meshes").mkdir(parents=True)
    (tmp_path / "model" / "meshes" / "wrist3.stl").write_bytes(b"solid x\nendsolid x\n")
    (tmp_path / "model" / "meshes" / "t.png").write_bytes(b"png")
    text = (ur / "ur.urdf").read_text().replace("package://ur/wrist3.dae", "meshes/wrist3.stl").replace(
        "</robot>", '<material name="m"><texture filename="meshes/t.png"/></material></robot>')
    (tmp_path / "model" / "ur.urdf").write_text(text)
    for name in ("result.json", "robot.toml"):
        (tmp_path / name).write_text((ur / name).read_text())
    assert export(tmp_path, tmp_path / "model" / "ur.urdf", "base_link", "tool0", out="out/cal.urdf") == 0
    written = ET.parse(tmp_path / "out" / "cal.urdf").getroot()
    names = [m.get("filename") for m in written.iter("mesh")]
    assert names == ["../model/meshes/wrist3.stl"]
    assert (tmp_path / "out" / names[0]).is_file()
    assert [t.get("filename") for t in written.iter("texture")] == ["../model/meshes/t.png"]
    # A texture is an input too (--out onto it replaced the PNG with the URDF).
    assert export(tmp_path, tmp_path / "model" / "ur.urdf", "base_link", "tool0", out="model/meshes/t.png") == 2
    assert (tmp_path / "model" / "meshes" / "t.png").read_bytes() == b"png"
    assert export(tmp_path, tmp_path / "model" / "ur.urdf", "base_link", "tool0", out="model/beside.urdf") == 0
    assert [m.get("filename") for m in ET.parse(tmp_path / "model" / "beside.urdf").getroot().iter("mesh")] == \
        ["meshes/wrist3.stl"]


def _two_arms():
    """Two identical 3R arms on one torso, each with a tool link two fixed joints down."""
    joints = []
    for side, y in (("l", 0.2), ("r", -0.2)):
        joints += [
            _joint(f"{side}_j1", "revolute", "torso", f"{side}_1", f"0 {y} 0.5"),
            _joint(f"{side}_j2", "revolute", f"{side}_1", f"{side}_2", "0.1 0 0.2", "1.5707963267948966 0 0"),
            _joint(f"{side}_j3", "revolute", f"{side}_2", f"{side}_3", "0.4 0 0"),
            _joint(f"{side}_palm_j", "fixed", f"{side}_3", f"{side}_palm", "0.1 0 0"),
            _joint(f"{side}_tool_j", "fixed", f"{side}_palm", f"{side}_tool", "0.05 0 0.01"),  # 1 cm along the axis
        ]
    return _urdf("twins", joints)


@pytest.fixture(scope="module")
def twins(tmp_path_factory):
    d = tmp_path_factory.mktemp("template_twins")
    (d / "twins.urdf").write_text('<?xml version="1.0"?>\n<!-- licence: keep me -->\n<!-- line two -->\n'
                                  + _two_arms().split("?>", 1)[1])
    assert main(["import-urdf", str(d / "twins.urdf"), "--base", "torso", "--tip", "l_palm", "--tool",
                 "tool=l_tool", "--out", str(d / "robot.toml")]) == 0
    calibrate_synthetic(d, d / "robot.toml", seed=5)
    return d


def test_the_import_records_the_urdf_names_the_template_is_checked_against(twins, capsys):
    """The twins' arms have the same DH: the left arm's calibration written into the right arm
    (another --tip) was accepted, and a --tip further down the flange side moved the gripper
    by its offset (the template audit). The import now records each joint's and tool's URDF name."""
    text = (twins / "robot.toml").read_text()
    assert 'urdf_joint = "l_j1"' in text and 'urdf_link = "l_tool"' in text
    robot = load_robot(twins / "robot.toml")
    assert [j.urdf_joint for j in robot.joints] == ["l_j1", "l_j2", "l_j3"] and robot.tools[0].urdf_link == "l_tool"
    capsys.readouterr()
    assert export(twins, twins / "twins.urdf", "torso", "r_palm") == 2
    assert ("twins.urdf: joint 1 of the chain 'torso' -> 'r_palm' is 'r_j1'; the robot file's joint 1 was imported "
            "from 'l_j1' (urdf_joint): --base and --tip must be the import's") in capsys.readouterr().err
    # The flange placed from another tip, 1 cm along the last axis: d3 within what a calibration
    # might move, but the tool's link is not where the robot file has it.
    assert export(twins, twins / "twins.urdf", "torso", "l_tool") == 2
    assert ("twins.urdf: tool 'tool' is link 'l_tool' (urdf_link), 10 mm / 0 rad from where the robot file puts it on "
            "the chain 'torso' -> 'l_tool': --tip must be the import's") in capsys.readouterr().err
    assert export(twins, twins / "twins.urdf", "torso", "l_palm") == 0
    out = (twins / "cal.urdf").read_text()
    assert out.startswith('<?xml version="1.0" encoding="UTF-8"?>\n<!-- licence: keep me -->\n<!-- line two -->\n<robot')


def test_an_added_tool_link_takes_no_joint_name_of_the_template(tmp_path, capsys):
    """A tool 'smr' the template lacks became link 'smr' on joint 'smr_joint', which the template
    already had for another link: urdfdom and import-urdf refuse a joint name used twice."""
    text = ODD.replace("</robot>", '<link name="other"/><joint name="smr_joint" type="fixed"><parent link="l6"/>'
                                   '<child link="other"/><origin xyz="0 0 0.3"/></joint></robot>')
    (tmp_path / "odd.urdf").write_text(text)
    assert main(["import-urdf", str(tmp_path / "odd.urdf"), "--base", "world", "--tip", "tip", "--out",
                 str(tmp_path / "robot.toml")]) == 0
    (tmp_path / "robot.toml").write_text((tmp_path / "robot.toml").read_text()
                                         + '\n[[tool]]\nname = "smr"\nxyz = [0.01, 0.02, 0.03]\n')
    calibrate_synthetic(tmp_path, tmp_path / "robot.toml", seed=6)
    capsys.readouterr()
    assert export(tmp_path, tmp_path / "odd.urdf", "world", "tip") == 0
    assert "added as link 'smr_calibrated'" in capsys.readouterr().err
    names = [el.get("name") for el in ET.fromstring((tmp_path / "cal.urdf").read_text().split("?>", 1)[1]).iter("joint")]
    assert len(names) == len(set(names)) and "smr_calibrated_joint" in names
    assert main(["import-urdf", str(tmp_path / "cal.urdf"), "--base", "world", "--tip", "tip", "--out",
                 str(tmp_path / "again.toml")]) == 0


def test_namespaces_inside_the_template_are_written_back_where_they_were(tmp_path):
    """An inner default namespace (<gazebo xmlns=...>) was moved to the root by ElementTree, which
    put every joint in it: yourdfpy found none and the export failed (exit 1)."""
    text = ODD.replace("</robot>", '<gazebo xmlns="http://gazebosim.org/schema"><plugin name="p"/></gazebo>'
                                   '<extra xmlns:ns0="http://example.com/ns0"><ns0:thing/></extra></robot>')
    (tmp_path / "odd.urdf").write_text(text)
    assert main(["import-urdf", str(tmp_path / "odd.urdf"), "--base", "world", "--tip", "tip", "--out",
                 str(tmp_path / "robot.toml")]) == 0
    calibrate_synthetic(tmp_path, tmp_path / "robot.toml", seed=7)
    assert export(tmp_path, tmp_path / "odd.urdf", "world", "tip") == 0
    out = (tmp_path / "cal.urdf").read_text()
    assert '<gazebo xmlns="http://gazebosim.org/schema"><plugin name="p"/></gazebo>' in out
    assert '<extra xmlns:ns0="http://example.com/ns0"><ns0:thing/></extra>' in out


def test_a_robot_file_s_urdf_names_must_be_names():
    import tomllib

    from calib.errors import CalibError
    from calib.robot import robot_from_dict

    text = (
        '[[joint]]\nkind = "revolute"\nd = 0.1\ntheta = 0.0\na = 0.0\nalpha = 0.0\nlimits = [-1.0, 1.0]\n'
        'urdf_joint = JOINT\n[[tool]]\nname = "t"\nxyz = [0.0, 0.0, 0.1]\nurdf_link = LINK\n'
    )
    ok = robot_from_dict(tomllib.loads(text.replace("JOINT", '"j1"').replace("LINK", '"tcp"')))
    assert ok.joints[0].urdf_joint == "j1" and ok.tools[0].urdf_link == "tcp"
    with pytest.raises(CalibError, match=r"^robot.toml: joint\[0\]\.urdf_joint: expected the name of a URDF joint \(a string of "
                                         r"printable characters\), got 3$"):
        robot_from_dict(tomllib.loads(text.replace("JOINT", "3").replace("LINK", '"tcp"')))
    with pytest.raises(CalibError, match=r"^robot.toml: tool\[0\]\.urdf_link: expected the name of a URDF link \(a string of "
                                         r"printable characters\), got ''$"):
        robot_from_dict(tomllib.loads(text.replace("JOINT", '"j1"').replace("LINK", '""')))
    for bad in ('"jo\\nint"', '"   "', '"a\\u202eb"', '"a\\u0085b"'):  # a line break, blanks, format, C1 control
        with pytest.raises(CalibError, match=r"^robot.toml: joint\[0\]\.urdf_joint: expected the name"):
            robot_from_dict(tomllib.loads(text.replace("JOINT", bad).replace("LINK", '"tcp"')))
    twice = text.replace("JOINT", '"j1"').replace("LINK", '"tcp"').replace("[[tool]]", text.split("[[tool]]")[0]
                                                                           .replace("JOINT", '"j1"') + "[[tool]]")
    with pytest.raises(CalibError, match=r"^robot.toml: joint\[1\]\.urdf_joint: 'j1' is joint\[0\]'s too"):
        robot_from_dict(tomllib.loads(twice))


def test_a_template_an_earlier_export_wrote_gets_one_provenance(ur, tmp_path):
    """README's flow: a calibrated URDF exported, imported, calibrated again and written back into
    it. The earlier export's provenance comments (its result, CT and C) are stale there: replaced."""
    assert main(["export", str(ur / "result.json"), "--robot", str(ur / "robot.toml"), "--format", "urdf",
                 "--out", str(tmp_path / "plain.urdf")]) == 0
    assert main(["import-urdf", str(tmp_path / "plain.urdf"), "--base", "base", "--tip", "flange", "--tool",
                 "tool0=tool0", "--tool", "cam=cam", "--out", str(tmp_path / "robot.toml")]) == 0
    calibrate_synthetic(tmp_path, tmp_path / "robot.toml", seed=8)
    before = (tmp_path / "plain.urdf").read_text()
    assert before.count("Calibrated by fkcal from") == 1
    assert export(tmp_path, tmp_path / "plain.urdf", "base", "flange") == 0
    text = (tmp_path / "cal.urdf").read_text()
    assert text.count("Calibrated by fkcal from") == 1 and text.count("T_cmm_base = ") == 1
    assert f"Calibrated by fkcal from {tmp_path / 'result.json'}" in text


def test_a_template_s_entity_declarations_are_written_back(ur, capsys):
    """The DOCTYPE's internal subset was dropped while the body kept its &name; references: the written
    file was not well-formed and the FK check failed with an internal error (exit 1)."""
    text = UR_ROS.replace('<?xml version="1.0"?>', "").lstrip()
    text = ('<?xml version="1.0"?>\n<!DOCTYPE robot [\n  <!ENTITY pkg "package://ur">\n]>\n'
            + text.replace("package://ur", "&pkg;"))
    assert "&pkg;" in text
    (ur / "entities.urdf").write_text(text)
    capsys.readouterr()
    assert export(ur, ur / "entities.urdf", "base_link", "tool0", out="entities_cal.urdf") == 0
    written = (ur / "entities_cal.urdf").read_text()
    assert '<!ENTITY pkg "package://ur">' in written and "&pkg;" in written
    ET.fromstring(written.split("\n", 1)[1].encode())  # well-formed, entities declared
    q = random_joints(load_robot(ur / "robot.toml"), 20, 8)
    expanded = written.replace("&pkg;", "package://ur")
    assert export(ur, ur / "ur.urdf", "base_link", "tool0", out="plain_cal.urdf") == 0
    assert_same_fk(pinocchio_fk(expanded.split("]>", 1)[1], ["tool0", "camera"], q, base="base_link"),
                   pinocchio_fk((ur / "plain_cal.urdf").read_text(), ["tool0", "camera"], q, base="base_link"))


def test_a_calibrated_robot_file_into_its_own_export(ur, tmp_path):
    """Recalibrating from the calibrated robot.toml and writing into the URDF that calibration exported
    was refused ("theta6 = -3.140 ... -0.93 in the template's chain"): with the tip off the last axis the
    template's construction turns its flange frame towards the tip. The export records the last link it
    put the flange side at; the next export reads it."""
    for name in ("ur.urdf", "robot.toml", "result.json"):
        (tmp_path / name).write_text((ur / name).read_text())
    assert export(tmp_path, tmp_path / "ur.urdf", "base_link", "tool0", out="cal1.urdf") == 0
    assert "Flange side of this export" in (tmp_path / "cal1.urdf").read_text()
    assert main(["export", str(tmp_path / "result.json"), "--robot", str(tmp_path / "robot.toml"),
                 "--out", str(tmp_path / "cal1.toml")]) == 0
    second = tmp_path / "second"
    second.mkdir()
    (second / "cal1.toml").write_text((tmp_path / "cal1.toml").read_text())
    calibrate_synthetic(second, second / "cal1.toml", seed=5)
    assert export(second, tmp_path / "cal1.urdf", "base_link", "tool0", out="cal2.urdf", robot="cal1.toml") == 0
    text = (second / "cal2.urdf").read_text()
    q = random_joints(load_robot(second / "cal1.toml"), 20, 9)
    T0 = import_urdf(ur / "ur.urdf", "base_link", "tool0").T_base_frame0
    assert_same_fk(pinocchio_fk(text, ["tool0", "camera"], q, base="base_link"),
                   T0 @ calibrated_fk(second, second / "cal1.toml", q))
    assert text.count("Flange side of this export") == 1


def test_an_import_of_an_export_calibrated_and_written_back_into_it(ur, tmp_path):
    """README's flow with the export as the new start: import-urdf of a template export, calibrate, and
    write into that export. The import's last link is that file's own construction, its tools sit in
    that flange frame; the export applied the earlier export's flange record instead, a flange frame
    0.3 mm / 0.6 mrad away, and refused the file's own tool0 (exit 2, the audit)."""
    assert export(ur, ur / "ur.urdf", "base_link", "tool0", out="rec.urdf") == 0
    template = ur / "rec.urdf"
    assert "Flange side of this export" in template.read_text()
    assert main(["import-urdf", str(template), "--base", "base_link", "--tip", "tool0", "--tool", "tool0=tool0",
                 "--tool", "cam=camera", "--extended", "--out", str(tmp_path / "robot.toml")]) == 0
    calibrate_synthetic(tmp_path, tmp_path / "robot.toml", seed=3)
    assert export(tmp_path, template, "base_link", "tool0") == 0
    text = (tmp_path / "cal.urdf").read_text()
    assert "tool0_calibrated" not in text and "cam_calibrated" not in text  # the file's own links are the tools
    q = random_joints(load_robot(tmp_path / "robot.toml"), 30, 4)
    T0 = import_urdf(template, "base_link", "tool0").T_base_frame0
    assert_same_fk(pinocchio_fk(text, ["tool0", "camera"], q, base="base_link"),
                   T0 @ calibrated_fk(tmp_path, tmp_path / "robot.toml", q))
    assert text.count("Flange side of this export") == 1


def test_a_tool_at_the_last_joint_s_link_into_its_own_export(ur, tmp_path):
    """--tip the last joint's own link (import-urdf's default tool is it): the first export adds the tool
    as a link beside it; a second export into that file was refused ("tool 'wrist_3_link' is link
    'wrist_3_link' (urdf_link), 0.9 mm ... from where the robot file puts it": that link never moves
    with the flange). The added link is where the tool is."""
    (tmp_path / "ur.urdf").write_text(UR_ROS)
    assert main(["import-urdf", str(tmp_path / "ur.urdf"), "--base", "base_link", "--tip", "wrist_3_link",
                 "--extended", "--out", str(tmp_path / "robot.toml")]) == 0
    calibrate_synthetic(tmp_path, tmp_path / "robot.toml", seed=2)
    assert export(tmp_path, tmp_path / "ur.urdf", "base_link", "wrist_3_link", out="c1.urdf") == 0
    assert "wrist_3_link_calibrated" in (tmp_path / "c1.urdf").read_text()
    assert export(tmp_path, tmp_path / "c1.urdf", "base_link", "wrist_3_link", out="c2.urdf") == 0
    text = (tmp_path / "c2.urdf").read_text()
    assert text.count('<link name="wrist_3_link_calibrated') == 1  # found, not added again
    q = random_joints(load_robot(tmp_path / "robot.toml"), 30, 5)
    first, again = (pinocchio_fk((tmp_path / f).read_text(), ["wrist_3_link_calibrated", "camera"], q,
                                 base="base_link") for f in ("c1.urdf", "c2.urdf"))
    assert_same_fk(again, first)
    T0 = import_urdf(tmp_path / "ur.urdf", "base_link", "wrist_3_link").T_base_frame0
    assert_same_fk(again[:, :1], T0 @ calibrated_fk(tmp_path, tmp_path / "robot.toml", q))
