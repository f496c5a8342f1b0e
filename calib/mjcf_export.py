"""The calibrated robot as MJCF (MuJoCo): nested bodies, hinge/slide joints, tool sites, springs.

Bodies: ``base`` is DH frame 0, ``link{i}`` the frame joint i moves (its body pose in
the parent is A_{i-1} of :mod:`calib.frames`, its joint axis z), ``flange`` frame h at
A_h, and every tool a site on the flange (on a body of its own, ``<name>_frame``, when it
lies a hair off the flange frame, which MuJoCo's compiler would otherwise round onto it).
With ``qpos = q`` (link angles)
``mj_kinematics`` gives the rigid calibrated FK exactly.

Compliance is a joint spring, the bench's own convention (``sim/world/statics.py``):
``stiffness = 1/C`` [N m/rad]; with ``qpos_spring`` (``springref``) set to the encoder
value q, a static torque tau on the joint (``tau = -qfrc_bias``) puts the link at
``q + C tau``, the calibrated compliant model (5.17). fkcal knows no masses: every moving
body gets a placeholder inertial (say so in the file) that a user replaces with the
robot's own before simulating dynamics or gravity loads.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

from calib.frames import fmt, link_fixed_transforms, quat_wxyz_of
from calib.robot import Robot
from calib.urdf_export import add_comment, header_lines, link_names

PLACEHOLDER_MASS = 1.0  # kg
PLACEHOLDER_INERTIA = 1e-3  # kg m^2
INERTIA_NOTE = (
    f"inertials are placeholders ({PLACEHOLDER_MASS} kg, {PLACEHOLDER_INERTIA} kg m^2): fkcal identifies kinematics "
    "and compliance, not masses; put the robot's own before simulating loads"
)
SPRING_NOTE = (
    "compliant joints are springs, stiffness = 1/C [N m/rad]: set qpos_spring (springref) to the encoder value q; "
    "at static equilibrium the link sits at q + C tau with tau = -qfrc_bias (fkcal's compliance model, 5.17)"
)


def _pose(el: ET.Element, T: np.ndarray) -> None:
    el.set("pos", fmt(T[:3, 3]))
    el.set("quat", fmt(quat_wxyz_of(T[:3, :3])))


# MuJoCo's compiler takes a site within about 1e-6 m and 2e-5 rad of its body's frame as that
# frame (site_sameframe) and drops the difference; below these bounds (with a margin) a tool
# frame that is not exactly the flange's gets a body of its own.
SAMEFRAME_POSITION_M = 1e-4
SAMEFRAME_ANGLE_RAD = 1e-3


def _compiler_drops(T: np.ndarray) -> bool:
    """True when MuJoCo could take a site at ``T`` (in its body, shape (4, 4)) for the body frame
    though it is not: a small offset or rotation that is not zero."""
    p = float(np.linalg.norm(T[:3, 3]))
    angle = float(np.arccos(np.clip((np.trace(T[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)))
    small_offset = 0.0 < p < SAMEFRAME_POSITION_M
    small_turn = angle < SAMEFRAME_ANGLE_RAD and not np.array_equal(T[:3, :3], np.eye(3))
    return small_offset or small_turn


def robot_to_mjcf(robot: Robot, header: list[str] | tuple[str, ...] = ()) -> str:
    """MJCF text of a robot's kinematics and compliance at its file's values.

    Args:
        robot: The (calibrated) robot; every tool becomes a site on the ``flange`` body
            named as in :func:`calib.urdf_export.link_names`.
        header: Comment lines written at the top (provenance).

    Returns:
        The MJCF document; ``mujoco.MjModel.from_xml_string`` compiles it.
    """
    root = ET.Element("mujoco", model=robot.name)
    for line in (*header_lines(header), INERTIA_NOTE, SPRING_NOTE):
        add_comment(root, line)
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    world = ET.SubElement(root, "worldbody")
    body = ET.SubElement(world, "body", name="base")
    A = link_fixed_transforms(robot)
    for i, joint in enumerate(robot.joints, start=1):
        body = ET.SubElement(body, "body", name=f"link{i}")
        _pose(body, np.eye(4) if i == 1 else A[i - 2])
        attrs = {
            "name": f"joint{i}",
            "type": "hinge" if joint.kind == "revolute" else "slide",
            "axis": "0 0 1",
            "limited": "true",
            "range": fmt(joint.limits),
        }
        if joint.compliance and joint.C > 0:
            attrs["stiffness"] = repr(1.0 / joint.C)
        ET.SubElement(body, "joint", attrs)
        ET.SubElement(body, "inertial", pos="0 0 0", mass=repr(PLACEHOLDER_MASS),
                      diaginertia=fmt([PLACEHOLDER_INERTIA] * 3))
    flange = ET.SubElement(body, "body", name="flange")
    _pose(flange, A[-1])
    names = link_names(robot)
    site = ET.SubElement(flange, "site", name="flange")
    _pose(site, np.eye(4))
    for tool in robot.tools:
        T = tool.T_flange_tool
        if _compiler_drops(T):  # its own frame body: a body's pose is kept however small
            frame = ET.SubElement(flange, "body", name=f"{names[tool.name]}_frame")
            _pose(frame, T)
            ET.SubElement(frame, "site", name=names[tool.name], pos="0 0 0", quat="1 0 0 0")
        else:
            site = ET.SubElement(flange, "site", name=names[tool.name])
            _pose(site, T)
    ET.indent(root, space="  ")
    return ET.tostring(root, encoding="unicode") + "\n"
