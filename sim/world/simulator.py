"""One simulated cell: the true world compiled in MuJoCo, measured pose by pose.

For a commanded (encoder) configuration and a payload, :meth:`Simulator.measure` sets
the joint springs, solves the static equilibrium, reads the joint torques and lets the
device measure the tool sites. Nothing here uses calib's forward kinematics.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from calib.robot import Robot
from sim.devices import Reading, SiteView
from sim.world.build import ROBOT_GROUP, SceneModel, compile_scene
from sim.world.statics import equilibrium, set_payload
from sim.world.world import World


@dataclass(frozen=True)
class PoseMeasurement:
    """What the cell records for one pose: encoder values, torques, device reading."""

    q: np.ndarray  # encoder (motor side), (h,)
    tau: np.ndarray  # recorded joint torques (gain errors included), (h,)
    q_link: np.ndarray  # true link-side values at equilibrium, (h,)
    reading: Reading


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
        self.data = mujoco.MjData(self.scene.model)
        self.T_cmm_world = world.T_cmm_base  # world frame = base frame
        self.gravity = float(np.linalg.norm(world.gravity))
        self.n_readings = 0

    def transmission_error(self, q: np.ndarray) -> np.ndarray:
        """Cyclic encoder-to-link error e(q) = A sin(n q) per joint [rad or m]."""
        un = self.world.unmodeled
        return un.transmission_amplitude * np.sin(un.transmission_harmonic * q)

    def pose(self, q: np.ndarray, payload_n: float = 0.0):
        """Put the robot at rest at encoder values q with a payload; returns (q_link, tau_true)."""
        set_payload(self.scene, payload_n, self.gravity)
        eq = equilibrium(self.scene, self.data, q + self.transmission_error(q))
        return eq.q_link, eq.tau

    def measure(self, q: np.ndarray, tool: int, payload_n: float = 0.0) -> PoseMeasurement:
        """Measure tool site ``tool`` at encoder values q with a payload [N]."""
        q = np.asarray(q, dtype=float)
        q_link, tau = self.pose(q, payload_n)
        self.n_readings += 1
        reading = self.world.device.reading(self.view(tool, name=f"scan{self.n_readings:04d}"), self.rng)
        return PoseMeasurement(q, tau * self.torque_gain, q_link, reading)

    def view(self, tool: int, name: str = "") -> SiteView:
        """What a device sees of tool site ``tool`` at the current state."""
        return site_view(self.scene, self.data, self.scene.site_ids[tool], self.T_cmm_world, name)

    def site_pose_in_cmm(self, tool: int) -> tuple[np.ndarray, np.ndarray]:
        """True pose of a tool site in {m} at the current state (no noise)."""
        site = self.scene.site_ids[tool]
        R = self.T_cmm_world[:3, :3]
        p = R @ self.data.site_xpos[site] + self.T_cmm_world[:3, 3]
        return p, R @ self.data.site_xmat[site].reshape(3, 3)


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
