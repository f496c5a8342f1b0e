"""Measurement data: the CSV contract, validation and atomic writing.

One row per measured pose (README, "Measurement CSV"): ``q1..qh``; optional
``tau1..tauh``; optional ``tool`` (int, default 0); ``px,py,pz`` (tool point in the
measuring device frame {m} [m]); for PZ and T also ``zx,zy,zz`` (tool z axis in {m});
for T also ``xx,xy,xz,yx,yy,yz`` (x, y, z must form a rotation: orthonormal within
:data:`UNIT_TOLERANCE`, right-handed, z = x cross y within :data:`FRAME_TOLERANCE`).
Extra columns are ignored; comments, BOM and the like as :mod:`calib.csvtable` reads them.
"""

from __future__ import annotations

import io
import math
import operator
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib.csvtable import missing_column, read_table
from calib.errors import CalibError, DataError, ParameterError
from calib.robot import MAX_ABS, Robot

# |norm - 1| (and |x . z|) allowed for a measured direction: CSV rounding. Components rounded to
# 4 decimals are off by up to 5e-5 each, so a norm or a dot product by up to 5e-5 (|x|_1 + |z|_1)
# <= 5e-5 * 2 sqrt(3) = 1.7e-4 (1e-4 refused such a file at row 116, x . z = 1.01e-4: the CSV audit
# of 2026-12-24); a wrong matrix is off by 0.1 and more.
UNIT_TOLERANCE = 2e-4
# |z - x cross y| allowed for a T-type row. With each norm within UNIT_TOLERANCE of 1 and
# each dot product within UNIT_TOLERANCE of 0, x cross y differs from the unit normal by
# at most ~2 UNIT_TOLERANCE and z from it by ~2 more: 4 UNIT_TOLERANCE admits every
# rounded rotation and rejects a left-handed frame (gap 2) or z = x (gap sqrt(3)).
FRAME_TOLERANCE = 4 * UNIT_TOLERANCE


@dataclass(frozen=True)
class Measurements:
    """Measured poses of one experiment.

    Attributes:
        q: Encoder values, shape (N, h) [rad or m].
        tau: Joint torques/forces, shape (N, h) [N m or N], or None if not recorded.
        tool: Tool index per pose, shape (N,).
        p: Measured tool point in {m}, shape (N, 3) [m].
        directions: Measured tool axes in {m}, shape (N, nd, 3): nd = 0 (P),
            1 (PZ: z) or 3 (T: x, y, z).
        source: Where the data came from, for messages.
        rows: file line of each pose (the first line is 1), shape (N,).
    """

    q: np.ndarray
    tau: np.ndarray | None
    tool: np.ndarray
    p: np.ndarray
    directions: np.ndarray
    source: str = "<memory>"
    rows: np.ndarray | None = None

    def __post_init__(self):
        # Built in code, not only by the CSV reader: the arrays' kinds and shapes are checked here, so
        # that a (3, N) p or a list of tools is a DataError, not an IndexError deep in the model.
        src = self.source
        arrays = {}
        for key in ("q", "p", "directions") + (("tau",) if self.tau is not None else ()):
            try:
                arrays[key] = np.asarray(getattr(self, key), dtype=float)
            except (TypeError, ValueError):
                raise DataError(f"{src}: {key} is not an array of numbers") from None
        q, dirs = arrays["q"], arrays["directions"]
        if q.size == 0:  # an empty set is built on the way (a simulation whose poses all failed): validate refuses it
            return
        if q.ndim != 2:
            raise DataError(f"{src}: q must have shape (N, h), got {q.shape}")
        n = q.shape[0]
        expected = {"p": (n, 3), "tau": (n, q.shape[1])}
        for key, shape in expected.items():
            if key in arrays and arrays[key].shape != shape:
                raise DataError(f"{src}: {key} must have shape {shape} (one row per pose of q), "
                                f"got {arrays[key].shape}")
        if dirs.ndim != 3 or dirs.shape[0] != n or dirs.shape[2] != 3:
            raise DataError(f"{src}: directions must have shape ({n}, nd, 3), nd 0, 1 or 3, got {dirs.shape}")
        tool = np.asarray(self.tool)
        if tool.shape != (n,) or tool.dtype.kind not in "iuf" or not np.all(np.isfinite(tool)) or \
                not np.all(tool == np.round(tool)):
            raise DataError(f"{src}: tool must be {n} whole tool indices, one per pose (got shape {tool.shape}, "
                            f"dtype {tool.dtype})")
        if self.rows is not None and np.shape(self.rows) != (n,):
            raise DataError(f"{src}: rows must have shape ({n},), got {np.shape(self.rows)}")
        for key, value in arrays.items():
            object.__setattr__(self, key, value)
        object.__setattr__(self, "tool", tool.astype(int, copy=False))

    @property
    def n_poses(self) -> int:
        return self.q.shape[0]

    def subset(self, mask: np.ndarray | slice) -> Measurements:
        """The poses selected by a boolean mask, an index array or a slice."""
        return Measurements(
            q=self.q[mask],
            tau=None if self.tau is None else self.tau[mask],
            tool=self.tool[mask],
            p=self.p[mask],
            directions=self.directions[mask],
            source=self.source,
            rows=None if self.rows is None else self.rows[mask],
        )


def _column_name(array: str, index: int, robot: Robot) -> str:
    """The CSV column of entry ``index`` of one row of a :class:`Measurements` array."""
    if array in ("q", "tau"):
        return f"{array}{index + 1}"
    if array == "p":
        return "p" + "xyz"[index]
    return robot.measurement.kind.axes[index // 3] + "xyz"[index % 3]  # directions, (nd, 3) per row


def validate(data: Measurements, robot: Robot) -> None:
    """Check a :class:`Measurements` against the robot.

    Raises:
        DataError: naming the source, the row and what is wrong.
    """
    h = robot.n_joints
    src = data.source
    if data.q.size == 0:
        raise DataError(f"{src}: no poses")
    rows = data.rows if data.rows is not None else np.arange(2, data.n_poses + 2)
    if data.q.ndim != 2 or data.q.shape[1] != h:
        raise DataError(f"{src}: expected {h} joint columns q1..q{h}, got shape {data.q.shape}")
    if data.tau is not None and data.tau.shape[1] != h:
        raise DataError(f"{src}: expected {h} torque columns tau1..tau{h}, got shape {data.tau.shape}")
    nd = len(robot.measurement.kind.axes)
    if data.directions.shape[1:] != (nd, 3):
        raise DataError(
            f"{src}: measurement kind {robot.measurement.kind} needs {nd} direction(s) per pose, "
            f"got {data.directions.shape[1]}"
        )
    arrays = {"q": data.q, "p": data.p, "directions": data.directions}
    if data.tau is not None:
        arrays["tau"] = data.tau
    for name, arr in arrays.items():
        bad = ~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1)
        if bad.any():
            raise DataError(f"{src}, row {rows[np.argmax(bad)]}: non-finite value in {name}")
        flat = arr.reshape(arr.shape[0], -1)
        big = (np.abs(flat) > MAX_ABS).any(axis=1)
        if big.any():
            row = int(np.argmax(big))
            col = int(np.argmax(np.abs(flat[row]) > MAX_ABS))
            raise DataError(f"{src}, row {rows[row]}: a value in {name} is not a plausible SI value (column "
                            f"{_column_name(name, col, robot)}: {flat[row, col]:.6g}; expected |x| <= {MAX_ABS:g})")
    n_tools = len(robot.tools)
    bad = (data.tool < 0) | (data.tool >= n_tools)
    if bad.any():
        r = np.argmax(bad)
        raise DataError(
            f"{src}, row {rows[r]}, column tool: index {data.tool[r]} out of range; "
            f"the robot file defines {n_tools} tool(s), indexed 0..{n_tools - 1}"
        )
    if nd:
        norms = np.linalg.norm(data.directions, axis=2)
        bad = np.abs(norms - 1.0) > UNIT_TOLERANCE
        if bad.any():
            r, a = np.unravel_index(np.argmax(bad), bad.shape)
            axis = robot.measurement.kind.axes[a]
            raise DataError(
                f"{src}, row {rows[r]}, columns {axis}x,{axis}y,{axis}z: direction has norm {norms[r, a]:.6g}; "
                f"expected a unit vector (within {UNIT_TOLERANCE})"
            )
    if nd == 3:
        x, y, z = data.directions[:, 0], data.directions[:, 1], data.directions[:, 2]
        for (u, v), (nu, nv) in zip(
            ((x, y), (x, z), (y, z)), (("x", "y"), ("x", "z"), ("y", "z")), strict=True
        ):
            dots = np.abs(np.einsum("ni,ni->n", u, v))
            bad = dots > UNIT_TOLERANCE
            if bad.any():
                r = np.argmax(bad)
                raise DataError(
                    f"{src}, row {rows[r]}: tool {nu} and {nv} axes are not orthogonal ({nu}.{nv} = {dots[r]:.3g})"
                )
        # Unit and orthogonal leaves z = +-(x cross y); a left-handed frame (det -1) is the minus sign.
        gap = np.linalg.norm(z - np.cross(x, y), axis=1)
        bad = gap > FRAME_TOLERANCE
        if bad.any():
            r = np.argmax(bad)
            det = float(np.linalg.det(np.stack([x[r], y[r], z[r]], axis=1)))
            raise DataError(
                f"{src}, row {rows[r]}: tool axes x, y, z are not a right-handed frame (det {det:.3g}, "
                f"|z - x cross y| = {gap[r]:.3g}); expected z = x cross y within {FRAME_TOLERANCE:g}"
            )
    lo, hi = robot.joint_limits.T
    slack = 1e-6
    bad = (data.q < lo - slack) | (data.q > hi + slack)
    if bad.any():
        r, j = np.unravel_index(np.argmax(bad), bad.shape)
        raise DataError(
            f"{src}, row {rows[r]}, column q{j + 1}: value {data.q[r, j]:.6g} outside the joint limits "
            f"[{lo[j]:.6g}, {hi[j]:.6g}] of the robot file{degrees_hint(data.q[:, j], lo[j], hi[j], robot, int(j))}"
        )


def tool_column_warning(robot: Robot, data: Measurements) -> str | None:
    """A warning when a robot with several tools has data that are all tool 0 (a missing or
    misnamed ``tool`` column reads as tool 0 in every row), else None."""
    if len(robot.tools) > 1 and not np.any(data.tool):
        return (f"{data.source}: every row is tool 0 ({robot.tools[0].name}) of the robot file's {len(robot.tools)} "
                f"tools ({', '.join(t.name for t in robot.tools)}): is its tool column missing or misnamed?")
    return None


def degrees_hint(q: np.ndarray, lo: float, hi: float, robot: Robot, j: int) -> str:
    """A hint for the limits message: a revolute joint's whole column that, read as degrees, lies within its
    limits; or a few rows a whole turn off where most are within them.

    Args:
        q: The column's values, shape (N,) [read as rad].
        lo, hi: The joint's limits [rad].
        robot: The robot (joint kinds).
        j: The joint's index (0-based).
    """
    if robot.joints[j].kind != "revolute":
        return ""
    inside = (q >= lo - 1e-6) & (q <= hi + 1e-6)
    # Mostly inside in rad: the few outside are wrapped by a turn (an encoder's q + 2 pi), not degrees
    # (3 such rows among 147 in radians were called "the column reads as degrees", the honesty audit).
    if inside.mean() > 0.5:  # most rows read as radians: not degrees
        out = q[~inside]
        back = out[:, None] - 2 * math.pi * np.array([-2, -1, 1, 2])[None, :]
        beyond = np.maximum(out - hi, lo - out)
        if np.all(beyond > 1.0) and np.all(np.any((back >= lo - 1e-6) & (back <= hi + 1e-6), axis=1)):
            return "; a whole turn off (2 pi): the encoder's value wrapped? the other rows are within the limits"
        return ""
    if not np.abs(q).max() > 2 * math.pi:
        return ""
    rad = np.deg2rad(q)
    if np.all((rad >= lo - 1e-6) & (rad <= hi + 1e-6)):
        return "; the column reads as degrees (fkcal reads rad)"
    return ""


def load_measurements(path: str | Path, robot: Robot) -> Measurements:
    """Read and validate a measurement CSV for a robot.

    Raises:
        DataError: the file is missing or malformed (message names file, row, column).
        ParameterError: ``path`` is no path or ``robot`` no Robot.
    """
    if not isinstance(path, str | os.PathLike) or not isinstance(robot, Robot):  # a TypeError or AttributeError
        raise ParameterError(f"load_measurements: expected (path, Robot), got ({type(path).__name__}, "
                             f"{type(robot).__name__})")
    path = Path(path)
    return parse_measurements(read_text_file(path), robot, source=str(path))


def _utf16_text(head: bytes) -> bool:
    """Whether the start of a file reads as printable UTF-16 text (either byte order, with or
    without a byte-order mark)."""
    for codec in ("utf-16-le", "utf-16-be"):
        body = head[2:] if head[:2] in (b"\xff\xfe", b"\xfe\xff") else head
        text = body[: len(body) // 2 * 2].decode(codec, errors="replace")
        if text and all(ch.isprintable() or ch in "\t\r\n" for ch in text):
            return True
    return False


def read_text_file(path: str | Path, error: type[CalibError] = DataError) -> str:
    """A UTF-8 text file's content, line ends as ``\\n``; a missing or unreadable file, or one
    in another encoding, is one line of ``error`` (naming the line of the first bad byte)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise error(f"{path}: file not found") from None
    except OSError as err:
        raise error(f"{path}: cannot read ({err.strerror or err})") from None
    # UTF-16 with its byte-order mark, or without one: ASCII text then has a NUL byte after (or
    # before) every character, valid UTF-8 that would read as a header without "q1".
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")) or raw[:64].count(0) * 4 >= min(len(raw), 64) > 0:
        if not _utf16_text(raw[:256]):  # an executable, an archive, an image: NUL bytes without text between
            raise error(f"{path}: cannot read (a binary file, not CSV text)")
        raise error(f"{path}: cannot read (UTF-16 text, a spreadsheet's \"Unicode Text\"; save the file as UTF-8, "
                    "\"CSV UTF-8\")")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        line = raw.count(b"\n", 0, err.start) + 1
        raise error(f"{path}: cannot read (row {line} is not UTF-8 text: byte 0x{raw[err.start]:02x}; save the file "
                    "as UTF-8, a spreadsheet's \"CSV UTF-8\")") from None
    del raw  # a copy of the file fewer at the peak (200,000 rows: ~50 MB)
    if "\r" in text:  # as read_text's universal newlines, without two more copies for a plain file
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    return text


def csv_index(cell: str) -> int:
    """An integer CSV cell (a tool index) as ``int()`` reads it, but without Python's digit
    separator: ``int("1_0")`` is 10, which no spreadsheet or CSV writer means. A number
    written as a float with an integer value ("1.0", "1.000e+00": numpy.savetxt, or a
    pandas column that once held a NaN) is that integer.

    Raises:
        ValueError: not an integer, or one of 2**53 or more in magnitude.
    """
    if "_" in cell:
        raise ValueError(cell)
    try:
        index = int(cell)
    except ValueError:
        value = float(cell)
        if not (math.isfinite(value) and value.is_integer() and abs(value) < 2**53):
            raise ValueError(cell) from None
        return int(value)
    if abs(index) >= 2**53:  # no index: a serial number or point ID (and beyond int64 an OverflowError)
        raise ValueError(cell)
    return index


def csv_numbers(
    row: list[str], names: list[str], col: dict[str, int], source: str, line: int, error: type[CalibError] = DataError
) -> list[float]:
    """The finite numbers in the named columns of one CSV row (``float()``'s syntax without
    its digit separator: ``float("1_0")`` is 10).

    Raises:
        error: one line naming the file, the row (file line) and the column.
    """
    out = []
    for name in names:
        cell = row[col[name]].strip()
        try:
            if "_" in cell:
                raise ValueError(cell)
            v = float(cell)
        except ValueError:
            raise error(f"{source}, row {line}, column {name}: expected a number, got {cell!r}") from None
        if not math.isfinite(v):
            raise error(f"{source}, row {line}, column {name}: expected a finite number, got {cell!r}")
        out.append(v)
    return out


def _numeric_block(raw: list[list[str]], columns: list[int], separators: bool) -> np.ndarray | None:
    """The finite float block of these columns, or None if any cell is not a finite number.

    Args:
        raw: The data rows' cells.
        columns: The numeric columns.
        separators: The text holds a "_" somewhere: look for digit separators in these
            columns (numpy, like ``float()``, reads "1_0" as 10), else skip that pass.
    """
    pick = operator.itemgetter(*columns)
    picked = list(map(pick, raw))  # rows of one cell come back as strings, not tuples
    if separators and any("_" in "".join(cells) for cells in picked):
        return None
    try:  # numpy parses the strings as float() does
        arr = np.array(picked, dtype=float).reshape(len(raw), len(columns))
    except ValueError:
        return None
    return arr if np.all(np.isfinite(arr)) else None


def _integer_column(raw: list[list[str]], column: int) -> np.ndarray | None:
    """An integer column, or None if any cell is not an integer (:func:`csv_index`)."""
    cells = [row[column].strip() for row in raw]
    try:
        return np.array([csv_index(c) for c in cells], dtype=int)
    except ValueError:
        return None


def check_header(
    header: list[str], used: set[str], n_joints: int, source: str, error: type[CalibError] = DataError
) -> None:
    """A CSV header's columns: no used column twice, no joint column beyond the robot's.

    Args:
        header: The stripped header cells.
        used: The columns the reader takes (besides q1..qh, tau1..tauh).
        n_joints: h.
        source: The file, for messages.
        error: The exception to raise.

    Raises:
        error: a used column appears twice; a ``q``/``tau`` column numbers a joint the
            robot does not have; a column is ``tool`` or ``tau<i>`` in another case (it would
            be ignored: every row tool 0, or no torques).
    """
    joints = {f"{p}{i}" for p in ("q", "tau") for i in range(1, n_joints + 1)}
    known = used | joints
    twice = [name for name in header if name in known and header.count(name) > 1]
    if twice:
        raise error(f"{source}: column '{twice[0]}' appears {header.count(twice[0])} times in the header")
    for prefix in ("q", "tau"):
        extra = sorted(n for n in header if n.startswith(prefix) and n[len(prefix):].isdigit()
                       and int(n[len(prefix):]) > n_joints)
        if extra:
            raise error(f"{source}: column '{extra[0]}' but the robot file has only {n_joints} joints")
    # Optional columns only: a required one's absence is reported by the reader, with this hint.
    folded = {k.lower(): k for k in known if k == "tool" or k.startswith("tau")}
    for name in header:
        want = folded.get(name.lower())
        if want is not None and want != name and want not in header:
            raise error(f"{source}: column '{name}' is not read: column names are case-sensitive (expected '{want}')")


def parse_measurements(text: str, robot: Robot, source: str = "<csv>") -> Measurements:
    """Parse measurement CSV text (see module docstring) and validate it.

    Raises:
        DataError: not text (bytes: decode them first), or a malformed table.
    """
    if not isinstance(text, str):  # bytes had been a TypeError from the csv module (the library audit)
        raise DataError(f"{source}: expected the CSV as text (str), got {type(text).__name__}; decode bytes first")
    h = robot.n_joints
    kind = robot.measurement.kind
    axes = kind.axes
    required = [f"q{i}" for i in range(1, h + 1)] + ["px", "py", "pz"]
    required += [f"{a}{c}" for a in axes for c in "xyz"]
    tau_cols = [f"tau{i}" for i in range(1, h + 1)]

    def check(header: list[str]) -> None:
        check_header(header, set(required) | {"tool"}, h, source)
        missing = [c for c in required if c not in header]
        if missing:
            raise DataError(
                f"{source}: missing column '{missing[0]}'{missing_column(header, missing[0])}; measurement kind "
                f"{kind} with {h} joints needs {required}"
            )
        has_tau = [c in header for c in tau_cols]
        if any(has_tau) and not all(has_tau):
            raise DataError(
                f"{source}: missing column '{tau_cols[has_tau.index(False)]}'; give all of tau1..tau{h} or none"
            )

    table = read_table(text, source, check)
    raw, rows, col = table.rows, table.lines, table.column()
    has_tau = [c in col for c in tau_cols]
    numeric = required + (tau_cols if all(has_tau) else [])
    if not raw:
        raise DataError(f"{source}: no data rows")
    # Parse every column at once; on any bad cell, the row-by-row pass names it exactly.
    arr = _numeric_block(raw, [col[n] for n in numeric], "_" in text)
    if arr is None:
        for row, line_no in zip(raw, rows, strict=True):
            csv_numbers(row, numeric, col, source, line_no)
        raise AssertionError("unreachable: a cell failed the block parse but not the row parse")
    if "tool" in col:
        tools = _integer_column(raw, col["tool"])
        if tools is None:
            for row, line_no in zip(raw, rows, strict=True):
                cell = row[col["tool"]].strip()
                try:
                    csv_index(cell)
                except ValueError:
                    raise DataError(
                        f"{source}, row {line_no}, column tool: expected an integer index, got {cell!r}"
                    ) from None
            raise AssertionError("unreachable: a tool cell failed the block parse but not the row parse")
    else:
        tools = np.zeros(len(raw), dtype=int)
    nq, nd = h, len(axes)
    q = arr[:, :nq]
    p = arr[:, nq : nq + 3]
    directions = arr[:, nq + 3 : nq + 3 + 3 * nd].reshape(arr.shape[0], nd, 3)
    tau = arr[:, nq + 3 + 3 * nd :] if all(has_tau) else None
    data = Measurements(q, tau, tools, p, directions, source, np.array(rows))
    validate(data, robot)
    return data


def measurements_to_csv(data: Measurements, robot: Robot, extra: dict[str, np.ndarray] | None = None) -> str:
    """Serialize measurements in the CSV contract (shortest exact float repr)."""
    h = robot.n_joints
    axes = robot.measurement.kind.axes
    header = [f"q{i}" for i in range(1, h + 1)]
    cols = [data.q[:, i] for i in range(h)]
    if data.tau is not None:
        header += [f"tau{i}" for i in range(1, h + 1)]
        cols += [data.tau[:, i] for i in range(h)]
    header += ["tool", "px", "py", "pz"]
    cols += [data.tool, data.p[:, 0], data.p[:, 1], data.p[:, 2]]
    for a, axis in enumerate(axes):
        header += [f"{axis}{c}" for c in "xyz"]
        cols += [data.directions[:, a, c] for c in range(3)]
    for name, values in (extra or {}).items():
        header.append(name)
        cols.append(values)
    return columns_csv(header, cols)


def columns_csv(header: list[str], cols: list) -> str:
    """CSV text of equal-length columns: integers as integers, floats as their shortest exact repr."""
    out = io.StringIO()
    out.write(",".join(header) + "\n")
    for r in range(len(cols[0]) if cols else 0):
        out.write(",".join(_fmt(c[r]) for c in cols) + "\n")
    return out.getvalue()


def _fmt(value) -> str:
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, str):
        return value
    return repr(float(value))
