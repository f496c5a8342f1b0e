"""Synthetic worlds for the uncertainty and robust-loss tests: the AR-607-size bench
robot (calib.bench) measured by calib's own model, optionally with unmodeled errors the
calibration model does not contain (as the MuJoCo bench has them, scenes/ar607):

* a cyclic transmission error between encoder and link, e_i(q) = A_i sin(n_i q_i + phase_i);
* a machining error of each tool mount position (tools are not calibrated).

A world fixes the truth and the unmodeled errors; ``measure`` then draws configurations
and noise from the same distribution as often as asked (calibration, validation, Monte
Carlo repetitions).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from calib.bench import BENCH_FIXED, bench_truth
from calib.data import Measurements
from calib.kinematics import tool_poses
from calib.parameters import ParameterLayout, transform_from_ct
from calib.robot import Robot, Tool

# scenes/ar607/world.toml [unmodeled]
TRANSMISSION_AMPLITUDE = np.array([5e-5, 5e-5, 5e-5, 8e-5, 8e-5, 8e-5])  # [rad]
TRANSMISSION_HARMONIC = np.array([2.0, 2.0, 2.0, 1.0, 1.0, 1.0])
TOOL_OFFSET_SIGMA_M = 2e-5
FIXED = BENCH_FIXED


@dataclass(frozen=True)
class World:
    robot: Robot  # nominal (what the calibration gets)
    truth: np.ndarray  # true parameter vector
    amplitude: np.ndarray  # transmission error amplitude per joint [rad]
    phase: np.ndarray  # [rad]
    true_tools: tuple[Tool, ...]  # tool mounts as machined

    def measure(
        self, rng: np.random.Generator, n_configs: int, noise_scale: np.ndarray | float = 1.0
    ) -> Measurements:
        """n_configs configurations x 3 tools x 3 payloads, P-type, with seeded noise.

        Args:
            rng: Generator for configurations, torques and noise.
            n_configs: Number of configurations (9 rows each).
            noise_scale: Factor on sigma_p per configuration, scalar or shape (n_configs,).
        """
        robot = self.robot
        lo, hi = robot.joint_limits.T
        configs = rng.uniform(0.6 * lo, 0.6 * hi, size=(n_configs, 6))
        q = np.repeat(configs, 9, axis=0)
        n = q.shape[0]
        tool = np.tile(np.repeat(np.arange(3), 3), n_configs)
        payload = np.tile([0.0, 14.0, 28.0], 3 * n_configs)
        lever = rng.uniform(0.1, 0.6, size=(n_configs, 6)).repeat(9, axis=0) * np.cos(q)
        tau = (20.0 + payload[:, None]) * lever
        tau[:, 0] = 0.0
        q_link = q + self.amplitude * np.sin(TRANSMISSION_HARMONIC * q + self.phase)
        layout = ParameterLayout.for_robot(robot)
        poses = tool_poses(replace(robot, tools=self.true_tools), self.truth[layout.kinematic], q_link, tau, tool)
        T = transform_from_ct(self.truth[layout.ct], robot.measurement.euler)
        scale = np.repeat(np.broadcast_to(np.asarray(noise_scale, float), (n_configs,)), 9)[:, None]
        p = poses.p @ T[:3, :3].T + T[:3, 3] + scale * rng.normal(0, robot.measurement.sigma_p, (n, 3))
        return Measurements(q, tau, tool, p, np.zeros((n, 0, 3)), source="world.csv", rows=np.arange(2, n + 2))


def make_world(seed: int, unmodeled: bool, amplitude_scale: float = 1.0) -> World:
    """The bench robot with a seeded truth (as calib.bench.bench_problem) and errors."""
    rng = np.random.default_rng(seed)
    robot, beta = bench_truth(rng)
    amplitude = TRANSMISSION_AMPLITUDE * amplitude_scale if unmodeled else np.zeros(6)
    phase = rng.uniform(0, 2 * np.pi, 6)
    tools = robot.tools
    if unmodeled:
        offsets = rng.normal(0, TOOL_OFFSET_SIGMA_M * amplitude_scale, (len(tools), 3))
        tools = tuple(_shifted(t, o) for t, o in zip(tools, offsets, strict=True))
    return World(robot, beta, amplitude, phase, tools)


def _shifted(tool: Tool, offset: np.ndarray) -> Tool:
    T = tool.T_flange_tool.copy()
    T[:3, 3] += offset
    return Tool(tool.name, T)
