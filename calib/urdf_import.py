"""A serial chain of a URDF as a DH robot file, by the common-normal construction (docs/urdf.md).

The URDF is parsed with yourdfpy. The chain from ``base`` to ``tip`` is put in its zero
configuration, which gives every moving joint's axis as a line in the base link's frame
(a point and the unit direction, the joint's positive sense). DH frame i-1 has its z
along joint i's axis (README: ``Q_i = Rz(q_i)`` or ``Tz(q_i)`` acts about/along z_{i-1}),
so the frames are built joint by joint:

* frame 0: z_0 on joint 1's axis, origin at the foot of the perpendicular from the base
  link's origin (a prismatic first axis is moved through that origin), x_0 the base
  link's x projected onto the plane normal to z_0 (its y if x is along z_0);
* frame i (i < h): x_i along the common normal of axes i and i+1, sign chosen so that
  |theta_i| <= pi/2; origin where the normal meets axis i+1. ``d_i`` and ``a_i`` are the
  (signed) distances along z_{i-1} and x_i, ``theta_i`` and ``alpha_i`` the angles about
  them. Parallel axes have no unique normal: the one through frame i-1's origin is chosen
  (``d_i = 0``); coincident axes have none: ``x_i = x_{i-1}``, ``d_i = a_i = 0``. Both are
  reported;
* frame h (the flange): origin on joint h's axis at the foot of the perpendicular from
  the tip link's origin, x_h towards that origin when it lies off the axis (so a_h is
  its radius), else the tip link's x projected (``a_h = alpha_h = 0``).

At q = 0 every DH frame equals the URDF frame it was built from and every joint moves
about/along the same line, so the two FKs are equal at every q (product of exponentials).
What lies before joint 1 is the fixed base transform T_base_link_frame0: the CT prior
when the device frame is the URDF base link. What lies after joint h are the tools.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import numpy as np

from calib.errors import CalibError
from calib.robot import (
    MAX_ABS,
    MAX_TRAVEL_RAD,
    Joint,
    MeasurementSpec,
    Robot,
    Tool,
    is_urdf_name,
    transform_from_xyz_rpy,
)
from calib.rotations import rpy_from_matrix

PARALLEL_TOL = 1e-9  # |z_{i-1} x z_i| below this: parallel axes [-]
NEAR_PARALLEL_FACTOR = 100.0  # a common normal this many chain sizes away: axes nearly parallel
# Largest parallel_tol: only a pair within 1 / NEAR_PARALLEL_FACTOR of parallel is refused as
# nearly parallel (its normal runs off), and the advice rounds that up to a power of ten.
MAX_PARALLEL_TOL = 0.1
DISTANCE_TOL = 1e-12  # axes closer than this intersect / coincide [m]
# A tip closer than this to the last axis is on it (the URDF's decimals leave ~1e-11 m): x_h then
# follows the tip link's x, not the direction of a rounding error.
TIP_ON_AXIS = 1e-6  # m
TIDY_TOL = 1e-14  # DH values within this of a 12-digit decimal are that decimal [m or rad] (a few ulps)
CONTINUOUS_LIMITS = (-2 * math.pi, 2 * math.pi)  # a continuous joint's limits in the robot file [rad]
# --hayati: consecutive axes whose angle's sine is below this get Hayati's beta (the identifiability
# analysis' near-parallel bound, calib.identifiability.NEAR_PARALLEL_SIN)
HAYATI_SIN = 0.05


class UrdfError(CalibError):
    """A URDF that cannot be read, or a chain that is not a serial revolute/prismatic chain."""


@dataclass(frozen=True)
class ChainJoint:
    """A moving joint of the chain at q = 0, in the base link's frame.

    Attributes:
        name: The URDF joint name.
        kind: "revolute" or "prismatic" (continuous joints are revolute).
        point: A point on the joint axis, shape (3,) [m].
        axis: The unit axis direction (positive q), shape (3,).
        limits: (lower, upper) [rad or m].
        continuous: The URDF joint was continuous (limits set to CONTINUOUS_LIMITS).
        effort: ``<limit effort>`` [N m or N], or None if the URDF has none.
        velocity: ``<limit velocity>`` [rad/s or m/s], or None if the URDF has none.
        stiffness: An MJCF hinge's ``stiffness`` [N m/rad] (``export --format mjcf`` writes 1/C);
            0 for none and for a URDF's joints.
    """

    name: str
    kind: str
    point: np.ndarray
    axis: np.ndarray
    limits: tuple[float, float]
    continuous: bool = False
    effort: float | None = None
    velocity: float | None = None
    stiffness: float = 0.0


@dataclass(frozen=True)
class ImportedRobot:
    """The result of :func:`import_urdf`.

    Attributes:
        robot: The robot file's content.
        T_base_frame0: The fixed base transform, URDF base link -> DH frame 0, shape (4, 4):
            the CT prior if the device frame is the base link.
        notes: One line per choice made (parallel, coincident axes, continuous joints).
        joint_names: The URDF names of the moving joints, q1..qh.
        chain: The moving joints at q = 0.
        approximation: Bound on how far the robot's FK may stray from the URDF's because
            axes within ``parallel_tol`` of parallel were taken as parallel, (position [m],
            rotation [rad]); (0, 0) when every pair was within :data:`PARALLEL_TOL`.
    """

    robot: Robot
    T_base_frame0: np.ndarray
    notes: tuple[str, ...]
    joint_names: tuple[str, ...]
    chain: tuple[ChainJoint, ...]
    approximation: tuple[float, float] = (0.0, 0.0)


def _load(path):
    try:
        import yourdfpy
    except ImportError:  # pragma: no cover - yourdfpy is a dependency
        raise UrdfError("import-urdf needs yourdfpy: pip install yourdfpy") from None
    try:  # strictly first: yourdfpy falls back to a recovering parser that drops what it cannot read
        tree = ET.parse(path)
    except FileNotFoundError:
        raise UrdfError(f"{path}: file not found") from None
    except ET.ParseError as err:
        raise UrdfError(f"{path}: not a readable URDF (not well-formed XML: {err})") from None
    except OSError as err:  # a folder, no permission
        raise UrdfError(f"{path}: cannot read ({err.strerror or err})") from None
    root = tree.getroot()
    if root.tag != "robot":
        raise UrdfError(f"{path}: the root element is <{root.tag}>; a URDF's is <robot name=\"...\">")
    if not root.get("name"):
        raise UrdfError(f"{path}: the root element <robot> has no name attribute (urdfdom and yourdfpy require it)")
    _check_joint_vectors(root, str(path))
    _check_declared_links(root, str(path))
    try:
        return yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False,
                                  build_collision_scene_graph=False, load_collision_meshes=False)
    except FileNotFoundError:
        raise UrdfError(f"{path}: file not found") from None
    except Exception as err:  # lxml and yourdfpy raise many kinds: one line naming the file
        raise UrdfError(f"{path}: not a readable URDF ({type(err).__name__}: {' '.join(str(err).split())})") from None


def _check_joint_vectors(root: ET.Element, source: str) -> None:
    """Every joint's ``<origin xyz rpy>`` and ``<axis xyz>`` is three finite numbers (URDF's vector3).

    yourdfpy reads the first three numbers of a longer vector (urdfdom refuses the file), so a
    typo there would import another robot, which the FK check (yourdfpy's FK) cannot see.

    Raises:
        UrdfError: naming the joint and the attribute.
    """
    for joint in root.findall("joint"):
        axis = joint.find("axis")
        if axis is not None and axis.get("xyz") is None and joint.get("type") not in ("fixed", "floating"):
            raise UrdfError(f"{source}: joint {joint.get('name')!r}: <axis> has no xyz; urdfdom (ROS, pinocchio) "
                            "reads it as a zero axis, yourdfpy as 1 0 0: write the axis (xyz=\"...\")")
        for tag, attr in (("origin", "xyz"), ("origin", "rpy"), ("axis", "xyz")):
            el = joint.find(tag)
            value = None if el is None else el.get(attr)
            if value is None:
                continue
            try:
                numbers = [float(v) for v in value.split()]
            except ValueError:
                numbers = []
            if len(numbers) != 3:
                raise UrdfError(f"{source}: joint {joint.get('name')!r}: <{tag} {attr}> must be three numbers "
                                f"separated by spaces, got {value!r}")
            if not all(math.isfinite(v) for v in numbers):  # before yourdfpy: its transforms warned on them
                raise UrdfError(f"{source}: joint {joint.get('name')!r}: <{tag} {attr}> must be finite numbers, "
                                f"got {value!r}")


def _check_declared_links(root: ET.Element, source: str) -> None:
    """Link names are unique, and every joint's parent and child is a declared ``<link>`` (urdfdom
    refuses the file otherwise, and yourdfpy's scene graph fails on it).

    Raises:
        UrdfError: naming the joint and the link.
    """
    names = [link.get("name") for link in root.findall("link")]
    links = set(names)
    if len(links) < len(names):  # urdfdom and pinocchio refuse it: "link ... is not unique" (the import audit)
        twice = next(n for n in names if names.count(n) > 1)
        raise UrdfError(f"{source}: link {twice!r} is declared twice; link names must be unique (urdfdom refuses "
                        "such a file)")
    for joint in root.findall("joint"):
        for tag in ("parent", "child"):
            el = joint.find(tag)
            name = None if el is None else el.get("link")
            if name is None:
                raise UrdfError(f"{source}: joint {joint.get('name')!r} has no <{tag} link=\"...\">")
            if name not in links:
                raise UrdfError(f"{source}: joint {joint.get('name')!r}: its {tag} link {name!r} has no <link "
                                f"name={name!r}> element (urdfdom refuses such a file)")


def _parent_joints(urdf, source: str) -> dict:
    """Every child link's joint, once the joints are checked to form a tree.

    Raises:
        UrdfError: a joint name used twice, a link that is the child of two joints, or
            a loop of joints.
    """
    parent_joint: dict = {}
    names: set[str] = set()
    for j in urdf.robot.joints:
        if j.name in names:
            raise UrdfError(f"{source}: joint name {j.name!r} is used twice")
        names.add(j.name)
        if j.child in parent_joint:
            raise UrdfError(f"{source}: link {j.child!r} is the child of two joints ({parent_joint[j.child].name!r}, "
                            f"{j.name!r}); a URDF is a tree")
        parent_joint[j.child] = j
    for link in parent_joint:
        cur = link
        for _ in range(len(parent_joint)):
            cur = parent_joint[cur].parent
            if cur not in parent_joint:
                break
        else:
            raise UrdfError(f"{source}: the joints above link {link!r} form a loop; a URDF is a tree")
    return parent_joint


def _path(urdf, base: str, link: str, source: str, what: str = "--tip") -> list:
    """The URDF joints from ``base`` to ``link``, in order; ``what`` names ``link`` in
    messages (``--tip``, or ``--tool NAME=LINK``)."""
    links = {lk.name for lk in urdf.robot.links}
    for name, option in ((base, "--base"), (link, what)):
        if name not in links:
            label = f"{option} {name!r}" if option in ("--base", "--tip") else f"{option}: {name!r}"
            raise UrdfError(f"{source}: {label} is not a link of this URDF; links: {', '.join(sorted(links))}")
    parent_joint = _parent_joints(urdf, source)
    out = []
    cur = link
    while cur != base:
        if cur not in parent_joint:
            label = f"{what} {link!r}" if what == "--tip" else f"{what}: {link!r}"
            raise UrdfError(f"{source}: {label} is not below --base {base!r} in the URDF tree")
        j = parent_joint[cur]
        out.append(j)
        cur = j.parent
    return out[::-1]


def _walk(joints, source: str) -> tuple[np.ndarray, list[ChainJoint]]:
    """T_base_link at q = 0 and the moving joints on a path."""
    F = np.eye(4)
    moving = []
    for j in joints:
        if j.mimic is not None and j.type != "fixed":  # a fixed joint follows nothing: a stray tag
            raise UrdfError(f"{source}: joint {j.name!r} mimics another; fkcal needs independent joints")
        if j.type not in ("fixed", "revolute", "continuous", "prismatic"):
            raise UrdfError(f"{source}: joint {j.name!r} is {j.type!r}; expected revolute, continuous, prismatic "
                            "or fixed joints")
        origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float)
        if not (np.isfinite(origin).all() and np.abs(origin[:3, 3]).max() <= MAX_ABS):
            raise UrdfError(f"{source}: joint {j.name!r}: <origin xyz rpy> must be finite numbers "
                            f"(|xyz| <= {MAX_ABS:g} m)")
        F = F @ origin
        if j.type == "fixed":
            continue
        axis = np.array([1.0, 0.0, 0.0] if j.axis is None else j.axis, dtype=float)
        if axis.shape != (3,) or not np.isfinite(axis).all():
            raise UrdfError(f"{source}: joint {j.name!r}: <axis xyz> must be three finite numbers, "
                            f"got {' '.join(map(str, axis.ravel()))!r}")
        if not np.linalg.norm(axis) > 0:
            raise UrdfError(f"{source}: joint {j.name!r} has a zero axis")
        axis = F[:3, :3] @ (axis / np.linalg.norm(axis))
        continuous = j.type == "continuous"
        if continuous:
            limits = CONTINUOUS_LIMITS
        else:
            if j.limit is None or j.limit.lower is None or j.limit.upper is None:
                raise UrdfError(f"{source}: joint {j.name!r} has no <limit lower upper>")
            limits = (float(j.limit.lower), float(j.limit.upper))
            if not all(math.isfinite(v) and abs(v) <= MAX_ABS for v in limits):
                raise UrdfError(f"{source}: joint {j.name!r}: <limit lower upper> must be finite and plausible "
                                f"(|x| <= {MAX_ABS:g} rad or m), got {limits[0]}, {limits[1]}")
            if not limits[0] < limits[1]:
                raise UrdfError(f"{source}: joint {j.name!r}: lower limit {limits[0]} must be below upper {limits[1]} "
                                "(a placeholder? give the joint's travel in the URDF's <limit>, or make it continuous)")
        kind = "prismatic" if j.type == "prismatic" else "revolute"
        check_travel(kind, limits, f"{source}: joint {j.name!r}: <limit lower upper>")
        moving.append(ChainJoint(j.name, kind, F[:3, 3].copy(), axis / np.linalg.norm(axis), limits, continuous,
                                 *_rate_limits(j, source)))
    return F, moving


def check_travel(kind: str, limits: tuple[float, float], where: str) -> None:
    """A revolute joint's limits within the robot file's +-4 pi rad (else a degrees mistake).

    Raises:
        UrdfError: ``where`` and the limits in degrees' reading.
    """
    lo, hi = limits
    if kind == "revolute" and max(abs(lo), abs(hi)) > MAX_TRAVEL_RAD:
        raise UrdfError(f"{where} {lo:g}, {hi:g} reaches beyond +-4 pi rad (two turns each way): degrees? "
                        f"{math.radians(lo):.3g}, {math.radians(hi):.3g} rad")


def _rate_limits(joint, source: str) -> tuple[float | None, float | None]:
    """A URDF joint's ``<limit effort velocity>`` (None where absent).

    Raises:
        UrdfError: a value that is not a finite number in [0, MAX_ABS].
    """
    out = []
    for key in ("effort", "velocity"):
        value = None if joint.limit is None else getattr(joint.limit, key, None)
        if value is not None:
            value = float(value)
            if not (math.isfinite(value) and 0 <= value <= MAX_ABS):
                raise UrdfError(f"{source}: joint {joint.name!r}: <limit {key}> must be a finite number in "
                                f"[0, {MAX_ABS:g}], got {value}")
        out.append(value)
    return out[0], out[1]


def _frame(o: np.ndarray, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, o
    return T


def _unit_perp(v: np.ndarray, z: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """v projected onto the plane normal to z and normalized; ``fallback`` (so treated) if v is along z."""
    p = v - (v @ z) * z
    n = np.linalg.norm(p)
    if n >= PARALLEL_TOL:
        return p / n
    p = fallback - (fallback @ z) * z
    return p / np.linalg.norm(p)


def _angle(a: np.ndarray, b: np.ndarray, about: np.ndarray) -> float:
    """Signed angle from a to b about the unit axis ``about`` (a, b normal to it) [rad]."""
    return math.atan2(float(np.cross(a, b) @ about), float(a @ b))


def _tidy(value: float) -> float:
    """``value`` without the construction's rounding noise: the nearest 12-digit decimal
    (the URDF's own 0.17415, 1.570796327 or 0.0) when it lies within :data:`TIDY_TOL`, else
    ``value``. The frames that follow are built from the tidied value, so the FK stays exact."""
    r = round(value, 12) + 0.0  # + 0.0: no -0.0
    return r if abs(value - r) <= TIDY_TOL else value


def _tidy_transform(T: np.ndarray) -> np.ndarray:
    """A tool transform, shape (4, 4), whose robot-file xyz and rpy are tidied (:func:`_tidy`)."""
    return transform_from_xyz_rpy([_tidy(float(v)) for v in T[:3, 3]],
                                  [_tidy(float(v)) for v in rpy_from_matrix(T[:3, :3])])


def hayati_joints(chain: list[ChainJoint]) -> frozenset[int]:
    """The joints i (1-based) whose axis and the next's are within :data:`HAYATI_SIN` of parallel."""
    return frozenset(i for i in range(1, len(chain))
                     if np.linalg.norm(np.cross(chain[i - 1].axis, chain[i].axis)) < HAYATI_SIN)


def dh_from_axes(
    chain: list[ChainJoint], T_tip: np.ndarray, parallel_tol: float = PARALLEL_TOL, source: str = "<urdf>",
    hayati: frozenset[int] = frozenset(),
) -> tuple[np.ndarray, list[tuple], list[str], list[float]]:
    """The common-normal construction: frame 0 and (d, theta, a, alpha, beta) per joint.

    Near-parallel axes are DH's singularity (5.3.1): their common normal runs off to
    ~ distance / angle. A pair within ``parallel_tol`` is taken as parallel (the tilt about
    the common normal is kept in alpha, the tilt across it, which DH can only hold by that
    runaway normal, is dropped); a pair outside it whose common normal lies more than
    :data:`NEAR_PARALLEL_FACTOR` chain sizes away is refused, with the tolerance that
    would import it. A joint i in ``hayati`` gets Hayati's construction instead, exact:
    d_i = 0, x_i towards the point where axis i+1 meets the plane through frame i-1's
    origin normal to axis i, and the tilt across that line in beta_i (docs/urdf.md).

    Args:
        chain: The moving joints at q = 0 in the base link's frame.
        T_tip: T_base_tip at q = 0, shape (4, 4); the flange is placed from it.
        parallel_tol: |z_i x z_i+1| (the sine of the angle) up to which axes are parallel.
        source: The URDF, for messages.
        hayati: 1-based joints (before the last) given Hayati's beta.

    Returns:
        T_base_frame0 (4, 4); per joint (d, theta, a, alpha, beta) [m, rad, m, rad, rad],
        beta None but for the ``hayati`` joints; the notes; the sines of the angles of the pairs
        taken as parallel but not exactly (their dropped tilt, which the FK check allows for).

    Raises:
        UrdfError: a nearly parallel pair outside ``parallel_tol``; a ``hayati`` joint whose
            axis and the next's are 60 deg or more apart (Hayati's plane holds no point of it).
    """
    notes = []
    approximated = []
    z = chain[0].axis
    if chain[0].kind == "prismatic":
        o = np.zeros(3)  # a prismatic axis has no position: through the base origin
    else:
        o = chain[0].point - (chain[0].point @ z) * z
    # The chain's size includes frame 0's origin, where d1 is measured from: a small chain far up
    # joint 1's axis (a pan-tilt head on a mast) has a long d1, not a runaway normal.
    size = max([float(np.linalg.norm(v - chain[0].point)) for v in (*[j.point for j in chain], T_tip[:3, 3], o)]
               + [1e-3])
    x = _unit_perp(np.array([1.0, 0.0, 0.0]), z, np.array([0.0, 1.0, 0.0]))
    T0 = _frame(o, x, z)
    params = []
    for i in range(len(chain)):
        beta = None
        if i + 1 < len(chain):
            w, p = chain[i + 1].axis, chain[i + 1].point
            n = np.cross(z, w)
            s = np.linalg.norm(n)
            r = p - o
            pair = f"joints {i + 1} and {i + 2} ({chain[i].name}, {chain[i + 1].name})"
            if i + 1 in hayati:
                x_new, a, beta, note = _hayati_frame(z, x, w, r, pair, i + 1, source)
                d = 0.0
                notes.append(note)
            elif s > parallel_tol:
                n = n / s
                d = float(np.cross(r, w) @ n * s / s**2)  # t1 of the closest points
                if abs(d) > NEAR_PARALLEL_FACTOR * size:
                    suggest = 10.0 ** math.ceil(math.log10(s * 1.01))
                    raise UrdfError(
                        f"{source}: {pair} are {s:.3g} rad from parallel: their common normal lies {abs(d):.3g} m "
                        f"along joint {i + 1}'s axis, a DH chain no calibration can use (5.3.1); import them as "
                        f"parallel with --parallel-tol {suggest:g} (the model then lacks their tilt across the common "
                        f"normal: its FK differs from the URDF's by up to about {4 * s * size:.2g} m), or exactly "
                        "with --hayati (Hayati's beta holds that tilt)"
                    )
                x_new = n if n @ x >= 0 else -n
                a = float((r - d * z) @ x_new)  # the offset along the normal, signed
            else:
                d = 0.0
                perp = r - (r @ z) * z
                if s > 0.0:  # the dropped tilt bounds the FK check, below PARALLEL_TOL too (1.8e-9 rad of a
                    approximated.append(float(s))  # 9e-10 tilt exceeded its 1e-9 with any --parallel-tol: audit)
                if s > PARALLEL_TOL:
                    notes.append(f"{pair} are {s:.3g} rad from parallel, taken as parallel (--parallel-tol "
                                 f"{parallel_tol:g}): their tilt across the common normal is not in the DH model")
                if np.linalg.norm(perp) > DISTANCE_TOL:
                    u = perp / np.linalg.norm(perp)
                    x_new = u if u @ x >= 0 else -u
                    a = float(perp @ x_new)
                    notes.append(f"{pair} are parallel: "
                                 f"the common normal through frame {i}'s origin was chosen (d{i + 1} = 0)")
                else:
                    x_new, a = x, 0.0
                    notes.append(f"{pair} are coincident: x{i + 1} = x{i}, d{i + 1} = a{i + 1} = 0 were chosen")
            x_new = x_new - (x_new @ z) * z
            x_new /= np.linalg.norm(x_new)
            theta = _angle(x, x_new, z)
            if beta is None:
                alpha = _angle(z, w, x_new)
            else:  # w = (sin beta, -sin alpha cos beta, cos alpha cos beta) in (x_i, y_i, z_{i-1}), cos beta > 0
                alpha = math.atan2(-float(w @ np.cross(z, x_new)), float(w @ z))
        else:  # the flange: on the last axis, x towards the tip (else along the tip link's x)
            a, alpha = 0.0, 0.0
            d = float((T_tip[:3, 3] - o) @ z)
            # DH leaves x_h free. Pointed at an off-axis tip, a_h is the tip's radius and theta_h its
            # phase, so the model can move the tip radially; along the tip's x, a tip off that line
            # has no radial parameter (a_h moves it tangentially) and its radius cannot be calibrated.
            radial = T_tip[:3, 3] - o - d * z
            toward_tip = np.linalg.norm(radial) > TIP_ON_AXIS
            x_new = _unit_perp(radial if toward_tip else T_tip[:3, 0], z, x)  # x_{h-1} if along the axis
            theta = _angle(x, x_new, z)
        d, theta, a, alpha = (_tidy(v) for v in (d, theta, a, alpha))
        beta = None if beta is None else _tidy(beta)
        params.append((d, theta, a, alpha, beta))
        # Propagate exactly as the DH chain does: frame i = frame i-1 Tz(d) Rz(theta) Tx(a) Rx(alpha) [Ry(beta)].
        c, sn = math.cos(theta), math.sin(theta)
        y = np.cross(z, x)
        x_r = c * x + sn * y
        y_r = c * y - sn * x
        o = o + d * z + a * x_r
        ca, sa = math.cos(alpha), math.sin(alpha)
        x, z = x_r, ca * z - sa * y_r
        if beta is not None:
            cb, sb = math.cos(beta), math.sin(beta)
            x, z = cb * x - sb * z, sb * x + cb * z
    return T0, params, notes, approximated


def _hayati_frame(z: np.ndarray, x: np.ndarray, w: np.ndarray, r: np.ndarray, pair: str, i: int,
                  source: str) -> tuple[np.ndarray, float, float, str]:
    """Hayati's frame i of axes z (joint i, through frame i-1's origin o) and w (joint i+1, through o + r).

    Returns x_i (before its projection normal to z), a_i [m], beta_i [rad] and a note.
    """
    cos = float(z @ w)
    if abs(cos) < 0.5:
        raise UrdfError(f"{source}: {pair} are {math.degrees(math.acos(min(1.0, abs(cos)))):.3g} deg apart: "
                        f"Hayati's beta{i} is for (near-)parallel axes (DH holds this pair)")
    foot = r - (r @ z) / cos * w  # where axis i+1 meets the plane through o normal to z, from o
    if np.linalg.norm(foot) > DISTANCE_TOL:
        u = foot / np.linalg.norm(foot)
        x_new = u if u @ x >= 0 else -u
        a = float(foot @ x_new)
    else:
        x_new, a = x, 0.0
    x_new = x_new - (x_new @ z) * z
    x_new = x_new / np.linalg.norm(x_new)
    beta = _tidy(math.asin(max(-1.0, min(1.0, float(w @ x_new)))))  # as the robot file will hold it
    tilt = float(np.linalg.norm(np.cross(z, w)))
    how = "parallel" if tilt < PARALLEL_TOL else f"{tilt:.3g} rad from parallel"
    return x_new, a, beta, (f"{pair} are {how}: Hayati's beta{i} = {beta:.6g} rad holds their tilt across the "
                            f"normal, which runs through frame {i - 1}'s origin (d{i} = 0)")


def import_urdf(
    path,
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
) -> ImportedRobot:
    """Convert the chain ``base`` -> ``tip`` of a URDF to a DH robot.

    Args:
        path: The URDF file.
        base: The link the robot base is (the DH chain starts at its first moving joint).
        tip: The link at the end of the chain; its frame is the default tool.
        tools: Tool name -> link rigidly attached after the last moving joint; None or
            empty: one tool, named after ``tip``, at the tip link.
        name: Robot name (default: the URDF's).
        extended: Give the last joint extended-DH b = beta = 0 (5.12), for calibration.
        compliance: 1-based indices of revolute joints to model as compliant (C = 0).
        measurement: The device; default P with the robot file's default noise.
        parallel_tol: Axes within this (sine of the angle, at most :data:`MAX_PARALLEL_TOL`)
            are taken as parallel (:func:`dh_from_axes`); the default keeps the FK exact.
        hayati: Give every joint whose axis and the next's are within :data:`HAYATI_SIN` of
            parallel Hayati's beta (d = 0 there), exact (docs/parallel-tilt.md): a tilt of such a
            pair can then be calibrated, and a nearly parallel pair is imported as it is.

    Returns:
        The imported robot, the fixed base transform and the construction's notes.

    Raises:
        UrdfError: unreadable file, unknown links, a non-serial path, unsupported joints,
            nearly parallel axes outside ``parallel_tol``, a ``parallel_tol`` outside (0, 0.1].
    """
    source = str(path)
    check_parallel_tol(parallel_tol)
    urdf = _load(path)
    chain_path = _path(urdf, base, tip, source)
    T_tip, chain = _walk(chain_path, source)
    if not chain:
        raise UrdfError(f"{source}: no moving joint between {base!r} and {tip!r}")
    names = [cj.name for cj in chain]
    tool_frames = {}
    for tname, link in (tools or {tip: tip}).items():
        T_link, moving = _walk(_path(urdf, base, link, source, f"--tool {tname}={link}"), source)
        if [m.name for m in moving] != names:
            raise UrdfError(f"{source}: tool link {link!r} is not rigidly attached after the last joint "
                            f"({names[-1]}) of the chain {base!r} -> {tip!r}")
        tool_frames[tname] = (T_link, link)
    return robot_from_chain(chain, T_tip, tool_frames, name or urdf.robot.name or "robot", source,
                            extended=extended, compliance=compliance, measurement=measurement,
                            parallel_tol=parallel_tol, hayati=hayati)


def check_parallel_tol(parallel_tol: float) -> None:
    """Raises UrdfError for a ``parallel_tol`` outside (0, :data:`MAX_PARALLEL_TOL`]."""
    if not (math.isfinite(parallel_tol) and 0 < parallel_tol <= MAX_PARALLEL_TOL):
        raise UrdfError(f"parallel_tol: expected the sine of a small angle in (0, {MAX_PARALLEL_TOL:g}], got "
                        f"{parallel_tol:g}: axes further from parallel are imported exactly")


def robot_from_chain(
    chain: list[ChainJoint],
    T_tip: np.ndarray,
    tool_frames: dict[str, tuple[np.ndarray, str]],
    name: str,
    source: str,
    *,
    extended: bool = False,
    compliance: tuple[int, ...] = (),
    measurement: MeasurementSpec | None = None,
    parallel_tol: float = PARALLEL_TOL,
    urdf_names: bool = True,
    hayati: bool = False,
) -> ImportedRobot:
    """The DH robot of a chain of joint axes at q = 0 (a URDF's, an MJCF's).

    Args:
        chain: The moving joints at q = 0 in the base frame.
        T_tip: T_base_tip at q = 0, shape (4, 4); the flange is placed from it.
        tool_frames: Tool name -> (T_base_tool at q = 0, shape (4, 4); the frame's name in the
            source file), each rigid after the last joint.
        name: Robot name.
        source: The file, for messages.
        extended, compliance, measurement, parallel_tol, hayati: As for :func:`import_urdf`.
        urdf_names: Record the joint and tool frame names as ``urdf_joint`` / ``urdf_link``
            (where they are valid names): the source is a URDF; False: the joint names as
            ``mjcf_joint`` (an MJCF).

    Raises:
        UrdfError: nearly parallel axes outside ``parallel_tol``; a compliance index that is no
            revolute joint of the chain.
    """
    T0, params, notes, approximated = dh_from_axes(chain, T_tip, parallel_tol, source,
                                                   hayati_joints(chain) if hayati else frozenset())
    joints = []
    for i, (cj, (d, theta, a, alpha, tilt)) in enumerate(zip(chain, params, strict=True), start=1):
        if cj.continuous:
            notes.append(f"joint {i} ({cj.name}) is continuous: limits set to [-2 pi, 2 pi]")
        comp = i in compliance
        if comp and cj.kind != "revolute":
            raise UrdfError(f"--compliance: joint {i} ({cj.name}) is prismatic; only revolute joints are compliant")
        sprung = cj.stiffness > 0 and 1.0 / cj.stiffness <= MAX_ABS  # a robot file's bound on C
        if sprung and comp:
            notes.append(f"joint {i} ({cj.name}): stiffness {cj.stiffness:.6g} N m/rad read as its nominal compliance "
                         f"C{i} = 1/stiffness = {1.0 / cj.stiffness:.6g} rad/(N m)")
        elif sprung:
            notes.append(f"joint {i} ({cj.name}) has a stiffness ({cj.stiffness:.6g} N m/rad): not compliant in the "
                         f"robot file unless --compliance names joint {i}")
        last = i == len(chain)
        joints.append(Joint(cj.kind, d, theta, a, alpha, cj.limits, compliance=comp,
                            C=1.0 / cj.stiffness if comp and sprung else 0.0,
                            b=0.0 if (extended and last) else None, beta=0.0 if (extended and last) else tilt,
                            effort=cj.effort, velocity=cj.velocity,
                            urdf_joint=cj.name if urdf_names and is_urdf_name(cj.name) else None,
                            mjcf_joint=cj.name if not urdf_names and is_urdf_name(cj.name) else None))
    bad = [i for i in compliance if not 1 <= i <= len(chain)]
    if bad:
        raise UrdfError(f"--compliance: joint {bad[0]} does not exist; the chain has {len(chain)} joints")
    robot = Robot(name, tuple(joints), (Tool("flange", np.eye(4)),), measurement or MeasurementSpec())
    from calib.kinematics import flange_transforms
    from calib.parameters import ParameterLayout

    beta = ParameterLayout.for_robot(robot).nominal(robot)[: ParameterLayout.for_robot(robot).n_kin]
    T_frame0_flange = flange_transforms(robot, beta, np.zeros((1, len(chain))))[0]
    T_base_flange = T0 @ T_frame0_flange
    out_tools = tuple(Tool(tname, _tidy_transform(np.linalg.solve(T_base_flange, T_link)),
                           link if urdf_names and is_urdf_name(link) else None)
                      for tname, (T_link, link) in tool_frames.items())
    robot = Robot(robot.name, robot.joints, out_tools, robot.measurement)
    # Turning by q about the URDF's axis instead of the model's, s apart, differs by a rotation of
    # 2 sin(q / 2) s <= 2 s, which moves a point at most 2 s times its distance from the axis
    # (<= twice the chain's reach, tools included); pairs add to first order.
    reach = max([float(np.linalg.norm(T[:3, 3] - chain[0].point)) for T in (T_tip, *[T_base_flange @ t.T_flange_tool
                 for t in out_tools])] + [float(np.linalg.norm(j.point - chain[0].point)) for j in chain])
    bound = (4.0 * reach * sum(approximated), 2.0 * sum(approximated))
    return ImportedRobot(robot, T0, tuple(notes), tuple(cj.name for cj in chain), tuple(chain), bound)


def urdf_fk(path, base: str, links: list[str], joint_names: tuple[str, ...], q: np.ndarray) -> np.ndarray:
    """T_base_link at each q from the URDF's own joints (as yourdfpy parses them), shape (N, len(links), 4, 4).

    Each link's joints from ``base`` down, each its ``<origin>`` then its motion: a turn about
    its unit axis (revolute, continuous) or a move along it (prismatic) by its value in ``q``
    (a mimic joint's by its master's; 0 for others), fixed ones their origin alone. Not
    yourdfpy's scene graph: trimesh drops an edge within 1e-8 of identity, so a tool 5e-9 m from
    its link, or a calibrated offset of 3e-9 m, read as 0 and failed the 1e-9 m check that an
    import and a template export are held to (the robots audit).

    Args:
        path: The URDF file.
        base: The base link.
        links: The links wanted (each below ``base``).
        joint_names: The URDF names of q's columns.
        q: Joint values, shape (N, h) [rad or m].

    Raises:
        UrdfError: a link not below ``base`` (:func:`_path`).
    """
    import yourdfpy
    from scipy.spatial.transform import Rotation

    urdf = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False,
                              build_collision_scene_graph=False, load_collision_meshes=False)
    column = {name: k for k, name in enumerate(joint_names)}
    q = np.asarray(q, dtype=float)

    def value(joint) -> np.ndarray:
        if joint.name in column:
            return q[:, column[joint.name]]
        m = joint.mimic
        if m is not None and m.joint in column:
            return (1.0 if m.multiplier is None else m.multiplier) * q[:, column[m.joint]] + (m.offset or 0.0)
        return np.zeros(q.shape[0])

    out = np.empty((q.shape[0], len(links), 4, 4))
    for n, link in enumerate(links):
        T = np.broadcast_to(np.eye(4), (q.shape[0], 4, 4)).copy()
        for joint in _path(urdf, base, link, str(path), what="link"):
            T = T @ (np.eye(4) if joint.origin is None else np.asarray(joint.origin, dtype=float))
            if joint.type in ("revolute", "continuous", "prismatic"):
                axis = np.asarray(joint.axis if joint.axis is not None else [1.0, 0.0, 0.0], dtype=float)
                axis = axis / np.linalg.norm(axis)  # a direction (urdfdom, KDL, pinocchio, MuJoCo)
                M = np.broadcast_to(np.eye(4), T.shape).copy()
                if joint.type == "prismatic":
                    M[:, :3, 3] = value(joint)[:, None] * axis
                else:
                    M[:, :3, :3] = Rotation.from_rotvec(value(joint)[:, None] * axis).as_matrix()
                T = T @ M
        out[:, n] = T
    return out
