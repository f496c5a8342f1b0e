"""Hayati's tilt beta_i of a joint before the last: A_i ... Rx(alpha_i) Ry(beta_i) (5.3.1,
docs/parallel-tilt.md): the chain, its derivatives, the robot file, identifiability and the
calibration of a tilt DH cannot hold."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import perturbed_truth, random_configs, random_robot, synthesize, urdf_measurements
from test_tilt import _arm_urdf  # test_tilt's 3R arm: joints 2 and 3 parallel, joint 3's axis tilted

from calib.data import Measurements
from calib.errors import RobotFileError
from calib.frames import link_fixed_transform, rot_x, rot_y, rot_z, trans
from calib.ik import single_pose
from calib.kinematics import tool_poses
from calib.model import CalibrationModel
from calib.parameters import ParameterLayout, transform_from_ct
from calib.robot import robot_from_dict, robot_to_toml


def _with_hayati(robot, joints, beta=0.0):
    """The robot with Hayati's beta on the given 1-based joints."""
    js = list(robot.joints)
    for i in joints:
        js[i - 1] = replace(js[i - 1], beta=beta)
    return replace(robot, joints=tuple(js))


def _written_out(robot, beta, q, tau, tool):
    """T_cmm_tool of the chain written out with frames.py's elementary transforms, one pose."""
    v = dict(zip(ParameterLayout.for_robot(robot).names, beta, strict=True))
    T = transform_from_ct(beta[ParameterLayout.for_robot(robot).ct], robot.measurement.euler)
    for i, j in enumerate(robot.joints, start=1):
        angle = v[f"theta{i}"] + (q[i - 1] if j.kind == "revolute" else 0.0)
        if j.compliance:
            angle += v[f"C{i}"] * tau[i - 1]
        d = v[f"d{i}"] + (q[i - 1] if j.kind == "prismatic" else 0.0)
        T = T @ trans(z=d) @ rot_z(angle) @ trans(x=v[f"a{i}"]) @ rot_x(v[f"alpha{i}"])
        if j.extended:
            T = T @ trans(y=v[f"b{i}"])
        if j.beta is not None:
            T = T @ rot_y(v[f"beta{i}"])
    return T @ robot.tools[tool].T_flange_tool


def _central_fd(f, x, step):
    """-d f / d x by central differences: the model's Jacobians are of the prediction, f of the residual."""
    cols = []
    for k in range(x.size):
        e = np.zeros_like(x)
        e[k] = step[k]
        cols.append(-(f(x + e) - f(x - e)) / (2 * step[k]))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("kinds,kind,hayati", [("RRRRRR", "P", (2, 3)), ("RRPRR", "PZ", (1, 4)),
                                                ("RPRRR", "T", (3,))])
def test_the_chain_and_both_jacobians_with_hayati_tilts(kinds, kind, hayati):
    """tool_poses and the IK's single-pose walk equal the written-out chain; the generic and nested
    Jacobians equal central differences (beta columns too, next to the alpha they follow)."""
    rng = np.random.default_rng(11)
    robot = _with_hayati(random_robot(rng, kinds=kinds, kind=kind, n_tools=2), hayati)
    layout = ParameterLayout.for_robot(robot)
    for i in hayati:
        k = layout.index[f"beta{i}"]
        assert layout.names[k - 1] == f"alpha{i}" and layout.kinds[k] == "angle"
    beta = perturbed_truth(robot, rng)
    beta[[layout.index[f"beta{i}"] for i in hayati]] = rng.normal(0, 0.01, len(hayati))
    n = 20
    q = random_configs(robot, rng, n)
    tau = rng.uniform(-30, 30, q.shape)
    tool = rng.integers(0, 2, n)
    data = synthesize(robot, beta, q, tau, tool, rng, noise=True)
    model = CalibrationModel(robot, data)
    T_cmm_base = transform_from_ct(beta[layout.ct], robot.measurement.euler)
    poses = tool_poses(robot, beta[layout.kinematic], q, tau, tool)
    for k in range(n):
        T = _written_out(robot, beta, q[k], tau[k], tool[k])
        np.testing.assert_allclose(T_cmm_base[:3, :3] @ poses.p[k] + T_cmm_base[:3, 3], T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(T_cmm_base[:3, :3] @ poses.R[k], T[:3, :3], atol=1e-12)
        single = single_pose(robot, beta[layout.kinematic], q[k], tau[k], int(tool[k]))
        np.testing.assert_allclose(single.p, poses.p[k], atol=1e-12)
        np.testing.assert_allclose(single.R, poses.R[k], atol=1e-12)
    b0 = beta + rng.normal(0, 1e-3, beta.size) * (np.array(layout.kinds) != "compliance")
    step = np.where(np.array(layout.kinds) == "compliance", 1e-8, 1e-6)
    _, J = model.jacobian(b0)
    J_fd = _central_fd(model.residual, b0, step)
    scale = np.maximum(np.abs(J_fd).max(axis=0), 1e-3 * np.abs(J_fd).max())
    assert (np.abs(J - J_fd).max(axis=0) / scale).max() < 1e-6
    bk = b0[: model.n_kin]
    _, Jn, _ = model.reduced_jacobian(bk)
    Jn_fd = _central_fd(model.reduced_residual, bk, step[: model.n_kin])
    scale = np.maximum(np.abs(Jn_fd).max(axis=0), 1e-3 * np.abs(Jn_fd).max())
    assert (np.abs(Jn - Jn_fd).max(axis=0) / scale).max() < 1e-6


def test_the_simulator_builds_the_same_link(rng):
    """sim.world.build's link transform (the MuJoCo body of a user's robot) is frames.py's."""
    from sim.world.build import link_transform

    robot = _with_hayati(random_robot(rng, kinds="RRRR"), (2,), beta=0.003)
    beta_kin = ParameterLayout.for_robot(robot).nominal_kinematic(robot)
    for i in range(1, robot.n_joints + 1):
        np.testing.assert_allclose(link_transform(beta_kin, robot, i), link_fixed_transform(robot.joints[i - 1]),
                                   atol=1e-15)


def _table(n=3, hayati=None, last=None):
    joints = [{"kind": "revolute", "d": 0.1, "theta": 0.0, "a": 0.3, "alpha": 0.0, "limits": [-3.0, 3.0]}
              for _ in range(n)]
    if hayati is not None:
        joints[hayati] |= {"beta": 0.002}
    if last is not None:
        joints[-1] |= last
    return {"name": "arm", "joint": joints}


def test_the_robot_file_takes_beta_alone_before_the_last_joint():
    robot = robot_from_dict(_table(hayati=1))
    assert robot.joints[1].hayati and not robot.joints[1].extended and robot.joints[1].beta == 0.002
    assert ParameterLayout.for_robot(robot).names[:10] == ("d1", "theta1", "a1", "alpha1", "d2", "theta2", "a2",
                                                           "alpha2", "beta2", "d3")
    import tomllib
    again = robot_from_dict(tomllib.loads(robot_to_toml(robot)))
    assert again == robot


@pytest.mark.parametrize("table,expected", [
    (_table(last={"beta": 0.0}), "joint[2]: extended DH needs both 'b' and 'beta'"),
    (_table(last={"b": 0.0}), "joint[2]: extended DH needs both 'b' and 'beta'"),
    ({"joint": [{"kind": "revolute", "d": 0.0, "theta": 0.0, "a": 0.3, "alpha": 0.0, "limits": [-1, 1], "b": 0.0},
                {"kind": "revolute", "d": 0.0, "theta": 0.0, "a": 0.3, "alpha": 0.0, "limits": [-1, 1]}]},
     "joint[0]: extended DH needs both 'b' and 'beta'"),
    ({"joint": [{"kind": "revolute", "d": 0.0, "theta": 0.0, "a": 0.3, "alpha": 0.0, "limits": [-1, 1], "b": 0.0,
                 "beta": 0.0},
                {"kind": "revolute", "d": 0.0, "theta": 0.0, "a": 0.3, "alpha": 0.0, "limits": [-1, 1]}]},
     "joint[0]: only the last joint may have extended-DH 'b' and 'beta'"),
    (_table(hayati=0) | {"joint": [_table(hayati=0)["joint"][0] | {"beta": 100.0}] + _table()["joint"][1:]},
     "joint[0].beta: 100 rad is not an angle in radians"),
])
def test_beta_where_it_cannot_be_is_refused(table, expected):
    with pytest.raises(RobotFileError, match=expected.replace("(", r"\(").replace("[", r"\[").replace("]", r"\]")):
        robot_from_dict(table)


def test_a_robot_built_in_code_with_beta_alone_on_its_last_joint_is_refused(rng):
    robot = random_robot(rng, kinds="RRR", extended=False)
    with pytest.raises(RobotFileError, match="the last joint's extended DH needs both b and beta"):
        _with_hayati(robot, (3,))


def test_beta_of_a_pair_that_is_not_parallel_is_redundant(rng):
    """Two lines' relative placement has four dof, DH's four: beta_i of non-parallel axes is one
    parameter too many, which the analysis finds (the chain's d_{i+1} and theta_{i+1} take it)."""
    from calib.identifiability import analyze

    robot = random_robot(rng, kinds="RRRRRR", kind="T", n_tools=1)
    tilted = _with_hayati(robot, (3,))
    beta = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 40)
    tau = rng.uniform(-30, 30, q.shape)
    tool = np.zeros(40, dtype=int)
    layout = ParameterLayout.for_robot(tilted)
    b_t = np.insert(beta, layout.index["beta3"], 0.0)
    data = synthesize(tilted, b_t, q, tau, tool)
    names = ParameterLayout.for_robot(robot).names
    plain = analyze(CalibrationModel(robot, synthesize(robot, beta, q, tau, tool)), beta, list(names))
    more = analyze(CalibrationModel(tilted, data), b_t, list(layout.names))
    assert len(more.suggested_fixed) == len(plain.suggested_fixed) + 1
    # named as what it is, not "practical non-identifiability; spread the poses" (the Hayati audit)
    (group,) = [g for g in more.dependent if "beta3" in g.names]
    assert "Hayati's beta3 on joints 3 and 4" in group.cause and "one too many" in group.cause, group.cause
    assert "spread the poses" not in group.cause


@pytest.mark.parametrize("tilt", [0.0, 1e-3])
def test_a_tilt_of_parallel_axes_is_calibrated_with_hayatis_beta(tmp_path, tilt):
    """DH alone ends ~35x above the noise on a 1 mrad tilt (test_tilt); with beta2 free the fit
    reaches the noise, beta2 is the tilt within 4 sigma and the tilt test is quiet. Measured through
    yourdfpy's FK of the true URDF, independent of calib."""
    from calib.identify import CalibrationOptions, calibrate
    from calib.urdf_import import import_urdf, urdf_fk

    (tmp_path / "nominal.urdf").write_text(_arm_urdf(0.0))
    (tmp_path / "true.urdf").write_text(_arm_urdf(tilt))
    imp = import_urdf(tmp_path / "nominal.urdf", "base", "tip")
    robot = _with_hayati(imp.robot, (2,))
    sigma = 2e-5
    data = urdf_measurements(tmp_path / "true.urdf", "base", "tip", imp.joint_names, 80, sigma)
    plain = calibrate(imp.robot, data, CalibrationOptions(fix="auto"))
    result = calibrate(robot, data, CalibrationOptions(fix="auto"))
    assert result.converged and "beta2" in result.free
    assert result.variance_factor < 1.6, result.variance_factor
    est, std = result.params["beta2"], result.std["beta2"]
    assert 0 < std < 2e-4
    assert abs(abs(est) - tilt) < 4 * std, (est, std)
    assert not any("across their common normal" in w for w in result.warnings), result.warnings
    if tilt:
        assert plain.variance_factor > 10 * result.variance_factor  # DH alone could not hold it
        # beta2 in the file but held: the advice is to free it, not to add it (the Hayati audit)
        held = calibrate(robot, data, CalibrationOptions(fix=(*result.fixed, "beta2")))
        (said,) = [w for w in held.warnings if "joints 2 and 3 are parallel" in w]
        assert "beta2" in said and "is held" in said and "free beta2" in said and "add 'beta" not in said, said
    # Fresh poses: the calibrated model predicts the true robot to the noise's level.
    rng = np.random.default_rng(5)
    q = rng.uniform(-2.5, 2.5, (50, 3))
    truth = urdf_fk(tmp_path / "true.urdf", "base", ["tip"], imp.joint_names, q)[:, 0, :3, 3]
    fresh = Measurements(q, None, np.zeros(50, dtype=int), truth, np.zeros((50, 0, 3)))
    pred = CalibrationModel(robot, fresh).predict(result.beta).p
    assert np.sqrt(np.mean(np.sum((pred - truth) ** 2, axis=1))) < 3 * sigma



ARM_TOML = """name = "tilted"
[[joint]]
kind = "revolute"
d = 0.5
theta = 0.0
a = 0.0
alpha = -1.5707963267948966
limits = [-3.0, 3.0]
[[joint]]
kind = "revolute"
d = 0.1
theta = 0.0
a = 0.4
alpha = 0.0
beta = 0.0
limits = [-3.0, 3.0]
compliance = true
[[joint]]
kind = "revolute"
d = 0.0
theta = 0.0
a = 0.3
alpha = 1.5707963267948966
limits = [-3.0, 3.0]
[[tool]]
name = "smr"
xyz = [0.05, 0.02, 0.1]
[measurement]
kind = "P"
sigma_p = 2.0e-5
"""


def test_a_robot_file_with_hayatis_beta_through_calibrate_and_export(tmp_path, capsys):
    """The CLI path: a robot.toml with beta on joint 2 (parallel to 3), P data of a truth tilted by
    0.8 mrad there (calib's own chain: this checks the file contract; the physics is checked above
    through yourdfpy), calibrate, export as robot.toml, URDF and MJCF: each reproduces the
    calibrated FK to 1e-9 m (yourdfpy and MuJoCo for the URDF and MJCF)."""
    import json

    import mujoco

    from calib.data import measurements_to_csv
    from calib.robot import load_robot
    from calib.urdf_import import urdf_fk
    from fkcal.cli import main

    (tmp_path / "robot.toml").write_text(ARM_TOML)
    robot = load_robot(tmp_path / "robot.toml")
    layout = ParameterLayout.for_robot(robot)
    assert "beta2" in layout.names
    rng = np.random.default_rng(3)
    truth = perturbed_truth(robot, rng)
    truth[layout.index["beta2"]] = 8e-4
    q = random_configs(robot, rng, 60)
    tau = rng.uniform(-40, 40, q.shape)
    data = synthesize(robot, truth, q, tau, np.zeros(60, dtype=int), rng, noise=True)
    (tmp_path / "cal.csv").write_text(measurements_to_csv(data, robot))
    assert main(["calibrate", "--robot", str(tmp_path / "robot.toml"), "--data", str(tmp_path / "cal.csv"),
                 "--out", str(tmp_path / "result.json")]) == 0
    result = json.loads((tmp_path / "result.json").read_text())
    assert "beta2" in result["free"]
    assert abs(result["params"]["beta2"] - 8e-4) < 4 * result["std"]["beta2"], result["params"]["beta2"]
    for fmt, name in (("toml", "cal.toml"), ("urdf", "cal.urdf"), ("mjcf", "cal.xml")):
        assert main(["export", str(tmp_path / "result.json"), "--robot", str(tmp_path / "robot.toml"),
                     "--format", fmt, "--out", str(tmp_path / name)]) == 0
    capsys.readouterr()
    calibrated = load_robot(tmp_path / "cal.toml")
    assert calibrated.joints[1].hayati and calibrated.joints[1].beta == result["params"]["beta2"]
    qv = random_configs(robot, rng, 20)
    beta_kin = np.array([result["params"][n] for n in layout.names[layout.kinematic]])
    ref = tool_poses(robot, beta_kin, qv, None, np.zeros(20, dtype=int))
    again = tool_poses(calibrated, layout.nominal_kinematic(calibrated), qv, None, np.zeros(20, dtype=int))
    assert np.abs(again.p - ref.p).max() < 1e-12
    names = [f"joint{i}" for i in (1, 2, 3)]
    T = urdf_fk(tmp_path / "cal.urdf", "base", ["smr"], names, qv)[:, 0]
    assert np.abs(T[:, :3, 3] - ref.p).max() < 1e-9 and np.abs(T[:, :3, :3] - ref.R).max() < 1e-9
    m = mujoco.MjModel.from_xml_path(str(tmp_path / "cal.xml"))
    d = mujoco.MjData(m)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "smr")
    for n in range(20):
        d.qpos[:] = qv[n]
        mujoco.mj_kinematics(m, d)
        assert np.abs(d.site_xpos[sid] - ref.p[n]).max() < 1e-9
        assert np.abs(d.site_xmat[sid].reshape(3, 3) - ref.R[n]).max() < 1e-9


@pytest.mark.parametrize("tilt", [0.0, 1e-3, 0.02])
def test_import_urdf_hayati_is_exact_where_dh_runs_off_or_drops_the_tilt(tmp_path, capsys, tilt):
    """--hayati: a near-parallel pair gets beta = its tilt and d = 0, and the FK check passes at
    rounding (plain DH puts the 0.02 rad pair's normal 20 m away: d2 = 20.1, d3 = -20.0)."""
    from calib.robot import load_robot
    from fkcal.cli import main

    (tmp_path / "arm.urdf").write_text(_arm_urdf(tilt))
    assert main(["import-urdf", str(tmp_path / "arm.urdf"), "--base", "base", "--tip", "tip", "--hayati",
                 "--out", str(tmp_path / "arm.toml")]) == 0
    out = capsys.readouterr().out
    robot = load_robot(tmp_path / "arm.toml")
    assert [j.hayati for j in robot.joints] == [False, True, False]  # joint 1 is 90 deg from joint 2
    j2 = robot.joints[1]
    assert j2.d == 0.0 and abs(abs(j2.beta) - tilt) < 1e-12 and abs(j2.alpha) < 1e-12
    assert all(abs(j.d) < 1.0 for j in robot.joints)
    err = float(out.split("max position error ")[1].split(" m")[0])
    assert err < 1e-12 and "beta deg" in out and "Hayati's beta2" in out
    if tilt:
        assert main(["import-urdf", str(tmp_path / "arm.urdf"), "--base", "base", "--tip", "tip",
                     "--out", str(tmp_path / "plain.toml")]) == (0 if tilt > 0.01 else 2)
        capsys.readouterr()


def test_hayati_import_calibrate_and_export_into_the_template(tmp_path, capsys):
    """The workflow: import the drawing's URDF with --hayati, calibrate on data of a robot whose
    elbow is tilted 1 mrad (yourdfpy's FK of its URDF), export back into the drawing's URDF
    (--template) and into a new MJCF: both predict the true robot to the noise's level at fresh
    poses, measured by yourdfpy and MuJoCo."""
    import mujoco

    from calib.data import measurements_to_csv
    from calib.robot import load_robot
    from calib.urdf_import import urdf_fk
    from fkcal.cli import main

    (tmp_path / "nominal.urdf").write_text(_arm_urdf(0.0))
    (tmp_path / "true.urdf").write_text(_arm_urdf(1e-3))
    assert main(["import-urdf", str(tmp_path / "nominal.urdf"), "--base", "base", "--tip", "tip", "--hayati",
                 "--out", str(tmp_path / "robot.toml")]) == 0
    robot = load_robot(tmp_path / "robot.toml")
    names = ["j1", "j2", "j3"]
    sigma = 2e-5
    data = urdf_measurements(tmp_path / "true.urdf", "base", "tip", names, 80, sigma)
    (tmp_path / "cal.csv").write_text(measurements_to_csv(data, robot))
    assert main(["calibrate", "--robot", str(tmp_path / "robot.toml"), "--data", str(tmp_path / "cal.csv"),
                 "--ct-guess", "0,0,0,0,0,0", "--out", str(tmp_path / "result.json")]) == 0
    assert main(["export", str(tmp_path / "result.json"), "--robot", str(tmp_path / "robot.toml"), "--format", "urdf",
                 "--template", str(tmp_path / "nominal.urdf"), "--base", "base", "--tip", "tip",
                 "--out", str(tmp_path / "calibrated.urdf")]) == 0
    assert main(["export", str(tmp_path / "result.json"), "--robot", str(tmp_path / "robot.toml"), "--format", "mjcf",
                 "--out", str(tmp_path / "calibrated.xml")]) == 0
    capsys.readouterr()
    q = np.random.default_rng(8).uniform(-2.5, 2.5, (40, 3))
    truth = urdf_fk(tmp_path / "true.urdf", "base", ["tip"], names, q)[:, 0, :3, 3]
    exported = urdf_fk(tmp_path / "calibrated.urdf", "base", ["tip"], names, q)[:, 0, :3, 3]
    # The data's frame is the URDF base (CT ~ identity): compare in it, both ways.
    rms = float(np.sqrt(np.mean(np.sum((exported - truth) ** 2, axis=1))))
    assert rms < 3 * sigma, rms
    m = mujoco.MjModel.from_xml_path(str(tmp_path / "calibrated.xml"))
    d = mujoco.MjData(m)
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tip")
    T_cmm_base = np.array(__import__("json").loads((tmp_path / "result.json").read_text())["T_cmm_base"])
    worst = 0.0
    for n in range(40):
        d.qpos[:] = q[n]
        mujoco.mj_kinematics(m, d)
        p = T_cmm_base[:3, :3] @ d.site_xpos[sid] + T_cmm_base[:3, 3]
        worst = max(worst, float(np.linalg.norm(p - truth[n])))
    assert worst < 6 * sigma, worst


def _lift_urdf(tilt_rad: float) -> str:
    """A Tiago-like chain: a prismatic lift along z, then a shoulder about z (parallel to it) whose
    axis is tilted by ``tilt_rad`` about y, across the x-going normal; then two joints about y."""
    def joint(name, kind, parent, child, xyz, rpy="0 0 0", axis="0 0 1"):
        return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
                f'<origin xyz="{xyz}" rpy="{rpy}"/><axis xyz="{axis}"/>'
                '<limit lower="-3" upper="3" effort="1" velocity="1"/></joint>')
    links = "".join(f'<link name="{n}"/>' for n in ("base", "l1", "l2", "l3", "l4", "tip"))
    return (f'<?xml version="1.0"?><robot name="lift">{links}'
            + joint("lift", "prismatic", "base", "l1", "0 0 0.3")
            + joint("shoulder", "revolute", "l1", "l2", "0.1 0 0.2", rpy=f"0 {tilt_rad!r} 0")
            + joint("elbow", "revolute", "l2", "l3", "0.3 0 0", axis="0 1 0")
            + joint("wrist", "revolute", "l3", "l4", "0.25 0 0", axis="1 0 0")
            + '<joint name="ee" type="fixed"><parent link="l4"/><child link="tip"/>'
              '<origin xyz="0.1 0.03 0.05" rpy="0 0 0"/></joint></robot>')


def test_a_tilt_between_a_prismatic_joint_and_a_parallel_revolute_one(tmp_path):
    """The robots audit's Tiago: a torso lift parallel to the shoulder, tilted in the truth, ended at
    variance factor 73.7 with nothing naming the pair (the test took revolute pairs only). Now the
    tilt test names it, and --hayati's beta1 fits it to the noise (yourdfpy's FK of the true URDF)."""
    from calib.identify import CalibrationOptions, calibrate
    from calib.urdf_import import import_urdf

    (tmp_path / "nominal.urdf").write_text(_lift_urdf(0.0))
    (tmp_path / "true.urdf").write_text(_lift_urdf(2e-3))
    plain = import_urdf(tmp_path / "nominal.urdf", "base", "tip")
    tilted = import_urdf(tmp_path / "nominal.urdf", "base", "tip", hayati=True)
    assert [j.hayati for j in tilted.robot.joints] == [True, False, False, False]
    data = urdf_measurements(tmp_path / "true.urdf", "base", "tip", plain.joint_names, 80, 2e-5)
    dh = calibrate(plain.robot, data, CalibrationOptions(fix="auto"))
    (test,) = [t for t in dh.parallel_tilt if t.joint == 1]
    assert dh.variance_factor > 10 and test.significant and abs(abs(test.tilt_rad) - 2e-3) < 2e-4, test
    assert any("joints 1 and 2 are parallel" in w and "beta1" in w for w in dh.warnings), dh.warnings
    fit = calibrate(tilted.robot, data, CalibrationOptions(fix="auto"))
    assert fit.variance_factor < 1.6 and "beta1" in fit.free
    assert abs(abs(fit.params["beta1"]) - 2e-3) < 4 * fit.std["beta1"], (fit.params["beta1"], fit.std["beta1"])
    assert not any(t.significant for t in fit.parallel_tilt)



def _scara(rng):
    """A SCARA (R, R, P, R, all axes parallel, the roll on the quill's line), extended last link, two
    tools (the statistics audit's)."""
    from calib.robot import Joint, MeasurementSpec, Robot, Tool, transform_from_xyz_rpy

    rows = [(0.4, 0.0, 0.35, 0.0), (0.0, 0.2, 0.3, 0.0), (0.05, 0.0, 0.0, 0.0), (0.1, 0.0, 0.0, 0.0)]
    joints = tuple(Joint("prismatic" if i == 2 else "revolute", d, th, a, al,
                         (-0.15, 0.15) if i == 2 else (-2.5, 2.5), b=0.0 if i == 3 else None,
                         beta=0.0 if i == 3 else None) for i, (d, th, a, al) in enumerate(rows))
    tools = tuple(Tool(f"t{t}", transform_from_xyz_rpy(rng.uniform(-0.08, 0.08, 3), rng.uniform(-0.5, 0.5, 3)))
                  for t in range(2))
    return Robot("scara", joints, tools, MeasurementSpec(kind="P", sigma_p=2e-5))


@pytest.mark.parametrize("tilt_at", [2, 3])
@pytest.mark.parametrize("seed", [0, 2])  # (seed 1's tools let the extended last link take frame 3's tilt: vf 0.86)
def test_one_tilt_of_a_scara_names_one_pair_and_no_absurd_tilt(tilt_at, seed):
    """With prismatic pairs tested, a SCARA's 1 mrad tilt at frame 3 also made pair 2 "significant"
    (score 35-45), and at frame 2 the pair 3, whose column the model mimics to 5e-8, reported a tilt
    of -3.2 rad with pair 2's score and share (the statistics audit). Now the tilted pair alone is
    named, its tilt within 30 %. The truth: this chain with Hayati's Ry(tilt) after A_i (checked
    against the written-out chain above)."""
    from calib.identify import CalibrationOptions, calibrate

    rng = np.random.default_rng(seed)
    robot = _scara(rng)
    truth = perturbed_truth(robot, rng)
    tilted = _with_hayati(robot, (tilt_at,))
    layout = ParameterLayout.for_robot(tilted)
    truth_tilted = np.insert(truth, layout.index[f"beta{tilt_at}"], 1e-3)
    q = np.repeat(random_configs(robot, rng, 30), 2, axis=0)
    tool = np.tile([0, 1], 30)
    data = synthesize(tilted, truth_tilted, q, None, tool, rng, noise=True)
    result = calibrate(robot, data, CalibrationOptions(fix="auto"))
    named = [t for t in result.parallel_tilt if t.significant]
    assert [t.joint for t in named] == [tilt_at], result.parallel_tilt
    assert abs(abs(named[0].tilt_rad) - 1e-3) < 3e-4, named
    assert all(abs(t.tilt_rad) < 0.05 for t in result.parallel_tilt), result.parallel_tilt
    # the others report their test given the named tilt (far below the limits); one past them on its own
    # says which pair explains it (JSON explained_by): frame 3's tilt scores 29-41 at pair 2 alone, frame
    # 2's 51 at pair 3
    others = [t for t in result.parallel_tilt if t.joint != tilt_at]
    assert all(t.score < 25 and t.explained_by in (None, tilt_at) for t in others), others
    explained = [t for t in others if t.explained_by is not None]
    assert [t.joint for t in explained] == [5 - tilt_at], others
    assert all(t.to_json()["explained_by"] == [tilt_at, tilt_at + 1] for t in explained)


def test_a_large_tilt_is_named_as_no_small_tilt():
    """A one-step estimate of 0.48 rad (a 0.5 rad tilt in the truth) is no small tilt: a warning says
    to check the geometry, not to add beta; 0.2 rad is still named a tilt, its estimate within 1 %."""
    from calib.identify import CalibrationOptions, calibrate

    for tilt, small in ((0.2, True), (0.5, False)):
        rng = np.random.default_rng(0)
        robot = _scara(rng)
        truth = perturbed_truth(robot, rng)
        tilted = _with_hayati(robot, (2,))
        truth_tilted = np.insert(truth, ParameterLayout.for_robot(tilted).index["beta2"], tilt)
        q = np.repeat(random_configs(robot, rng, 30), 2, axis=0)
        data = synthesize(tilted, truth_tilted, q, None, np.tile([0, 1], 30), rng, noise=True)
        result = calibrate(robot, data, CalibrationOptions(fix="auto"))
        (pair,) = [t for t in result.parallel_tilt if t.joint == 2]
        said = [w for w in result.warnings if "joints 2 and 3 are parallel" in w]
        if small:
            assert pair.significant and not pair.not_small and abs(pair.tilt_rad - tilt) < 0.01 * tilt, pair
            assert len(said) == 1 and "add 'beta = 0.0'" in said[0]
        else:
            assert pair.not_small and not pair.significant and pair.to_json()["not_small"] is True, pair
            assert len(said) == 1 and "no small tilt" in said[0] and "check the robot file's geometry" in said[0]


def test_the_tilt_score_is_chi_square_1_for_t_data_too():
    """A T pose has 12 rows and 6 degrees of freedom: the test's variance factor divided by rows - n, and
    every T score came out ~2 times chi-square(1)'s (mean 2.07, 22 % above 3.84: the tilt-statistics
    audit). With no tilt in the truth the mean score over 60 noise draws is now 1 (sd of the mean 0.18)."""
    from calib.identify import CalibrationOptions, calibrate

    rng = np.random.default_rng(21)
    base = random_robot(rng, "RRRRR", kind="T", n_tools=1, compliance=False)
    robot = replace(base, joints=tuple(replace(j, alpha=0.0) if i == 1 else j for i, j in enumerate(base.joints)))
    truth = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 40)
    scores = []
    for _ in range(60):
        data = synthesize(robot, truth, q, None, np.zeros(40, dtype=int), rng, noise=True)
        result = calibrate(robot, data, CalibrationOptions(fix="auto"))
        (pair,) = [t for t in result.parallel_tilt if t.joint == 2]
        scores.append(pair.score)
        assert not pair.significant
    assert 0.55 < np.mean(scores) < 1.45, np.mean(scores)


def test_a_weaker_tilt_behind_a_stronger_one_is_named_too():
    """A UR-like arm tilted 1 mrad at its shoulder-elbow pair and 0.2 mrad at the elbow-wrist pair: the
    strong tilt's residue in the cost and the variance factor hid the weak one (named in 0 of 100 draws:
    the tilt-statistics audit), and only a second calibration, after adding beta2, found it. Now the
    forward selection tests every pair again given the taken ones: both named, each tilt within 20 %."""
    import tempfile
    from pathlib import Path

    from test_urdf import UR10E

    from calib.identify import CalibrationOptions, calibrate
    from calib.urdf_import import import_urdf

    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "ur.urdf").write_text(UR10E)
        robot = import_urdf(Path(d) / "ur.urdf", "base_link", "tool0", extended=True).robot
    robot = replace(robot, tools=(robot.tools[0].__class__("smr", np.array([[1, 0, 0, 0.05], [0, 1, 0, 0.03],
                                                                             [0, 0, 1, 0.1], [0, 0, 0, 1.0]])),))
    rng = np.random.default_rng(4)
    truth = perturbed_truth(robot, rng)
    tilted = _with_hayati(robot, (2, 3))
    layout = ParameterLayout.for_robot(tilted)
    b = np.insert(truth, ParameterLayout.for_robot(robot).index["d3"], 1e-3)  # beta2 sits before d3
    b = np.insert(b, layout.index["beta3"], 2e-4)
    assert b.size == layout.n
    q = random_configs(robot, rng, 80)
    data = synthesize(tilted, b, q, None, np.zeros(80, dtype=int), rng, noise=True)
    result = calibrate(robot, data, CalibrationOptions(fix="auto"))
    named = {t.joint: t for t in result.parallel_tilt if t.significant}
    assert set(named) == {2, 3}, result.parallel_tilt
    assert abs(abs(named[2].tilt_rad) - 1e-3) < 2e-4 and abs(abs(named[3].tilt_rad) - 2e-4) < 4e-5, named
    # the second was tested on the cost the first leaves, and its warning says so
    assert named[3].given == (2,) and named[3].to_json()["given"] == [[2, 3]] and named[2].given == ()
    (said,) = [w for w in result.warnings if "joints 3 and 4 are parallel" in w]
    assert "of the cost left by the tilt of joints 2-3" in said, said


def test_the_parallel_pairs_read_hayatis_beta_too(rng):
    """A pair tilted 0.02 rad by its beta is no parallel pair of the tilt test (it read alpha alone), and
    the analysis names a near-parallel one by both angles, without a value (the whole-diff review)."""
    from calib.identifiability import axis_tilt_sin
    from calib.tilt import parallel_pairs

    robot = random_robot(rng, "RRRR")
    flat = replace(robot, joints=tuple(replace(j, alpha=0.0) if i == 1 else j for i, j in enumerate(robot.joints)))
    assert 2 in parallel_pairs(flat)
    assert 2 in parallel_pairs(_with_hayati(flat, (2,), beta=0.0))
    assert 2 not in parallel_pairs(_with_hayati(flat, (2,), beta=0.02))
    assert axis_tilt_sin(0.0, 0.02) == pytest.approx(np.sin(0.02))
    assert axis_tilt_sin(np.pi, None) == pytest.approx(0.0, abs=1e-15)
