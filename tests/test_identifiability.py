"""Identifiability analysis against the structural cases of thesis 5.3 and chapter 3.

Every model is evaluated where calib.identify evaluates it: nominal kinematics with CT
from the registration at nominal (initial_parameters), on synthetic data of a perturbed
truth (conftest.synthesize), random configurations and random nonzero joint torques.

Two places where the analysis is sharper than the thesis text, asserted as such:

* 5.3.3 describes (t_mb, d1, theta1) as one dependent set with 2 degrees of freedom.
  The two null directions have disjoint support: sliding {b} along joint axis 1 moves
  d1 and the CT translation only, turning {b} about that axis moves theta1 and the CT
  Euler angles only (the rotation is about the base origin, so the CT translation does
  not change). The null-space projector is block diagonal, so the report has two
  base-frame groups of nullity 1, {d1, ct_x, ct_y, ct_z} and {theta1, ct_r1, ct_r2,
  ct_r3}: together the 8 parameters of 5.3.3 with nullity 2.
* Table 5.1 as printed (N_T = P: EDH 3, DH 1; PZ: EDH 1, DH 0; T: 0, 0) equals Table
  5.2 and contradicts it: one tool cannot both suffice (Table 5.1, P/DH) and leave
  U = 1 parameter unidentifiable (Table 5.2, P/DH). Counting constraints gives the
  minimum numbers of tools used below: one tool point seen by a P device fixes 3 of the
  last link's 6 (EDH) or 4 (DH) parameters, a point and z axis (PZ) fix 5; so P/EDH
  needs 3 tools (3 points fix a frame), P/DH 2, PZ/EDH 2 (two z axes), PZ/DH and T one.
"""

from __future__ import annotations

import zlib
from dataclasses import replace

import numpy as np
import pytest
from conftest import perturbed_truth, random_configs, random_robot, synthesize
from scipy.linalg import solve_triangular

from calib.errors import ParameterError
from calib.identifiability import TOL_SINGULAR, analyze, joint_jacobian
from calib.identify import initial_parameters
from calib.model import CalibrationModel, euler_axes
from calib.parameters import CT_NAMES, ParameterLayout
from calib.robot import Joint, MeasurementSpec, Robot, Tool, transform_from_xyz_rpy

N_POSES = 40
BASE_TRANSLATION = frozenset({"d1", "ct_x", "ct_y", "ct_z"})
BASE_ROTATION = frozenset({"theta1", "ct_r1", "ct_r2", "ct_r3"})
BASE_FIXED = {"d1", "theta1"}


def random_torques(rng: np.random.Generator, n: int, h: int) -> np.ndarray:
    """Joint torques of random sign and magnitude 5..60 N m: nonzero in every pose."""
    return rng.choice([-1.0, 1.0], size=(n, h)) * rng.uniform(5.0, 60.0, size=(n, h))


def make_model(
    robot: Robot,
    rng: np.random.Generator,
    n: int = N_POSES,
    tau: np.ndarray | None | str = "random",
    truth: np.ndarray | None = None,
) -> CalibrationModel:
    q = random_configs(robot, rng, n)
    if isinstance(tau, str):
        tau = random_torques(rng, n, robot.n_joints)
    tool = np.arange(n) % len(robot.tools)
    truth = perturbed_truth(robot, rng) if truth is None else truth
    return CalibrationModel(robot, synthesize(robot, truth, q, tau, tool))


def analyze_all(model: CalibrationModel, beta: np.ndarray | None = None, **kw):
    beta = initial_parameters(model) if beta is None else beta
    return analyze(model, beta, list(model.layout.names), **kw)


def groups_by_names(report) -> dict[frozenset, object]:
    groups = {frozenset(g.names): g for g in report.dependent}
    assert len(groups) == len(report.dependent), "a parameter set reported twice"
    return groups


def assert_base_groups(groups: dict) -> None:
    """The two base-frame groups of 5.3.3 (see module docstring), each fixing its DH member."""
    for names, fixed in ((BASE_TRANSLATION, ("d1",)), (BASE_ROTATION, ("theta1",))):
        g = groups[names]
        assert g.nullity == 1
        assert g.fixed == fixed
        assert "base frame" in g.cause


def assert_resolved(model: CalibrationModel, beta: np.ndarray, report) -> None:
    """Holding the suggested parameters leaves a full-rank problem (nothing left to fix)."""
    free = [n for n in report.analysed if n not in report.suggested_fixed]
    again = analyze(model, beta, free)
    assert again.redundant == {}
    assert again.dependent == ()
    assert again.suggested_fixed == ()
    assert set(again.crb_std) == set(free)


def null_count(report) -> int:
    S = report.singular_values
    return int(np.sum(S < TOL_SINGULAR * S[0]))


# ---------------------------------------------------------------- 5.3.3 base frame
def test_base_frame_generic_6r(rng):
    robot = random_robot(rng)  # 6R generic, P, 3 tools, EDH last link, compliance
    model = make_model(robot, rng)
    beta = initial_parameters(model)
    report = analyze_all(model, beta)

    assert report.redundant == {}
    assert set(report.suggested_fixed) == BASE_FIXED and len(report.suggested_fixed) == 2
    groups = groups_by_names(report)
    assert set(groups) == {BASE_TRANSLATION, BASE_ROTATION}
    assert set(report.unidentifiable) == set(CT_NAMES) | BASE_FIXED
    assert sum(g.nullity for g in report.dependent) == 2
    assert_base_groups(groups)
    assert report.unresolved == ()
    assert report.notes == ()
    assert null_count(report) == 2
    assert report.singular_values[-3] > 1e-4 * report.singular_values[0]  # the rest clearly nonzero
    assert_resolved(model, beta, report)

    # The two null directions, built from the geometry alone: slide {b} along joint
    # axis 1 (R e_z in {m}) and turn it about that axis through the base origin.
    idx = model.layout.index
    n = model.layout.n
    R, W = euler_axes(robot.measurement.euler, beta[-3:])
    z0 = R[:, 2]
    slide = np.zeros(n)
    slide[idx["d1"]] = 1.0
    slide[[idx["ct_x"], idx["ct_y"], idx["ct_z"]]] = -z0
    turn = np.zeros(n)
    turn[idx["theta1"]] = 1.0
    turn[[idx["ct_r1"], idx["ct_r2"], idx["ct_r3"]]] = -np.linalg.solve(W, z0)
    _, J = model.jacobian(beta)
    col = np.linalg.norm(J, axis=0)
    for v in (slide, turn):
        assert np.linalg.norm(J @ v) < 1e-9 * np.linalg.norm(col * np.abs(v))


# ---------------------------------------------------------------- 5.3.1 parallel axes
def parallel_robot(alpha2: float = 0.0) -> Robot:
    geometry = [  # d, theta, a, alpha: generic except alpha2
        (0.35, 0.10, 0.12, 1.10),
        (0.07, -0.40, 0.42, alpha2),
        (-0.05, 0.30, 0.05, 0.80),
        (0.38, 0.20, 0.03, -0.90),
        (0.06, -0.60, 0.07, 0.70),
        (0.11, 0.50, 0.04, -0.60),
    ]
    joints = []
    for i, (d, theta, a, alpha) in enumerate(geometry):
        last = i == len(geometry) - 1
        joints.append(
            Joint(
                "revolute", d, theta, a, alpha, (-2.5, 2.5), compliance=True, C=3e-5,
                b=0.02 if last else None, beta=-0.15 if last else None,
            )
        )
    tools = (
        Tool("t0", transform_from_xyz_rpy([0.05, 0.01, 0.07], [0.1, -0.2, 0.3])),
        Tool("t1", transform_from_xyz_rpy([-0.04, 0.06, 0.03], [-0.3, 0.2, 0.1])),
        Tool("t2", transform_from_xyz_rpy([0.02, -0.07, 0.05], [0.4, 0.1, -0.2])),
    )
    return Robot("parallel", tuple(joints), tools, MeasurementSpec(kind="P", sigma_p=2e-5, sigma_z=5e-4))


def test_parallel_consecutive_axes(rng):
    robot = parallel_robot(alpha2=0.0)  # joints 2 and 3 parallel
    model = make_model(robot, rng)
    beta = initial_parameters(model)
    report = analyze_all(model, beta)

    groups = groups_by_names(report)
    assert set(groups) == {BASE_TRANSLATION, BASE_ROTATION, frozenset({"d2", "d3"})}
    assert_base_groups(groups)
    g = groups[frozenset({"d2", "d3"})]
    assert g.nullity == 1
    assert g.fixed == ("d2",)  # earliest in the chain
    assert "parallel" in g.cause
    assert set(report.suggested_fixed) == BASE_FIXED | {"d2"}
    assert "d3" not in report.suggested_fixed
    assert report.redundant == {}
    assert_resolved(model, beta, report)


@pytest.mark.parametrize("alpha2, said", [(0.0, "alpha2 = 0"), (np.pi, "alpha2 = 180 deg, axes opposed"),
                                           (-np.pi, "alpha2 = 180 deg, axes opposed")])
def test_the_parallel_cause_gives_alpha_as_it_is(rng, alpha2, said):
    """Anti-parallel axes (alpha2 = pi, a SCARA's) were said to be "parallel (alpha2 = 0)"."""
    report = analyze_all(make_model(parallel_robot(alpha2=alpha2), rng))
    cause = groups_by_names(report)[frozenset({"d2", "d3"})].cause
    assert f"joints 2 and 3 are parallel ({said})" in cause


def test_non_parallel_control(rng):
    """The same robot with alpha2 != 0 has only the base-frame dependency."""
    model = make_model(parallel_robot(alpha2=0.6), rng)
    report = analyze_all(model)
    assert set(groups_by_names(report)) == {BASE_TRANSLATION, BASE_ROTATION}
    assert set(report.suggested_fixed) == BASE_FIXED


# ---------------------------------------------------------------- 5.3.2 prismatic joint
def test_prismatic_joint(rng):
    robot = random_robot(rng, kinds="RRPRRR")  # joint 3 prismatic, generic geometry
    model = make_model(robot, rng)
    beta = initial_parameters(model)
    report = analyze_all(model, beta)

    groups = groups_by_names(report)
    # 5.3.2 with i = 3: (a_i, a_{i-1}, d_{i+1}, d_i, d_{i-1}), 2 degrees of freedom.
    prismatic = frozenset({"a3", "a2", "d4", "d3", "d2"})
    assert set(groups) == {BASE_TRANSLATION, BASE_ROTATION, prismatic}
    assert_base_groups(groups)
    g = groups[prismatic]
    assert g.nullity == 2
    assert "prismatic" in g.cause
    extra = set(report.suggested_fixed) - BASE_FIXED
    assert len(report.suggested_fixed) == 4 and BASE_FIXED <= set(report.suggested_fixed)
    assert len(extra) == 2 and set(g.fixed) == extra
    assert "d3" not in report.suggested_fixed  # the prismatic zero offset stays free
    assert extra == {"d2", "a2"}  # then earliest in the chain
    assert_resolved(model, beta, report)


# ---------------------------------------------------------------- 5.3.4 flange frame
LAST_LINK_EDH = frozenset({"d6", "theta6", "a6", "alpha6", "b6", "beta6"})


def test_p_one_tool_extended_last_link(rng):
    robot = random_robot(rng, n_tools=1, kind="P", extended=True)
    model = make_model(robot, rng)
    beta = initial_parameters(model)
    report = analyze_all(model, beta)

    groups = groups_by_names(report)
    assert set(groups) == {BASE_TRANSLATION, BASE_ROTATION, LAST_LINK_EDH}
    assert_base_groups(groups)
    g = groups[LAST_LINK_EDH]
    assert g.nullity == 3  # Table 5.2, P / EDH
    assert "5.3.4" in g.cause and "1 tool" in g.cause
    assert set(g.fixed) == {"d6", "a6", "alpha6"}  # theta6 (zero offset) kept free
    assert set(report.suggested_fixed) == BASE_FIXED | {"d6", "a6", "alpha6"}
    assert null_count(report) == 5
    assert_resolved(model, beta, report)


# ------------------------------------------------------------ compliance, no torque
def test_no_torque_on_vertical_first_joint(rng):
    robot = random_robot(rng)
    tau = random_torques(rng, N_POSES, robot.n_joints)
    tau[:, 0] = 0.0  # joint 1 parallel to gravity: no torque in any pose
    model = make_model(robot, rng, tau=tau)
    beta = initial_parameters(model)
    report = analyze_all(model, beta)

    assert set(report.redundant) == {"C1"}
    cause = report.redundant["C1"].lower()
    assert "torque" in cause and "gravity" in cause
    assert set(report.suggested_fixed) == BASE_FIXED | {"C1"}
    assert set(groups_by_names(report)) == {BASE_TRANSLATION, BASE_ROTATION}
    assert_resolved(model, beta, report)


def test_no_torques_recorded(rng):
    robot = random_robot(rng)
    model = make_model(robot, rng, tau=None)
    report = analyze_all(model)
    compliances = {f"C{i}" for i in range(1, 7)}
    assert set(report.redundant) == compliances
    assert all("no joint torques" in c for c in report.redundant.values())
    assert set(report.suggested_fixed) == BASE_FIXED | compliances


# ------------------------------------------------------------ Tables 5.1 / 5.2
TABLE_5_2 = [  # (kind, extended last link, U with one tool)
    ("P", True, 3),
    ("P", False, 1),
    ("PZ", True, 1),
    ("PZ", False, 0),
    ("T", True, 0),
    ("T", False, 0),
]
# Minimum number of tools for a full last link (see module docstring: the printed
# Table 5.1 gives 1 for P/DH and PZ/EDH, which Table 5.2 itself contradicts).
MIN_TOOLS = [("P", True, 3), ("P", False, 2), ("PZ", True, 2), ("PZ", False, 1), ("T", True, 1), ("T", False, 1)]


def last_link(extended: bool) -> set[str]:
    return set(LAST_LINK_EDH) if extended else {"d6", "theta6", "a6", "alpha6"}


@pytest.mark.parametrize("kind, extended, U", TABLE_5_2)
def test_table_5_2_one_tool(kind, extended, U):
    rng = np.random.default_rng(zlib.crc32(f"5.2 {kind} {extended}".encode()))
    robot = random_robot(rng, n_tools=1, kind=kind, extended=extended)
    model = make_model(robot, rng)
    beta = initial_parameters(model)
    report = analyze_all(model, beta)

    assert len(report.suggested_fixed) == 2 + U
    assert BASE_FIXED <= set(report.suggested_fixed)
    assert set(report.suggested_fixed) - BASE_FIXED <= last_link(extended)
    assert report.redundant == {}
    assert null_count(report) == 2 + U
    if U:
        g = groups_by_names(report)[frozenset(last_link(extended))]
        assert g.nullity == U and "5.3.4" in g.cause
    assert_resolved(model, beta, report)


@pytest.mark.parametrize("kind, extended, n_tools", MIN_TOOLS)
def test_table_5_1_minimum_tools(kind, extended, n_tools):
    rng = np.random.default_rng(zlib.crc32(f"5.1 {kind} {extended} {n_tools}".encode()))
    robot = random_robot(rng, n_tools=n_tools, kind=kind, extended=extended)
    model = make_model(robot, rng)
    report = analyze_all(model)
    assert set(report.suggested_fixed) == BASE_FIXED and len(report.suggested_fixed) == 2
    assert set(groups_by_names(report)) == {BASE_TRANSLATION, BASE_ROTATION}

    if n_tools > 1:  # and it is the minimum: one tool fewer leaves the last link short
        fewer = replace(robot, tools=robot.tools[: n_tools - 1])
        report = analyze_all(make_model(fewer, rng))
        extra = set(report.suggested_fixed) - BASE_FIXED
        assert extra and extra <= last_link(extended)


# ------------------------------------------------------------ CRB (3.37-3.39)
def identifiable_setup(rng, kind="P"):
    robot = random_robot(rng, kind=kind)
    model = make_model(robot, rng)
    beta = initial_parameters(model)
    free = [n for n in model.layout.names if n not in BASE_FIXED]
    return model, beta, free


def test_crb_of_identifiable_set(rng):
    model, beta, free = identifiable_setup(rng)
    report = analyze(model, beta, free)
    assert report.dependent == () and report.redundant == {} and report.suggested_fixed == ()
    assert set(report.crb_std) == set(free) == set(report.scaled_crb)

    # (3.39): CRB(beta_s,i) = CRB(beta_i) / CRB_ind(beta_i) >= 1.
    assert min(report.scaled_crb.values()) >= 1.0 - 1e-12
    assert max(report.scaled_crb.values()) > 1.5  # parameters are correlated

    # Independently: CRB = (J^T J)^-1 from the model's whitened Jacobian, via QR.
    _, J = model.jacobian(beta, model.layout.indices(free))
    _, Rq = np.linalg.qr(J)
    Rinv = solve_triangular(Rq, np.eye(len(free)))
    std = np.linalg.norm(Rinv, axis=1)  # sqrt(diag(R^-1 R^-T))
    got = np.array([report.crb_std[n] for n in free])
    np.testing.assert_allclose(got, std, rtol=1e-8)
    crb_ind = 1.0 / np.sum(J**2, axis=0)
    scaled = np.array([report.scaled_crb[n] for n in free])
    np.testing.assert_allclose(scaled, std**2 / crb_ind, rtol=1e-8)


def test_crb_only_over_parameters_left_free(rng):
    """With an unidentifiable set the CRB covers exactly the parameters not suggested fixed."""
    model, beta, free = identifiable_setup(rng)
    report = analyze_all(model, beta)
    reference = analyze(model, beta, free)
    assert set(report.crb_std) == set(free)
    for n in free:
        assert report.crb_std[n] == pytest.approx(reference.crb_std[n], rel=1e-8)


# ------------------------------------------------------------ variance-bias (3.50)
@pytest.mark.parametrize("bound", [1e-6, 1e-3, 1.0, 1e3])
def test_fixing_unidentifiable_lowers_mse(rng, bound):
    model, beta, _ = identifiable_setup(rng)
    for names in (("d1",), ("theta1",), ("d1", "theta1")):
        report = analyze_all(model, beta, bias_bounds={n: bound for n in names})
        vb = report.variance_bias
        assert vb.names == names
        assert vb.fix_lowers_mse is True
        assert vb.value < 1e-6


def test_fixing_well_identified_with_large_bias_does_not(rng):
    model, beta, free = identifiable_setup(rng)
    report = analyze(model, beta, free, bias_bounds={"a3": 1.0})  # 1 m
    vb = report.variance_bias
    assert vb.names == ("a3",) and vb.fix_lowers_mse is False
    # For one parameter ||J2s_perp||^2 B2s^2 = (B / CRB std)^2.
    assert vb.value == pytest.approx((1.0 / report.crb_std["a3"]) ** 2, rel=1e-6)
    # A bound well inside its CRB does pass (3.50).
    tight = analyze(model, beta, free, bias_bounds={"a3": 0.1 * report.crb_std["a3"]}).variance_bias
    assert tight.fix_lowers_mse is True and tight.value == pytest.approx(0.01, rel=1e-6)


def test_joint_noise_increases_crb(rng):
    model, beta, free = identifiable_setup(rng, kind="PZ")
    plain = analyze(model, beta, free)
    h = model.robot.n_joints
    zero = analyze(model, beta, free, joint_sigma=np.zeros(h))
    noisy = analyze(model, beta, free, joint_sigma=np.full(h, 1e-4))  # 0.006 deg encoders
    for n in free:
        assert zero.crb_std[n] == pytest.approx(plain.crb_std[n], rel=1e-9)
        assert noisy.crb_std[n] >= plain.crb_std[n] * (1 - 1e-9)
    ratio = max(noisy.crb_std[n] / plain.crb_std[n] for n in free)
    assert ratio > 1.05
    assert noisy.dependent == ()


def test_joint_jacobian_matches_finite_differences(rng):
    robot = random_robot(rng, kinds="RRPRRR", kind="PZ")
    model = make_model(robot, rng, n=6)
    beta = initial_parameters(model)
    Jq = joint_jacobian(model, beta)
    step = 1e-6
    for k in range(robot.n_joints):
        f = []
        for s in (step, -step):
            q = model.data.q.copy()
            q[:, k] += s
            m2 = CalibrationModel(robot, replace(model.data, q=q))
            pred = m2.predict(beta)
            f.append(np.concatenate([pred.p[:, None], pred.directions], axis=1).reshape(-1))
        fd = (f[0] - f[1]) / (2 * step)
        np.testing.assert_allclose(Jq[:, k], fd, rtol=1e-6, atol=1e-8)


# ------------------------------------------------------------ gimbal lock (5.1.2)
def test_gimbal_lock_zyz(rng):
    robot = random_robot(rng, euler="ZYZ")
    truth = perturbed_truth(robot, rng)
    truth[-3:] = [0.4, 0.0, 0.2]  # R_S a pure z rotation
    model = make_model(robot, rng, truth=truth)
    beta = initial_parameters(model)
    beta[model.layout.index["ct_r2"]] = 0.0  # exactly at the lock
    report = analyze_all(model, beta)

    groups = groups_by_names(report)
    # Base z is the {m} z axis, which both ct_r1 and ct_r3 turn about: the locked pair
    # joins theta1 (nullity 2), and sliding along base z moves ct_z alone.
    locked = frozenset({"theta1", "ct_r1", "ct_r3"})
    assert set(groups) == {locked, frozenset({"d1", "ct_z"})}
    g = groups[locked]
    assert g.nullity == 2
    assert g.fixed == ("theta1",)  # CT is never fixed, so one direction stays open
    assert "gimbal lock" in g.cause and "base frame" in g.cause
    assert report.unresolved == ("theta1, ct_r1, ct_r3",)
    assert set(report.suggested_fixed) == BASE_FIXED
    assert not any(n.startswith("ct_") for n in report.suggested_fixed)
    assert any("gimbal lock" in note for note in report.notes)


def test_gimbal_lock_zyx(rng):
    robot = random_robot(rng, euler="ZYX")
    truth = perturbed_truth(robot, rng)
    truth[-3:] = [0.4, np.pi / 2, 0.2]
    model = make_model(robot, rng, truth=truth)
    beta = initial_parameters(model)
    beta[model.layout.index["ct_r2"]] = np.pi / 2
    report = analyze_all(model, beta)

    groups = groups_by_names(report)
    # Here base z is horizontal in {m}: the locked pair (both about {m} z) is its own
    # group, and turning about base z (theta1) is no longer a CT direction.
    assert set(groups) == {frozenset({"ct_r1", "ct_r3"}), frozenset({"d1", "ct_x", "ct_y"})}
    g = groups[frozenset({"ct_r1", "ct_r3"})]
    assert g.nullity == 1 and g.fixed == ()
    assert "gimbal lock" in g.cause
    assert report.unresolved == ("ct_r1, ct_r3",)
    assert report.suggested_fixed == ("d1",)
    assert any("gimbal lock" in note for note in report.notes)


# ------------------------------------------------------------ errors
def test_unknown_bias_bound_name(rng):
    model, beta, free = identifiable_setup(rng)
    with pytest.raises(ParameterError, match="d9"):
        analyze(model, beta, free, bias_bounds={"d9": 1e-3})
    with pytest.raises(ParameterError, match="d1"):  # a real parameter, but not free
        analyze(model, beta, free, bias_bounds={"d1": 1e-3})
    with pytest.raises(ParameterError, match="d9"):
        analyze(model, beta, free + ["d9"])


@pytest.mark.parametrize("kinds, limits", [("RRRRRR", None), ("RPRRR", (-1e6, 1e6)), ("RRRR", (-12.5, 12.5))])
@pytest.mark.parametrize("compliance", [True, False])
def test_the_structures_share_of_the_fixed_parameters_is_what_rich_data_fix(kinds, limits, compliance):
    # On rich data (many varied poses, every tool, torques) the data analysis fixes exactly
    # the structure's share, also with placeholder limits of +-1e6 m for a prismatic joint (random
    # poses 1e6 m out still have the structure's rank) and two turns each way for a revolute one
    # (the most a robot file, or a Joint built in code, holds).
    from calib.identifiability import structural_suggested_fixed

    rng = np.random.default_rng(3)
    robot = random_robot(rng, kinds, n_tools=2, compliance=compliance)
    if limits is not None:
        robot = replace(robot, joints=tuple(replace(j, limits=limits) if j.kind == "prismatic" or kinds == "RRRR"
                                            else j for j in robot.joints))
    truth = perturbed_truth(robot, rng)
    lo, hi = np.clip(robot.joint_limits.T, -1.0, 1.0)
    q = rng.uniform(lo, hi, (80, robot.n_joints))
    tau = rng.uniform(-40, 40, (80, robot.n_joints)) if compliance else None
    data = synthesize(robot, truth, q, tau, rng.integers(0, 2, 80), rng, True)
    names = list(ParameterLayout.for_robot(robot).names)

    def fixed_by_data_and_structure(data):
        model = CalibrationModel(robot, data)
        return (analyze(model, initial_parameters(model), names).suggested_fixed,
                structural_suggested_fixed(model, names))

    from_data, structure = fixed_by_data_and_structure(data)
    assert len(structure) == len(from_data) >= 2, (structure, from_data)
    if not compliance:
        # Joint 1 held still in the data (a compliant joint would still move by C tau): its
        # link merges with CT. That is the data's doing; the structure's share stays.
        from_still, structure_still = fixed_by_data_and_structure(
            replace(data, q=np.where(np.arange(robot.n_joints) == 0, 0.3, data.q)))
        assert len(from_still) > len(structure_still) == len(structure), (from_still, structure_still)


# SO-101 (example-robot-data, base_link -> gripper_frame_link), as fkcal import-urdf writes it.
SO101 = Robot("so101", (
    Joint("revolute", -0.1166, -6.3268e-06, 0.030399132861686693, 1.5707963267814042, (-1.91986, 1.91986)),
    Joint("revolute", 0.0, -1.3270131068199034, 0.1160000211206877, 0.0, (-1.74533, 1.74533)),
    Joint("revolute", 0.0, 1.288485109977765, 0.13500018518505813, 0.0, (-1.69, 1.69)),
    Joint("revolute", -0.00017813582933872733, -1.5322748354868303, -1.7305530006650155e-07, 1.5707999956486707,
          (-1.65806, 1.65806)),
    Joint("revolute", -0.15922740000016614, 3.092913153589466, 0.0, 0.0, (-2.74385, 2.84121)),
), (Tool("gripper", transform_from_xyz_rpy([0.0079, 0.000218121, 0.0], [np.pi, 2.65e-06, 0.0])),),
    MeasurementSpec("P", sigma_p=2e-5))


def test_a_group_member_with_a_tiny_lever_is_the_one_fixed():
    """{d5, alpha5} (5.3.4): alpha5 moves the tool along the axis only through the tool's
    0.2 mm offset across it. Holding d5 left alpha5 to absorb a 1 mm d5 error: it cannot
    (0.2 mm at most), so calibrate ended at 0.62 mm rms on 0.02 mm noise, exit 3."""
    from calib.identify import CalibrationOptions, calibrate

    rng = np.random.default_rng(1)
    layout = ParameterLayout.for_robot(SO101)
    truth = perturbed_truth(SO101, rng)
    truth[layout.index["d5"]] += 1e-3
    q = random_configs(SO101, rng, 100)
    data = synthesize(SO101, truth, q, None, np.zeros(100, dtype=int), rng)
    groups = groups_by_names(analyze_all(CalibrationModel(SO101, data)))
    assert groups[frozenset({"d5", "alpha5"})].fixed == ("alpha5",)
    result = calibrate(SO101, data, CalibrationOptions(fix="auto"))
    assert result.converged and "alpha5" in result.fixed and "d5" not in result.fixed
    # Whitened residuals at the noise: the rms per coordinate is sigma_p within its sampling spread.
    rms = result.residuals["calibration"]["position_rms_m"] / np.sqrt(3)
    assert rms < 2e-5 * 1.3, rms


def test_a_parameter_is_never_freed_again_on_a_garbage_scaled_crb(monkeypatch):
    """The re-analysis at the estimate took the scaled CRB from inv(J_s^T J_s), whose
    condition is the square of J_s's: at cond(J_s) ~ 1e9 it came out -2.9e17, passed the
    "< 1e6" gate, and d2 and d3 were freed with sigmas of 3e6 mm (SO-101, extended DH,
    data of example-robot-data's URDF perturbed by the URDF audit). The old choice of the
    {d5, alpha5} member (WEAK_LEVER = 0) is what reaches this gate with this data."""
    import calib.identifiability as ident
    from calib.data import load_measurements
    from calib.identify import SCALED_CRB_WARNING, CalibrationOptions, calibrate
    from calib.robot import load_robot

    monkeypatch.setattr(ident, "WEAK_LEVER", 0.0)
    here = __import__("pathlib").Path(__file__).parent / "data" / "so101"
    robot = load_robot(here / "robot.toml")
    result = calibrate(robot, load_measurements(here / "cal.csv", robot), CalibrationOptions(fix="auto"))
    freed = [w for w in result.warnings if "freed again" in w]
    for w in freed:
        scrb = float(w.split("scaled CRB ")[1].split(" ")[0])
        assert 1.0 <= scrb < SCALED_CRB_WARNING, w  # a scaled CRB of unit columns is >= 1
    assert {"d2", "d3"} <= set(result.fixed), (result.fixed, freed)


def test_near_a_gimbal_lock_theta1_is_still_in_the_base_group():
    """1 mrad from the lock, turning about base z is still a CT direction, but the CT angles
    need ~1/1e-3 of it: theta1's entry of the scaled null vector was ~5e-4 of the largest and
    fell under the entry rule at TOL_VECTOR = 1e-6 (V^2 2.5e-7), so theta1 stayed free with a
    finite std of 4.5e-6 rad while the data cannot move it (the identifiability audit's UR5 with
    3 SMRs, P data registered at r2 = pi/2 - 1e-3: its estimate stayed at nominal, 220 sigma
    from a 1 mrad truth)."""
    from pathlib import Path

    from calib.data import load_measurements
    from calib.identify import CalibrationOptions, calibrate
    from calib.robot import load_robot

    here = Path(__file__).parent / "data" / "ur5_gimbal"
    robot = load_robot(here / "robot.toml")
    data = load_measurements(here / "cal.csv", robot)
    report = analyze_all(CalibrationModel(robot, data))
    rotation = [g for g in report.dependent if "theta1" in g.names]
    assert len(rotation) == 1 and {"ct_r1", "ct_r3"} <= set(rotation[0].names), report.dependent
    result = calibrate(robot, data, CalibrationOptions(fix="auto"))
    assert "theta1" in result.fixed


def test_a_parameter_redundant_only_at_nominal_is_freed_again_at_the_estimate():
    """PR2's right arm (example-robot-data, import-urdf), P data of a truth 3 mm / 5 mrad off in
    every DH value: at nominal the tool point lies on the intersecting wrist axes, so theta6,
    alpha6, theta7, alpha7, theta8 move nothing and were fixed as redundant, never freed
    again: variance factor 1.52, chi2 p 2e-14, true error 26 um against 9 um (the identifiability
    audit). At the estimate they move the tool; the re-analysis now considers them."""
    from pathlib import Path

    from calib.data import load_measurements
    from calib.identify import CalibrationOptions, calibrate
    from calib.robot import load_robot

    here = Path(__file__).parent / "data" / "pr2_redundant"
    robot = load_robot(here / "robot.toml")
    data = load_measurements(here / "cal.csv", robot)
    nominal = analyze_all(CalibrationModel(robot, data))
    assert {"theta6", "alpha6", "theta7"} <= set(nominal.redundant)
    result = calibrate(robot, data, CalibrationOptions(fix="auto"))
    # theta7 is left held since the re-freeing asks for a significant deviation (REFREE_CHI2): the
    # fit is then consistent with the noise all the same.
    assert {"theta6", "alpha6"} <= set(result.refreed), result.refreed
    assert result.variance_factor < 1.2 and result.chi2_p > 1e-3


def test_parameters_freed_again_are_conditioned_together():
    """SO-101's parallel joints 2-4: d2, d3 and d4 each passed the re-analysis' conditioning
    test against the free set alone (scaled CRB 2.9e3), were freed together, and the same
    result then called them ill-conditioned (9e11, sigmas of 1.3 m: the identifiability audit).
    Each candidate is now tested with the ones already freed."""
    from pathlib import Path

    from calib.data import load_measurements
    from calib.identify import SCALED_CRB_WARNING, CalibrationOptions, calibrate
    from calib.robot import load_robot

    here = Path(__file__).parent / "data" / "so101_parallel"
    robot = load_robot(here / "robot.toml")
    result = calibrate(robot, load_measurements(here / "cal.csv", robot), CalibrationOptions(fix="auto"))
    assert result.refreed, "the re-analysis frees something here"
    for n in result.refreed:
        assert result.conditioning["scaled_crb"][n] < SCALED_CRB_WARNING, (n, result.conditioning["scaled_crb"][n])
    assert not [w for w in result.warnings if w.startswith("ill-conditioned")], result.warnings


def test_the_analysis_built_a_chunk_of_poses_at_a_time_is_the_same(rng, monkeypatch):
    """The analysis needs only J's column inner products: J is built and factored a chunk of
    poses at a time (200,000 P rows: `fkcal identifiability` 879 -> 464 MB). Same R^T R, same report."""
    import calib.identifiability as ident

    robot = random_robot(rng, n_tools=3)
    model = make_model(robot, rng, n=90)
    beta = initial_parameters(model)
    js = np.full(robot.n_joints, 1e-4)
    whole = ident.whitened_r_factor(model, beta, js)
    report = analyze_all(model, beta)
    monkeypatch.setattr(ident, "ANALYSIS_CHUNK_POSES", 16)
    monkeypatch.setattr(ident, "QR_CHUNK_ROWS", 40)
    chunked = ident.whitened_r_factor(model, beta, js)
    G, Gc = whole.T @ whole, chunked.T @ chunked
    assert np.abs(Gc - G).max() <= 1e-12 * np.abs(G).max()
    again = analyze_all(model, beta)
    assert again.suggested_fixed == report.suggested_fixed and again.dependent == report.dependent
    np.testing.assert_allclose(again.singular_values, report.singular_values, rtol=1e-9, atol=1e-12)


def test_a_calibrated_robot_file_s_near_parallel_pair_keeps_its_d_held():
    """Calibrating again from a calibrated robot.toml (README: a robot file like any other): the
    AR-607's parallel joints 2 and 3 are 0.02 deg apart there, so the analysis no longer finds d2
    and d3 dependent, and --fix auto left both free: scaled CRB 3.9e14, condition number 7.4e7,
    sigma 21 m (the export audit). Thesis 5.3.1 holds for near-parallel axes too: d2 is held, as
    at the nominal, and the fit is the same."""
    from dataclasses import replace

    from calib.bench import bench_problem
    from calib.identify import CalibrationOptions, calibrate

    robot, data, _ = bench_problem(2)
    tilted = replace(robot, joints=(robot.joints[0], replace(robot.joints[1], alpha=3.7e-4), *robot.joints[2:]))
    exact = calibrate(robot, data, CalibrationOptions(fix="auto"))
    near = calibrate(tilted, data, CalibrationOptions(fix="auto"))
    assert "d2" in exact.fixed and "d2" in near.fixed
    assert set(near.fixed) == set(exact.fixed)
    assert near.conditioning["condition_number"] < 1e4
    assert ("d2 held at nominal (--fix auto): joints 2 and 3 are 0.021 deg from parallel, where d2 and d3 are "
            "dependent (5.3.1; scaled CRB ") in " ".join(near.warnings)
    assert not [w for w in near.warnings if w.startswith("ill-conditioned")], near.warnings
    rms = near.residuals["calibration"]["position_rms_m"]
    assert rms == pytest.approx(exact.residuals["calibration"]["position_rms_m"], rel=1e-3)
    assert not [w for w in exact.warnings if "held at nominal" in w]
    ident = near.to_json()["identifiability"]  # result.json: the keys of fkcal identifiability
    assert ident["near_parallel_fixed"] == ["d2"] and "d2" not in ident["suggested_fixed"]
    assert set(ident["structural_fixed"]) >= {"d1", "theta1"}




@pytest.mark.parametrize("splits", [[1000], [3, 997], [40, 40, 1, 919], [7] * 142 + [6]])
def test_an_r_factor_stacked_from_blocks_of_rows_is_that_of_the_whole(rng, monkeypatch, splits):
    """StackedR gathers the rows to the QR chunks r_factor takes from the whole J, so any split
    of the rows gives the same R to the last bit (the statistics after a solve feed it J's blocks)."""
    import calib.identifiability as ident

    monkeypatch.setattr(ident, "QR_CHUNK_ROWS", 64)
    J = rng.normal(size=(1000, 9)) * rng.uniform(0.1, 10.0, 9)
    stack = ident.StackedR(9)
    for part in np.split(J, np.cumsum(splits)[:-1]):
        stack.add(part)
    np.testing.assert_array_equal(stack.result(), ident.r_factor(J))
    few = ident.StackedR(9)
    few.add(J[:5])
    np.testing.assert_array_equal(few.result(), J[:5])  # no taller than wide: the rows themselves


@pytest.mark.parametrize(("alpha2", "held"), [(1.65e-3, True), (-np.pi + 1.7e-3, True), (0.06, False)])
def test_near_parallel_reaches_what_calibrations_leave_and_stops_at_its_tolerance(alpha2, held):
    """Calibrated parallel pairs land up to ~2e-3 rad apart (UR5 1.65e-3, Kinova pi - 1.7e-3: the
    recalibration audit), beyond the first tolerance of 1e-3, which left d's at sigmas of metres."""
    from dataclasses import replace

    from calib.bench import bench_problem
    from calib.identifiability import NEAR_PARALLEL_SIN
    from calib.identify import CalibrationOptions, calibrate

    assert (abs(np.sin(alpha2)) < NEAR_PARALLEL_SIN) == held
    robot, data, _ = bench_problem(2)
    tilted = replace(robot, joints=(robot.joints[0], replace(robot.joints[1], alpha=alpha2), *robot.joints[2:]))
    result = calibrate(tilted, data, CalibrationOptions(fix="auto"))
    assert ("d2" in result.fixed) == held
    if held:
        assert result.conditioning["condition_number"] < 1e4


def test_a_near_parallel_d_the_data_identify_stays_free():
    from dataclasses import replace

    from calib.bench import bench_problem
    from calib.identifiability import near_parallel_fixed

    robot, data, _ = bench_problem(2)
    tilted = replace(robot, joints=(robot.joints[0], replace(robot.joints[1], alpha=1e-2), *robot.joints[2:]))
    model = CalibrationModel(tilted, data)
    beta = initial_parameters(model, model.poses(model.layout.nominal_kinematic(tilted)))
    free = [n for n in model.layout.names if n not in ("d1", "theta1")]
    held, notes = near_parallel_fixed(model, beta, free, crb_limit=1e6)
    assert held == ("d2",) and "d2 held at nominal (--fix auto): joints 2 and 3 are 0.57 deg from parallel" in notes[0]
    crb = analyze(model, beta, free).scaled_crb["d2"]
    assert near_parallel_fixed(model, beta, free, crb_limit=2 * crb) == ((), ())  # identified well enough: free
