"""Forward kinematics against the thesis' matrices, and every Jacobian against
central finite differences (relative 1e-6)."""

import numpy as np
import pytest
from conftest import perturbed_truth, random_configs, random_robot, synthesize

from calib.kinematics import flange_transforms, tool_poses
from calib.model import CalibrationModel, euler_axes
from calib.parameters import ParameterLayout, nominal_vector
from calib.robot import Joint, MeasurementSpec, Robot, Tool

EULER = [a + b + c for a in "XYZ" for b in "XYZ" for c in "XYZ" if a != b and b != c]
EULER_ALL = EULER + [s.lower() for s in EULER]


def Tz(d):
    T = np.eye(4)
    T[2, 3] = d
    return T


def Tx(a):
    T = np.eye(4)
    T[0, 3] = a
    return T


def Ty(b):
    T = np.eye(4)
    T[1, 3] = b
    return T


def Rz(t):
    c, s = np.cos(t), np.sin(t)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def Rx(t):
    c, s = np.cos(t), np.sin(t)
    T = np.eye(4)
    T[1:3, 1:3] = [[c, -s], [s, c]]
    return T


def Ry(t):
    c, s = np.cos(t), np.sin(t)
    T = np.eye(4)
    T[0, 0], T[0, 2], T[2, 0], T[2, 2] = c, s, -s, c
    return T


def reference_fk(robot, beta_kin, q, tau):
    """Straight product of (5.7)-(5.13) matrices, one pose at a time."""
    layout = ParameterLayout.for_robot(robot)
    idx = layout.index
    T = np.eye(4)
    for i, j in enumerate(robot.joints, start=1):
        d, th, a, al = (beta_kin[idx[f"{k}{i}"]] for k in ("d", "theta", "a", "alpha"))
        if j.kind == "revolute":
            C = beta_kin[idx[f"C{i}"]] if j.compliance else 0.0
            Q = Rz(q[i - 1] + C * tau[i - 1])
        else:
            Q = Tz(q[i - 1])
        T = T @ Q @ Tz(d) @ Rz(th) @ Tx(a) @ Rx(al)
        if j.extended:
            T = T @ Ty(beta_kin[idx[f"b{i}"]]) @ Ry(beta_kin[idx[f"beta{i}"]])
    return T


@pytest.mark.parametrize("kinds", ["RRRRRR", "RRPR", "PRRRP"])
@pytest.mark.parametrize("extended", [True, False])
def test_fk_matches_thesis_matrices(rng, kinds, extended):
    robot = random_robot(rng, kinds=kinds, extended=extended)
    beta = perturbed_truth(robot, rng)[ParameterLayout.for_robot(robot).kinematic]
    q = random_configs(robot, rng, 7)
    tau = rng.uniform(-40, 40, q.shape)
    T = flange_transforms(robot, beta, q, tau)
    for n in range(q.shape[0]):
        np.testing.assert_allclose(T[n], reference_fk(robot, beta, q[n], tau[n]), atol=1e-14)


@pytest.mark.parametrize("n_tools", [1, 3])
def test_tool_poses_match_thesis_matrices_with_rotated_tools(rng, n_tools):
    """The tool frame is T_base_flange T_flange_tool, for one tool (its offset read as
    floats) and several (offsets and rotations gathered per pose)."""
    robot = random_robot(rng, kinds="RRPRRR", extended=True, n_tools=n_tools)
    assert not robot.structure.tool_rotations_identity
    beta = perturbed_truth(robot, rng)[ParameterLayout.for_robot(robot).kinematic]
    q = random_configs(robot, rng, 9)
    tau = rng.uniform(-40, 40, q.shape)
    tool = rng.integers(0, n_tools, q.shape[0])
    poses = tool_poses(robot, beta, q, tau, tool)
    for n in range(q.shape[0]):
        T = reference_fk(robot, beta, q[n], tau[n]) @ robot.tools[tool[n]].T_flange_tool
        np.testing.assert_allclose(poses.p[n], T[:3, 3], atol=1e-14)
        np.testing.assert_allclose(poses.R[n], T[:3, :3], atol=1e-14)


def test_edh_closed_form_5_12():
    """The last-link matrix of (5.12), term by term."""
    d, th, a, al, b, be = 0.1, 0.4, 0.2, -0.7, 0.03, 0.25
    robot = Robot(
        "one", (Joint("revolute", d, th, a, al, (-3, 3), b=b, beta=be),), (Tool("f", np.eye(4)),), MeasurementSpec()
    )
    T = flange_transforms(robot, np.array([d, th, a, al, b, be]), np.zeros((1, 1)))[0]
    c, s = np.cos, np.sin
    expected = np.array(
        [
            [c(be) * c(th) - s(al) * s(be) * s(th), -s(th) * c(al), s(be) * c(th) + c(be) * s(th) * s(al),
             a * c(th) - b * c(al) * s(th)],
            [c(be) * s(th) + s(al) * s(be) * c(th), c(th) * c(al), s(be) * s(th) - c(be) * c(th) * s(al),
             a * s(th) + b * c(al) * c(th)],
            [-c(al) * s(be), s(al), c(al) * c(be), d + b * s(al)],
            [0, 0, 0, 1],
        ]
    )
    np.testing.assert_allclose(T, expected, atol=1e-15)


@pytest.mark.parametrize("euler", EULER_ALL)
def test_euler_axes_are_derivatives(euler):
    angles = np.array([0.3, -0.7, 1.1])
    R, W = euler_axes(euler, angles)
    for k in range(3):
        h = 1e-6
        e = np.zeros(3)
        e[k] = h
        dR = (euler_axes(euler, angles + e)[0] - euler_axes(euler, angles - e)[0]) / (2 * h)
        skew = dR @ R.T  # [w_k]x
        np.testing.assert_allclose([skew[2, 1], skew[0, 2], skew[1, 0]], W[:, k], atol=1e-9)


def _central_fd(fun, x, kinds):
    cols = []
    for j in range(x.size):
        h = 1e-7 if kinds[j] == "compliance" else 1e-6 * max(1.0, abs(x[j]))
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        cols.append(-(fun(xp) - fun(xm)) / (2 * h))
    return np.stack(cols, axis=1)


def _assert_columns_close(J, J_fd, rel=1e-6):
    """Per column relative to its own size; structurally zero columns against the whole."""
    scale = np.maximum(np.abs(J_fd).max(axis=0), 1e-3 * np.abs(J_fd).max())
    err = np.abs(J - J_fd).max(axis=0) / scale
    assert err.max() < rel, f"column {np.argmax(err)} relative error {err.max():.2e}"


CASES = [
    ("RRRRRR", "P", True, 3),
    ("RRPR", "PZ", True, 2),
    ("RPRRR", "T", False, 2),
    ("PRRRRR", "PZ", False, 1),
    ("RRRRRP", "T", True, 3),
]


@pytest.mark.parametrize("kinds,kind,extended,n_tools", CASES)
@pytest.mark.parametrize("euler", ["ZYX", "ZYZ", "xyz", "YXY"])
def test_generic_and_nested_jacobians_match_finite_differences(rng, kinds, kind, extended, n_tools, euler):
    robot = random_robot(rng, kinds=kinds, kind=kind, euler=euler, extended=extended, n_tools=n_tools)
    beta = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 25)
    tau = rng.uniform(-30, 30, q.shape)
    data = synthesize(robot, beta, q, tau, rng.integers(0, n_tools, 25), rng, noise=True)
    model = CalibrationModel(robot, data)
    layout = model.layout
    # Away from the optimum so the residual terms of the nested derivative matter.
    b0 = beta + rng.normal(0, 1e-3, beta.size) * (np.array(layout.kinds) != "compliance")
    _, J = model.jacobian(b0)
    _assert_columns_close(J, _central_fd(model.residual, b0, layout.kinds))
    bk = b0[: model.n_kin]
    _, Jn, _ = model.reduced_jacobian(bk)
    _assert_columns_close(Jn, _central_fd(model.reduced_residual, bk, layout.kinds))


@pytest.mark.parametrize("euler", EULER_ALL)
def test_every_euler_sequence_in_the_generic_jacobian(rng, euler):
    robot = random_robot(rng, kinds="RRRR", kind="PZ", euler=euler, n_tools=2)
    beta = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 10)
    data = synthesize(robot, beta, q, rng.uniform(-20, 20, q.shape), rng.integers(0, 2, 10))
    model = CalibrationModel(robot, data)
    _, J = model.jacobian(beta)
    _assert_columns_close(J, _central_fd(model.residual, beta, model.layout.kinds))


def test_free_column_selection(rng):
    robot = random_robot(rng, kinds="RRRR")
    beta = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 8)
    data = synthesize(robot, beta, q, rng.uniform(-20, 20, q.shape), rng.integers(0, 3, 8))
    model = CalibrationModel(robot, data)
    free = np.array([0, 3, 7, model.layout.n - 1])
    np.testing.assert_array_equal(model.jacobian(beta, free)[1], model.jacobian(beta)[1][:, free])
    kin_free = np.array([1, 2, 5])
    np.testing.assert_allclose(
        model.reduced_jacobian(beta[: model.n_kin], kin_free)[1], model.reduced_jacobian(beta[: model.n_kin])[1][:, kin_free],
        rtol=1e-12, atol=1e-12,
    )


@pytest.mark.parametrize("kind,n_tools,weighted", [("P", 2, False), ("PZ", 1, True), ("T", 3, True)])
def test_jacobians_built_by_blocks_of_poses_equal_the_whole(rng, monkeypatch, kind, n_tools, weighted):
    """Blocks of 7 poses (a remainder of 3) give the same r and J as one block, in both schemes."""
    import calib.model

    robot = random_robot(rng, kinds="RRPRRR", kind=kind, n_tools=n_tools)
    beta = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 45)
    data = synthesize(robot, beta, q, rng.uniform(-30, 30, q.shape), rng.integers(0, n_tools, 45), rng, noise=True)
    model = CalibrationModel(robot, data, pose_weights=rng.uniform(0.1, 1.0, 45) if weighted else None)
    b0 = beta + rng.normal(0, 1e-3, beta.size)
    free = np.array([0, 2, 3, 7, 9, model.n_kin - 1, model.n_kin + 1, model.layout.n - 1])
    kin_free = free[free < model.n_kin]
    whole = [model.jacobian(b0, free), model.reduced_jacobian(b0[: model.n_kin], kin_free)[:2],
             model.reduced_jacobian(b0[: model.n_kin])[:2]]
    monkeypatch.setattr(calib.model, "JACOBIAN_CHUNK_POSES", 7)
    assert len(model.chunks()) == 7
    blocks = [model.jacobian(b0, free), model.reduced_jacobian(b0[: model.n_kin], kin_free)[:2],
              model.reduced_jacobian(b0[: model.n_kin])[:2]]
    for (r1, J1), (r2, J2) in zip(whole, blocks, strict=True):
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_allclose(J2, J1, rtol=0, atol=1e-12 * np.abs(J1).max())


@pytest.mark.parametrize("kinds", ["RRRRRR", "RRPR"])
def test_joint_twists_match_finite_differences(rng, kinds):
    robot = random_robot(rng, kinds=kinds, kind="T")
    beta = perturbed_truth(robot, rng)[ParameterLayout.for_robot(robot).kinematic]
    q = random_configs(robot, rng, 5)
    tau = rng.uniform(-30, 30, q.shape)
    tool = rng.integers(0, 3, 5)
    poses = tool_poses(robot, beta, q, tau, tool, joint_twists=True)
    dp = poses.point_derivative(poses.omega_q, poses.v_q)
    h = 1e-6
    for i in range(robot.n_joints):
        e = np.zeros_like(q)
        e[:, i] = h
        plus, minus = tool_poses(robot, beta, q + e, tau, tool), tool_poses(robot, beta, q - e, tau, tool)
        np.testing.assert_allclose(dp[:, :, i], (plus.p - minus.p) / (2 * h), atol=1e-8)
        for a in range(3):
            du = np.cross(poses.omega_q[:, :, i], poses.R[:, :, a])
            np.testing.assert_allclose(du, (plus.R[:, :, a] - minus.R[:, :, a]) / (2 * h), atol=1e-8)


def test_compliance_is_rotation_by_C_tau(rng):
    """Q = Rz(q + C tau) (5.18): a torque acts like the equivalent joint offset."""
    robot = random_robot(rng, kinds="RRR")
    beta = nominal_vector(robot)[ParameterLayout.for_robot(robot).kinematic]
    layout = ParameterLayout.for_robot(robot)
    q = random_configs(robot, rng, 4)
    tau = rng.uniform(-50, 50, q.shape)
    C = np.array([beta[layout.index[f"C{i}"]] for i in (1, 2, 3)])
    with_tau = flange_transforms(robot, beta, q, tau)
    shifted = flange_transforms(robot, beta, q + C * tau, None)
    np.testing.assert_allclose(with_tau, shifted, atol=1e-15)
    assert np.abs(with_tau - flange_transforms(robot, beta, q, None)).max() > 1e-5
