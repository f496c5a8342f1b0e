"""The MuJoCo simulation bench (``sim/``, ``scenes/``).

The bench's rule: measurements come from MuJoCo, never from calib's forward
kinematics. The two are independent implementations of the same geometry, so the
first tests compare them; the rest check the physics MuJoCo is asked to do (static
deflection of the joint springs, gravity torques), the devices (acceptance angle, line
of sight, noise statistics), the ``fkcal simulate`` outputs (determinism, atomic writes,
errors) and the committed ``scenes/<scene>/scene.xml``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import tomllib
import warnings
from pathlib import Path

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import sim.world.build
from calib.errors import CalibError, RobotFileError
from calib.ik import solve_ik
from calib.kinematics import tool_poses
from calib.parameters import ParameterLayout
from calib.robot import Tool, load_robot, transform_from_xyz_rpy
from fkcal.cli import main
from sim.studies.simulate import SCENES_DIR, SimulateOptions, load_scene, scene_xml, simulate
from sim.world import Simulator, Unmodeled, WorldFileError, load_world
from sim.world.build import DEVICE_GROUP, ROBOT_GROUP, SceneModel, build_spec
from sim.world.simulator import site_view
from sim.world.statics import equilibrium, set_payload

SCENES = ("ar607", "iriss")
OUTPUTS = ("robot.toml", "calibration.csv", "validation.csv", "registration.csv", "truth.json", "scene.xml",
           "manifest.json")


# ---------------------------------------------------------------------------- helpers


def _scene(name: str):
    return load_scene(SimulateOptions(scene=name))


def _ideal_world(robot, world):
    """No deviations, no springs, no unmodeled errors: the nominal robot."""
    h = robot.n_joints
    return dataclasses.replace(world, deviations={}, compliance=np.zeros(h), unmodeled=Unmodeled.none(h))


def _random_q(robot, rng, n):
    lo, hi = robot.joint_limits.T
    return rng.uniform(lo, hi, size=(n, robot.n_joints))


def _rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    return float(Rotation.from_matrix(Ra.T @ Rb).magnitude())


def _calib_pose_in_cmm(robot, beta_kin, T_cmm_base, q, tool):
    poses = tool_poses(robot, beta_kin, q[None], None, np.array([tool]))
    return T_cmm_base[:3, :3] @ poses.p[0] + T_cmm_base[:3, 3], T_cmm_base[:3, :3] @ poses.R[0]


def _potential(model: mujoco.MjModel, data: mujoco.MjData, qpos: np.ndarray) -> float:
    """V = -sum_b m_b g . x_com,b, from MuJoCo's body centres of mass."""
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    return float(-np.sum(model.body_mass * (data.xipos @ model.opt.gravity)))


def _facing_pose(robot, sim: Simulator, away: bool = False) -> np.ndarray:
    """A configuration with SMR 0 in front of the tracker, its opening towards the
    tracker, or (away) pointing at the floor, nearly square to the beam. Calib's IK
    only plans the pose; the tests check the geometry in MuJoCo."""
    tracker = np.linalg.inv(sim.world.T_cmm_base)[:3, 3]
    heading = math.atan2(tracker[1], tracker[0])
    target = np.array([0.5 * math.cos(heading), 0.5 * math.sin(heading), 0.4])
    axis = tracker - target
    axis = np.array([0.0, 0.0, -1.0]) if away else axis / np.linalg.norm(axis)
    ik = solve_ik(robot, sim.beta_true[ParameterLayout.for_robot(robot).kinematic], target, target_z=axis, tool=0,
                  n_starts=8, rng=0)
    assert ik.success
    return ik.q


def _opening_cosine(sim: Simulator, tool: int) -> float:
    """cos of the angle between SMR opening (site z) and the direction to the tracker."""
    site = sim.scene.site_ids[tool]
    p = sim.data.site_xpos[site]
    tracker = np.linalg.inv(sim.T_cmm_world)[:3, 3]
    beam = (tracker - p) / np.linalg.norm(tracker - p)
    return float(sim.data.site_xmat[site].reshape(3, 3)[:, 2] @ beam)


# ---------------------------------------------- 1. MuJoCo against calib's kinematics

# Both sides compose <= 8 rigid transforms of sub-metre size in double precision: the
# round-off is ~1e-15 m / rad (observed ~2e-15). 1e-9 leaves six orders of margin yet is
# far below the smallest true deviation (6e-5 m, 1.7e-4 rad) or SMR mount error
# (2e-5 m), so any modelling difference between the two implementations fails.
KIN_TOL_M = 1e-9
KIN_TOL_RAD = 1e-9


@pytest.mark.parametrize("scene", SCENES)
def test_mujoco_matches_calib_kinematics_nominal_world(scene):
    robot, world = _scene(scene)
    # The scenes' tools are unrotated; a tilted extra tool checks the site orientation.
    tilted = Tool("tilted", transform_from_xyz_rpy([0.02, -0.03, 0.05], [0.4, -0.7, 1.1]))
    robot = dataclasses.replace(robot, tools=robot.tools + (tilted,))
    sim = Simulator(robot, _ideal_world(robot, world), np.random.default_rng(0))
    beta_kin = sim.beta_true[ParameterLayout.for_robot(robot).kinematic]
    rng = np.random.default_rng(11)
    for q in _random_q(robot, rng, 50):
        q_link, _ = sim.pose(q)
        np.testing.assert_array_equal(q_link, q)  # rigid: no deflection, no transmission error
        for t in range(len(robot.tools)):
            p_mj, R_mj = sim.site_pose_in_cmm(t)
            p_cal, R_cal = _calib_pose_in_cmm(robot, beta_kin, world.T_cmm_base, q, t)
            assert np.linalg.norm(p_mj - p_cal) < KIN_TOL_M
            assert _rotation_angle(R_mj, R_cal) < KIN_TOL_RAD


@pytest.mark.parametrize("scene", SCENES)
def test_mujoco_matches_calib_kinematics_true_deviations(scene):
    """Table deviations, true SMR mounts and transmission errors; springs off."""
    robot, world = _scene(scene)
    h = robot.n_joints
    world = dataclasses.replace(world, compliance=np.zeros(h))
    sim = Simulator(robot, world, np.random.default_rng(5))
    true_robot = dataclasses.replace(
        robot, tools=tuple(Tool(t.name, sim.T_flange_tools[k]) for k, t in enumerate(robot.tools)))
    beta_kin = sim.beta_true[ParameterLayout.for_robot(robot).kinematic]
    kinematic = ParameterLayout.for_robot(robot).kinematic
    beta_nom = dataclasses.replace(world, deviations={}).true_parameters(robot)[kinematic]
    assert np.any(beta_kin != beta_nom)
    un = world.unmodeled
    rng = np.random.default_rng(12)
    nominal_gap = 0.0
    for q in _random_q(robot, rng, 50):
        q_link, _ = sim.pose(q)
        q_true = q + un.transmission_amplitude * np.sin(un.transmission_harmonic * q)
        np.testing.assert_allclose(q_link, q_true, rtol=0, atol=1e-15)
        for t in range(len(robot.tools)):
            p_mj, R_mj = sim.site_pose_in_cmm(t)
            p_cal, R_cal = _calib_pose_in_cmm(true_robot, beta_kin, world.T_cmm_base, q_true, t)
            assert np.linalg.norm(p_mj - p_cal) < KIN_TOL_M
            assert _rotation_angle(R_mj, R_cal) < KIN_TOL_RAD
            p_nom, _ = _calib_pose_in_cmm(robot, beta_nom, world.T_cmm_base, q, t)
            nominal_gap = max(nominal_gap, np.linalg.norm(p_mj - p_nom))
    # The comparison is sensitive: the nominal model is off by the deviations' effect.
    assert nominal_gap > 1e-4


# ------------------------------------------------------------- 2. static deflection

# The fixed point stops when a step is below statics.TOLERANCE = 1e-12 rad; the
# remaining error of q - q_ref - C tau is C times the change of gravity torque over that
# last step, C * (gravity stiffness ~ 100 N m/rad) * 1e-12 << 1e-12 rad.
DEFLECTION_TOL_RAD = 1e-12


def test_static_deflection_is_compliance_times_torque():
    robot, world = _scene("ar607")
    sim = Simulator(robot, world, np.random.default_rng(1))
    scene, data = sim.scene, sim.data
    C = world.compliance
    assert np.all(C > 0)
    np.testing.assert_allclose(scene.model.jnt_stiffness[scene.joint_ids], 1.0 / C, rtol=1e-12)
    rng = np.random.default_rng(21)
    largest = np.zeros(robot.n_joints)
    for q in _random_q(robot, rng, 10):
        for w in world.payload_weights_n:
            set_payload(scene, w, sim.gravity)
            q_ref = q + sim.transmission_error(q)
            eq = equilibrium(scene, data, q_ref)
            deflection = eq.q_link - q_ref
            np.testing.assert_allclose(deflection, C * eq.tau, rtol=0, atol=DEFLECTION_TOL_RAD)
            # tau is MuJoCo's -qfrc_bias at the returned state ...
            np.testing.assert_array_equal(data.qpos[scene.qpos_adr], eq.q_link)
            np.testing.assert_array_equal(eq.tau, -data.qfrc_bias[scene.dof_adr])
            # ... and MuJoCo's own spring force balances it (force = k * angle tolerance).
            np.testing.assert_allclose(data.qfrc_passive[scene.dof_adr], -eq.tau, rtol=0,
                                       atol=DEFLECTION_TOL_RAD / C.min())
            largest = np.maximum(largest, np.abs(deflection))
    # The deflections are real: joints 2..6 sag by more than the 1e-5 rad-class errors.
    assert np.all(largest[1:] > 1e-5)


def test_payload_mass_follows_weight():
    robot, world = _scene("ar607")
    sim = Simulator(robot, world, np.random.default_rng(0))
    q = np.zeros(robot.n_joints)
    _, tau0 = sim.pose(q, 0.0)
    _, tau1 = sim.pose(q, 28.0)
    assert sim.scene.model.body_mass[sim.scene.payload_body] == pytest.approx(28.0 / 9.81, rel=1e-12)
    assert np.max(np.abs(tau1 - tau0)) > 1.0
    # Link masses are the world's (not inferred from the capsules).
    bodies = [mujoco.mj_name2id(sim.scene.model, mujoco.mjtObj.mjOBJ_BODY, f"link{i}_link") for i in range(1, 7)]
    np.testing.assert_array_equal(sim.scene.model.body_mass[bodies], [link.mass for link in world.links])


def test_payload_hangs_at_the_world_files_offset_from_the_flange():
    """world.toml [payload] xyz is the payload's centre of mass in the flange frame. The body had
    pos = xyz and an unset inertial position, which MuJoCo compiles to pos again: the mass hung at
    2 xyz (audit O: wrist torques 1.85 N m off a hand computation). The payload's torque on every
    joint is checked against the lever arm computed here from the flange pose and xyz."""
    robot, world = _scene("ar607")
    rigid = dataclasses.replace(world, compliance=np.zeros(robot.n_joints), unmodeled=Unmodeled.none(robot.n_joints))
    sim = Simulator(robot, rigid, np.random.default_rng(0))
    model, data = sim.scene.model, sim.data
    flange = sim.scene.flange_body
    xyz = np.asarray(world.payload_xyz, dtype=float)
    assert np.linalg.norm(xyz) > 0.01
    weight = 28.0
    g = np.asarray(model.opt.gravity) / np.linalg.norm(model.opt.gravity)
    for q in _random_q(robot, np.random.default_rng(5), 4):
        _, tau0 = sim.pose(q, 0.0)
        _, tau1 = sim.pose(q, weight)
        com = data.xpos[flange] + data.xmat[flange].reshape(3, 3) @ xyz  # world frame
        np.testing.assert_allclose(data.xipos[sim.scene.payload_body], com, rtol=0, atol=1e-12)
        expected = np.empty(robot.n_joints)
        for i, jid in enumerate(sim.scene.joint_ids):
            body = model.jnt_bodyid[jid]
            axis = data.xmat[body].reshape(3, 3) @ model.jnt_axis[jid]
            anchor = data.xpos[body] + data.xmat[body].reshape(3, 3) @ model.jnt_pos[jid]
            # tau = -qfrc_bias: the load's torque about the joint axis, (r x F) . axis with F = weight g
            # less the 1e-6 kg the payload body keeps at 0 N (statics.set_payload)
            expected[i] = np.cross(com - anchor, (weight - 1e-6 * np.linalg.norm(model.opt.gravity)) * g) @ axis
        np.testing.assert_allclose(tau1 - tau0, expected, rtol=0, atol=1e-6)


# -------------------------------------------------------- 3. torques are gravity's

# Central differences with step 1e-5 rad: truncation ~ h^2/6 * |V'''| ~ 1e-9 N m,
# round-off ~ 1e-16 * |V| / h ~ 1e-9 N m for |V| ~ 100 J; 1e-6 relative (plus 1e-6 N m
# for near-zero torques) is three orders above both and far below any sign or lever error.
FD_STEP = 1e-5


@pytest.mark.parametrize("scene", SCENES)
def test_torque_is_minus_gradient_of_potential(scene):
    robot, world = _scene(scene)
    rigid = dataclasses.replace(world, compliance=np.zeros(robot.n_joints), unmodeled=Unmodeled.none(robot.n_joints))
    sim = Simulator(robot, rigid, np.random.default_rng(0))
    model = sim.scene.model
    scratch = mujoco.MjData(model)
    rng = np.random.default_rng(31)
    for q in _random_q(robot, rng, 8):
        for w in world.payload_weights_n:
            q_link, tau = sim.pose(q, w)
            np.testing.assert_array_equal(q_link, q)
            qpos = sim.data.qpos.copy()
            grad = np.empty(robot.n_joints)
            for i, adr in enumerate(sim.scene.qpos_adr):
                plus, minus = qpos.copy(), qpos.copy()
                plus[adr] += FD_STEP
                minus[adr] -= FD_STEP
                grad[i] = (_potential(model, scratch, plus) - _potential(model, scratch, minus)) / (2 * FD_STEP)
            np.testing.assert_allclose(tau, -grad, rtol=1e-6, atol=1e-6)


def test_deflection_has_the_sign_of_the_torque_and_lowers_the_potential():
    """Positive C: q_link - q_ref has tau's sign (5.17), and sagging lowers the energy."""
    robot, world = _scene("ar607")
    sim = Simulator(robot, world, np.random.default_rng(2))
    scratch = mujoco.MjData(sim.scene.model)
    rng = np.random.default_rng(41)
    n_checked = 0
    for q in _random_q(robot, rng, 10):
        for w in world.payload_weights_n:
            q_link, tau = sim.pose(q, w)
            q_ref = q + sim.transmission_error(q)
            loaded = np.abs(tau) > 1e-3
            assert np.all(np.sign(q_link - q_ref)[loaded] == np.sign(tau)[loaded])
            n_checked += loaded.sum()
            qpos = sim.data.qpos.copy()
            v_link = _potential(sim.scene.model, scratch, qpos)
            qpos[sim.scene.qpos_adr] = q_ref
            v_ref = _potential(sim.scene.model, scratch, qpos)
            assert v_link < v_ref
    assert n_checked > 100


# --------------------------------------------------------- 4. vertical joint 1


def test_vertical_joint_one_carries_no_gravity_torque():
    robot, world = _scene("ar607")
    sim = Simulator(robot, world, np.random.default_rng(3))
    rng = np.random.default_rng(51)
    taus = []
    for q in _random_q(robot, rng, 30):
        for w in world.payload_weights_n:
            _, tau = sim.pose(q, w)
            # Joint 1 turns about the base z axis, parallel to gravity: the torque is
            # exactly zero in theory, round-off (~1e-14 N m) in double precision.
            assert abs(tau[0]) < 1e-9
            taus.append(tau)
    mean_abs = np.abs(np.array(taus)).mean(axis=0)
    assert np.all(mean_abs[1:] > 0.2)  # every other joint is loaded (joint 6 by the payload)
    assert mean_abs[1:].mean() > 3.0  # several N m on average
    assert mean_abs[1] > 10.0  # the shoulder carries the arm


# --------------------------------------------------------- 5. the laser tracker


@pytest.fixture(scope="module")
def ar607():
    robot, world = _scene("ar607")
    return robot, world


def test_tracker_rejects_an_smr_facing_away(ar607):
    robot, world = ar607
    sim = Simulator(robot, world, np.random.default_rng(4))
    q_toward = _facing_pose(robot, sim)
    meas = sim.measure(q_toward, 0)
    assert _opening_cosine(sim, 0) > math.cos(math.radians(5))
    assert meas.reading.rejected == "" and meas.reading.p is not None
    q_away = _facing_pose(robot, sim, away=True)
    meas = sim.measure(q_away, 0)
    assert _opening_cosine(sim, 0) < math.cos(world.device.acceptance_rad)
    assert meas.reading.rejected == "acceptance angle"
    assert meas.reading.p is None and meas.reading.z is None


def test_tracker_acceptance_is_a_half_angle_about_the_site_z_axis(ar607):
    robot, world = ar607
    sim = Simulator(robot, world, np.random.default_rng(4))
    rng = np.random.default_rng(61)
    n_tested = 0
    for q in _random_q(robot, rng, 40):
        sim.pose(q)
        for t in range(len(robot.tools)):
            angle = math.acos(np.clip(_opening_cosine(sim, t), -1, 1))
            if not 0.05 < angle < math.pi - 0.05:
                continue
            wide = dataclasses.replace(world.device, acceptance_rad=angle + 0.01)
            narrow = dataclasses.replace(world.device, acceptance_rad=angle - 0.01)
            r_narrow = narrow.reading(sim.view(t), np.random.default_rng(0))
            r_wide = wide.reading(sim.view(t), np.random.default_rng(0))
            assert r_narrow.rejected == "acceptance angle"
            assert r_wide.rejected in ("", "line of sight")
            n_tested += 1
    assert n_tested > 50


def _scene_with_box(monkeypatch, center_world: np.ndarray, group: int) -> None:
    """Make sim.world.build.compile_scene add a 0.2 m box at center_world in the given group."""
    def patched(*args, **kwargs):
        spec = build_spec(*args, **kwargs)  # the unpatched function, imported above
        spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.1, 0.1, 0.1], pos=center_world.tolist(),
                                group=group, contype=0, conaffinity=0)
        return spec

    monkeypatch.setattr(sim.world.build, "build_spec", patched)


def test_tracker_line_of_sight(ar607, monkeypatch):
    robot, world = ar607
    clear = Simulator(robot, world, np.random.default_rng(7))
    q = _facing_pose(robot, clear)
    assert clear.measure(q, 0).reading.rejected == ""
    smr = clear.data.site_xpos[clear.scene.site_ids[0]].copy()
    tracker = np.linalg.inv(world.T_cmm_base)[:3, 3]
    middle = (smr + tracker) / 2
    # A box of the robot's group between SMR and tracker blocks the beam ...
    _scene_with_box(monkeypatch, middle, ROBOT_GROUP)
    blocked = Simulator(robot, world, np.random.default_rng(7))
    assert blocked.scene.model.ngeom == clear.scene.model.ngeom + 1
    meas = blocked.measure(q, 0)
    assert meas.reading.rejected == "line of sight" and meas.reading.p is None
    # ... also when built by hand like compile_scene, reading the device directly ...
    spec = build_spec(robot, world, clear.beta_true, clear.T_flange_tools)
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.1, 0.1, 0.1], pos=middle.tolist(),
                            group=ROBOT_GROUP, contype=0, conaffinity=0)
    model = spec.compile()
    s = clear.scene
    scene = SceneModel(spec, model, s.joint_ids, s.qpos_adr, s.dof_adr, s.site_ids, s.payload_body, s.device_site,
                       s.flange_body)
    data = mujoco.MjData(model)
    data.qpos[:] = clear.data.qpos
    mujoco.mj_forward(model, data)
    reading = world.device.reading(site_view(scene, data, s.site_ids[0], world.T_cmm_base), np.random.default_rng(0))
    assert reading.rejected == "line of sight"
    # ... while a box of the device's group (like the tracker's own body) does not.
    _scene_with_box(monkeypatch, middle, DEVICE_GROUP)
    assert Simulator(robot, world, np.random.default_rng(7)).measure(q, 0).reading.rejected == ""


@pytest.mark.parametrize("coefficients", [None, (1e-6, 1e-5, 2e-6, 3e-5)], ids=["table", "distance-dominated"])
def test_tracker_noise_statistics(ar607, coefficients):
    """sigma_r = a + b r along the beam, sigma_t = c + d r on each transverse axis.

    2000 readings: the relative standard error of a sample std is 1/sqrt(2n) = 1.6 % for
    the range and 1.1 % for the transverse axes (2n samples); 10 % is over 6 of those.
    The table tracker's sigma is dominated by a and c (b r is 10 % of a at 3.4 m), so a
    second tracker whose b r and d r dominate checks the distance terms.
    """
    robot, world = ar607
    if coefficients is not None:
        a, b, c, d = coefficients
        world = dataclasses.replace(world, device=dataclasses.replace(
            world.device, range_sigma_m=a, range_sigma_per_m=b, transverse_sigma_m=c, transverse_sigma_per_m=d))
    tracker = world.device
    sim = Simulator(robot, world, np.random.default_rng(8))
    q = _facing_pose(robot, sim)
    n = 2000
    errors = []
    for _ in range(n):
        meas = sim.measure(q, 0, 14.0)
        assert meas.reading.rejected == ""
        errors.append(meas.reading.p - sim.site_pose_in_cmm(0)[0])
    errors = np.array(errors)
    p_true = sim.site_pose_in_cmm(0)[0]
    r = np.linalg.norm(p_true)
    u = p_true / r
    along = errors @ u
    across = errors - np.outer(along, u)
    s_r = tracker.range_sigma_m + tracker.range_sigma_per_m * r
    s_t = tracker.transverse_sigma_m + tracker.transverse_sigma_per_m * r
    assert s_t > 2 * s_r  # the two are distinguishable at 10 %
    assert np.std(along) == pytest.approx(s_r, rel=0.1)
    assert math.sqrt(np.mean(np.sum(across**2, axis=1)) / 2) == pytest.approx(s_t, rel=0.1)
    # Unbiased: the mean error is within 5 standard errors of zero.
    assert abs(np.mean(along)) < 5 * s_r / math.sqrt(n)
    assert np.all(np.abs(across.mean(axis=0)) < 5 * s_t / math.sqrt(n))


# --------------------------------------------------------- 6. the ideal PZ device


def test_ideal_pz_noise_statistics():
    """Point noise sigma_p per axis; axis noise sigma_z per transverse direction
    (isotropic noise added to z, then renormalized). Sampling error as for the tracker."""
    robot, world = _scene("iriss")
    device = world.device
    sim = Simulator(robot, world, np.random.default_rng(9))
    q = np.array([0.3, -0.2, 0.012, 0.5])
    sim.pose(q)
    p_true, R_true = sim.site_pose_in_cmm(0)
    z_true = R_true[:, 2]
    n = 2000
    rng = np.random.default_rng(10)
    dp, angles, z_err = [], [], []
    for _ in range(n):
        reading = device.reading(sim.view(0), rng)
        assert abs(np.linalg.norm(reading.z) - 1.0) < 1e-12
        dp.append(reading.p - p_true)
        z_err.append(reading.z - z_true)
        angles.append(math.atan2(np.linalg.norm(np.cross(z_true, reading.z)), z_true @ reading.z))
    dp, angles, z_err = np.array(dp), np.array(angles), np.array(z_err)
    np.testing.assert_allclose(dp.std(axis=0), device.sigma_p, rtol=0.1)
    assert np.all(np.abs(dp.mean(axis=0)) < 5 * device.sigma_p / math.sqrt(n))
    assert math.sqrt(np.mean(angles**2) / 2) == pytest.approx(device.sigma_z, rel=0.1)
    assert np.all(np.abs(z_err.mean(axis=0)) < 5 * device.sigma_z / math.sqrt(n) + device.sigma_z**2)
    # The reading through Simulator.measure is the same device (same stream, same pose).
    a = Simulator(robot, world, np.random.default_rng(99)).measure(q, 0)
    b = Simulator(robot, world, np.random.default_rng(99)).measure(q, 0)
    np.testing.assert_array_equal(a.reading.p, b.reading.p)
    assert np.linalg.norm(a.reading.p - p_true) < 10 * device.sigma_p


# ------------------------------------------------- 7. fkcal simulate: files


# The reduced experiments take ~150 measurements and ~30 IK solves; a broken world that
# rejects every candidate pose would make the experiment loops draw candidates forever.
BUDGET = {"measure": 5000, "solve_ik": 500}


def _simulate(options: SimulateOptions, out: Path, scenes: Path):
    """sim.studies.simulate.simulate, failing instead of hanging past BUDGET."""
    import sim.studies.experiment

    calls = dict.fromkeys(BUDGET, 0)

    def counted(name, function):
        def wrapper(*args, **kwargs):
            calls[name] += 1
            if calls[name] > BUDGET[name]:
                raise AssertionError(f"more than {BUDGET[name]} {name} calls for a reduced experiment")
            return function(*args, **kwargs)
        return wrapper

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Simulator, "measure", counted("measure", Simulator.measure))
        mp.setattr(sim.studies.experiment, "solve_ik", counted("solve_ik", sim.studies.experiment.solve_ik))
        return simulate(options, out, scenes_dir=scenes)


def _reduced_scenes(root: Path) -> Path:
    """Copies of both scenes with small experiment counts."""
    scenes = root / "scenes"
    counts = {"ar607": {"n_calibration_configs": 3, "n_validation_configs": 2},
              "iriss": {"n_calibration": 6, "n_validation": 6}}
    for name, changes in counts.items():
        shutil.copytree(SCENES_DIR / name, scenes / name)
        path = scenes / name / "world.toml"
        text = path.read_text()
        old = tomllib.loads(text)["experiment"]
        for key, value in changes.items():
            line = f"{key} = {old[key]}"
            assert text.count(line) == 1
            text = text.replace(line, f"{key} = {value}")
        assert {k: tomllib.loads(text)["experiment"][k] for k in changes} == changes
        path.write_text(text)
    return scenes


@pytest.fixture(scope="module")
def reduced(tmp_path_factory):
    """Reduced scenes and one reference run per scene (seed 0)."""
    root = tmp_path_factory.mktemp("sim")
    scenes = _reduced_scenes(root)
    runs = {}
    for name in SCENES:
        out = root / f"{name}-seed0-a"
        _simulate(SimulateOptions(scene=name, seed=0), out, scenes)
        runs[name] = out
    return scenes, runs


def _read_all(folder: Path) -> dict[str, bytes]:
    """Every output file; the copied tool mesh (assets/) is checked separately."""
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.mark.parametrize("scene", SCENES)
def test_simulate_is_deterministic(reduced, tmp_path, scene):
    scenes, runs = reduced
    first = _read_all(runs[scene])
    assert sorted(first) == sorted(OUTPUTS)
    _simulate(SimulateOptions(scene=scene, seed=0), tmp_path / "again", scenes)
    again = _read_all(tmp_path / "again")
    assert sorted(again) == sorted(OUTPUTS)
    for name in OUTPUTS:
        assert again[name] == first[name], name
    _, exp = _simulate(SimulateOptions(scene=scene, seed=1), tmp_path / "other", scenes)
    other = _read_all(tmp_path / "other")
    for name in ("calibration.csv", "validation.csv", "registration.csv"):
        assert other[name] != first[name], name
    assert other["robot.toml"] == first["robot.toml"]  # the nominal robot does not depend on the seed
    if scene == "ar607":  # SMR mount errors and torque gains are drawn from the seed
        assert other["truth.json"] != first["truth.json"]
        assert exp.calibration.n_poses == 3 * 3 * 3 and exp.validation.n_poses == 2 * 3 * 3
    else:
        assert exp.calibration.n_poses == 6 and exp.validation.n_poses == 6


def test_simulate_writes_the_set_whole_or_not_at_all(reduced, tmp_path, monkeypatch):
    """A data set is written whole or not at all: never a mix of two runs (a killed or
    failed run leaves the older set complete), never into a non-empty folder unless
    forced, and then replaced as a whole."""
    scenes, runs = reduced
    reference = _read_all(runs["ar607"])
    out = tmp_path / "out"
    _simulate(SimulateOptions(scene="ar607", seed=1), out, scenes)  # an older complete data set
    older = _read_all(out)
    with pytest.raises(CalibError, match=r"not empty; use --force"):
        _simulate(SimulateOptions(scene="ar607", seed=0), out, scenes)
    assert _read_all(out) == older
    real_replace = os.replace
    calls = []

    def failing_replace(src, dst, *args, **kwargs):
        calls.append(Path(dst).name)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        return real_replace(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError) as err:
        simulate(SimulateOptions(scene="ar607", seed=0), out, scenes_dir=scenes, force=True)
    monkeypatch.setattr(os, "replace", real_replace)
    assert err.value.filename.endswith(calls[2])  # names the file, not the temporary one
    assert _read_all(out) == older  # the older set, complete and unmixed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging folder left
    # Into a fresh folder: nothing at all.
    monkeypatch.setattr(os, "replace", failing_replace)
    calls.clear()
    with pytest.raises(OSError):
        _simulate(SimulateOptions(scene="ar607", seed=0), tmp_path / "fresh", scenes)
    monkeypatch.setattr(os, "replace", real_replace)
    assert not (tmp_path / "fresh").exists()
    # Forced: replaced as a whole by the new set.
    simulate(SimulateOptions(scene="ar607", seed=0), out, scenes_dir=scenes, force=True)
    assert _read_all(out) == reference
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


# ------------------------------------------------- 8. bad world and robot files


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(v)


def _is_table_array(v) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _dump_toml(data: dict, prefix: str = "") -> str:
    """Enough TOML for world.toml: values, (nested) tables, arrays of tables."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict) and not _is_table_array(v)]
    for k, v in data.items():
        name = prefix + k
        if isinstance(v, dict):
            lines += ["", f"[{name}]", _dump_toml(v, name + ".")]
        elif _is_table_array(v):
            for item in v:
                lines += ["", f"[[{name}]]", _dump_toml(item, name + ".")]
    return "\n".join(lines) + "\n"


def _unknown_top(d):
    d["colour"] = "orange"


def _no_device(d):
    del d["device"]


def _bad_device_kind(d):
    d["device"]["kind"] = "interferometer"


def _missing_link(d):
    d["link"].pop()


def _negative_mass(d):
    d["link"][2]["mass"] = -1.0


def _canonical_deviation(d):
    d["truth"]["d1"] = 0.001


def _not_a_dh_parameter(d):
    d["truth"]["C2"] = 1e-5


def _prismatic_compliance(d):
    d.setdefault("compliance", {})["C3"] = 1e-5


def _unknown_device_key(d):
    d["device"]["sigma_q"] = 1e-5


def _zero_radius(d):
    d["link"][1]["radius"] = 0.0


def _impossible_inertia(d):
    d["link"][1]["inertia"] = [0.001, 0.001, 0.01]  # A + B < C: no rigid body has it


def _infinite_payload(d):
    d["payload"]["weights_n"] = [0.0, float("inf")]


def _no_gravity(d):
    d["gravity"] = [0.0, 0.0, 0.0]


# The last four once reached MuJoCo (compile error) or the statics (division by zero,
# no convergence) and surfaced as internal errors instead of naming the key.
BAD_WORLDS = [
    ("ar607", _unknown_top, "colour"),
    ("ar607", _no_device, "device"),
    ("ar607", _bad_device_kind, "device.kind"),
    ("ar607", _missing_link, "link"),
    ("ar607", _negative_mass, "link[2]"),
    ("ar607", _canonical_deviation, "truth.d1"),
    ("ar607", _not_a_dh_parameter, "truth.C2"),
    ("iriss", _prismatic_compliance, "compliance.C3"),
    ("iriss", _unknown_device_key, "sigma_q"),
    ("ar607", _zero_radius, "link[1].radius"),
    ("ar607", _impossible_inertia, "link[1].inertia"),
    ("ar607", _infinite_payload, "payload.weights_n"),
    ("iriss", _no_gravity, "gravity"),
]


@pytest.mark.parametrize("scene,breaker,key", BAD_WORLDS, ids=[b.__name__.strip("_") for _, b, _ in BAD_WORLDS])
def test_bad_world_file(tmp_path, scene, breaker, key):
    robot = load_robot(SCENES_DIR / scene / "robot.toml")
    data = tomllib.loads((SCENES_DIR / scene / "world.toml").read_text())
    path = tmp_path / "world.toml"
    shutil.copytree(SCENES_DIR / scene / "assets", tmp_path / "assets")
    path.write_text(_dump_toml(data))
    assert tomllib.loads(path.read_text()) == data  # the writer round-trips the good file
    load_world(path, robot)
    breaker(data)
    path.write_text(_dump_toml(data))
    with pytest.raises(WorldFileError) as err:
        load_world(path, robot)
    assert isinstance(err.value, CalibError)
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: ")
    assert key in message
    if breaker is _negative_mass:
        assert "mass" in message


def test_world_tool_mesh_must_exist(tmp_path):
    robot = load_robot(SCENES_DIR / "iriss" / "robot.toml")
    path = tmp_path / "world.toml"
    path.write_text((SCENES_DIR / "iriss" / "world.toml").read_text())
    with pytest.raises(WorldFileError, match=r"tool_mesh: no file .*assets/ia_tip\.stl$"):
        load_world(path, robot)


def test_world_file_not_toml_or_missing(tmp_path):
    robot = load_robot(SCENES_DIR / "ar607" / "robot.toml")
    path = tmp_path / "world.toml"
    path.write_text("gravity = [0, 0,\n")
    with pytest.raises(WorldFileError, match="world.toml: not valid TOML"):
        load_world(path, robot)
    with pytest.raises(WorldFileError, match="nothere.toml: file not found"):
        load_world(tmp_path / "nothere.toml", robot)


def test_bad_robot_file_in_scene(tmp_path):
    scenes = tmp_path / "scenes"
    shutil.copytree(SCENES_DIR / "iriss", scenes / "iriss")
    path = scenes / "iriss" / "robot.toml"
    text = path.read_text()
    path.write_text(text.replace('kind = "prismatic"', 'kind = "telescopic"', 1))
    with pytest.raises(RobotFileError) as err:
        load_scene(SimulateOptions(scene="iriss"), scenes)
    message = str(err.value)
    assert "\n" not in message and str(path) in message and "joint[2].kind" in message


def test_cli_simulate_rejects_a_device_the_scene_lacks(tmp_path, capsys):
    out = tmp_path / "out"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        code = main(["simulate", "iriss", "--out", str(out), "--cmm", "tracker"])
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.splitlines()
    assert len(lines) == 1 and "--cmm" in lines[0] and "tracker" in lines[0]
    assert captured.out == ""
    assert not out.exists()


def test_cli_simulate_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        main(["simulate", "ar607", "--out", str(tmp_path / "o"), "--cmm", "theodolite"])
    assert err.value.code == 2
    assert len(capsys.readouterr().err.splitlines()) == 1


# ------------------------------------------------- 9. the committed scene.xml


@pytest.mark.parametrize("scene", SCENES)
def test_committed_scene_xml_is_current_and_loads(scene, capfd):
    path = SCENES_DIR / scene / "scene.xml"
    assert path.read_text() == scene_xml(scene), f"{path} is stale: regenerate it with sim.studies.simulate.scene_xml"
    capfd.readouterr()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = mujoco.MjModel.from_xml_path(str(path))
    captured = capfd.readouterr()
    assert captured.out == "" and captured.err == ""
    robot, world = _scene(scene)
    sim = Simulator(robot, world, np.random.default_rng([0, 0]))
    assert (model.nbody, model.njnt, model.nsite) == (sim.scene.model.nbody, sim.scene.model.njnt,
                                                      sim.scene.model.nsite)
    # The XML keeps 6 significant digits (MuJoCo's writer), so the loaded model is the
    # simulated world to within a few micrometres, not to round-off: 2e-5 m bounds it
    # (observed ~5e-6 m on the AR-607) -- a viewer's copy, not the measurement source.
    data = mujoco.MjData(model)
    rng = np.random.default_rng(71)
    for q in _random_q(robot, rng, 10):
        sim.data.qpos[sim.scene.qpos_adr] = q
        mujoco.mj_kinematics(sim.scene.model, sim.data)
        data.qpos[:] = sim.data.qpos
        mujoco.mj_kinematics(model, data)
        assert np.max(np.abs(data.site_xpos - sim.data.site_xpos)) < 2e-5


@pytest.mark.parametrize("scene", SCENES)
def test_the_scene_states_the_robot_files_joint_limits(scene):
    """A slide joint had no range: `fkcal design --gravity scene.xml` refused IRISS' (and any
    bench robot's) prismatic joint, "slide joint 'joint3_joint' has no range" (audit O)."""
    from calib.design.torques import gravity_torques

    robot, _ = _scene(scene)
    model = mujoco.MjModel.from_xml_path(str(SCENES_DIR / scene / "scene.xml"))
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"joint{i}_joint") for i in range(1, robot.n_joints + 1)]
    assert all(model.jnt_limited[ids])
    np.testing.assert_allclose(model.jnt_range[ids], robot.joint_limits, rtol=1e-6)
    gravity_torques(SCENES_DIR / scene / "scene.xml", "world", f"link{robot.n_joints}_link", robot)


def test_experiment_gives_up_instead_of_hanging_and_names_missing_settings(tmp_path):
    """A world that rejects every pose ends with a clear error; so does a missing setting."""
    import dataclasses

    from calib.robot import load_robot
    from sim.studies.experiment import ExperimentError, run_experiment
    from sim.world import load_world

    robot = load_robot("scenes/ar607/robot.toml")
    world = load_world("scenes/ar607/world.toml", robot)
    blind = dataclasses.replace(world, device=dataclasses.replace(world.device, acceptance_rad=0.0))
    settings = dataclasses.replace(world.experiment, n_registration=2)
    with pytest.raises(ExperimentError, match="gave up after .* rejected candidate poses .*acceptance angle"):
        run_experiment("ar607", robot, blind, np.random.default_rng(0), settings)
    settings = {f.name: getattr(world.experiment, f.name) for f in dataclasses.fields(world.experiment)}
    del settings["radius_m"]
    with pytest.raises(ExperimentError, match=r"\[experiment\]: missing key 'radius_m'"):
        run_experiment("ar607", robot, world, np.random.default_rng(0), settings)


def test_the_experiment_gives_up_at_the_first_100_candidates_none_accepted():
    """The early give-up (audit I) for workspaces the reach bound cannot refuse: 100 rejections
    with none accepted stop the phase, naming the workspace keys when IK failed most."""
    from collections import Counter

    from sim.studies.experiment import NONE_ACCEPTED_LIMIT, ExperimentError, _check_budget

    _check_budget(Counter({"inverse kinematics": NONE_ACCEPTED_LIMIT - 1}), 27, "calibration", 0)
    _check_budget(Counter({"inverse kinematics": NONE_ACCEPTED_LIMIT}), 27, "calibration", 1)
    with pytest.raises(ExperimentError, match=r"calibration: gave up after 100 rejected candidate poses \(0 "
                       r"accepted; inverse kinematics: 100\).*\[experiment\] workspace \(radius_m"):
        _check_budget(Counter({"inverse kinematics": NONE_ACCEPTED_LIMIT}), 27, "calibration", 0)


def test_the_jog_into_view_refuses_a_cube_centre_it_cannot_reach():
    """It returned the failed solution, and every registration reading was then rejected
    (as collisions) with no word of the cube."""
    from calib.robot import load_robot
    from sim.studies.experiment import ExperimentError, _jog_into_view
    from sim.world import Simulator, load_world

    robot = load_robot("scenes/iriss/robot.toml")
    sim = Simulator(robot, load_world("scenes/iriss/world.toml", robot), np.random.default_rng(0))
    assert np.all(np.isfinite(_jog_into_view(robot, sim, np.array([0.0, 0.0, 0.008]))))
    with pytest.raises(ExperimentError, match=r"cube_center_m = \[0.0, 0.0, 0.03\] is out of the reach of tool"):
        _jog_into_view(robot, sim, np.array([0.0, 0.0, 0.03]))


def test_the_registration_jog_stays_within_the_joint_limits():
    """q_view + normal(0, jog_sigma) was measured as drawn: with joint 4's 1 rad, seed 2 wrote
    q4 = -4.19 rad against limits of +-pi, and fkcal's own design --registration refused the file
    (audit O). A draw past a limit is now rejected and counted."""
    import dataclasses

    from calib.robot import load_robot
    from sim.studies.experiment import CubeCell
    from sim.world import Simulator, load_world

    robot = load_robot("scenes/iriss/robot.toml")
    world = load_world("scenes/iriss/world.toml", robot)
    wide = dataclasses.replace(world.experiment, jog_sigma=tuple(3.0 * s for s in world.experiment.jog_sigma))
    cell = CubeCell(robot, Simulator(robot, world, np.random.default_rng(0)), np.random.default_rng(0), wide)
    reg = cell.register().measurements("registration.csv")
    lo, hi = robot.joint_limits.T
    assert len(reg.q) == wide.n_registration
    assert np.all(reg.q >= lo) and np.all(reg.q <= hi)
    assert cell.rejected["registration"]["outside the joint limits"] > 0


def test_reach_bound_holds_over_random_poses_and_is_tight_for_a_straight_chain():
    """reach_bound_m >= |p| of tool 0 at any joint values (the triangle inequality over the links),
    with equality for a chain whose links line up (a planar arm stretched out)."""
    from calib.kinematics import tool_poses
    from calib.parameters import ParameterLayout
    from calib.robot import Joint, Robot, Tool, load_robot
    from sim.studies.experiment import reach_bound_m

    rng = np.random.default_rng(0)
    for name in ("ar607", "iriss"):
        robot = load_robot(f"scenes/{name}/robot.toml")
        layout = ParameterLayout.for_robot(robot)
        lo, hi = robot.joint_limits.T
        q = rng.uniform(lo, hi, (5000, robot.n_joints))
        p = tool_poses(robot, layout.nominal(robot)[layout.kinematic], q, None, np.zeros(len(q), int)).p
        assert np.linalg.norm(p, axis=1).max() <= reach_bound_m(robot)
    T = np.eye(4)
    T[0, 3] = 0.1
    planar = Robot("planar", (Joint("revolute", 0.0, 0.0, 0.4, 0.0, (-3.0, 3.0)),
                              Joint("revolute", 0.0, 0.0, 0.3, 0.0, (-3.0, 3.0))),
                   (Tool("tip", T),), load_robot("scenes/ar607/robot.toml").measurement)
    assert reach_bound_m(planar) == pytest.approx(0.8, abs=1e-15)
    layout = ParameterLayout.for_robot(planar)
    p = tool_poses(planar, layout.nominal(planar)[layout.kinematic], np.zeros((1, 2)), None, np.zeros(1, int)).p
    assert np.linalg.norm(p) == pytest.approx(0.8, abs=1e-15)


def test_reach_is_the_four_start_trf_search_with_failing_starts_cut_short():
    """The AR-607 experiment's target search (issue 14) decides, and lands, exactly as
    ``solve_ik(..., n_starts=4, rng=rng)``: the same starts in the same order, the same
    solution bit for bit, and the generator left in the same state; unreachable targets
    are rejected with fewer residual evaluations."""
    from sim.studies.experiment import IK_STARTS, _workspace_point, reach
    from sim.world.settings import TrackerSectorExperiment

    robot = load_robot("scenes/ar607/robot.toml")
    settings = load_world("scenes/ar607/world.toml", robot).experiment
    assert isinstance(settings, TrackerSectorExperiment)
    layout = ParameterLayout.for_robot(robot)
    beta = layout.nominal(robot)[layout.kinematic]
    draw = np.random.default_rng(21)
    tracker = np.array([2.0, 0.3, 0.4])
    targets = [_workspace_point(draw, settings, tracker) for _ in range(24)] + [np.array([1.5, 0.0, 0.3])]
    outcomes = []
    for target in targets:
        axis = (tracker - target) / np.linalg.norm(tracker - target)
        seed = int(draw.integers(1 << 30))
        a, b = np.random.default_rng(seed), np.random.default_rng(seed)
        ref = solve_ik(robot, beta, target, target_z=axis, tool=0, n_starts=IK_STARTS, rng=a)
        got = reach(robot, beta, target, axis, b)
        assert got.success == ref.success
        if ref.success:
            assert np.array_equal(got.q, ref.q)
        assert a.bit_generator.state == b.bit_generator.state
        outcomes.append(ref.success)
    assert 0 < sum(outcomes) < len(outcomes)  # reachable and unreachable targets both seen


@pytest.mark.parametrize("scene", SCENES)
def test_truth_json_lists_parameters_in_the_readme_order(reduced, scene):
    """README: every output uses the parameter names in their order (d1 theta1 a1 alpha1 ... C ... ct_*);
    truth.json and the summaries sorted them alphabetically (C1 ... a1 a2 ...: the report audit)."""
    _, runs = reduced
    params = json.loads((runs[scene] / "truth.json").read_text())["params"]
    robot = load_robot(runs[scene] / "robot.toml")
    assert list(params) == list(ParameterLayout.for_robot(robot).names)
