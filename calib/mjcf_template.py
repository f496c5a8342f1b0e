"""The calibrated robot written into the MJCF it was imported from (``fkcal export --format mjcf --template``).

The MuJoCo counterpart of :mod:`calib.urdf_template` (docs/urdf.md, "MJCF in and out"). A
MuJoCo user needs the own model back: its body, joint and actuator names, meshes, inertials,
defaults, contacts, sensors and every body outside the chain. Only two kinds of pose change:

* the body holding chain joint k (k = 2..h) gets ``pos``/``quat`` so that it rides on the
  calibrated DH frame: with L_b = F_k W_b (F_k the frame joint k moves, W_b constant, both
  rigid with link k and turning about the same line), its pose in its parent (a body riding
  on joint k-1) is ``W_p^-1 A'_{k-1} Q_k(ref_k) W_b`` (``ref``: the joint value at which the
  XML gives the body's pose), which is ``P W_b^-1 Q_k(ref_k)^-1 A_{k-1}^-1 A'_{k-1}
  Q_k(ref_k) W_b`` for its old pose P: the URDF template's rule at ref = 0;
* every site, camera, light and child body of the last joint's body (the flange side: tools,
  a gripper, a wrist camera or lamp) becomes ``Delta_h P`` with ``Delta_h = W_h^-1 A'_h A_h^-1 W_h``.

Joint ``pos``/``axis`` stay as written (they are constant in the body's frame), and so do
geoms and inertials. The poses are read from MuJoCo's compiled model (its reading of euler,
axisangle, xyaxes, zaxis, the compiler's angle and Euler settings) and written as ``pos`` and
``quat`` with 17 significant digits, the other orientation attributes of an edited element
removed. MuJoCo's own XML writer is not used: it keeps 6 significant digits (~1e-7 m).

Compliance is not written into the template's joints: a stiffness would change the user's
dynamics (it pulls towards ``springref``); the identified C is in a comment, as in a URDF.
"""

from __future__ import annotations

import os

import numpy as np

from calib.frames import fmt, link_fixed_transform, quat_wxyz_of, rot_z, trans
from calib.mjcf_import import MjcfError, _chain_joints, chain_of, frame_poses, include_files, load_mjcf
from calib.robot import Robot
from calib.urdf_import import PARALLEL_TOL, UrdfError, dh_from_axes
from calib.urdf_template import (
    CHECK_JOINT_VECTORS,
    FLANGE_START,
    PLAUSIBLE_ANGLE,
    PLAUSIBLE_LENGTH,
    TemplateExport,
    _chain_frames,
    _check_joint_names,
    _close,
    _compare_nominal,
    _distance,
    _serialize,
    _template_joints,
    base_pose_line,
    check_deviation,
    flange_line,
    hayati_of,
    put_header,
    record_in_use,
    recorded_flange,
)

ORIENTATIONS = ("quat", "axisangle", "euler", "xyaxes", "zaxis")
UNSUPPORTED_CHILDREN = ("frame", "replicate", "attach")  # their content's poses are not the compiled model's
MOUNTED = ("site", "camera", "body", "frame", "replicate", "attach", "light")  # what rides on the flange side


def _pose_of(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    import mujoco

    T = np.eye(4)
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, dtype=float))
    T[:3, :3] = R.reshape(3, 3)
    T[:3, 3] = pos
    return T


def _set_pose(element, T: np.ndarray) -> None:
    """``pos`` and ``quat`` of an MJCF element (other orientation attributes removed)."""
    for key in ORIENTATIONS:
        element.attrib.pop(key, None)
    element.set("pos", fmt(T[:3, 3]))
    element.set("quat", fmt(quat_wxyz_of(T[:3, :3])))


def _elements(root, tag: str) -> dict[str, list]:
    out: dict[str, list] = {}
    for el in root.iter(tag):
        if el.get("name") is not None:
            out.setdefault(el.get("name"), []).append(el)
    return out


def _element(by_name: dict[str, list], name: str, tag: str, source: str):
    """The one ``<tag name=...>`` element of the template's own file.

    Raises:
        MjcfError: none (an included file's, or a name MuJoCo made), several, or one inside a
            ``<frame>``/``<replicate>``.
    """
    found = by_name.get(name, [])
    if len(found) != 1:
        why = "is not in this file (in an <include>d one? give that file as --template)" if not found else \
            "is named more than once"
        raise MjcfError(f"{source}: <{tag} name={name!r}> {why}")
    el = found[0]
    parent = el.getparent()
    if parent is not None and parent.tag in UNSUPPORTED_CHILDREN:
        raise MjcfError(f"{source}: <{tag} name={name!r}> lies inside a <{parent.tag}>: the template export "
                        "rewrites body poses relative to their parent body; move it out of the frame")
    return el


def _compile_text(text: str, template: str, folder: str):
    """The written document compiled as MuJoCo will read it where it is written, in ``folder``.

    With the folder there, the text is put in a temporary file in it and MuJoCo reads that file:
    its includes, nested ones too, and its assets are found as they will be (a nested include
    that only resolved beside the template passed an in-memory check and was written broken).
    Before the folder exists, the includes are read from where their paths lead from it.
    """
    import tempfile

    import mujoco

    try:
        try:
            check = tempfile.NamedTemporaryFile("w", suffix=".xml", prefix=".fkcal-check-", dir=folder,
                                                encoding="utf-8")
        except OSError:  # not there yet, or not writable (--out - beside a read-only template)
            check = None
        if check is not None:
            with check as f:
                f.write(text)
                f.flush()
                spec = mujoco.MjSpec.from_file(f.name)
        else:
            spec = mujoco.MjSpec.from_string(text, include=include_files(text, folder) or None)
            spec.modelfiledir = folder
        spec.compiler.fusestatic = False  # as load_mjcf: the bodies as written
        return spec.compile()
    except (ValueError, OSError) as err:
        raise MjcfError(f"{template}: the exported MJCF does not compile where it is written, in {folder} "
                        f"({' '.join(str(err).split())}): not written") from None


ASSET_DIRS = ("meshdir", "texturedir", "assetdir")
FILE_KEYS = ("file", "fileright", "fileleft", "fileup", "filedown", "filefront", "fileback")  # a cube texture's too


def _rebase(root, template_dir: str, folder: str) -> None:
    """Make the document's relative file paths (the compiler's asset folders, ``<include>`` files)
    name from ``folder`` the files they name from ``template_dir``; where no compiler folder is set
    and the model has asset files, set ``meshdir`` and ``texturedir`` to the template's folder.
    (An included file's own includes are not rewritten: the compile check where the document is
    written refuses a file they break.)
    """
    if os.path.abspath(template_dir) == os.path.abspath(folder):
        return
    # Through a symlinked folder ".." leaves the link's target, not the link: absolute paths then.
    absolute = os.path.realpath(folder) != os.path.normpath(os.path.abspath(folder))

    def moved(name: str) -> str:
        if os.path.isabs(name):
            return name
        full = os.path.normpath(os.path.join(os.path.abspath(template_dir), name))
        return full if absolute else os.path.relpath(full, folder)

    includes = False
    for inc in root.iter("include"):
        if (name := inc.get("file")) and not os.path.isabs(name):
            inc.set("file", moved(name))
            includes = True
    compilers = list(root.iter("compiler"))
    set_dirs = {key for c in compilers for key in ASSET_DIRS if c.get(key) is not None}
    for c in compilers:
        for key in ASSET_DIRS:
            if (value := c.get(key)) is not None:
                c.set(key, moved(value))
    files = any(el.get(key) for el in root.iter() if el.tag != "include" for key in FILE_KEYS)
    if files or includes:  # an included file's assets are found from the main file's folder too
        unset = [key for key in ("meshdir", "texturedir") if key not in set_dirs and "assetdir" not in set_dirs]
        if unset:
            if not compilers:
                from lxml import etree

                compilers = [etree.Element("compiler")]
                compilers[0].tail = root.text
                root.insert(0, compilers[0])
            for key in unset:
                compilers[0].set(key, moved("."))


def calibrated_template_mjcf(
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
    """The template MJCF with the chain ``base`` -> ``tip`` (bodies) moved to the calibrated DH values.

    Args:
        template: The MJCF the robot file was imported from (``fkcal import-mjcf``).
        base: The chain's base body (``--base``).
        tip: The chain's last body (``--tip``).
        robot: The robot file the result was calibrated from (its tools name the frames).
        calibrated: ``robot`` with the result's values (:func:`calib.export.calibrated_robot`).
        header: Comment lines written at the top (provenance).
        parallel_tol: As ``import-mjcf --parallel-tol``.
        seed: Seed of the random joint values of the FK check.
        replaces: How the template's own comments begin that ``header`` replaces (an earlier
            export's provenance); comments directly in ``<mujoco>`` only.
        folder: Where the document will be written; None: beside the template. Its relative
            paths (compiler asset folders, includes) are rebased there, and it is compiled there.
        T_cmm_frame0: The result's device pose of DH frame 0, or None (as the URDF template's).

    Returns:
        The document, notes, the rewritten elements (``body:NAME``, ``site:NAME``, ...) and the
        FK check's largest deviation. A tool that is no site or body of the flange side at
        its pose, or is the last joint's body itself, is added as a site on that body.

    Raises:
        MjcfError: an unreadable template, a chain that is not the robot file's robot, a body
            with two chain joints, poses inside ``<frame>``, or an exported FK that does not
            reproduce the calibrated model.
    """
    import mujoco
    from lxml import etree

    source = str(template)
    model = load_mjcf(template)
    chain = chain_of(model, base, tip, source)
    joints = _chain_joints(chain, source)
    names = [cj.name for cj in joints]
    if len(joints) != robot.n_joints:
        raise MjcfError(f"{source}: the chain {base!r} -> {tip!r} has {len(joints)} moving joints "
                        f"({', '.join(names)}); the robot file has {robot.n_joints}")
    # The other arm of a two-armed model has the same geometry: only the names tell it (it was
    # written with a note: the import audit).
    _check_joint_names(robot, names, source, base, tip, key="mjcf_joint", error=MjcfError)
    holder = [int(model.jnt_bodyid[j]) for j in chain.joints]
    for b in set(holder):
        if holder.count(b) > 1:
            raise MjcfError(f"{source}: body {model.body(b).name!r} holds {holder.count(b)} joints of the chain: the "
                            "template export moves one joint per body (give each joint a body of its own)")
    zero = np.zeros((1, len(joints)))
    T_tip = frame_poses(chain, [("body", chain.bodies[-1])], zero)[0, 0]
    T0, params, _, approximated = dh_from_axes(joints, T_tip, parallel_tol, source, hayati_of(robot))
    nominal = _template_joints([cj.kind for cj in joints], params)
    try:  # resolve_entities off: a model has no business pulling in other files that way
        tree = etree.parse(source, etree.XMLParser(resolve_entities=False, remove_blank_text=False))
    except (OSError, etree.XMLSyntaxError) as err:  # MuJoCo read it: only a race gets here
        raise MjcfError(f"{source}: cannot read ({err})") from None
    root = tree.getroot()

    # World (base-body) poses at q = 0 of the bodies holding the joints and of their parents.
    F = T0 @ _chain_frames(nominal, zero)[0]  # F[k]: the frame joint k+1 moves; F[h]: frame h
    F_cal = T0 @ _chain_frames(calibrated.joints, zero)[0]
    parents = [int(model.body_parentid[b]) for b in holder]
    L = frame_poses(chain, [("body", b) for b in holder + parents], zero)[0]
    L_holder, L_parent = L[: len(holder)], L[len(holder):]
    W = [np.linalg.solve(F[k], L_holder[k]) for k in range(len(holder))]
    bodies = _elements(root, "body")
    changed = []
    for k in range(1, len(holder)):
        # The parent rides on joint k (1-based: the previous joint), rigidly: W_p = F_{k-1}^-1 L_p.
        W_p = np.linalg.solve(F[k - 1], L_parent[k])
        # The XML pose is the body's at qpos = ref (MuJoCo's reference configuration), not at 0.
        ref = float(model.qpos0[model.jnt_qposadr[chain.joints[k]]])
        Q_ref = rot_z(ref) if joints[k].kind == "revolute" else trans(z=ref)
        local = np.linalg.solve(F_cal[k - 1] @ W_p, F_cal[k] @ Q_ref @ W[k])
        name = model.body(holder[k]).name
        _set_pose(_element(bodies, name, "body", source), local)
        changed.append(f"body:{name}")

    last = holder[-1]
    A_h, A_cal_h = link_fixed_transform(nominal[-1]), link_fixed_transform(calibrated.joints[-1])
    delta = np.linalg.solve(W[-1], A_cal_h @ np.linalg.solve(A_h, W[-1]))
    last_el = _element(bodies, model.body(last).name, "body", source)
    stray = [c.tag for c in last_el if c.tag in UNSUPPORTED_CHILDREN
             and any(d.tag in MOUNTED for d in c.iter() if d is not c)]  # a frame of geoms is the link's
    if stray:
        raise MjcfError(f"{source}: body {model.body(last).name!r} (the last joint's) has a <{stray[0]}> child "
                        "holding sites, cameras or bodies: the template export moves what is mounted on it by the "
                        "calibrated flange transform, which it cannot do inside a <frame>/<replicate>/<attach>")
    flange_side = {}  # (kind, name) -> T_last_x at the template's values, for the tools
    elements = {kind: _elements(root, kind) for kind in ("site", "camera", "body")}
    entries = []  # what is mounted on the last joint's body: (kind, name, element, T_last_x)
    for kind, count, body_of, pos, quat in (
            ("site", model.nsite, model.site_bodyid, model.site_pos, model.site_quat),
            ("camera", model.ncam, model.cam_bodyid, model.cam_pos, model.cam_quat),
            ("body", model.nbody, model.body_parentid, model.body_pos, model.body_quat)):
        obj = {"site": mujoco.mjtObj.mjOBJ_SITE, "camera": mujoco.mjtObj.mjOBJ_CAMERA,
               "body": mujoco.mjtObj.mjOBJ_BODY}[kind]
        for i in range(count):
            if (kind == "body" and i == 0) or int(body_of[i]) != last:
                continue
            name = mujoco.mj_id2name(model, obj, i)
            if not name:
                raise MjcfError(f"{source}: a {kind} on body {model.body(last).name!r} (the last joint's) has no "
                                "name: name it so that the template export can move it with the flange")
            P = _pose_of(pos[i], quat[i])
            entries.append((kind, name, _element(elements[kind], name, kind, source), P))
            flange_side[(kind, name)] = P
    _flange_descendants(model, last, flange_side)
    # The last link an earlier export moved the flange side to stands for the template's own construction
    # of it (as the URDF template's; docs/urdf.md), but for a robot file imported from that export.
    recorded = record_in_use(robot, nominal[-1], recorded_flange(root, model.body(last).name, "body", source,
                                                                 MjcfError),
                             W[-1], [T for key, T in flange_side.items() if key[0] != "camera"])
    notes = _compare_nominal(robot, nominal, source, names, "mjcf", last_link=recorded)
    sprung = [cj.name for cj, j in zip(joints, chain.joints, strict=True) if model.jnt_stiffness[j] != 0]
    if sprung:  # an earlier plain export's springs (stiffness 1/C of that calibration): not this one's
        notes.append(f"the template's joints {', '.join(sprung)} have a stiffness (an earlier export's springs?): "
                     "kept as written; the C identified now is in the header comment, not in them")
    # Where the flange side stands: an earlier export of fkcal recorded the last link it put it at; else,
    # against where the robot file's tools put it.
    if recorded is not None:
        delta = np.linalg.solve(W[-1], A_cal_h @ np.linalg.solve(recorded, W[-1]))
        shift = np.linalg.solve(W[-1], recorded @ np.linalg.solve(A_h, W[-1]))
        if not np.allclose(recorded, A_h, rtol=0, atol=1e-12):
            notes.append("the template's flange side stands where an earlier export put it (the last link it "
                         "recorded): it is moved from there")
    else:
        shift, shifted = _flange_shift(robot, flange_side, np.linalg.solve(W[-1], A_h), bool(notes), source)
        notes += shifted
        delta = delta @ np.linalg.inv(shift)
    mounted: dict[tuple[str, str], np.ndarray] = {}  # what was moved with the flange: T_last_x written
    for kind, name, el, P in entries:
        if el.get("fromto") is not None:  # a site given by two points: both move
            ends = np.array([float(v) for v in el.get("fromto").split()]).reshape(2, 3)
            el.set("fromto", fmt((ends @ delta[:3, :3].T + delta[:3, 3]).ravel()))
        else:  # (MuJoCo picks a fromto site's frame about its segment: only these are checked)
            _set_pose(el, delta @ P)
            # A camera that tracks or targets (mode other than fixed) is posed by MuJoCo at run time:
            # moved as written, not checked (a targetbody camera was refused as "FK differs 1.95 rad").
            if kind != "camera" or model.cam_mode[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)] == \
                    mujoco.mjtCamLight.mjCAMLIGHT_FIXED:
                mounted[(kind, name)] = delta @ P
        changed.append(f"{kind}:{name}")
    _move_lights(model, last, last_el, delta, source, changed)

    tool_frames: dict[str, tuple[str, str]] = {}
    taken = {n for n in (mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, i) for i in range(model.nsite)) if n}
    for tool in robot.tools:
        wanted = shift @ np.linalg.solve(W[-1], A_h @ tool.T_flange_tool)  # T_last_tool as the template stands
        matches = [key for key, T in flange_side.items() if key[0] != "camera" and _close(T, wanted)]
        key = next((m for m in matches if m[1] == tool.name), matches[0] if matches else None)
        if key is not None:
            if key[1] != tool.name:
                notes.append(f"tool {tool.name!r} is taken as {key[0]} {key[1]!r} (the template's frame at its pose)")
            tool_frames[tool.name] = key
            continue
        name = tool.name if tool.name not in taken else _unique_site(tool.name, taken)
        taken.add(name)
        if _close(wanted, np.eye(4)):
            why = f"is body {model.body(last).name!r}, the last joint's, whose frame stays on the joint axis"
        else:
            why = "is no site or body of the template's flange side at its pose"
        notes.append(f"tool {tool.name!r} {why}: added as site {name!r} on {model.body(last).name!r}")
        _append(last_el, etree.Element("site", name=name))
        _set_pose(last_el[-1], np.linalg.solve(W[-1], A_cal_h @ tool.T_flange_tool))
        changed.append(f"site:{name}")
        tool_frames[tool.name] = ("site", name)

    put_header(root, [*header, *base_pose_line(base, "body", T0, T_cmm_frame0),
                      flange_line(model.body(last).name, "body", A_cal_h)], (*replaces, FLANGE_START))
    template_dir = os.path.dirname(os.path.abspath(source))
    folder = template_dir if folder is None else os.path.abspath(folder)
    _rebase(root, template_dir, folder)
    text = _serialize(tree)
    model = _compile_text(text, source, folder)
    deviation = _check(model, source, base, tip, tool_frames, mounted, holder, calibrated, T0, W, seed)
    reach = max(float(np.linalg.norm(T[:3, 3] - joints[0].point)) for T in [*L_holder, T_tip])
    try:
        check_deviation(deviation, reach, robot, approximated, source, "MJCF")
    except UrdfError as err:
        raise MjcfError(str(err)) from None
    return TemplateExport(text, tuple(notes), tuple(changed), deviation)


def _move_lights(model, last: int, last_el, delta: np.ndarray, source: str, changed: list[str]) -> None:
    """Move the lights of the last joint's body with the flange side: ``pos`` by delta, ``dir`` by its rotation.

    MuJoCo compiles a body's lights in the order they are written, so the body's own
    ``<light>`` children are matched to the compiled ones by order (a light needs no name).

    Raises:
        MjcfError: the compiled body has lights its element does not hold (an ``<include>``).
    """
    compiled = [i for i in range(model.nlight) if int(model.light_bodyid[i]) == last]
    written = [el for el in last_el if el.tag == "light"]
    if len(compiled) != len(written):
        raise MjcfError(f"{source}: body {model.body(last).name!r} (the last joint's) has {len(compiled)} lights "
                        f"but {len(written)} <light> children in this file (an <include>d one?): the template "
                        "export moves its lights with the flange; write them in the body itself")
    for i, el in zip(compiled, written, strict=True):
        el.set("pos", fmt(delta[:3, :3] @ model.light_pos[i] + delta[:3, 3]))
        el.set("dir", fmt(delta[:3, :3] @ model.light_dir[i]))
        changed.append(f"light:{el.get('name') or i}")


def _flange_shift(robot: Robot, flange_side: dict[tuple[str, str], np.ndarray], T_last_flange: np.ndarray,
                  earlier: bool, source: str) -> tuple[np.ndarray, list[str]]:
    """Where the template's flange side stands against where the robot file puts its tools.

    An earlier export moved every site, camera and body on the last joint's body by its flange
    transform; a template whose DH is an earlier calibration's may carry that move (an export
    into an export), which nothing in the chain records. The robot file's tools anchor it: a
    tool at its pose means no move; else the sites or bodies named as the tools tell it, and must
    agree. Without an anchor on such a template the move is unknown.

    Args:
        robot: The robot file (its tools).
        flange_side: T_last_x of the flange side's sites and bodies, by (kind, name).
        T_last_flange: The flange in the last joint's body at the template's DH.
        earlier: The template's DH is not the robot file's (taken as an earlier calibration).
        source: The template's path, for messages.

    Returns:
        T such that the flange side stands at T times where the robot file puts it (identity when
        a tool is at its pose, or the template is the robot file's own), and a note if not the identity.

    Raises:
        MjcfError: on an earlier calibration's template, no tool at its pose and none named as a
            site or body of the flange side within a calibration's size, or named ones that disagree.
    """
    wanted = {t.name: T_last_flange @ t.T_flange_tool for t in robot.tools}
    placed = [T for key, T in flange_side.items() if key[0] != "camera"]
    if not earlier or any(_close(T, w) for w in wanted.values() for T in placed):
        return np.eye(4), []
    named = [(f"{kind} {name!r}", flange_side[(kind, name)] @ np.linalg.inv(w))
             for name, w in wanted.items() for kind in ("site", "body") if (kind, name) in flange_side]
    named = [(what, T) for what, T in named
             if np.abs(T[:3, 3]).max() <= PLAUSIBLE_LENGTH and np.abs(T[:3, :3] - np.eye(3)).max() <= PLAUSIBLE_ANGLE]
    if not named:
        if not placed:
            return np.eye(4), []
        raise MjcfError(f"{source}: the template's DH is an earlier calibration's and no tool of the robot file is on "
                        "its flange side, at its pose or by its name: an earlier export may have moved that side, by "
                        "an unknown transform. Export into the model the robot file was imported from, or name the "
                        "tools' sites as the tools")
    what, shift = named[0]
    for other, T in named[1:]:
        if not _close(T, shift):
            raise MjcfError(f"{source}: the template's {what} and {other}, named as the robot file's tools, are not "
                            "where one move of the flange side would put them: the flange side is not the robot "
                            "file's; export into the model the robot file was imported from")
    position, rotation = _distance(shift, np.eye(4))
    return shift, [f"the template's flange side stands {position * 1e3:.3g} mm / {rotation * 1e3:.3g} mrad from where "
                   f"the robot file puts it ({what}, named as a tool): moved by an earlier export; it is moved from "
                   "there"]


def _flange_descendants(model, last: int, flange_side: dict) -> None:
    """Add to ``flange_side`` the sites and bodies below its bodies that no joint moves (T_last_x)."""
    import mujoco

    todo = [(name, T) for (kind, name), T in list(flange_side.items()) if kind == "body"]
    while todo:
        name, T = todo.pop()
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if model.body_jntnum[b] > 0:
            flange_side.pop(("body", name), None)  # it moves with its own joint: no tool
            continue
        for s in range(model.nsite):
            if int(model.site_bodyid[s]) == b and (site := mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, s)):
                flange_side[("site", site)] = T @ _pose_of(model.site_pos[s], model.site_quat[s])
        for c in range(1, model.nbody):
            if int(model.body_parentid[c]) == b and (child := mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, c)):
                flange_side[("body", child)] = T @ _pose_of(model.body_pos[c], model.body_quat[c])
                todo.append((child, flange_side[("body", child)]))


def _append(parent, child) -> None:
    """Append ``child`` to ``parent`` at its children's indentation."""
    if len(parent):
        child.tail = parent[-1].tail
        parent[-1].tail = parent[-2].tail if len(parent) > 1 else parent.text
    else:
        child.tail = parent.tail
    parent.append(child)


def _unique_site(name: str, taken: set[str]) -> str:
    n = 1
    out = f"{name}_calibrated"
    while out in taken:
        n += 1
        out = f"{name}_calibrated_{n}"
    return out


def _check(model, source: str, base: str, tip: str, tool_frames: dict[str, tuple[str, str]],
           mounted: dict[tuple[str, str], np.ndarray], holder: list[int], calibrated: Robot, T0: np.ndarray,
           W: list[np.ndarray], seed: int) -> tuple[float, float]:
    """Largest FK difference of the written document (MuJoCo) from the calibrated model (m, rad), at the
    bodies holding the joints, the tools and what was moved with the flange (``mounted``: T_last_x)."""
    import mujoco

    chain = chain_of(model, base, tip, source)
    lo, hi = calibrated.joint_limits.T
    q = np.random.default_rng(seed).uniform(np.maximum(lo, -np.pi), np.minimum(hi, np.pi),
                                            (CHECK_JOINT_VECTORS, calibrated.n_joints))
    obj = {"site": mujoco.mjtObj.mjOBJ_SITE, "body": mujoco.mjtObj.mjOBJ_BODY, "camera": mujoco.mjtObj.mjOBJ_CAMERA}
    named = [*tool_frames.values(), *mounted]
    frames = [("body", b) for b in holder] + [(kind, mujoco.mj_name2id(model, obj[kind], name)) for kind, name in named]
    got = frame_poses(chain, frames, q)
    tools = {t.name: t.T_flange_tool for t in calibrated.tools}
    cal = _chain_frames(calibrated.joints, q)
    parts = [T0 @ cal[:, :-1] @ np.stack(W), T0 @ cal[:, -1:] @ np.stack([tools[t] for t in tool_frames])]
    if mounted:
        parts.append(T0 @ cal[:, -2:-1] @ W[-1] @ np.stack(list(mounted.values())))
    want = np.concatenate(parts, axis=1)
    position = float(np.abs(got[..., :3, 3] - want[..., :3, 3]).max())
    rotation = float(np.abs(got[..., :3, :3] - want[..., :3, :3]).max())
    return position, rotation
