"""A serial chain of an MJCF (MuJoCo) model as a DH robot file (``fkcal import-mjcf``).

MuJoCo compiles the model; with the chain's joints at 0 (every other joint at its ``qpos0``)
``mj_kinematics`` gives each hinge or slide joint's axis as a line in the base body's frame
(``xanchor``, ``xaxis``: MuJoCo's own reading of ``pos``, ``axis``, ``ref``, defaults, frames
and the compiler's angle and Euler settings), and the common-normal construction of
:func:`calib.urdf_import.dh_from_axes` turns those lines into DH frames (docs/urdf.md, "In: URDF
to DH", and "MJCF in and out"). A body may hold several joints: MuJoCo moves it by each in turn,
the later ones about axes the earlier ones carry, which is a serial chain as well. The joint
value q is MuJoCo's ``qpos``; the FK of the robot file equals MuJoCo's at every q.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from calib.robot import MAX_ABS, MeasurementSpec
from calib.urdf_import import (
    CONTINUOUS_LIMITS,
    PARALLEL_TOL,
    ChainJoint,
    ImportedRobot,
    UrdfError,
    check_parallel_tol,
    check_travel,
    robot_from_chain,
)

LISTED_NAMES = 20  # bodies named in a message about an unknown one


class MjcfError(UrdfError):
    """An MJCF that cannot be read, or a chain that is not a serial hinge/slide chain."""


@dataclass(frozen=True)
class MjcfChain:
    """The chain ``base`` -> ``tip`` of a compiled model.

    Attributes:
        model: The compiled ``mujoco.MjModel``.
        base: The base body's id.
        bodies: The bodies below ``base`` down to the tip, in order (ids).
        joints: The moving joints on them, base to tip (ids).
    """

    model: Any  # mujoco.MjModel (imported where used)
    base: int
    bodies: tuple[int, ...]
    joints: tuple[int, ...]


def load_mjcf(path: str | os.PathLike):
    """The compiled model of an MJCF file (includes, meshes and defaults resolved by MuJoCo), with
    every body as written (the compiler's ``fusestatic`` off: fusing changes no pose).

    Raises:
        MjcfError: a missing or unreadable file, or one MuJoCo does not compile (its message).
    """
    source = str(path)
    if not os.path.exists(source):
        raise MjcfError(f"{source}: file not found")
    if os.path.isdir(source):
        raise MjcfError(f"{source}: is a folder; expected an MJCF file")
    try:
        spec = spec_from_file(source)
        spec.compiler.fusestatic = False  # every body as written: a fused one would vanish or move its children
        model = spec.compile()
    except (ValueError, OSError) as err:
        raise MjcfError(f"{source}: not a model MuJoCo compiles ({' '.join(str(err).split())})") from None
    try:  # MuJoCo keeps a name's bytes as written and its Python names are UTF-8
        model.names.decode("utf-8")
    except UnicodeDecodeError as err:  # an ISO-8859-1 file: an internal error (the import audit)
        bad = model.names[max(err.start - 20, 0):err.end].split(b"\0")[-1].decode("utf-8", errors="replace")
        raise MjcfError(f"{source}: a name is not UTF-8 ({bad!r}...): MuJoCo reads an MJCF's names as UTF-8 "
                        "bytes whatever its XML declaration says; save the file as UTF-8") from None
    # A non-finite pose compiles (MuJoCo keeps inf and nan): refused here, naming the element, before the
    # chain's transforms print numpy warnings and fail on "joint d" (the review audit).
    for table, kind, name_of in ((("body_pos", "body_quat"), "body", model.body),
                                 (("jnt_pos", "jnt_axis"), "joint", model.joint),
                                 (("site_pos", "site_quat"), "site", model.site)):
        for attr in table:
            bad = np.flatnonzero(~np.isfinite(getattr(model, attr)).all(axis=1))
            if bad.size:
                label = name_of(int(bad[0])).name or f"#{int(bad[0])}"
                raise MjcfError(f"{source}: {kind} {label!r}: its {attr.split('_')[1]} is not finite "
                                f"({getattr(model, attr)[bad[0]].tolist()}); expected finite numbers")
    return model


def spec_from_file(path: str):
    """The MjSpec of an MJCF file whatever its name ends in: MuJoCo 4 picks a file's decoder by its
    extension and has none for ``.mjcf`` (the name ``fkcal export --format mjcf`` suggests), though
    ``MjModel.from_xml_path`` reads it; such a file is parsed from its text, its includes and assets
    found from its folder as MuJoCo finds them.

    Raises:
        ValueError, OSError: MuJoCo's, or the file's.
    """
    import mujoco

    if path.endswith(".xml"):  # (".XML" has no decoder either)
        return mujoco.MjSpec.from_file(path)
    with open(path, "rb") as f:  # a byte that is no UTF-8 fails to encode for MuJoCo: a ValueError
        text = f.read().decode("utf-8", errors="surrogateescape")
    spec = mujoco.MjSpec.from_string(text, include=include_files(path) or None)
    spec.modelfiledir = os.path.dirname(os.path.abspath(path))
    return spec


def include_files(source: str, folder: str | None = None) -> dict[str, bytes]:
    """Every file ``<include>``d by an MJCF (and by those), keyed as written, for MjSpec.from_string.

    MuJoCo reads every include path, nested ones too, from the main file's folder.

    Args:
        source: The MJCF's path; or, with ``folder``, its text.
        folder: The folder the text would stand in; None: ``source`` is a path.
    """
    import xml.etree.ElementTree as ET

    if folder is None:
        folder = os.path.dirname(os.path.abspath(source))
        try:
            with open(source, "rb") as f:
                source = f.read().decode("utf-8", errors="replace")
        except OSError:
            return {}
    out: dict[str, bytes] = {}
    todo = [source]
    while todo:
        try:
            root = ET.fromstring(todo.pop())
        except ET.ParseError:
            continue
        for inc in root.iter("include"):
            name = inc.get("file")
            if name and name not in out:
                try:  # normpath: the folder may not exist yet, and ".." must not pass through it
                    with open(os.path.normpath(os.path.join(folder, name)), "rb") as f:
                        out[name] = f.read()
                except OSError:
                    continue
                todo.append(out[name].decode("utf-8", errors="replace"))
    return out


def model_files(path: str | os.PathLike) -> list[str]:
    """Every file an MJCF reads besides itself, as MuJoCo finds them: its ``<include>``d files and
    its assets' (meshes, height fields and skins under the compiler's ``meshdir``, textures under
    ``texturedir``): inputs a command's outputs must not replace.

    Args:
        path: The MJCF.

    Returns:
        Their paths (those MuJoCo cannot parse the model to find are left out).
    """
    folder = os.path.dirname(os.path.abspath(path))
    files = [os.path.join(folder, name) for name in include_files(str(path))]
    try:
        spec = spec_from_file(str(path))
    except (ValueError, OSError):
        return files
    mesh_dir, texture_dir = os.path.join(folder, spec.meshdir), os.path.join(folder, spec.texturedir)
    for items, where in ((spec.meshes, mesh_dir), (spec.hfields, mesh_dir), (spec.skins, mesh_dir),
                         (spec.textures, texture_dir)):
        for item in items:
            names = [item.file, *getattr(item, "cubefiles", ())]
            files += [os.path.join(where, name) for name in names if name]  # an absolute name stays as it is
    return files


def _body(model, name: str, option: str, source: str) -> int:
    import mujoco

    k = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if k < 0:
        names = sorted(n for n in (model.body(i).name for i in range(model.nbody)) if n)
        shown = ", ".join(names[:LISTED_NAMES]) + (" ..." if len(names) > LISTED_NAMES else "")
        raise MjcfError(f"{source}: {option} {name!r} is not a body of this model; bodies: {shown or 'none named'}")
    return k


def _joint_name(model, j: int) -> str:
    return model.joint(j).name or f"joint #{j}"


def _bodies_between(model, base: int, body: int, source: str, label: str) -> list[int]:
    """The bodies below ``base`` down to ``body``, in order."""
    out = []
    cur = body
    while cur != base:
        if cur == 0:
            raise MjcfError(f"{source}: {label} is not below --base {model.body(base).name!r} in the body tree")
        out.append(cur)
        cur = int(model.body_parentid[cur])
    return out[::-1]


def _moving_joints(model, bodies: list[int], source: str) -> list[int]:
    """The joints of ``bodies``, base to tip.

    Raises:
        MjcfError: a ball or free joint.
    """
    import mujoco

    out = []
    for b in bodies:
        for j in range(int(model.body_jntadr[b]), int(model.body_jntadr[b]) + int(model.body_jntnum[b])):
            kind = int(model.jnt_type[j])
            if kind not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                what = "free" if kind == int(mujoco.mjtJoint.mjJNT_FREE) else "ball"
                raise MjcfError(f"{source}: joint {_joint_name(model, j)!r} (body {model.body(b).name!r}) is a {what} "
                                "joint; expected hinge or slide joints on the chain")
            out.append(j)
    return out


def _check_constraints(model, joints: list[int], bodies: list[int], source: str) -> None:
    """No active equality constraint couples a chain joint or closes a loop on a chain body.

    Raises:
        MjcfError: naming the constraint.
    """
    import mujoco

    eq = mujoco.mjtEq
    for e in range(model.neq):
        if not model.eq_active0[e]:
            continue
        kind = int(model.eq_type[e])
        objects = {int(model.eq_obj1id[e]), int(model.eq_obj2id[e])} - {-1}
        label = model.equality(e).name or f"#{e}"
        if kind == int(eq.mjEQ_JOINT) and objects & set(joints):
            raise MjcfError(f"{source}: equality {label!r} couples joint "
                            f"{_joint_name(model, min(objects & set(joints)))!r}; fkcal needs independent joints")
        if kind in (int(eq.mjEQ_CONNECT), int(eq.mjEQ_WELD)):
            # Written with sites (site1/site2) the constraint ties the sites' bodies: a closed chain too
            # (MuJoCo reports the object type site; it was imported as a serial chain: the import audit).
            on = ({int(model.site_bodyid[o]) for o in objects}
                  if int(model.eq_objtype[e]) == int(mujoco.mjtObj.mjOBJ_SITE) else objects)
            if on & set(bodies):
                raise MjcfError(f"{source}: equality {label!r} ties body {model.body(min(on & set(bodies))).name!r} "
                                "of the chain to another: a closed chain, not a serial one")
        if kind == int(eq.mjEQ_TENDON) and any(_tendon_touches(model, t, joints, bodies) for t in objects):
            raise MjcfError(f"{source}: equality {label!r} constrains a tendon over joints or bodies of the chain; "
                            "fkcal needs independent joints")


def _tendon_touches(model, tendon: int, joints: list[int], bodies: list[int]) -> bool:
    """Whether a tendon wraps a joint of the chain, or a site or geom on one of its bodies."""
    import mujoco

    wrap = mujoco.mjtWrap
    start = int(model.tendon_adr[tendon])
    for w in range(start, start + int(model.tendon_num[tendon])):
        kind, obj = int(model.wrap_type[w]), int(model.wrap_objid[w])
        if kind == int(wrap.mjWRAP_JOINT) and obj in joints:
            return True
        if kind == int(wrap.mjWRAP_SITE) and int(model.site_bodyid[obj]) in bodies:
            return True
        if kind in (int(wrap.mjWRAP_SPHERE), int(wrap.mjWRAP_CYLINDER)) and int(model.geom_bodyid[obj]) in bodies:
            return True
    return False


def chain_of(model, base: str, tip: str, source: str) -> MjcfChain:
    """The chain ``base`` -> ``tip`` (body names) of a compiled model.

    Raises:
        MjcfError: unknown bodies, a tip not below the base, a ball or free joint on the
            path, a constraint on it, or no moving joint.
    """
    b0, b1 = _body(model, base, "--base", source), _body(model, tip, "--tip", source)
    bodies = _bodies_between(model, b0, b1, source, f"--tip {tip!r}")
    joints = _moving_joints(model, bodies, source)
    if not joints:
        raise MjcfError(f"{source}: no moving joint between {base!r} and {tip!r}")
    _check_constraints(model, joints, bodies, source)
    return MjcfChain(model, b0, tuple(bodies), tuple(joints))


def _pose(xpos: np.ndarray, xmat: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(xmat, dtype=float).reshape(3, 3)
    T[:3, 3] = xpos
    return T


def place(chain: MjcfChain, data, q: np.ndarray) -> np.ndarray:
    """Put the chain's joints at ``q`` (every other joint at ``qpos0``) and run ``mj_kinematics``.

    Args:
        chain: The chain (:func:`chain_of`).
        data: A ``mujoco.MjData`` of the chain's model.
        q: The chain's joint values, shape (h,) [rad or m].

    Returns:
        T_base_world, shape (4, 4).
    """
    import mujoco

    model = chain.model
    data.qpos[:] = model.qpos0
    data.qpos[model.jnt_qposadr[list(chain.joints)]] = q
    mujoco.mj_kinematics(model, data)
    return np.linalg.inv(_pose(data.xpos[chain.base], data.xmat[chain.base]))


def frame_poses(chain: MjcfChain, frames: list[tuple[str, int]], q: np.ndarray) -> np.ndarray:
    """T_base_frame by MuJoCo's ``mj_kinematics`` at each joint vector.

    Args:
        chain: The chain (:func:`chain_of`).
        frames: ("body" | "site" | "camera", id) of the frames wanted.
        q: The chain's joint values, shape (N, h) [rad or m]; every other joint at ``qpos0``.

    Returns:
        Shape (N, len(frames), 4, 4).
    """
    import mujoco

    data = mujoco.MjData(chain.model)
    out = np.empty((q.shape[0], len(frames), 4, 4))
    cameras = any(kind == "camera" for kind, _ in frames)
    for k, qk in enumerate(q):
        T_base_world = place(chain, data, qk)
        if cameras:  # mj_kinematics leaves cam_xpos/cam_xmat alone: mj_camlight computes them
            mujoco.mj_camlight(chain.model, data)
        for n, (kind, i) in enumerate(frames):
            if kind == "site":
                T = _pose(data.site_xpos[i], data.site_xmat[i])
            elif kind == "camera":
                T = _pose(data.cam_xpos[i], data.cam_xmat[i])
            else:
                T = _pose(data.xpos[i], data.xmat[i])
            out[k, n] = T_base_world @ T
    return out


def joint_lines(chain: MjcfChain, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The chain's joint axes as lines in the base body's frame at each joint vector.

    Args:
        chain: The chain (:func:`chain_of`).
        q: Joint values, shape (N, h) [rad or m].

    Returns:
        Points on the axes (``xanchor``) and unit directions (``xaxis``), each shape (N, h, 3).
    """
    import mujoco

    data = mujoco.MjData(chain.model)
    joints = list(chain.joints)
    points, axes = np.empty((len(q), len(joints), 3)), np.empty((len(q), len(joints), 3))
    for k, qk in enumerate(q):
        T = place(chain, data, qk)
        points[k] = data.xanchor[joints] @ T[:3, :3].T + T[:3, 3]
        axes[k] = data.xaxis[joints] @ T[:3, :3].T
    return points, axes


def tool_frame(chain: MjcfChain, name: str, frame: str, source: str) -> tuple[str, int]:
    """("site" | "body", id) of the frame ``--tool name=frame``: a site, else a body, rigid after the
    last joint of the chain.

    Raises:
        MjcfError: no such site or body, or one that other joints move.
    """
    import mujoco

    model = chain.model
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, frame)
    if site >= 0:
        kind, k, body = "site", site, int(model.site_bodyid[site])
    else:
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, frame)
        if body < 0:
            raise MjcfError(f"{source}: --tool {name}={frame}: {frame!r} is no site or body of this model")
        kind, k = "body", body
    bodies = _bodies_between(model, chain.base, body, source, f"--tool {name}={frame}")
    if tuple(_moving_joints(model, bodies, source)) != chain.joints:
        raise MjcfError(f"{source}: tool {kind} {frame!r} is not rigidly attached after the last joint "
                        f"({_joint_name(model, chain.joints[-1])}) of the chain")
    return kind, k


def _chain_joints(chain: MjcfChain, source: str) -> list[ChainJoint]:
    """The chain's joints at q = 0 as axis lines in the base body's frame."""
    import mujoco

    model = chain.model
    points, axes = joint_lines(chain, np.zeros((1, len(chain.joints))))
    out = []
    for j, point, axis in zip(chain.joints, points[0], axes[0], strict=True):
        name = _joint_name(model, j)
        hinge = int(model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE)
        if model.jnt_limited[j]:
            limits = (float(model.jnt_range[j, 0]), float(model.jnt_range[j, 1]))
            if not all(math.isfinite(v) and abs(v) <= MAX_ABS for v in limits) or not limits[0] < limits[1]:
                raise MjcfError(f"{source}: joint {name!r}: range {limits[0]:g} {limits[1]:g} must be finite and "
                                "ordered (lower < upper)")
            continuous = False
            check_travel("revolute" if hinge else "prismatic", limits, f"{source}: joint {name!r}: range")
        elif hinge:
            limits, continuous = CONTINUOUS_LIMITS, True
        else:
            raise MjcfError(f"{source}: slide joint {name!r} has no range; give its travel (range=\"lo hi\", "
                            "limited) in the MJCF")
        out.append(ChainJoint(name, "revolute" if hinge else "prismatic", point, axis / np.linalg.norm(axis),
                              limits, continuous, stiffness=float(model.jnt_stiffness[j]) if hinge else 0.0))
    return out


def import_mjcf(
    path: str | os.PathLike,
    base: str,
    tip: str,
    tools: dict[str, str] | None = None,
    *,
    name: str | None = None,
    extended: bool = False,
    compliance: tuple[int, ...] = (),
    measurement: MeasurementSpec | None = None,
    parallel_tol: float = PARALLEL_TOL,
    hayati: bool = False,
) -> tuple[ImportedRobot, MjcfChain, list[tuple[str, int]]]:
    """Convert the chain ``base`` -> ``tip`` (body names) of an MJCF to a DH robot.

    Args:
        path: The MJCF file.
        base: The body the robot base is (the DH chain starts at its first moving joint).
        tip: The body at the end of the chain; its frame is the default tool.
        tools: Tool name -> a site, else a body, rigidly attached after the last joint;
            None or empty: one tool, named after ``tip``, at the tip body.
        name: Robot name (default: the model's).
        extended, compliance, measurement, parallel_tol, hayati: As for
            :func:`calib.urdf_import.import_urdf`.

    Returns:
        The imported robot (``joint_names`` are MuJoCo's), the chain, and each tool's frame
        (("site" | "body", id), for :func:`frame_poses`).

    Raises:
        MjcfError: unreadable file, unknown bodies, a non-serial path, unsupported joints,
            nearly parallel axes outside ``parallel_tol``.
    """
    source = str(path)
    check_parallel_tol(parallel_tol)
    model = load_mjcf(path)
    chain = chain_of(model, base, tip, source)
    joints = _chain_joints(chain, source)
    frames = [tool_frame(chain, t, f, source) for t, f in (tools or {tip: tip}).items()]
    T_tip, *T_tools = frame_poses(chain, [("body", chain.bodies[-1]), *frames], np.zeros((1, len(chain.joints))))[0]
    tool_frames = {t: (T_tools[k], f) for k, (t, f) in enumerate((tools or {tip: tip}).items())}
    imported = robot_from_chain(joints, T_tip, tool_frames, name or _model_name(path), source, extended=extended,
                                compliance=compliance, measurement=measurement, parallel_tol=parallel_tol,
                                urdf_names=False, hayati=hayati)
    return imported, chain, frames


def _model_name(path) -> str:
    """The ``<mujoco model="...">`` name, else the file's stem."""
    import xml.etree.ElementTree as ET

    try:
        value = ET.parse(path).getroot().get("model")
    except (ET.ParseError, OSError):
        value = None
    return value or os.path.splitext(os.path.basename(str(path)))[0] or "robot"
