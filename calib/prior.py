"""A previous calibration as the starting point of the next one: ``result.json`` read back.

Used by partial calibration (thesis 7.2: after a tool exchange only the last links are
re-identified, CT and the first links held at the previous result's values), by design
around a calibrated model, and by :mod:`calib.export` (the calibrated robot file).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib.errors import CalibError
from calib.parameters import ParameterLayout, transform_from_ct
from calib.robot import JOINT_KINDS, MAX_ABS, Robot

RESULT_FORMAT = "fkcal.result/1"


class PriorError(CalibError):
    """A result file that cannot serve as a prior for this robot."""


@dataclass(frozen=True)
class Prior:
    """A previous calibration in a robot's parameter layout.

    Attributes:
        beta: Every parameter's value, layout order, shape (n,) [SI].
        free: The names that result estimated.
        covariance: Their a-posteriori covariance, shape (len(free), len(free)) [SI];
            NaN rows/columns for what it could not determine.
        T_cmm_base: The result's device-to-base transform, shape (4, 4) (from its CT parameters when
            the file has none).
        source: The file it came from.
        converged: The result's ``converged`` (True when the file has none).
        status: The result's ``status`` ("" when the file has none).
        nominal: The result's ``nominal`` values (the robot file it was calibrated from,
            CT from the registration at nominal), layout order, shape (n,) [SI]; None when
            the file has none (older, hand-written).
        held_names, held_covariance: A partial calibration's ``covariance_with_held``: its
            freed and its held-at-prior names and their joint covariance [SI]; () and None
            for a result that held nothing at a prior.
        has_covariance: Whether the file had a ``covariance`` (without one, ``covariance``
            is zero: the prior's values count as exact).
        tools: The result's ``tools`` (name, T_flange_tool), or None when the file has none
            (a result of an earlier fkcal).
        joint_kinds: The result's ``joint_kinds`` (the robot file's, joint by joint), or None
            when the file has none (a result of an earlier fkcal).
    """

    beta: np.ndarray
    free: tuple[str, ...]
    covariance: np.ndarray
    T_cmm_base: np.ndarray
    source: str
    converged: bool = True
    status: str = ""
    nominal: np.ndarray | None = None
    held_names: tuple[str, ...] = ()
    held_covariance: np.ndarray | None = None
    has_covariance: bool = True
    tools: tuple[tuple[str, np.ndarray], ...] | None = None
    joint_kinds: tuple[str, ...] | None = None

    def __post_init__(self):
        # Built in code too, not only by load_prior: a short or NaN beta, or a covariance of another
        # shape, had reached calibrate as an IndexError or LAPACK's "SVD did not converge" (the API audit).
        where = self.source
        beta = _matrix(self.beta, f"{where}: beta", 1)
        if not np.isfinite(beta).all():
            raise PriorError(f"{where}: beta: expected finite values [SI]")
        for key in ("free", "held_names"):
            names = getattr(self, key)
            if isinstance(names, str) or not all(isinstance(n, str) for n in names):
                raise PriorError(f"{where}: {key}: expected a sequence of parameter names, got {names!r}")
        k = len(self.free)
        cov = _matrix(self.covariance, f"{where}: covariance", 2)
        if cov.shape != (k, k):
            raise PriorError(f"{where}: covariance: expected a {k} x {k} matrix (free), got shape {cov.shape}")
        T = _matrix(self.T_cmm_base, f"{where}: T_cmm_base", 2)
        if T.shape != (4, 4) or not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]):
            raise PriorError(f"{where}: T_cmm_base: expected a finite 4 x 4 transform")
        nominal = None if self.nominal is None else _matrix(self.nominal, f"{where}: nominal", 1)
        if nominal is not None and (nominal.shape != beta.shape or not np.isfinite(nominal).all()):
            raise PriorError(f"{where}: nominal: expected {beta.size} finite values (as beta)")
        held = None if self.held_covariance is None else _matrix(self.held_covariance, f"{where}: held_covariance", 2)
        if held is not None and held.shape != (len(self.held_names),) * 2:
            raise PriorError(f"{where}: held_covariance: expected {len(self.held_names)} x {len(self.held_names)} "
                             f"(held_names), got shape {held.shape}")
        object.__setattr__(self, "free", tuple(self.free))
        object.__setattr__(self, "held_names", tuple(self.held_names))
        for key, value in (("beta", beta), ("covariance", cov), ("T_cmm_base", T), ("nominal", nominal),
                           ("held_covariance", held)):
            object.__setattr__(self, key, value)

    def check_robot(self, robot: Robot) -> None:
        """Refuse a prior of another robot's parameters.

        Raises:
            PriorError: another number of parameters, a name the robot does not have, or joints
                of other kinds (a prismatic joint made revolute keeps every name).
        """
        kinds = tuple(j.kind for j in robot.joints)
        if self.joint_kinds is not None and self.joint_kinds != kinds:
            raise PriorError(f"{self.source}: calibrated for joints of kinds {', '.join(self.joint_kinds)}, but robot "
                             f"'{robot.name}' has {', '.join(kinds)}: the result is another robot's")
        layout = ParameterLayout.for_robot(robot)
        if len(self.beta) != len(layout.names):
            raise PriorError(f"{self.source}: {len(self.beta)} parameters, but robot '{robot.name}' has "
                             f"{len(layout.names)}: the result is another robot's")
        if unknown := [n for n in (*self.free, *self.held_names) if n not in layout.index]:
            raise PriorError(f"{self.source}: no parameter {unknown[0]!r} in robot '{robot.name}' "
                             f"(expected names such as {', '.join(layout.names[:3])})")

    @property
    def uncertain(self) -> tuple[str, ...]:
        """The names the prior has a covariance for: what it estimated, and what it held at
        an uncertain prior of its own (a partial calibration's result)."""
        return self.held_names if self.held_covariance is not None else self.free

    def not_converged_warning(self) -> str | None:
        """A one-line warning for a result that did not converge, else None."""
        if self.converged:
            return None
        return (f"{self.source} did not converge ({self.status or 'converged: false'}): "
                "its values are not a calibration")

    def notes(self, robot: Robot, partial: bool) -> list[str]:
        """What a calibration starting from this prior should say of it (for result.json's warnings).

        Args:
            robot: The robot being calibrated.
            partial: Parameters are held at the prior's values (``--free``/``--free-links``).
        """
        out = [] if (unconverged := self.not_converged_warning()) is None else [unconverged]
        # This robot file's nominal is the prior's, or its calibrated values (an exported calibrated.toml).
        if (k := self.other_nominal(robot, calibrated_too=True)) is not None:
            assert self.nominal is not None  # other_nominal compares nothing without it
            layout = ParameterLayout.for_robot(robot)
            out.append(f"the prior {self.source} was calibrated from another robot file (nominal {layout.names[k]} = "
                       f"{float(self.nominal[k])!r} there, {float(layout.nominal(robot)[k])!r} here): its values are "
                       "used as they are")
        if partial and not self.has_covariance:
            out.append(f"the prior {self.source} has no covariance: the parameters held at its values count as "
                       "exact (std = std_conditional)")
        if partial and (differ := self.other_tools(robot)):
            out.append(f"the prior {self.source} was calibrated with other tools ({differ}): the parameters held "
                       "at its values were fitted to those tool frames, so a wrong one shows as a residual here")
        return out

    def other_tools(self, robot: Robot) -> str:
        """What differs between the result's tools and the robot file's ("" if nothing, or the result
        has no tools): names, or the first moved ``T_flange_tool``."""
        if self.tools is None:
            return ""
        mine = {t.name: t.T_flange_tool for t in robot.tools}
        theirs = dict(self.tools)
        if set(mine) != set(theirs):
            return (f"{', '.join(theirs) or 'none'} there, {', '.join(mine) or 'none'} here")
        for name, T in theirs.items():
            if not np.allclose(T, mine[name], rtol=0.0, atol=NOMINAL_TOLERANCE):
                moved = float(np.linalg.norm(T[:3, 3] - mine[name][:3, 3]))
                return f"tool {name!r} has another T_flange_tool there ({moved * 1e3:.3g} mm apart)"
        return ""

    def other_nominal(self, robot: Robot, calibrated_too: bool = False) -> int | None:
        """The first kinematic parameter whose nominal value in ``robot`` is not the result's
        ``nominal`` (nor, with ``calibrated_too``, its estimate), or None (also without a nominal)."""
        if self.nominal is None:
            return None
        layout = ParameterLayout.for_robot(robot)
        mine = layout.nominal(robot)
        for k in range(layout.n_kin):
            if not (abs(self.nominal[k] - mine[k]) <= NOMINAL_TOLERANCE
                    or (calibrated_too and abs(self.beta[k] - mine[k]) <= NOMINAL_TOLERANCE)):
                return k
        return None

    def covariance_of(self, names: list[str] | tuple[str, ...]) -> np.ndarray:
        """Covariance of ``names`` (zero for those the result held exactly), shape (k, k)."""
        cov = self.held_covariance if self.held_covariance is not None else self.covariance
        pos = {n: i for i, n in enumerate(self.uncertain)}
        out = np.zeros((len(names), len(names)))
        for a, na in enumerate(names):
            for b, nb in enumerate(names):
                if na in pos and nb in pos:
                    out[a, b] = cov[pos[na], pos[nb]]
        return out


def _matrix(value, where: str, ndim: int) -> np.ndarray:
    """``value`` as a float array of ``ndim`` dimensions (a copy), or a PriorError naming ``where``."""
    try:
        out = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise PriorError(f"{where}: expected numbers, got {type(value).__name__}") from None
    if out.ndim != ndim:
        raise PriorError(f"{where}: expected {'a vector' if ndim == 1 else 'a matrix'}, got shape {out.shape}")
    return out


def load_prior(path: str | os.PathLike, robot: Robot) -> Prior:
    """Read a ``result.json`` written by ``fkcal calibrate`` for ``robot``.

    Raises:
        PriorError: not JSON, another format, or parameters that do not match the robot
            (one line naming the file and the key).
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PriorError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise PriorError(f"{path}: not a result.json ({' '.join(str(err).split())})") from None
    if not isinstance(doc, dict):
        raise PriorError(f"{path}: not a result.json (expected a JSON object)")
    fmt = doc.get("format", RESULT_FORMAT)  # results written before formats were stamped have none
    if fmt != RESULT_FORMAT:
        raise PriorError(f"{path}: format {fmt!r}; expected {RESULT_FORMAT!r} (a result of fkcal calibrate)")
    layout = ParameterLayout.for_robot(robot)
    params = doc.get("params")
    if not isinstance(params, dict):
        raise PriorError(f"{path}: missing key 'params'")
    missing = [n for n in layout.names if n not in params]
    if missing:
        raise PriorError(f"{path}: params has no '{missing[0]}'; the result is not of this robot "
                         f"(it needs {', '.join(layout.names)})")
    extra = sorted(set(params) - set(layout.names))
    if extra:
        raise PriorError(f"{path}: params has '{extra[0]}', which this robot does not have")
    beta = np.empty(layout.n)
    for k, n in enumerate(layout.names):
        v = params[n]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise PriorError(f"{path}: params.{n}: expected a finite number, got {v!r}")
        if abs(v) > MAX_ABS:  # as the robot file's bound
            raise PriorError(f"{path}: params.{n}: {v:g} is not a plausible SI value (|x| <= {MAX_ABS:g})")
        beta[k] = v
    free = doc.get("free", [])
    if not isinstance(free, list) or any(n not in layout.index for n in free):
        raise PriorError(f"{path}: free: expected a list of this robot's parameter names")
    cov_raw = doc.get("covariance", [])
    has_cov = "covariance" in doc and bool(cov_raw)
    try:
        cov = np.array([[np.nan if x is None else float(x) for x in row] for row in cov_raw], dtype=float)
    except (TypeError, ValueError):
        raise PriorError(f"{path}: covariance: expected a matrix of numbers (null for undetermined)") from None
    if cov.size == 0:
        cov = np.zeros((len(free), len(free)))
    if cov.shape != (len(free), len(free)):
        raise PriorError(f"{path}: covariance has shape {cov.shape}, expected {len(free)} x {len(free)} (free)")
    _check_variances(cov, free, f"{path}: covariance")
    try:  # a result without one (older, hand-written) has the device pose of its CT parameters
        T = (np.array(doc["T_cmm_base"], dtype=float) if "T_cmm_base" in doc
             else transform_from_ct(beta[layout.ct], robot.measurement.euler))
    except (TypeError, ValueError):  # strings, nulls, ragged rows
        T = np.full(1, np.nan)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise PriorError(f"{path}: T_cmm_base: expected a finite 4 x 4 matrix")
    if "T_cmm_base" in doc:
        _check_ct(beta[layout.ct], T, robot.measurement.euler, path)
    converged = doc.get("converged", True)
    if not isinstance(converged, bool):
        raise PriorError(f"{path}: converged: expected true or false, got {converged!r}")
    status = doc.get("status", "")
    nominal = doc.get("nominal")
    nominal_beta = None
    number = lambda v: isinstance(v, int | float) and not isinstance(v, bool)  # noqa: E731
    if isinstance(nominal, dict) and all(number(nominal.get(n)) for n in layout.names):
        nominal_beta = np.array([float(nominal[n]) for n in layout.names])
    held_names, held_cov = _covariance_with_held(doc.get("covariance_with_held"), layout, path)
    kinds = doc.get("joint_kinds")
    if kinds is not None and not (isinstance(kinds, list) and all(k in JOINT_KINDS for k in kinds)):
        raise PriorError(f"{path}: joint_kinds: expected a list of {' or '.join(JOINT_KINDS)}, got {kinds!r}")
    return Prior(beta, tuple(free), cov, T, str(path), converged, status if isinstance(status, str) else "",
                 nominal_beta, held_names, held_cov, has_cov or not free, _tools(doc.get("tools"), path),
                 tuple(kinds) if kinds else None)


def _tools(block, path: Path) -> tuple[tuple[str, np.ndarray], ...] | None:
    """A result's ``tools`` ([{"name", "T_flange_tool"}, ...]), or None when it has none."""
    if block is None:
        return None
    out = []
    for k, tool in enumerate(block if isinstance(block, list) else [None]):
        name = tool.get("name") if isinstance(tool, dict) else None
        try:
            T = np.array(tool.get("T_flange_tool"), dtype=float) if isinstance(tool, dict) else np.zeros(0)
        except (TypeError, ValueError):
            T = np.zeros(0)
        if not isinstance(name, str) or T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise PriorError(f"{path}: tools[{k}]: expected a name and a finite 4 x 4 T_flange_tool")
        out.append((name, T))
    return tuple(out)


def _covariance_with_held(block, layout: ParameterLayout, path: Path) -> tuple[tuple[str, ...], np.ndarray | None]:
    """A result's ``covariance_with_held`` ({"names", "matrix"}, null entries undetermined), or ((), None).

    Raises:
        PriorError: names not of this robot, or a matrix of another shape.
    """
    if block is None:
        return (), None
    names = block.get("names") if isinstance(block, dict) else None
    if not isinstance(names, list) or any(n not in layout.index for n in names):
        raise PriorError(f"{path}: covariance_with_held.names: expected a list of this robot's parameter names")
    try:
        M = np.array([[np.nan if x is None else float(x) for x in row] for row in block.get("matrix", [])], dtype=float)
    except (TypeError, ValueError):
        raise PriorError(f"{path}: covariance_with_held.matrix: expected a matrix of numbers") from None
    if M.shape != (len(names), len(names)):
        raise PriorError(f"{path}: covariance_with_held.matrix has shape {M.shape}, expected {len(names)} x "
                         f"{len(names)} (names)")
    _check_variances(M, names, f"{path}: covariance_with_held.matrix")
    return tuple(names), M


def _check_variances(cov: np.ndarray, names, where: str) -> None:
    """Variances (the diagonal) are >= 0 or undetermined (NaN/inf); raises PriorError naming the first."""
    bad = np.flatnonzero(np.diag(cov) < 0)
    if bad.size:
        k = int(bad[0])
        raise PriorError(f"{where}[{k}][{k}] (variance of {names[k]}) = {cov[k, k]!r}: a variance must be >= 0")


# A robot file read back from its own values (repr-exact) against a result's nominal [m, rad, rad/(N m)].
NOMINAL_TOLERANCE = 1e-9


def check_calibrated_from(prior: Prior, robot: Robot, robot_source: str) -> None:
    """The result was calibrated from this robot file: its nominal DH/EDH and C values and its
    tools (names, order and T_flange_tool) are the file's.

    Raises:
        PriorError: naming the first parameter or tool that differs (a result exported with
            another robot file would carry that file's tools, limits and names).
    """
    if prior.tools is not None:
        names = [t.name for t in robot.tools]
        if [n for n, _ in prior.tools] != names:
            raise PriorError(f"{prior.source}: calibrated with the tools {', '.join(n for n, _ in prior.tools)}; "
                             f"{robot_source} has {', '.join(names)}; give the robot.toml the result was calibrated "
                             "from")
        for (name, T), tool in zip(prior.tools, robot.tools, strict=True):
            if not np.allclose(T, tool.T_flange_tool, rtol=0.0, atol=NOMINAL_TOLERANCE):
                raise PriorError(f"{prior.source}: tool {name!r} has another T_flange_tool in {robot_source} than "
                                 "the result was calibrated with; give the robot.toml the result was calibrated from")
    if (k := prior.other_nominal(robot)) is not None:
        assert prior.nominal is not None  # other_nominal compares nothing without it
        layout = ParameterLayout.for_robot(robot)
        raise PriorError(f"{prior.source}: calibrated from another robot file: nominal {layout.names[k]} = "
                         f"{float(prior.nominal[k])!r} there, {float(layout.nominal(robot)[k])!r} in {robot_source}; "
                         "give the robot.toml the result was calibrated from")


# The result's CT parameters against its own T_cmm_base [m, rad]: scipy's Euler angles within
# 1e-7 of a gimbal lock give the rotation back to ~2e-8 only; another sequence misses by O(angle^2).
CT_TOLERANCE = 1e-6


def _check_ct(ct: np.ndarray, T: np.ndarray, euler: str, path: Path) -> None:
    """The result's CT parameters must give its T_cmm_base in this robot's Euler sequence
    (else they were calibrated with another ``measurement.euler`` and mean another rotation).

    Raises:
        PriorError: naming the file and the sequence.
    """
    T_ct = transform_from_ct(ct, euler)
    gap = max(float(np.abs(T_ct[:3, :3] - T[:3, :3]).max()),
              float(np.abs(T_ct[:3, 3] - T[:3, 3]).max()) / max(1.0, float(np.abs(T[:3, 3]).max())))
    if gap > CT_TOLERANCE:
        raise PriorError(f"{path}: its ct_r1..ct_r3 read in this robot's Euler sequence {euler!r} do not give its "
                         f"T_cmm_base (differ by {gap:.3g}); it was calibrated with another measurement.euler")
