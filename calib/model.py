"""Measurement model of a robot observed by a device: residuals and exact Jacobians.

Residual convention (2.4, 5.24): ``e = y - f(x, beta)``; we return it *whitened*,
``r = e / sigma`` (sigma_p on position rows, sigma_z on direction rows), so that
``S = r^T r`` is (5.25)-(5.27) divided by sigma_p^2 and ``W = V_y^-1``. Jacobians are of
the model, ``J = (df/dbeta) / sigma``, so the Gauss-Newton step is
``(J^T J)^-1 J^T r`` exactly as (2.22).

Rows are pose-major: per pose the position (3), then the measured axes (x, y, z for
T; z for PZ), 3 rows each.

Two schemes:

* generic (5.5.1): beta = all parameters including CT (Euler angles, 5.14);
* nested (5.5.3): beta_1 = kinematic parameters; CT is the closed-form registration
  at every evaluation. Its exact Jacobian differentiates the registration implicitly
  (docs/nested-jacobian.md).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from calib.data import Measurements, validate
from calib.errors import ParameterError
from calib.kinematics import ToolPoses, cross0, tool_poses
from calib.parameters import ParameterLayout, transform_from_ct
from calib.registration import Registration, register_moment
from calib.robot import Robot
from calib.rotations import elementary_matrix, matrix_from_euler

SQRT_EPS = np.sqrt(np.finfo(float).eps)
# A forward-difference column below this share of the largest is rounding over the step, not a
# derivative: an entry's error is about eps |f| / (sigma h), 1e-8 of a live entry lever / sigma for
# h = sqrt(eps); the bound leaves two orders above it (the AR-607 scene's null column: 2e-9, its
# weakest live one 5e-3).
FD_NOISE_COLUMN = 1e-6
JACOBIAN_CHUNK_POSES = 2048
"""Poses whose twists a Jacobian holds at once. The parameter twists and their products
are (3, n_kin, N) arrays, several alive at a time: built whole, a Jacobian peaked at 3.6-3.9
times J's own size (200,000 P rows: J 144 MB). By blocks of 2048 poses it peaks at 1.1-1.7
times J and is as fast or faster (in cache), but for the nested scheme's second chain walk
when there is more than one block (docs/benchmarks.md, "Issue 14, seventh pass")."""

STATISTICS_CHUNK_POSES = 16384
"""Poses whose generic Jacobian the statistics after a solve hold at once (:class:`JacobianRows`).
Up to this many J is built once and held whole; beyond, no (m, n) J exists: each pass of the
statistics over it builds it again a block of poses at a time (at 200,000 T poses and 36 free
parameters J is 691 MB, a block of 16,384 poses 57 MB)."""

_LEVI_CIVITA = np.zeros((3, 3, 3))  # eps_cal: (a x b)_c = eps_cal a_a b_l
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0


def euler_axes(euler: str, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation of an Euler sequence and the spatial axis of each angle.

    For intrinsic "ABC", R = R_A(r1) R_B(r2) R_C(r3) and dR/dr_k = [w_k]x R with
    w_1 = e_A, w_2 = R_A e_B, w_3 = R_A R_B e_C. Extrinsic "abc" is R_c R_b R_a.

    Returns:
        R, shape (3, 3); axes w_k as columns, shape (3, 3). Both read-only (cached: the
        design evaluates one prior CT thousands of times).
    """
    a = np.asarray(angles, dtype=float)
    return _euler_axes(euler, float(a[0]), float(a[1]), float(a[2]))


@functools.lru_cache(maxsize=64)
def _euler_axes(euler: str, a0: float, a1: float, a2: float) -> tuple[np.ndarray, np.ndarray]:
    unit = {"x": np.array([1.0, 0, 0]), "y": np.array([0, 1.0, 0]), "z": np.array([0, 0, 1.0])}
    letters = euler.lower()
    angles = (a0, a1, a2)
    factors = [elementary_matrix("xyz".index(c), ang) for c, ang in zip(letters, angles, strict=True)]
    W = np.zeros((3, 3))
    acc = np.eye(3)
    for k in range(3) if euler.isupper() else (2, 1, 0):  # W[:, k] = (factors applied before k) e_k
        W[:, k] = acc @ unit[letters[k]]
        acc = acc @ factors[k]
    R = matrix_from_euler(euler, angles)
    R.flags.writeable = False
    W.flags.writeable = False
    return R, W


def _skew_rows(p: np.ndarray) -> np.ndarray:
    """The cross-product matrices [p_i]x stacked as rows, shape (3N, 3)."""
    N = p.shape[0]
    S = np.zeros((N, 3, 3))
    S[:, 0, 1], S[:, 0, 2] = -p[:, 2], p[:, 1]
    S[:, 1, 0], S[:, 1, 2] = p[:, 2], -p[:, 0]
    S[:, 2, 0], S[:, 2, 1] = -p[:, 1], p[:, 0]
    return S.reshape(3 * N, 3)


@dataclass(frozen=True)
class Prediction:
    """Model tool points and axes of every pose in the device frame {m}."""

    p: np.ndarray  # (N, 3) [m]
    directions: np.ndarray  # (N, nd, 3)
    T_cmm_base: np.ndarray  # (4, 4)


class JacobianRows:
    """A whitened Jacobian read by the rows of whole poses: held whole, or built for the poses asked for.

    Rows are pose-major, ``block`` a pose (as :meth:`CalibrationModel.jacobian`'s). Built rows
    cost a Jacobian evaluation of those poses each time they are asked for, so a statistic makes
    as few passes over :meth:`blocks` as it can.

    Args:
        n_poses: Number of poses N.
        block: Rows per pose.
        n_columns: Number of columns n.
        build: poses (a slice or an index array into the N poses) -> their rows, shape
            (len(poses) * block, n).
        whole: The whole J, shape (N * block, n), when it is held (then ``build`` cuts from it).
    """

    def __init__(
        self, n_poses: int, block: int, n_columns: int, build: Callable[[slice | np.ndarray], np.ndarray],
        whole: np.ndarray | None = None,
    ):
        self.n_poses, self.block, self.n_columns = n_poses, block, n_columns
        self._build = build
        self.whole = whole

    @classmethod
    def of(cls, J: np.ndarray, block: int) -> JacobianRows:
        """The rows of J held whole, shape (N * block, n)."""
        N, n = J.shape[0] // block, J.shape[1]
        by_pose = J.reshape(N, block, n)
        # (the rows' count, not -1: with no free columns there are none to infer it from)
        return cls(N, block, n, lambda poses: (b := by_pose[poses]).reshape(b.shape[0] * block, n), J)

    @property
    def m(self) -> int:
        """Number of rows."""
        return self.n_poses * self.block

    def row_range(self, poses: slice) -> slice:
        """The rows of a slice of poses (one of :meth:`blocks`)."""
        return slice(poses.start * self.block, poses.stop * self.block)

    def rows(self, poses: slice | np.ndarray) -> np.ndarray:
        """J's rows of these poses, in their order, shape (len(poses) * block, n)."""
        return self._build(poses)

    def blocks(self) -> list[slice]:
        """Poses in order: all at once when J is held, else by :data:`STATISTICS_CHUNK_POSES`."""
        step = self.n_poses if self.whole is not None else STATISTICS_CHUNK_POSES
        return [slice(s, min(self.n_poses, s + step)) for s in range(0, max(self.n_poses, 1), max(step, 1))]


class CalibrationModel:
    """A robot, its measurement device and one measured data set.

    Args:
        robot: Robot description.
        data: Measurements (validated against the robot here).
        pose_weights: Optional weight per pose, shape (N,), for the nested scheme's
            registration (the robust loss's IRLS, calib/robust.py): CT then minimizes
            sum_i w_i ||r_i||^2. None: all 1 (the arithmetic is then unchanged).
        check: Validate ``data`` against the robot (:func:`calib.data.validate`). Only a
            caller that built ``data`` from values it has already checked passes False
            (the design's inner loop, ~0.2 ms a call).
    """

    def __init__(
        self, robot: Robot, data: Measurements, pose_weights: np.ndarray | None = None, *, check: bool = True
    ):
        if check:
            validate(data, robot)
        self.robot = robot
        self.data = data
        self.layout = ParameterLayout.for_robot(robot)
        self.kind = robot.measurement.kind
        self.nd = data.directions.shape[1]
        # Which columns of the tool rotation are measured: T -> x, y, z; PZ -> z.
        self._axis_cols = list(robot.measurement.kind.axis_columns)
        s = np.array([robot.measurement.sigma_p] * 3 + [robot.measurement.sigma_z] * (3 * self.nd))
        self.sigma = np.tile(s, data.n_poses)  # (m,)
        self._y = np.concatenate([data.p[:, None, :], data.directions], axis=1).reshape(-1)
        self.n_kin = self.layout.n_kin
        # Constant halves of the registration moment M = sum_i w_i a_i b_i^T (5.40):
        # weighted, centered measured points followed by weighted measured axes.
        m = robot.measurement
        self._w = None if pose_weights is None else np.asarray(pose_weights, dtype=float)
        if self._w is not None and (self._w.shape != (data.n_poses,) or not np.isfinite(self._w).all()
                                    or (self._w < 0).any() or not self._w.sum() > 0):
            # else numpy's "shape-mismatch for sum", or negative weights taken (the library audit)
            raise ParameterError(f"pose_weights: expected {data.n_poses} finite weights >= 0 (one per pose, not all "
                                 f"0), got shape {self._w.shape}")
        # Weights of the (weighted) mean over poses, shape (N,): 1/N, or w / sum(w).
        self._mean_weights = np.full(data.n_poses, 1.0 / data.n_poses) if self._w is None else self._w / self._w.sum()
        self._p_m_mean = data.p.mean(axis=0) if self._w is None else self._wmean(data.p)
        self._a_weighted = np.concatenate(
            [
                (data.p - self._p_m_mean) / m.sigma_p**2,
                data.directions.reshape(data.n_poses * self.nd, 3) / m.sigma_z**2,
            ]
        )
        if self._w is not None:  # rows: N points, then N * nd axes (pose-major)
            self._a_weighted *= np.concatenate([self._w, np.repeat(self._w, self.nd)])[:, None]

    @property
    def m(self) -> int:
        """Number of residual rows."""
        return self._y.size

    # ------------------------------------------------------------------ poses
    def poses(
        self, beta_kin: np.ndarray, twists: bool = False, frames: tuple[int, ...] = (), rows: slice = slice(None)
    ) -> ToolPoses:
        """Tool poses of the data (or of the poses ``rows``) in the base frame, optionally with twists."""
        d = self.data
        tau = None if d.tau is None else d.tau[rows]
        return tool_poses(self.robot, beta_kin, d.q[rows], tau, d.tool[rows], parameter_twists=twists,
                          axis_twists=self.nd > 0, frames=frames)

    def chunks(self) -> list[slice]:
        """The poses in blocks of at most :data:`JACOBIAN_CHUNK_POSES`, in order."""
        N = self.data.n_poses
        return [slice(s, min(N, s + JACOBIAN_CHUNK_POSES)) for s in range(0, max(N, 1), JACOBIAN_CHUNK_POSES)]

    def _axes(self, R: np.ndarray) -> np.ndarray:
        return np.swapaxes(R[:, :, self._axis_cols], 1, 2)  # (N, nd, 3)

    def _whiten(self, f: np.ndarray) -> np.ndarray:
        return (self._y - f.reshape(-1)) / self.sigma

    # ---------------------------------------------------------------- generic
    def predict(self, beta: np.ndarray, poses: ToolPoses | None = None) -> Prediction:
        """Model measurements with CT from the parameter vector (5.3, 5.16).

        Args:
            beta: Full parameter vector, shape (n,).
            poses: ``self.poses(beta[:n_kin])`` (with or without twists) if the caller has it.
        """
        T = transform_from_ct(beta[self.n_kin :], self.robot.measurement.euler)
        poses = self.poses(beta[: self.n_kin]) if poses is None else poses
        R = T[:3, :3]
        return Prediction(poses.p @ R.T + T[:3, 3], self._axes(poses.R) @ R.T, T)

    def residual(self, beta: np.ndarray) -> np.ndarray:
        """Whitened residual (y - f)/sigma of the generic scheme, shape (m,)."""
        pred = self.predict(beta)
        return self._whiten(np.concatenate([pred.p[:, None], pred.directions], axis=1))

    def jacobian(
        self, beta: np.ndarray, free: np.ndarray | None = None, poses: ToolPoses | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Whitened residual and exact model Jacobian of the generic scheme.

        Built a block of :data:`JACOBIAN_CHUNK_POSES` poses at a time, so that only one
        block's twists are alive beside J.

        Args:
            beta: Full parameter vector, shape (n,).
            free: Indices of the columns wanted (default all).
            poses: ``self.poses(beta[:n_kin], twists=True)`` if the caller has it (then one block).

        Returns:
            r, shape (m,); J = (df/dbeta)/sigma, shape (m, len(free)).
        """
        n_kin = self.n_kin
        R_mb, W = euler_axes(self.robot.measurement.euler, beta[n_kin + 3 :])
        t = beta[n_kin : n_kin + 3]
        k = self.layout.n if free is None else len(free)
        f = np.empty((self.data.n_poses, 1 + self.nd, 3))  # the prediction, pose-major
        J = np.empty((self.data.n_poses, 1 + self.nd, 3, k))
        for rows in [slice(None)] if poses is not None else self.chunks():
            part = self.poses(beta[:n_kin], twists=True, rows=rows) if poses is None else poses
            f[rows], J[rows] = self._generic_block(part, R_mb, W, t, free)
        r = self._whiten(f)
        J = J.reshape(self.m, k)
        J /= self.sigma[:, None]  # in place: at 10^5 poses each (m, n) copy is ~100 MB
        return r, J

    def jacobian_rows(
        self, beta: np.ndarray, free: np.ndarray | None = None, poses: ToolPoses | None = None
    ) -> tuple[np.ndarray, JacobianRows]:
        """Whitened residual and the rows of the generic scheme's Jacobian, for the statistics of a solve.

        Up to :data:`STATISTICS_CHUNK_POSES` poses this is :meth:`jacobian`, held whole;
        beyond, J's rows are built for the poses asked for (the same numbers: each pose's rows
        depend on that pose alone) and only r is held.

        Args:
            beta: Full parameter vector, shape (n,).
            free: Indices of the columns wanted (default all).
            poses: ``self.poses(beta[:n_kin], twists=True)`` if the caller has it (used when J is held).

        Returns:
            r, shape (m,); J's rows, m x len(free).
        """
        N = self.data.n_poses
        if N <= STATISTICS_CHUNK_POSES:
            r, J = self.jacobian(beta, free, poses)
            return r, JacobianRows.of(J, self.m // N)
        k = self.layout.n if free is None else len(free)

        def build(poses: slice | np.ndarray) -> np.ndarray:
            return CalibrationModel(self.robot, self.data.subset(poses), check=False).jacobian(beta, free)[1]

        return self.residual(beta), JacobianRows(N, self.m // N, k, build)

    def _generic_block(
        self, poses: ToolPoses, R_mb: np.ndarray, W: np.ndarray, t: np.ndarray, free: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Prediction (N, 1 + nd, 3) and unwhitened Jacobian (N, 1 + nd, 3, k) of the generic
        scheme at these poses (with twists), for CT = (t, R_mb) with Euler axes W."""
        assert poses.dp_c is not None and (poses.omega_c is not None or not self.nd)  # twists=True
        n_kin = self.n_kin
        N = poses.p.shape[0]
        p_rot = poses.p @ R_mb.T  # R p_b
        u_m = self._axes(poses.R) @ R_mb.T
        f = np.concatenate([(p_rot + t)[:, None], u_m], axis=1)
        J = np.zeros((1 + self.nd, 3, self.layout.n, N))  # component-major blocks
        J[0, :, :n_kin] = (R_mb @ poses.dp_c.reshape(3, -1)).reshape(3, n_kin, N)
        if self.nd:
            assert poses.omega_c is not None
            omega_m = (R_mb @ poses.omega_c.reshape(3, -1)).reshape(3, n_kin, N)
            for a in range(self.nd):
                J[1 + a, :, :n_kin] = cross0(omega_m, u_m[:, a].T[:, None, :])
        for c in range(3):
            J[0, c, n_kin + c] = 1.0
        J[0, :, n_kin + 3 :] = cross0(W[:, :, None], p_rot.T[:, None, :])
        for a in range(self.nd):
            J[1 + a, :, n_kin + 3 :] = cross0(W[:, :, None], u_m[:, a].T[:, None, :])
        if free is not None:
            J = J[:, :, free]
        return f, np.transpose(J, (3, 0, 1, 2))

    # ----------------------------------------------------------------- nested
    def register(self, beta_kin: np.ndarray, poses: ToolPoses | None = None) -> Registration:
        """Closed-form T_cmm_base for given kinematic parameters (5.28, 5.42)."""
        poses = self.poses(beta_kin) if poses is None else poses
        p_b_mean = poses.p.mean(axis=0) if self._w is None else self._wmean(poses.p)
        b = poses.p - p_b_mean
        if self.nd:
            b = np.concatenate([b, self._axes(poses.R).reshape(-1, 3)])
        return register_moment(self._a_weighted.T @ b, self._p_m_mean, p_b_mean, self.data.n_poses, self.nd)

    def reduced_residual(self, beta_kin: np.ndarray) -> np.ndarray:
        """Whitened residual of the nested scheme (5.43), shape (m,)."""
        poses = self.poses(beta_kin)
        reg = self.register(beta_kin, poses)
        R = reg.R
        p = (poses.p - reg.p_b_mean) @ R.T + reg.p_m_mean
        return self._whiten(np.concatenate([p[:, None], self._axes(poses.R) @ R.T], axis=1))

    def reduced_jacobian(
        self, beta_kin: np.ndarray, free_kin: np.ndarray | None = None, poses: ToolPoses | None = None
    ):
        """Whitened residual and exact Jacobian of the nested scheme.

        The registration is differentiated implicitly (docs/nested-jacobian.md): with
        K = M R*^T and H = tr(K) I - K, a parameter change moves R* by
        dphi = H^-1 sum_i w_i (R* db_i) x a_i (left perturbation), and the reduced
        prediction by -(R* p'_b) x dphi + R* dp'_b for points and
        -(R* u_b) x dphi + R* du_b for axes.

        Args:
            beta_kin: Kinematic parameters, shape (n_kin,).
            free_kin: Indices (into beta_kin) of the columns wanted (default all).
            poses: ``self.poses(beta_kin, twists=True)`` if the caller has it (used when one
                block holds every pose).

        Returns:
            r, shape (m,); J, shape (m, len(free_kin)); the registration.
        """
        chunks = self.chunks()
        # One chain walk when one block holds every pose; else the registration's (no
        # twists) first, then each block's twists in turn.
        if poses is None or len(chunks) > 1:
            poses = self.poses(beta_kin, twists=len(chunks) == 1)
        reg = self.register(beta_kin, poses)
        R = reg.R
        N = self.data.n_poses
        k = self.n_kin if free_kin is None else len(free_kin)
        pc_m = (poses.p - reg.p_b_mean) @ R.T  # R* p'_b, (N, 3)
        u_m = self._axes(poses.R) @ R.T  # R* u_b, (N, nd, 3)
        r = self._whiten(np.concatenate([(pc_m + reg.p_m_mean)[:, None], u_m], axis=1))
        # J's rows first hold R* dp_b and R* du_b, pose-major; g = sum_i w_i c_i x a_i via
        # G[c, j, l] = sum_i c_i,c,j w_i a_i,l, summed over the blocks as the mean of R* dp_b is.
        J = np.empty((N, 1 + self.nd, 3, k))
        G = np.zeros((3 * k, 3))
        dp_mean = np.zeros(3 * k)
        a_points = self._a_weighted[:N]  # rows of _a_weighted: pose-major points, then pose-major axes
        a_dirs = self._a_weighted[N:].reshape(N, self.nd, 3)
        whole = poses if len(chunks) == 1 else None
        del poses  # the twists of one block at a time are alive beside J (of a single block: until its products)
        for rows in chunks:
            part = whole if whole is not None else self.poses(beta_kin, twists=True, rows=rows)
            whole = None
            blocks = self._reduced_blocks(part, R, u_m[rows], free_kin)
            del part
            n = blocks[0].shape[2]
            G += blocks[0].reshape(3 * k, n) @ a_points[rows]
            dp_mean += blocks[0].reshape(3 * k, n) @ self._mean_weights[rows]
            for a, block in enumerate(blocks):
                if a:
                    G += block.reshape(3 * k, n) @ a_dirs[rows, a - 1]
                J[rows, a] = np.transpose(block, (2, 0, 1))
        g = np.einsum("cal,ajl->cj", _LEVI_CIVITA, G.reshape(3, k, 3))  # g_c = G[c+1, :, c+2] - G[c+2, :, c+1]
        dphi = np.linalg.solve(reg.H, g)  # (3, k)
        for rows in chunks:  # in place, a block at a time: at 10^5 poses every (m, k) temporary is ~100 MB
            J[rows, 0] -= dp_mean.reshape(3, k)  # (weighted) mean over poses
            J[rows, 0] -= (_skew_rows(pc_m[rows]) @ dphi).reshape(-1, 3, k)
            for a in range(self.nd):
                J[rows, 1 + a] -= (_skew_rows(u_m[rows, a]) @ dphi).reshape(-1, 3, k)
        J = J.reshape(self.m, k)
        J /= self.sigma[:, None]
        return r, J, reg

    def _reduced_blocks(
        self, poses: ToolPoses, R: np.ndarray, u_m: np.ndarray, free_kin: np.ndarray | None
    ) -> list[np.ndarray]:
        """R* dp_b, then R* du_b per measured axis, of these poses: component-major (3, k, n).

        Args:
            poses: The block's tool poses with twists.
            R: The registration's rotation R*.
            u_m: The block's measured axes in {m}, R* u_b, shape (n, nd, 3).
            free_kin: Columns wanted (into beta_kin), or None for all.
        """
        omega, dp_b = poses.omega_c, poses.dp_c
        assert dp_b is not None  # twists=True
        if free_kin is not None:
            dp_b = dp_b[:, free_kin]
            omega = None if omega is None else omega[:, free_kin]
        n, k = dp_b.shape[2], dp_b.shape[1]
        blocks = [(R @ dp_b.reshape(3, -1)).reshape(3, k, n)]
        if self.nd:
            assert omega is not None  # axis twists are computed for PZ and T
            omega_m = (R @ omega.reshape(3, -1)).reshape(3, k, n)
            blocks += [cross0(omega_m, u_m[:, a].T[:, None, :]) for a in range(self.nd)]
        return blocks

    def _wmean(self, x: np.ndarray) -> np.ndarray:
        """Pose-weighted mean over the first axis."""
        assert self._w is not None
        return np.tensordot(self._mean_weights, x, axes=(0, 0))

    # --------------------------------------------------- finite differences
    @staticmethod
    def fd_step(beta: np.ndarray) -> np.ndarray:
        """Forward-difference step of thesis (2.19), with sign(0) taken as +1."""
        sign = np.where(beta < 0, -1.0, 1.0)
        return sign * np.maximum(1.0, np.abs(beta)) * SQRT_EPS

    @staticmethod
    def fd_jacobian(fun, beta: np.ndarray, free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The thesis' forward-difference Jacobian (2.14, 2.19) of a whitened residual.

        n+1 batched model evaluations, written column by column into one (m, n) array.
        Returns r and J = -(dr/dbeta) = df/dbeta / sigma. A column below
        :data:`FD_NOISE_COLUMN` of the largest is set to zero: forward differences of a
        residual the parameter does not move are rounding divided by the step (theta1 in the
        nested scheme, whose effect the registration absorbs: 2e-9 of the largest column on
        the AR-607 scene, against 1e-15 exact), which LM would scale to unit length and walk
        along (theta1 by 55-103 rad with ``--fix none``); a zero column it holds
        (:func:`calib.solvers._solve_damped`).
        """
        r0 = fun(beta)
        J = np.empty((r0.size, free.size))
        steps = CalibrationModel.fd_step(beta[free])
        for col, (j, step) in enumerate(zip(free, steps, strict=True)):
            b = beta.copy()
            b[j] += step
            J[:, col] = (r0 - fun(b)) / step
        norms = np.linalg.norm(J, axis=0)
        J[:, norms <= FD_NOISE_COLUMN * norms.max(initial=0.0)] = 0.0
        return r0, J
