"""Joint torques of designed poses from a MuJoCo model's gravity load (``fkcal design --gravity``).

A compliance parameter C_i acts through the joint torque (5.17: the link sits at q + C tau),
so a pose carries information on C_i only through its tau_i. A pool of measured poses has
its torques; poses the design generates or moves (the point-by-point search) need a model
of the load. At rest the torque the load puts on a joint is ``tau = -qfrc_bias`` at zero
velocity (gravity of every body the joint carries: links, tools, payload), the convention
the recorded torques follow (README, "Compliance and torques" of the AR-607 scene;
``sim/world/statics.py``). ``mj_rne`` with zero velocity and no acceleration is that force.

The model is any MJCF whose chain ``base`` -> ``tip`` (bodies) is the robot file's: the same
joints in the same order, turning the same way from the same zeros, checked by the angles and
distances between the joint axes at random joint values (invariant to the base and tool
frames and to DH's sign conventions); its masses and payload are the user's statement of
the load the robot will carry when measured. The check cannot see the last joint's zero (no
axis follows it) nor joint 1's (a choice of base frame), and it does not compare distances
between axes within ~6 deg of parallel, whose common normal a milliradian moves by
centimetres. Torques are evaluated at the encoder values (the rigid pose): the deflection
C tau (~1e-4 rad) changes them by far less than the mass model's own uncertainty.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calib.design.errors import DesignError
from calib.errors import CalibError
from calib.robot import Robot


@dataclass(frozen=True)
class GravityTorques:
    """``tau(q) = -qfrc_bias`` of a MuJoCo model's chain at rest, joint by joint.

    Attributes:
        source: The MJCF file.
        chain: Its chain (:class:`calib.mjcf_import.MjcfChain`), q1..qh its joints.
    """

    source: str
    chain: Any
    _data: Any = field(init=False, repr=False, compare=False, default=None)

    def __post_init__(self):
        import mujoco

        object.__setattr__(self, "_data", mujoco.MjData(self.chain.model))

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """Joint torques at rest [N m or N], shape (N, h), of joint values q, shape (N, h) [rad or m]."""
        import mujoco

        from calib.mjcf_import import place

        model, data = self.chain.model, self._data
        dofadr = model.jnt_dofadr[list(self.chain.joints)]
        q = np.atleast_2d(np.asarray(q, dtype=float))
        out = np.empty_like(q)
        bias = np.empty(model.nv)
        for k, qk in enumerate(q):
            data.qvel[:] = 0.0
            place(self.chain, data, qk)
            mujoco.mj_comPos(model, data)
            mujoco.mj_rne(model, data, 0, bias)  # gravity (no velocity, no acceleration): qfrc_bias
            out[k] = -bias[dofadr]
        return out


# The model's chain is the robot file's when, at every joint vector, its joint axes make the same
# angles with each other and lie as far apart: invariants of the base and tool frames and of the DH
# conventions, and broken by a joint turning the other way or from another zero.
CHECK_JOINT_VECTORS = 20
PLAUSIBLE_COSINE = 0.1  # difference of cos(angle) between two axes [-] (~6 deg)
PLAUSIBLE_DISTANCE = 0.02  # m, as the URDF template's PLAUSIBLE_LENGTH
NEAR_PARALLEL_SIN = 0.1  # axes closer to parallel than this (~6 deg) have no stable distance


def _axis_lines(points: np.ndarray, axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cosines and distances between every two axis lines, each shape (N, h, h)."""
    cos = np.einsum("nia,nja->nij", axes, axes)
    n = np.cross(axes[:, :, None, :], axes[:, None, :, :])
    r = points[:, None, :, :] - points[:, :, None, :]
    norm = np.linalg.norm(n, axis=-1)
    skew = np.abs(np.einsum("nija,nija->nij", r, n)) / np.where(norm > 1e-9, norm, 1.0)
    along = np.einsum("nija,nia->nij", r, axes)
    parallel = np.linalg.norm(r - along[..., None] * axes[:, :, None, :], axis=-1)
    return cos, np.where(norm > 1e-9, skew, parallel)


def _check_same_robot(robot: Robot, chain, source: str) -> None:
    """Raises DesignError when the model's chain is not the robot file's (axes, senses, zeros)."""
    from calib.mjcf_import import _joint_name, joint_lines
    from calib.urdf_template import _chain_frames

    lo, hi = robot.joint_limits.T
    q = np.random.default_rng(0).uniform(np.maximum(lo, -np.pi), np.minimum(hi, np.pi),
                                         (CHECK_JOINT_VECTORS, robot.n_joints))
    frames = _chain_frames(robot.joints, q)[:, :-1]
    mine = _axis_lines(frames[..., :3, 3], frames[..., :3, 2])
    theirs = _axis_lines(*joint_lines(chain, q))
    dcos, ddist = np.abs(mine[0] - theirs[0]), np.abs(mine[1] - theirs[1])
    # Two axes within a few degrees of parallel: their common normal, and with it the skew distance,
    # swings by centimetres when one tilts by a milliradian (a calibrated robot file): not compared.
    steep = 1.0 - np.maximum(mine[0] ** 2, theirs[0] ** 2) > NEAR_PARALLEL_SIN**2
    ddist = np.where(steep, ddist, 0.0)
    for diff, bound, what in ((dcos, PLAUSIBLE_COSINE, "cosine of the angle"), (ddist, PLAUSIBLE_DISTANCE,
                                                                                   "distance")):
        if diff.max() > bound:
            n, i, j = np.unravel_index(int(np.argmax(diff)), diff.shape)
            names = [_joint_name(chain.model, jt) for jt in chain.joints]
            raise DesignError(
                f"{source}: its joints {names[i]} and {names[j]} (q{i + 1}, q{j + 1}) are not the robot file's: "
                f"the {what} between their axes differs by {diff[n, i, j]:.3g}{'' if what != 'distance' else ' m'} "
                f"at q = {', '.join(f'{v:.3g}' for v in q[n])}; --gravity must be a model of this robot "
                "(joint order, senses and zeros as in the robot file; --base/--tip its chain)")


def gravity_torques(path: str | os.PathLike, base: str, tip: str, robot: Robot) -> GravityTorques:
    """The gravity torque model of the chain ``base`` -> ``tip`` of an MJCF for ``robot``'s joints.

    Raises:
        DesignError: an unreadable model, a chain that is not the robot file's (joint count and
            kinds; angles and distances between its joint axes beyond 0.1 in cosine or 0.02 m at
            random joint values), or a model without gravity.
    """
    from calib.mjcf_import import _chain_joints, chain_of, load_mjcf

    source = str(path)
    try:
        model = load_mjcf(source)
        chain = chain_of(model, base, tip, source)
        joints = _chain_joints(chain, source)
    except CalibError as err:
        raise DesignError(f"--gravity: {err}") from None
    kinds = [j.kind for j in joints]
    if kinds != [j.kind for j in robot.joints]:
        raise DesignError(f"{source}: the chain {base!r} -> {tip!r} has joints {', '.join(kinds) or 'none'}; the "
                          f"robot file's are {', '.join(j.kind for j in robot.joints)}")
    _check_same_robot(robot, chain, source)
    if not np.any(model.opt.gravity):
        raise DesignError(f"{source}: the model has no gravity (option gravity = 0 0 0): its torques would all be 0")
    return GravityTorques(source, chain)
