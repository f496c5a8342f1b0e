"""The MuJoCo model of a robot's *true* geometry, built with ``mujoco.MjSpec``.

Bodies are the true DH frames: body ``link{i}_link`` sits at the constant part
``Tz(d) Rz(theta) Tx(a) Rx(alpha) [Ty(b) Ry(beta)]`` of link i in its parent, and its joint
``joint{i}_joint`` turns (or slides) about the parent's z axis, expressed in the child's
coordinates, so that MuJoCo's kinematics composes ``Rz(q) A_i`` exactly as (5.7) -- but
with its own code. Compliant joints are joint springs: stiffness 1/C and ``springref`` the
motor-side (encoder) angle, set per pose by :mod:`sim.world.statics`. Tools are sites on the
flange, the payload a body welded to it whose mass is set per pose, the measuring device
a site in the world. World frame = robot base frame.

Link shapes: the primitives a world declares per link (``[[link]] geom``, in the link's DH
frame, named ``link{i}_geom{k}``), else capsules along the link's DH offsets. The device is
its lens housing and scan head when the world declares ``[device.lens]``, else a small
cylinder. Robot geoms are in ``ROBOT_GROUP`` (they occlude a tracker's line of sight),
the device's in ``DEVICE_GROUP``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from calib.parameters import ParameterLayout
from calib.robot import Robot
from sim.world.world import LINK_RGBA, Lens, Link, World

ROBOT_GROUP = 1  # geoms that occlude the line of sight
DEVICE_GROUP = 2
TOOL_GEOM = "tool_geom"  # the tool's mesh (or shaft) at the flange
LENS_GEOM, HEAD_GEOM = "lens_housing", "scan_head"  # the device's body when it has a lens


def site_name(tool_name: str) -> str:
    return tool_name.replace("-", "_") + "_site"


def _quat(R: np.ndarray) -> list[float]:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return [float(w), float(x), float(y), float(z)]


def link_transform(beta_kin: np.ndarray, robot: Robot, i: int) -> np.ndarray:
    """Constant part A_i of link i (1-based) from a kinematic parameter vector, (4, 4)."""
    idx = ParameterLayout.for_robot(robot).index
    d, theta, a, alpha = (beta_kin[idx[f"{k}{i}"]] for k in ("d", "theta", "a", "alpha"))
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    A = np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1.0]])
    if robot.joints[i - 1].beta is not None:  # extended last link (Ty(b) Ry(beta)) or Hayati's Ry(beta)
        E = np.eye(4)
        E[:3, :3] = Rotation.from_euler("y", beta_kin[idx[f"beta{i}"]]).as_matrix()
        E[1, 3] = beta_kin[idx[f"b{i}"]] if robot.joints[i - 1].extended else 0.0
        A = A @ E
    return A


@dataclass(frozen=True)
class SceneModel:
    """A compiled scene and what the simulation needs to address in it."""

    spec: mujoco.MjSpec
    model: mujoco.MjModel
    joint_ids: np.ndarray  # (h,)
    qpos_adr: np.ndarray  # (h,)
    dof_adr: np.ndarray  # (h,)
    site_ids: np.ndarray  # (n_tools,)
    payload_body: int
    device_site: int
    flange_body: int
    hidden_qpos_adr: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))  # bending joints
    hidden_dof_adr: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    hidden_stiffness: np.ndarray = field(default_factory=lambda: np.zeros(0))  # [N m/rad]
    prescribed_qpos_adr: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))  # error motions


def build_spec(robot: Robot, world: World, beta_true: np.ndarray, T_flange_tools: np.ndarray) -> mujoco.MjSpec:
    """The MjSpec of the true world.

    Args:
        robot: Robot description (kinds, tool names).
        world: The world (inertias, stiffness, payload, device pose).
        beta_true: True full parameter vector (only the kinematic part is used here).
        T_flange_tools: True tool transforms (mount errors included), (n_tools, 4, 4).
    """
    spec = mujoco.MjSpec()
    spec.modelname = f"{robot.name} (true world)"
    spec.compiler.degree = False  # every angle below is in radians
    spec.option.gravity = world.gravity
    spec.worldbody.add_light(pos=[0, 0, 3.0], dir=[0, 0, -1.0])
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.1], rgba=[0.9, 0.9, 0.9, 1], group=0,
                            contype=0, conaffinity=0)
    parent = spec.worldbody
    for i, joint in enumerate(robot.joints, start=1):
        A = link_transform(beta_true, robot, i)
        RA, tA = A[:3, :3], A[:3, 3]
        body = parent.add_body(name=f"link{i}_link", pos=tA.tolist(), quat=_quat(RA))
        axis = RA.T @ np.array([0, 0, 1.0])
        anchor = -RA.T @ tA  # the parent's origin, on the joint axis
        # The robot file's limits, as a model of the robot states them: design --gravity and
        # import-mjcf read a slide joint's travel from here (audit O). Limits add no force to the
        # statics (tau is -qfrc_bias).
        kwargs = dict(name=f"joint{i}_joint", axis=axis.tolist(), pos=anchor.tolist(), range=list(joint.limits),
                      limited=mujoco.mjtLimited.mjLIMITED_TRUE)
        if joint.kind == "revolute":
            C = world.compliance[i - 1]
            body.add_joint(type=mujoco.mjtJoint.mjJNT_HINGE, stiffness=1.0 / C if C > 0 else 0.0, **kwargs)
        else:
            body.add_joint(type=mujoco.mjtJoint.mjJNT_SLIDE, **kwargs)
        link = world.links[i - 1]
        body.explicitinertial = True
        body.mass = link.mass
        body.ipos = link.com.tolist()
        body.inertia = link.inertia.tolist()
        if link.shapes:
            _add_shapes(body, i, link)
        else:
            _add_dh_capsules(body, link, anchor, axis)
        parent = _bending_bodies(body, i, world)
    flange = parent
    un = world.unmodeled
    if un.holder_mass_kg > 0:  # a heavier SMR holder: a permanent payload-like load on the wrist
        holder = flange.add_body(name="holder_link")
        holder.explicitinertial = True
        holder.mass = un.holder_mass_kg
        holder.ipos = (un.holder_com if un.holder_com is not None else np.zeros(3)).tolist()
        holder.inertia = [1e-4, 1e-4, 1e-4]
    if world.tool_mesh is not None and world.assets_dir is not None:
        # Mesh paths stay relative ("assets/<file>") so that scene.xml is portable.
        spec.modelfiledir = str(world.assets_dir.parent)
        spec.meshdir = "assets"
        spec.add_mesh(name="tool_mesh", file=world.tool_mesh)
        flange.add_geom(name=TOOL_GEOM, type=mujoco.mjtGeom.mjGEOM_MESH, meshname="tool_mesh", group=ROBOT_GROUP,
                        rgba=[0.75, 0.75, 0.8, 1], contype=0, conaffinity=0)
    elif world.tool_shaft is not None:
        length, radius = world.tool_shaft
        flange.add_geom(name=TOOL_GEOM, type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0, 0, -length],
                        size=[radius, 0, 0], group=ROBOT_GROUP, rgba=[0.75, 0.75, 0.8, 1], contype=0, conaffinity=0)
    for t, tool in enumerate(robot.tools):
        T = T_flange_tools[t]
        flange.add_site(name=site_name(tool.name), pos=T[:3, 3].tolist(), quat=_quat(T[:3, :3]), size=[0.006, 0, 0],
                        rgba=[0.2, 0.4, 1.0, 1])
    payload = flange.add_body(name="payload_link", pos=world.payload_xyz.tolist())
    payload.explicitinertial = True
    payload.ipos = [0.0, 0.0, 0.0]  # the mass at the body origin: unset, MuJoCo puts it at pos again (2 xyz)
    payload.mass = 1e-6  # set per pose
    payload.inertia = [1e-9, 1e-9, 1e-9]
    T_world_cmm = np.linalg.inv(world.T_cmm_base)
    device = spec.worldbody.add_body(name="device_link", pos=T_world_cmm[:3, 3].tolist(),
                                     quat=_quat(T_world_cmm[:3, :3]))
    device.add_site(name="device_site", size=[0.01, 0, 0])
    if world.lens is None:
        device.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.004, 0.004, 0], group=DEVICE_GROUP,
                        rgba=[0.2, 0.2, 0.2, 1], contype=0, conaffinity=0)
    else:
        _add_lens(device, world.lens)
    return spec


def _add_dh_capsules(body, link: Link, anchor: np.ndarray, axis: np.ndarray) -> None:
    """The default link shape: along the parent's z axis by d (from the anchor), then to the origin."""
    corner = anchor + axis * float(np.dot(-anchor, axis))
    for a_pt, b_pt in ((anchor, corner), (corner, np.zeros(3))):
        if np.linalg.norm(b_pt - a_pt) > 2e-3:  # skip slivers left by deviations
            body.add_geom(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[*a_pt, *b_pt], size=[link.radius, 0, 0],
                          group=ROBOT_GROUP, rgba=list(LINK_RGBA), contype=0, conaffinity=0)


_GEOM_TYPES = {"capsule": mujoco.mjtGeom.mjGEOM_CAPSULE, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
               "box": mujoco.mjtGeom.mjGEOM_BOX, "sphere": mujoco.mjtGeom.mjGEOM_SPHERE}


def shape_geom_name(i: int, k: int) -> str:
    """Name of the k-th (0-based) declared shape of link i (1-based) in the scene."""
    return f"link{i}_geom{k}"


def _add_shapes(body, i: int, link: Link) -> None:
    """The declared primitives of link i (``[[link.geom]]``), in its DH frame = the body frame."""
    for k, shape in enumerate(link.shapes):
        size = [*shape.size, 0.0, 0.0][:3]
        placed = ("fromto", shape.fromto) if shape.fromto is not None else ("pos", shape.pos)
        place = {placed[0]: np.asarray(placed[1]).tolist()}
        body.add_geom(name=shape_geom_name(i, k), type=_GEOM_TYPES[shape.kind], size=size, group=ROBOT_GROUP,
                      rgba=shape.rgba.tolist(), contype=0, conaffinity=0, **place)


def _add_lens(device, lens: Lens) -> None:
    """The objective's housing and the scan head behind it, in the device frame {m}."""
    x, y = lens.focus_m[:2]
    top = lens.face_z_m - lens.length_m
    device.add_geom(name=LENS_GEOM, type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                    pos=[x, y, lens.face_z_m - lens.length_m / 2], size=[lens.diameter_m / 2, lens.length_m / 2, 0],
                    group=DEVICE_GROUP, rgba=[0.15, 0.15, 0.15, 1], contype=0, conaffinity=0)
    device.add_geom(name=HEAD_GEOM, type=mujoco.mjtGeom.mjGEOM_BOX, pos=[x, y, top - lens.head_size_m[2] / 2],
                    size=(lens.head_size_m / 2).tolist(), group=DEVICE_GROUP, rgba=[0.85, 0.85, 0.85, 1],
                    contype=0, conaffinity=0)


def _bending_bodies(body, i: int, world: World):
    """Hidden joints inside link i (thesis-like preset): one massless body per bending hinge
    (compliant, solved in the statics) and per error motion (prescribed), at the identity
    pose in the link frame, so the kinematics are the link's own until the link bends or
    the error motion moves it. Returns the body that carries the rest of the chain."""
    carrier = body
    for k, b in enumerate(bend for bend in world.unmodeled.bending if bend.link == i):
        child = carrier.add_body(name=f"link{i}_bend{k}_link")
        child.explicitinertial = True
        child.ipos = [0.0, 0.0, 0.0]
        child.mass = 1e-6
        child.inertia = [1e-9, 1e-9, 1e-9]
        axis = b.axis / np.linalg.norm(b.axis)
        child.add_joint(name=f"link{i}_bend{k}_joint", type=mujoco.mjtJoint.mjJNT_HINGE, axis=axis.tolist(),
                        pos=b.pos.tolist(), stiffness=b.stiffness)
        carrier = child
    for k, e in enumerate(em for em in world.unmodeled.error_motions if em.link == i):
        child = carrier.add_body(name=f"link{i}_err{k}_link")
        child.explicitinertial = True
        child.ipos = [0.0, 0.0, 0.0]
        child.mass = 1e-6
        child.inertia = [1e-9, 1e-9, 1e-9]
        kind = mujoco.mjtJoint.mjJNT_SLIDE if e.kind == "slide" else mujoco.mjtJoint.mjJNT_HINGE
        child.add_joint(name=f"link{i}_err{k}_joint", type=kind, axis=(e.axis / np.linalg.norm(e.axis)).tolist(),
                        pos=e.pos.tolist())
        carrier = child
    return carrier


def compile_scene(robot: Robot, world: World, beta_true: np.ndarray, T_flange_tools: np.ndarray) -> SceneModel:
    spec = build_spec(robot, world, beta_true, T_flange_tools)
    model = spec.compile()
    h = robot.n_joints
    joint_ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"joint{i}_joint")
                          for i in range(1, h + 1)])
    site_ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site_name(t.name)) for t in robot.tools])
    return SceneModel(
        spec=spec,
        model=model,
        joint_ids=joint_ids,
        qpos_adr=model.jnt_qposadr[joint_ids].copy(),
        dof_adr=model.jnt_dofadr[joint_ids].copy(),
        site_ids=site_ids,
        payload_body=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "payload_link"),
        device_site=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "device_site"),
        flange_body=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"link{h}_link"),
        **_hidden_joints(model, joint_ids),
    )


def _hidden_joints(model: mujoco.MjModel, joint_ids: np.ndarray) -> dict:
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)]
    bend = np.array([j for j, n in enumerate(names) if "_bend" in n], dtype=int)
    err = np.array([j for j, n in enumerate(names) if "_err" in n], dtype=int)  # in build order
    out: dict[str, np.ndarray] = {}
    if bend.size:
        out.update(hidden_qpos_adr=model.jnt_qposadr[bend].copy(), hidden_dof_adr=model.jnt_dofadr[bend].copy(),
                   hidden_stiffness=model.jnt_stiffness[bend].copy())
    if err.size:
        out.update(prescribed_qpos_adr=model.jnt_qposadr[err].copy())
    return out
