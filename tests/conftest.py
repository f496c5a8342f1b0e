"""Small inline robots and synthetic data sets for the tests."""

from __future__ import annotations

from calib.threads import limit_blas_threads

limit_blas_threads()  # one BLAS thread, before numpy loads (a user's explicit setting wins)

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from calib.data import Measurements  # noqa: E402
from calib.kinematics import tool_poses  # noqa: E402
from calib.parameters import ParameterLayout, nominal_vector, transform_from_ct  # noqa: E402
from calib.robot import Joint, MeasurementSpec, Robot, Tool, transform_from_xyz_rpy  # noqa: E402


def random_robot(
    rng: np.random.Generator,
    kinds: str = "RRRRRR",
    extended: bool = True,
    compliance: bool = True,
    n_tools: int = 3,
    kind: str = "P",
    euler: str = "ZYX",
) -> Robot:
    """A robot with generic (non-parallel, non-intersecting) random geometry."""
    joints = []
    h = len(kinds)
    for i, k in enumerate(kinds):
        last = i == h - 1
        joints.append(
            Joint(
                kind="revolute" if k == "R" else "prismatic",
                d=float(rng.uniform(0.05, 0.3)),
                theta=float(rng.uniform(-1, 1)),
                a=float(rng.uniform(0.05, 0.3)),
                alpha=float(rng.uniform(0.4, 1.2) * rng.choice([-1, 1])),
                limits=(-2.5, 2.5) if k == "R" else (-0.1, 0.1),
                compliance=compliance and k == "R",
                C=float(rng.uniform(1e-5, 1e-4)) if compliance and k == "R" else 0.0,
                b=float(rng.uniform(-0.05, 0.05)) if (extended and last) else None,
                beta=float(rng.uniform(-0.3, 0.3)) if (extended and last) else None,
            )
        )
    tools = tuple(
        Tool(f"t{t}", transform_from_xyz_rpy(rng.uniform(-0.08, 0.08, 3), rng.uniform(-0.5, 0.5, 3)))
        for t in range(n_tools)
    )
    return Robot("random", tuple(joints), tools, MeasurementSpec(kind=kind, sigma_p=2e-5, sigma_z=5e-4, euler=euler))


def random_configs(robot: Robot, rng: np.random.Generator, n: int) -> np.ndarray:
    lo, hi = robot.joint_limits.T
    return rng.uniform(lo, hi, size=(n, robot.n_joints))


def synthesize(
    robot: Robot,
    beta_true: np.ndarray,
    q: np.ndarray,
    tau: np.ndarray | None,
    tool: np.ndarray,
    rng: np.random.Generator | None = None,
    noise: bool = False,
) -> Measurements:
    """Measurements generated with calib's own model (for library unit tests only)."""
    layout = ParameterLayout.for_robot(robot)
    T = transform_from_ct(beta_true[layout.ct], robot.measurement.euler)
    poses = tool_poses(robot, beta_true[layout.kinematic], q, tau, tool)
    p = poses.p @ T[:3, :3].T + T[:3, 3]
    cols = list(robot.measurement.kind.axis_columns)
    dirs = np.swapaxes((T[:3, :3] @ poses.R)[:, :, cols], 1, 2)
    if noise:
        m = robot.measurement
        p = p + rng.normal(0, m.sigma_p, p.shape)
        if dirs.shape[1] == 1:  # isotropic noise on z, renormalized: 2 dof of sigma_z
            dirs = dirs + rng.normal(0, m.sigma_z, dirs.shape)
            dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
        elif dirs.shape[1] == 3:
            # Rotation noise of sigma_z / sqrt(2) per axis: the stacked axis residual
            # [w x x; w x y; w x z] then has the whitened expectation 3 (README, T).
            w = rng.normal(0, m.sigma_z / np.sqrt(2.0), (dirs.shape[0], 3))
            dR = Rotation.from_rotvec(w).as_matrix()
            dirs = np.swapaxes(dR @ np.swapaxes(dirs, 1, 2), 1, 2)
    return Measurements(q=q, tau=tau, tool=tool, p=p, directions=dirs)


def perturbed_truth(robot: Robot, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    """Nominal parameters plus random deviations of Table 6.1's size, and a random CT."""
    layout = ParameterLayout.for_robot(robot)
    beta = nominal_vector(robot)
    for k, kind in enumerate(layout.kinds):
        if kind == "length":
            beta[k] += scale * rng.normal(0, 5e-4)
        elif kind == "angle":
            beta[k] += scale * rng.normal(0, np.deg2rad(0.1))
        elif kind == "compliance":
            beta[k] += scale * rng.uniform(0, 1e-4)
    beta[layout.ct] = [2.6, 2.0, -0.5, 0.4, -0.3, 0.2]
    return beta


def urdf_measurements(urdf, base: str, tip: str, joint_names, n: int, sigma: float, seed: int = 0) -> Measurements:
    """P measurements of a URDF's ``tip`` link origin in the ``base`` link frame (yourdfpy's FK:
    independent of calib's kinematics) at n uniform joint values in [-2.5, 2.5], noise sigma [m]."""
    from calib.urdf_import import urdf_fk

    rng = np.random.default_rng(seed)
    q = rng.uniform(-2.5, 2.5, (n, len(joint_names)))
    p = urdf_fk(urdf, base, [tip], joint_names, q)[:, 0, :3, 3]
    return Measurements(q, None, np.zeros(n, dtype=int), p + rng.normal(0, sigma, p.shape), np.zeros((n, 0, 3)))


@pytest.fixture
def rng():
    return np.random.default_rng(20231213)

