"""Inverse kinematics on the calibration model (calib.ik)."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest
from conftest import random_configs, random_robot

from calib.errors import CalibError, DataError, ParameterError
from calib.ik import IKResult, ik_residuals, solve_ik, solve_ik_many
from calib.kinematics import tool_poses
from calib.parameters import ParameterLayout, nominal_vector
from calib.robot import Robot, transform_from_xyz_rpy


def _beta_kin(robot: Robot, rng: np.random.Generator) -> np.ndarray:
    """Nominal kinematic parameters with small deviations (a 'calibrated' model)."""
    beta = nominal_vector(robot)[ParameterLayout.for_robot(robot).kinematic]
    return beta + rng.normal(0, 1e-3, beta.shape)


def _fk(robot, beta, q, tool, tau=None):
    poses = tool_poses(robot, beta, np.atleast_2d(q), None if tau is None else np.atleast_2d(tau), np.array([tool]))
    return poses.p[0], poses.R[0]


def _target_kwargs(kind: str, R: np.ndarray) -> dict:
    return {"P": {}, "PZ": {"target_z": R[:, 2]}, "T": {"target_R": R}}[kind]


def _assert_reaches(robot, beta, result, p_t, R_t, kind, tool, tau=None):
    """Independent check of the solution's FK against the target."""
    lo, hi = robot.joint_limits.T
    assert result.q.shape == (robot.n_joints,)
    assert np.all(result.q >= lo) and np.all(result.q <= hi)
    p, R = _fk(robot, beta, result.q, tool, tau)
    assert np.linalg.norm(p - p_t) <= 1e-9
    if kind == "PZ":
        assert np.linalg.norm(R[:, 2] - R_t[:, 2]) <= 1e-9  # chord ~ angle
        assert result.angle_error_rad <= 1e-9
    elif kind == "T":
        assert np.linalg.norm(R - R_t) / np.sqrt(2) <= 1e-9  # Frobenius / sqrt 2 ~ angle
        assert result.angle_error_rad <= 1e-9
    else:
        assert result.angle_error_rad == 0.0
    assert result.success
    assert result.position_error_m == pytest.approx(np.linalg.norm(p - p_t), abs=1e-15)


@pytest.mark.parametrize(
    "kinds, kind",
    [("RRPR", "P"), ("RRPR", "PZ"), ("RRRRRR", "P"), ("RRRRRR", "PZ"), ("RRRRRR", "T"), ("RRRPRR", "T")],
)
def test_round_trip_reaches_target(kinds, kind):
    rng = np.random.default_rng([len(kinds), kinds.index("P") if "P" in kinds else 9, len(kind)])
    for _ in range(3):
        robot = random_robot(rng, kinds=kinds)
        beta = _beta_kin(robot, rng)
        q_true, q_start = random_configs(robot, rng, 2)
        tool = int(rng.integers(len(robot.tools)))
        p_t, R_t = _fk(robot, beta, q_true, tool)
        result = solve_ik(
            robot, beta, p_t, tool=tool, q0=q_start, n_starts=30, rng=np.random.default_rng(1), **_target_kwargs(kind, R_t)
        )
        _assert_reaches(robot, beta, result, p_t, R_t, kind, tool)
        assert 1 <= result.starts_tried <= 30


@pytest.mark.parametrize("kinds", ["RRPR", "RRRRRR", "RRRRRP"])
@pytest.mark.parametrize("kind", ["P", "PZ", "T"])
def test_jacobian_matches_central_differences(kinds, kind):
    rng = np.random.default_rng(7)
    robot = random_robot(rng, kinds=kinds)
    beta = _beta_kin(robot, rng)
    h = robot.n_joints
    tau = rng.normal(0, 300, h)
    q_t, q = random_configs(robot, rng, 2)
    p_t, R_t = _fk(robot, beta, q_t, 2, tau)
    kw = dict(tool=2, tau=tau, angle_scale_m=0.1, **_target_kwargs(kind, R_t))
    r, J = ik_residuals(robot, beta, q, p_t, **kw)
    assert r.shape == ({"P": 3, "PZ": 6, "T": 12}[kind],)
    assert J.shape == (r.size, h)
    step = 1e-6
    J_fd = np.empty_like(J)
    for i in range(h):
        dq = np.zeros(h)
        dq[i] = step
        J_fd[:, i] = (ik_residuals(robot, beta, q + dq, p_t, **kw)[0] - ik_residuals(robot, beta, q - dq, p_t, **kw)[0]) / (
            2 * step
        )
    assert np.linalg.norm(J - J_fd) <= 1e-6 * np.linalg.norm(J)
    # Each column separately too, so a wrong prismatic column cannot hide in the norm.
    for i in range(h):
        assert np.linalg.norm(J[:, i] - J_fd[:, i]) <= 1e-6 * max(np.linalg.norm(J[:, i]), 1e-3)


def test_residual_is_zero_at_the_target_configuration(rng):
    robot = random_robot(rng, kinds="RRRRRR")
    beta = _beta_kin(robot, rng)
    q = random_configs(robot, rng, 1)[0]
    p_t, R_t = _fk(robot, beta, q, 1)
    r, _ = ik_residuals(robot, beta, q, p_t, target_R=R_t, tool=1)
    assert np.abs(r).max() < 1e-14
    r, _ = ik_residuals(robot, beta, q, p_t + [1e-3, 0, 0], target_z=R_t[:, 2], tool=1)
    np.testing.assert_allclose(r, [-1e-3, 0, 0, 0, 0, 0], atol=1e-14)  # r = p(q) - target_p


def test_joint_limits_respected(rng):
    base = random_robot(rng, kinds="RRPRRR")
    # Narrow limits, so that unconstrained solutions would often leave them.
    joints = tuple(dataclasses.replace(j, limits=(-0.6, 0.6) if j.kind == "revolute" else (-0.02, 0.05)) for j in base.joints)
    robot = dataclasses.replace(base, joints=joints)
    lo, hi = robot.joint_limits.T
    beta = _beta_kin(robot, rng)
    results = []
    for _ in range(4):
        q_true = random_configs(robot, rng, 1)[0]
        p_t, R_t = _fk(robot, beta, q_true, 0)
        res = solve_ik(robot, beta, p_t, target_z=R_t[:, 2], q0=rng.uniform(-3, 3, 6), n_starts=30, rng=rng)
        _assert_reaches(robot, beta, res, p_t, R_t, "PZ", 0)
        results.append(res)
    # A target reachable only outside the limits: best effort, still within the limits.
    q_out = np.where(robot.joint_limits[:, 0] < -0.5, 1.5, 0.09)
    p_out, R_out = _fk(robot, beta, q_out, 0)
    res = solve_ik(robot, beta, p_out, target_R=R_out, n_starts=3, rng=rng)
    assert not res.success
    results.append(res)
    for res in results:
        assert np.all(res.q >= lo) and np.all(res.q <= hi)


def test_unreachable_target_fails_without_exception(rng):
    robot = random_robot(rng, kinds="RRPR")
    beta = _beta_kin(robot, rng)
    res = solve_ik(robot, beta, np.array([10.0, 0.0, 0.0]), n_starts=3, max_nfev=100)
    assert isinstance(res, IKResult)
    assert res.success is False
    assert res.position_error_m > 8.0
    assert res.starts_tried == 3
    lo, hi = robot.joint_limits.T
    assert np.all(res.q >= lo) and np.all(res.q <= hi)
    # The reported error is that of the returned configuration.
    p, _ = _fk(robot, beta, res.q, 0)
    assert res.position_error_m == pytest.approx(np.linalg.norm(p - [10.0, 0.0, 0.0]))


@pytest.mark.parametrize("kinds, kind", [("RRRRRR", "T"), ("RRPR", "P")])
def test_compliant_model_is_inverted(kinds, kind):
    rng = np.random.default_rng(11)
    robot = random_robot(rng, kinds=kinds, compliance=True)
    beta = _beta_kin(robot, rng)
    h = robot.n_joints
    tau = rng.uniform(300, 800, h) * rng.choice([-1, 1], h)  # C tau ~ 0.003..0.08 rad
    q_true, q_start = random_configs(robot, rng, 2)
    p_t, R_t = _fk(robot, beta, q_true, 1, tau)
    res = solve_ik(robot, beta, p_t, tool=1, tau=tau, q0=q_start, n_starts=30, **_target_kwargs(kind, R_t))
    _assert_reaches(robot, beta, res, p_t, R_t, kind, 1, tau)
    # The deflection matters: the rigid model at the solution misses the target.
    p_rigid, _ = _fk(robot, beta, res.q, 1, None)
    assert np.linalg.norm(p_rigid - p_t) > 1e-4


def test_same_seed_same_result(rng):
    robot = random_robot(rng, kinds="RRRRRR")
    beta = _beta_kin(robot, rng)
    q_true = random_configs(robot, rng, 1)[0]
    p_t, R_t = _fk(robot, beta, q_true, 0)
    runs = [solve_ik(robot, beta, p_t, target_R=R_t, n_starts=30, rng=np.random.default_rng(5)) for _ in range(2)]
    assert runs[0].success
    np.testing.assert_array_equal(runs[0].q, runs[1].q)
    assert runs[0] == dataclasses.replace(runs[1], q=runs[0].q)
    # rng=None is seeded too.
    a, b = (solve_ik(robot, beta, p_t, target_R=R_t, n_starts=30) for _ in range(2))
    np.testing.assert_array_equal(a.q, b.q)
    assert a.starts_tried == b.starts_tried


def test_result_is_frozen(rng):
    robot = random_robot(rng, kinds="RRPR")
    beta = _beta_kin(robot, rng)
    p_t, _ = _fk(robot, beta, random_configs(robot, rng, 1)[0], 0)
    res = solve_ik(robot, beta, p_t)
    with pytest.raises(dataclasses.FrozenInstanceError):
        res.success = False
    with pytest.raises(ValueError):
        res.q[0] = 0.0


def test_q0_that_solves_is_used_first(rng):
    robot = random_robot(rng, kinds="RRRRRR")
    beta = _beta_kin(robot, rng)
    q_true = random_configs(robot, rng, 1)[0]
    p_t, R_t = _fk(robot, beta, q_true, 0)
    res = solve_ik(robot, beta, p_t, target_R=R_t, q0=q_true + 1e-3)
    assert res.starts_tried == 1
    np.testing.assert_allclose(res.q, q_true, atol=1e-8)


def test_target_in_another_frame(rng):
    robot = random_robot(rng, kinds="RRRRRR")
    beta = _beta_kin(robot, rng)
    q_true = random_configs(robot, rng, 1)[0]
    p_b, R_b = _fk(robot, beta, q_true, 1)
    T_base_cmm = transform_from_xyz_rpy([1.0, -2.0, 0.5], [0.3, -0.2, 1.1])
    p_c = T_base_cmm[:3, :3].T @ (p_b - T_base_cmm[:3, 3])
    R_c = T_base_cmm[:3, :3].T @ R_b
    res = solve_ik(robot, beta, p_c, target_R=R_c, tool=1, n_starts=30, T_base_target_frame=T_base_cmm)
    _assert_reaches(robot, beta, res, p_b, R_b, "T", 1)


def test_solve_many(rng):
    robot = random_robot(rng, kinds="RRRRRR")
    beta = _beta_kin(robot, rng)
    q = random_configs(robot, rng, 3)
    tools = np.array([0, 1, 2])
    poses = tool_poses(robot, beta, q, None, tools)
    results = solve_ik_many(robot, beta, poses.p, poses.R[:, :, 2], tool=tools, n_starts=30, rng=3)
    assert len(results) == 3
    for k, res in enumerate(results):
        _assert_reaches(robot, beta, res, poses.p[k], poses.R[k], "PZ", int(tools[k]))
    with pytest.raises(DataError, match=r"targets_z: expected shape \(3, 3\) or \(3,\), got \(2, 3\)"):
        solve_ik_many(robot, beta, poses.p, poses.R[:2, :, 2])
    with pytest.raises(DataError, match=r"targets_p: expected shape \(N, 3\)"):
        solve_ik_many(robot, beta, poses.p[0])


@pytest.mark.parametrize("kinds,kind", [("RRPRRR", "P"), ("RRRRR", "PZ"), ("RRRRRR", "T")])
def test_solve_many_from_nearby_starts_in_one_batch(kinds, kind):
    """With q0 per target a batched Gauss-Newton pass solves what is near its start (a
    compensation), the rest goes to solve_ik: every result reaches its target (checked by
    tool_poses, not by the solver's own errors), within the limits, with torques, and
    equals solve_ik's to 1e-7 rad."""
    rng = np.random.default_rng(4)
    robot = random_robot(rng, kinds=kinds, kind=kind, n_tools=3)
    beta = _beta_kin(robot, rng)
    N = 40
    q_true = random_configs(robot, rng, N)
    tau = rng.uniform(-20, 20, q_true.shape)
    tools = rng.integers(0, 3, N)
    poses = tool_poses(robot, beta, q_true, tau, tools)
    q0 = q_true + rng.normal(0, 3e-3, q_true.shape)  # a few mrad away: what a calibration moves
    q0[5] = q_true[5] + 2.5  # one start far away: left to solve_ik
    z = poses.R[:, :, 2] if kind == "PZ" else None
    R = poses.R if kind == "T" else None
    results = solve_ik_many(robot, beta, poses.p, z, R, tool=tools, tau=tau, q0=q0, rng=1)
    for k, res in enumerate(results):
        if k != 5 or res.success:
            _assert_reaches(robot, beta, res, poses.p[k], poses.R[k], kind, int(tools[k]), tau[k])
    near = [k for k in range(N) if k != 5]
    assert sum(results[k].starts_tried == 1 for k in near) >= N - 3  # the batch did the work
    # The solution near the start (the same branch), as solve_ik's from the same start.
    assert max(np.abs(results[k].q - q0[k]).max() for k in near) < 0.03
    one = solve_ik(robot, beta, poses.p[0], target_z=None if z is None else z[0], target_R=None if R is None else R[0],
                   tool=int(tools[0]), tau=tau[0], q0=q0[0], rng=1)
    assert np.abs(one.q - results[0].q).max() < (0.02 if kind == "P" else 1e-7)  # P on 6 joints: redundant
    with pytest.raises(DataError, match="target_z: expected a unit vector"):  # solve_ik's message, batch or not
        solve_ik_many(robot, beta, poses.p, 2 * poses.R[:, :, 2], tool=tools, q0=q0)


def test_cartesian_targets_start_from_the_nearest_sampled_poses():
    """Without q0 (Cartesian targets: a compensation of tool poses), each target starts from
    the sampled joint vectors nearest it: AR-607's full-pose targets from random joint values
    within the limits are all reached with the default 8 starts (uniform starts missed 4 of
    100), checked by tool_poses."""
    from calib.robot import load_robot

    robot = load_robot(Path(__file__).resolve().parents[1] / "scenes/ar607/robot.toml")
    beta = nominal_vector(robot)[ParameterLayout.for_robot(robot).kinematic]
    rng = np.random.default_rng(5)
    lim = robot.joint_limits
    q = rng.uniform(lim[:, 0], lim[:, 1], (100, robot.n_joints))
    tools = rng.integers(0, len(robot.tools), 100)
    poses = tool_poses(robot, beta, q, None, tools)
    results = solve_ik_many(robot, beta, poses.p, None, poses.R, tool=tools, rng=0)
    for k, res in enumerate(results):
        _assert_reaches(robot, beta, res, poses.p[k], poses.R[k], "T", int(tools[k]))
    again = solve_ik_many(robot, beta, poses.p[:10], None, poses.R[:10], tool=tools[:10], rng=0)
    assert all(np.array_equal(a.q, b.q) for a, b in zip(again, results[:10], strict=True))  # same seed, same q


def test_sampled_starts_do_not_depend_on_the_chunking(monkeypatch):
    """The target-by-sample distances are computed a chunk of targets at a time (200,000 targets
    at once would be 3.3 GB): chunks of 3 give the starts of one chunk."""
    import calib.ik as ik

    rng = np.random.default_rng(2)
    robot = random_robot(rng, kinds="RRRRRR", n_tools=2)
    beta = _beta_kin(robot, rng)
    q = random_configs(robot, rng, 10)
    tools = rng.integers(0, 2, 10)
    poses = tool_poses(robot, beta, q, None, tools)
    seeds = ik._SampledStarts(robot, beta, np.random.default_rng(0), 0.1)
    one = seeds.nearest(poses.p, poses.R[:, :, 2], None, tools, 4)
    monkeypatch.setattr(ik, "SEED_CHUNK", 3)
    chunked = seeds.nearest(poses.p, poses.R[:, :, 2], None, tools, 4)
    assert one.shape == (10, 4, 6) and np.array_equal(one, chunked)
    assert np.array_equal(seeds.nearest(poses.p[3:5], poses.R[3:5, :, 2], None, tools[3:5], 4), one[3:5])  # any rows


def test_a_target_s_result_does_not_depend_on_the_other_targets():
    """Joint targets whose start fails draw random starts: from one shared stream, row 607 of 3,000
    failed where alone it was reached (audit K). Each target's stream is keyed by the target."""
    rng = np.random.default_rng(6)
    robot = random_robot(rng, kinds="RRRRRR", n_tools=1)
    beta = _beta_kin(robot, rng)
    q = random_configs(robot, rng, 8)
    poses = tool_poses(robot, beta, q, None, np.zeros(8, int))
    far = q + 2.0  # starts far off: the batch leaves them to solve_ik's random starts
    lim = robot.joint_limits
    far = np.clip(far, lim[:, 0], lim[:, 1])
    every = solve_ik_many(robot, beta, poses.p, None, poses.R, q0=far, rng=3, n_starts=3)
    for k in (0, 5, 7):
        alone = solve_ik_many(robot, beta, poses.p[k : k + 1], None, poses.R[k : k + 1], q0=far[k : k + 1], rng=3,
                              n_starts=3)[0]
        assert np.array_equal(alone.q, every[k].q) and alone.success == every[k].success
    assert any(r.starts_tried > 1 for r in every)  # the random starts were used


def test_a_batch_row_and_a_tool_name_give_what_the_row_alone_and_its_index_give():
    """The batched pass moved converged rows on while others converged (11 of 30 AR-607 full poses
    differed alone and in the batch, by up to 5e-9 rad), a tool given by name had no batched pass
    or sampled starts (26 of 30 reached against 30), and the stream's key took the tool's repr
    (tool=1 and an int32 array of ones differed): the review."""
    from calib.robot import load_robot

    robot = load_robot(Path(__file__).resolve().parents[1] / "scenes/ar607/robot.toml")
    beta = nominal_vector(robot)[ParameterLayout.for_robot(robot).kinematic]
    rng = np.random.default_rng(1)
    lim = robot.joint_limits
    q = rng.uniform(lim[:, 0], lim[:, 1], (30, robot.n_joints))
    poses = tool_poses(robot, beta, q, None, np.zeros(30, int))
    every = solve_ik_many(robot, beta, poses.p, None, poses.R, tool=0, rng=0)
    for k in (0, 11, 19, 29):
        alone = solve_ik_many(robot, beta, poses.p[k : k + 1], None, poses.R[k : k + 1], tool=0, rng=0)[0]
        assert np.array_equal(alone.q, every[k].q)
    by_name = solve_ik_many(robot, beta, poses.p, None, poses.R, tool=robot.tools[0].name, rng=0)
    as_int32 = solve_ik_many(robot, beta, poses.p, None, poses.R, tool=np.zeros(30, np.int32), rng=0)
    assert all(np.array_equal(a.q, b.q) and np.array_equal(a.q, c.q) for a, b, c in zip(every, by_name, as_int32,
                                                                                     strict=True))
    with pytest.raises(ParameterError, match="^starts: solve_ik's option"):
        solve_ik_many(robot, beta, poses.p, None, poses.R, starts=q[:2])


def test_joint_targets_the_batch_misses_get_sampled_starts_too():
    """A joint target whose own start fails (its correction past a joint limit lies on another
    branch) went on from uniform random starts: 3 of 200 rows of a 6-joint arm were missed that a
    search reaches (audit K). Its further starts are now the sampled ones nearest its pose: from
    starts 2.5 rad off, with 4 starts 15 of 20 such targets are reached where uniform ones reached
    11 (every success checked by tool_poses)."""
    rng = np.random.default_rng(6)
    robot = random_robot(rng, kinds="RRRRRR", n_tools=1)
    beta = _beta_kin(robot, rng)
    q = random_configs(robot, rng, 20)
    poses = tool_poses(robot, beta, q, None, np.zeros(20, int))
    lim = robot.joint_limits
    far = np.clip(q + 2.5, lim[:, 0], lim[:, 1])
    results = solve_ik_many(robot, beta, poses.p, None, poses.R, q0=far, rng=3, n_starts=4)
    assert sum(r.success for r in results) >= 15
    for k, res in enumerate(results):
        if res.success:
            _assert_reaches(robot, beta, res, poses.p[k], poses.R[k], "T", 0)


def test_further_starts_are_tried_and_checked(small):
    robot, beta = small
    q_true = np.array([0.3, -0.4, 0.05, 0.2])
    p, _ = _fk(robot, beta, q_true, 0)
    far = np.array(robot.joint_limits[:, 0])
    res = solve_ik(robot, beta, p, q0=far, starts=np.array([q_true + 1e-4]), n_starts=2, rng=0)
    assert res.success and res.starts_tried <= 2
    for bad, shape in ((np.zeros((1, 3)), "(1, 3)"), (np.zeros(4), "(4,)"), (np.array(1.0), "()")):
        with pytest.raises(DataError, match="^" + re.escape(f"starts: expected shape (K, 4), got {shape}") + "$"):
            solve_ik(robot, beta, p, starts=bad)


def test_a_redundant_batch_solution_is_the_smallest_joint_change():
    """P targets on 4 joints leave one joint direction free: the batched pass takes minimum-norm
    steps (damping proportional to the identity, not to J^T J's diagonal, which made a joint
    with a short lever cheap to move: a SCARA's q4 moved 0.085 rad and its tool yaw 4.6 deg
    where 0.019 rad and 0.85 deg reach the point: audit F), checked against SLSQP's smallest
    |dq| on the same FK."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(8)
    robot = random_robot(rng, kinds="RRPR", n_tools=1)
    beta = _beta_kin(robot, rng)
    q0 = 0.5 * random_configs(robot, rng, 12)  # inside: a step to a limit leaves the row to solve_ik's trf
    nominal = nominal_vector(robot)[ParameterLayout.for_robot(robot).kinematic]
    p = tool_poses(robot, nominal, q0, None, np.zeros(12, int)).p  # the nominal's points, reached on beta
    results = solve_ik_many(robot, beta, p, q0=q0, rng=0)
    for k, res in enumerate(results):
        assert res.success and res.starts_tried == 1

        def miss(q, k=k):
            return _fk(robot, beta, q, 0)[0] - p[k]

        best = minimize(lambda q, k=k: np.sum((q - q0[k]) ** 2), q0[k], constraints=[{"type": "eq", "fun": miss}],
                        method="SLSQP", options={"ftol": 1e-16, "maxiter": 200})
        assert np.linalg.norm(miss(best.x)) < 1e-9
        assert np.linalg.norm(res.q - q0[k]) <= np.linalg.norm(best.x - q0[k]) * (1 + 1e-3) + 1e-9


@pytest.fixture
def small():
    rng = np.random.default_rng(3)
    robot = random_robot(rng, kinds="RRPR", n_tools=2)
    beta = _beta_kin(robot, rng)
    return robot, beta


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(target_p=[0.1, 0.2]), DataError, r"^target_p: expected shape \(3,\), got \(2,\)$"),
        (dict(target_p=[0.1, np.nan, 0.2]), DataError, r"^target_p: expected finite values"),
        (dict(target_p="abc"), DataError, r"^target_p: expected numbers of shape"),
        (dict(target_z=[0.0, 0.0, 2.0]), DataError, r"^target_z: expected a unit vector, got norm 2$"),
        (dict(target_z=[0.0, 1.0]), DataError, r"^target_z: expected shape \(3,\)"),
        (dict(target_R=2 * np.eye(3)), DataError, r"^target_R: not a rotation matrix"),
        (dict(target_R=np.diag([1.0, 1.0, -1.0])), DataError, r"^target_R: not a rotation matrix"),
        (dict(target_z=[0, 0, 1.0], target_R=np.eye(3)), DataError, r"^target_z and target_R: give at most one"),
        (dict(tool=2), ParameterError, r"^tool: index 2 out of range; this robot has 2 tool\(s\)"),
        (dict(tool=-1), ParameterError, r"^tool: index -1 out of range"),
        (dict(tool="probe"), ParameterError, r"^tool: unknown tool name 'probe'"),
        (dict(tool=1.0), ParameterError, r"^tool: expected an integer index or a tool name"),
        (dict(tau=np.zeros(3)), DataError, r"^tau: expected shape \(4,\), got \(3,\)$"),
        (dict(q0=np.zeros(6)), DataError, r"^q0: expected shape \(4,\), got \(6,\)$"),
        (dict(beta_kin=np.zeros(5)), ParameterError, r"^beta_kin: expected shape \(\d+,\), got \(5,\)$"),
        (dict(n_starts=0), ParameterError, r"^n_starts: expected a positive integer, got 0$"),
        (dict(position_tol=-1.0), ParameterError, r"^position_tol: expected a positive number"),
        (dict(T_base_target_frame=np.eye(3)), DataError, r"^T_base_target_frame: expected shape \(4, 4\)"),
    ],
)
def test_bad_input_raises_one_line_calib_error(small, kwargs, error, match):
    robot, beta = small
    args = dict(beta_kin=beta, target_p=[0.1, 0.2, 0.3])
    args.update(kwargs)
    beta_kin, target_p = args.pop("beta_kin"), args.pop("target_p")
    with pytest.raises(error, match=match) as info:
        solve_ik(robot, beta_kin, target_p, **args)
    assert isinstance(info.value, CalibError)
    assert "\n" not in str(info.value)


def test_ik_residuals_validates_too(small):
    robot, beta = small
    with pytest.raises(DataError, match=r"^q: expected shape \(4,\)"):
        ik_residuals(robot, beta, np.zeros(3), [0.1, 0.2, 0.3])
    with pytest.raises(ParameterError, match=r"^tool: index 7 out of range"):
        ik_residuals(robot, beta, np.zeros(4), [0.1, 0.2, 0.3], tool=7)
