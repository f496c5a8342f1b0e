"""The thesis' experiments, simulated: pose generation with calib's IK on the *nominal*
model (what the user knows), measurement in the true MuJoCo world.

* AR-607 (6.1): an 8-point registration experiment locates the tracker with nominal
  kinematics; then 27 calibration and 100 validation configurations, each with the SMR
  openings facing the tracker, measured with 3 SMR mounts x 3 payloads.
* IRISS (7.1.3): tool tip uniform in a cube in the device frame, tool-axis angle
  phi >= phi_th (7.5), joint limits; rejection until N points are found.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calib.data import Measurements
from calib.ik import solve_ik
from calib.kinematics import tool_poses
from calib.parameters import ParameterLayout
from calib.registration import register
from calib.robot import Robot
from sim.studies.progress import progress
from sim.world import CubeExperiment, ExperimentError, Simulator, TrackerSectorExperiment, World, parse_experiment
from sim.world.settings import ExperimentSettings


@dataclass
class Dataset:
    """Measured poses of one experiment phase, with what only the simulation knows."""

    q: list = field(default_factory=list)
    tau: list = field(default_factory=list)
    tool: list = field(default_factory=list)
    p: list = field(default_factory=list)
    z: list = field(default_factory=list)
    payload_n: list = field(default_factory=list)
    config: list = field(default_factory=list)
    p_true: list = field(default_factory=list)
    R_true: list = field(default_factory=list)

    def add(self, meas, tool: int, payload_n: float, config: int,
            truth: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Record a measured pose; ``truth`` is the site's true (p [m], R) in {m}, if kept."""
        if truth is not None:
            self.p_true.append(truth[0])
            self.R_true.append(truth[1])
        self.q.append(meas.q)
        self.tau.append(meas.tau)
        self.tool.append(tool)
        self.p.append(meas.reading.p)
        if meas.reading.z is not None:
            self.z.append(meas.reading.z)
        self.payload_n.append(payload_n)
        self.config.append(config)

    def measurements(self, source: str) -> Measurements:
        n = len(self.q)
        dirs = np.array(self.z).reshape(n, 1, 3) if self.z else np.zeros((n, 0, 3))
        return Measurements(np.array(self.q), np.array(self.tau), np.array(self.tool, dtype=int), np.array(self.p),
                            dirs, source=source)


@dataclass(frozen=True)
class Experiment:
    """Everything ``fkcal simulate`` writes, before it is written."""

    calibration: Measurements
    validation: Measurements
    registration: Measurements | None
    payload_n: dict[str, np.ndarray]  # per phase, per row [N]
    rejected: dict[str, dict[str, int]]  # per phase: reason -> count
    T_cmm_base_estimate: np.ndarray


def _experiment(cal: Dataset, val: Dataset, reg: Dataset, rejected: dict, T_est: np.ndarray) -> Experiment:
    phases = {"calibration": cal, "validation": val, "registration": reg}
    return Experiment(
        calibration=cal.measurements("calibration.csv"),
        validation=val.measurements("validation.csv"),
        registration=reg.measurements("registration.csv"),
        payload_n={name: np.array(ds.payload_n) for name, ds in phases.items()},
        rejected={k: dict(sorted(v.items())) for k, v in rejected.items()},
        T_cmm_base_estimate=T_est,
    )


@dataclass(frozen=True)
class Poses:
    """Commanded calibration poses (``fkcal simulate --poses``, a design's ``poses.csv``).

    Attributes:
        q: Encoder values, shape (N, h) [rad or m].
        tool: Tool index per pose, shape (N,).
    """

    q: np.ndarray
    tool: np.ndarray

    def at_payloads(self, payloads_n) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every pose at every payload (as the experiment measures a configuration): q, tool, payload."""
        w = np.asarray(payloads_n, dtype=float)
        return (np.repeat(self.q, len(w), axis=0), np.repeat(self.tool, len(w)), np.tile(w, len(self.q)))


MAX_REJECTIONS_PER_POSE = 50  # a world that rejects more is broken, not unlucky
NONE_ACCEPTED_LIMIT = 100  # candidates in a row rejected before the first accepted one: give up

# Reaching a candidate target (AR-607) costs most of the simulation, and most of that is
# spent on starts that fail: scipy's trf runs them to its 1e-15 tolerances. Every start
# that succeeded among 1,143 measured (seeds 0-2, three unmodeled presets) needed at most
# 34 residual evaluations, a failing one a median 63 (up to ~140). So each start first
# runs trf with at most IK_QUICK_EVALUATIONS: a start that succeeds within them is exactly
# the uncapped run (trf stops at convergence before the cap); a capped start that ended
# within IK_NEAR_M and IK_NEAR_RAD of the target (still converging) is run again uncapped
# from the same start. Seeds 0-2, default and thesis-like: the same data set, byte for
# byte, as the uncapped search (a cap of 25 is not: some starts converge late from afar).
IK_STARTS = 4
IK_QUICK_EVALUATIONS = 30
IK_NEAR_M = 1e-2  # [m]
IK_NEAR_RAD = 0.1  # [rad]


def _check_budget(rejected: Counter, needed: int, phase: str, accepted: int) -> None:
    """Give up when the world rejects nearly every pose: past the budget, or at the first
    :data:`NONE_ACCEPTED_LIMIT` candidates with none accepted (a workspace out of reach took
    3-4 minutes of inverse kinematics to fail: audit I)."""
    total = sum(rejected.values())
    if total > MAX_REJECTIONS_PER_POSE * needed + 100 or (accepted == 0 and total >= NONE_ACCEPTED_LIMIT):
        hint = ""
        if rejected.get("inverse kinematics", 0) > total / 2:
            hint = (": its targets are out of the robot's reach; check world.toml's [experiment] workspace "
                    "(radius_m, height_m, sector_deg; or cube_center_m, cube_size_m) against the robot")
        raise ExperimentError(
            f"{phase}: gave up after {total} rejected candidate poses ({accepted} accepted; "
            f"{', '.join(f'{k}: {v}' for k, v in sorted(rejected.items()))}); the world rejects nearly every pose"
            + hint
        )


def reach_bound_m(robot: Robot) -> float:
    """An upper bound on the distance of tool 0's point from the base origin [m], nominal model.

    Each link moves the origin by d along z_{i-1} and a along x_i (orthogonal: sqrt(d^2 + a^2)),
    a prismatic joint by |q + d| at most at one of its limits, an extended last link by |b| more,
    and the tool by its offset; the triangle inequality sums them. Compliance only turns joints.
    """
    total = float(np.linalg.norm(robot.tools[0].T_flange_tool[:3, 3]))
    for joint in robot.joints:
        d = joint.d if joint.kind == "revolute" else max(abs(lim + joint.d) for lim in joint.limits)
        total += float(np.hypot(d, joint.a)) + abs(joint.b or 0.0)
    return total


def _check_reach(distance_m: float, robot: Robot, workspace: str) -> None:
    """Refuse a workspace whose nearest point lies beyond every pose's reach: each of its
    candidates would fail inverse kinematics (audit I's height_m = [5, 6] took 100 failures)."""
    bound = reach_bound_m(robot)
    if distance_m > bound:
        raise ExperimentError(
            f"world.toml [experiment]: the workspace ({workspace}) is at least {distance_m:.3f} m from the robot's "
            f"base, out of the reach of its tool {robot.tools[0].name!r} (at most {bound:.3f} m on the nominal "
            "model); check the workspace keys against the robot"
        )


def _sector_distance_m(settings: TrackerSectorExperiment) -> float:
    """Distance from the base origin to the nearest point of the tracker sector's cylinder shell [m]."""
    lo, hi = settings.height_m
    return float(np.hypot(settings.radius_m[0], 0.0 if lo <= 0.0 <= hi else min(abs(lo), abs(hi))))


def _progress(total: int, desc: str):
    return progress(total, desc, "pose")


def reach(robot: Robot, beta_kin: np.ndarray, target: np.ndarray, axis: np.ndarray, rng: np.random.Generator):
    """Joint values putting tool 0 at ``target`` with its z axis along ``axis``, on the nominal model.

    The same search as ``solve_ik(..., n_starts=IK_STARTS, rng=rng)`` (the same random
    starts, drawn from ``rng`` in the same order; the first start that succeeds is kept),
    so a valid pose is what it was: success at 1e-9 m and 1e-9 rad within the joint
    limits. Only a start that fails is cut short (see ``IK_QUICK_EVALUATIONS``).

    Returns:
        The :class:`calib.ik.IKResult` (``success`` says whether the target is reached).
    """
    lo, hi = robot.joint_limits[:, 0], robot.joint_limits[:, 1]
    best = None
    for _ in range(IK_STARTS):
        x0 = rng.uniform(lo, hi)
        ik = solve_ik(robot, beta_kin, target, target_z=axis, tool=0, q0=x0, n_starts=1,
                      max_nfev=IK_QUICK_EVALUATIONS)
        if not ik.success and ik.position_error_m <= IK_NEAR_M and ik.angle_error_rad <= IK_NEAR_RAD:
            ik = solve_ik(robot, beta_kin, target, target_z=axis, tool=0, q0=x0, n_starts=1)
        if ik.success:
            return ik
        if best is None or ik.position_error_m < best.position_error_m:
            best = ik
    return best


def _random_q(robot: Robot, rng: np.random.Generator, shrink: float = 1.0) -> np.ndarray:
    lo, hi = robot.joint_limits.T
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * shrink
    return rng.uniform(mid - half, mid + half)


def ar607_experiment(
    robot: Robot,
    sim: Simulator,
    rng: np.random.Generator,
    settings: TrackerSectorExperiment,
    poses: Poses | None = None,
) -> Experiment:
    """The chapter 6 experiment (6.1); with ``poses``, those are the calibration poses
    (each at each payload), instead of random configurations facing the tracker."""
    payloads = sim.world.payload_weights_n
    n_tools = len(robot.tools)
    layout = ParameterLayout.for_robot(robot)
    beta_nom = layout.nominal(robot)[layout.kinematic]
    rejected: dict[str, Counter[str]] = {"registration": Counter(), "calibration": Counter(), "validation": Counter()}
    _check_reach(_sector_distance_m(settings), robot,
                 f"radius_m = {list(settings.radius_m)}, height_m = {list(settings.height_m)}")
    # 1. Registration: jog to random poses until 8 are seen; register with nominal DH, C = 0.
    reg = Dataset()
    with _progress(settings.n_registration, "registration") as bar:
        while len(reg.q) < settings.n_registration:
            _check_budget(rejected["registration"], settings.n_registration, "registration", len(reg.q))
            q = _random_q(robot, rng, 0.6)
            meas = sim.measure(q, 0, 0.0)
            if meas.reading.rejected:
                rejected["registration"][meas.reading.rejected] += 1
                continue
            reg.add(meas, 0, 0.0, len(reg.q))
            bar.update()
    reg_data = reg.measurements("registration.csv")
    nominal_points = tool_poses(robot, beta_nom, reg_data.q, None, reg_data.tool).p
    T_est = register(reg_data.p, nominal_points, sigma_p=robot.measurement.sigma_p).T_cmm_base
    tracker_in_base = np.linalg.inv(T_est)[:3, 3]

    def phase(name: str, n_configs: int) -> Dataset:
        ds = Dataset()
        with _progress(n_configs * n_tools * len(payloads), name) as bar:
            while len(set(ds.config)) < n_configs:
                _check_budget(rejected[name], n_configs, name, len(set(ds.config)))
                target = _workspace_point(rng, settings, tracker_in_base)
                axis = tracker_in_base - target
                axis /= np.linalg.norm(axis)
                ik = reach(robot, beta_nom, target, axis, rng)
                if not ik.success:
                    rejected[name]["inverse kinematics"] += 1
                    continue
                rows, reason = [], ""
                for t in range(n_tools):
                    for w in payloads:
                        meas = sim.measure(ik.q, t, w)
                        if meas.reading.rejected:
                            reason = meas.reading.rejected
                            break
                        rows.append((meas, t, w))
                    if reason:
                        break
                if reason:
                    rejected[name][reason] += 1
                    continue
                config = len(set(ds.config))
                for meas, t, w in rows:
                    ds.add(meas, t, w, config)
                bar.update(len(rows))
        return ds

    if poses is None:
        cal = phase("calibration", settings.n_calibration_configs)
    else:
        cal = measure_poses(sim, *poses.at_payloads(payloads), rejected["calibration"])
    val = phase("validation", settings.n_validation_configs)
    return _experiment(cal, val, reg, rejected, T_est)


def _workspace_point(
    rng: np.random.Generator, settings: TrackerSectorExperiment, tracker_in_base: np.ndarray
) -> np.ndarray:
    """A point in the cylindrical workspace sector that faces the tracker (base frame)."""
    r = rng.uniform(*settings.radius_m)
    heading = np.arctan2(tracker_in_base[1], tracker_in_base[0])
    phi = heading + rng.uniform(-1, 1) * np.radians(settings.sector_deg) / 2
    return np.array([r * np.cos(phi), r * np.sin(phi), rng.uniform(*settings.height_m)])


def cube_settings(world: World) -> CubeExperiment:
    """The world's cube experiment (7.1.3).

    Raises:
        ExperimentError: the world's [experiment] is not a cube experiment.
    """
    if not isinstance(world.experiment, CubeExperiment):
        raise ExperimentError("world.toml [experiment]: this study needs a cube experiment (the IRISS cell)")
    return world.experiment


def cube_constraints(path: str | Path, robot: Robot, settings: CubeExperiment):
    """A scene's design constraints (``design.toml``, ``design-partial.toml``) with the cube and the
    tool angle of its world's ``[experiment]``: the rules the random and validation points obey.

    The design files carry copies of them for ``fkcal design``; a world.toml edited to another
    ``phi_th_deg`` or cube changed the random points only, and the optimal ones were designed, and
    measured, under the old rules (the bench audit: 14 of 20 optimal points below a 70 deg limit).
    Where the world's values are the copies', the constraints are returned unchanged.

    Args:
        path: The design file.
        robot: The robot it constrains.
        settings: The world's cube experiment.

    Returns:
        The constraints (:class:`calib.design.Constraints`).
    """
    from dataclasses import replace

    from calib.design import load_constraints
    from calib.design.constraints import ToolAngle, Workspace

    con = load_constraints(path, robot)
    c, half = np.array(settings.cube_center_m, dtype=float), settings.cube_size_m / 2
    box = Workspace("cmm", tuple((c - half).tolist()), tuple((c + half).tolist()))
    ws = con.workspace
    if ws is None or ws.frame != "cmm" or not (np.allclose(ws.min, box.min, rtol=0, atol=1e-12)
                                                 and np.allclose(ws.max, box.max, rtol=0, atol=1e-12)):
        con = replace(con, workspace=box)
    angle = con.tool_angle
    if angle is None:
        con = replace(con, tool_angle=ToolAngle((0.0, 0.0, 1.0), float(settings.phi_th_deg)))
    elif angle.min_deg != settings.phi_th_deg:
        con = replace(con, tool_angle=replace(angle, min_deg=float(settings.phi_th_deg)))
    return con


class CubeCell:
    """The IRISS cell of 7.1.3, step by step: registration, random points in the cube,
    and measurement of given poses (designed ones), all in one simulated world.

    Args:
        robot: Nominal robot (what the user knows: poses are planned with it).
        sim: The true world.
        rng: Candidate draws (and, through ``sim``, the measurement noise).
        settings: The cube experiment.
    """

    def __init__(self, robot: Robot, sim: Simulator, rng: np.random.Generator, settings: CubeExperiment):
        self.robot, self.sim, self.rng, self.settings = robot, sim, rng, settings
        layout = ParameterLayout.for_robot(robot)
        self.beta_nom = layout.nominal(robot)[layout.kinematic]
        self.rejected: dict[str, Counter[str]] = {}
        self.center = np.array(settings.cube_center_m)
        self.T_est: np.ndarray | None = None

    def _counter(self, name: str) -> Counter[str]:
        return self.rejected.setdefault(name, Counter())

    def register(self) -> Dataset:
        """The operator jogs the tool into view; 8 readings, registered with nominal DH."""
        robot, sim, rng, settings = self.robot, self.sim, self.rng, self.settings
        rejected = self._counter("registration")
        view = np.array(settings.view_half_m)
        reg = Dataset()
        # The cube's nearest point to the base origin (T_cmm_base's translation in {m}): the world's
        # own, as the jog below, since the estimate comes after it.
        gap = np.maximum(np.abs(sim.world.T_cmm_base[:3, 3] - self.center) - settings.cube_size_m / 2, 0.0)
        _check_reach(float(np.linalg.norm(gap)), robot, f"cube_center_m = {list(settings.cube_center_m)}, "
                     f"cube_size_m = {settings.cube_size_m}")
        q_view = _jog_into_view(robot, sim, self.center)
        with _progress(settings.n_registration, "registration") as bar:
            while len(reg.q) < settings.n_registration:
                _check_budget(rejected, settings.n_registration, "registration", len(reg.q))
                q = q_view + rng.normal(0.0, settings.jog_sigma, robot.n_joints)
                if np.any(q < robot.joint_limits[:, 0]) or np.any(q > robot.joint_limits[:, 1]):
                    rejected["outside the joint limits"] += 1  # no robot jogs there (seed 2: q4 = -4.19 rad)
                    continue
                meas = sim.measure(q, 0)
                if meas.reading.rejected:
                    rejected[meas.reading.rejected] += 1
                    continue
                if np.any(np.abs(meas.reading.p - self.center) > view):
                    rejected["outside the field of view"] += 1
                    continue
                reg.add(meas, 0, 0.0, len(reg.q))
                bar.update()
        reg_data = reg.measurements("registration.csv")
        nominal = tool_poses(robot, self.beta_nom, reg_data.q, None, reg_data.tool)
        m = robot.measurement
        self.T_est = register(reg_data.p, nominal.p, reg_data.directions, nominal.R[:, None, :, 2], m.sigma_p,
                              m.sigma_z).T_cmm_base
        return reg

    def random_points(self, name: str, n: int) -> Dataset:
        """``n`` measured points: tip uniform in the cube, phi >= phi_th (7.5), by IK at nominal."""
        if self.T_est is None:
            raise ExperimentError("register before measuring: the cube is in the device frame")
        robot, rng, settings = self.robot, self.rng, self.settings
        T_est, T_base_cmm_est = self.T_est, np.linalg.inv(self.T_est)
        half = settings.cube_size_m / 2
        cos_th = np.cos(np.radians(settings.phi_th_deg))
        rejected = self._counter(name)
        ds = Dataset()
        with _progress(n, name) as bar:
            while len(ds.q) < n:
                _check_budget(rejected, n, name, len(ds.q))
                tip_m = self.center + rng.uniform(-half, half, 3)
                tip_b = T_base_cmm_est[:3, :3] @ tip_m + T_base_cmm_est[:3, 3]
                q0 = _random_q(robot, rng)
                ik = solve_ik(robot, self.beta_nom, tip_b, tool=0, q0=q0, n_starts=4, rng=rng,
                              method="lm-first")
                if not ik.success:
                    rejected["inverse kinematics"] += 1
                    continue
                z_model = T_est[:3, :3] @ tool_poses(robot, self.beta_nom, ik.q[None], None,
                                                     np.zeros(1, int)).R[0, :, 2]
                if z_model[2] > cos_th:  # (7.5): the tool axis too close to the lens axis
                    rejected["tool axis angle below phi_th"] += 1
                    continue
                meas = self.sim.measure(ik.q, 0)
                if meas.reading.rejected:
                    rejected[meas.reading.rejected] += 1
                    continue
                ds.add(meas, 0, 0.0, len(ds.q), truth=self.sim.site_pose_in_cmm(0))
                bar.update()
        return ds

    def measure_poses(self, name: str, q: np.ndarray, tool: np.ndarray, payload_n: np.ndarray | None = None) -> Dataset:
        """Measure given poses (a design); a pose the device cannot see is dropped and counted."""
        return measure_poses(self.sim, q, tool, payload_n, self._counter(name))


def measure_poses(
    sim: Simulator, q: np.ndarray, tool: np.ndarray, payload_n: np.ndarray | None, rejected: Counter[str]
) -> Dataset:
    """Measure the poses (q, tool, payload) in the true world, in order.

    Args:
        sim: The simulated world.
        q: Encoder values, shape (N, h).
        tool: Tool index per pose, shape (N,).
        payload_n: Payload per pose [N], shape (N,), or None for none.
        rejected: Counts of the reasons poses could not be measured (updated).

    Returns:
        The measured poses (config = the pose's row in the input), with their true tool poses.
    """
    ds = Dataset()
    payload = np.zeros(len(q)) if payload_n is None else np.asarray(payload_n, dtype=float)
    for k, (qk, tk, wk) in enumerate(zip(np.asarray(q, dtype=float), tool, payload, strict=True)):
        meas = sim.measure(qk, int(tk), float(wk))
        if meas.reading.rejected:
            rejected[meas.reading.rejected] += 1
            continue
        ds.add(meas, int(tk), float(wk), k, truth=sim.site_pose_in_cmm(int(tk)))
    return ds


def iriss_experiment(
    robot: Robot, sim: Simulator, rng: np.random.Generator, settings: CubeExperiment, poses: Poses | None = None
) -> Experiment:
    """The chapter 7 experiment (7.1.3) with a PZ device; with ``poses``, those are the
    calibration poses instead of random points in the cube."""
    cell = CubeCell(robot, sim, rng, settings)
    reg = cell.register()
    if poses is None:
        cal = cell.random_points("calibration", settings.n_calibration)
    else:
        cal = cell.measure_poses("calibration", *poses.at_payloads(sim.world.payload_weights_n))
    val = cell.random_points("validation", settings.n_validation)
    rejected = {k: cell.rejected.get(k, Counter()) for k in ("registration", "calibration", "validation")}
    assert cell.T_est is not None
    return _experiment(cal, val, reg, rejected, cell.T_est)


def _jog_into_view(robot: Robot, sim: Simulator, center_m: np.ndarray) -> np.ndarray:
    """A configuration with the true tool tip at the view centre: what an operator finds
    by jogging while watching the device (the only use of the truth in pose planning)."""
    T_base_cmm = np.linalg.inv(sim.world.T_cmm_base)
    target = T_base_cmm[:3, :3] @ center_m + T_base_cmm[:3, 3]
    beta_kin = sim.beta_true[ParameterLayout.for_robot(robot).kinematic]
    ik = solve_ik(robot, beta_kin, target, tool=0, n_starts=16, rng=np.random.default_rng(0))
    if not ik.success:  # was kept: every reading then failed as a "collision" or off the view
        raise ExperimentError(
            f"world.toml [experiment]: the cube centre cube_center_m = {center_m.tolist()} is out of the reach of "
            f"tool {robot.tools[0].name!r} ({ik.position_error_m:.3g} m off after 16 starts); move the cube"
        )
    return ik.q


def run_experiment(
    scene: str,
    robot: Robot,
    world: World,
    rng: np.random.Generator,
    settings: ExperimentSettings | dict,
    poses: Poses | None = None,
) -> tuple[Simulator, Experiment]:
    """Build the simulator and run the scene's experiment; returns (Simulator, Experiment).

    Args:
        scene: "ar607" (tracker sector, 6.1) or "iriss" (cube, 7.1.3).
        settings: Typed settings, or an ``[experiment]`` table to parse.
        poses: Calibration poses to measure instead of the experiment's own (a design).

    Raises:
        ExperimentError: settings that do not fit the scene's experiment, or a world that
            rejects nearly every candidate pose.
    """
    if isinstance(settings, dict):
        settings = parse_experiment(settings, robot.n_joints)
    sim = Simulator(robot, world, rng)
    if scene == "ar607" and isinstance(settings, TrackerSectorExperiment):
        return sim, ar607_experiment(robot, sim, rng, settings, poses)
    if scene == "iriss" and isinstance(settings, CubeExperiment):
        return sim, iriss_experiment(robot, sim, rng, settings, poses)
    raise ExperimentError(f"scene {scene} cannot run a {type(settings).__name__}")
