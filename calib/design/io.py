"""Files of a design: candidate pools, ``poses.csv``, and the prior (docs/design.md).

* pool CSV: header row, ``q1..qh`` [rad or m], optional ``tool`` (int, default 0),
  optional ``tau1..tauh`` (all or none); extra columns are ignored, so a measurement
  CSV is a valid pool.
* ``poses.csv``: ``q1..qh,tool`` (the measurement CSV's leading columns), written
  atomically (temporary file + rename).
* prior: nominal kinematics with CT from ``--ct`` values, from a registration CSV
  (registration at nominal, 5.5.2), or every parameter of a previous ``result.json``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calib.csvtable import missing_column, read_table
from calib.data import (
    check_header,
    columns_csv,
    csv_index,
    csv_numbers,
    degrees_hint,
    load_measurements,
    read_text_file,
)
from calib.design.errors import DesignError
from calib.design.information import Candidates
from calib.errors import CalibError
from calib.identify import initial_parameters
from calib.io import atomic_write_text
from calib.model import CalibrationModel
from calib.parameters import ParameterLayout
from calib.prior import PriorError, load_prior
from calib.robot import MAX_ABS, Robot


def load_pool(path: str | Path, robot: Robot) -> Candidates:
    """Read a candidate pool CSV (see module docstring).

    Raises:
        DesignError: missing file or column, bad number, tool index or joint value outside the limits.
    """
    path = Path(path)
    text = read_text_file(path, DesignError)
    h = robot.n_joints
    qcols = [f"q{i}" for i in range(1, h + 1)]
    tcols = [f"tau{i}" for i in range(1, h + 1)]

    def check(header: list[str]) -> None:
        check_header(header, {"tool"}, h, str(path), DesignError)
        missing = [c for c in qcols if c not in header]
        if missing:
            raise DesignError(f"{path}: missing column '{missing[0]}'{missing_column(header, missing[0])}; a pool "
                              f"needs q1..q{h} and optionally tool")
        has_tau = [c in header for c in tcols]
        if any(has_tau) and not all(has_tau):
            raise DesignError(f"{path}: missing column '{tcols[has_tau.index(False)]}'; give all of tau1..tau{h} "
                              "or none")

    table = read_table(text, str(path), check, f"q1..q{h}[,tool]", DesignError)
    col = table.column()
    has_tau = [c in col for c in tcols]
    names = qcols + (tcols if all(has_tau) else [])
    rows, tools, lines = [], [], []
    for line, row in zip(table.lines, table.rows, strict=True):
        vals = csv_numbers(row, names, col, str(path), line, DesignError)
        big = [name for name, v in zip(names, vals, strict=True) if abs(v) > MAX_ABS]
        if big:
            raise DesignError(f"{path}, row {line}, column {big[0]}: {vals[names.index(big[0])]:.6g} is not a "
                              f"plausible SI value (|x| <= {MAX_ABS:g})")
        t = 0
        if "tool" in col:
            cell = row[col["tool"]].strip()
            try:
                t = csv_index(cell)
            except ValueError:
                raise DesignError(f"{path}, row {line}, column tool: expected an integer index, got {cell!r}") from None
            if not 0 <= t < len(robot.tools):
                raise DesignError(
                    f"{path}, row {line}, column tool: index {t} out of range 0..{len(robot.tools) - 1}"
                )
        rows.append(vals)
        tools.append(t)
        lines.append(line)
    if not rows:
        raise DesignError(f"{path}: no data rows")
    arr = np.array(rows, dtype=float)
    lo, hi = robot.joint_limits.T
    bad = (arr[:, :h] < lo - 1e-6) | (arr[:, :h] > hi + 1e-6)
    if bad.any():
        r, j = np.unravel_index(np.argmax(bad), bad.shape)
        raise DesignError(
            f"{path}, row {lines[r]}, column q{j + 1}: value {arr[r, j]:.6g} outside the joint limits "
            f"[{lo[j]:.6g}, {hi[j]:.6g}] of the robot file{degrees_hint(arr[:, j], lo[j], hi[j], robot, int(j))}"
        )
    return Candidates(np.clip(arr[:, :h], robot.joint_limits[:, 0], robot.joint_limits[:, 1]),
                      np.array(tools, dtype=int), arr[:, h:] if all(has_tau) else None)


def poses_csv(cand: Candidates, robot: Robot, with_tau: bool = False) -> str:
    """``q1..qh,tool`` (and ``tau1..tauh`` if asked and known) as CSV text, exact floats."""
    h = robot.n_joints
    header = [f"q{i}" for i in range(1, h + 1)] + ["tool"]
    cols = [cand.q[:, i] for i in range(h)] + [np.asarray(cand.tool, dtype=int)]
    tau = cand.tau if with_tau else None
    if tau is not None:
        header += [f"tau{i}" for i in range(1, h + 1)]
        cols += [tau[:, i] for i in range(h)]
    return columns_csv(header, cols)


def write_poses(path: str | Path, cand: Candidates, robot: Robot, with_tau: bool = False) -> None:
    """Write ``poses.csv`` atomically (temporary file in the same folder, then os.replace)."""
    atomic_write_text(path, poses_csv(cand, robot, with_tau))


def prior_from_ct(ct, robot: Robot) -> np.ndarray:
    """Nominal kinematics with CT = (x, y, z [m], r1, r2, r3 [rad]) in the robot's Euler sequence."""
    ct = np.asarray(ct, dtype=float)
    if ct.shape != (6,) or not np.all(np.isfinite(ct)):
        raise DesignError(f"--ct: expected 6 finite numbers X,Y,Z,R1,R2,R3 [m, rad], got {np.ravel(ct).tolist()}")
    layout = ParameterLayout.for_robot(robot)
    beta = layout.nominal(robot)
    beta[layout.ct] = ct
    return beta


def prior_from_registration(path: str | Path, robot: Robot) -> np.ndarray:
    """Nominal kinematics with CT registered (5.28-5.42) on a measured CSV at nominal."""
    try:
        data = load_measurements(path, robot)
        return initial_parameters(CalibrationModel(robot, data))
    except DesignError:
        raise
    except CalibError as err:
        raise DesignError(f"--registration: {err}") from None


def prior_from_result(path: str | Path, robot: Robot) -> np.ndarray:
    """Every parameter from a previous ``result.json`` (:func:`calib.prior.load_prior`).

    Raises:
        DesignError: missing file, bad JSON, or parameters that do not match the robot.
    """
    try:
        return load_prior(path, robot).beta
    except PriorError as err:
        raise DesignError(str(err)) from None
