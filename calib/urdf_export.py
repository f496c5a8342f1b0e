"""The calibrated robot as URDF: joint origins (xyz/rpy) that reproduce the calibrated FK.

Frames: link ``base`` is DH frame 0 (the frame of the CT transform), ``link{i}`` is the
frame that joint i moves (frame i-1 after Q_i), ``flange`` is frame h, and every tool is
a link on a fixed joint from the flange. Joint i's origin is A_{i-1} of
:mod:`calib.frames` (identity for joint 1) and its axis is z, so at every q

    T_base_tool(q) = Q_1(q_1) A_1 Q_2(q_2) ... Q_h(q_h) A_h T_flange_tool,

the rigid calibrated model. URDF has no joint compliance: C is written in a comment only.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET

import numpy as np

from calib.frames import fmt, link_fixed_transforms, rpy_of
from calib.robot import Robot

COMPLIANCE_NOTE = (
    "URDF cannot carry joint compliance: this is the rigid calibrated model (link angle = encoder value); "
    "the identified C [rad/(N m)] is listed here for reference only"
)


def comment_text(text: str) -> str:
    """``text`` as an XML comment's content: padded, every '--' (not allowed in a comment) split to '- -'."""
    return " " + re.sub(r"-(?=-)", "- ", text) + " "


MJCF_TEMPLATE_COMPLIANCE_NOTE = (
    "The template's joints are kept as they were (no stiffness added, it would change the model's dynamics): "
    "this is the rigid calibrated model; the identified C [rad/(N m)] is listed here (an MJCF export without a "
    "template writes it as joint springs, stiffness = 1/C)"
)


def compliance_note(robot: Robot, lead: str = COMPLIANCE_NOTE) -> str | None:
    """The comment listing the identified C the file does not carry (``lead`` first), or None for a rigid robot."""
    compliant = [(i, j.C) for i, j in enumerate(robot.joints, start=1) if j.compliance]
    if not compliant:
        return None
    return f"{lead}: " + ", ".join(f"C{i} = {C!r}" for i, C in compliant)


def add_comment(parent: ET.Element, text: str) -> None:
    """Append an XML comment of ``text`` (:func:`comment_text`)."""
    parent.append(ET.Comment(comment_text(text)))


def unknown_rates_note(robot: Robot) -> str | None:
    """The note that joints without an effort or velocity limit in the robot file are written with 0
    there (URDF requires both), or None where every joint has both."""
    missing = [f"joint{i}" for i, j in enumerate(robot.joints, start=1) if j.effort is None or j.velocity is None]
    if not missing:
        return None
    return (f"{', '.join(missing)}: no effort/velocity limit in the robot file, written as effort=\"0\" "
            "velocity=\"0\" (URDF requires both; ROS planners and controllers read a velocity limit of 0 as a "
            "joint that may not move): give each joint's effort [N m or N] and velocity [rad/s or m/s] in "
            "robot.toml, or edit these limits")


def _rate(limit: float | None) -> str:
    """An effort or velocity limit attribute: the robot file's value, or 0 where it has none."""
    return "0" if limit is None else repr(float(limit))


def _origin(parent: ET.Element, T: np.ndarray) -> None:
    ET.SubElement(parent, "origin", xyz=fmt(T[:3, 3]), rpy=fmt(rpy_of(T[:3, :3])))


def header_lines(header: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """Comment lines of an export: a sequence of lines, or one string split at its line ends (a string
    was written one comment per character)."""
    return tuple(header.splitlines()) if isinstance(header, str) else tuple(str(line) for line in header)


def link_names(robot: Robot) -> dict[str, str]:
    """Link name of every tool (the tool name, prefixed ``tool_`` until it collides with no chain link or
    earlier tool)."""
    reserved = {"base", "flange"} | {f"link{i}" for i in range(1, robot.n_joints + 1)}
    out: dict[str, str] = {}
    for t in robot.tools:
        name = re.sub(r"[^A-Za-z0-9_.-]", "_", t.name) or "tool"
        while name in reserved or name in out.values():
            name = f"tool_{name}"
        out[t.name] = name
    return out


def robot_to_urdf(robot: Robot, header: list[str] | tuple[str, ...] = ()) -> str:
    """URDF text of a robot's kinematics at its file's values.

    Args:
        robot: The (calibrated) robot; every tool becomes a fixed link on the flange.
        header: Comment lines written at the top (provenance).

    Returns:
        The URDF document (UTF-8 text). Joint limits are the robot file's, and so are the
        effort and velocity limits where it has them (a URDF import carries them over);
        where it has none they are written as 0 (URDF requires both attributes; fkcal does not
        know them, and a simulator or planner needs real values there), and a comment says so
        (:func:`unknown_rates_note`).
    """
    root = ET.Element("robot", name=robot.name)
    for line in header_lines(header):
        add_comment(root, line)
    for note in (compliance_note(robot), unknown_rates_note(robot)):
        if note is not None:
            add_comment(root, note)
    ET.SubElement(root, "link", name="base")
    A = link_fixed_transforms(robot)
    parent = "base"
    for i, joint in enumerate(robot.joints, start=1):
        el = ET.SubElement(root, "joint", name=f"joint{i}", type=joint.kind)
        ET.SubElement(el, "parent", link=parent)
        ET.SubElement(el, "child", link=f"link{i}")
        _origin(el, np.eye(4) if i == 1 else A[i - 2])
        ET.SubElement(el, "axis", xyz="0 0 1")
        ET.SubElement(el, "limit", lower=repr(float(joint.limits[0])), upper=repr(float(joint.limits[1])),
                      effort=_rate(joint.effort), velocity=_rate(joint.velocity))
        ET.SubElement(root, "link", name=f"link{i}")
        parent = f"link{i}"
    el = ET.SubElement(root, "joint", name="flange_joint", type="fixed")
    ET.SubElement(el, "parent", link=parent)
    ET.SubElement(el, "child", link="flange")
    _origin(el, A[-1])
    ET.SubElement(root, "link", name="flange")
    names = link_names(robot)
    for tool in robot.tools:
        el = ET.SubElement(root, "joint", name=f"{names[tool.name]}_joint", type="fixed")
        ET.SubElement(el, "parent", link="flange")
        ET.SubElement(el, "child", link=names[tool.name])
        _origin(el, tool.T_flange_tool)
        ET.SubElement(root, "link", name=names[tool.name])
    ET.indent(root, space="  ")
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"
