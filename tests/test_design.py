"""Optimal experiment design (calib.design, fkcal design; docs/design.md)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from conftest import random_robot
from scipy.spatial.transform import Rotation

from calib.data import Measurements
from calib.design import (
    Candidates,
    Constraints,
    Criterion,
    DesignError,
    InformationModel,
    SingularDesignError,
    Spread,
    clip,
    clip_slope,
    constraints_from_dict,
    d_efficiency,
    design,
    efficient_rounding,
    exact_design,
    load_constraints,
    load_pool,
    log_det,
    reference_scale,
    resolve_fixed,
    sample_feasible,
    solve_relaxed,
)
from calib.design.criteria import sensitivities, value
from calib.design.relaxed import _line_search_a, _line_search_d
from calib.errors import CalibError
from calib.identifiability import joint_jacobian
from calib.model import CalibrationModel
from calib.parameters import ParameterLayout, nominal_vector
from calib.robot import Joint, MeasurementSpec, Robot, Tool, load_robot, robot_to_toml
from fkcal.cli.design import register

ROOT = Path(__file__).resolve().parents[1]
IRISS_FIXED = ("d1", "theta1", "a2", "theta3", "d4", "theta4")
IRISS_JOINT_SIGMA = np.array([np.radians(4.5e-4), np.radians(4.5e-4), 7e-8, np.radians(0.09)])


def _iriss_prior(robot: Robot) -> np.ndarray:
    dev = tomllib.loads((ROOT / "scenes/iriss/world.toml").read_text())["device"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler(robot.measurement.euler, dev["euler_angles"]).as_matrix()
    T[:3, 3] = dev["xyz"]
    return nominal_vector(robot, T)


@pytest.fixture(scope="module")
def iriss():
    robot = load_robot(ROOT / "scenes/iriss/robot.toml")
    beta = _iriss_prior(robot)
    con = load_constraints(ROOT / "scenes/iriss/design.toml", robot)
    free = [n for n in ParameterLayout.for_robot(robot).names if n not in IRISS_FIXED]
    info = InformationModel(robot, beta, free, np.array(con.joint_sigma))
    return robot, beta, con, info


@pytest.fixture(scope="module")
def iriss_pool(iriss):
    robot, beta, con, info = iriss
    return sample_feasible(info, con, 3000, np.random.default_rng(7))


def _fim(info: InformationModel, cand: Candidates) -> np.ndarray:
    B = info.blocks(cand)
    return np.einsum("kri,krj->ij", B, B)


# ------------------------------------------------------------------ information
@pytest.mark.parametrize("kind", ["P", "PZ", "T"])
def test_fim_sum_equals_stacked_problem(rng, kind):
    robot = random_robot(rng, kind=kind)
    layout = ParameterLayout.for_robot(robot)
    beta = nominal_vector(robot)
    beta[-6:] = [0.3, -0.2, 0.5, 0.4, -0.3, 0.2]
    N = 7
    q = rng.uniform(*robot.joint_limits.T, size=(N, robot.n_joints))
    tau = rng.normal(0, 5, (N, robot.n_joints))
    tool = rng.integers(0, len(robot.tools), N)
    cand = Candidates(q, tool, tau)
    js = rng.uniform(1e-5, 1e-4, robot.n_joints)
    free = [n for k, n in enumerate(layout.names) if k % 3 != 1]
    info = InformationModel(robot, beta, free, js)
    F_sum = info.fim(cand).sum(axis=0)
    # The stacked problem, independently: F = J^T V_e^-1 J with V_e = V_y + J_x V_x J_x^T (2.10).
    nd = {"P": 0, "PZ": 1, "T": 3}[kind]
    dirs = np.broadcast_to(np.eye(3)[[2] if nd == 1 else list(range(nd))], (N, nd, 3)).copy()
    model = CalibrationModel(robot, Measurements(q, tau, tool, np.zeros((N, 3)), dirs))
    _, Jw = model.jacobian(beta, layout.indices(free))
    J = Jw * model.sigma[:, None]
    Jx = joint_jacobian(model, beta)
    Ve = np.diag(model.sigma**2)
    rows = 3 + 3 * nd
    for i in range(N):
        s = slice(i * rows, (i + 1) * rows)
        Ve[s, s] += Jx[s] @ np.diag(js**2) @ Jx[s].T
    F_stacked = J.T @ np.linalg.solve(Ve, J)
    assert np.max(np.abs(F_sum - F_stacked)) <= 1e-10 * np.max(np.abs(F_stacked))
    # And without encoder noise, J^T V_y^-1 J.
    info0 = InformationModel(robot, beta, free)
    np.testing.assert_allclose(info0.fim(cand).sum(axis=0), Jw.T @ Jw, rtol=1e-12, atol=1e-12 * np.abs(Jw.T @ Jw).max())


def _scaled_robot(robot: Robot, s: float) -> Robot:
    joints = tuple(
        dataclasses.replace(
            j,
            d=j.d * s,
            a=j.a * s,
            b=None if j.b is None else j.b * s,
            limits=tuple(v * s for v in j.limits) if j.kind == "prismatic" else j.limits,
        )
        for j in robot.joints
    )
    tools = []
    for t in robot.tools:
        T = t.T_flange_tool.copy()
        T[:3, 3] *= s
        tools.append(Tool(t.name, T))
    m = dataclasses.replace(robot.measurement, sigma_p=robot.measurement.sigma_p * s)
    return Robot(robot.name, joints, tuple(tools), m)


def test_ranking_does_not_change_with_units(rng):
    """The same robot in m and in mm: D differences, and scaled A and E values, agree."""
    robot_m = random_robot(rng, kinds="RRPRRR", compliance=False, kind="PZ")
    robot_mm = _scaled_robot(robot_m, 1000.0)
    out = {}
    fixed = None
    for name, robot, s in (("m", robot_m, 1.0), ("mm", robot_mm, 1000.0)):
        beta = nominal_vector(robot)
        beta[-6:] = [0.3 * s, -0.2 * s, 0.5 * s, 0.4, -0.3, 0.2]
        layout = ParameterLayout.for_robot(robot)
        r = np.random.default_rng(3)
        lim = robot.joint_limits
        designs = [Candidates(r.uniform(*lim.T, size=(12, 6)), np.zeros(12, dtype=int)) for _ in range(2)]
        ref = Candidates(np.concatenate([d.q for d in designs]), np.zeros(24, dtype=int))
        fixed = resolve_fixed(robot, beta, ref, "auto", None) if fixed is None else fixed  # the m robot's
        info = InformationModel(robot, beta, [n for n in layout.names if n not in fixed])
        d = reference_scale(info.blocks(ref))
        Fs = [_fim(info, c) / np.outer(d, d) for c in designs]
        out[name] = (
            [float(log_det(_fim(info, c))) for c in designs],
            [float(value(F, Criterion.A)) for F in Fs],
            [float(value(F, Criterion.E)) for F in Fs],
        )
    (ld_m, a_m, e_m), (ld_mm, a_mm, e_mm) = out["m"], out["mm"]
    assert ld_m[0] - ld_m[1] == pytest.approx(ld_mm[0] - ld_mm[1], rel=1e-7, abs=1e-7)
    assert (ld_m[0] > ld_m[1]) == (ld_mm[0] > ld_mm[1])
    assert ld_m[0] != pytest.approx(ld_mm[0], abs=1.0)  # raw log det does move with units
    np.testing.assert_allclose(a_m, a_mm, rtol=1e-7)
    np.testing.assert_allclose(e_m, e_mm, rtol=1e-7)


def test_too_few_points_is_singular(iriss):
    robot, beta, con, info = iriss
    n_min = math.ceil(info.n / info.effective_rank)
    assert n_min == 4  # 18 free parameters, r = 5 (PZ, Table 5.3)
    for method in ("pool", "point"):
        with pytest.raises(SingularDesignError, match="N_min"):
            design(robot, n_min - 1, method=method, constraints=con, prior=beta, fix=IRISS_FIXED, pool_size=300)
    # Without fixing the unidentifiable parameters the information is singular for any N.
    with pytest.raises(SingularDesignError, match="singular"):
        design(robot, 20, method="pool", constraints=con, prior=beta, fix="none", pool_size=300)


# ------------------------------------------------------------------ relaxed problem
def _polynomial_blocks(deg: int, m: int = 201) -> tuple[np.ndarray, np.ndarray]:
    x = np.linspace(-1, 1, m)
    return x, np.stack([x**k for k in range(deg + 1)], axis=1)[:, None, :]


@pytest.mark.parametrize(
    "deg, support, weights",
    [(1, [-1.0, 1.0], [0.5, 0.5]), (2, [-1.0, 0.0, 1.0], [1 / 3, 1 / 3, 1 / 3])],
)
def test_relaxed_finds_known_d_optimum(deg, support, weights):
    """y = a + b x (and + c x^2) on [-1, 1]: equal weights at -1, 1 (and 0), Kiefer-Wolfowitz."""
    x, B = _polynomial_blocks(deg)
    res = solve_relaxed(B, Criterion.D, tol=1e-6)
    assert res.converged
    on = res.weights > 1e-3
    np.testing.assert_allclose(x[on], support, atol=1e-12)
    np.testing.assert_allclose(res.weights[on], weights, atol=1e-3)
    F = np.einsum("m,mri,mrj->ij", res.weights, B, B)
    d = np.einsum("mri,ij,mrj->m", B, np.linalg.inv(F), B)
    assert d.max() <= (deg + 1) * (1 + 1e-3)


def test_relaxed_a_and_e_known_optima():
    """Quadratic regression on [-1, 1]: A-optimal weights 1/4, 1/2, 1/4; E-optimal 1/5, 3/5, 1/5."""
    x, B = _polynomial_blocks(2)
    for crit, w in ((Criterion.A, [0.25, 0.5, 0.25]), (Criterion.E, [0.2, 0.6, 0.2])):
        res = solve_relaxed(B, crit, tol=1e-6)
        on = res.weights > 1e-3
        np.testing.assert_allclose(x[on], [-1, 0, 1], atol=1e-12)
        np.testing.assert_allclose(res.weights[on], w, atol=1e-3)


def test_relaxed_e_certified_where_lambda_min_is_repeated():
    """Trigonometric regression (1, cos x, sin x, cos 2x, sin 2x) on 360 angles: lambda_min <= 1/2
    for every design (cos^2 + sin^2 = 1 per frequency) and a uniform design on 8 angles reaches it,
    with lambda_min four times repeated. The single-eigenvector sensitivity certifies nothing
    there (gap ~1 after 5000 iterations); the dual matrix does."""
    x = np.radians(np.arange(360.0))
    B = np.stack([np.ones_like(x), np.cos(x), np.sin(x), np.cos(2 * x), np.sin(2 * x)], axis=1)[:, None, :]
    res = solve_relaxed(B, Criterion.E, tol=1e-6)
    assert res.converged and res.gap <= 1e-6
    lam = np.linalg.eigvalsh(np.einsum("m,mri,mrj->ij", res.weights, B, B))
    assert lam[0] <= 0.5 + 1e-12  # no design beats the bound
    assert lam[0] >= 0.5 * (1 - 1e-6)  # the optimum, to the certified gap
    assert np.all(lam[:4] <= 0.5 * (1 + 1e-5))  # repeated
    assert abs(res.weights.sum() - 1) < 1e-12 and res.weights.min() >= 0


def test_e_certificate_bounds_every_design():
    """U = max_i tr(E F_i) for a unit-trace E >= 0 bounds lambda_min of every unit-weight design."""
    from calib.design.eoptimal import certificate

    rng = np.random.default_rng(5)
    B = rng.normal(size=(40, 3, 6))
    F_all = np.einsum("mri,mrj->mij", B, B)
    for _ in range(50):
        G = rng.normal(size=(6, 6))
        E = G @ G.T / np.trace(G @ G.T)
        w = rng.dirichlet(np.ones(40))
        lam, upper = certificate(np.tensordot(w, F_all, 1), E, B)
        assert lam <= upper * (1 + 1e-12)
    res = solve_relaxed(B, Criterion.E, tol=1e-8)
    lam_opt = np.linalg.eigvalsh(res.F)[0]
    for _ in range(200):  # random designs never beat the certified optimum by more than its gap
        w = rng.dirichlet(np.ones(40) * 0.3)
        assert np.linalg.eigvalsh(np.tensordot(w, F_all, 1))[0] <= lam_opt * (1 + res.gap) + 1e-15


def test_d_line_search_maximizes_log_det_without_overshooting():
    """The Newton line search of the vertex and pairwise steps: the step it returns is where
    the slope of log det(F + t D) reaches zero (to float resolution), never beyond it, and
    it takes the bound when the maximum lies past it."""
    for F, D, t_max in _line_search_cases(np.random.default_rng(7), 300):
        t = _line_search_d(F, D, t_max)
        mu = scipy.linalg.eigh(D, F, eigvals_only=True)
        slope = float(np.sum(mu / (1 + t * mu)))  # d/dt log det(F + t D)
        scale = float(np.sum(np.abs(mu / (1 + t * mu))))
        assert 0.0 <= t <= t_max
        if t > 0:  # log det rose up to t: not past the maximum
            assert slope >= -1e-13 * scale
        if t < t_max:  # log det does not rise beyond t: the maximum (t = 0: log det falls from the start)
            assert slope <= 1e-12 * scale
        if 0 < t < t_max:  # an interior maximum, found to float resolution
            t_beyond = t * (1 + 1e-9)
            assert np.sum(mu / (1 + t_beyond * mu)) < 0


def _line_search_cases(rng, count: int, n: int = 12):
    """(F, D, t_max) of the relaxed solver's steps: towards a vertex, a pairwise exchange, a near-singular end."""
    for _ in range(count):
        B = rng.normal(size=(30, 3, n)) * np.logspace(0, 3, n)
        F_all = np.einsum("mri,mrj->mij", B, B)
        w = rng.dirichlet(np.ones(30))
        F = np.tensordot(w, F_all, 1)
        j, k = rng.integers(30, size=2)
        yield from ((F, F_all[j] - F, 1 - 1e-12), (F, F_all[j] - F_all[k], float(w[k])), (F, 1e-6 * F_all[j] - F, 0.5))


def test_a_line_search_minimizes_the_trace_without_overshooting():
    """The A criterion's exact line search (one generalized eigendecomposition; bisection on the slope
    took ~40 factorizations a search, and a 100-candidate IRISS design 7 minutes): the step is where
    d/dt tr (F + t D)^-1, computed directly, reaches zero, never beyond, and no grid point does better."""
    for F, D, t_max in _line_search_cases(np.random.default_rng(8), 200):
        t = _line_search_a(F, D, t_max)
        assert 0.0 <= t <= t_max
        scale = float(np.sum(np.abs(np.linalg.inv(F + t * D) @ D)) * _trace_along(F, D, t))
        if t > 0:
            assert _trace_slope(F, D, t) <= 1e-9 * scale
        if t < t_max:
            assert _trace_slope(F, D, t) >= -1e-9 * scale
        grid = [s for s in np.linspace(0, t_max, 41) if np.linalg.eigvalsh(F + s * D)[0] > 0]
        assert _trace_along(F, D, t) <= min(_trace_along(F, D, s) for s in grid) * (1 + 1e-9)


def _trace_along(F, D, t):
    return float(np.trace(np.linalg.inv(F + t * D)))


def _trace_slope(F, D, t):
    """d/dt tr (F + t D)^-1 = -tr((F + t D)^-2 D)."""
    Fi = np.linalg.inv(F + t * D)
    return -float(np.sum((Fi @ Fi) * D))


def test_relaxed_kiefer_wolfowitz_on_iriss(iriss, iriss_pool):
    robot, beta, con, info = iriss
    B = info.blocks(iriss_pool)
    d = reference_scale(B)
    res = solve_relaxed(B / d, Criterion.D)
    assert abs(res.weights.sum() - 1) < 1e-12 and res.weights.min() >= 0
    F = np.einsum("m,mri,mrj->ij", res.weights, B, B)  # unscaled, unit total weight
    sens = np.einsum("mri,ij,mrj->m", B, np.linalg.inv(F), B)
    assert sens.max() <= info.n * (1 + 1e-3)
    assert np.dot(res.weights, sens) == pytest.approx(info.n, rel=1e-9)


def test_relaxed_agrees_with_interior_point(iriss, iriss_pool):
    cp = pytest.importorskip("cvxpy")
    pytest.importorskip("clarabel")
    robot, beta, con, info = iriss
    B = info.blocks(iriss_pool.subset(np.arange(300)))
    Bs = B / reference_scale(B)
    ours = solve_relaxed(Bs, Criterion.D, tol=1e-6)
    F_all = np.einsum("mri,mrj->mij", Bs, Bs)
    w = cp.Variable(F_all.shape[0], nonneg=True)
    F = sum(w[i] * F_all[i] for i in range(F_all.shape[0]))
    prob = cp.Problem(cp.Maximize(cp.log_det(F)), [cp.sum(w) == 1])
    prob.solve(solver=cp.CLARABEL)
    # Our gap 1e-6 bounds the log det shortfall by n * gap; the IPM's own tolerance is ~1e-8.
    assert -ours.value == pytest.approx(prob.value, abs=info.n * 1e-6 + 1e-6)
    assert -ours.value >= prob.value - 1e-6


# ------------------------------------------------------------------ exact designs
def test_efficient_rounding():
    counts = efficient_rounding(np.array([0.5, 0.3, 0.2, 0.0]), 10)
    assert counts.tolist() == [5, 3, 2, 0]
    counts = efficient_rounding(np.array([1 / 3, 1 / 3, 1 / 3]), 7)
    assert counts.sum() == 7 and counts.min() == 2


def test_pool_design_keeps_98_percent_d_efficiency(iriss, iriss_pool):
    robot, beta, con, info = iriss
    B = info.blocks(iriss_pool)
    Bs = B / reference_scale(B)
    rel = solve_relaxed(Bs, Criterion.D)
    N = 20
    idx = exact_design(Bs, rel.weights, N)
    assert len(set(idx.tolist())) == N
    eff = d_efficiency(np.einsum("kri,krj->ij", Bs[idx], Bs[idx]), N * rel.F)
    print(f"IRISS pool N=20 of 3000: D-efficiency {eff:.4f}, KW gap {rel.gap:.2e}")
    assert 0.98 <= eff <= 1.0 + 1e-9


# ------------------------------------------------------------------ point-by-point
@pytest.mark.parametrize("N", [10, 20])
def test_pointwise_iriss_feasible_and_beats_random(iriss, N):
    robot, beta, con, info = iriss
    res = design(robot, N, method="point", constraints=con, prior=beta, fix=IRISS_FIXED, seed=1)
    assert res.free == info.free and len(res.constraints_satisfied) == N
    feat = info.features(res.poses)
    g = con.evaluate(res.poses.q, feat)
    assert g.min() >= 0.0 and all(res.constraints_satisfied)
    # log det against the best of 100 random feasible N-designs (7.1.3's random points).
    rand = sample_feasible(info, con, 100 * N, np.random.default_rng(99))
    best = max(float(log_det(_fim(info, rand.subset(np.arange(k * N, (k + 1) * N))))) for k in range(100))
    assert res.log_det > best
    lo, hi = np.array(con.workspace.min), np.array(con.workspace.max)
    face = np.min(np.minimum(feat.p_m - lo, hi - feat.p_m), axis=1) <= 3e-4
    print(f"IRISS point-by-point N={N}: log det {res.log_det:.3f} vs best random {best:.3f}; "
          f"{face.mean():.0%} within 0.3 mm of a cube face")
    assert face.mean() >= 0.5  # Figure 7.4: the points gather at the faces


def test_design_is_deterministic(iriss):
    robot, beta, con, info = iriss
    a = design(robot, 6, method="point", constraints=con, prior=beta, fix=IRISS_FIXED, seed=4)
    b = design(robot, 6, method="point", constraints=con, prior=beta, fix=IRISS_FIXED, seed=4)
    assert a.to_json() == b.to_json()


def test_exchange_passes_only_lower_the_criterion(iriss):
    """--exchange-passes re-optimizes every pose after the search; it starts from the plain
    design (the same seed's) and replaces a pose only by a better one."""
    robot, beta, con, info = iriss
    kw = dict(method="point", constraints=con, prior=beta, fix=IRISS_FIXED, seed=0, pool_size=30)
    plain = design(robot, 6, **kw)
    ex = design(robot, 6, exchange_passes=2, **kw)
    assert plain.exchange_passes == 0 and plain.exchange_gain == 0.0
    assert 1 <= ex.exchange_passes <= 2 and ex.exchange_gain > 0.05  # 6 poses from a 30-pose screen: a poor start
    assert ex.value == pytest.approx(plain.value - ex.exchange_gain, abs=1e-9)
    ld = float(log_det(_fim(info, ex.poses)))
    assert ld == pytest.approx(ex.log_det, abs=1e-9) and ld > plain.log_det
    assert con.evaluate(ex.poses.q, info.features(ex.poses)).min() >= 0.0 and all(ex.constraints_satisfied)
    doc = ex.to_json()
    assert doc["exchange_passes"] == ex.exchange_passes and doc["exchange_gain"] == ex.exchange_gain
    assert design(robot, 6, exchange_passes=2, **kw).to_json() == doc  # deterministic


@pytest.mark.parametrize("passes", [-1, True, 1.5, 101])
def test_exchange_passes_bad_values(iriss, passes):
    robot, beta, con, info = iriss
    with pytest.raises(DesignError, match="exchange_passes"):
        design(robot, 6, method="point", constraints=con, prior=beta, fix=IRISS_FIXED, exchange_passes=passes)


def test_exchange_passes_are_the_point_method_s(tmp_path, iriss, iriss_pool):
    robot, beta, con, info = iriss
    with pytest.raises(DesignError, match="point method only"):
        design(robot, 6, method="pool", pool=iriss_pool, prior=beta, fix=IRISS_FIXED, exchange_passes=1)
    assert "exchange_passes" not in design(robot, 6, method="pool", pool=iriss_pool.subset(np.arange(200)),
                                           prior=beta, fix=IRISS_FIXED).to_json()
    (tmp_path / "robot.toml").write_text(robot_to_toml(robot))
    (tmp_path / "pool.csv").write_text("q1,q2,q3,q4\n0,0,0.01,0\n")
    p = _parser()
    base = ["design", "--robot", str(tmp_path / "robot.toml"), "--n", "5", "--out", str(tmp_path / "o.csv"),
            "--pool", str(tmp_path / "pool.csv")]
    a = p.parse_args(base + ["--exchange-passes", "2"])  # --pool: the pool method by default
    with pytest.raises(CalibError, match="--exchange-passes: applies to --method point only"):
        a.func(a)
    a = p.parse_args(base + ["--exchange-passes", "101", "--method", "point"])
    with pytest.raises(DesignError, match="--exchange-passes: 101; expected at most 100"):
        a.func(a)
    with pytest.raises(SystemExit):
        p.parse_args(base + ["--exchange-passes", "-1"])
    assert not (tmp_path / "o.csv").exists()


# ------------------------------------------------------------------ spread term
def test_clip_is_c1():
    a, r = 1.3e-3, 2e-4
    x = np.linspace(0.5e-3, 2e-3, 20001)
    c, dc = clip(x, a, r), clip_slope(x, a, r)
    assert np.all(c <= a) and np.all(c <= x + 1e-18)
    np.testing.assert_allclose(c[x <= a - r / 2], x[x <= a - r / 2])
    np.testing.assert_allclose(c[x >= a + r / 2], a)
    h = 1e-9
    for k in (a - r / 2, a + r / 2):  # value and slope continuous at both knots
        assert clip(k - h, a, r) == pytest.approx(clip(k + h, a, r), abs=3 * h)
        assert clip_slope(k - h, a, r) == pytest.approx(clip_slope(k + h, a, r), abs=1e-4)
    num = np.gradient(c, x)
    assert np.max(np.abs(num[1:-1] - dc[1:-1])) < 1e-3  # the slope is the derivative
    assert np.max(np.abs(np.diff(dc))) < 1e-3  # and it never jumps


def test_spread_term_value():
    sp = Spread(3, 0.04, 1.3e-3, 2e-4)
    q = np.array([0.0, 2e-3])  # std 1e-3 < a - r/2: unclipped
    assert float(sp.term(q)) == pytest.approx(-0.04 * math.log(1e-3))
    assert float(sp.term(np.array([0.0, 1.0]))) == pytest.approx(-0.04 * math.log(1.3e-3))
    assert np.isinf(sp.term(np.zeros(3)))


PARTIAL_FIXED = tuple(
    "d1 theta1 a1 alpha1 d2 theta2 a2 alpha2 theta3 d4 theta4 ct_x ct_y ct_z ct_r1 ct_r2 ct_r3".split()
)


def test_spread_term_widens_joint_3(iriss):
    """7.2.2 / Figure 7.11: the partial-calibration D-optimum bunches q3; the spread term
    lifts sigma(q3) to the clip's saturation band [sigma_th - r/2, sigma_th + r/2]."""
    robot, beta, _, _ = iriss
    con = load_constraints(ROOT / "scenes/iriss/design-partial.toml", robot)
    plain = dataclasses.replace(con, spread=None)
    N = 24
    free = [n for n in ParameterLayout.for_robot(robot).names if n not in PARTIAL_FIXED]
    info = InformationModel(robot, beta, free, np.array(con.joint_sigma))
    rand = sample_feasible(info, plain, 100 * N, np.random.default_rng(5)).q[:, 2].reshape(100, N)
    sigma_random = float(np.median(rand.std(axis=1)))
    kw = dict(method="point", prior=beta, fix=PARTIAL_FIXED, seed=2)
    without = design(robot, N, constraints=plain, **kw)
    with_term = design(robot, N, constraints=con, **kw)
    s0, s1 = without.poses.q[:, 2].std(), with_term.poses.q[:, 2].std()
    sp = con.spread
    print(
        f"sigma(q3) N={N}: random {sigma_random * 1e3:.3f} mm, D-optimal {s0 * 1e3:.3f} mm "
        f"({s0 / sigma_random:.2f}x), with the 7.7 term {s1 * 1e3:.3f} mm ({s1 / sigma_random:.2f}x)"
    )
    assert s0 < 0.5 * sigma_random
    assert sp.sigma_th - sp.r / 2 - 1e-6 <= s1 <= sp.sigma_th + sp.r / 2 + 1e-6
    assert all(with_term.constraints_satisfied)
    # The price in information is small (the D-criterion is nearly flat in q3).
    assert with_term.log_det > without.log_det - 0.5
    # With the threshold at the random designs' spread (less the margin), the term matches it.
    tuned = dataclasses.replace(con, spread=Spread(3, sp.h, sigma_random - sp.r / 2, sp.r))
    s2 = design(robot, N, constraints=tuned, **kw).poses.q[:, 2].std()
    assert 0.9 <= s2 / sigma_random <= 1.1


# ------------------------------------------------------------------ design.toml
def test_design_toml_rejects_unknown_and_bad_keys(iriss):
    robot = iriss[0]
    with pytest.raises(DesignError, match="unknown key 'cube'"):
        constraints_from_dict({"cube": {}}, robot, "d.toml")
    with pytest.raises(DesignError, match=r"workspace: unknown key 'centre'"):
        constraints_from_dict({"workspace": {"centre": [0, 0, 0]}}, robot, "d.toml")
    with pytest.raises(DesignError, match="workspace.frame"):
        constraints_from_dict({"workspace": {"frame": "world", "min": [0, 0, 0], "max": [1, 1, 1]}}, robot)
    with pytest.raises(DesignError, match=r"joints.limits\[2\].*exceeds"):
        constraints_from_dict({"joints": {"limits": [[-1, 1], [-1, 1], [0.0, 0.03], [-1, 1]]}}, robot)
    with pytest.raises(DesignError, match="format"):
        constraints_from_dict({"format": 2}, robot)
    with pytest.raises(DesignError, match="spread.joint"):
        constraints_from_dict({"spread": {"joint": 9, "h": 0.04, "sigma_th": 1e-3, "r": 1e-4}}, robot)
    c = constraints_from_dict({"format": 1, "joints": {"limits": [[-1, 1], [-1, 1], [0.006, 0.02], [-1, 1]]}}, robot)
    assert c.limits[2].tolist() == [0.006, 0.02]


def test_scene_design_files_match_the_worlds(iriss):
    robot = iriss[0]
    con = iriss[2]
    exp = tomllib.loads((ROOT / "scenes/iriss/world.toml").read_text())["experiment"]
    c, h = np.array(exp["cube_center_m"]), exp["cube_size_m"] / 2
    np.testing.assert_allclose(con.workspace.min, c - h, atol=1e-15)
    np.testing.assert_allclose(con.workspace.max, c + h, atol=1e-15)
    assert con.tool_angle.min_deg == exp["phi_th_deg"] and con.workspace.frame == "cmm"
    partial = load_constraints(ROOT / "scenes/iriss/design-partial.toml", robot)
    assert partial.spread == Spread(3, 0.04, 1.3e-3, 2e-4)
    ar = load_robot(ROOT / "scenes/ar607/robot.toml")
    ar_con = load_constraints(ROOT / "scenes/ar607/design.toml", ar)
    acc = tomllib.loads((ROOT / "scenes/ar607/world.toml").read_text())["device"]["acceptance_deg"]
    assert ar_con.facing.max_deg == acc - 1.0  # a degree inside: the truth turns the SMR off the prior's pose


def test_ar607_pool_design_faces_the_tracker():
    """The facing cone (SMR acceptance of sim/devices.py) holds at every designed pose."""
    robot = load_robot(ROOT / "scenes/ar607/robot.toml")
    dev = tomllib.loads((ROOT / "scenes/ar607/world.toml").read_text())["device"]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler(robot.measurement.euler, dev["euler_angles"]).as_matrix()
    T[:3, 3] = dev["xyz"]
    beta = nominal_vector(robot, T)
    con = load_constraints(ROOT / "scenes/ar607/design.toml", robot)
    res = design(robot, 27, method="pool", constraints=con, prior=beta, pool_size=400, seed=0)
    assert all(res.constraints_satisfied) and res.kw_gap <= 1e-3 and res.d_efficiency > 0.9
    info = InformationModel(robot, beta, res.free)
    feat = info.features(res.poses)
    # Independently: the opening (tool z) against the beam to the tracker, in the base frame.
    tracker_b = np.linalg.inv(T)[:3, 3]
    beam = tracker_b - feat.p_b
    cosang = np.sum(feat.z_b * beam, axis=1) / np.linalg.norm(beam, axis=1)
    assert np.all(cosang >= np.cos(np.radians(dev["acceptance_deg"])))
    assert np.all((feat.p_b[:, 2] >= 0.05) & (feat.p_b[:, 2] <= 0.75))
    assert {"C1", "C2"} <= set(res.fixed)  # generated poses carry no torques


# ------------------------------------------------------------------ CLI, other robots
def _parser():
    p = argparse.ArgumentParser()
    register(p.add_subparsers())
    return p


def _write_pool(path: Path, robot: Robot, rng, n: int, tau: bool) -> None:
    h = robot.n_joints
    q = rng.uniform(*robot.joint_limits.T, size=(n, h))
    cols = [f"q{i}" for i in range(1, h + 1)] + ["tool"] + ([f"tau{i}" for i in range(1, h + 1)] if tau else [])
    lines = [",".join(cols + ["note"])]
    for k in range(n):
        row = [repr(float(v)) for v in q[k]] + [str(int(rng.integers(0, len(robot.tools))))]
        if tau:
            row += [repr(float(v)) for v in rng.normal(0, 20, h)]
        lines.append(",".join(row + ["x"]))
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("kind", ["6R-P", "PZ-prismatic"])
def test_cli_on_unseen_robots(tmp_path, rng, kind, capsys):
    if kind == "6R-P":
        robot = random_robot(rng, kinds="RRRRRR", compliance=True, n_tools=3, kind="P")
    else:
        robot = random_robot(rng, kinds="RRPRR", compliance=False, n_tools=1, kind="PZ")
    (tmp_path / "robot.toml").write_text(robot_to_toml(robot))
    _write_pool(tmp_path / "pool.csv", robot, rng, 400, tau=kind == "6R-P")
    N = 30
    args = _parser().parse_args(
        ["design", "--robot", str(tmp_path / "robot.toml"), "--pool", str(tmp_path / "pool.csv"), "--n", str(N),
         "--ct", "0.5,0.2,-0.1,0.3,-0.2,0.1", "--seed", "3", "--out", str(tmp_path / "poses.csv"),
         "--json", str(tmp_path / "design.json")]
    )
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "Kiefer-Wolfowitz gap" in out and "D-efficiency" in out
    doc = json.loads((tmp_path / "design.json").read_text())
    keys = {"format", "criterion", "value", "log_det", "relaxed_value", "kw_gap", "d_efficiency", "fixed", "free", "n",
            "n_min", "method", "seed", "constraints_satisfied", "crb_std"}
    assert keys <= set(doc) and doc["format"] == "fkcal.design/1" and doc["method"] == "pool" and doc["n"] == N
    assert doc["kw_gap"] <= 1e-3 and 0.5 < doc["d_efficiency"] <= 1 + 1e-9
    assert set(doc["crb_std"]) == set(doc["free"]) and all(doc["constraints_satisfied"])
    if kind == "6R-P":
        assert any(n.startswith("C") for n in doc["free"])  # torques in the pool: compliance designed for
    poses = load_pool(tmp_path / "poses.csv", robot)
    assert poses.n == N and (tmp_path / "poses.csv").read_text().splitlines()[0].endswith(",tool")
    pool = load_pool(tmp_path / "pool.csv", robot)
    chosen = {tuple(r) for r in np.round(poses.q, 12)}
    assert chosen <= {tuple(r) for r in np.round(pool.q, 12)}


def test_cli_errors(tmp_path, iriss):
    robot = iriss[0]
    (tmp_path / "robot.toml").write_text(robot_to_toml(robot))
    p = _parser()
    base = ["design", "--robot", str(tmp_path / "robot.toml"), "--n", "5", "--out", str(tmp_path / "o.csv")]
    with pytest.raises(DesignError, match="--pool"):
        p.parse_args(base).func(p.parse_args(base))
    (tmp_path / "bad.csv").write_text("q1,q2,q3\n0,0,0.01\n")
    a = p.parse_args(base + ["--pool", str(tmp_path / "bad.csv")])
    with pytest.raises(DesignError, match="missing column 'q4'"):
        a.func(a)
    a = p.parse_args(base + ["--pool", str(tmp_path / "bad.csv"), "--ct", "1,2,3"])
    with pytest.raises(CalibError, match="--ct"):  # a usage error (exit 2), named by its option
        a.func(a)
    (tmp_path / "d.toml").write_text("[workspace]\nframe='cmm'\nmin=[0,0,0]\nmax=[1,1]\n")
    a = p.parse_args(base + ["--constraints", str(tmp_path / "d.toml")])
    with pytest.raises(DesignError, match="workspace.max"):
        a.func(a)
    assert not (tmp_path / "o.csv").exists()


def test_prior_from_result(tmp_path, iriss):
    robot, beta, con, info = iriss
    layout = ParameterLayout.for_robot(robot)
    from calib.design import prior_from_result

    (tmp_path / "r.json").write_text(json.dumps({"params": dict(zip(layout.names, beta.tolist(), strict=True))}))
    np.testing.assert_array_equal(prior_from_result(tmp_path / "r.json", robot), beta)
    (tmp_path / "r.json").write_text(json.dumps({"params": {"d1": 0.0}}))
    with pytest.raises(DesignError, match="params has no .theta1."):
        prior_from_result(tmp_path / "r.json", robot)


def test_constraints_default_is_joint_limits(iriss):
    robot = iriss[0]
    c = Constraints.for_robot(robot)
    assert c.workspace is None and c.tools == (0,)
    assert np.array_equal(c.limits, robot.joint_limits)
    _ = Joint, MeasurementSpec, sensitivities  # public names used in docs


@pytest.mark.parametrize("criterion", [Criterion.D, Criterion.A, Criterion.E])
def test_exchange_from_a_singular_rounding_reaches_a_nonsingular_design(criterion):
    """Weights on four candidates that span only two of four directions: their rounding to
    N = 4 is singular, and one swap leaves it singular. The exchange ranked singular trials
    as equal (all +inf) and stopped there (E at N = N_min on the AR-607: 'the 12 designed
    poses leave the Fisher information singular'); it now ranks them by a regularized D value."""
    rng = np.random.default_rng(0)
    flat = np.zeros((4, 1, 4))
    flat[:, 0, :2] = rng.normal(size=(4, 2))  # rank 2 together
    blocks = np.concatenate([flat, rng.normal(size=(26, 1, 4))])
    weights = np.zeros(30)
    weights[:4] = 0.25
    idx = exact_design(blocks, weights, 4, criterion)
    F = np.einsum("kri,krj->ij", blocks[idx], blocks[idx])
    assert len(set(idx.tolist())) == 4
    assert np.linalg.matrix_rank(F) == 4


def test_fix_auto_at_a_calibrated_prior_holds_what_the_structure_leaves_unidentifiable():
    """At a calibrated prior the AR-607's parallel axes 2 and 3 are a few urad apart: the
    analysis there found d2 identifiable (singular value 1.6e-8 of the largest), and the
    design refused the 35 free parameters as singular (the determinism audit). The
    structure's own unidentifiable set is held too."""
    robot = load_robot(ROOT / "scenes/ar607/robot.toml")
    layout = ParameterLayout.for_robot(robot)
    beta = nominal_vector(robot)
    # A calibration's deviations (fkcal simulate ar607 --seed 0, then calibrate): axes 2-4 no
    # longer exactly parallel.
    for name, dev in (("alpha1", -3.48e-4), ("alpha2", -3.67e-4), ("alpha3", 7.16e-4), ("theta2", -1.14e-3),
                      ("theta3", -2.63e-3), ("d3", -2.21e-4), ("a2", 1.89e-4), ("a3", 7.46e-5)):
        beta[layout.index[name]] += dev
    rng = np.random.default_rng(1)
    q = rng.uniform(*robot.joint_limits.T, size=(200, robot.n_joints))
    pool = Candidates(q, rng.integers(0, len(robot.tools), 200), rng.normal(0, 20, q.shape))
    fixed = resolve_fixed(robot, beta, pool, "auto", None)
    assert "d2" in fixed
    res = design(robot, 40, method="pool", pool=pool, prior=beta, fix="auto", seed=0)
    assert "d2" in res.fixed and np.isfinite(res.log_det)


def test_fix_auto_on_a_calibrated_robot_file_holds_the_near_parallel_d():
    """`fkcal design --robot calibrated.toml` (README: a calibrated robot file starts a design):
    its nominal has the AR-607's axes 2 and 3 0.02 deg apart, so the structure at that nominal
    no longer holds d2 either, and every design was refused as singular (the export audit)."""
    from dataclasses import replace

    robot = load_robot(ROOT / "scenes/ar607/robot.toml")
    joints = list(robot.joints)
    joints[1] = replace(joints[1], alpha=-3.67e-4)
    calibrated = replace(robot, joints=tuple(joints))
    rng = np.random.default_rng(1)
    q = rng.uniform(*robot.joint_limits.T, size=(200, robot.n_joints))
    pool = Candidates(q, rng.integers(0, len(robot.tools), 200), rng.normal(0, 20, q.shape))
    assert "d2" in resolve_fixed(calibrated, nominal_vector(calibrated), pool, "auto", None)
    res = design(calibrated, 40, method="pool", pool=pool, fix="auto", seed=0)
    assert "d2" in res.fixed and np.isfinite(res.log_det)
    assert any(w.startswith("d2 held at nominal (--fix auto): joints 2 and 3 are 0.021 deg from parallel")
               for w in res.warnings), res.warnings


def test_a_singular_pool_s_message_names_its_weakest_direction():
    """"fix the unidentifiable parameters (--fix auto)" was said to runs that had --fix auto on;
    the message now names the parameters of the direction the pool cannot see."""
    robot = load_robot(ROOT / "scenes/ar607/robot.toml")
    rng = np.random.default_rng(1)
    q = rng.uniform(*robot.joint_limits.T, size=(200, robot.n_joints))
    pool = Candidates(q, rng.integers(0, len(robot.tools), 200), rng.normal(0, 20, q.shape))
    with pytest.raises(SingularDesignError, match=r"^the 200 candidates together leave the Fisher information of the "
                       r"38 free parameters singular: the direction they cannot see is [^;]*\b(d1|theta1|d2|d3)\b[^;]*; "
                       r"hold one of them with --fix, or widen the pool$") as err:
        design(robot, 40, method="pool", pool=pool, fix="none", seed=0)
    assert "--fix auto held" not in str(err.value)


def test_a_small_pool_says_which_identifiable_parameters_it_leaves_held():
    """A 5-pose pool held 20 parameters that spread poses identify, with no word (audit O:
    "N_min 5, D-efficiency 1"); the calibration of the designed poses then warned of those 11.
    A 200-pose pool holds only the structure's."""
    robot = load_robot(ROOT / "scenes/ar607/robot.toml")
    rng = np.random.default_rng(2)
    q = rng.uniform(*robot.joint_limits.T, size=(200, robot.n_joints))
    pool = Candidates(q, rng.integers(0, len(robot.tools), 200), rng.normal(0, 20, q.shape))
    res = design(robot, 5, method="pool", pool=pool.subset(np.arange(5)), fix="auto", seed=0)
    (note,) = [w for w in res.warnings if "that the robot's structure does not" in w]
    assert note.startswith("the 5 candidates leave ")
    named = note.split("does not (")[1].split(")")[0].split(", ")
    assert named and set(named) <= set(res.fixed)
    full = design(robot, 40, method="pool", pool=pool, fix="auto", seed=0)
    assert not any("that the robot's structure does not" in w for w in full.warnings), full.warnings
    assert set(named).isdisjoint(full.fixed)


@pytest.mark.parametrize("seed", [5, 21])
def test_the_exchange_ends_where_no_single_swap_improves(seed):
    """At N near N_min (5 poses, 12 parameters, 3 rows each) the 64-candidate shortlist, ranked by
    the sensitivity of adding a pose, missed improving swaps (the design audit: a 5R robot's A value
    14 % lower after one, its candidates ranked 124th-226th of 400; here random blocks, seeds found
    where the old exchange stopped 0.12-0.15 short in A). When the shortlist has none, every unused
    candidate is tried: no single swap of the result improves it (brute force)."""
    from calib.design.criteria import information_of

    rng = np.random.default_rng(seed)
    blocks = rng.normal(size=(300, 3, 12)) * rng.uniform(0.2, 2, size=(1, 1, 12))
    weights = rng.dirichlet(np.full(300, 0.3))
    idx = [int(i) for i in exact_design(blocks, weights, 5, Criterion.A)]
    F = information_of(blocks, idx).sum(axis=0)
    cur = value(F, Criterion.A)
    for a in range(5):
        rest = F - information_of(blocks, idx[a])
        for j in set(range(300)) - set(idx):
            assert not value(rest + information_of(blocks, j), Criterion.A) < cur - 1e-9 * cur, (a, j)
