"""fkcal validate: a calibrated model on data from another device pose equals an independent re-registration."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib.bench import bench_problem
from calib.data import Measurements, measurements_to_csv
from calib.export import calibrated_robot
from calib.kinematics import tool_poses
from calib.metrics import residual_metrics
from calib.model import Prediction
from calib.parameters import ParameterLayout
from calib.prior import Prior
from calib.registration import register
from calib.robot import Tool, robot_to_toml
from fkcal.cli import main

TOL = 1e-9  # the acceptance (relative on the residual figures, absolute on T_cmm_base)
MOVED = np.array([[0.0, -1.0, 0.0, -1.2], [1.0, 0.0, 0.0, 3.1], [0.0, 0.0, 1.0, 0.4], [0.0, 0.0, 0.0, 1.0]])


def second_setup(robot, beta_kin, T_cmm_base, seed, kind="P", tools=None):
    """Measurements of ``robot`` at beta_kin seen from another device pose (calib's own kinematics, seeded noise)."""
    rng = np.random.default_rng(seed)
    lo, hi = robot.joint_limits.T
    n = 60
    q = rng.uniform(0.6 * lo, 0.6 * hi, (n, robot.n_joints))
    tau = rng.normal(0, 15, q.shape)
    tool = rng.integers(0, len(robot.tools), n)
    truth = robot if tools is None else replace(robot, tools=tools)
    poses = tool_poses(truth, beta_kin, q, tau, tool)
    R, t = T_cmm_base[:3, :3], T_cmm_base[:3, 3]
    m = robot.measurement
    p = poses.p @ R.T + t + rng.normal(0, m.sigma_p, (n, 3))
    if kind == "PZ":
        z = poses.R[:, :, 2] @ R.T + rng.normal(0, m.sigma_z / np.sqrt(2), (n, 3))
        directions = (z / np.linalg.norm(z, axis=1, keepdims=True))[:, None, :]
    else:
        directions = np.zeros((n, 0, 3))
    return Measurements(q, tau, tool, p, directions, source="second set-up")


@pytest.fixture(scope="module", params=["P", "PZ"])
def setup(request, tmp_path_factory):
    """A 'calibrated' robot (the bench's truth written as a robot file) and a second data set."""
    kind = request.param
    nominal, _, beta = bench_problem(3)
    nominal = nominal.with_measurement(kind=kind)
    layout = ParameterLayout.for_robot(nominal)
    model = calibrated_robot(nominal, Prior(beta, (), np.zeros((0, 0)), np.eye(4), "truth"))
    d = tmp_path_factory.mktemp(f"validate_{kind}")
    (d / "calibrated.toml").write_text(robot_to_toml(model))
    data = second_setup(nominal, beta[layout.kinematic], MOVED, 4, kind)
    (d / "other.csv").write_text(measurements_to_csv(data, nominal))
    return d, nominal, beta[layout.kinematic], data


def independent(robot, beta_kin, data):
    """Residual metrics after calib.registration.register, without fkcal validate."""
    m = robot.measurement
    poses = tool_poses(robot, beta_kin, data.q, data.tau, data.tool)
    u_b = poses.R[:, :, 2][:, None, :] if data.directions.shape[1] else np.zeros((data.n_poses, 0, 3))
    reg = register(data.p, poses.p, data.directions, u_b, m.sigma_p, m.sigma_z)
    R, t = reg.T_cmm_base[:3, :3], reg.T_cmm_base[:3, 3]
    return residual_metrics(Prediction(poses.p @ R.T + t, u_b @ R.T, reg.T_cmm_base), data), reg.T_cmm_base


def test_validate_refit_ct_equals_an_independent_registration(setup, capsys):
    d, robot, beta_kin, data = setup
    assert main(["validate", "--model", str(d / "calibrated.toml"), "--data", str(d / "other.csv"),
                 "--refit", "ct", "--out", str(d / "v.json")]) == 0
    assert "validation 60 points" in capsys.readouterr().out
    doc = json.loads((d / "v.json").read_text())
    assert doc["format"] == "fkcal.validation/1" and doc["refit"] == "ct"
    got = doc["residuals"]["validation"]
    want, T = independent(robot, beta_kin, data)
    assert set(got) == set(want)
    for key, value in want.items():
        assert got[key] == pytest.approx(value, rel=TOL, abs=0), key
    np.testing.assert_allclose(np.array(doc["T_cmm_base"]), T, atol=TOL, rtol=0)
    # The device really moved, and the re-registration found where: noise-level agreement with the truth.
    np.testing.assert_allclose(np.array(doc["T_cmm_base"])[:3, 3], MOVED[:3, 3], atol=1e-4)
    assert got["position_rms_m"] < 3 * np.sqrt(3) * robot.measurement.sigma_p


def test_validate_names_rows_a_blunder_dominates(setup, tmp_path, capsys):
    """Two 5 mm blunders among 60 rows: the rms rose 20-fold, unsaid (the audit: 0.70 against 0.034 mm,
    no warning). They are flagged as calibrate flags them (median + 10 MAD), by file line."""
    d, robot, _, data = setup
    p = data.p.copy()
    p[[7, 31], 0] += 5e-3
    (tmp_path / "blunders.csv").write_text(measurements_to_csv(replace(data, p=p), robot))
    for name, lines in (("other.csv", []), ("blunders.csv", [9, 33])):  # file lines: the header is line 1
        folder = d if name == "other.csv" else tmp_path
        assert main(["validate", "--model", str(d / "calibrated.toml"), "--data", str(folder / name),
                     "--out", str(tmp_path / "v.json")]) == 0
        err = capsys.readouterr().err
        doc = json.loads((tmp_path / "v.json").read_text())
        assert doc["outliers"] == lines
        assert ("outlier row(s)" in err) == bool(lines)
    assert "2 outlier row(s)" in err and "file line(s) 9, 33" in err
    rest = float(err.split("position rms is ", 1)[1].split(" mm", 1)[0]) * 1e-3
    assert "without them (ct re-fitted to the other rows)" in err
    assert rest < 3 * np.sqrt(3) * robot.measurement.sigma_p  # the rows left fit the noise
    assert doc["residuals"]["validation"]["position_rms_m"] > 10 * rest


def test_exact_data_have_no_outliers(setup):
    """Residuals of noise-free data are rounding: median + 10 MAD of them flagged 16 of 60 rows (the review)."""
    from calib.robot import load_robot
    from calib.validate import validate_model

    d, robot, beta_kin, data = setup
    poses = tool_poses(robot, beta_kin, data.q, data.tau, data.tool)
    R, t = MOVED[:3, :3], MOVED[:3, 3]
    dirs = (poses.R[:, :, 2] @ R.T)[:, None, :] if data.directions.shape[1] else data.directions
    exact = replace(data, p=poses.p @ R.T + t, directions=dirs)
    result = validate_model(load_robot(d / "calibrated.toml"), exact)
    assert result.metrics["position_rms_m"] < 1e-12 and result.outliers == ()


def test_validate_refits_moved_tools(setup, tmp_path):
    d, robot, beta_kin, _ = setup
    rng = np.random.default_rng(5)
    tools = []
    for t in robot.tools:  # each SMR re-mounted 0.5 mm off (and, for PZ, tilted 0.3 deg)
        T = t.T_flange_tool.copy()
        T[:3, 3] += rng.normal(0, 1, 3) / np.sqrt(3) * 5e-4
        if robot.measurement.kind == "PZ":
            T[:3, :3] = T[:3, :3] @ Rotation.from_rotvec([np.deg2rad(0.3), 0, 0]).as_matrix()
        tools.append(Tool(t.name, T))
    data = second_setup(robot, beta_kin, MOVED, 6, str(robot.measurement.kind), tuple(tools))
    (tmp_path / "moved.csv").write_text(measurements_to_csv(data, robot))
    results = {}
    for refit in ("ct", "ct+tools"):
        out = tmp_path / f"{refit}.json"
        assert main(["validate", "--model", str(d / "calibrated.toml"), "--data", str(tmp_path / "moved.csv"),
                     "--refit", refit, "--out", str(out)]) == 0
        results[refit] = json.loads(out.read_text())
    noise = np.sqrt(3) * robot.measurement.sigma_p
    assert results["ct"]["residuals"]["validation"]["position_rms_m"] > 5 * noise  # the tools did move
    assert results["ct+tools"]["residuals"]["validation"]["position_rms_m"] < 1.5 * noise
    for got, true in zip(results["ct+tools"]["tools"], tools, strict=True):
        assert got["refitted"]
        np.testing.assert_allclose(got["xyz"], true.T_flange_tool[:3, 3], atol=5e-5)


def test_validate_refuses_an_unknown_refit_and_a_missing_model(setup, capsys):
    d, *_ = setup
    assert main(["validate", "--model", str(d / "nope.toml"), "--data", str(d / "other.csv")]) == 2
    assert "--model" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["validate", "--model", str(d / "calibrated.toml"), "--data", str(d / "other.csv"), "--refit", "dh"])
    assert exc.value.code == 2


def test_cli_choices_match_the_library():
    from calib.compensation import MATCH_CHOICES
    from calib.validate import REFIT_CHOICES
    from fkcal.cli import model

    assert model.REFIT_CHOICES == REFIT_CHOICES and model.MATCH_CHOICES == MATCH_CHOICES


def test_data_any_model_fits_exactly_cannot_validate(setup, tmp_path, capsys):
    """A T pose (or two P poses) re-registers CT exactly: it reported 0.0000 mm for a model 50 mm off."""
    d, robot, beta_kin, _ = setup
    wrong = beta_kin.copy()
    wrong[ParameterLayout.for_robot(robot).index["a2"]] += 0.05
    tee = robot.with_measurement(kind="T")
    data = second_setup(tee, wrong, MOVED, 7)
    poses = tool_poses(tee, wrong, data.q, data.tau, data.tool)
    axes = np.swapaxes(poses.R, 1, 2) @ MOVED[:3, :3].T  # rows: the tool x, y, z axes in {m}
    data = replace(data, directions=axes)
    (tmp_path / "model.toml").write_text(robot_to_toml(calibrated_robot(
        tee, Prior(np.concatenate([beta_kin, np.zeros(6)]), (), np.zeros((0, 0)), np.eye(4), "truth"))))
    for n, code in ((1, 2), (2, 0), (40, 0)):
        (tmp_path / f"{n}.csv").write_text(measurements_to_csv(data.subset(slice(0, n)), tee))
        capsys.readouterr()
        assert main(["validate", "--model", str(tmp_path / "model.toml"), "--data", str(tmp_path / f"{n}.csv"),
                     "--out", str(tmp_path / f"{n}.json")]) == code
        captured = capsys.readouterr()
        if n == 1:
            assert "1 T pose gives 6 equations for the 6 parameters re-fitted (CT): any model fits them exactly" \
                in captured.err and len(captured.err.strip().splitlines()) == 1
            assert not (tmp_path / "1.json").exists()
        elif n == 2:  # 12 equations for 6: said, with the share of the error the re-fit leaves
            assert "12 equations for 6 re-fitted parameters (CT)" in captured.err and "= 0.71 of it" in captured.err
            doc = json.loads((tmp_path / "2.json").read_text())
            assert doc["n_equations"] == 12 and doc["n_refitted"] == 6 and len(doc["warnings"]) == 1
        else:
            assert "re-fitted parameters" not in captured.err
            assert json.loads((tmp_path / "40.json").read_text())["residuals"]["validation"]["position_rms_m"] > 0.01


def test_validate_says_when_the_data_look_incomplete_for_the_model(setup, tmp_path, capsys):
    """A missing tool column (every row tool 0) and missing torques for a compliant model were silent."""
    d, robot, beta_kin, data = setup
    assert len(robot.tools) > 1 and np.any(data.tool)
    model = load_robot_text((d / "calibrated.toml").read_text())
    assert any(j.compliance and j.C != 0 for j in model.joints)
    no_tool = replace(data, tool=np.zeros_like(data.tool))
    no_tau = replace(data, tau=None)
    for name, cut in (("no_tool", no_tool), ("no_tau", no_tau)):
        text = measurements_to_csv(cut, robot)
        if name == "no_tool":
            header, *rows = text.splitlines()
            k = header.split(",").index("tool")
            text = "\n".join(",".join(c for i, c in enumerate(line.split(",")) if i != k)
                             for line in [header, *rows]) + "\n"
        (tmp_path / f"{name}.csv").write_text(text)
        capsys.readouterr()
        assert main(["validate", "--model", str(d / "calibrated.toml"), "--data", str(tmp_path / f"{name}.csv")]) == 0
        err = capsys.readouterr().err
        want = "is its tool column missing or misnamed?" if name == "no_tool" else "has no torque columns tau1..tau"
        assert want in err, err


def load_robot_text(text):
    import tomllib

    from calib.robot import robot_from_dict

    return robot_from_dict(tomllib.loads(text))


SCARA_TEXT = """
name = "scara-like"
[measurement]
kind = "PZ"
sigma_p = 2e-5
sigma_z = 6.1e-4
euler = "ZYX"
[[joint]]
kind = "revolute"
d = 0.4
theta = 0.0
a = 0.35
alpha = {alpha}
limits = [-2.5, 2.5]
[[joint]]
kind = "revolute"
d = 0.0
theta = 0.0
a = 0.3
alpha = 0.0
limits = [-2.5, 2.5]
[[joint]]
kind = "prismatic"
d = 0.0
theta = 0.0
a = 0.0
alpha = 0.0
limits = [-0.2, 0.0]
[[joint]]
kind = "revolute"
d = 0.0
theta = 0.0
a = 0.0
alpha = 0.0
limits = [-3.0, 3.0]
[[tool]]
name = "tcp"
xyz = [0.01, 0.02, 0.1]
rpy = [0.0, 0.0, 0.0]
"""


@pytest.mark.parametrize("alpha, exact", [(0.0, True), (3e-4, False)])
def test_a_tool_offset_along_parallel_axes_is_not_re_fitted_as_a_measurement(tmp_path, capsys, alpha, exact):
    """SCARA-like: axes 1, 2 and 4 parallel, so the tool's offset along them is CT's z. Its
    central-difference column was rounding (1e-11 of CT's), scaled up to a unit column that looked
    determined: "moved 369,385 mm" with exit 0; at a calibrated model 0.02 deg from parallel, a
    believable 1.3 mm (the export audit of 2026-12-24)."""
    robot = load_robot_text(SCARA_TEXT.format(alpha=alpha))
    layout = ParameterLayout.for_robot(robot)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZYX", [0.5, 0.2, -0.3]).as_matrix()
    T[:3, 3] = [0.8, -0.4, 0.3]
    data = second_setup(robot, layout.nominal(robot)[layout.kinematic], T, seed=7, kind="PZ")
    (tmp_path / "r.toml").write_text(robot_to_toml(robot))
    (tmp_path / "d.csv").write_text(measurements_to_csv(data, robot))
    code = main(["validate", "--model", str(tmp_path / "r.toml"), "--data", str(tmp_path / "d.csv"),
                 "--refit", "ct+tools", "--out", str(tmp_path / "v.json")])
    err = capsys.readouterr().err
    if exact:
        assert code == 2 and "cannot tell tool tcp from the device transform" in err, err
        return
    assert code == 0, err
    v = json.loads((tmp_path / "v.json").read_text())
    tool = v["tools"][0]
    assert tool["shift_std_m"] > 10 * robot.measurement.sigma_p  # the truth moved nothing: a weak re-fit
    assert tool["shift_m"] < 4 * tool["shift_std_m"]
    assert any("see the offset of tool tcp only weakly" in w for w in v["warnings"])


def test_calibrate_validate_says_when_the_validation_set_has_no_torques(tmp_path, capsys):
    """calibrate --validate with a compliant result and a torque-less validation CSV predicted it as the
    rigid model, unsaid (the audit: rms 0.47 against 0.035 mm); fkcal validate warns in that case."""
    nominal, data, _ = bench_problem(3)
    (tmp_path / "robot.toml").write_text(robot_to_toml(nominal))
    (tmp_path / "cal.csv").write_text(measurements_to_csv(data, nominal))
    (tmp_path / "val.csv").write_text(measurements_to_csv(replace(data, tau=None), nominal))
    for name, said in (("cal.csv", False), ("val.csv", True)):
        assert main(["calibrate", "--robot", str(tmp_path / "robot.toml"), "--data", str(tmp_path / "cal.csv"),
                     "--validate", str(tmp_path / name), "--out", str(tmp_path / "r.json")]) in (0, 3)
        warnings = json.loads((tmp_path / "r.json").read_text())["warnings"]
        assert any("has no torque columns" in w and "validated as the rigid model" in w for w in warnings) == said
    capsys.readouterr()


def test_a_calibration_whose_every_cv_fold_fails_is_kept(tmp_path, capsys, monkeypatch):
    """Every fold's training solve failing (the audit: 15 rows of the AR-607 scene, --cv 2) made calibrate
    exit 2 ("no fold could be scored") with no result.json, though the calibration itself stood
    (--bootstrap with every replicate failing warns and writes)."""
    import calib.uncertainty
    from calib.errors import CalibError

    nominal, data, _ = bench_problem(3)
    (tmp_path / "robot.toml").write_text(robot_to_toml(nominal))
    (tmp_path / "cal.csv").write_text(measurements_to_csv(data, nominal))
    args = ["calibrate", "--robot", str(tmp_path / "robot.toml"), "--data", str(tmp_path / "cal.csv")]
    plain = main([*args, "--out", str(tmp_path / "plain.json")])

    def fails(*_args, **_kwargs):
        raise CalibError("re-solve did not converge")

    monkeypatch.setattr(calib.uncertainty, "refit", fails)
    capsys.readouterr()
    assert main([*args, "--cv", "2", "--out", str(tmp_path / "cv.json")]) == plain
    said = capsys.readouterr()
    assert "none of the 2 folds' training sets could be solved" in said.out + said.err
    a, b = (json.loads((tmp_path / f).read_text()) for f in ("plain.json", "cv.json"))
    assert b["cross_validation"] is None and a["params"] == b["params"] and a["std"] == b["std"]


def test_points_that_leave_the_registration_free_are_said_to(setup):
    """One pose under three payloads: three nearly collinear points, whose re-registration
    turns freely about their line (audit H: T_cmm_base 1 m and 130 deg off, only the re-fit
    share said). The warning gives the weakest rotation's 1-sigma, 1/sqrt(lambda_min H); the
    data set of many poses has none."""
    from calib.robot import load_robot
    from calib.validate import validate_model

    d, robot, beta_kin, data = setup
    if data.directions.shape[1]:
        pytest.skip("tool axes fix the rotation about the points' line")
    model = load_robot(d / "calibrated.toml")
    k = np.zeros(3, dtype=int)
    tau = data.tau[[0, 0, 0]] * np.array([0.0, 1.0, 2.0])[:, None]
    one = replace(data.subset(k), tau=tau, rows=None)
    poses = tool_poses(robot, beta_kin, one.q, one.tau, one.tool)
    one = replace(one, p=poses.p @ MOVED[:3, :3].T + MOVED[:3, 3])
    warned = [w for w in validate_model(model, one).warnings if "leave the re-registered device transform" in w]
    assert len(warned) == 1 and "weakest rotation has a 1-sigma of" in warned[0]
    assert not any("leave the re-registered" in w for w in validate_model(model, data).warnings)
