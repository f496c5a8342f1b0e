"""One simulated cell: the true world compiled in MuJoCo, measured pose by pose.

For a commanded (encoder) configuration and a payload, :meth:`Simulator.measure` sets
the joint springs, solves the static equilibrium, reads the joint torques and lets the
device measure the tool sites. Nothing here uses calib's forward kinematics.

A world whose links declare their bodies (``[[link.geom]]``) or whose device has a lens
(``[device.lens]``) is also checked pose by pose (:class:`Clearance`): a pose where two
non-adjacent links, or a link and the device's body, touch is rejected as "collision",
and one where a link stands between the tool tip and the lens as "line of sight".
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from calib.robot import Robot
from sim.devices import Reading, SiteView
from sim.world.build import HEAD_GEOM, LENS_GEOM, ROBOT_GROUP, TOOL_GEOM, SceneModel, compile_scene, shape_geom_name
from sim.world.statics import SpringLaw, equilibrium, set_payload
from sim.world.world import World


@dataclass(frozen=True)
class PoseMeasurement:
    """What the cell records for one pose: encoder values, torques, device reading."""

    q: np.ndarray  # encoder (motor side), (h,)
    tau: np.ndarray  # recorded joint torques (gain errors included), (h,)
    q_link: np.ndarray  # true link-side values at equilibrium, (h,)
    reading: Reading


@dataclass(frozen=True)
class Clearance:
    """The geometric checks of a pose: contacts and the device's beam.

    Attributes:
        pairs: Geom pairs that must not touch, shape (P, 2) (MuJoCo geom ids): every
            declared link shape and the tool against the device's body, and against each
            other when on links two or more joints apart.
        beam_geoms: Declared link shapes that can block the beam (not the tool, which the
            device images), shape (G,).
        face_z_m: z of the lens' front face in {m} [m], or None (no beam check).
    """

    pairs: np.ndarray
    beam_geoms: np.ndarray
    face_z_m: float | None

    @classmethod
    def of(cls, scene: SceneModel, world: World) -> Clearance:
        """The checks of a compiled world (none if it declares no shapes and no lens)."""
        m = scene.model

        def geom(name: str) -> int:
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)

        owned = [(i, geom(shape_geom_name(i, k))) for i, link in enumerate(world.links, start=1)
                 for k in range(len(link.shapes))]
        shapes = np.array([g for _, g in owned], dtype=int)
        if geom(TOOL_GEOM) >= 0:
            owned.append((len(world.links), geom(TOOL_GEOM)))
        device = [geom(n) for n in (LENS_GEOM, HEAD_GEOM)] if world.lens is not None else []
        pairs = [(g, d) for _, g in owned for d in device]
        pairs += [(g1, g2) for x, (i1, g1) in enumerate(owned) for i2, g2 in owned[x + 1:] if abs(i1 - i2) >= 2]
        return cls(np.array(pairs, dtype=int).reshape(-1, 2), shapes,
                   None if world.lens is None else world.lens.face_z_m)

    def reason(self, model: mujoco.MjModel, data: mujoco.MjData, tip_world_m: np.ndarray,
               T_cmm_world: np.ndarray) -> str:
        """Why the pose in ``data`` cannot be measured ("collision", "line of sight"), or "".

        Args:
            model, data: The compiled scene at the pose (positions computed).
            tip_world_m: The measured tool site in the world frame, shape (3,) [m].
            T_cmm_world: Device frame from world frame, shape (4, 4).
        """
        for g1, g2 in self.pairs:
            if mujoco.mj_geomDistance(model, data, int(g1), int(g2), 0.0, None) < 0.0:
                return "collision"
        if self.face_z_m is None:
            return ""
        length = float(T_cmm_world[2, :3] @ tip_world_m + T_cmm_world[2, 3]) - self.face_z_m
        if length <= 0.0:  # the tip is behind the lens' front face
            return "line of sight"
        toward_lens = -T_cmm_world[2, :3]  # -z of {m} in the world frame
        for g in self.beam_geoms:
            hit = mujoco.mju_rayGeom(data.geom_xpos[g], data.geom_xmat[g], model.geom_size[g], tip_world_m,
                                     toward_lens, int(model.geom_type[g]))
            if 0.0 <= hit < length:
                return "line of sight"
        return ""


class Simulator:
    """The true world of one robot, ready to measure.

    Args:
        robot: Nominal robot (kinds, tools, measurement spec).
        world: The world; its unmodeled errors are drawn once here from ``rng``.
        rng: Random generator for the world's fixed errors and all measurement noise.
    """

    def __init__(self, robot: Robot, world: World, rng: np.random.Generator):
        self.robot = robot
        self.world = world
        self.rng = rng
        self.beta_true = world.true_parameters(robot)
        un = world.unmodeled
        T_tools = robot.tool_transforms.copy()
        if un.tool_offset_sigma_m > 0:
            T_tools[:, :3, 3] += rng.normal(0.0, un.tool_offset_sigma_m, (len(robot.tools), 3))
        self.T_flange_tools = T_tools
        self.torque_gain = 1.0 + (rng.normal(0.0, un.torque_gain_sigma, robot.n_joints) if un.torque_gain_sigma > 0
                                  else np.zeros(robot.n_joints))
        self.scene: SceneModel = compile_scene(robot, world, self.beta_true, T_tools)
        self.clearance = Clearance.of(self.scene, world)
        self.data = mujoco.MjData(self.scene.model)
        self.T_cmm_world = world.T_cmm_base  # world frame = base frame
        self.gravity = float(np.linalg.norm(world.gravity))
        self.n_readings = 0
        # Thesis-like preset only (nothing below draws from rng or changes the model otherwise).
        h = robot.n_joints
        self.n_accepted = 0  # readings taken so far: the acquisition order of the thermal drift
        self.approach = np.ones(h)  # sign of the last motion per joint
        self._q_last: np.ndarray | None = None
        self._tool_last: int | None = None
        self.hf_phase = (rng.uniform(0.0, 2 * np.pi, h) if un.hf_transmission_amplitude is not None
                         else np.zeros(h))
        self.law = _spring_law(world) if un.nonlinear_joints else None
        self.error_motions = [e for i in range(1, h + 1) for e in un.error_motions if e.link == i]  # build order
        self.error_phase = (rng.uniform(0.0, 2 * np.pi, len(self.error_motions)) if self.error_motions
                            else np.zeros(0))
        m = self.scene.model
        self._body_pos0 = m.body_pos.copy()
        self._jnt_pos0 = m.jnt_pos.copy()
        self._site_pos0 = m.site_pos.copy()
        self._reseat = np.zeros((len(robot.tools), 3))
        self.delta_t_k = 0.0

    def transmission_error(self, q: np.ndarray) -> np.ndarray:
        """Encoder-to-link error per joint [rad or m]: the cyclic e(q) = A sin(n q), plus
        (thesis-like) the high-order error A_hf sin(n_hf q + phase) at the input-shaft frequency."""
        un = self.world.unmodeled
        e = un.transmission_amplitude * np.sin(un.transmission_harmonic * q)
        if un.hf_transmission_amplitude is not None:
            e = e + un.hf_transmission_amplitude * np.sin(un.hf_transmission_harmonic * q + self.hf_phase)
        return e

    def pose(self, q: np.ndarray, payload_n: float = 0.0):
        """Put the robot at rest at encoder values q with a payload; returns (q_link, tau_true)."""
        set_payload(self.scene, payload_n, self.gravity)
        eq = equilibrium(self.scene, self.data, q + self.transmission_error(q), self.law, self.approach,
                         self.error_motion_values(q) if self.error_motions else None)
        return eq.q_link, eq.tau

    def error_motion_values(self, q: np.ndarray) -> np.ndarray:
        """Values of the prescribed error-motion joints at encoder values q [m or rad]."""
        lo, hi = self.robot.joint_limits.T
        out = np.zeros(len(self.error_motions))
        for k, e in enumerate(self.error_motions):
            j = e.joint - 1
            u = (q[j] - lo[j]) / (hi[j] - lo[j])
            if e.shape == "linear":
                out[k] = e.amplitude * u
            elif e.shape == "bow":
                out[k] = e.amplitude * 4.0 * u * (1.0 - u)
            else:
                out[k] = e.amplitude * np.sin(e.harmonic * q[j] + self.error_phase[k])
        return out

    def measure(self, q: np.ndarray, tool: int, payload_n: float = 0.0) -> PoseMeasurement:
        """Measure tool site ``tool`` at encoder values q with a payload [N]."""
        q = np.asarray(q, dtype=float)
        un = self.world.unmodeled
        if self._q_last is not None:  # the flank and the friction follow the last motion
            dq = q - self._q_last
            self.approach = np.where(np.abs(dq) > 1e-12, np.sign(dq), self.approach)
        self._q_last = q.copy()
        self._set_geometry(tool)
        q_link, tau = self.pose(q, payload_n)
        self.n_readings += 1
        blocked = self.clearance.reason(self.scene.model, self.data, self.data.site_xpos[self.scene.site_ids[tool]],
                                        self.T_cmm_world)
        reading = (Reading(None, None, blocked) if blocked
                   else self.world.device.reading(self.view(tool, name=f"scan{self.n_readings:04d}"), self.rng))
        if un.smr_incidence_m > 0 and reading.p is not None:
            reading = self._incidence_error(reading, tool)
        if not reading.rejected:
            self.n_accepted += 1
        # tau is the load's torque on the joint (the model's C tau convention); the motor holding it after a
        # motion in +s also works against friction, mu |tau| s, which reads as a load torque smaller by that
        # (the sign had been +: the bench audit of 2026-12-25).
        tau_read = tau if un.torque_friction is None else tau - un.torque_friction * np.abs(tau) * self.approach
        return PoseMeasurement(q, tau_read * self.torque_gain, q_link, reading)

    def _set_geometry(self, tool: int) -> None:
        """Thermal growth of the links and SMR re-seating (thesis-like; a no-op otherwise)."""
        un = self.world.unmodeled
        if un.smr_reseat_sigma_m > 0 and tool != self._tool_last:  # the SMR moved to another nest
            self._reseat[tool] = self.rng.normal(0.0, un.smr_reseat_sigma_m, 3)
        self._tool_last = tool
        if un.thermal_rise_k == 0 and un.smr_reseat_sigma_m == 0:
            return
        self.delta_t_k = un.thermal_rise_k * (1.0 - np.exp(-self.n_accepted / un.thermal_readings))
        scale = 1.0 + un.thermal_alpha_per_k * self.delta_t_k
        m, sc = self.scene.model, self.scene
        # Every body, joint anchor and site of the arm (the tree under link 1) is aluminium;
        # the world (floor) and the tracker's body are not.
        robot_bodies = m.body_rootid == m.body_rootid[sc.flange_body]
        m.body_pos[robot_bodies] = self._body_pos0[robot_bodies] * scale
        robot_joints = robot_bodies[m.jnt_bodyid]
        m.jnt_pos[robot_joints] = self._jnt_pos0[robot_joints] * scale
        m.site_pos[sc.site_ids] = self._site_pos0[sc.site_ids] * scale + self._reseat

    def _incidence_error(self, reading: Reading, tool: int) -> Reading:
        """The SMR's range error grows with the square of the incidence angle (thesis-like)."""
        un = self.world.unmodeled
        p = reading.p
        assert p is not None  # only a reading is corrected, never a rejection
        u = p / np.linalg.norm(p)
        _, R = self.site_pose_in_cmm(tool)
        incidence = float(np.arccos(np.clip(np.dot(R[:, 2], -u), -1.0, 1.0)))
        acceptance = float(getattr(self.world.device, "acceptance_rad", None) or np.radians(30.0))
        return Reading(p + un.smr_incidence_m * (incidence / acceptance) ** 2 * u, reading.z, reading.rejected)

    def view(self, tool: int, name: str = "") -> SiteView:
        """What a device sees of tool site ``tool`` at the current state."""
        return site_view(self.scene, self.data, self.scene.site_ids[tool], self.T_cmm_world, name)

    def site_pose_in_cmm(self, tool: int) -> tuple[np.ndarray, np.ndarray]:
        """True pose of a tool site in {m} at the current state (no noise)."""
        site = self.scene.site_ids[tool]
        R = self.T_cmm_world[:3, :3]
        p = R @ self.data.site_xpos[site] + self.T_cmm_world[:3, 3]
        return p, R @ self.data.site_xmat[site].reshape(3, 3)


def _spring_law(world: World) -> SpringLaw:
    un = world.unmodeled
    h = world.compliance.size
    zeros = np.zeros(h)
    return SpringLaw(
        compliance=world.compliance,
        lost_motion=un.lost_motion_rad if un.lost_motion_rad is not None else zeros,
        t1=un.stiffness_t1_nm if un.stiffness_t1_nm is not None else zeros,
        t2=un.stiffness_t2_nm if un.stiffness_t2_nm is not None else zeros,
        ratio=un.stiffness_ratio if un.stiffness_ratio is not None else np.ones(2),
        flank_torque=un.flank_torque_nm if un.flank_torque_nm is not None else zeros,
    )


def site_view(scene: SceneModel, data: mujoco.MjData, site: int, T_cmm_world: np.ndarray, name: str = "") -> SiteView:
    """The :class:`SiteView` of a site at the state in ``data`` (positions computed).

    Args:
        scene: The compiled scene.
        data: Its state, after ``mj_forward`` or the static equilibrium.
        site: MuJoCo site id.
        T_cmm_world: Device frame from world frame, shape (4, 4).
        name: Label of the reading.
    """
    T_cmm_site = np.eye(4)
    R, t = T_cmm_world[:3, :3], T_cmm_world[:3, 3]
    T_cmm_site[:3, :3] = R @ data.site_xmat[site].reshape(3, 3)
    T_cmm_site[:3, 3] = R @ data.site_xpos[site] + t
    T_world_cmm = np.linalg.inv(T_cmm_world)
    groups = np.zeros(6, dtype=np.uint8)
    groups[ROBOT_GROUP] = 1

    def ray_distance(start_m: np.ndarray, direction_m: np.ndarray) -> float:
        Rw, tw = T_world_cmm[:3, :3], T_world_cmm[:3, 3]
        geom = np.array([-1], dtype=np.int32)
        hit = mujoco.mj_ray(scene.model, data, Rw @ start_m + tw, Rw @ direction_m, groups, 1, -1, geom)
        return float(hit) if hit >= 0 else float("inf")

    return SiteView(T_cmm_site, T_cmm_world, ray_distance, name)
