"""Pose constraints C(q) of a design (thesis 5.20-5.22, 7.4, 7.5) and ``design.toml`` (docs/design.md, 5).

``design.toml`` (SI units; unknown keys are errors; every table optional)::

    format = 1                      # optional
    tools = [0, 1, 2]               # tool indices candidates may use (default: all)
    [joints]
    limits = [[lo, hi], ...]        # per joint, within robot.toml's limits [rad or m]
    [workspace]                     # box for the tool point
    frame = "cmm"                   # "cmm" (device frame {m}) or "base" ({b})
    min = [x, y, z]                 # [m]
    max = [x, y, z]                 # [m]
    [tool_angle]                    # angle between the tool z axis and a device axis (7.5)
    axis = [0, 0, 1]                # in {m}
    min_deg = 60.0                  # default 0
    max_deg = 180.0                 # default 180
    [facing]                        # tracker acceptance: tool z axis toward the device origin
    max_deg = 30.0
    [noise]
    joint_sigma = [s1, ..., sh]     # encoder noise per joint [rad or m] for V_e (--joint-sigma wins)
    [spread]                        # objective term of 7.7 (point-by-point design only)
    joint = 3
    h = 0.04
    sigma_th = 1.3e-3
    r = 2e-4
    [collision]                     # self-collision veto on an MJCF scene (calib.design.collision)
    scene = "scene.xml"             # relative to this file's folder
    joints = ["joint1_joint", ...]  # default joint{i}_joint, else joint{i}
    margin_m = 0.0                  # a pair closer than this counts as a contact [m]
    ignore = [["link1_link", "link3_link"]]   # body pairs allowed to touch
    obstacles = ["device_link"]     # bodies outside the robot it must not touch (a device)

Every constraint is written ``g(q) >= 0`` so an optimizer can use it directly, except the
self-collision veto: contact is a yes/no answer with no useful gradient, so it is not a
column of :meth:`Constraints.evaluate`; :meth:`Constraints.satisfied` applies it on top
(the sampler and the pool filter reject colliding poses, the point-by-point search
rejects a colliding optimum and tries its next start).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib.design.collision import CollisionCheck
from calib.design.errors import DesignError
from calib.design.information import PoseFeatures
from calib.design.spread import Spread
from calib.identify import JOINT_SIGMA_MAX
from calib.robot import MAX_ABS, Robot

FORMAT = 1
MAX_WORKSPACE_M = 100.0  # a workspace box's coordinates [m]: no robot's tool point reaches further

_TOP = {"format", "tools", "joints", "workspace", "tool_angle", "facing", "noise", "spread", "collision"}
_KEYS = {
    "joints": {"limits"},
    "workspace": {"frame", "min", "max"},
    "tool_angle": {"axis", "min_deg", "max_deg"},
    "facing": {"max_deg"},
    "noise": {"joint_sigma"},
    "spread": {"joint", "h", "sigma_th", "r"},
    "collision": {"scene", "joints", "margin_m", "ignore", "obstacles"},
}
FRAMES = ("cmm", "base")


@dataclass(frozen=True)
class Workspace:
    """Box for the tool point: ``min <= p <= max`` in ``frame`` ("cmm" or "base") [m]."""

    frame: str
    min: tuple[float, float, float]
    max: tuple[float, float, float]


@dataclass(frozen=True)
class ToolAngle:
    """``min_deg <= angle(tool z in {m}, axis) <= max_deg`` (7.5: phi >= phi_th)."""

    axis: tuple[float, float, float]
    min_deg: float = 0.0
    max_deg: float = 180.0


@dataclass(frozen=True)
class Facing:
    """The tool z axis within ``max_deg`` of the direction from the tool point to the device origin."""

    max_deg: float


@dataclass(frozen=True)
class Constraints:
    """All constraints of a design.

    Attributes:
        limits: Joint limits, shape (h, 2) [rad or m] (robot.toml's, optionally narrowed).
        tools: Tool indices candidates may use.
        workspace, tool_angle, facing: Optional constraints.
        spread: Optional spread term of the point-by-point objective (7.7).
        joint_sigma: Optional encoder noise per joint, shape (h,) [rad or m].
        source: Where the constraints came from, for messages.
        collision: Optional self-collision veto (not a column of :meth:`evaluate`; part of
            :meth:`satisfied`).
    """

    limits: np.ndarray
    tools: tuple[int, ...]
    workspace: Workspace | None = None
    tool_angle: ToolAngle | None = None
    facing: Facing | None = None
    spread: Spread | None = None
    joint_sigma: tuple[float, ...] | None = None
    source: str = "<constraints>"
    collision: CollisionCheck | None = None

    @classmethod
    def for_robot(cls, robot: Robot) -> Constraints:
        """Joint limits of the robot file only, every tool."""
        return cls(robot.joint_limits.copy(), tuple(range(len(robot.tools))), source="robot.toml")

    @property
    def names(self) -> tuple[str, ...]:
        """Name of each column of :meth:`evaluate`."""
        h = self.limits.shape[0]
        out = [f"q{i + 1} >= lower limit" for i in range(h)] + [f"q{i + 1} <= upper limit" for i in range(h)]
        if self.workspace is not None:
            out += [f"workspace {c} >= min" for c in "xyz"] + [f"workspace {c} <= max" for c in "xyz"]
        if self.tool_angle is not None:
            out += ["tool angle <= max_deg", "tool angle >= min_deg"]
        if self.facing is not None:
            out += ["facing angle <= max_deg"]
        return tuple(out)

    def evaluate(self, q: np.ndarray, feat: PoseFeatures, margin: float = 0.0) -> np.ndarray:
        """Constraint values g >= 0 when feasible, shape (N, len(names)).

        Args:
            q: Joint values, shape (N, h).
            feat: Modelled tool poses of q at the prior.
            margin: Tighten every constraint by this much (m for the box, cosine for the angles).
        """
        lo, hi = self.limits[:, 0], self.limits[:, 1]
        cols = [q - lo, hi - q]
        if self.workspace is not None:
            p = feat.p_m if self.workspace.frame == "cmm" else feat.p_b
            cols += [p - np.array(self.workspace.min), np.array(self.workspace.max) - p]
        if self.tool_angle is not None:
            a = np.array(self.tool_angle.axis)
            c = feat.z_m @ a
            cols.append((c - math.cos(math.radians(self.tool_angle.max_deg)))[:, None])
            cols.append((math.cos(math.radians(self.tool_angle.min_deg)) - c)[:, None])
        if self.facing is not None:
            u = -feat.p_m / np.maximum(np.linalg.norm(feat.p_m, axis=1, keepdims=True), 1e-300)
            cols.append((np.sum(feat.z_m * u, axis=1) - math.cos(math.radians(self.facing.max_deg)))[:, None])
        return np.concatenate(cols, axis=1) - margin

    def collides(self, q: np.ndarray) -> np.ndarray:
        """Per pose: the self-collision veto rejects it, shape (N,) bool (all False without one)."""
        q = np.asarray(q, dtype=float)
        if self.collision is None:
            return np.zeros(q.shape[0], dtype=bool)
        return self.collision.collides(q)

    def satisfied(self, q: np.ndarray, feat: PoseFeatures, tool: np.ndarray | None = None) -> np.ndarray:
        """Per pose: every constraint holds, the tool (if given) is one of :attr:`tools` and,
        with a collision check, no self-collision, shape (N,) bool (the contact check runs
        only on poses that pass the others)."""
        ok = np.all(self.evaluate(q, feat) >= 0.0, axis=1)
        if tool is not None:
            ok &= np.isin(tool, self.tools)
        if self.collision is not None and ok.any():
            idx = np.flatnonzero(ok)
            ok[idx[self.collision.collides(np.asarray(q)[idx])]] = False
        return ok


def _err(source: str, where: str, what: str) -> DesignError:
    return DesignError(f"{source}: {where}: {what}")


SPREAD_MIN = 1e-12  # rad or m: a spread threshold below this is below any encoder's resolution


def _num(table: dict, key: str, source: str, where: str, default: float | None = None) -> float:
    if key not in table:
        if default is None:
            raise _err(source, where, f"missing key '{key}'")
        return default
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _err(source, f"{where}.{key}", f"expected a finite number, got {v!r}")
    return float(v)


def _vec3(table: dict, key: str, source: str, where: str) -> tuple[float, float, float]:
    v = table.get(key)
    if v is None:
        raise _err(source, where, f"missing key '{key}'")
    if (
        not isinstance(v, list)
        or len(v) != 3
        or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in v)
    ):
        raise _err(source, f"{where}.{key}", f"expected a list of 3 finite numbers, got {v!r}")
    return (float(v[0]), float(v[1]), float(v[2]))


def _collision(t: dict, robot: Robot, limits: np.ndarray, source: str, base: Path | None) -> CollisionCheck:
    scene = t.get("scene")
    if scene is None:
        raise _err(source, "collision", "missing key 'scene' (an MJCF file)")
    if not isinstance(scene, str) or not scene:
        raise _err(source, "collision.scene", f"expected an MJCF file name, got {scene!r}")
    path = Path(scene)
    if not path.is_absolute() and base is not None:
        path = base / path
    joints = t.get("joints")
    h = robot.n_joints
    if joints is not None and (
        not isinstance(joints, list) or len(joints) != h or not all(isinstance(x, str) and x for x in joints)
    ):
        raise _err(source, "collision.joints", f"expected {h} MJCF joint names (one per robot joint), got {joints!r}")
    margin = _num(t, "margin_m", source, "collision", 0.0)
    if margin < 0:
        raise _err(source, "collision.margin_m", f"expected a distance >= 0 [m], got {margin}")
    ignore = t.get("ignore", [])
    ok = isinstance(ignore, list) and all(
        isinstance(p, list) and len(p) == 2 and all(isinstance(x, str) and x for x in p) for p in ignore
    )
    if not ok:
        raise _err(source, "collision.ignore", f"expected a list of [body, body] name pairs, got {ignore!r}")
    obstacles = t.get("obstacles", [])
    if not isinstance(obstacles, list) or not all(isinstance(x, str) and x for x in obstacles):
        raise _err(source, "collision.obstacles", f"expected a list of MJCF body names, got {obstacles!r}")
    return CollisionCheck(
        path,
        limits,
        joints=None if joints is None else tuple(joints),
        margin=margin,
        ignore=tuple((p[0], p[1]) for p in ignore),
        kinds=tuple(j.kind for j in robot.joints),
        where=f"{source}: collision",
        obstacles=tuple(obstacles),
    )


def constraints_from_dict(
    data: dict, robot: Robot, source: str = "design.toml", base: str | Path | None = None
) -> Constraints:
    """Build :class:`Constraints` from parsed design.toml tables (see module docstring).

    Args:
        data: The parsed tables.
        robot: The robot the constraints are for.
        source: Where the tables came from, for messages.
        base: Folder a relative ``[collision] scene`` is resolved in (the design.toml's;
            default: the working directory).

    Raises:
        DesignError: one line naming the file, the key and what is expected.
    """
    extra = sorted(set(data) - _TOP)
    if extra:
        raise _err(source, "top level", f"unknown key {extra[0]!r}; allowed keys are {sorted(_TOP)}")
    for name, allowed in _KEYS.items():
        if name in data:
            if not isinstance(data[name], dict):
                raise _err(source, name, "expected a table")
            bad = sorted(set(data[name]) - allowed)
            if bad:
                raise _err(source, name, f"unknown key {bad[0]!r}; allowed keys are {sorted(allowed)}")
    if "format" in data and (isinstance(data["format"], bool) or data["format"] != FORMAT):
        raise _err(source, "format", f"expected {FORMAT}, got {data['format']!r}")
    h = robot.n_joints
    n_tools = len(robot.tools)
    tools = data.get("tools", list(range(n_tools)))
    if (
        not isinstance(tools, list)
        or not tools
        or any(isinstance(t, bool) or not isinstance(t, int) or not 0 <= t < n_tools for t in tools)
    ):
        raise _err(source, "tools", f"expected a non-empty list of tool indices 0..{n_tools - 1}, got {tools!r}")
    limits = robot.joint_limits.copy()
    if "joints" in data:
        lim = data["joints"].get("limits")
        if not isinstance(lim, list) or len(lim) != h:
            raise _err(source, "joints.limits", f"expected {h} pairs [lo, hi] [rad or m], got {lim!r}")
        for i, pair in enumerate(lim):
            ok = isinstance(pair, list) and len(pair) == 2
            ok = ok and all(not isinstance(x, bool) and isinstance(x, (int, float)) and math.isfinite(x) for x in pair)
            if not ok or not pair[0] < pair[1]:
                raise _err(source, f"joints.limits[{i}]", f"expected [lo, hi] with lo < hi, got {pair!r}")
            rlo, rhi = robot.joint_limits[i]
            if pair[0] < rlo - 1e-12 or pair[1] > rhi + 1e-12:
                raise _err(
                    source, f"joints.limits[{i}]", f"{pair} exceeds the robot file's limits [{rlo:.6g}, {rhi:.6g}]"
                )
            limits[i] = pair
    ws = None
    if "workspace" in data:
        t = data["workspace"]
        frame = t.get("frame", "cmm")
        if frame not in FRAMES:
            raise _err(source, "workspace.frame", f"expected one of {list(FRAMES)}, got {frame!r}")
        lo3, hi3 = _vec3(t, "min", source, "workspace"), _vec3(t, "max", source, "workspace")
        for key, v in (("min", lo3), ("max", hi3)):  # in mm, or 1e300 for "no bound": found 0 feasible poses
            if max(abs(x) for x in v) > MAX_WORKSPACE_M:
                raise _err(source, f"workspace.{key}", f"{list(v)} is not plausible; expected |x| <= "
                           f"{MAX_WORKSPACE_M:g} m (in mm?); leave an axis unbounded with a wide box")
        if not all(a < b for a, b in zip(lo3, hi3, strict=True)):
            raise _err(source, "workspace", f"min {list(lo3)} must be below max {list(hi3)} on every axis")
        ws = Workspace(frame, lo3, hi3)
    ta = None
    if "tool_angle" in data:
        t = data["tool_angle"]
        axis = np.array(_vec3(t, "axis", source, "tool_angle"))
        norm = float(np.linalg.norm(axis))
        if norm == 0:
            raise _err(source, "tool_angle.axis", "expected a non-zero vector")
        lo_d = _num(t, "min_deg", source, "tool_angle", 0.0)
        hi_d = _num(t, "max_deg", source, "tool_angle", 180.0)
        if not 0 <= lo_d < hi_d <= 180:
            raise _err(source, "tool_angle", f"expected 0 <= min_deg < max_deg <= 180, got {lo_d}, {hi_d}")
        a = axis / norm
        ta = ToolAngle((float(a[0]), float(a[1]), float(a[2])), lo_d, hi_d)
    fc = None
    if "facing" in data:
        m = _num(data["facing"], "max_deg", source, "facing")
        if not 0 < m <= 180:
            raise _err(source, "facing.max_deg", f"expected 0 < max_deg <= 180, got {m}")
        fc = Facing(m)
    sp = None
    if "spread" in data:
        t = data["spread"]
        j = t.get("joint")
        if isinstance(j, bool) or not isinstance(j, int) or not 1 <= j <= h:
            raise _err(source, "spread.joint", f"expected a joint number 1..{h}, got {j!r}")
        hh = _num(t, "h", source, "spread")
        sth = _num(t, "sigma_th", source, "spread")
        r = _num(t, "r", source, "spread")
        if hh < 0 or sth <= 0 or r < 0 or r >= 2 * sth:
            raise _err(source, "spread", f"expected h >= 0, sigma_th > 0, 0 <= r < 2 sigma_th; got {hh}, {sth}, {r}")
        if hh > MAX_ABS or not SPREAD_MIN <= sth <= MAX_ABS:  # -h log c stays a plausible, finite number
            raise _err(source, "spread", f"expected h <= {MAX_ABS:g} and {SPREAD_MIN:g} <= sigma_th <= {MAX_ABS:g} "
                                         f"[rad or m]; got h = {hh:g}, sigma_th = {sth:g}")
        sp = Spread(j, hh, sth, r)
    js = None
    if "noise" in data:
        v = data["noise"].get("joint_sigma")
        ok = isinstance(v, list) and len(v) == h
        ok = ok and all(
            not isinstance(x, bool) and isinstance(x, (int, float)) and 0 <= x <= JOINT_SIGMA_MAX for x in v
        )
        if not ok:
            raise _err(
                source, "noise.joint_sigma", f"expected {h} numbers in [0, {JOINT_SIGMA_MAX:g}] [rad or m], got {v!r}"
            )
        js = tuple(float(x) for x in v)
    col = None
    if "collision" in data:
        col = _collision(data["collision"], robot, limits, source, None if base is None else Path(base))
    return Constraints(limits, tuple(int(x) for x in tools), ws, ta, fc, sp, js, source, col)


def load_constraints(path: str | Path, robot: Robot) -> Constraints:
    """Read a design.toml.

    Raises:
        DesignError: missing file, bad TOML, unknown key or bad value (one line).
    """
    path = Path(path)
    try:
        with path.open("rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise DesignError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as err:
        raise DesignError(f"{path}: not valid TOML ({err})") from None
    except (OSError, UnicodeDecodeError) as err:
        raise DesignError(f"{path}: cannot read ({err})") from None
    return constraints_from_dict(data, robot, source=str(path), base=path.parent)
