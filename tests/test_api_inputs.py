"""The library's own inputs built in code (the API audit of 2026-12-24): a documented CalibError
subclass with one line, never a silently wrong answer or an IndexError deep inside.

Before: ``CalibrationOptions(fix=["a2"])`` left a2 free (only a tuple was read); a negative
``lambda0`` returned the start as converged; a (3, N) ``p``, a tau of another width or a float
tool index reached the kinematics; ``Joint(kind="rev")`` computed as prismatic; duplicate tool
names wrote duplicate URDF links.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from calib.bench import bench_problem
from calib.compensation import compensate
from calib.data import Measurements, load_measurements
from calib.design import DesignError, design
from calib.errors import DataError, ParameterError, RobotFileError
from calib.identify import CalibrationOptions, calibrate
from calib.parameters import transform_from_ct
from calib.robot import Joint, MeasurementSpec, Robot, Tool
from calib.solvers import SolverOptions
from calib.validate import validate_model


@pytest.fixture(scope="module")
def bench():
    robot, data, _ = bench_problem(0)
    return robot, data


def test_a_list_of_names_to_fix_is_honoured(bench):
    robot, data = bench
    res = calibrate(robot, data, CalibrationOptions(fix=["d1", "theta1", "d2", "a2"]))
    assert "a2" in res.fixed and "a2" not in res.free
    assert CalibrationOptions(fix=["a2"]).fix == ("a2",)
    with pytest.raises(ParameterError, match="no_such"):
        calibrate(robot, data, CalibrationOptions(fix=["no_such"]))


@pytest.mark.parametrize("kwargs, message", [
    (dict(fix=3), "fix: expected auto, none or a list of names"),
    (dict(free="a2"), "free: expected a list of parameter names"),
    (dict(free=()), "free: an empty list frees nothing"),
    (dict(solver="lm"), "solver: expected a calib.SolverOptions"),
    (dict(prior={"params": {}}), "prior: expected a calib.Prior"),
    (dict(refree="no"), "refree: expected True or False"),
    (dict(params="dh"), "unknown parameter set 'dh'"),
    (dict(ct_guess=["a"] * 6), "ct_guess: expected 6 numbers"),
])
def test_calibration_options_of_the_wrong_kind_are_named(kwargs, message):
    with pytest.raises(ParameterError, match=message):
        CalibrationOptions(**kwargs)


@pytest.mark.parametrize("kwargs, key", [
    (dict(lambda0=-1.0), "lambda0"), (dict(lambda0=0.0), "lambda0"), (dict(lambda0="1e-3"), "lambda0"),
    (dict(eps_f=math.nan), "eps_f"), (dict(eps_g=-1.0), "eps_g"), (dict(eps_beta=math.inf), "eps_beta"),
    (dict(eps_f=1.0), r"eps_f: expected a finite number in \[0, 1\)"), (dict(eps_beta=10.0), "eps_beta"),
    (dict(max_iterations=-1), "max_iterations"), (dict(max_iterations="10"), "max_iterations"),
    (dict(max_iterations=True), "max_iterations"), (dict(method="newton"), "solver"),
])
def test_solver_options_out_of_range_are_refused(kwargs, key):
    with pytest.raises(ParameterError, match=key):
        SolverOptions(**kwargs)


def test_measurements_of_the_wrong_shape_are_data_errors(bench):
    _, data = bench
    n = data.n_poses
    good = dict(q=data.q, tau=data.tau, tool=data.tool, p=data.p, directions=data.directions, source="mem")
    for change, message in [
        (dict(p=data.p.T), r"p must have shape \(243, 3\)"),
        (dict(p=data.p[:-5]), r"p must have shape \(243, 3\)"),
        (dict(tau=data.tau[:, :5]), r"tau must have shape \(243, 6\)"),
        (dict(tool=data.tool[:-1]), "tool must be 243 whole tool indices"),
        (dict(tool=data.tool + 0.9), "tool must be 243 whole tool indices"),
        (dict(q=[["a"] * 6] * n), "q is not an array of numbers"),
    ]:
        with pytest.raises(DataError, match=message):
            Measurements(**(good | change))
    empty = Measurements(np.zeros((0, 6)), None, np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 0, 3)), "mem")
    with pytest.raises(DataError, match="^mem: no poses$"):
        calibrate(bench[0], empty)
    listed = Measurements(**(good | dict(q=data.q.tolist(), tool=data.tool.astype(float).tolist())))
    assert listed.q.dtype == float and listed.tool.dtype.kind == "i"  # lists and whole floats are fine


def test_a_validation_set_with_a_tool_out_of_range_is_named(bench):
    robot, data = bench
    val = data.subset(np.arange(20))
    val = Measurements(val.q, val.tau, np.full(20, 7), val.p, val.directions, source="val")
    with pytest.raises(DataError, match=r"^val, row 2, column tool: index 7 out of range"):
        calibrate(robot, data, CalibrationOptions(), val)


def _joint(**changes) -> Joint:
    return Joint(**(dict(kind="revolute", d=0.1, theta=0.0, a=0.2, alpha=0.5, limits=(-1.0, 1.0)) | changes))


@pytest.mark.parametrize("build, message", [
    (lambda: _joint(kind="rev"), "joint kind 'rev'"),
    (lambda: _joint(d=math.nan), "joint d: expected a finite number"),
    (lambda: _joint(limits=(1.0, -1.0)), "joint limits"),
    (lambda: _joint(kind="prismatic", compliance=True), "only revolute joints"),
    (lambda: _joint(b=0.0), "both b and beta"),
    (lambda: Tool("t", np.eye(3)), "4 x 4 rigid transform"),
    (lambda: Tool("t", np.diag([2.0, 1.0, 1.0, 1.0])), "4 x 4 rigid transform"),
    (lambda: MeasurementSpec(kind="X"), "measurement kind 'X'"),
    (lambda: MeasurementSpec(sigma_p=0.0), "sigma_p: expected a noise level in"),
    # The robot file's plausibility checks, which a robot built in code had skipped: alpha = -90
    # (degrees) was taken and robot_to_toml wrote a file load_robot refused; compliance="no" made
    # the joint compliant; limits=1.0 was a bare TypeError (the library audit).
    (lambda: _joint(alpha=-90.0), "alpha: -90 rad is not an angle in radians"),
    (lambda: _joint(d=1e9), "d: 1000000000.0 is not a plausible SI value"),
    (lambda: _joint(limits=(-170.0, 170.0)), "reach beyond"),
    (lambda: _joint(limits=1.0), "expected \\(lower, upper\\)"),
    (lambda: _joint(compliance="no"), "compliance: expected True or False"),
    (lambda: MeasurementSpec(sigma_p=5.0), "sigma_p: expected a noise level in"),
    (lambda: MeasurementSpec(sigma_z=4.0), "sigma_z: expected a noise level in"),
    (lambda: MeasurementSpec(euler="ABC"), "unknown Euler sequence 'ABC'"),
    (lambda: Robot("r", (_joint(),), (Tool("t", np.eye(4)), Tool("t", np.eye(4))), MeasurementSpec()),
     "a tool name is used twice"),
    (lambda: Robot("r", (_joint(),), (Tool("t", np.eye(4)),), MeasurementSpec(), convention="mdh"),
     "only 'dh' is implemented"),
    (lambda: Robot("r", (), (Tool("t", np.eye(4)),), MeasurementSpec()), "one or more calib.Joint"),
    (lambda: Robot("r", (_joint(b=0.0, beta=0.0), _joint()), (Tool("t", np.eye(4)),), MeasurementSpec()),
     "only the last joint may have extended-DH"),
])
def test_a_robot_built_in_code_is_checked_as_a_file_is(build, message):
    with pytest.raises(RobotFileError, match=message):
        build()


def test_compensation_targets_built_in_code_are_checked(bench):
    from calib.compensation import Targets, compensate

    robot, data = bench
    q = data.q[:3]
    with pytest.raises(DataError, match="target kind 'joint'"):
        Targets("joint", np.zeros(3, int), q=q)
    with pytest.raises(DataError, match=r"q must have one row per target \(3\)"):
        Targets("joints", np.zeros(3, int), q=q[:2])
    with pytest.raises(DataError, match=r"row 3, column tool: index 5 out of range"):
        compensate(robot, robot, Targets("joints", np.array([0, 5, 0]), q=q))
    with pytest.raises(DataError, match="q must have 6 columns"):
        compensate(robot, robot, Targets("joints", np.zeros(3, int), q=q[:, :5]))


def test_a_result_of_another_robot_is_no_calibrated_robot(bench):
    from calib.export import calibrated_robot
    from calib.prior import Prior, PriorError

    robot, _ = bench
    with pytest.raises(PriorError, match="expected a calib.Prior"):
        calibrated_robot(robot, None)
    with pytest.raises(PriorError, match="the result is another robot's"):
        calibrated_robot(robot, Prior(np.zeros(5), (), np.zeros((0, 0)), np.eye(4), "other.json"))


@pytest.mark.parametrize("kwargs, message", [
    (dict(free=[]), "free: expected a non-empty list"),
    (dict(free="a2"), "free: expected a non-empty list"),
    (dict(beta=np.zeros(5)), "beta: expected 37 finite values"),
    (dict(joint_sigma=np.zeros(3)), "joint_sigma: expected 6 finite values"),
    (dict(joint_sigma=-np.ones(6)), "joint_sigma: expected 6 finite values"),
])
def test_analyze_names_its_bad_inputs(bench, kwargs, message):
    from calib.identifiability import analyze
    from calib.identify import initial_parameters
    from calib.model import CalibrationModel
    from calib.parameters import ParameterLayout

    robot, data = bench
    model = CalibrationModel(robot, data)
    layout = ParameterLayout.for_robot(robot)
    args = dict(beta=initial_parameters(model, model.poses(layout.nominal_kinematic(robot))), free=list(layout.names))
    args |= kwargs
    with pytest.raises(ParameterError, match=message):
        analyze(model, args.pop("beta"), args.pop("free"), **args)


@pytest.mark.parametrize("kwargs, message", [
    (dict(seed=-1), "seed: expected an integer >= 0"),
    (dict(seed="a"), "seed: expected an integer >= 0"),
    (dict(n_starts=0), "n_starts: expected an integer >= 1"),
    (dict(pool_size=0), "pool_size: expected an integer >= 1"),
])
def test_design_options_out_of_range_are_design_errors(bench, kwargs, message):
    from calib.design import DesignError, design

    robot, _ = bench
    with pytest.raises(DesignError, match=message):
        design(robot, 20, **kwargs)


def test_an_export_header_given_as_one_string_is_one_comment(bench):
    from calib.mjcf_export import robot_to_mjcf
    from calib.urdf_export import robot_to_urdf

    robot, _ = bench
    assert robot_to_urdf(robot, header="made by hand").count("<!--") == 1 + robot_to_urdf(robot).count("<!--")
    assert robot_to_mjcf(robot, header="made by hand").count("made by hand") == 1
    assert robot_to_mjcf(robot, header="one\ntwo").count("<!--") == 2 + robot_to_mjcf(robot).count("<!--")


@pytest.mark.parametrize("args, message", [
    ((np.zeros((5, 3)), np.zeros((3, 5))), "p_m and p_b must both have shape"),
    ((np.zeros((5, 3)), np.zeros((5, 3)), np.zeros((5, 1, 3)), None), "u_m and u_b must both be None"),
    ((np.full((5, 3), np.nan), np.zeros((5, 3))), "non-finite"),
    ((np.eye(3), np.eye(3), None, None, 0.0), "sigma_p must be a positive noise level"),
])
def test_register_names_its_bad_inputs(args, message):
    from calib.errors import RegistrationError
    from calib.registration import register

    with pytest.raises(RegistrationError, match=message):
        register(*args)


@pytest.mark.parametrize("change, error, message", [
    (dict(tool=np.array([0, 5])), DataError, r"tool indices must lie in 0\.\.2"),
    (dict(tool=np.array([0, -1])), DataError, r"tool indices must lie in 0\.\.2"),
    (dict(tool=np.array([0.0, 0.7])), DataError, "whole tool indices"),
    (dict(tool=np.array([0])), DataError, "tool must be 2 whole tool indices"),
    (dict(q=np.zeros((2, 5))), DataError, r"q must have shape \(N, 6\)"),
    (dict(q=np.zeros(6)), DataError, r"q must have shape \(N, 6\)"),
    (dict(tau=np.zeros((2, 5))), DataError, "tau must have the shape of q"),
    (dict(beta_kin=np.zeros(30)), ParameterError, "beta_kin must hold the 31 kinematic parameters"),
])
def test_tool_poses_refuses_arguments_that_do_not_fit_the_robot(bench, change, error, message):
    """Before: tool -1 wrapped to the last tool, a one-element tool array broadcast over
    every pose and a beta_kin one short computed silently; tool 5 was an IndexError."""
    from calib.kinematics import flange_transforms, tool_poses
    from calib.parameters import ParameterLayout, nominal_vector

    robot, _ = bench
    layout = ParameterLayout.for_robot(robot)
    args = dict(beta_kin=nominal_vector(robot)[layout.kinematic], q=np.zeros((2, 6)), tau=None,
                tool=np.array([0, 1]))
    assert len(robot.tools) == 3
    args.update(change)
    with pytest.raises(error, match=message):
        tool_poses(robot, **args)
    if "q" in change:
        with pytest.raises(error, match=message):
            flange_transforms(robot, args["beta_kin"], args["q"])


def test_a_freed_name_the_parameter_set_holds_is_refused(bench):
    """free a2, C2 with params ct+dh returned free = [a2]: C2 held at nominal without a word (the CSV
    audit of 2026-12-24)."""
    robot, data = bench
    with pytest.raises(ParameterError, match=r"^free: C2 not in the parameter set 'ct\+dh', which holds it at "
                                             r"nominal: use params 'ct\+dh\+c'"):
        calibrate(robot, data, CalibrationOptions(free=("a2", "C2"), params="ct+dh"))
    with pytest.raises(ParameterError, match=r"^free: a2, d3 not in the parameter set 'ct'.*params 'ct\+dh'"):
        calibrate(robot, data, CalibrationOptions(free=("a2", "d3"), params="ct"))


def test_nothing_left_free_is_a_result_not_a_crash(bench):
    """The generic scheme with every parameter held was an internal error in the statistics (a
    reshape of J's zero columns: exit 1, the CSV audit)."""
    from calib.parameters import CT_NAMES
    from calib.solvers import Status

    robot, data = bench
    res = calibrate(robot, data, CalibrationOptions(scheme="generic", params="ct", fix=CT_NAMES, bootstrap=3, cv=3))
    assert res.free == () and res.std == {} and res.std_sandwich == {}
    assert res.code in (Status.NO_FREE_PARAMETERS, Status.LOCAL_MINIMUM_SUSPECTED)
    assert res.status.endswith("(6 dof)") or "no free parameters" in res.status


def test_a_bootstrap_of_days_is_refused():
    """--bootstrap 100000000 started (5 ms a replicate: days; the CSV audit of 2026-12-24)."""
    with pytest.raises(ParameterError, match=r"^bootstrap: 100000000 replicates; expected at most 10000"):
        CalibrationOptions(bootstrap=100_000_000)
    CalibrationOptions(bootstrap=10_000)


@pytest.mark.parametrize("call, error, message", [
    (lambda r, d: calibrate(r, d, CalibrationOptions(joint_sigma="abc")), ParameterError, "joint sigma: expected numbers"),
    (lambda r, d: calibrate(r, d, CalibrationOptions(), validation="x.csv"), ParameterError,
     "validation: expected Measurements, got str"),
    (lambda r, d: load_measurements("x.csv", None), ParameterError, "expected (path, Robot), got (str, NoneType)"),
    (lambda r, d: validate_model(None, d), ParameterError, "expected (Robot, Measurements), got (NoneType, Measurements)"),
    (lambda r, d: compensate(r, r, None), ParameterError, "expected (Robot, Robot, Targets)"),
    (lambda r, d: design(r, 40, constraints="design.toml"), DesignError, "constraints: expected a Constraints"),
    (lambda r, d: design(r, 40, pool=np.zeros((3, 6))), DesignError, "pool: expected a Candidates"),
    (lambda r, d: transform_from_ct(np.zeros(5), "ZYX"), ParameterError, "ct: expected 6 numbers"),
    (lambda r, d: transform_from_ct(np.zeros(6), "ABC"), RobotFileError, "unknown Euler sequence 'ABC'"),
])
def test_library_inputs_of_the_wrong_kind_raise_documented_errors(bench, call, error, message):
    """The API audit: these raised ValueError, AttributeError or IndexError from deep inside."""
    robot, data = bench
    with pytest.raises(error) as info:
        call(robot, data)
    assert message in str(info.value)


def test_a_tool_keeps_its_own_transform():
    """Tool kept the caller's array: changed afterwards, it moved the tool in robot_to_toml's file
    but not in the cached kinematics (0.45 m apart), and a non-rigid matrix went unchecked (the
    library audit). The tool keeps a read-only copy."""
    from calib.bench import bench_problem
    from calib.robot import Robot, Tool, robot_to_toml

    robot = bench_problem(0)[0]
    T = np.eye(4)
    T[:3, 3] = [0.05, 0.0, 0.08]
    tool = Tool("smr", T)
    r = Robot("x", robot.joints, (tool,), robot.measurement)
    T[:3, 3] = [0.50, 0.0, 0.08]
    T[0, 0] = 3.0
    np.testing.assert_array_equal(tool.T_flange_tool[:3, 3], [0.05, 0.0, 0.08])
    assert "xyz = [0.05, 0.0, 0.08]" in robot_to_toml(r).replace("0.050", "0.05")
    with pytest.raises(ValueError, match="read-only"):
        tool.T_flange_tool[0, 3] = 1.0


def test_calibration_options_keep_their_own_ct_guess():
    """ct_guess was checked, then kept by reference: set to inf afterwards, the run diverged with
    numpy warnings instead of the ParameterError (the library audit)."""
    from calib.identify import CalibrationOptions

    guess = np.zeros(6)
    options = CalibrationOptions(scheme="generic", ct_guess=guess)
    guess[0] = np.inf
    assert np.isfinite(options.ct_guess).all()
    with pytest.raises(ValueError, match="read-only"):
        options.ct_guess[0] = 1.0


def test_a_prior_built_in_code_is_checked():
    """calib.Prior had no checks of its own: a short or NaN beta, a covariance of another shape
    reached calibrate as IndexError or LAPACK's "SVD did not converge"; an unknown free name and
    a 3 x 3 T_cmm_base passed silently (the library audit)."""
    from calib.prior import Prior, PriorError

    robot, data, _ = bench_problem(0)
    good = calibrate(robot, data, CalibrationOptions())
    base = dict(beta=good.beta, free=good.free, covariance=np.nan_to_num(good.covariance), T_cmm_base=good.T_cmm_base,
                source="code")
    for change, message in (({"beta": np.full_like(good.beta, np.nan)}, "beta: expected finite"),
                            ({"covariance": np.eye(3)}, "covariance: expected a 34 x 34 matrix \\(free\\)"),
                            ({"T_cmm_base": np.eye(3)}, "T_cmm_base: expected a finite 4 x 4"),
                            ({"beta": "abc"}, "beta: expected")):
        with pytest.raises(PriorError, match=message):
            Prior(**(base | change))
    for change, message in (({"beta": good.beta[:10]}, "10 parameters, but robot"),
                            ({"free": ("zz9", *good.free[1:])}, "no parameter 'zz9'")):
        prior = Prior(**(base | change))
        with pytest.raises(PriorError, match=message):
            calibrate(robot, data, CalibrationOptions(scheme="generic", fix="none", prior=prior, free=("a2",)))



def test_robots_compare_and_hash_by_value():
    """Robot == Robot raised "the truth value of an array is ambiguous" (a Tool's transform), and
    hash(robot) a TypeError (the library audit); a calibrated robot read back equals the one made."""
    from dataclasses import replace

    robot = bench_problem(0)[0]
    same = replace(robot, tools=tuple(Tool(t.name, t.T_flange_tool.copy()) for t in robot.tools))
    assert robot == same and hash(robot) == hash(same)
    moved = robot.tools[0].T_flange_tool.copy()
    moved[0, 3] += 1e-6
    assert robot != replace(robot, tools=(Tool(robot.tools[0].name, moved), *robot.tools[1:]))
    assert robot != robot.with_measurement(sigma_p=1e-5)


def test_a_calibrated_angle_a_turn_beyond_the_file_s_range_is_wrapped():
    """A nominal theta of -6.283 (within a robot file's 2 pi) calibrated to -6.287 made a robot no
    file could hold: export stopped at "not an angle in radians: degrees?", naming neither file nor
    joint (the review audit). The calibrated robot takes the same rotation a turn nearer zero."""
    from dataclasses import replace

    from calib.export import calibrated_robot
    from calib.kinematics import tool_poses
    from calib.parameters import ParameterLayout
    from calib.prior import Prior

    robot = bench_problem(0)[0]
    robot = replace(robot, joints=(robot.joints[0], replace(robot.joints[1], theta=-6.283), *robot.joints[2:]))
    layout = ParameterLayout.for_robot(robot)
    beta = layout.nominal(robot)
    beta[layout.index["theta2"]] = -6.287
    cal = calibrated_robot(robot, Prior(beta, (), np.zeros((0, 0)), np.eye(4), "result.json"))
    assert cal.joints[1].theta == pytest.approx(-6.287 + 2 * math.pi, abs=1e-12)
    q = np.random.default_rng(0).uniform(-1, 1, (5, robot.n_joints))
    tool = np.zeros(5, int)
    want = tool_poses(robot, beta[layout.kinematic], q, None, tool)
    got = tool_poses(cal, ParameterLayout.for_robot(cal).nominal(cal)[layout.kinematic], q, None, tool)
    np.testing.assert_allclose(got.p, want.p, atol=1e-12)


def test_small_library_entry_points_name_their_bad_input():
    """Bare numpy or csv errors from public entry points (the library audit): a 3 x 3 T_cmm_base was an
    IndexError, pose weights of another length numpy's "shape-mismatch", negative ones taken, bytes
    given to parse_measurements a TypeError."""
    from calib.data import parse_measurements
    from calib.model import CalibrationModel
    from calib.parameters import nominal_vector

    robot, data, _ = bench_problem(0)
    for T in (np.eye(3), np.diag([2.0, 1.0, 1.0, 1.0])):
        with pytest.raises(ParameterError, match="T_cmm_base: expected a finite 4 x 4 rigid transform"):
            nominal_vector(robot, T)
    for w in (np.ones(3), -np.ones(data.n_poses)):
        with pytest.raises(ParameterError, match="pose_weights: expected"):
            CalibrationModel(robot, data, pose_weights=w)
    with pytest.raises(DataError, match="expected the CSV as text"):
        parse_measurements(b"q1,q2\n", robot)
