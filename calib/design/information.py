"""Fisher information of single poses (thesis 4.2-4.6, 7.2-7.3; docs/design.md).

For pose i with whitened model Jacobian ``J_i = V_y^-1/2 df_i/dbeta`` over the free
parameters and joint Jacobian ``X_i = V_y^-1/2 df_i/dq diag(joint_sigma)``, the
whitened error covariance is ``W_i = I + X_i X_i^T`` (V_e = V_y + J_x V_x J_x^T, 2.10)
and ``F_i = J_i^T W_i^-1 J_i = B_i^T B_i`` with ``B_i = L_i^-1 J_i``, ``L_i L_i^T = W_i``.
Everything is batched over poses with the exact Jacobians of :class:`calib.model.CalibrationModel`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from calib.data import Measurements
from calib.design.errors import DesignError
from calib.identifiability import joint_jacobian
from calib.kinematics import ToolPoses, tool_poses
from calib.model import CalibrationModel
from calib.parameters import ParameterLayout, transform_from_ct
from calib.robot import Robot


@dataclass(frozen=True)
class Candidates:
    """Joint configurations a design chooses from.

    Attributes:
        q: Encoder values, shape (N, h) [rad or m].
        tool: Tool index per pose, shape (N,).
        tau: Joint torques, shape (N, h) [N m or N], or None (rigid model, compliance
            columns are then zero).
    """

    q: np.ndarray
    tool: np.ndarray
    tau: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.q.shape[0])

    def subset(self, idx: np.ndarray) -> Candidates:
        """The candidates at the given indices (or boolean mask)."""
        return Candidates(self.q[idx], self.tool[idx], None if self.tau is None else self.tau[idx])

    @staticmethod
    def concat(parts: list[Candidates]) -> Candidates:
        taus = [p.tau for p in parts if p.tau is not None]
        tau = np.concatenate(taus) if len(taus) == len(parts) else None
        return Candidates(np.concatenate([p.q for p in parts]), np.concatenate([p.tool for p in parts]), tau)


@dataclass(frozen=True)
class PoseFeatures:
    """Modelled tool pose in the device frame {m} and the base frame {b}.

    Attributes:
        p_m, p_b: Tool point, shape (N, 3) [m].
        z_m, z_b: Tool z axis (unit), shape (N, 3).
    """

    p_m: np.ndarray
    z_m: np.ndarray
    p_b: np.ndarray
    z_b: np.ndarray


@dataclass(frozen=True)
class InformationModel:
    """Per-pose Fisher information at a prior parameter vector.

    Attributes:
        robot: The robot (its measurement kind and noise set V_y).
        beta: Prior parameter vector, full layout, shape (n_all,) [SI].
        free: Names of the free parameters (the FIM's rows and columns, layout order).
        joint_sigma: Encoder noise per joint, shape (h,) [rad or m], or None (V_x = 0).
        torques: Joint torques of candidates without their own, ``q (N, h) -> tau (N, h)``
            [N m or N] (:class:`calib.design.torques.GravityTorques`), or None (rigid).
    """

    robot: Robot
    beta: np.ndarray
    free: tuple[str, ...]
    joint_sigma: np.ndarray | None = None
    torques: Callable[[np.ndarray], np.ndarray] | None = None
    free_idx: np.ndarray = field(init=False, repr=False)
    T_cmm_base: np.ndarray = field(init=False, repr=False)
    _unchecked_models: dict[int, CalibrationModel] = field(init=False, repr=False, compare=False, default_factory=dict)

    def __post_init__(self):
        layout = ParameterLayout.for_robot(self.robot)
        beta = np.asarray(self.beta, dtype=float)
        if beta.shape != (layout.n,):
            raise DesignError(f"prior: expected {layout.n} parameters ({', '.join(layout.names)}), got {beta.shape}")
        if not np.all(np.isfinite(beta)):
            raise DesignError("prior: non-finite parameter value")
        if self.joint_sigma is not None:
            js = np.asarray(self.joint_sigma, dtype=float)
            if js.shape != (self.robot.n_joints,) or np.any(js < 0) or not np.all(np.isfinite(js)):
                raise DesignError(
                    f"joint_sigma: expected {self.robot.n_joints} non-negative numbers [rad or m], got {js.tolist()}"
                )
            object.__setattr__(self, "joint_sigma", js)
        object.__setattr__(self, "beta", beta)
        object.__setattr__(self, "free", tuple(self.free))
        object.__setattr__(self, "free_idx", layout.indices(self.free))
        object.__setattr__(self, "T_cmm_base", transform_from_ct(beta[-6:], self.robot.measurement.euler))

    @property
    def n(self) -> int:
        """Number of free parameters."""
        return len(self.free)

    @property
    def rows(self) -> int:
        """Residual rows per pose (3 per position, 3 per measured axis)."""
        return 3 + 3 * {"P": 0, "PZ": 1, "T": 3}[self.robot.measurement.kind]

    @property
    def effective_rank(self) -> int:
        """Effective dimension r of one measurement (Table 5.3)."""
        return self.robot.measurement.effective_dimension

    def _model(self, cand: Candidates, check: bool = True) -> CalibrationModel:
        """The measurement model of the candidates, with placeholder measurements (only
        its Jacobians are used).

        With ``check`` False it is a cached model of ``cand.n`` placeholder poses: given
        the tool poses, its Jacobians read nothing of its data but the number of poses,
        so the point-by-point search's inner loop does not build a model per call.
        """
        if check:
            return self._build_model(cand, check=True)
        model = self._unchecked_models.get(cand.n)
        if model is None:
            placeholder = Candidates(np.zeros((cand.n, self.robot.n_joints)), np.zeros(cand.n, dtype=int))
            model = self._unchecked_models[cand.n] = self._build_model(placeholder, check=False)
        return model

    def _build_model(self, cand: Candidates, check: bool) -> CalibrationModel:
        N = cand.n
        nd = (self.rows - 3) // 3
        dirs = np.zeros((N, nd, 3))
        dirs[..., 2] = 1.0
        if nd == 3:
            dirs[:, 0] = [1.0, 0.0, 0.0]
            dirs[:, 1] = [0.0, 1.0, 0.0]
        data = Measurements(cand.q, cand.tau, cand.tool, np.zeros((N, 3)), dirs, source="<design candidates>")
        return CalibrationModel(self.robot, data, check=check)

    def blocks(self, cand: Candidates) -> np.ndarray:
        """Whitened Jacobian blocks B_i = W_i^-1/2 J_i, shape (N, rows, n); F_i = B_i^T B_i."""
        return self.blocks_and_features(cand)[0]

    def blocks_and_features(self, cand: Candidates, check: bool = True) -> tuple[np.ndarray, PoseFeatures]:
        """:meth:`blocks` and :meth:`features` from one evaluation of the chain.

        Args:
            cand: The poses.
            check: Validate them; the point-by-point search's inner loop passes False (its
                poses are a validated start moved within the joint limits).
        """
        model = self._model(cand, check)
        encoder_noise = self.joint_sigma is not None and bool(np.any(self.joint_sigma > 0))
        tau = self.torques(cand.q) if cand.tau is None and self.torques is not None else cand.tau
        poses = tool_poses(self.robot, self.beta[: model.n_kin], cand.q, tau, cand.tool, parameter_twists=True,
                           axis_twists=model.nd > 0, joint_twists=encoder_noise)
        _, J = model.jacobian(self.beta, self.free_idx, poses)
        B = J.reshape(cand.n, self.rows, self.n)
        features = self._features(poses)
        if not encoder_noise:
            return B, features
        assert self.joint_sigma is not None
        X = (joint_jacobian(model, self.beta, poses) / model.sigma[:, None]).reshape(cand.n, self.rows, -1)
        X = X * self.joint_sigma[None, None, :]
        W = np.eye(self.rows)[None] + X @ np.swapaxes(X, 1, 2)
        L = np.linalg.cholesky(W)
        return np.linalg.solve(L, B), features

    def fim(self, cand: Candidates) -> np.ndarray:
        """Per-pose Fisher information F_i, shape (N, n, n)."""
        B = self.blocks(cand)
        return np.einsum("nri,nrj->nij", B, B)

    def features(self, cand: Candidates) -> PoseFeatures:
        """Modelled tool point and z axis at the prior, in {m} and {b}."""
        model = self._model(cand)
        return self._features(model.poses(self.beta[: model.n_kin]))

    def _features(self, poses: ToolPoses) -> PoseFeatures:
        T = self.T_cmm_base
        z_b = poses.R[:, :, 2]
        return PoseFeatures(poses.p @ T[:3, :3].T + T[:3, 3], z_b @ T[:3, :3].T, poses.p, z_b)
