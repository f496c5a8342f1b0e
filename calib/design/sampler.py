"""Feasible-pose sampler (thesis 7.1.3; docs/design.md, 5): random poses that satisfy every constraint.

Without a workspace box: joint values uniform within the (narrowed) limits, rejected
unless feasible. With one: tool-point targets uniform in the box, solved by a batched
damped-least-squares inverse kinematics on the prior model from uniform random starts
(the start also picks the redundant joints, e.g. IRISS' tool spin), then the same
rejection. With a ``[collision]`` check, :meth:`Constraints.satisfied` also rejects
self-colliding poses (the contact check runs on the poses that pass every other
constraint). The search gives up early (after :data:`EARLY_STOP_TRIES` tries) when the
acceptance rate so far would not find half the poses wanted within the whole budget of
:data:`MAX_BATCHES` batches, so infeasible constraints fail in seconds. Deterministic for a
given ``numpy.random.Generator`` state.
"""

from __future__ import annotations

import numpy as np

from calib.design.constraints import Constraints
from calib.design.errors import DesignError
from calib.design.information import Candidates, InformationModel
from calib.kinematics import tool_poses

IK_ITERATIONS = 60
IK_TOLERANCE_M = 1e-10
MAX_BATCHES = 200
EARLY_STOP_TRIES = 20_000  # after this many tries, stop once the acceptance rate cannot reach n in time


def _ik_batch(info: InformationModel, targets_b: np.ndarray, q0: np.ndarray, tool: np.ndarray, lo, hi) -> np.ndarray:
    """Joint values reaching base-frame tool-point targets, batched; unconverged rows are NaN.

    A row leaves the iteration once it is within :data:`IK_TOLERANCE_M` of its target (its
    later steps moved it by less than that), so the batch shrinks as the rows converge: ~30 %
    of the AR-607's random starts are done after 10 of the 60 steps.
    """
    robot = info.robot
    beta_kin = info.beta[:-6]
    q = q0.copy()
    lam2 = 1e-12
    active = np.arange(q.shape[0])
    err = np.full(q.shape[0], np.inf)
    for _ in range(IK_ITERATIONS):
        poses = tool_poses(robot, beta_kin, q[active], None, tool[active], joint_twists=True)
        e = targets_b[active] - poses.p
        err[active] = np.linalg.norm(e, axis=1)
        assert poses.omega_q is not None and poses.v_q is not None
        Jq = poses.point_derivative(poses.omega_q, poses.v_q)  # (n, 3, h)
        moving = err[active] > IK_TOLERANCE_M
        if not moving.all():
            active, e, Jq = active[moving], e[moving], Jq[moving]
            if not active.size:
                break
        A = Jq @ np.swapaxes(Jq, 1, 2) + lam2 * np.eye(3)[None]
        dq = (np.swapaxes(Jq, 1, 2) @ np.linalg.solve(A, e[:, :, None]))[:, :, 0]
        q[active] = np.clip(q[active] + dq, lo, hi)
    if active.size:  # the rows still moving after the last step
        err[active] = np.linalg.norm(targets_b[active] - tool_poses(robot, beta_kin, q[active], None, tool[active]).p,
                                     axis=1)
    q[err > IK_TOLERANCE_M] = np.nan
    return q


def _hopeless(count: int, tried: int, n: int, budget: int) -> bool:
    """Whether ``count`` feasible poses in ``tried`` tries project to fewer than n / 2 in ``budget`` tries."""
    return tried >= EARLY_STOP_TRIES and 2 * count * budget < n * tried


def sample_feasible(
    info: InformationModel,
    constraints: Constraints,
    n: int,
    rng: np.random.Generator,
    batch: int | None = None,
) -> Candidates:
    """n random feasible candidates (rigid model: tau = None).

    Args:
        info: Prior model (kinematics and T_cmm_base).
        constraints: The constraints every pose must satisfy.
        n: Number of poses wanted.
        rng: Random generator.
        batch: Poses tried per round (default max(4 n, 256)).

    Raises:
        DesignError: the constraints reject (nearly) every pose.
    """
    lo, hi = constraints.limits[:, 0], constraints.limits[:, 1]
    h = lo.size
    tools_allowed = np.array(constraints.tools, dtype=int)
    batch = batch or max(4 * n, 256)
    got: list[Candidates] = []
    count = tried = 0
    ws = constraints.workspace
    for _ in range(MAX_BATCHES):
        tool = tools_allowed[rng.integers(0, tools_allowed.size, batch)]
        q = rng.uniform(lo, hi, size=(batch, h))
        if ws is not None:
            t = rng.uniform(ws.min, ws.max, size=(batch, 3))
            if ws.frame == "cmm":
                T = np.linalg.inv(info.T_cmm_base)
                t = t @ T[:3, :3].T + T[:3, 3]
            q = _ik_batch(info, t, q, tool, lo, hi)
            ok = np.all(np.isfinite(q), axis=1)
            q, tool = q[ok], tool[ok]
        tried += batch
        if q.shape[0]:
            cand = Candidates(q, tool)
            keep = constraints.satisfied(q, info.features(cand))
            if keep.any():
                got.append(cand.subset(keep))
                count += int(keep.sum())
        if count >= n:
            return Candidates.concat(got).subset(np.arange(n))
        if _hopeless(count, tried, n, MAX_BATCHES * batch):
            break
    which = "workspace, tool angle, facing, joint limits" + (", self-collision" if constraints.collision else "")
    raise DesignError(
        f"{constraints.source}: found only {count} feasible poses of {n} wanted in {tried} random tries; "
        f"the constraints ({which}) reject nearly every pose at the prior model"
    )
