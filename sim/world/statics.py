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

The thesis-like preset replaces the linear spring by a spring law ``q - q_ref = f(tau)``
(:class:`SpringLaw`: lost motion and three-slope stiffness), adds hidden bending joints
inside links (reference angle 0) and prescribed error-motion joints (held at their
value); the same fixed point ``q = q_ref + f(-qfrc_bias(q))`` solves it, still a
contraction because every slope of f stays far below the gravity stiffness' inverse. The
flank of the lost motion is chosen once per pose, from the torque at the start (see
:meth:`SpringLaw.flanks`), so f is continuous during the iteration.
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


@dataclass(frozen=True)
class SpringLaw:
    """Nonlinear joint springs: lost motion plus three-slope stiffness, per joint.

    The deflection of joint i under link-side torque tau is
    ``f(tau) = s b/2 + phi(tau)``: ``b`` the lost-motion width, ``s`` = +-1 the flank the link
    rests on, ``phi`` odd and piecewise linear with slopes 1/K1 (|tau| <= T1), 1/K2 (T1..T2),
    1/K3 (> T2), K2 = 1/C_i (the Harmonic Drive catalogue's three-slope curve).

    Attributes:
        compliance: C_i = 1/K2, shape (h,) [rad/(N m)] (0: rigid joint, f = 0).
        lost_motion: b, shape (h,) [rad].
        t1, t2: Thresholds, shape (h,) [N m]; t2 = 0 makes phi linear.
        ratio: (K1/K2, K3/K2), shape (2,).
        flank_torque: |tau| above which the torque sign picks the flank, shape (h,) [N m].
    """

    compliance: np.ndarray
    lost_motion: np.ndarray
    t1: np.ndarray
    t2: np.ndarray
    ratio: np.ndarray
    flank_torque: np.ndarray

    def flanks(self, tau: np.ndarray, approach: np.ndarray) -> np.ndarray:
        """The flank s per joint: the load torque's sign when it exceeds the flank torque, else the
        flank the last approach motion left the link on (what friction in the reducer holds): the
        input drove the output, which trails it, so -approach (it had been +approach, the link ahead
        of the motor that pushed it: the bench audit of 2026-12-25)."""
        return np.where(np.abs(tau) > self.flank_torque, np.sign(tau), -approach)

    def deflection(self, tau: np.ndarray, flank: np.ndarray) -> np.ndarray:
        """f(tau) per joint [rad], shape (h,)."""
        a = np.abs(tau)
        c1 = self.compliance / self.ratio[0]
        c3 = self.compliance / self.ratio[1]
        t1 = np.minimum(a, self.t1)
        t2 = np.clip(a, self.t1, np.maximum(self.t2, self.t1)) - self.t1
        t3 = np.maximum(a - np.maximum(self.t2, self.t1), 0.0)
        nonlinear = self.t2 > 0
        phi = np.where(nonlinear, c1 * t1 + self.compliance * t2 + c3 * t3, self.compliance * a)
        return np.where(self.compliance > 0, np.sign(tau) * phi + flank * self.lost_motion / 2, 0.0)


def set_payload(scene: SceneModel, weight_n: float, gravity: float) -> None:
    """Hang a payload of the given weight [N] on the flange (a point-like mass)."""
    m = scene.model
    m.body_mass[scene.payload_body] = max(weight_n / gravity, 1e-6)
    m.body_inertia[scene.payload_body] = 1e-9


def equilibrium(
    scene: SceneModel,
    data: mujoco.MjData,
    q_ref: np.ndarray,
    law: SpringLaw | None = None,
    approach: np.ndarray | None = None,
    prescribed: np.ndarray | None = None,
) -> Equilibrium:
    """Solve the static equilibrium for motor-side joint values q_ref.

    Args:
        scene: The compiled true world.
        data: Scratch MjData of that model (its qpos is left at the equilibrium).
        q_ref: Motor-side (commanded and encoder) joint values, shape (h,).
        law: Nonlinear spring law of the joints (thesis-like), or None for the linear
            springs of the model (stiffness 1/C).
        approach: Sign of the last motion per joint, shape (h,) (flank choice of ``law``).
        prescribed: Values of the error-motion joints (``scene.prescribed_qpos_adr``), held fixed.

    Raises:
        StaticsError: no convergence to TOLERANCE.
    """
    m = scene.model
    stiffness = m.jnt_stiffness[scene.joint_ids]
    compliant = stiffness > 0
    m.qpos_spring[scene.qpos_adr] = q_ref
    q = np.array(q_ref, dtype=float)
    hidden = scene.hidden_qpos_adr
    q_hidden = np.zeros(hidden.size)
    data.qvel[:] = 0.0
    if prescribed is not None and prescribed.size:
        data.qpos[scene.prescribed_qpos_adr] = prescribed
    flank = None
    for it in range(1, MAX_ITERATIONS + 1):
        data.qpos[scene.qpos_adr] = q
        if hidden.size:
            data.qpos[hidden] = q_hidden
        mujoco.mj_forward(m, data)
        bias = data.qfrc_bias[scene.dof_adr]
        if law is None:
            q_new = np.where(compliant, q_ref - bias / np.where(compliant, stiffness, 1.0), q_ref)
        else:
            if flank is None:
                flank = law.flanks(-bias, np.ones_like(q) if approach is None else approach)
            q_new = q_ref + law.deflection(-bias, flank)
        step = np.max(np.abs(q_new - q))
        q = q_new
        if hidden.size:
            h_new = -data.qfrc_bias[scene.hidden_dof_adr] / scene.hidden_stiffness
            step = max(step, float(np.max(np.abs(h_new - q_hidden))))
            q_hidden = h_new
        if step < TOLERANCE:
            data.qpos[scene.qpos_adr] = q
            if hidden.size:
                data.qpos[hidden] = q_hidden
            mujoco.mj_forward(m, data)
            return Equilibrium(q, -data.qfrc_bias[scene.dof_adr].copy(), it)
    raise StaticsError(f"static equilibrium did not converge in {MAX_ITERATIONS} iterations (last step {step:.3g})")
