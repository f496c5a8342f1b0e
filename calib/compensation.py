"""Compensation: joint values on the calibrated model that reach what the nominal model would.

A robot controller runs the nominal kinematics: commanding q_nom it believes the tool is
at ``T_nom(q_nom)``. The calibrated model says where it really goes. Compensation solves
inverse kinematics on the calibrated model (:func:`calib.ik.solve_ik`) for the targets,
so the compensated command q_cal puts the real tool where the nominal model meant it
to be. Targets are either joint values of the nominal model (the pose the nominal model
would reach is computed, with its own compliance if torques are given) or Cartesian tool
poses in the base frame. Joint torques, when given, enter the calibrated model's
compliance (``q + C tau``, 5.17), so the solved q is the encoder value to command.

Targets CSV (one row per target, a header row, SI units): ``q1..qh`` (joint targets) or
``px,py,pz`` (Cartesian, base frame [m]) with optional ``zx,zy,zz`` (tool z axis: a
position + axis target) and ``xx,xy,xz`` (with z: a full-pose target); optional
``tau1..tauh`` [N m or N] and ``tool`` (index into the robot file's tools, default 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib.csvtable import missing_column, read_table
from calib.data import (
    UNIT_TOLERANCE,
    check_header,
    columns_csv,
    csv_index,
    csv_numbers,
    degrees_hint,
    read_text_file,
)
from calib.errors import DataError, ParameterError, RobotFileError
from calib.ik import solve_ik_many
from calib.kinematics import tool_poses
from calib.parameters import ParameterLayout
from calib.robot import MAX_ABS, Robot

MATCH_CHOICES = ("auto", "P", "PZ", "T")
# A compensation moves a joint by the model error over the Jacobian: a few mrad (or tenths of
# a mm) for a calibration's errors. Beyond these the target is near a singularity of the
# calibrated model (the correction is amplified) or the IK took another branch.
FAR_REVOLUTE_RAD = 0.1
FAR_PRISMATIC_M = 0.01


@dataclass(frozen=True)
class Targets:
    """Compensation targets.

    Attributes:
        kind: "joints" (nominal joint values) or "poses" (Cartesian, base frame).
        tool: Tool index per target, shape (N,).
        q: Nominal joint values, shape (N, h) [rad or m], or None.
        tau: Joint torques, shape (N, h) [N m or N], or None.
        p: Target tool points, shape (N, 3) [m] ("poses"), or None.
        z: Target tool z axes, shape (N, 3), or None.
        x: Target tool x axes, shape (N, 3), or None (with z: full pose).
        source: Where they came from.
        rows: file line of each target (the first line is 1), shape (N,), or None
            (then the targets are lines 2..N+1).
    """

    kind: str
    tool: np.ndarray
    q: np.ndarray | None = None
    tau: np.ndarray | None = None
    p: np.ndarray | None = None
    z: np.ndarray | None = None
    x: np.ndarray | None = None
    source: str = "<memory>"
    rows: np.ndarray | None = None

    def __post_init__(self):
        # Built in code too: a kind typo ("joint") or a tool list is named here, not deep in the IK.
        if self.kind not in ("joints", "poses"):
            raise DataError(f"{self.source}: target kind {self.kind!r}; expected 'joints' or 'poses'")
        tool = np.asarray(self.tool)
        if tool.ndim != 1 or tool.dtype.kind not in "iuf" or not np.all(np.isfinite(tool)) or \
                not np.all(tool == np.round(tool)):
            raise DataError(f"{self.source}: tool must be whole tool indices, one per target (shape {tool.shape})")
        object.__setattr__(self, "tool", tool.astype(int, copy=False))
        n = tool.shape[0]
        if self.rows is not None and np.shape(self.rows) != (n,):
            raise DataError(f"{self.source}: rows must give one file line per target ({n}), got shape "
                            f"{np.shape(self.rows)}")
        for key, width in (("q", None), ("tau", None), ("p", 3), ("z", 3), ("x", 3)):
            value = getattr(self, key)
            if value is None:
                continue
            try:
                arr = np.asarray(value, dtype=float)
            except (TypeError, ValueError):
                raise DataError(f"{self.source}: {key} is not an array of numbers") from None
            if arr.ndim != 2 or arr.shape[0] != n or (width is not None and arr.shape[1] != width):
                raise DataError(f"{self.source}: {key} must have one row per target ({n}) and "
                                f"{width or 'h'} columns, got shape {arr.shape}")
            if not np.isfinite(arr).all():  # else named as the computed target_p (the library audit)
                r = int(np.argmax(~np.isfinite(arr).all(axis=1)))
                raise DataError(f"{self.source}, row {self.lines[r]}: {key}: expected finite numbers")
            object.__setattr__(self, key, arr)

    @property
    def n(self) -> int:
        return self.tool.shape[0]

    @property
    def lines(self) -> np.ndarray:
        """The file line of each target, shape (N,)."""
        return self.rows if self.rows is not None else np.arange(2, self.n + 2)


@dataclass(frozen=True)
class Compensation:
    """Compensated joint values.

    Attributes:
        q: Joint values on the calibrated model, shape (N, h) [rad or m].
        success: IK met its tolerances, shape (N,).
        position_error_m: IK residual: calibrated-model tool point vs target, shape (N,) [m].
        angle_error_rad: IK residual of the tool axis / rotation, shape (N,) [rad].
        match: What was matched per target: "P", "PZ" or "T".
        uncompensated_error_m: For joint targets, |p_cal(q_nom) - p_nom(q_nom)|, the error
            the compensation removes, shape (N,) [m]; None for Cartesian targets.
    """

    q: np.ndarray
    success: np.ndarray
    position_error_m: np.ndarray
    angle_error_rad: np.ndarray
    match: str
    uncompensated_error_m: np.ndarray | None


def parse_targets(text: str, robot: Robot, source: str = "<csv>") -> Targets:
    """Parse a targets CSV (module docstring) for a robot.

    Raises:
        DataError: naming the file, row and column.
    """
    h = robot.n_joints
    groups = {
        "q": [f"q{i}" for i in range(1, h + 1)],
        "tau": [f"tau{i}" for i in range(1, h + 1)],
        "p": ["px", "py", "pz"],
        "z": ["zx", "zy", "zz"],
        "x": ["xx", "xy", "xz"],
    }
    present: dict[str, bool] = {}

    def check(header: list[str]) -> None:
        check_header(header, {c for cols in groups.values() for c in cols} | {"tool"}, h, source)
        for g, cols in groups.items():
            have = [c in header for c in cols]
            if any(have) and not all(have):
                missing = cols[have.index(False)]
                raise DataError(f"{source}: missing column '{missing}'{missing_column(header, missing)}; give all "
                                f"of {','.join(cols)} or none")
            present[g] = all(have)
        if present["q"] == present["p"]:
            hint = "" if present["q"] else missing_column(header, "q1") or missing_column(header, "px")
            raise DataError(f"{source}: expected either joint targets q1..q{h} (of the nominal model) or Cartesian "
                            f"targets px,py,pz (base frame), and not both{hint}")
        if present["q"] and (present["z"] or present["x"]):
            raise DataError(f"{source}: columns zx.. / xx.. belong to Cartesian targets, not to joint targets "
                            f"q1..q{h}")
        if present["x"] and not present["z"]:
            raise DataError(f"{source}: a full-pose target needs zx,zy,zz with xx,xy,xz")

    table = read_table(text, source, check)
    col = table.column()
    values: dict[str, list] = {g: [] for g in groups}
    tools = []
    lines = []
    for line, row in zip(table.lines, table.rows, strict=True):
        for g, cols in groups.items():
            if present[g]:
                values[g].append(csv_numbers(row, cols, col, source, line))
        if "tool" in col:
            cell = row[col["tool"]].strip()
            try:
                t = csv_index(cell)
            except ValueError:
                raise DataError(f"{source}, row {line}, column tool: expected an integer index, got {cell!r}") from None
            if not 0 <= t < len(robot.tools):
                raise DataError(f"{source}, row {line}, column tool: index {t} out of range; the robot file "
                                f"defines {len(robot.tools)} tool(s), indexed 0..{len(robot.tools) - 1}")
        else:
            t = 0
        tools.append(t)
        lines.append(line)
    if not lines:
        raise DataError(f"{source}: no data rows")
    arr = {g: np.array(v, dtype=float) if present[g] else None for g, v in values.items()}
    for g, v in arr.items():
        if v is None:
            continue
        big = np.abs(v) > MAX_ABS
        if big.any():
            r, c = np.unravel_index(np.argmax(big), big.shape)
            raise DataError(f"{source}, row {lines[r]}, column {groups[g][c]}: {v[r, c]:.6g} is not a plausible SI "
                            f"value (|x| <= {MAX_ABS:g})")
    # Axes as the measurement CSV takes them (rounded to a few digits), then made exactly orthonormal.
    for g in ("z", "x"):
        axis = arr[g]
        if axis is not None:
            norm = np.linalg.norm(axis, axis=1)
            bad = np.abs(norm - 1) > UNIT_TOLERANCE
            if bad.any():
                raise DataError(f"{source}, row {lines[int(np.argmax(bad))]}, columns {g}x,{g}y,{g}z: norm "
                                f"{norm[np.argmax(bad)]:.9g}; expected a unit vector (within {UNIT_TOLERANCE:g})")
            arr[g] = axis / norm[:, None]
    if arr["x"] is not None and arr["z"] is not None:
        dots = np.einsum("ni,ni->n", arr["x"], arr["z"])
        if (np.abs(dots) > UNIT_TOLERANCE).any():
            raise DataError(f"{source}, row {lines[int(np.argmax(np.abs(dots)))]}: tool x and z axes are not "
                            f"orthogonal (|x . z| > {UNIT_TOLERANCE:g})")
        x = arr["x"] - dots[:, None] * arr["z"]
        arr["x"] = x / np.linalg.norm(x, axis=1, keepdims=True)
    if arr["q"] is not None:
        _check_limits(arr["q"], robot, source, np.asarray(lines))
    return Targets("joints" if present["q"] else "poses", np.array(tools, dtype=int), arr["q"], arr["tau"],
                   arr["p"], arr["z"], arr["x"], source, np.array(lines))


def _check_limits(q: np.ndarray, robot: Robot, source: str, lines: np.ndarray) -> None:
    """Refuse joint targets outside the robot's joint limits, naming the row and column.

    Raises:
        DataError: a value outside its joint's limits.
    """
    lo, hi = robot.joint_limits.T
    bad = (q < lo) | (q > hi)
    if bad.any():
        r, j = np.unravel_index(np.argmax(bad), bad.shape)
        raise DataError(f"{source}, row {lines[r]}, column q{j + 1}: {q[r, j]:.6g} outside the nominal "
                        f"joint limits [{lo[j]:.6g}, {hi[j]:.6g}]{degrees_hint(q[:, j], lo[j], hi[j], robot, int(j))}")


def load_targets(path: str | Path, robot: Robot) -> Targets:
    """Read a targets CSV.

    Raises:
        DataError: missing or malformed file.
    """
    return parse_targets(read_text_file(path), robot, str(path))


def _beta_kin(robot: Robot) -> np.ndarray:
    layout = ParameterLayout.for_robot(robot)
    return layout.nominal(robot)[layout.kinematic]


def compensate(model: Robot, nominal: Robot, targets: Targets, match: str = "auto", *, n_starts: int = 8,
               seed: int = 0, position_tol: float = 1e-9, angle_tol: float = 1e-9) -> Compensation:
    """Joint values on the calibrated ``model`` that reach the targets.

    Args:
        model: The calibrated robot (its file's values).
        nominal: The nominal robot the targets' joint values belong to (same joints and tools).
        targets: Joint or Cartesian targets.
        match: For joint targets, what of the nominal pose to reach: "P" (tool point),
            "PZ" (and tool z axis), "T" (full pose) or "auto" (T with >= 6 joints, PZ with
            5, else P). Cartesian targets match what they give.
        n_starts: IK starts (the nominal joint values are the first for joint targets).
        seed: Seed of the random IK starts.
        position_tol, angle_tol: IK success tolerances [m, rad].

    Returns:
        The compensated joint values with IK's success flag and residuals per target.

    Raises:
        RobotFileError: the two robot files do not have the same joints, or not the same tools
            (names, in the same order).
        ParameterError: arguments of other types.
    """
    if not (isinstance(model, Robot) and isinstance(nominal, Robot) and isinstance(targets, Targets)):
        raise ParameterError(f"compensate: expected (Robot, Robot, Targets), got ({type(model).__name__}, "
                             f"{type(nominal).__name__}, {type(targets).__name__})")  # an AttributeError (API audit)
    h = model.n_joints
    if nominal.n_joints != h or [j.kind for j in nominal.joints] != [j.kind for j in model.joints]:
        raise RobotFileError(f"--nominal: {h} joints of kinds {[j.kind for j in model.joints]} expected "
                             f"(the calibrated model's), got {[j.kind for j in nominal.joints]}")
    # A target's tool index means the nominal robot's tool and the IK uses the model's same index.
    names, nominal_names = [t.name for t in model.tools], [t.name for t in nominal.tools]
    if nominal_names != names:
        raise RobotFileError(f"--nominal: tools {', '.join(names)} expected (the calibrated model's, in its order), "
                             f"got {', '.join(nominal_names)}")
    if match not in MATCH_CHOICES:
        raise DataError(f"match: unknown choice {match!r}; expected one of {', '.join(MATCH_CHOICES)}")
    bad = (targets.tool < 0) | (targets.tool >= len(model.tools))
    if bad.any():
        k = int(np.argmax(bad))
        row = k + 2 if targets.rows is None else int(targets.rows[k])
        raise DataError(f"{targets.source}, row {row}, column tool: index {targets.tool[k]} out of range; the robot "
                        f"file defines {len(model.tools)} tool(s), indexed 0..{len(model.tools) - 1}")
    for key in ("q", "tau"):
        value = getattr(targets, key)
        if value is not None and value.shape[1] != h:
            raise DataError(f"{targets.source}: {key} must have {h} columns ({key}1..{key}{h}), got {value.shape[1]}")
    if targets.q is not None:  # as load_targets: beyond them the IK had only failed (the library audit)
        _check_limits(targets.q, nominal, targets.source, targets.lines)
    beta = _beta_kin(model)
    uncompensated = None
    q0 = None
    if targets.q is not None:  # joint targets
        kind = match if match != "auto" else ("T" if h >= 6 else "PZ" if h == 5 else "P")
        want = tool_poses(nominal, _beta_kin(nominal), targets.q, targets.tau, targets.tool)
        p, z, R = want.p, want.R[:, :, 2] if kind == "PZ" else None, want.R if kind == "T" else None
        q0 = targets.q
        got = tool_poses(model, beta, targets.q, targets.tau, targets.tool)
        uncompensated = np.linalg.norm(got.p - want.p, axis=1)
    elif targets.p is not None:
        p = targets.p
        kind = "T" if targets.x is not None else "PZ" if targets.z is not None else "P"
        if match not in ("auto", kind):
            raise DataError(f"match {match}: applies to joint targets; {targets.source} holds Cartesian targets, "
                            f"which are matched as they are given ({kind})")
        z = targets.z if kind == "PZ" else None
        R = None
        if kind == "T" and targets.x is not None and targets.z is not None:
            x, zz = targets.x, targets.z
            R = np.stack([x, np.cross(zz, x), zz], axis=2)
    else:
        raise DataError(f"{targets.source}: targets with neither joint values nor tool points")
    results = solve_ik_many(model, beta, p, z, R, tool=targets.tool, tau=targets.tau, q0=q0, rng=seed,
                            n_starts=n_starts, position_tol=position_tol, angle_tol=angle_tol)
    q = np.array([r.q for r in results]).reshape(targets.n, h)
    return Compensation(
        q=q if q0 is None else nearest_turns(q, q0, model),
        success=np.array([r.success for r in results], dtype=bool),
        position_error_m=np.array([r.position_error_m for r in results]),
        angle_error_rad=np.array([r.angle_error_rad for r in results]),
        match=kind,
        uncompensated_error_m=uncompensated,
    )


RANK_TOL = 1e-9
"""Relative singular value below which a pose Jacobian's direction counts as lost (:func:`pose_rank`)."""


def pose_rank(robot: Robot, n_configurations: int = 5, seed: int = 0) -> int:
    """The largest rank of the flange pose's Jacobian (position and rotation, 6 x h, at most 6) over
    random joint values within the limits: below 6 the chain reaches no full pose anywhere (dependent
    axes), whatever its joint count; a singular configuration of a regular chain does not lower it.

    Args:
        robot: The robot (its file's values; a nominal one shows the structure exactly, where a
            calibrated one's deviations lift an exact rank 5 to ~1e-5 of the norm).
        n_configurations: Random configurations tried.
        seed: Their seed.
    """
    from calib.ik import ik_residuals

    lo, hi = robot.joint_limits.T
    beta = _beta_kin(robot)
    rng = np.random.default_rng(seed)
    rank = 0
    for _ in range(n_configurations):
        _, J = ik_residuals(robot, beta, np.asarray(rng.uniform(lo, hi)), np.zeros(3), target_R=np.eye(3),
                            angle_scale_m=1.0)
        s = np.linalg.svd(J, compute_uv=False)
        rank = max(rank, int(np.sum(s > RANK_TOL * s[0])) if s.size and s[0] > 0 else 0)
    return rank


def nearest_turns(q: np.ndarray, q_ref: np.ndarray, robot: Robot) -> np.ndarray:
    """Each revolute joint moved by whole turns to the value nearest ``q_ref`` within its limits.

    A revolute joint at q and at q + 2 pi k is the same pose; an IK start near a +-2 pi limit
    can land a turn or two away from the nominal joints (the compensation audit: q2 off by
    12.6 rad on a UR5 whose correction was 0.02 rad), which a robot would execute as full turns.

    Args:
        q: Joint values, shape (N, h) [rad or m].
        q_ref: The joints to stay near (the nominal ones), shape (N, h).
        robot: Its joint kinds and limits.

    Returns:
        The joint values, shape (N, h); prismatic joints and NaN rows unchanged.
    """
    out = np.array(q, dtype=float)
    lo, hi = robot.joint_limits.T
    for j, joint in enumerate(robot.joints):
        if joint.kind != "revolute":
            continue
        k = np.round((q_ref[:, j] - out[:, j]) / (2 * np.pi))
        moved = out[:, j] + 2 * np.pi * np.stack([np.zeros_like(k), k - 1, k, k + 1])  # (4, N): as is first
        distance = np.where((moved >= lo[j]) & (moved <= hi[j]), np.abs(moved - q_ref[:, j]), np.inf)
        pick = np.argmin(distance, axis=0)  # ties and rows out of limits keep the value as it is
        best = moved[pick, np.arange(k.size)]
        out[:, j] = np.where(np.isfinite(distance.min(axis=0)), best, out[:, j])
    return out


def far_from_nominal(comp: Compensation, targets: Targets, robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """Joint targets whose compensated joints move far from the nominal ones.

    Args:
        comp: The compensation of ``targets``.
        targets: Joint targets (Cartesian ones have no nominal joints: nothing is far).
        robot: The calibrated robot (joint kinds).

    Returns:
        (far, dq): per target whether a joint moved more than ``FAR_REVOLUTE_RAD`` /
        ``FAR_PRISMATIC_M``, shape (N,); the compensated minus nominal joints, shape (N, h)
        [rad or m] (zeros for Cartesian targets).
    """
    if targets.q is None:
        return np.zeros(targets.n, dtype=bool), np.zeros_like(comp.q)
    dq = comp.q - targets.q
    limit = np.array([FAR_PRISMATIC_M if j.kind == "prismatic" else FAR_REVOLUTE_RAD for j in robot.joints])
    return (np.abs(dq) > limit).any(axis=1), dq


def compensation_csv(comp: Compensation, targets: Targets) -> str:
    """The joints CSV: q1..qh [tau1..tauh] tool success position_error_m angle_error_rad [uncompensated_error_m]."""
    h = comp.q.shape[1]
    header = [f"q{i}" for i in range(1, h + 1)]
    cols = [comp.q[:, i] for i in range(h)]
    if targets.tau is not None:
        header += [f"tau{i}" for i in range(1, h + 1)]
        cols += [targets.tau[:, i] for i in range(h)]
    header += ["tool", "success", "position_error_m", "angle_error_rad"]
    cols += [targets.tool, comp.success.astype(int), comp.position_error_m, comp.angle_error_rad]
    if comp.uncompensated_error_m is not None:
        header.append("uncompensated_error_m")
        cols.append(comp.uncompensated_error_m)
    return columns_csv(header, cols)
