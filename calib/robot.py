"""Robot description: joints, tools and measurement device, read from ``robot.toml``.

The file format is a contract documented in README ("Robot file"). All values are SI
(m, rad, rad/(N m)). Frames follow ``T_a_b``: coordinates in frame b mapped to frame a.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from enum import StrEnum
from functools import cached_property
from pathlib import Path

import numpy as np

from calib.errors import CalibError, RobotFileError
from calib.rotations import check_sequence, matrix_from_euler, rpy_from_matrix

JOINT_KINDS = ("revolute", "prismatic")
FILE_FORMAT = 1  # optional top-level ``format = 1``; checked when present
# Plausibility bounds: no robot dimension, angle, limit or compliance in SI units comes
# near 1e6, and beyond it the squared weights of the residuals overflow.
MAX_ABS = 1e6
# Angles of a robot file: beyond these a value is not in radians (a degrees mistake). A revolute
# joint's travel may exceed a turn (an ABB axis 6: +-400 deg), not two turns each way.
MAX_ANGLE_RAD = 2 * math.pi * (1 + 1e-12)
MAX_TRAVEL_RAD = 4 * math.pi * (1 + 1e-12)
# Noise levels: below 1e-12 the weights 1/sigma^2 overflow with any real residual; above
# 1 m or pi rad a device measures nothing.
SIGMA_MIN = 1e-12
SIGMA_P_MAX = 1.0
SIGMA_Z_MAX = math.pi


class MeasurementKind(StrEnum):
    """What a device measures of the tool frame (Table 5.3); the value is the file's string."""

    P = "P"
    PZ = "PZ"
    T = "T"

    @property
    def axes(self) -> tuple[str, ...]:
        """The measured tool axes in residual and CSV order ("x", "y", "z")."""
        return {"P": (), "PZ": ("z",), "T": ("x", "y", "z")}[self.value]

    @property
    def axis_columns(self) -> tuple[int, ...]:
        """The columns of the tool rotation those axes are."""
        return tuple("xyz".index(a) for a in self.axes)

    @property
    def effective_dimension(self) -> int:
        """Effective dimension r of one measurement (Table 5.3): independent equations per pose."""
        return {"P": 3, "PZ": 5, "T": 6}[self.value]


MEASUREMENT_KINDS = tuple(k.value for k in MeasurementKind)


@dataclass(frozen=True)
class Joint:
    """One DH joint, base to flange (thesis 5.7, 5.10, 5.12, 5.18).

    Attributes:
        kind: "revolute" or "prismatic".
        d, theta, a, alpha: Nominal DH parameters [m, rad, m, rad].
        limits: (lower, upper) joint limits [rad or m].
        compliance: Whether the joint has a compliance coefficient C (revolute only).
        C: Nominal compliance [rad/(N m)], 0 for a rigid design.
        b, beta: Extended-DH parameters [m, rad] of the last link (5.12), or None. A joint before
            the last may have ``beta`` alone: Hayati's tilt of the next joint's axis about y_i,
            A_i ... Rx(alpha) Ry(beta), for a pair of (near-)parallel axes (5.3.1,
            docs/parallel-tilt.md).
        effort: Effort limit [N m or N], or None (unknown). Calibration does not use it; a
            URDF import carries it to the URDF export (ROS tools read it).
        velocity: Velocity limit [rad/s or m/s], or None (unknown); as ``effort``.
        urdf_joint: The joint's name in the URDF it was imported from (``fkcal import-urdf``),
            or None; ``fkcal export --template`` checks the template's chain against it.
        mjcf_joint: The joint's name in the MJCF it was imported from (``fkcal import-mjcf``),
            or None; checked likewise by ``fkcal export --format mjcf --template``.
    """

    kind: str
    d: float
    theta: float
    a: float
    alpha: float
    limits: tuple[float, float]
    compliance: bool = False
    C: float = 0.0
    b: float | None = None
    beta: float | None = None
    effort: float | None = None
    velocity: float | None = None
    urdf_joint: str | None = None
    mjcf_joint: str | None = None

    def __post_init__(self):
        # Robots built in code, not only read from a file: what would otherwise compute silently
        # wrong (kind "rev" taken as prismatic) or fail deep in the kinematics (a NaN DH value).
        if self.kind not in JOINT_KINDS:
            raise RobotFileError(f"joint kind {self.kind!r}: expected one of {list(JOINT_KINDS)}")
        if self.b is not None and self.beta is None:
            raise RobotFileError("joint: extended DH needs both b and beta (b given without beta; beta alone is "
                                 "Hayati's tilt, for a joint before the last)")
        optional = ("b", "beta")  # None: not in the link
        for key in ("d", "theta", "a", "alpha", "C", *optional):
            value = getattr(self, key)
            if not (_is_finite_number(value) or (key in optional and value is None)):
                raise RobotFileError(f"joint {key}: expected a finite number, got {value!r}")
        # The robot file's plausibility checks too (_parse_joint): alpha = -90 (degrees) or d = 1e9 built
        # in code wrote a robot file that load_robot then refused (the library audit).
        for key in ("d", "a", "b"):
            if getattr(self, key) is not None and abs(getattr(self, key)) > MAX_ABS:
                raise RobotFileError(f"joint {key}: {getattr(self, key)!r} is not a plausible SI value (|x| <= "
                                     f"{MAX_ABS:g} m)")
        for key in ("theta", "alpha", "beta"):
            if getattr(self, key) is not None and abs(getattr(self, key)) > MAX_ANGLE_RAD:
                raise RobotFileError(f"joint {key}: {getattr(self, key):g} rad is not an angle in radians "
                                     "(|x| <= 2 pi): degrees?")
        if isinstance(self.limits, (str, bytes)) or not hasattr(self.limits, "__len__") or len(self.limits) != 2 or \
                not all(_is_finite_number(v) for v in self.limits) or not self.limits[0] < self.limits[1]:
            raise RobotFileError(f"joint limits {self.limits!r}: expected (lower, upper), finite, lower below upper")
        if self.kind == "revolute" and max(abs(v) for v in self.limits) > MAX_TRAVEL_RAD:
            raise RobotFileError(f"joint limits {tuple(self.limits)!r} reach beyond +-4 pi rad (two turns each way): "
                                 "degrees?")
        if not isinstance(self.compliance, (bool, np.bool_)):
            raise RobotFileError(f"joint compliance: expected True or False, got {self.compliance!r}")
        if self.compliance and self.kind == "prismatic":
            raise RobotFileError("joint compliance: only revolute joints have a compliance model (5.18)")

    @property
    def extended(self) -> bool:
        """Whether the link is extended DH (b and beta, 5.12: the last link only)."""
        return self.b is not None

    @property
    def hayati(self) -> bool:
        """Whether the link has Hayati's beta alone (a joint before the last, docs/parallel-tilt.md)."""
        return self.beta is not None and self.b is None


@dataclass(frozen=True)
class Tool:
    """A flange-to-tool transform (an SMR mount, an instrument tip).

    Attributes:
        name: The tool's name (the CSV column ``tool`` indexes the tools from 0).
        T_flange_tool: Shape (4, 4) [m].
        urdf_link: The URDF link it is (``fkcal import-urdf --tool NAME=LINK``), or None.
    """

    name: str
    T_flange_tool: np.ndarray = field(repr=False)
    urdf_link: str | None = None

    def __post_init__(self):
        if not isinstance(self.name, str):
            raise RobotFileError(f"tool name {self.name!r}: expected a string")
        # A copy, read-only: the robot caches its tools' transforms, so a caller's array changed
        # later had moved the tool in an exported file but not in the kinematics (the API audit).
        T = np.array(self.T_flange_tool, dtype=float)
        if not is_rigid_transform(T, atol=1e-9):
            raise RobotFileError(f"tool {self.name!r}: T_flange_tool must be a finite 4 x 4 rigid transform")
        T.setflags(write=False)
        object.__setattr__(self, "T_flange_tool", T)

    # By value, the transform compared element by element: the generated ones compared arrays as
    # truth values, so robot == robot raised, and hash(robot) too (the library audit).
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Tool):
            return NotImplemented
        return (self.name, self.urdf_link) == (other.name, other.urdf_link) and \
            bool(np.array_equal(self.T_flange_tool, other.T_flange_tool))

    def __hash__(self) -> int:
        return hash((self.name, self.urdf_link, self.T_flange_tool.tobytes()))


@dataclass(frozen=True)
class MeasurementSpec:
    """What the coordinate measuring device measures and how precisely (Table 5.3).

    Attributes:
        kind: P (position), PZ (position and tool z axis) or T (full pose); a plain
            string is converted.
        sigma_p: Position noise, 1 sigma per axis [m].
        sigma_z: Direction noise, 1 sigma per component [rad].
        euler: Euler sequence of the CT rotation R_S (5.14), scipy convention.
    """

    kind: MeasurementKind = MeasurementKind.P
    sigma_p: float = 2.0e-5
    sigma_z: float = 6.1e-4
    euler: str = "ZYX"

    def __post_init__(self):
        try:
            object.__setattr__(self, "kind", MeasurementKind(self.kind))
        except ValueError:
            raise RobotFileError(f"measurement kind {self.kind!r}: expected one of {list(MEASUREMENT_KINDS)}") \
                from None
        for key, hi in (("sigma_p", SIGMA_P_MAX), ("sigma_z", SIGMA_Z_MAX)):
            if not (_is_finite_number(getattr(self, key)) and SIGMA_MIN <= getattr(self, key) <= hi):
                raise RobotFileError(f"measurement {key}: expected a noise level in [{SIGMA_MIN:g}, {hi:g}], "
                                     f"got {getattr(self, key)!r}")
        check_euler_sequence(self.euler, "measurement euler")

    @property
    def effective_dimension(self) -> int:
        return self.kind.effective_dimension


@dataclass(frozen=True)
class ChainStructure:
    """The structure of a robot that the forward kinematics reads on every call.

    Attributes:
        n_dh: Number of DH/EDH parameters (4 per joint, 6 for an extended one, 5 for one with
            Hayati's beta); the compliance parameters follow them in the layout.
        rotation_columns: Layout columns of the parameters that rotate (theta, alpha and
            beta), in chain order, shape (n_rot,).
        translated: Per rotation column, whether the column before it is a translation along
            the same axis (d before theta, a before alpha, b before beta; not a Hayati beta,
            which follows alpha), shape (n_rot,).
        all_translated: ``translated.all()``, read once (no robot without Hayati's beta pays for it).
        theta_columns: Layout column of every joint's theta, shape (h,).
        revolute: Whether each joint is revolute, shape (h,).
        compliant_joints: Indices of the revolute joints with compliance, shape (n_c,).
        compliance_columns: Their C columns (after the DH/EDH block), shape (n_c,).
        tool_offsets: T_flange_tool translation of every tool, shape (n_tools, 3) [m].
        single_tool: Whether the robot has one tool.
        tool_rotations_identity: Whether every tool frame is parallel to the flange.
    """

    n_dh: int
    rotation_columns: np.ndarray
    translated: np.ndarray
    all_translated: bool
    theta_columns: np.ndarray
    revolute: np.ndarray
    compliant_joints: np.ndarray
    compliance_columns: np.ndarray
    tool_offsets: np.ndarray
    single_tool: bool
    tool_rotations_identity: bool

    @property
    def n_rotations(self) -> int:
        return self.rotation_columns.size

    @property
    def all_revolute(self) -> bool:
        return bool(self.revolute.all())


@dataclass(frozen=True)
class Robot:
    """A serial robot's nominal kinematics, tools and measurement device."""

    name: str
    joints: tuple[Joint, ...]
    tools: tuple[Tool, ...]
    measurement: MeasurementSpec
    convention: str = "dh"

    def __post_init__(self):
        object.__setattr__(self, "joints", tuple(self.joints))
        object.__setattr__(self, "tools", tuple(self.tools))
        if not self.joints or not all(isinstance(j, Joint) for j in self.joints):
            raise RobotFileError("robot joints: expected one or more calib.Joint")
        if not self.tools or not all(isinstance(t, Tool) for t in self.tools):
            raise RobotFileError("robot tools: expected one or more calib.Tool")
        if not isinstance(self.measurement, MeasurementSpec):
            raise RobotFileError(f"robot measurement: expected a calib.MeasurementSpec, got {self.measurement!r}")
        if self.convention != "dh":
            raise RobotFileError(f"robot convention {self.convention!r}: only 'dh' is implemented")
        if any(j.extended for j in self.joints[:-1]):
            raise RobotFileError("robot: only the last joint may have extended-DH b and beta (5.12)")
        if self.joints[-1].hayati:
            raise RobotFileError("robot: the last joint's extended DH needs both b and beta (5.12); beta alone "
                                 "(Hayati's tilt of the next axis) is for a joint before the last")
        names = [t.name for t in self.tools]
        if len(set(names)) < len(names):
            raise RobotFileError(f"robot tools: a tool name is used twice ({names})")

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def joint_limits(self) -> np.ndarray:
        """Joint limits, shape (h, 2) [rad or m]."""
        return np.array([j.limits for j in self.joints], dtype=float)

    @cached_property
    def tool_transforms(self) -> np.ndarray:
        """T_flange_tool of every tool, shape (n_tools, 4, 4)."""
        return np.stack([t.T_flange_tool for t in self.tools])

    @cached_property
    def structure(self) -> ChainStructure:
        """What the forward kinematics reads of the chain and tools, computed once."""
        from calib.parameters import ParameterLayout  # here: calib.parameters imports this module

        layout = ParameterLayout.for_robot(self)
        index = layout.index
        kinematic = layout.names[layout.kinematic]
        compliant = np.flatnonzero([j.compliance for j in self.joints])
        T = self.tool_transforms
        rotations = [k for k, n in enumerate(kinematic) if n.startswith(("theta", "alpha", "beta"))]
        translated = np.array([not kinematic[k - 1].startswith("alpha") for k in rotations])
        return ChainStructure(
            n_dh=layout.dh.stop,
            rotation_columns=np.array(rotations),
            translated=translated,
            all_translated=bool(translated.all()),
            theta_columns=np.array([index[f"theta{i}"] for i in range(1, self.n_joints + 1)]),
            revolute=np.array([j.kind == "revolute" for j in self.joints]),
            compliant_joints=compliant,
            compliance_columns=np.array([index[f"C{i + 1}"] for i in compliant], dtype=int),
            tool_offsets=T[:, :3, 3].copy(),
            single_tool=len(self.tools) == 1,
            tool_rotations_identity=bool((T[:, :3, :3] == np.eye(3)).all()),
        )

    def with_measurement(self, **changes) -> Robot:
        """A copy with some measurement settings changed."""
        return replace(self, measurement=replace(self.measurement, **changes))


def is_rigid_transform(T: np.ndarray, atol: float) -> bool:
    """Whether ``T`` is a finite 4 x 4 rigid transform: bottom row [0, 0, 0, 1], its rotation block
    orthonormal within ``atol`` and not a reflection."""
    return (T.shape == (4, 4) and bool(np.isfinite(T).all()) and np.allclose(T[3], [0, 0, 0, 1])
            and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=atol) and np.linalg.det(T[:3, :3]) >= 0)


def _is_finite_number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) and \
        math.isfinite(value)


def transform_from_xyz_rpy(xyz, rpy) -> np.ndarray:
    """Homogeneous transform from URDF-style xyz [m] and rpy [rad].

    R = Rz(yaw) Ry(pitch) Rx(roll), which is scipy's extrinsic "xyz" sequence.
    """
    T = np.eye(4)
    T[:3, :3] = matrix_from_euler("xyz", rpy)
    T[:3, 3] = xyz
    return T


def check_euler_sequence(seq: str, where: str) -> str:
    """Validate a scipy Euler sequence (intrinsic upper case or extrinsic lower case)."""
    try:
        check_sequence(seq)
    except ValueError:
        raise RobotFileError(
            f"{where}: unknown Euler sequence {seq!r}; expected three axes from XYZ with no "
            "two consecutive equal, upper case for intrinsic (e.g. 'ZYX', 'ZYZ') or lower case for extrinsic"
        ) from None
    return seq


def _number(table: dict, key: str, where: str, default=None) -> float:
    if key not in table:
        if default is None:
            raise RobotFileError(f"{where}: missing key '{key}'")
        return default
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RobotFileError(f"{where}.{key}: expected a number, got {value!r}")
    if not math.isfinite(value):
        raise RobotFileError(f"{where}.{key}: expected a finite number, got {value!r}")
    if abs(value) > MAX_ABS:
        raise RobotFileError(f"{where}.{key}: {value!r} is not a plausible SI value (|x| <= {MAX_ABS:g})")
    return float(value)


def _vector(table: dict, key: str, where: str, length: int) -> list[float]:
    value = table.get(key)
    if value is None:
        raise RobotFileError(f"{where}: missing key '{key}'")
    if not isinstance(value, list) or len(value) != length:
        raise RobotFileError(f"{where}.{key}: expected a list of {length} numbers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise RobotFileError(f"{where}.{key}: expected finite numbers, got {value!r}")
        if abs(v) > MAX_ABS:
            raise RobotFileError(f"{where}.{key}: {v!r} is not a plausible SI value (|x| <= {MAX_ABS:g})")
        out.append(float(v))
    return out


def _unknown_keys(table: dict, allowed: set[str], where: str) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise RobotFileError(f"{where}: unknown key {extra[0]!r}; allowed keys are {sorted(allowed)}")


_JOINT_KEYS = {"kind", "d", "theta", "a", "alpha", "limits", "compliance", "C", "b", "beta", "effort", "velocity",
               "urdf_joint", "mjcf_joint"}
_TOOL_KEYS = {"name", "xyz", "rpy", "urdf_link"}
_MEAS_KEYS = {"kind", "sigma_p", "sigma_z", "euler"}
_TOP_KEYS = {"format", "name", "convention", "joint", "tool", "measurement"}


def is_urdf_name(value: object) -> bool:
    """Whether ``value`` can be a robot file's ``urdf_joint`` / ``urdf_link``: a string with a
    visible character and no control, line-break or format character (bidirectional overrides)."""
    return isinstance(value, str) and bool(value.strip()) and value.isprintable()


def _urdf_name(table: dict, key: str, where: str) -> str | None:
    """An optional URDF (or MJCF) joint or link name (:func:`is_urdf_name`)."""
    value = table.get(key)
    if value is not None and not is_urdf_name(value):
        raise RobotFileError(f"{where}.{key}: expected the name of a{'n MJCF' if key.startswith('mjcf') else ' URDF'} "
                             f"{key[5:]} (a string of printable characters), got {value!r}")
    return value



def _parse_joint(table: dict, index: int, n_joints: int) -> Joint:
    where = f"joint[{index}]"
    if not isinstance(table, dict):
        raise RobotFileError(f"{where}: expected a table")
    _unknown_keys(table, _JOINT_KEYS, where)
    kind = table.get("kind")
    if kind not in JOINT_KINDS:
        raise RobotFileError(f"{where}.kind: unknown joint kind {kind!r}; expected one of {list(JOINT_KINDS)}")
    lo, hi = _vector(table, "limits", where, 2)
    if not lo < hi:
        raise RobotFileError(f"{where}.limits: lower limit {lo} must be below upper limit {hi}")
    if kind == "revolute" and max(abs(lo), abs(hi)) > MAX_TRAVEL_RAD:
        raise RobotFileError(f"{where}.limits: [{lo:g}, {hi:g}] reaches beyond +-4 pi rad (two turns each way): "
                             f"degrees? [{math.radians(lo):.3g}, {math.radians(hi):.3g}] rad")
    for key in ("theta", "alpha", "beta"):
        v = table.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) > MAX_ANGLE_RAD:
            raise RobotFileError(f"{where}.{key}: {v:g} rad is not an angle in radians (|x| <= 2 pi): degrees? "
                                 f"{math.radians(v):.5g} rad")
    compliance = table.get("compliance", False)
    if not isinstance(compliance, bool):
        raise RobotFileError(f"{where}.compliance: expected true or false, got {compliance!r}")
    if compliance and kind == "prismatic":
        raise RobotFileError(f"{where}.compliance: only revolute joints have a compliance model (5.18)")
    C = _number(table, "C", where, default=0.0)
    if C < 0:
        raise RobotFileError(f"{where}.C: expected a compliance >= 0 [rad/(N m)], got {C}")
    if "C" in table and not compliance:
        raise RobotFileError(f"{where}.C: given but compliance is not true")
    has_b, has_beta = "b" in table, "beta" in table
    last = index == n_joints - 1
    if has_b != has_beta and (last or has_b):
        raise RobotFileError(f"{where}: extended DH needs both 'b' and 'beta'" + (
            "" if last else " (5.12, the last joint only; a joint before it may have 'beta' alone, Hayati's tilt)"))
    if has_b and not last:
        raise RobotFileError(f"{where}: only the last joint may have extended-DH 'b' and 'beta' (5.12); a joint "
                             "before it may have 'beta' alone (Hayati's tilt of the next axis)")
    rates = {}
    for key in ("effort", "velocity"):
        if key in table:
            rates[key] = _number(table, key, where)
            if rates[key] < 0:
                raise RobotFileError(f"{where}.{key}: expected a limit >= 0, got {rates[key]!r}")
    return Joint(
        urdf_joint=_urdf_name(table, "urdf_joint", where),
        mjcf_joint=_urdf_name(table, "mjcf_joint", where),
        kind=kind,
        d=_number(table, "d", where),
        theta=_number(table, "theta", where),
        a=_number(table, "a", where),
        alpha=_number(table, "alpha", where),
        limits=(lo, hi),
        compliance=compliance,
        C=C,
        b=_number(table, "b", where) if has_b else None,
        beta=_number(table, "beta", where) if has_beta else None,
        **rates,
    )


def robot_from_dict(data: dict, source: str = "robot.toml") -> Robot:
    """Build a :class:`Robot` from the parsed TOML tables.

    Raises:
        RobotFileError: naming ``source`` and the offending key.
    """
    try:
        return _robot_from_dict(data)
    except RobotFileError as err:
        raise RobotFileError(f"{source}: {err}") from None


def _xml_text_ok(text: str) -> bool:
    """Whether XML 1.0 can hold ``text``: no control characters but tab, newline and carriage
    return, no surrogates, no U+FFFE / U+FFFF (names end up in the URDF and MJCF exports)."""
    return all(
        ch in "\t\n\r" or "\x20" <= ch <= "\ud7ff" or "\ue000" <= ch <= "\ufffd" or ch >= "\U00010000"
        for ch in text
    )


def _robot_from_dict(data: dict) -> Robot:
    _unknown_keys(data, _TOP_KEYS, "top level")
    check_file_format(data, RobotFileError)
    name = data.get("name", "robot")
    if not isinstance(name, str):
        raise RobotFileError(f"name: expected a string, got {name!r}")
    if not _xml_text_ok(name):
        raise RobotFileError(f"name: expected no control characters (the name goes into URDF/MJCF), got {name!r}")
    convention = data.get("convention", "dh")
    if convention != "dh":
        raise RobotFileError(f"convention: unknown convention {convention!r}; expected 'dh'")
    joints_raw = data.get("joint")
    if not isinstance(joints_raw, list) or not joints_raw:
        raise RobotFileError("joint: expected at least one [[joint]] table")
    joints = tuple(_parse_joint(t, i, len(joints_raw)) for i, t in enumerate(joints_raw))
    for key in ("urdf_joint", "mjcf_joint"):
        seen: dict[str, int] = {}
        for i, j in enumerate(joints):
            value = getattr(j, key)
            if value is not None and seen.setdefault(value, i) != i:
                raise RobotFileError(f"joint[{i}].{key}: {value!r} is joint[{seen[value]}]'s too; a "
                                     f"{key[:4].upper()} joint moves one joint of the chain")

    tools_raw = data.get("tool", [{"name": "flange", "xyz": [0.0, 0.0, 0.0], "rpy": [0.0, 0.0, 0.0]}])
    if not isinstance(tools_raw, list) or not tools_raw:
        raise RobotFileError("tool: expected a list of [[tool]] tables")
    tools: list[Tool] = []
    for i, t in enumerate(tools_raw):
        where = f"tool[{i}]"
        if not isinstance(t, dict):
            raise RobotFileError(f"{where}: expected a table")
        _unknown_keys(t, _TOOL_KEYS, where)
        tname = t.get("name", f"tool{i}")
        if not isinstance(tname, str):
            raise RobotFileError(f"{where}.name: expected a string")
        if not _xml_text_ok(tname):
            raise RobotFileError(f"{where}.name: expected no control characters (the name goes into URDF/MJCF), "
                                 f"got {tname!r}")
        xyz = _vector(t, "xyz", where, 3)
        rpy = _vector(t, "rpy", where, 3) if "rpy" in t else [0.0, 0.0, 0.0]
        if max(abs(v) for v in rpy) > MAX_ANGLE_RAD:
            raise RobotFileError(f"{where}.rpy: {rpy} is not in radians (|x| <= 2 pi): degrees? "
                                 f"{[round(math.radians(v), 5) for v in rpy]} rad")
        if any(t.name == tname for t in tools):
            raise RobotFileError(f"{where}.name: tool name {tname!r} is used twice")
        tools.append(Tool(tname, transform_from_xyz_rpy(xyz, rpy), _urdf_name(t, "urdf_link", where)))

    m = data.get("measurement", {})
    if not isinstance(m, dict):
        raise RobotFileError("measurement: expected a table")
    _unknown_keys(m, _MEAS_KEYS, "measurement")
    kind = m.get("kind", "P")
    if kind not in MEASUREMENT_KINDS:
        raise RobotFileError(f"measurement.kind: unknown kind {kind!r}; expected one of {list(MEASUREMENT_KINDS)}")
    sigma_p = _number(m, "sigma_p", "measurement", default=2.0e-5)
    sigma_z = _number(m, "sigma_z", "measurement", default=6.1e-4)
    for key, val, hi in (("sigma_p", sigma_p, SIGMA_P_MAX), ("sigma_z", sigma_z, SIGMA_Z_MAX)):
        if val <= 0:
            raise RobotFileError(f"measurement.{key}: expected a positive noise level, got {val}")
        if not SIGMA_MIN <= val <= hi:
            raise RobotFileError(f"measurement.{key}: expected a noise level in [{SIGMA_MIN:g}, {hi:g}], got {val}")
    euler = check_euler_sequence(m.get("euler", "ZYX"), "measurement.euler")
    return Robot(
        name=name,
        joints=joints,
        tools=tuple(tools),
        measurement=MeasurementSpec(kind=kind, sigma_p=sigma_p, sigma_z=sigma_z, euler=euler),
        convention=convention,
    )


def load_robot(path: str | Path) -> Robot:
    """Read and validate a ``robot.toml``.

    Raises:
        RobotFileError: the file is missing, not TOML, or has a bad key.
    """
    path = Path(path)
    return robot_from_dict(read_toml(path, RobotFileError), source=str(path))


def check_file_format(data: dict, error: type[CalibError]) -> None:
    """An optional top-level ``format`` must be the version this release reads."""
    if "format" in data and (isinstance(data["format"], bool) or data["format"] != FILE_FORMAT):
        raise error(f"format: this fkcal reads format = {FILE_FORMAT}, got {data['format']!r}")


def read_toml(path: Path, error: type[CalibError]) -> dict:
    """Parse a TOML file, turning every way it can fail into one line of ``error``."""
    try:
        with path.open("rb") as fh:
            raw = fh.read()
        return tomllib.loads(raw.removeprefix(b"\xef\xbb\xbf").decode("utf-8"))  # a UTF-8 BOM (an editor's) is dropped
    except FileNotFoundError:
        raise error(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as err:
        raise error(f"{path}: not valid TOML ({err})") from None
    except UnicodeDecodeError as err:
        raise error(f"{path}: not valid TOML (not UTF-8 text: {err.reason} at byte {err.start})") from None
    except OSError as err:
        raise error(f"{path}: cannot read ({err.strerror or err})") from None


def _toml_string(text: str) -> str:
    """A TOML basic string: quote, backslash and control characters escaped."""
    out = []
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif (ord(ch) < 0x20 and ch != "\t") or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_float(value) -> str:
    return repr(float(value))  # float(): numpy scalars repr as 'np.float64(...)'


def robot_to_toml(robot: Robot) -> str:
    """Serialize a robot back to the ``robot.toml`` format (exact float repr)."""
    num = _toml_float
    lines = [f"format = {FILE_FORMAT}", f"name = {_toml_string(robot.name)}",
             f"convention = {_toml_string(robot.convention)}", ""]
    for j in robot.joints:
        lines.append("[[joint]]")
        lines.append(f"kind = {_toml_string(j.kind)}")
        for key in ("d", "theta", "a", "alpha"):
            lines.append(f"{key} = {num(getattr(j, key))}")
        if j.extended:
            lines.append(f"b = {num(j.b)}")
        if j.beta is not None:
            lines.append(f"beta = {num(j.beta)}")
        lines.append(f"limits = [{num(j.limits[0])}, {num(j.limits[1])}]")
        lines.append(f"compliance = {'true' if j.compliance else 'false'}")
        if j.compliance and j.C != 0.0:
            lines.append(f"C = {num(j.C)}")
        for key in ("effort", "velocity"):
            if getattr(j, key) is not None:
                lines.append(f"{key} = {num(getattr(j, key))}")
        if j.urdf_joint is not None:
            lines.append(f"urdf_joint = {_toml_string(j.urdf_joint)}")
        if j.mjcf_joint is not None:
            lines.append(f"mjcf_joint = {_toml_string(j.mjcf_joint)}")
        lines.append("")
    for t in robot.tools:
        T = t.T_flange_tool
        rpy = rpy_from_matrix(T[:3, :3])  # the rotation exact, near a gimbal lock too
        lines.append("[[tool]]")
        lines.append(f"name = {_toml_string(t.name)}")
        lines.append("xyz = [" + ", ".join(num(v) for v in T[:3, 3]) + "]")
        lines.append("rpy = [" + ", ".join(num(v) for v in rpy) + "]")
        if t.urdf_link is not None:
            lines.append(f"urdf_link = {_toml_string(t.urdf_link)}")
        lines.append("")
    m = robot.measurement
    lines += [
        "[measurement]",
        f"kind = {_toml_string(m.kind)}",
        f"sigma_p = {num(m.sigma_p)}",
        f"sigma_z = {num(m.sigma_z)}",
        f"euler = {_toml_string(m.euler)}",
        "",
    ]
    return "\n".join(lines)
