"""Static equilibrium of the compliant robot under gravity, solved with MuJoCo.

Each compliant joint is a spring between motor and link: MuJoCo's passive force is
``-k (q - q_ref)`` with ``q_ref`` (``springref``, ``qpos_spring``) the motor-side angle the
encoder reads. At rest, with ``qfrc_bias`` the generalized gravity force at zero
velocity, equilibrium is ``-k (q - q_ref) - qfrc_bias(q) = 0``, solved as the fixed point

    q = q_ref - qfrc_bias(q) / k,

a contraction while the gravity stiffness is far below k. The recorded joint torque is
``tau = -qfrc_bias`` (the load's torque on the joint, link side; the holding motor's
current shows the same magnitude), so that ``q - q_ref = C tau`` with ``C = 1/k > 0``,
exactly the sign of (5.17).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from calib.errors import CalibError
from sim.world.build import SceneModel

TOLERANCE = 1e-12  # rad or m
MAX_ITERATIONS = 200


class StaticsError(CalibError):
    """The static equilibrium did not converge (a joint too soft for its load)."""


@dataclass(frozen=True)
class Equilibrium:
    """One pose at rest.

    Attributes:
        q_link: Link-side joint values, shape (h,) [rad or m].
        tau: Joint torques -qfrc_bias at equilibrium, shape (h,) [N m or N].
        iterations: Fixed-point iterations used.
    """

    q_link: np.ndarray
    tau: np.ndarray
    iterations: int


def set_payload(scene: SceneModel, weight_n: float, gravity: float) -> None:
    """Hang a payload of the given weight [N] on the flange (a point-like mass)."""
    m = scene.model
    m.body_mass[scene.payload_body] = max(weight_n / gravity, 1e-6)
    m.body_inertia[scene.payload_body] = 1e-9


def equilibrium(scene: SceneModel, data: mujoco.MjData, q_ref: np.ndarray) -> Equilibrium:
    """Solve the static equilibrium for motor-side joint values q_ref.

    Args:
        scene: The compiled true world.
        data: Scratch MjData of that model (its qpos is left at the equilibrium).
        q_ref: Motor-side (commanded and encoder) joint values, shape (h,).

    Raises:
        StaticsError: no convergence to TOLERANCE.
    """
    m = scene.model
    stiffness = m.jnt_stiffness[scene.joint_ids]
    compliant = stiffness > 0
    m.qpos_spring[scene.qpos_adr] = q_ref
    q = np.array(q_ref, dtype=float)
    data.qvel[:] = 0.0
    for it in range(1, MAX_ITERATIONS + 1):
        data.qpos[scene.qpos_adr] = q
        mujoco.mj_forward(m, data)
        bias = data.qfrc_bias[scene.dof_adr]
        q_new = np.where(compliant, q_ref - bias / np.where(compliant, stiffness, 1.0), q_ref)
        step = np.max(np.abs(q_new - q))
        q = q_new
        if step < TOLERANCE:
            data.qpos[scene.qpos_adr] = q
            mujoco.mj_forward(m, data)
            return Equilibrium(q, -data.qfrc_bias[scene.dof_adr].copy(), it)
    raise StaticsError(f"static equilibrium did not converge in {MAX_ITERATIONS} iterations (last step {step:.3g})")
