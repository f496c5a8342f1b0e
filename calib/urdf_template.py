"""The calibrated robot written into the URDF it was imported from (``fkcal export --template``).

:mod:`calib.urdf_export` writes a new URDF whose links are the DH frames (``link1`` ..,
``flange``). A ROS system needs its own file back: its link and joint names (TF, MoveIt,
controllers), meshes, inertials, transmissions and every link outside the chain. This
module changes only the ``<origin>`` of the chain's joints, so that the template's links
ride on the calibrated DH frames (docs/urdf.md, "Out, into the original URDF").

Every link L_k of joint k is rigid with the frame that joint moves, F_k = frame_{k-1} Q_k:
L_k = F_k W_k at every q, with W_k constant (both move with link k about the same line).
The origin of joint k (k >= 2), which follows fixed joints after L_{k-1}, becomes

    origin_k' = origin_k W_k^-1 A_{k-1}^-1 A'_{k-1} W_k,

A the template's DH (:func:`calib.urdf_import.dh_from_axes`), A' the calibrated, and every
joint whose parent is L_h (the flange side: tools, grippers, cameras) becomes
``Delta_h origin`` with Delta_h = W_h^-1 A'_h A_h^-1 W_h. Joint axes stay as they are:
W_k^-1 Q_k(q) W_k is the template's own motion about its axis.

The document is edited with lxml (yourdfpy's XML library), which writes back what it read:
the prolog (licence comments), processing instructions, namespaces where they were declared,
attribute order and empty-element spelling; only the changed attributes differ.
"""

from __future__ import annotations

import math
import os
import re
import tempfile
from dataclasses import dataclass

import numpy as np

from calib.frames import fmt, link_fixed_transform, rot_z, rpy_of, trans
from calib.robot import Joint, Robot, Tool
from calib.urdf_export import comment_text
from calib.urdf_import import PARALLEL_TOL, UrdfError, _load, _path, _walk, dh_from_axes, urdf_fk

EXACT_TOL = 1e-9  # the robot file's nominal equals the template's DH within this [m or rad]
# A nominal further from the template's DH than these is another robot, another --base/--tip or a
# mistyped file, not an earlier calibration of this one (calibrations move mm and mrad).
PLAUSIBLE_LENGTH = 0.02  # m
PLAUSIBLE_ANGLE = 0.1  # rad
CHECK_JOINT_VECTORS = 50  # random joint vectors of the exported file's FK check
CHECK_TOL = 1e-9  # the exported FK equals the calibrated model within this [m and rad]


@dataclass(frozen=True)
class TemplateExport:
    """The result of :func:`calibrated_template_urdf`.

    Attributes:
        text: The URDF document.
        notes: One line per choice made (added tool links, a nominal from an earlier calibration).
        changed: The names of the joints whose origin was rewritten.
        deviation: Largest FK difference of the written file from the calibrated model over
            random joint values (position [m], rotation [rad]).
    """

    text: str
    notes: tuple[str, ...]
    changed: tuple[str, ...]
    deviation: tuple[float, float]


def _wrap(angle: float) -> float:
    """An angle difference in (-pi, pi] [rad]."""
    return math.remainder(angle, 2 * math.pi)


def _template_joints(kinds: list[str], params: list[tuple]) -> list[Joint]:
    """The template's DH (with Hayati's beta where the construction gave one) as joints (limits are not used)."""
    return [Joint(kind, d, theta, a, alpha, (-1.0, 1.0), beta=beta)
            for kind, (d, theta, a, alpha, beta) in zip(kinds, params, strict=True)]


def hayati_of(robot: Robot) -> frozenset[int]:
    """The joints (1-based) of the robot file with Hayati's beta: the template's construction gives them one too."""
    return frozenset(i for i, j in enumerate(robot.joints, start=1) if j.hayati)


def _check_joint_names(robot: Robot, names: list[str], source: str, base: str, tip: str,
                       key: str = "urdf_joint", error: type[Exception] = UrdfError) -> None:
    """The chain's joints are the ones the robot file was imported from (its ``urdf_joint``, or
    ``mjcf_joint`` for an MJCF template, where recorded).

    Raises:
        UrdfError (``error``): naming the first joint that differs.
    """
    for i, (joint, name) in enumerate(zip(robot.joints, names, strict=True), start=1):
        recorded = getattr(joint, key)
        if recorded is not None and recorded != name:
            raise error(f"{source}: joint {i} of the chain {base!r} -> {tip!r} is {name!r}; the robot file's "
                        f"joint {i} was imported from {recorded!r} ({key}): --base and --tip must be the import's")


def _compare_nominal(robot: Robot, template: list[Joint], source: str, names: list[str],
                     importer: str = "urdf", last_link: np.ndarray | None = None) -> list[str]:
    """Notes on the robot file's nominal against the template's DH (``importer``: "urdf" or "mjcf");
    ``last_link``: the last link an earlier export recorded (:func:`recorded_flange`), compared in
    place of the template's own construction of it.

    Raises:
        UrdfError: a joint kind, or a value beyond :data:`PLAUSIBLE_LENGTH` / :data:`PLAUSIBLE_ANGLE`.
    """
    largest = (0.0, "", 0.0, 0.0)
    h = len(template)
    for i, (mine, theirs, name) in enumerate(zip(robot.joints, template, names, strict=True), start=1):
        if mine.kind != theirs.kind:
            raise UrdfError(f"{source}: joint {i} ({name}) is {theirs.kind}; the robot file's joint {i} is {mine.kind}")
        if i == h:
            # The last link is a transform to the flange, and DH can write one in several ways: the
            # template's construction takes the flange's x from the common normal to the tip once the
            # tip is off the last axis (an earlier export's), a robot file keeps its own (theta6 -3.14
            # against -0.93 for one UR5e flange). Compared as transforms.
            A = link_fixed_transform(mine)
            B = link_fixed_transform(theirs) if last_link is None else last_link
            position = float(np.linalg.norm(A[:3, 3] - B[:3, 3]))
            turn = float(np.arccos(np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2, -1.0, 1.0)))
            if position > PLAUSIBLE_LENGTH or turn > PLAUSIBLE_ANGLE:
                raise UrdfError(
                    f"{source}: the last link (joint {name}) puts the flange {position:.3g} m / {turn:.3g} rad from "
                    f"the robot file's: --template must be the {importer.upper()} the robot file was imported from "
                    f"(fkcal import-{importer}), with the same --base and --tip. An export's own {importer.upper()} "
                    "is no such template once its tip is off the last axis (the construction then turns the flange "
                    f"frame towards the tip): export into the original {importer.upper()}, which takes a calibrated "
                    "robot file too")
            for key, diff in (("the last link's flange position [m]", position), ("the last link's flange turn "
                                                                                 "[rad]", turn)):
                if diff > largest[0]:
                    largest = (diff, key, diff, 0.0)
            continue
        pairs = [("d", mine.d, theirs.d), ("theta", mine.theta, theirs.theta), ("a", mine.a, theirs.a),
                 ("alpha", mine.alpha, theirs.alpha), ("b", mine.b or 0.0, 0.0),
                 ("beta", mine.beta or 0.0, theirs.beta or 0.0)]
        for key, value, expected in pairs:
            angle = key in ("theta", "alpha", "beta")
            diff = abs(_wrap(value - expected) if angle else value - expected)
            if diff > (PLAUSIBLE_ANGLE if angle else PLAUSIBLE_LENGTH):
                raise UrdfError(
                    f"{source}: {key}{i} = {value!r} in the robot file, {expected!r} in the template's chain "
                    f"(joint {name}): --template must be the {importer.upper()} the robot file was imported from "
                    f"(fkcal import-{importer}), with the same --base and --tip")
            if diff > largest[0]:
                largest = (diff, f"{key}{i}", value, expected)
    if largest[0] <= EXACT_TOL:
        return []
    diff, key, value, expected = largest
    what = f"{key} {diff:.3g} apart" if key.startswith("the last") else f"{key} = {value!r} against {expected!r}"
    return [f"the robot file's nominal is not the template's DH (largest difference: {what}): taken as an earlier "
            "calibration; the result's values are written into the template"]


def _origin_of(joint) -> np.ndarray:
    return np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=float)


def _set_origin(element, T: np.ndarray) -> None:
    """Write ``<origin xyz rpy>`` of a joint element (created first if the template had none)."""
    from lxml import etree

    origin = element.find("origin")
    if origin is None:
        origin = etree.Element("origin")
        origin.tail = element.text
        element.insert(0, origin)
    origin.set("xyz", fmt(T[:3, 3]))
    origin.set("rpy", fmt(rpy_of(T[:3, :3])))


def _flange_side(urdf, link: str) -> dict[str, np.ndarray]:
    """T_link_child at q = 0 of every link below ``link`` reached through fixed joints only."""
    out = {link: np.eye(4)}
    todo = [link]
    while todo:
        parent = todo.pop()
        for j in urdf.robot.joints:
            if j.parent == parent and j.type == "fixed":
                out[j.child] = out[parent] @ _origin_of(j)
                todo.append(j.child)
    return out


def _distance(Ta: np.ndarray, Tb: np.ndarray) -> tuple[float, float]:
    """(position [m], largest rotation-matrix entry) difference of two transforms."""
    return float(np.abs(Ta[:3, 3] - Tb[:3, 3]).max()), float(np.abs(Ta[:3, :3] - Tb[:3, :3]).max())


def _close(Ta: np.ndarray, Tb: np.ndarray) -> bool:
    return max(_distance(Ta, Tb)) <= EXACT_TOL


def _unique(name: str, taken: set[str]) -> str:
    """``name``, or with ``_calibrated`` (then a number) added, that no link has and whose
    ``<name>_joint`` no joint has; both are then taken."""
    out, n = name, 1
    while out in taken or f"{out}_joint" in taken:
        out = f"{name}_calibrated" if n == 1 else f"{name}_calibrated_{n}"
        n += 1
    taken |= {out, f"{out}_joint"}
    return out


def _chain_frames(joints: list[Joint] | tuple[Joint, ...], q: np.ndarray) -> np.ndarray:
    """frame_{k-1} Q_k (the frame joint k moves) for k = 1..h, and frame h, at each q, shape (N, h + 1, 4, 4)."""
    N, h = q.shape
    out = np.empty((N, h + 1, 4, 4))
    A = [link_fixed_transform(j) for j in joints]
    for n in range(N):
        T = np.eye(4)
        for k, j in enumerate(joints):
            T = T @ (rot_z(q[n, k]) if j.kind == "revolute" else trans(z=q[n, k]))
            out[n, k] = T
            T = T @ A[k]
        out[n, h] = T
    return out


@dataclass(frozen=True)
class _ToolPlace:
    """Where a robot-file tool is in the template: a link of it, or a link to add on L_h."""

    link: str
    note: str | None = None


def _place_tool(tool: Tool, wanted: np.ndarray, flange_side: dict[str, np.ndarray], last: str, source: str,
                chain: str) -> _ToolPlace | None:
    """The template link of a tool whose nominal T_Lh_tool is ``wanted``; None: add one (and why).

    A tool the import recorded (``urdf_link``) must be that link, where the template's chain puts
    it; otherwise the link at its pose of the same name, else any other at its pose. The last joint's
    own link never moves with the flange (an export adds its tool beside it): a tool recorded as that
    link is found by its pose too.

    Raises:
        UrdfError: the recorded link is not on the flange side, or not at the tool's pose.
    """
    if tool.urdf_link is not None and tool.urdf_link != last:
        if tool.urdf_link not in flange_side:
            raise UrdfError(f"{source}: tool {tool.name!r} is link {tool.urdf_link!r} (urdf_link), which is not "
                            f"rigidly attached after the last joint of the chain {chain}: --tip must be the import's")
        position, rotation = _distance(flange_side[tool.urdf_link], wanted)
        if max(position, rotation) > EXACT_TOL:
            raise UrdfError(f"{source}: tool {tool.name!r} is link {tool.urdf_link!r} (urdf_link), "
                            f"{position * 1e3:.3g} mm / {rotation:.2g} rad from where the robot file puts it on the "
                            f"chain {chain}: --tip must be the import's")
        return _ToolPlace(tool.urdf_link)
    matches = [link for link, T in flange_side.items() if _close(T, wanted)]
    if tool.name in matches:  # the link it is named after (the import's default tool is --tip)
        return None if tool.name == last else _ToolPlace(tool.name)
    found = next((link for link in matches if link != last), None)
    return None if found is None else _ToolPlace(found, f"tool {tool.name!r} is taken as link {found!r} (the "
                                                        "template's link at its pose)")


def calibrated_template_urdf(
    template: str | os.PathLike,
    base: str,
    tip: str,
    robot: Robot,
    calibrated: Robot,
    header: list[str] | tuple[str, ...] = (),
    *,
    parallel_tol: float = PARALLEL_TOL,
    seed: int = 0,
    replaces: tuple[str, ...] = (),
    folder: str | os.PathLike | None = None,
    T_cmm_frame0: np.ndarray | None = None,
) -> TemplateExport:
    """The template URDF with the chain ``base`` -> ``tip`` moved to the calibrated DH values.

    Args:
        template: The URDF the robot file was imported from.
        base: The chain's base link (``fkcal import-urdf --base``).
        tip: The chain's last link (``--tip``; it places the template's flange frame).
        robot: The robot file the result was calibrated from (its tools name the frames).
        calibrated: ``robot`` with the result's values (:func:`calib.export.calibrated_robot`).
        header: Comment lines written at the top (provenance).
        parallel_tol: As ``import-urdf --parallel-tol``.
        seed: Seed of the random joint values of the FK check.
        folder: Where the document will be written; None: beside the template. Its relative
            mesh paths are rebased there.
        T_cmm_frame0: The result's device pose of DH frame 0, or None; given, a header line
            states the device pose of the template's base link (:func:`base_pose_line`).
        replaces: How the template's own comments begin that ``header`` replaces (an earlier
            export's provenance, stale now); comments directly in ``<robot>`` only.

    Returns:
        The document, notes, the rewritten joints and the FK check's largest deviation. A
        tool that is no link of the template's flange side, or is the last joint's own link
        (whose frame must stay on the axis), is added as a new fixed link.

    Raises:
        UrdfError: an unreadable template, a chain that is not the robot file's robot, or an
            exported FK that does not reproduce the calibrated model.
    """
    from lxml import etree

    source = str(template)
    urdf = _load(template)
    chain_path = _path(urdf, base, tip, source)
    T_tip, chain = _walk(chain_path, source)
    names = [cj.name for cj in chain]
    if len(chain) != robot.n_joints:
        raise UrdfError(f"{source}: the chain {base!r} -> {tip!r} has {len(chain)} moving joints "
                        f"({', '.join(names) or 'none'}); the robot file has {robot.n_joints}")
    _check_joint_names(robot, names, source, base, tip)
    T0, params, _, approximated = dh_from_axes(chain, T_tip, parallel_tol, source, hayati_of(robot))
    nominal = _template_joints([cj.kind for cj in chain], params)
    # Each moving joint's child link at q = 0 (T_base_Lk), and W_k = (T0 frame_{k-1})^-1 T_base_Lk.
    F, child_links, T_links = np.eye(4), [], []
    for j in chain_path:
        F = F @ _origin_of(j)
        if j.type != "fixed":
            child_links.append(j.child)
            T_links.append(F.copy())
    try:  # resolve_entities off: a URDF has no business pulling in other files
        tree = etree.parse(source, etree.XMLParser(resolve_entities=False))
    except (OSError, etree.XMLSyntaxError) as err:  # _load read it: only a race gets here
        raise UrdfError(f"{source}: cannot read ({err})") from None
    root = tree.getroot()
    # An earlier export recorded the last link it moved the flange side to: the template's own
    # construction of that link turns its flange frame towards an off-axis tip (theta6 -0.93 against the
    # robot file's -3.14 on a UR5e), so the record stands for it, in the robot file's DH (but for a robot
    # file imported from that export, whose tools sit in the construction's frame: record_in_use).
    frames0 = _chain_frames(nominal, np.zeros((1, len(chain))))[0]
    W = [np.linalg.solve(T0 @ frames0[k], T_links[k]) for k in range(len(chain))]
    last = child_links[-1]
    flange_side = _flange_side(urdf, last)
    recorded = record_in_use(robot, nominal[-1], recorded_flange(root, last, "link", source, UrdfError), W[-1],
                             [T for link, T in flange_side.items() if link != last])
    notes = _compare_nominal(robot, nominal, source, names, last_link=recorded)
    A = [link_fixed_transform(j) for j in nominal]
    if recorded is not None:
        A[-1] = recorded
    A_cal = [link_fixed_transform(j) for j in calibrated.joints]

    elements = {el.get("name"): el for el in root.findall("joint")}
    by_name = {j.name: j for j in urdf.robot.joints}
    changed = []
    for k in range(1, len(chain)):
        new = _origin_of(by_name[names[k]]) @ np.linalg.solve(W[k], np.linalg.solve(A[k - 1], A_cal[k - 1]) @ W[k])
        _set_origin(elements[names[k]], new)
        changed.append(names[k])
    delta = np.linalg.solve(W[-1], A_cal[-1] @ np.linalg.solve(A[-1], W[-1]))
    for j in urdf.robot.joints:
        if j.parent == last:
            _set_origin(elements[j.name], delta @ _origin_of(j))
            changed.append(j.name)

    # Tools: the template's link of each robot tool, else a new link on L_h at the calibrated pose.
    taken = {lk.name for lk in urdf.robot.links} | set(by_name)
    tool_links: dict[str, str] = {}
    for tool in robot.tools:
        wanted = np.linalg.solve(W[-1], A[-1] @ tool.T_flange_tool)  # T_Lh_tool at the template's values
        place = _place_tool(tool, wanted, flange_side, last, source, f"{base!r} -> {tip!r}")
        if place is None:
            at_last = tool.urdf_link == last or (tool.urdf_link is None and _close(flange_side[last], wanted))
            name = _unique(last if at_last else tool.name, taken)
            if at_last:
                why = f"is {last!r}, the link of the last joint, whose frame stays on the joint axis"
            elif tool.name in flange_side:
                why = f"is not at the template's link {tool.name!r}"
            else:
                why = "is no link of the template"
            place = _ToolPlace(name, f"tool {tool.name!r} {why}: added as link {name!r} (fixed on {last!r})")
            _add_link(root, name, last, np.linalg.solve(W[-1], A_cal[-1] @ tool.T_flange_tool))
        if place.note:
            notes.append(place.note)
        tool_links[tool.name] = place.link

    put_header(root, [*header, *base_pose_line(base, "link", T0, T_cmm_frame0),
                      flange_line(last, "link", A_cal[-1])], (*replaces, FLANGE_START))
    if folder is not None:
        _rebase_meshes(root, os.path.dirname(os.path.abspath(source)), os.path.abspath(folder))
    text = _serialize(tree)
    deviation = _check(text, base, names, child_links, tool_links, calibrated, T0, W, seed)
    reach = max(float(np.linalg.norm(T[:3, 3] - chain[0].point)) for T in [*T_links, T_tip])
    check_deviation(deviation, reach, robot, approximated, source, "URDF")
    return TemplateExport(text, tuple(notes), tuple(changed), deviation)


def template_files(path: str | os.PathLike) -> list[str]:
    """The mesh and texture files a URDF names by a path (relative to its folder, absolute, or ``file://``),
    for the export to refuse writing over one; ``package://`` names are left out (their package's
    folder is the ROS workspace's business).

    Args:
        path: The URDF.

    Returns:
        Their paths (none if the file does not parse).
    """
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError):
        return []
    folder = os.path.dirname(os.path.abspath(path))
    out = []
    for el in (*root.iter("mesh"), *root.iter("texture")):
        name = el.get("filename") or ""
        if name.startswith("file://"):
            name = name[len("file://"):]
        if name and "://" not in name:
            out.append(os.path.join(folder, name))
    return out


def _rebase_meshes(root, template_dir: str, folder: str) -> None:
    """Make the relative mesh and texture paths of a URDF written to ``folder`` name the files they name from
    ``template_dir`` (``package://`` and absolute names, ``file://`` ones included, stay)."""
    if template_dir == folder:
        return
    absolute = os.path.realpath(folder) != os.path.normpath(folder)  # ".." through a symlinked folder: no
    for el in (*root.iter("mesh"), *root.iter("texture")):
        name = el.get("filename") or ""
        if name and "://" not in name and not os.path.isabs(name):
            full = os.path.normpath(os.path.join(template_dir, name))
            el.set("filename", full if absolute else os.path.relpath(full, folder))


FLANGE_START = "Flange side of this export: "


def flange_line(last: str, kind: str, A_flange: np.ndarray) -> str:
    """The header line recording the last link the flange side was moved to: what is mounted on the
    last joint's ``kind`` ("link", "body") ``last`` stands where the transform ``A_flange`` (the frame
    joint h moves -> the flange, in the robot file's DH) puts it, so a later export into this file
    moves it from there (docs/urdf.md)."""
    import json

    return (f"{FLANGE_START}what is mounted on {kind} {last!r} stands where the last link A = "
            f"{json.dumps(np.asarray(A_flange, dtype=float).tolist())} (joint h's frame -> flange) puts it")


def record_in_use(robot: Robot, construction: Joint, recorded: np.ndarray | None, W_last: np.ndarray,
                  frames: list[np.ndarray]) -> np.ndarray | None:
    """The flange record that stands for the template's last link, or None for the template's own
    construction of it.

    The record is the flange frame of the robot file an earlier export wrote; a robot file imported
    from that export has the construction's flange frame instead (0.7 mrad to 1.7 rad away once the
    tip is off the last axis), and its tools sit in it. Where the robot file's last link is the
    construction and not the record, the tools tell which: the one that puts more of them at frames
    of the template's flange side (the last joint's own link or body, where any flange frame can put
    a tool, not counted). A tie keeps the record.

    Args:
        robot: The robot file.
        construction: The template's last link by the common-normal construction.
        recorded: The last link an earlier export recorded (:func:`recorded_flange`), or None.
        W_last: T_frame_Lh, the last joint's link or body in the frame joint h moves.
        frames: T_Lh_x of the flange side's links, sites and bodies but L_h itself.
    """
    if recorded is None:
        return None
    mine, A_c = link_fixed_transform(robot.joints[-1]), link_fixed_transform(construction)
    if not _close(mine, A_c) or _close(mine, recorded):
        return recorded

    def seen(A: np.ndarray) -> int:
        return sum(any(_close(np.linalg.solve(W_last, A @ t.T_flange_tool), T) for T in frames) for t in robot.tools)

    return None if seen(A_c) > seen(recorded) else recorded


def recorded_flange(root, last: str, kind: str, source: str, error: type[Exception]) -> np.ndarray | None:
    """The last link an earlier export recorded (:func:`flange_line`), or None.

    Raises:
        ``error``: a record for another link or body, or one that does not read as a rigid transform.
    """
    import json

    from lxml import etree

    for c in root:
        text = c.text.strip() if isinstance(c, etree._Comment) and c.text else ""
        if not text.startswith(FLANGE_START):
            continue
        try:
            named = text.split(f"on {kind} ", 1)[1].split(" stands", 1)[0]
            A = np.array(json.loads(text.split("last link A = ", 1)[1].split(" (joint h", 1)[0]), dtype=float)
        except (IndexError, ValueError):
            raise error(f"{source}: the comment '{text[:60]}...' does not read as fkcal's flange record; "
                        "remove it or restore it") from None
        if A.shape != (4, 4) or not np.allclose(A[:3, :3] @ A[:3, :3].T, np.eye(3), atol=1e-9):
            raise error(f"{source}: the flange record's last link is no rigid transform; remove the comment "
                        "or restore it")
        if named != repr(last):
            raise error(f"{source}: the flange record names {kind} {named}, the chain's last joint's is {last!r}: "
                        "the record is of another --tip; remove it or use that chain")
        return A
    return None


BASE_POSE_START = "The template's base "


def base_pose_line(base: str, kind: str, T_base_frame0: np.ndarray, T_cmm_frame0: np.ndarray | None) -> list[str]:
    """The header line giving the device pose of the template's base link or body: the result's
    T_cmm_base is DH frame 0's, which the import put at the base times T_base_frame0 (the audit's
    iiwa: 0.22 m apart). Empty without a device pose."""
    if T_cmm_frame0 is None:
        return []
    import json

    T = np.asarray(T_cmm_frame0, dtype=float) @ np.linalg.inv(T_base_frame0)
    return [f"{BASE_POSE_START}{kind} {base!r} in the device frame (T_cmm_base above is DH frame 0's, at {base!r} "
            f"times the import's fixed base transform): T_cmm_{kind}[{base!r}] = " + json.dumps(T.tolist())]


def put_header(root, header: list[str] | tuple[str, ...], replaces: tuple[str, ...]) -> None:
    """Comment lines at the top of the root element, an earlier export's (``replaces``: how they
    begin) removed; comments directly in the root only."""
    from lxml import etree

    if replaces:
        for stale in [c for c in root if isinstance(c, etree._Comment) and c.text.strip().startswith(replaces)]:
            root.remove(stale)
    indent = root.text if root.text and not root.text.strip() else "\n"
    for i, line in enumerate(header):
        comment = etree.Comment(comment_text(line))
        comment.tail = indent
        root.insert(i, comment)


def check_deviation(deviation: tuple[float, float], reach: float, robot: Robot, approximated: list[float],
                    source: str, kind: str) -> None:
    """Refuse an exported FK beyond the check's tolerance (and what axes taken as parallel move).

    Args:
        deviation: The FK check's largest (position [m], rotation [rad]) difference.
        reach: The chain's reach from joint 1's axis, without the tools [m].
        robot: The robot file (its tools lengthen the reach).
        approximated: The sines of the pairs taken as parallel (:func:`dh_from_axes`).
        source: The template, for the message; kind: "URDF" or "MJCF".

    Raises:
        UrdfError: the deviation is beyond the bound.
    """
    reach += max(float(np.linalg.norm(t.T_flange_tool[:3, 3])) for t in robot.tools)
    bound = max(CHECK_TOL, 4.0 * reach * sum(approximated)), max(CHECK_TOL, 2.0 * sum(approximated))
    if deviation[0] > bound[0] or deviation[1] > bound[1]:
        raise UrdfError(f"{source}: the exported {kind}'s FK differs from the calibrated model by {deviation[0]:.3g} "
                        f"m / {deviation[1]:.3g} rad (expected below {bound[0]:.1g} m / {bound[1]:.1g} rad): not "
                        "written")


def _serialize(tree) -> str:
    """The document as UTF-8 text, one line per node before and after the root (lxml keeps those
    comments and processing instructions, not the line breaks between them), with the DOCTYPE's
    internal subset (the template's entities: the body keeps its ``&name;`` references)."""
    from lxml import etree

    root = tree.getroot()
    before = [etree.tostring(n, encoding="unicode") for n in reversed(list(root.itersiblings(preceding=True)))]
    after = [etree.tostring(n, encoding="unicode") for n in root.itersiblings()]
    doctype = [tree.docinfo.doctype] if tree.docinfo.doctype else []
    if doctype and tree.docinfo.internalDTD is not None:  # entity declarations the body still refers to
        subset = re.search(r"<!DOCTYPE[^\[>]*\[.*?\]\s*>", etree.tostring(tree, encoding="unicode"), re.S)
        doctype = [subset.group()] if subset else doctype
    body = etree.tostring(root, encoding="unicode", with_tail=False)
    return "\n".join(['<?xml version="1.0" encoding="UTF-8"?>', *doctype, *before, body, *after]) + "\n"


def _add_link(root, name: str, parent: str, T: np.ndarray) -> None:
    """Append a link ``name`` on a fixed joint ``{name}_joint`` from ``parent`` with origin ``T``."""
    from lxml import etree

    indent = root.text if root.text and not root.text.strip() else "\n"
    end = root[-1].tail if len(root) else "\n"
    if len(root):
        root[-1].tail = indent
    joint = etree.SubElement(root, "joint", name=f"{name}_joint", type="fixed")
    joint.text = indent + "  "
    etree.SubElement(joint, "parent", link=parent).tail = indent + "  "
    etree.SubElement(joint, "child", link=name).tail = indent + "  "
    _set_origin(joint, T)
    joint[-1].tail = indent
    joint.tail = indent
    etree.SubElement(root, "link", name=name).tail = end


def _check(text: str, base: str, names: list[str], child_links: list[str], tool_links: dict[str, str],
           calibrated: Robot, T0: np.ndarray, W: list[np.ndarray], seed: int) -> tuple[float, float]:
    """Largest FK difference of the written document (yourdfpy) from the calibrated model (m, rad)."""
    lo, hi = calibrated.joint_limits.T
    q = np.random.default_rng(seed).uniform(np.maximum(lo, -math.pi), np.minimum(hi, math.pi),
                                            (CHECK_JOINT_VECTORS, calibrated.n_joints))
    tools = {t.name: t.T_flange_tool for t in calibrated.tools}
    links = child_links + list(tool_links.values())
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "exported.urdf")
        with open(path, "w", encoding="utf-8") as f:
            f.write(text)
        got = urdf_fk(path, base, links, tuple(names), q)
    frames = _chain_frames(calibrated.joints, q)
    want = np.concatenate([T0 @ frames[:, :-1] @ np.stack(W),
                           T0 @ frames[:, -1:] @ np.stack([tools[t] for t in tool_links])], axis=1)
    position = float(np.abs(got[..., :3, 3] - want[..., :3, 3]).max())
    rotation = float(np.abs(got[..., :3, :3] - want[..., :3, :3]).max())
    return position, rotation
