"""The partial calibration's design on the freed parameters' total covariance (``held_prior``).

A partial calibration (7.2) holds parameters at a previous result's values; their errors move
the freed ones by ``A d_h`` (docs/partial-calibration.md). The plain D-optimal design ignores
them; ``held_prior`` scores ``F_ff^-1 + A Sigma_h A^T``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_design import _iriss_prior

from calib.data import Measurements
from calib.design import DesignError, design, load_constraints
from calib.design.criteria import Criterion, total_information, value
from calib.design.information import InformationModel
from calib.parameters import ParameterLayout
from calib.robot import load_robot

ROOT = Path(__file__).resolve().parents[1]
FREE = ("d3", "a3", "alpha3", "a4", "alpha4", "b4", "beta4")  # sim.studies.sweep.PARTIAL_FREE


def test_total_information_is_the_inverse_of_the_propagated_covariance(rng):
    n_f, n_h = 4, 3
    X = rng.normal(size=(30, n_f + n_h))
    F = X.T @ X
    L = rng.normal(size=(n_h, n_h))
    held = L @ L.T
    Cc = np.linalg.inv(F[:n_f, :n_f])
    A = Cc @ F[:n_f, n_f:]
    want = np.linalg.inv(Cc + A @ held @ A.T)
    np.testing.assert_allclose(total_information(F, held), want, rtol=1e-10)
    np.testing.assert_allclose(total_information(F, np.zeros((n_h, n_h))), F[:n_f, :n_f], rtol=1e-10)
    # Batched, and a singular F_ff scores +inf (no design without the freed parameters' information).
    Fs = np.stack([F, np.zeros_like(F)])
    assert np.isfinite(value(total_information(Fs, held), Criterion.D)[0])
    assert value(total_information(Fs, held), Criterion.D)[1] == np.inf


@pytest.fixture(scope="module")
def partial():
    """The IRISS partial design's setting: links 3-4 free, the rest held at a prior with a covariance."""
    robot = load_robot(ROOT / "scenes/iriss/robot.toml")
    beta = _iriss_prior(robot)  # nominal kinematics, the device where world.toml puts it
    layout = ParameterLayout.for_robot(robot)
    held = tuple(n for n in layout.names if n not in FREE and n not in ("d1", "theta1", "a2", "theta3", "d4",
                                                                          "theta4"))
    # A prior covariance of the full-calibration kind: 20 um and 0.01 deg, mildly correlated.
    rng = np.random.default_rng(3)
    sd = np.array([2e-5 if layout.kinds[layout.index[n]] == "length" or n.startswith("ct_") and n[3] in "xyz"
                   else np.radians(0.01) for n in held])
    C = rng.normal(size=(len(held), len(held)))
    corr = np.corrcoef(C @ C.T + len(held) * np.eye(len(held)))
    cov = corr * np.outer(sd, sd)
    con = load_constraints(ROOT / "scenes/iriss/design-partial.toml", robot)
    fix = tuple(n for n in layout.names if n not in FREE)
    return robot, beta, con, fix, held, cov


def test_the_total_std_is_the_partial_calibration_s(partial):
    """design's total_std against calib's own propagation (calib.covariance.with_prior_uncertainty)."""
    from calib.covariance import uncertainty, with_prior_uncertainty
    from calib.model import CalibrationModel
    from calib.prior import Prior

    robot, beta, con, fix, held, cov = partial
    res = design(robot, 10, method="point", constraints=con, prior=beta, fix=fix, seed=0, held_prior=(held, cov),
                 joint_sigma=np.zeros(robot.n_joints))
    assert res.held_prior == held and set(res.total_std) == set(res.free) == set(FREE)
    q, tool = res.poses.q, res.poses.tool
    nd = 1
    dirs = np.zeros((len(q), nd, 3))
    dirs[..., 2] = 1.0
    model = CalibrationModel(robot, Measurements(q, None, tool, np.zeros((len(q), 3)), dirs))
    layout = ParameterLayout.for_robot(robot)
    prior = Prior(beta, held, cov, np.eye(4), "test prior")
    J = model.jacobian(beta, layout.indices(res.free))[1]
    n_eq = len(q) * robot.measurement.effective_dimension
    unc = uncertainty(J, res.free, float(n_eq - len(res.free)), n_eq)  # variance factor 1: the CRB
    total, _ = with_prior_uncertainty(model, beta, res.free, held, prior, unc)
    for name in res.free:
        assert res.total_std[name] == pytest.approx(total.std[name], rel=1e-6), name
        assert res.total_std[name] >= res.crb_std[name] * (1 - 1e-12)


def test_a_held_prior_changes_the_design_and_lowers_its_total_covariance(partial):
    robot, beta, con, fix, held, cov = partial
    plain = design(robot, 10, method="point", constraints=con, prior=beta, fix=fix, seed=0,
                   joint_sigma=np.zeros(robot.n_joints))
    aware = design(robot, 10, method="point", constraints=con, prior=beta, fix=fix, seed=0, held_prior=(held, cov),
                   joint_sigma=np.zeros(robot.n_joints))
    # The plain design's total covariance, scored as the aware one scores its own.
    info = InformationModel(robot, beta, plain.free + held, None)
    B = info.blocks(plain.poses)
    F = np.einsum("kri,krj->ij", B, B)
    n_f = len(plain.free)
    Cc = np.linalg.inv(F[:n_f, :n_f])
    A = Cc @ F[:n_f, n_f:]
    plain_total = float(np.linalg.slogdet(Cc + A @ cov @ A.T)[1])
    spread = con.spread.term(plain.poses.q[:, con.spread.joint - 1])
    assert aware.value < plain_total + float(spread)  # what it minimizes, it lowers
    assert not np.array_equal(aware.poses.q, plain.poses.q)


def test_held_prior_mistakes_are_named(partial):
    robot, beta, con, fix, held, cov = partial
    with pytest.raises(DesignError, match="needs --method point"):
        design(robot, 10, method="pool", constraints=con, prior=beta, fix=fix, held_prior=(held, cov))
    bad = cov.copy()
    bad[0, :] = bad[:, 0] = np.nan
    with pytest.raises(DesignError, match=f"the prior's covariance of {held[0]} is undetermined"):
        design(robot, 10, method="point", constraints=con, prior=beta, fix=fix, held_prior=(held, bad))
    skew = cov.copy()
    skew[0, 1] = skew[1, 0] = 10 * np.sqrt(cov[0, 0] * cov[1, 1])  # a correlation of 10
    with pytest.raises(DesignError, match="not positive semi-definite"):
        design(robot, 10, method="point", constraints=con, prior=beta, fix=fix, held_prior=(held, skew))


def test_the_cli_takes_the_held_prior_from_the_result(partial, tmp_path, capsys):
    import json

    from fkcal.cli import main

    robot, beta, con, fix, held, cov = partial
    layout = ParameterLayout.for_robot(robot)
    doc = {"format": "fkcal.result/1", "params": dict(zip(layout.names, beta.tolist(), strict=True)),
           "free": list(held), "covariance": cov.tolist()}
    (tmp_path / "result.json").write_text(json.dumps(doc))
    argv = ["design", "--robot", str(ROOT / "scenes/iriss/robot.toml"), "--constraints",
            str(ROOT / "scenes/iriss/design-partial.toml"), "--n", "8", "--fix", ",".join(fix),
            "--out", str(tmp_path / "p.csv"), "--json", str(tmp_path / "d.json")]
    assert main([*argv, "--held-prior"]) == 2
    assert "--held-prior: needs --prior" in capsys.readouterr().err
    assert main([*argv, "--held-prior", "--prior", str(tmp_path / "result.json")]) == 0
    assert f"the prior's uncertainty of {len(held)} held parameters propagated" in capsys.readouterr().out
    out = json.loads((tmp_path / "d.json").read_text())
    assert out["held_prior"] == list(held) and set(out["total_std"]) == set(FREE)


def test_an_undetermined_held_parameter_is_named_and_nothing_to_propagate_is_said(partial):
    """The first held row holding a null (of another, undetermined parameter's column) was named;
    a prior without a variance for anything held was ignored without a word."""
    robot, beta, con, fix, held, cov = partial
    bad = cov.copy()
    k = 3
    bad[k, :] = bad[:, k] = np.nan  # only held[3] is undetermined; rows 0-2 hold a null in its column
    with pytest.raises(DesignError, match=f"the prior's covariance of {held[k]} is undetermined"):
        design(robot, 10, method="point", constraints=con, prior=beta, fix=fix, held_prior=(held, bad))
    res = design(robot, 10, method="point", constraints=con, prior=beta, fix=fix,
                 held_prior=(held, np.zeros_like(cov)))
    assert not res.held_prior and any("no held parameter has a variance" in w for w in res.warnings)


@pytest.mark.parametrize("criterion", ["A", "E"])
def test_the_value_of_an_a_or_e_design_is_what_it_minimized(partial, criterion):
    """With a held prior, value was Phi of the conditional F_ff for A and E (0.64468 against the total's
    0.65778 on the audit's iiwa) while the search minimized Phi of the total covariance's information."""
    robot, beta, con, fix, held, cov = partial
    res = design(robot, 10, method="point", constraints=con, prior=beta, fix=fix, seed=0, held_prior=(held, cov),
                 joint_sigma=np.zeros(robot.n_joints), criterion=criterion)
    d = np.array([res.scale[n] for n in res.free])
    info = InformationModel(robot, beta, res.free + held, np.zeros(robot.n_joints))
    B = info.blocks(res.poses)
    F = np.einsum("kri,krj->ij", B, B)
    n_f = len(res.free)
    Cc = np.linalg.inv(F[:n_f, :n_f])
    A = Cc @ F[:n_f, n_f:]
    total = (Cc + A @ cov @ A.T) * np.outer(d, d)
    spread = float(con.spread.term(res.poses.q[:, con.spread.joint - 1]))
    want = float(value(np.linalg.inv(total), Criterion(criterion))) + spread
    assert res.value == pytest.approx(want, rel=1e-9)
    assert res.value != pytest.approx(float(value(np.linalg.inv(Cc * np.outer(d, d)), Criterion(criterion))) + spread,
                                      rel=1e-6)
