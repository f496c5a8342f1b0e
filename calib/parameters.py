"""Named model parameters <-> flat vector, in one place.

Parameter names are a contract (README, "Parameter names"): per joint i (1-based)
``d{i} theta{i} a{i} alpha{i}``, ``b{h} beta{h}`` for an extended last link (``beta{i}`` alone
for a joint with Hayati's tilt), ``C{i}`` for
each compliant joint, then the CT parameters ``ct_x ct_y ct_z ct_r1 ct_r2 ct_r3``
(translation of T_cmm_base [m], then Euler angles [rad] in the robot file's sequence).
The full vector is always laid out in this order.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from calib.errors import ParameterError
from calib.robot import Robot, check_euler_sequence, is_rigid_transform
from calib.rotations import euler_from_matrix, matrix_from_euler

CT_NAMES = ("ct_x", "ct_y", "ct_z", "ct_r1", "ct_r2", "ct_r3")
PARAMETER_SETS = ("ct", "ct+dh", "ct+dh+c")  # Table 6.3
NEGATIVE_C_SIGMAS = 5.0
"""A compliance more than this many sigma below zero is not noise about a stiff joint: the torques
have the other sign convention (calibrate warns of it, export refuses it)."""


@dataclass(frozen=True)
class ParameterLayout:
    """Names, kinds and positions of every model parameter of a robot.

    Attributes:
        names: All parameter names in vector order.
        kinds: Per parameter: "length" [m], "angle" [rad], "compliance" [rad/(N m)],
            "ct_length" [m] or "ct_angle" [rad].
        joint_of: Per parameter, the 1-based joint it belongs to (0 for CT).
    """

    names: tuple[str, ...]
    kinds: tuple[str, ...]
    joint_of: tuple[int, ...]

    @classmethod
    def for_robot(cls, robot: Robot) -> ParameterLayout:
        names, kinds, joint_of = [], [], []
        for i, j in enumerate(robot.joints, start=1):
            entries = [("d", "length"), ("theta", "angle"), ("a", "length"), ("alpha", "angle")]
            if j.extended:
                entries += [("b", "length"), ("beta", "angle")]
            elif j.hayati:
                entries += [("beta", "angle")]
            for key, kind in entries:
                names.append(f"{key}{i}")
                kinds.append(kind)
                joint_of.append(i)
        for i, j in enumerate(robot.joints, start=1):
            if j.compliance:
                names.append(f"C{i}")
                kinds.append("compliance")
                joint_of.append(i)
        for name in CT_NAMES:
            names.append(name)
            kinds.append("ct_length" if name in CT_NAMES[:3] else "ct_angle")
            joint_of.append(0)
        return cls(tuple(names), tuple(kinds), tuple(joint_of))

    @property
    def n(self) -> int:
        """Number of parameters."""
        return len(self.names)

    @property
    def n_kin(self) -> int:
        """Number of kinematic parameters (DH/EDH and C): everything before CT."""
        return self.n - len(CT_NAMES)

    @property
    def kinematic(self) -> slice:
        """The DH/EDH and compliance block: what :func:`calib.kinematics.tool_poses` takes."""
        return slice(0, self.n_kin)

    @property
    def dh(self) -> slice:
        """The DH/EDH block."""
        return slice(0, self.n_kin - self.n_compliance)

    @property
    def n_compliance(self) -> int:
        """Number of compliance parameters C_i."""
        return sum(k == "compliance" for k in self.kinds)

    @property
    def compliance(self) -> slice:
        """The C_i block (one per compliant joint, in joint order)."""
        return slice(self.n_kin - self.n_compliance, self.n_kin)

    @property
    def ct(self) -> slice:
        """The CT block: ``ct_x ct_y ct_z ct_r1 ct_r2 ct_r3``."""
        return slice(self.n_kin, self.n)

    @property
    def index(self) -> dict[str, int]:
        return {name: k for k, name in enumerate(self.names)}

    @property
    def ct_indices(self) -> np.ndarray:
        return np.arange(self.n_kin, self.n)

    def nominal(self, robot: Robot, T_cmm_base: np.ndarray | None = None) -> np.ndarray:
        """The full parameter vector at the robot file's nominal values.

        Args:
            robot: The robot this layout belongs to.
            T_cmm_base: CT transform to encode in the CT slots; identity if None.

        Returns:
            Parameter vector, shape (n,), SI units.

        Raises:
            ParameterError: ``T_cmm_base`` is not a finite 4 x 4 rigid transform.
        """
        T = np.eye(4) if T_cmm_base is None else np.asarray(T_cmm_base, dtype=float)
        if not is_rigid_transform(T, atol=1e-6):
            # a 3 x 3 matrix had been an IndexError, a non-rigid one encoded silently (the library audit);
            # 1e-6: a rotation written to six decimals is one
            raise ParameterError(f"T_cmm_base: expected a finite 4 x 4 rigid transform, got shape {T.shape}")
        beta = np.empty(self.n)
        beta[self.kinematic] = self.nominal_kinematic(robot)
        beta[self.ct] = ct_from_transform(T, robot.measurement.euler)
        return beta

    def nominal_kinematic(self, robot: Robot) -> np.ndarray:
        """The kinematic block of :meth:`nominal` (DH/EDH per joint, then C), shape (n_kin,) [SI].

        Without the CT block's Euler conversion, which a caller that registers CT anyway
        does not need.
        """
        values: list[float] = []
        for j in robot.joints:
            values += [j.d, j.theta, j.a, j.alpha]
            if j.b is not None:  # extended last link
                values.append(j.b)
            if j.beta is not None:  # extended, or Hayati's beta alone
                values.append(j.beta)
        values += [j.C for j in robot.joints if j.compliance]
        return np.array(values, dtype=float)

    def extract(self, beta: np.ndarray, names) -> np.ndarray:
        """The values of ``names`` in a full vector, shape (len(names),)."""
        return np.asarray(beta)[self.indices(names)]

    def embed(self, base: np.ndarray, names) -> Callable[[np.ndarray], np.ndarray]:
        """x -> a copy of ``base`` with x written at the positions of ``names``.

        Args:
            base: Full (or kinematic-block) vector holding the values of everything else.
            names: Parameter names or vector positions that x fills, in x's order.
        """
        idx = self._positions(names)
        base = np.array(base, dtype=float)

        def assemble(x: np.ndarray) -> np.ndarray:
            b = base.copy()
            b[idx] = x
            return b

        return assemble

    def _positions(self, names) -> np.ndarray:
        arr = np.asarray(names)
        if arr.dtype.kind in "iu":
            return arr.astype(int)
        return self.indices(list(names))

    def indices(self, names) -> np.ndarray:
        """Vector positions of the given names.

        Raises:
            ParameterError: a name the robot does not have.
        """
        idx = self.index
        out = []
        for name in names:
            if name not in idx:
                raise ParameterError(f"unknown parameter '{name}'; this robot has {', '.join(self.names)}")
            out.append(idx[name])
        return np.array(out, dtype=int)

    def is_zero_offset(self, name: str, robot: Robot) -> bool:
        """True for a joint's zero offset: theta of a revolute joint, d of a prismatic joint."""
        k = self.index[name]
        i = self.joint_of[k]
        if i == 0 or self.kinds[k] == "compliance":
            return False
        kind = robot.joints[i - 1].kind
        return (kind == "revolute" and name == f"theta{i}") or (kind == "prismatic" and name == f"d{i}")

    def parameter_set_fixed(self, parameter_set: str) -> tuple[str, ...]:
        """Names held at nominal by a Table 6.3 parameter set ("ct", "ct+dh", "ct+dh+c")."""
        if parameter_set not in PARAMETER_SETS:
            raise ParameterError(
                f"unknown parameter set '{parameter_set}'; expected one of {', '.join(PARAMETER_SETS)}"
            )
        if parameter_set == "ct":
            return tuple(n for n, k in zip(self.names, self.kinds, strict=True) if not k.startswith("ct_"))
        if parameter_set == "ct+dh":
            return tuple(n for n, k in zip(self.names, self.kinds, strict=True) if k == "compliance")
        return ()


def nominal_vector(robot: Robot, T_cmm_base: np.ndarray | None = None) -> np.ndarray:
    """The full parameter vector at the robot file's nominal values (:meth:`ParameterLayout.nominal`)."""
    return ParameterLayout.for_robot(robot).nominal(robot, T_cmm_base)


def ct_from_transform(T_cmm_base: np.ndarray, euler: str) -> np.ndarray:
    """CT parameters (translation [m], Euler angles [rad]) of a transform (5.14-5.16)."""
    # At a gimbal lock the third angle is set to zero (scipy's convention); the rotation is
    # still exact, and identifiability analysis reports the lost angle (5.1.2).
    return np.concatenate([T_cmm_base[:3, 3], euler_from_matrix(T_cmm_base[:3, :3], euler)])


def transform_from_ct(ct: np.ndarray, euler: str) -> np.ndarray:
    """H_S(t) of thesis 5.14: T_cmm_base from CT parameters, shape (4, 4).

    Args:
        ct: x, y, z [m] and the three angles of ``euler`` [rad], shape (6,).
        euler: The CT's rotation parameterization (robot.toml's ``measurement.euler``).

    Raises:
        ParameterError: ``ct`` is not 6 numbers (a non-finite one gives a non-finite transform: a
            diverging solve's trial step says so by its cost).
        RobotFileError: ``euler`` is no Euler sequence.
    """
    try:
        ct = np.asarray(ct, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"ct: expected 6 numbers (x, y, z [m], three {euler} angles [rad]), got {ct!r}") from None
    if ct.shape != (6,):  # 5 numbers: numpy's IndexError deep inside (the API audit)
        raise ParameterError(f"ct: expected 6 numbers (x, y, z [m], three {euler} angles [rad]), got shape {ct.shape}")
    T = np.eye(4)
    try:  # (no check ahead of it: the generic scheme's residual calls this at every evaluation)
        T[:3, :3] = matrix_from_euler(euler, ct[3:6])
    except ValueError:
        check_euler_sequence(euler, "ct euler")  # names the sequence
        raise
    T[:3, 3] = ct[:3]
    return T
