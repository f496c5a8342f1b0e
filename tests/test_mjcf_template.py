"""``fkcal import-mjcf`` and ``fkcal export --format mjcf --template``: an MJCF in, its calibration back into it.

The reference is MuJoCo itself: the true world is an MJCF whose bodies are moved off the
nominal one's, MuJoCo measures its tool sites, fkcal calibrates the imported robot from
those readings, and the written template must then put its sites where the true model does.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from calib.mjcf_import import MjcfError, import_mjcf
from fkcal.cli import main

# A 6R arm (axes z, y, z, y, z, y) written the way MuJoCo Menagerie writes models: degrees, an Euler
# sequence, defaults, a childclass, a joint's pos and ref, xyaxes/zaxis/axisangle orientations, a
# wrist camera, a gripper finger with its own joint, an actuator and a comment.
ARM = """<mujoco model="arm">
  <!-- licence: a test model -->
  <compiler angle="degree" eulerseq="XYZ"/>
  <default>
    <default class="arm">
      <joint axis="0 1 0" range="-170 170" damping="1"/>
      <geom type="capsule" size="0.04 0.05"/>
    </default>
  </default>
  <worldbody>
    <body name="pedestal" pos="0.3 -0.2 0.5" euler="0 0 30">
      <geom type="box" size="0.1 0.1 0.1"/>
      <body name="base" pos="0 0 0.1" quat="1 0 0 1" childclass="arm">
        <body name="link1" pos="0 0 0.15">
          <joint name="j1" axis="0 0 1"/>
          <geom/>
          <body name="link2" pos="0 0 0.2" {P2}>
            <joint name="j2"/>
            <geom/>
            <body name="link3" pos="0 0.01 0.4" {P3}>
              <joint name="j3" axis="0 0 1" ref="10"/>
              <geom/>
              <body name="link4" pos="0 0 0.35" xyaxes="0 1 0 -1 0 0" {P4}>
                <joint name="j4" axis="1 0 0" pos="0 0 0.02"/>
                <geom/>
                <body name="link5" pos="0 0 0.3" {P5}>
                  <joint name="j5" axis="0 0 1"/>
                  <geom/>
                  <body name="link6" pos="0 0 0.1" axisangle="0 0 1 20" {P6}>
                    <joint name="j6" axis="1 0 0"/>
                    <geom/>
                    <site name="marker" pos="0.03 0 0"/>
                    <site name="rod" type="capsule" size="0.005" fromto="0 0 0.01 0.02 0.01 0.05"/>
                    <body name="flange" pos="0 0 0.08" euler="0 0 -90" {PF}>
                      <site name="smr_a" pos="0.06 0 0.02"/>
                      <site name="smr_b" pos="0 0.07 0.05"/>
                      <site name="smr_c" pos="-0.05 -0.04 0.09" zaxis="0 1 1"/>
                      <camera name="wrist_cam" pos="0 0.05 0"/>
                      <body name="finger" pos="0 0 0.1">
                        <joint name="finger_joint" type="slide" range="0 0.04"/>
                        <geom size="0.01 0.02"/>
                        <site name="fingertip"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="m1" joint="j1"/>
  </actuator>
</mujoco>
"""
NOMINAL = {k: "" for k in ("P2", "P3", "P4", "P5", "P6", "PF")}
SITES = ("smr_a", "smr_b", "smr_c")


def _compiled_truth(rng):
    """The true model: ARM's bodies from link2 on moved and turned a little (MjSpec, full precision)."""
    spec = mujoco.MjSpec.from_string(ARM.format(**NOMINAL))
    model = spec.compile()  # its body_pos and body_quat: every orientation attribute resolved
    for name in ("link2", "link3", "link4", "link5", "link6", "flange"):
        body = spec.body(name)
        b = model.body(name).id
        quat = model.body_quat[b].copy()
        turn = np.empty(4)
        mujoco.mju_axisAngle2Quat(turn, _unit(rng), np.deg2rad(0.2))
        new = np.empty(4)
        mujoco.mju_mulQuat(new, quat, turn)
        body.alt.type = mujoco.mjtOrientation.mjORIENTATION_QUAT
        body.quat = new
        body.pos = model.body_pos[b] + rng.normal(0, 1e-3, 3)
    return spec.compile()


def _unit(rng) -> np.ndarray:
    v = rng.normal(0, 1, 3)
    return v / np.linalg.norm(v)


def _site_poses(model, q: np.ndarray, sites, base: str | None = "base") -> np.ndarray:
    """T_base_site (T_world_site with ``base`` None) by MuJoCo at each q (the six arm joints; the finger
    at 0), shape (N, len(sites), 4, 4)."""
    data = mujoco.MjData(model)
    adr = [model.jnt_qposadr[model.joint(f"j{i}").id] for i in range(1, 7)]
    b = model.body(base).id if base is not None else 0
    out = np.empty((len(q), len(sites), 4, 4))
    for n, qn in enumerate(q):
        data.qpos[:] = 0.0
        data.qpos[adr] = qn
        mujoco.mj_kinematics(model, data)
        Tb = np.eye(4)
        Tb[:3, :3], Tb[:3, 3] = data.xmat[b].reshape(3, 3), data.xpos[b]
        for k, s in enumerate(sites):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = data.site_xmat[model.site(s).id].reshape(3, 3), data.site_xpos[model.site(s).id]
            out[n, k] = np.linalg.solve(Tb, T)
    return out


def _measure(model, q: np.ndarray, path) -> None:
    """A P-type CSV: the three SMR sites of ``model`` in the world frame (the device), no noise."""
    data = mujoco.MjData(model)
    adr = [model.jnt_qposadr[model.joint(f"j{i}").id] for i in range(1, 7)]
    lines = ["q1,q2,q3,q4,q5,q6,tool,px,py,pz"]
    for n, qn in enumerate(q):
        data.qpos[:] = 0.0
        data.qpos[adr] = qn
        mujoco.mj_kinematics(model, data)
        k = n % 3
        p = data.site_xpos[model.site(SITES[k]).id]
        lines.append(",".join([*(repr(float(v)) for v in qn), str(k), *(repr(float(v)) for v in p)]))
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """The nominal template, its import, a calibration from the true model's readings and the export."""
    d = tmp_path_factory.mktemp("mjcf")
    (d / "arm.xml").write_text(ARM.format(**NOMINAL))
    tools = [f"--tool={s}={s}" for s in SITES]
    assert main(["import-mjcf", str(d / "arm.xml"), "--base", "base", "--tip", "flange", *tools, "--extended",
                 "--out", str(d / "robot.toml")]) == 0
    truth = _compiled_truth(np.random.default_rng(3))
    rng = np.random.default_rng(4)
    q = rng.uniform(-2.5, 2.5, (180, 6))
    _measure(truth, q, d / "cal.csv")
    assert main(["calibrate", "--robot", str(d / "robot.toml"), "--data", str(d / "cal.csv"),
                 "--out", str(d / "result.json")]) == 0
    assert main(["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--format", "mjcf",
                 "--template", str(d / "arm.xml"), "--base", "base", "--tip", "flange",
                 "--out", str(d / "calibrated.xml")]) == 0
    return d, truth


def test_the_import_is_mujoco_s_fk(tmp_path):
    from calib.kinematics import tool_poses
    from calib.parameters import ParameterLayout

    (tmp_path / "arm.xml").write_text(ARM.format(**NOMINAL))
    imp, _, _ = import_mjcf(tmp_path / "arm.xml", "base", "flange", {s: s for s in SITES})
    robot = imp.robot
    q = np.random.default_rng(0).uniform(-2.9, 2.9, (50, 6))
    beta = ParameterLayout.for_robot(robot).nominal(robot)[: ParameterLayout.for_robot(robot).n_kin]
    want = _site_poses(mujoco.MjModel.from_xml_path(str(tmp_path / "arm.xml")), q, SITES)
    for k in range(3):
        poses = tool_poses(robot, beta, q, None, np.full(len(q), k))
        p = poses.p @ imp.T_base_frame0[:3, :3].T + imp.T_base_frame0[:3, 3]
        assert np.abs(p - want[:, k, :3, 3]).max() < 1e-12
        assert np.abs(imp.T_base_frame0[:3, :3] @ poses.R - want[:, k, :3, :3]).max() < 1e-12
    assert imp.joint_names == ("j1", "j2", "j3", "j4", "j5", "j6")
    assert robot.name == "arm"
    assert [j.limits for j in robot.joints] == [pytest.approx((-np.deg2rad(170), np.deg2rad(170)))] * 6
    assert all(j.urdf_joint is None for j in robot.joints)  # MuJoCo's names are not URDF names


def test_the_written_template_puts_the_sites_where_the_true_model_has_them(calibrated):
    d, truth = calibrated
    exported = mujoco.MjModel.from_xml_path(str(d / "calibrated.xml"))
    q = np.random.default_rng(5).uniform(-2.9, 2.9, (60, 6))
    # In the device frame (MuJoCo's world): the result's T_cmm_base holds what the canonical d1 and
    # theta1 leave to it (a base moved along and about joint 1's axis).
    T_cmm_base = np.array(json.loads((d / "result.json").read_text())["T_cmm_base"])
    got = T_cmm_base @ _site_poses(exported, q, SITES)
    want = _site_poses(truth, q, SITES, base=None)
    # Noise-free readings: what is left is the solver's tolerance (eps_f = 1e-9 on the cost).
    assert np.abs(got[..., :3, 3] - want[..., :3, 3]).max() < 1e-8
    assert np.abs(got[..., :3, :3] - want[..., :3, :3]).max() < 1e-8
    nominal = _site_poses(mujoco.MjModel.from_xml_path(str(d / "arm.xml")), q, SITES, base=None)
    assert np.abs(nominal[..., :3, 3] - want[..., :3, 3]).max() > 1e-3  # the truth is another arm


def test_only_the_chain_s_poses_change(calibrated):
    d, _ = calibrated
    before, after = ET.parse(d / "arm.xml").getroot(), ET.parse(d / "calibrated.xml").getroot()
    old, new = list(before.iter()), [el for el in after.iter() if el.tag is not ET.Comment]
    assert [el.tag for el in old if el.tag is not ET.Comment] == [el.tag for el in new]
    moved = set()
    for a, b in zip([el for el in old if el.tag is not ET.Comment], new, strict=True):
        if a.attrib != b.attrib:
            assert {k for k in a.attrib.keys() | b.attrib.keys() if a.get(k) != b.get(k)} <= {
                "pos", "quat", "euler", "xyaxes", "axisangle", "zaxis", "fromto"}
            moved.add(a.get("name"))
    # Bodies of joints 2..6, and what is mounted on link 6 (its site, the flange body); not the
    # camera, SMR sites and finger on the flange (they ride on it), nor link1, geoms, joints, actuators.
    assert moved == {"link2", "link3", "link4", "link5", "link6", "marker", "rod", "flange"}
    text = (d / "calibrated.xml").read_text()
    assert "licence: a test model" in text and "Calibrated by fkcal from" in text
    # What is mounted on link 6 moved as one: the fromto site keeps its pose relative to an SMR site.
    q = np.random.default_rng(8).uniform(-2, 2, (3, 6))
    before, after = (_site_poses(mujoco.MjModel.from_xml_path(str(d / f)), q, ["rod", "smr_a"])
                     for f in ("arm.xml", "calibrated.xml"))
    # (Its point and its axis: MuJoCo picks the frame about a fromto segment itself.)
    rod_before, rod_after = np.linalg.solve(before[:, 1], before[:, 0]), np.linalg.solve(after[:, 1], after[:, 0])
    assert np.abs(rod_before[:, :3, 2:] - rod_after[:, :3, 2:]).max() < 1e-12


def test_a_second_export_into_the_written_file_replaces_its_provenance(calibrated, tmp_path, capsys):
    """The written file is no import's template: its flange side stands where the calibration moved
    it, which the sites named as the robot file's tools tell; the export moves it from there, so
    exporting the same result again changes nothing (before, the flange side moved a second time,
    3.3 mm, and the tools were added as sites at their calibrated poses beside it)."""
    d, _ = calibrated
    out = tmp_path / "again.xml"
    capsys.readouterr()
    assert main(["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--format", "mjcf",
                 "--template", str(d / "calibrated.xml"), "--base", "base", "--tip", "flange", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "taken as an earlier calibration" in err and "stands where an earlier export put it" in err
    assert "added as site" not in err
    assert out.read_text().count("Calibrated by fkcal from") == 1
    q = np.random.default_rng(6).uniform(-2.9, 2.9, (30, 6))
    sites = [*SITES, "marker", "fingertip"]
    first = _site_poses(mujoco.MjModel.from_xml_path(str(d / "calibrated.xml")), q, sites)
    again = _site_poses(mujoco.MjModel.from_xml_path(str(out)), q, sites)
    assert np.abs(first - again).max() < 1e-12


def test_an_export_into_an_export_with_the_last_joint_s_body_as_tip(tmp_path, capsys):
    """--tip link6, the last joint's own body: its frame stays on the joint axis, so only the
    flange side's sites carry the calibrated flange; a second export moved them again (the audit's
    Panda: 2.4 mm)."""
    (tmp_path / "arm.xml").write_text(ARM.format(**NOMINAL))
    assert main(["import-mjcf", str(tmp_path / "arm.xml"), "--base", "base", "--tip", "link6",
                 *[f"--tool={s}={s}" for s in SITES], "--extended", "--out", str(tmp_path / "robot.toml")]) == 0
    truth = _compiled_truth(np.random.default_rng(3))
    _measure(truth, np.random.default_rng(4).uniform(-2.5, 2.5, (180, 6)), tmp_path / "cal.csv")
    assert main(["calibrate", "--robot", str(tmp_path / "robot.toml"), "--data", str(tmp_path / "cal.csv"),
                 "--out", str(tmp_path / "result.json")]) == 0
    args = ["export", str(tmp_path / "result.json"), "--robot", str(tmp_path / "robot.toml"), "--format", "mjcf",
            "--base", "base", "--tip", "link6"]
    assert main([*args, "--template", str(tmp_path / "arm.xml"), "--out", str(tmp_path / "c1.xml")]) == 0
    assert main([*args, "--template", str(tmp_path / "c1.xml"), "--out", str(tmp_path / "c2.xml")]) == 0
    q = np.random.default_rng(7).uniform(-2.9, 2.9, (20, 6))
    T_cmm_base = np.array(json.loads((tmp_path / "result.json").read_text())["T_cmm_base"])
    want = _site_poses(truth, q, SITES, base=None)
    for name in ("c1.xml", "c2.xml"):
        got = T_cmm_base @ _site_poses(mujoco.MjModel.from_xml_path(str(tmp_path / name)), q, SITES)
        assert np.abs(got - want).max() < 1e-8
    # The first export recorded where it put the flange side: sites renamed since are found by pose.
    renamed = (tmp_path / "c1.xml").read_text().replace('name="smr_', 'name="ball_')
    (tmp_path / "c1r.xml").write_text(renamed)
    capsys.readouterr()
    assert main([*args, "--template", str(tmp_path / "c1r.xml"), "--out", str(tmp_path / "c3.xml")]) == 0
    got = T_cmm_base @ _site_poses(mujoco.MjModel.from_xml_path(str(tmp_path / "c3.xml")), q,
                                   [s.replace("smr_", "ball_") for s in SITES])
    assert np.abs(got - want).max() < 1e-8
    # Without the record and without a site named as a tool, the earlier move is unknown: refused.
    stripped = "\n".join(line for line in renamed.splitlines() if "Flange side of this export" not in line)
    (tmp_path / "c1s.xml").write_text(stripped)
    assert main([*args, "--template", str(tmp_path / "c1s.xml"), "--out", str(tmp_path / "c4.xml")]) == 2
    assert "no tool of the robot file is on its flange side" in capsys.readouterr().err
    assert not (tmp_path / "c4.xml").exists()


def _in_frame(text: str, parent: str, child_tag: str, child: str) -> str:
    """``text`` with the ``child`` element of body ``parent`` wrapped in a <frame>."""
    root = ET.fromstring(text)
    holder = next(b for b in root.iter("body") if b.get("name") == parent)
    el = next(c for c in holder if c.tag == child_tag and c.get("name") == child)
    frame = ET.Element("frame", pos="0 0 0.01")
    holder.insert(list(holder).index(el), frame)
    holder.remove(el)
    frame.append(el)
    return ET.tostring(root, encoding="unicode")


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace('<joint name="j6" axis="1 0 0"/>', "").replace(
        '<joint name="j5" axis="0 0 1"/>', '<joint name="j5" axis="0 0 1"/><joint name="j6" axis="1 0 0"/>'),
     "body 'link5' holds 2 joints of the chain"),
    (lambda t: _in_frame(t, "link1", "body", "link2"), "<body name='link2'> lies inside a <frame>"),
    (lambda t: _in_frame(t, "link6", "site", "marker"), "has a <frame> child"),
    (lambda t: t.replace('<site name="marker" pos="0.03 0 0"/>', '<site pos="0.03 0 0"/>'), "has no name"),
])
def test_what_the_template_export_cannot_move_is_refused(calibrated, tmp_path, capsys, edit, message):
    d, _ = calibrated
    (tmp_path / "t.xml").write_text(edit(ARM.format(**NOMINAL)))
    capsys.readouterr()
    code = main(["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--format", "mjcf",
                 "--template", str(tmp_path / "t.xml"), "--base", "base", "--tip", "flange",
                 "--out", str(tmp_path / "out.xml")])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out.xml").exists()


def test_a_template_chain_of_other_joints_is_refused(calibrated, tmp_path, capsys):
    """The other arm of a two-armed model has the same geometry: calibrating the left panda and exporting
    into the right one was exit 0 with a note (the import audit). import-mjcf records each joint's MuJoCo
    name (mjcf_joint), and the template's chain must have them."""
    d, _ = calibrated
    assert 'mjcf_joint = "j3"' in (d / "robot.toml").read_text()
    (tmp_path / "t.xml").write_text(ARM.format(**NOMINAL).replace('name="j3"', 'name="right_j3"')
                                    .replace('joint="j3"', 'joint="right_j3"'))
    capsys.readouterr()
    assert main(["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--format", "mjcf",
                 "--template", str(tmp_path / "t.xml"), "--base", "base", "--tip", "flange",
                 "--out", str(tmp_path / "out.xml")]) == 2
    err = capsys.readouterr().err
    assert "joint 3 of the chain 'base' -> 'flange' is 'right_j3'; the robot file's joint 3 was imported from 'j3' " \
           "(mjcf_joint)" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out.xml").exists()


def test_a_template_of_another_robot_is_refused(calibrated, tmp_path, capsys):
    d, _ = calibrated
    (tmp_path / "t.xml").write_text(ARM.format(**NOMINAL).replace('pos="0 0.01 0.4"', 'pos="0 0.01 0.6"'))
    capsys.readouterr()
    assert main(["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--format", "mjcf",
                 "--template", str(tmp_path / "t.xml"), "--base", "base", "--tip", "flange",
                 "--out", str(tmp_path / "out.xml")]) == 2
    assert "--template must be the MJCF the robot file was imported from (fkcal import-mjcf)" in capsys.readouterr().err


@pytest.mark.parametrize("edit, args, message", [
    (lambda t: t, ["--base", "nowhere"], "--base 'nowhere' is not a body of this model"),
    (lambda t: t, ["--tip", "pedestal"], "is not below --base"),
    (lambda t: t.replace('<joint name="j3" axis="0 0 1" ref="10"/>', '<joint name="j3" type="ball" range="0 90"/>'), [],
     "is a ball joint"),
    (lambda t: t.replace("</actuator>", '</actuator><equality><joint joint1="j2" joint2="j3"/></equality>'), [],
     "couples joint"),
    # Written with sites or over a tendon, a constraint on the chain was imported as a serial chain (the import
    # audit: iiwa14 with <connect site1= site2=>, <weld site1= site2=>, a tendon equality over joint2, joint4).
    (lambda t: t.replace("<worldbody>", '<worldbody><site name="anchor" pos="0.5 0 1"/>').replace(
        "</actuator>", '</actuator><equality><connect site1="marker" site2="anchor"/></equality>'), [],
     "ties body 'link6' of the chain to another: a closed chain"),
    (lambda t: t.replace("<worldbody>", '<worldbody><site name="anchor" pos="0.5 0 1"/>').replace(
        "</actuator>", '</actuator><equality><weld site1="smr_a" site2="anchor"/></equality>'), [],
     "ties body 'flange' of the chain to another: a closed chain"),
    # MuJoCo compiles an inf position; the chain's transforms then printed numpy warnings (the review audit).
    (lambda t: t.replace('<body name="link3" pos="0 0.01 0.4"', '<body name="link3" pos="inf 0.01 0.4"'), [],
     "body 'link3': its pos is not finite"),
    (lambda t: t.replace("</actuator>", '</actuator><tendon><fixed name="couple"><joint joint="j2" coef="1"/>'
                         '<joint joint="j4" coef="-1"/></fixed></tendon><equality><tendon tendon1="couple"/>'
                         '</equality>'), [], "constrains a tendon over joints or bodies of the chain"),
    (lambda t: t.replace('<joint name="finger_joint" type="slide" range="0 0.04"/>',
                         '<joint name="finger_joint" type="slide" limited="false"/>'), ["--tip", "finger"],
     "has no range"),
    (lambda t: t.replace("<worldbody>", "<worldbody><nonsense/>"), [], "not a model MuJoCo compiles"),
    (lambda t: t, ["--tool", "x=fingertip"], "not rigidly attached after the last joint"),
    (lambda t: t, ["--tool", "x=nothing"], "'nothing' is no site or body of this model"),
])
def test_bad_imports_are_one_line_and_exit_2(tmp_path, capsys, edit, args, message):
    (tmp_path / "a.xml").write_text(edit(ARM.format(**NOMINAL)))
    argv = ["import-mjcf", str(tmp_path / "a.xml"), "--base", "base", "--tip", "flange", "--out",
            str(tmp_path / "r.toml")]
    for k in range(0, len(args), 2):  # override --base/--tip, add --tool
        if args[k] in argv:
            argv[argv.index(args[k]) + 1] = args[k + 1]
        else:
            argv += args[k: k + 2]
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "r.toml").exists()


def test_a_missing_file_is_exit_2(tmp_path, capsys):
    assert main(["import-mjcf", str(tmp_path / "none.xml"), "--base", "b", "--tip", "t", "--out",
                 str(tmp_path / "r.toml")]) == 2
    assert "none.xml" in capsys.readouterr().err
    with pytest.raises(MjcfError, match="is a folder"):
        import_mjcf(tmp_path, "b", "t")


@pytest.mark.parametrize("edit", [
    # MuJoCo fuses the jointless body 'mount' into link6: its site's compiled pose is link6's, not mount's.
    lambda t: t.replace('<compiler angle="degree" eulerseq="XYZ"/>',
                        '<compiler angle="degree" eulerseq="XYZ" fusestatic="true"/>').replace(
        '<site name="marker" pos="0.03 0 0"/>',
        '<site name="marker" pos="0.03 0 0"/><body name="mount" pos="0.01 0.02 0.03" euler="10 0 0">'
        '<site name="mounted" pos="0.01 0 0.02"/></body>'),
    # A frame of geoms on the last joint's body is the link's shape: nothing in it is mounted.
    lambda t: t.replace('<site name="marker" pos="0.03 0 0"/>',
                        '<site name="marker" pos="0.03 0 0"/><frame euler="0 0 20"><geom size="0.01 0.01"/></frame>'),
])
def test_a_fused_mount_and_a_frame_of_geoms_keep_what_rides_on_the_flange(calibrated, tmp_path, edit):
    """fusestatic wrote a mounted site 5 cm off (its compiled parent is not its XML parent); a frame
    holding only geoms was refused."""
    d, _ = calibrated
    (tmp_path / "t.xml").write_text(edit(ARM.format(**NOMINAL)))
    assert main(["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--format", "mjcf",
                 "--template", str(tmp_path / "t.xml"), "--base", "base", "--tip", "flange",
                 "--out", str(tmp_path / "out.xml")]) == 0
    q = np.random.default_rng(9).uniform(-2, 2, (5, 6))
    sites = ["marker", "smr_a"] + (["mounted"] if "mounted" in (tmp_path / "t.xml").read_text() else [])
    before = _site_poses(mujoco.MjModel.from_xml_path(str(tmp_path / "t.xml")), q, sites, base=None)
    after = _site_poses(mujoco.MjModel.from_xml_path(str(tmp_path / "out.xml")), q, sites, base=None)
    for k in (0, 2)[: len(sites) - 1]:  # each mounted site, seen from an SMR site: rigid on the flange
        assert np.abs(np.linalg.solve(before[:, 1], before[:, k]) - np.linalg.solve(after[:, 1], after[:, k])).max() \
            < 1e-12


def _posed(model, q: np.ndarray):
    """MjData at each q (the six arm joints), after mj_kinematics and mj_camlight."""
    data = mujoco.MjData(model)
    adr = [model.jnt_qposadr[model.joint(f"j{i}").id] for i in range(1, 7)]
    for qn in q:
        data.qpos[:] = 0.0
        data.qpos[adr] = qn
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)
        yield data


def _camera_from_site(model, q: np.ndarray, camera: str, site: str) -> np.ndarray:
    """T_site_camera at each q (the six arm joints), by mj_kinematics and mj_camlight."""
    out = np.empty((len(q), 4, 4))
    for n, data in enumerate(_posed(model, q)):
        Ts, Tc = np.eye(4), np.eye(4)
        Ts[:3, :3], Ts[:3, 3] = data.site_xmat[model.site(site).id].reshape(3, 3), data.site_xpos[model.site(site).id]
        Tc[:3, :3], Tc[:3, 3] = data.cam_xmat[model.camera(camera).id].reshape(3, 3), data.cam_xpos[model.camera(camera).id]
        out[n] = np.linalg.solve(Ts, Tc)
    return out


def _export_with_camera(calibrated, tmp_path, camera: str):
    """ARM with ``camera`` (an MJCF element) on link 6, exported into out.xml (exit 0 asserted)."""
    d, _ = calibrated
    text = ARM.format(**NOMINAL).replace('<site name="marker" pos="0.03 0 0"/>',
                                         f'<site name="marker" pos="0.03 0 0"/>{camera}')
    (tmp_path / "t.xml").write_text(text)
    assert main(["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--format", "mjcf",
                 "--template", str(tmp_path / "t.xml"), "--base", "base", "--tip", "flange",
                 "--out", str(tmp_path / "out.xml")]) == 0
    return (tmp_path / "out.xml").read_text()


def test_a_camera_on_the_last_joint_s_body_rides_on_the_flange(calibrated, tmp_path):
    """The export's FK check read cameras after mj_kinematics alone, which leaves their poses at 0:
    every template with a camera on the last joint's body was refused ("FK differs by 0.845 m")."""
    written = _export_with_camera(calibrated, tmp_path, '<camera name="cam6" pos="0.02 0.03 0.04" '
                                                        'xyaxes="0 1 0 -1 0 0.2"/>')
    assert 'name="cam6"' in written
    q = np.random.default_rng(10).uniform(-2, 2, (5, 6))
    before, after = (_camera_from_site(mujoco.MjModel.from_xml_path(str(tmp_path / f)), q, "cam6", "smr_a")
                     for f in ("t.xml", "out.xml"))
    assert np.abs(before - after).max() < 1e-12  # moved with the flange, as the SMR sites
    moved = _camera_from_site(mujoco.MjModel.from_xml_path(str(tmp_path / "out.xml")), q, "cam6", "marker")
    still = _camera_from_site(mujoco.MjModel.from_xml_path(str(tmp_path / "t.xml")), q, "cam6", "marker")
    assert np.abs(moved - still).max() < 1e-12  # marker is mounted on link 6 too: both moved by the same


TETRAHEDRON = "v 0 0 0\nv 0.01 0 0\nv 0 0.01 0\nv 0 0 0.01\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


@pytest.mark.parametrize("target", ["defaults.xml", "assets/link6.obj"])
def test_an_included_file_or_a_mesh_of_the_template_is_an_input_too(calibrated, tmp_path, capsys, target):
    """--out onto an <include>d file replaced it with the whole model (the template then no
    longer compiled: "already included"); onto a mesh, the mesh."""
    d, _ = calibrated
    (tmp_path / "assets").mkdir()
    (tmp_path / "assets" / "link6.obj").write_text(TETRAHEDRON)
    (tmp_path / "defaults.xml").write_text('<mujoco><default><default class="extra"/></default></mujoco>')
    text = ARM.format(**NOMINAL).replace(
        '<compiler angle="degree" eulerseq="XYZ"/>',
        '<compiler angle="degree" eulerseq="XYZ" meshdir="assets"/><include file="defaults.xml"/>'
        '<asset><mesh name="m6" file="link6.obj"/></asset>').replace(
        '<site name="marker" pos="0.03 0 0"/>', '<site name="marker" pos="0.03 0 0"/><geom type="mesh" mesh="m6"/>')
    (tmp_path / "t.xml").write_text(text)
    before = {p: p.read_bytes() for p in (tmp_path / "defaults.xml", tmp_path / "assets" / "link6.obj")}
    args = ["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--format", "mjcf",
            "--template", str(tmp_path / "t.xml"), "--base", "base", "--tip", "flange"]
    capsys.readouterr()
    assert main([*args, "--out", str(tmp_path / target)]) == 2
    assert "is the input" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in before} == before
    assert main([*args, "--out", str(tmp_path / "out.xml")]) == 0


def test_import_mjcf_does_not_write_over_a_mesh_of_the_model(tmp_path, capsys):
    (tmp_path / "assets").mkdir()
    (tmp_path / "assets" / "link6.obj").write_text(TETRAHEDRON)
    text = ARM.format(**NOMINAL).replace(
        '<compiler angle="degree" eulerseq="XYZ"/>',
        '<compiler angle="degree" eulerseq="XYZ" meshdir="assets"/><asset><mesh name="m6" file="link6.obj"/></asset>')
    (tmp_path / "t.xml").write_text(text)
    assert main(["import-mjcf", str(tmp_path / "t.xml"), "--base", "base", "--tip", "flange",
                 "--out", str(tmp_path / "assets" / "link6.obj")]) == 2
    assert "is the input" in capsys.readouterr().err
    assert (tmp_path / "assets" / "link6.obj").read_text() == TETRAHEDRON


@pytest.mark.parametrize("compiler", ['meshdir="assets"', ""])
def test_written_elsewhere_the_model_loads_from_where_it_is(calibrated, tmp_path, compiler):
    """The template's relative mesh folder and includes were copied as written: the file written into
    another folder did not load ("Error opening file 'assets/link6.obj'")."""
    d, _ = calibrated
    (tmp_path / "model" / "assets").mkdir(parents=True)
    mesh = "link6.obj" if compiler else "assets/link6.obj"
    (tmp_path / "model" / "assets" / "link6.obj").write_text(TETRAHEDRON)
    (tmp_path / "model" / "defaults.xml").write_text('<mujoco><default><default class="extra"/></default></mujoco>')
    text = ARM.format(**NOMINAL).replace(
        '<compiler angle="degree" eulerseq="XYZ"/>',
        f'<compiler angle="degree" eulerseq="XYZ" {compiler}/><include file="defaults.xml"/>'
        f'<asset><mesh name="m6" file="{mesh}"/></asset>').replace(
        '<site name="marker" pos="0.03 0 0"/>', '<site name="marker" pos="0.03 0 0"/><geom type="mesh" mesh="m6"/>')
    (tmp_path / "model" / "t.xml").write_text(text)
    args = ["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--format", "mjcf",
            "--template", str(tmp_path / "model" / "t.xml"), "--base", "base", "--tip", "flange"]
    assert main([*args, "--out", str(tmp_path / "model" / "beside.xml")]) == 0
    assert main([*args, "--out", str(tmp_path / "elsewhere" / "deeper" / "cal.xml")]) == 0
    q = np.random.default_rng(11).uniform(-2, 2, (5, 6))
    beside = _site_poses(mujoco.MjModel.from_xml_path(str(tmp_path / "model" / "beside.xml")), q, [*SITES, "marker"])
    moved = mujoco.MjModel.from_xml_path(str(tmp_path / "elsewhere" / "deeper" / "cal.xml"))
    assert np.abs(_site_poses(moved, q, [*SITES, "marker"]) - beside).max() < 1e-15
    assert moved.nmesh == 1 and moved.mesh_vertnum[0] == 4


def test_springs_of_the_template_s_joints_are_said(calibrated, tmp_path, capsys):
    """A plain export's MJCF (joint springs, stiffness = 1/C of its calibration) given as the template:
    the header said 'no stiffness added ... the rigid calibrated model' while its joints kept springs."""
    d, _ = calibrated
    (tmp_path / "t.xml").write_text(ARM.format(**NOMINAL).replace('<joint name="j2"/>',
                                                                   '<joint name="j2" stiffness="5000"/>'))
    capsys.readouterr()
    assert main(["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--format", "mjcf",
                 "--template", str(tmp_path / "t.xml"), "--base", "base", "--tip", "flange",
                 "--out", str(tmp_path / "out.xml")]) == 0
    assert "note: the template's joints j2 have a stiffness" in capsys.readouterr().err
    assert 'stiffness="5000"' in (tmp_path / "out.xml").read_text()


def test_an_export_into_an_export_of_a_last_link_calibration(tmp_path):
    """Links 1-5 held (a tool exchange's partial calibration): the template's DH is then the robot
    file's, so the earlier export went unrecognized and its flange side was moved a second time (the
    audit: 0.455 mm / 2.1 mrad). The first export's record of its flange says where it stands."""
    (tmp_path / "arm.xml").write_text(ARM.format(**NOMINAL))
    assert main(["import-mjcf", str(tmp_path / "arm.xml"), "--base", "base", "--tip", "link6",
                 *[f"--tool={s}={s}" for s in SITES], "--extended", "--out", str(tmp_path / "robot.toml")]) == 0
    truth = _compiled_truth(np.random.default_rng(3))
    _measure(truth, np.random.default_rng(4).uniform(-2.5, 2.5, (180, 6)), tmp_path / "cal.csv")
    held = ",".join(f"{k}{i}" for i in range(1, 6) for k in ("d", "theta", "a", "alpha"))
    assert main(["calibrate", "--robot", str(tmp_path / "robot.toml"), "--data", str(tmp_path / "cal.csv"),
                 "--fix", held, "--out", str(tmp_path / "result.json")]) in (0, 3)
    args = ["export", str(tmp_path / "result.json"), "--robot", str(tmp_path / "robot.toml"), "--format", "mjcf",
            "--base", "base", "--tip", "link6"]
    assert main([*args, "--template", str(tmp_path / "arm.xml"), "--out", str(tmp_path / "c1.xml")]) == 0
    assert main([*args, "--template", str(tmp_path / "c1.xml"), "--out", str(tmp_path / "c2.xml")]) == 0
    q = np.random.default_rng(12).uniform(-2.9, 2.9, (10, 6))
    sites = [*SITES, "marker"]
    first, again = (_site_poses(mujoco.MjModel.from_xml_path(str(tmp_path / f)), q, sites) for f in ("c1.xml", "c2.xml"))
    assert np.abs(first - again).max() < 1e-12
    assert (tmp_path / "c2.xml").read_text().count("Flange side of this export") == 1


def test_a_nested_include_that_breaks_elsewhere_is_refused(calibrated, tmp_path, capsys):
    """main.xml includes sub/wrap.xml, which includes sub/defaults.xml (MuJoCo reads every include path
    from the main file's folder). Written into another folder, the nested path breaks: the check compiled
    an in-memory copy and wrote the file (exit 0; MuJoCo then could not open it)."""
    d, _ = calibrated
    (tmp_path / "model" / "sub").mkdir(parents=True)
    (tmp_path / "model" / "sub" / "defaults.xml").write_text('<mujoco><default><default class="x"/></default>'
                                                             '</mujoco>')
    (tmp_path / "model" / "sub" / "wrap.xml").write_text('<mujoco><include file="sub/defaults.xml"/></mujoco>')
    text = ARM.format(**NOMINAL).replace('<compiler angle="degree" eulerseq="XYZ"/>',
                                         '<compiler angle="degree" eulerseq="XYZ"/><include file="sub/wrap.xml"/>')
    (tmp_path / "model" / "main.xml").write_text(text)
    args = ["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--format", "mjcf",
            "--template", str(tmp_path / "model" / "main.xml"), "--base", "base", "--tip", "flange"]
    assert main([*args, "--out", str(tmp_path / "model" / "beside.xml")]) == 0
    mujoco.MjModel.from_xml_path(str(tmp_path / "model" / "beside.xml"))
    (tmp_path / "elsewhere").mkdir()
    capsys.readouterr()
    assert main([*args, "--out", str(tmp_path / "elsewhere" / "cal.xml")]) == 2
    assert "does not compile where it is written" in capsys.readouterr().err
    assert not (tmp_path / "elsewhere" / "cal.xml").exists()
    assert not list((tmp_path / "elsewhere").iterdir())  # the check's temporary file is gone too


def _light_from_site(model, q: np.ndarray, light: int, site: str) -> np.ndarray:
    """Light ``light``'s position and direction in the frame of ``site`` at each q, shape (N, 2, 3)."""
    out = np.empty((len(q), 2, 3))
    for n, data in enumerate(_posed(model, q)):
        R, o = data.site_xmat[model.site(site).id].reshape(3, 3), data.site_xpos[model.site(site).id]
        out[n] = (data.light_xpos[light] - o) @ R, data.light_xdir[light] @ R
    return out


def test_lights_on_the_last_joint_s_body_ride_on_the_flange(calibrated, tmp_path):
    """A wrist lamp stayed where the template wrote it while the sites and cameras beside it moved
    with the calibrated flange (lights were not among the flange side's elements)."""
    written = _export_with_camera(calibrated, tmp_path, '<light name="lamp" pos="0.02 0.03 0.04" dir="0 1 -1"/>'
                                                        '<light pos="-0.01 0 0.02"/>')
    assert written.count("<light") == 2
    q = np.random.default_rng(11).uniform(-2, 2, (5, 6))
    for light in (0, 1):
        before, after = (_light_from_site(mujoco.MjModel.from_xml_path(str(tmp_path / f)), q, light, "smr_a")
                         for f in ("t.xml", "out.xml"))
        assert np.abs(before - after).max() < 1e-12  # moved with the flange, as the SMR sites
    template, out = (mujoco.MjModel.from_xml_path(str(tmp_path / f)) for f in ("t.xml", "out.xml"))
    assert np.abs(out.light_pos - template.light_pos).max() > 1e-5  # the flange side moved in its body


def test_a_light_of_the_last_joint_s_body_in_an_included_file_is_refused(calibrated, tmp_path, capsys):
    d, _ = calibrated
    (tmp_path / "lamp.xml").write_text('<mujoco><light pos="0.02 0 0"/></mujoco>')
    text = ARM.format(**NOMINAL).replace('<site name="marker" pos="0.03 0 0"/>',
                                         '<site name="marker" pos="0.03 0 0"/><include file="lamp.xml"/>')
    (tmp_path / "t.xml").write_text(text)
    assert main(["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--format", "mjcf",
                 "--template", str(tmp_path / "t.xml"), "--base", "base", "--tip", "flange",
                 "--out", str(tmp_path / "out.xml")]) == 2
    err = capsys.readouterr().err
    assert "has 1 lights but 0 <light> children in this file" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out.xml").exists()


def test_a_targeting_camera_on_the_last_joint_s_body_is_moved_not_checked(calibrated, tmp_path):
    """MuJoCo turns a targetbody camera at run time: the export's check compared its written turn and
    refused the template ("FK differs 1.95 rad")."""
    written = _export_with_camera(calibrated, tmp_path, '<camera name="eye" pos="0.02 0.03 0.04" mode="targetbody" '
                                                        'target="link1"/>')
    assert 'mode="targetbody"' in written


def test_written_through_a_symlinked_folder_the_model_loads(calibrated, tmp_path):
    """Through a symlinked folder '..' leaves the link's target: relative paths rebased from the link
    named the wrong files (the model loaded from the target's path only, or not at all)."""
    d, _ = calibrated
    (tmp_path / "model" / "assets").mkdir(parents=True)
    (tmp_path / "model" / "assets" / "link6.obj").write_text(TETRAHEDRON)
    text = ARM.format(**NOMINAL).replace(
        '<compiler angle="degree" eulerseq="XYZ"/>',
        '<compiler angle="degree" eulerseq="XYZ" meshdir="assets"/><asset><mesh name="m6" file="link6.obj"/></asset>')
    (tmp_path / "model" / "t.xml").write_text(text)
    (tmp_path / "far" / "a" / "b").mkdir(parents=True)
    (tmp_path / "ldir").symlink_to(tmp_path / "far" / "a" / "b")
    assert main(["export", str(d / "result.json"), "--robot", str(d / "robot.toml"), "--format", "mjcf",
                 "--template", str(tmp_path / "model" / "t.xml"), "--base", "base", "--tip", "flange",
                 "--out", str(tmp_path / "ldir" / "y.xml")]) == 0
    for path in (tmp_path / "ldir" / "y.xml", tmp_path / "far" / "a" / "b" / "y.xml"):
        assert mujoco.MjModel.from_xml_path(str(path)).nmesh == 1


def test_an_mjcf_with_names_not_in_utf8_is_exit_2(tmp_path, capsys):
    """A well-formed MJCF declared ISO-8859-1 with a non-ASCII name compiles in MuJoCo (the bytes as
    written) and was an internal error (UnicodeDecodeError: the import audit); it is one line, exit 2."""
    text = ARM.format(**NOMINAL).replace('name="link3"', 'name="Glied_\u00fc"')
    (tmp_path / "a.xml").write_bytes(('<?xml version="1.0" encoding="ISO-8859-1"?>\n' + text).encode("latin-1"))
    capsys.readouterr()
    assert main(["import-mjcf", str(tmp_path / "a.xml"), "--base", "base", "--tip", "flange", "--out",
                 str(tmp_path / "r.toml")]) == 2
    err = capsys.readouterr().err
    assert "a name is not UTF-8" in err and "save the file as UTF-8" in err and len(err.strip().splitlines()) == 1


def test_an_import_of_an_export_calibrated_and_written_back_into_it(calibrated, tmp_path, capsys):
    """import-mjcf of a template export, calibrate, and export into that export: the import's last link
    is the file's own construction and its tools sit in that flange frame, but the export applied the
    earlier export's flange record, a flange frame 0.7 mrad away: the file's own SMR sites were left
    0.35 mm off the calibrated model (exit 0, "within 8e-15 m"), and the tools added as new sites."""
    d, truth = calibrated
    template = d / "calibrated.xml"
    assert main(["import-mjcf", str(template), "--base", "base", "--tip", "flange",
                 *[f"--tool={s}={s}" for s in SITES], "--extended", "--out", str(tmp_path / "robot.toml")]) == 0
    assert main(["calibrate", "--robot", str(tmp_path / "robot.toml"), "--data", str(d / "cal.csv"),
                 "--out", str(tmp_path / "result.json")]) == 0
    capsys.readouterr()
    assert main(["export", str(tmp_path / "result.json"), "--robot", str(tmp_path / "robot.toml"), "--format",
                 "mjcf", "--template", str(template), "--base", "base", "--tip", "flange",
                 "--out", str(tmp_path / "again.xml")]) == 0
    assert "added as site" not in capsys.readouterr().err
    q = np.random.default_rng(13).uniform(-2.9, 2.9, (30, 6))
    T_cmm_base = np.array(json.loads((tmp_path / "result.json").read_text())["T_cmm_base"])
    got = T_cmm_base @ _site_poses(mujoco.MjModel.from_xml_path(str(tmp_path / "again.xml")), q, SITES)
    want = _site_poses(truth, q, SITES, base=None)
    assert np.abs(got[..., :3, 3] - want[..., :3, 3]).max() < 1e-8
    assert np.abs(got[..., :3, :3] - want[..., :3, :3]).max() < 1e-8


def test_an_mjcf_named_mjcf_is_read(tmp_path):
    """MuJoCo 4's MjSpec.from_file picks its decoder by the file's extension and has none for .mjcf, the
    name the export suggests: import-mjcf of such a file was "not a model MuJoCo compiles (could not find
    decoder for resource ...)", exit 2, though MuJoCo's own from_xml_path reads it. Its includes are
    found from its folder."""
    (tmp_path / "parts").mkdir()
    (tmp_path / "parts" / "defaults.xml").write_text('<mujoco><default><default class="x"/></default></mujoco>')
    text = ARM.format(**NOMINAL).replace('<compiler angle="degree" eulerseq="XYZ"/>',
                                         '<compiler angle="degree" eulerseq="XYZ"/><include file="parts/defaults.xml"/>')
    (tmp_path / "arm.xml").write_text(text)
    (tmp_path / "arm.MJCF").write_text(text)
    for name in ("arm.xml", "arm.MJCF"):
        assert main(["import-mjcf", str(tmp_path / name), "--base", "base", "--tip", "flange",
                     *[f"--tool={s}={s}" for s in SITES], "--out", str(tmp_path / f"{name}.toml")]) == 0
    assert (tmp_path / "arm.xml.toml").read_text().replace("arm.xml", "") == \
        (tmp_path / "arm.MJCF.toml").read_text().replace("arm.MJCF", "")


def test_an_exported_mjcf_s_springs_come_back_as_compliance(tmp_path):
    """export --format mjcf writes each compliant joint as a spring of stiffness 1/C; import-mjcf read
    none of it back: the round trip's compliant FK was 0.88 mm / 2.9 mrad off at 30 N m (the audit)."""
    from calib.bench import bench_problem
    from calib.kinematics import tool_poses
    from calib.mjcf_export import robot_to_mjcf
    from calib.parameters import ParameterLayout

    robot, _, _ = bench_problem(3)
    joints = tuple(replace(j, C=2e-5 * i) if j.compliance else j for i, j in enumerate(robot.joints, start=1))
    robot = replace(robot, joints=joints)
    compliant = [i for i, j in enumerate(robot.joints, start=1) if j.compliance]
    assert compliant
    (tmp_path / "arm.xml").write_text(robot_to_mjcf(robot))
    tools = {t.name: t.name for t in robot.tools}
    back, _, _ = import_mjcf(tmp_path / "arm.xml", "base", "flange", tools, compliance=tuple(compliant))
    assert [j.C for j in back.robot.joints] == pytest.approx([j.C for j in robot.joints], rel=1e-12, abs=0)
    assert any("read as its nominal compliance C2" in n for n in back.notes)
    rng = np.random.default_rng(2)
    q = rng.uniform(-1.5, 1.5, (20, robot.n_joints))
    tau = rng.normal(0, 30, q.shape)
    tool = np.arange(20) % len(robot.tools)
    want, got = (tool_poses(r, ParameterLayout.for_robot(r).nominal(r)[: ParameterLayout.for_robot(r).n_kin], q, tau,
                            tool) for r in (robot, back.robot))
    T0 = back.T_base_frame0
    assert np.abs(got.p @ T0[:3, :3].T + T0[:3, 3] - want.p).max() < 1e-12
    # Not named by --compliance: rigid, with a note.
    rigid, _, _ = import_mjcf(tmp_path / "arm.xml", "base", "flange", tools)
    assert all(j.C == 0 and not j.compliance for j in rigid.robot.joints)
    assert any("not compliant in the robot file unless --compliance names joint 2" in n for n in rigid.notes)
