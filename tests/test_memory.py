"""Memory of the large-data paths, counted by tracemalloc (numpy reports its buffers to it),
so deterministic: a Jacobian of many poses is built a block of poses at a time, the
covariance reads J without an (m, n) temporary (issue 14: 200,000 P rows within 1 GB), and the
statistics after a solve read the generic Jacobian by blocks of poses, never whole."""

import tracemalloc

import numpy as np
import pytest
from conftest import perturbed_truth, random_configs, random_robot, synthesize

import calib.covariance
import calib.identifiability
import calib.model
from calib.covariance import uncertainty
from calib.model import CalibrationModel
from calib.parameters import ParameterLayout

N_POSES = 40_000


def _peak_bytes(f):
    """What f returned and the peak of the memory it allocated beyond what was alive before."""
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        out = f()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    return out, peak - before


def _synthetic_set(kind: str, n_tools: int, n_poses: int):
    """(robot, data, truth) of a seeded random 6R robot with torques and noise."""
    rng = np.random.default_rng(3)
    robot = random_robot(rng, kinds="RRRRRR", kind=kind, n_tools=n_tools)
    beta = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, n_poses)
    tau = rng.uniform(-30, 30, q.shape)
    tool = np.zeros(n_poses, int) if n_tools == 1 else rng.integers(0, n_tools, n_poses)
    return robot, synthesize(robot, beta, q, tau, tool, rng, noise=True), beta


@pytest.fixture(scope="module")
def large_model():
    robot, data, beta = _synthetic_set("P", 1, N_POSES)
    return CalibrationModel(robot, data), beta


@pytest.mark.parametrize("scheme", ["generic", "nested"])
def test_a_jacobian_of_many_poses_holds_one_block_of_twists(large_model, monkeypatch, scheme):
    """Built whole, the twists and their products peaked at 3.0-3.6 times J; by blocks of
    4096 poses J and r are most of it."""
    model, beta = large_model
    monkeypatch.setattr(calib.model, "JACOBIAN_CHUNK_POSES", 4096)
    if scheme == "generic":
        (_, J), peak = _peak_bytes(lambda: model.jacobian(beta))
    else:
        (_, J, _), peak = _peak_bytes(lambda: model.reduced_jacobian(beta[: model.n_kin]))
    assert J.shape == (3 * N_POSES, model.layout.n if scheme == "generic" else model.n_kin)
    assert peak < 1.8 * J.nbytes, f"peak {peak / J.nbytes:.2f} x J"


def test_the_covariance_reads_a_tall_jacobian_without_a_copy_of_it(large_model, monkeypatch):
    """The column norms come from the R factor: np.linalg.norm(J, axis=0) made J**2 (1 x J)."""
    model, beta = large_model
    _, J = model.jacobian(beta)
    monkeypatch.setattr(calib.identifiability, "QR_CHUNK_ROWS", 8192)
    names = tuple(model.layout.names)
    unc, peak = _peak_bytes(lambda: uncertainty(J, names, float(J.shape[0]), J.shape[0]))
    assert peak < 0.5 * J.nbytes, f"peak {peak / J.nbytes:.2f} x J"
    # The same covariance as from J's own SVD (the R factor has its singular vectors): the
    # pseudo-inverse of the scaled J within the rank, for the parameters off the null space.
    norms = np.linalg.norm(J, axis=0)
    _, s, Vt = np.linalg.svd(J / norms, full_matrices=False)
    within = s >= calib.covariance.TOL_SINGULAR * s[0]
    assert 0 < unc.rank == within.sum() < len(names)  # the nested redundancies of CT: a null space
    V = Vt.T[:, within]
    expected = np.sqrt(np.diag((V / s[within] ** 2) @ V.T)) / norms
    finite = [k for k, n in enumerate(names) if np.isfinite(unc.std_apriori[n])]
    assert len(finite) >= 20
    np.testing.assert_allclose([unc.std_apriori[names[k]] for k in finite], expected[finite], rtol=1e-8)


def test_the_tool_re_fit_of_validate_holds_one_jacobian():
    """validate --refit ct+tools: scipy's 2-point Jacobian with MINPACK kept ~6 (m, n) copies
    (2.3 GB for 200,000 T rows); by the project's LM on one difference Jacobian and the SVD of
    its R factor, about two."""
    from calib.validate import validate_model

    rng = np.random.default_rng(8)
    robot = random_robot(rng, kinds="RRRRRR", kind="T", n_tools=3)
    beta = perturbed_truth(robot, rng)
    beta[: -6] = ParameterLayout.for_robot(robot).nominal(robot)[: -6]  # the model is the truth's kinematics
    N = 6000
    q = random_configs(robot, rng, N)
    data = synthesize(robot, beta, q, None, rng.integers(0, 3, N), rng, noise=True)
    J_bytes = data.n_poses * 12 * 18 * 8  # m rows x (3 tools x 6 parameters)
    result, peak = _peak_bytes(lambda: validate_model(robot, data, "ct+tools"))
    assert result.metrics["position_rms_m"] < 3 * robot.measurement.sigma_p
    assert peak < 3.0 * J_bytes, f"peak {peak / J_bytes:.2f} x J"


T_POSES = 20_000


@pytest.fixture(scope="module")
def large_t_set():
    return _synthetic_set("T", 2, T_POSES)


def _small_blocks(monkeypatch):
    """Blocks of the statistics, the analysis and their QR small against this test's J, as 16,384
    poses and 65,536 rows are against 200,000 T poses. ``raising=False``: the code before the
    statistics read J by blocks has no STATISTICS_CHUNK_POSES (and must fail the bounds)."""
    import calib.uncertainty

    monkeypatch.setattr(calib.model, "STATISTICS_CHUNK_POSES", 2048, raising=False)
    monkeypatch.setattr(calib.uncertainty, "CHUNK_ROWS", 8192)
    monkeypatch.setattr(calib.identifiability, "ANALYSIS_CHUNK_POSES", 2048)
    monkeypatch.setattr(calib.identifiability, "QR_CHUNK_ROWS", 8192)


def test_the_diagnostics_of_many_poses_never_hold_the_whole_jacobian(large_t_set, monkeypatch):
    """The sandwich, leverages and normal matrix read J by blocks of poses: the whole 240,000 x 36
    J (69 MB) was 1.45 times its size at the peak, by blocks 0.65 (the per-pose results: rows,
    residuals, the repeated-row hash); and the same numbers as from J held whole."""
    from calib.solvers import SolverOptions
    from calib.uncertainty import Refit, diagnose

    robot, data, beta = large_t_set
    model = CalibrationModel(robot, data)
    free = np.arange(2, model.layout.n)
    spec = Refit(robot, free, "generic", "exact", SolverOptions())
    names = tuple(model.layout.names[k] for k in free)
    J_bytes = model.m * free.size * 8
    held = diagnose(spec, data, beta, names)  # 20,000 poses: within STATISTICS_CHUNK_POSES, J held
    _small_blocks(monkeypatch)
    blocks, peak = _peak_bytes(lambda: diagnose(spec, data, beta, names))
    assert peak < 1.0 * J_bytes, f"peak {peak / J_bytes:.2f} x J"
    np.testing.assert_allclose([blocks.std_sandwich[n] for n in names], [held.std_sandwich[n] for n in names],
                               rtol=1e-11)
    np.testing.assert_allclose([r["standardized_residual"] for r in blocks.rows],
                               [r["standardized_residual"] for r in held.rows], rtol=1e-11)


def test_a_calibration_of_many_t_poses_peaks_in_its_solve_not_in_its_statistics(large_t_set, monkeypatch):
    """200,000 T rows peaked at 1.2 GB: after the solve the covariance, the tilt test and the
    diagnostics held the whole generic Jacobian (2.4 M x 36, 691 MB) and copies of parts of it.
    Here (20,000 poses, the nested solve's J of 30 columns 58 MB) the statistics peaked at 2.14
    times the solve's J, by blocks the solve itself is the peak: 1.60 times."""
    from calib.identify import CalibrationOptions, calibrate

    robot, data, _ = large_t_set
    _small_blocks(monkeypatch)
    result, peak = _peak_bytes(lambda: calibrate(robot, data, CalibrationOptions(fix=("d1", "theta1"))))
    assert result.converged and result.n_iterated == 30
    J_solve = data.n_poses * 12 * result.n_iterated * 8
    assert peak < 1.85 * J_solve, f"peak {peak / J_solve:.2f} x the solve's J"


@pytest.mark.parametrize("criterion", ["D", "E"])
def test_the_relaxed_design_holds_no_stack_of_candidate_informations(criterion):
    """The (M, n, n) stack of every candidate's B_i^T B_i was 925 MB for a pool of 100,000 at
    n = 34 (the large-data audit); the information is now summed from the blocks over the support."""
    from calib.design import Criterion, solve_relaxed

    rng = np.random.default_rng(2)
    M, rows, n = 8000, 3, 24
    blocks = rng.normal(size=(M, rows, n)) * rng.uniform(0.5, 2.0, n)
    stack = M * n * n * 8
    res, peak = _peak_bytes(lambda: solve_relaxed(blocks, Criterion(criterion), tol=1e-2))
    assert res.converged
    assert peak < 0.5 * stack, f"peak {peak / stack:.2f} x the stack"


def _numbers(value, path=""):
    """Every number of a result.json but the timings, by path."""
    if isinstance(value, dict):
        return {k: v for key, item in value.items() if "time_s" not in key for k, v in _numbers(item, f"{path}.{key}").items()}
    if isinstance(value, list):
        return {k: v for i, item in enumerate(value) for k, v in _numbers(item, f"{path}[{i}]").items()}
    return {path: value}


@pytest.mark.parametrize("loss", ["linear", "huber"])
def test_statistics_by_blocks_of_poses_are_those_of_the_whole_jacobian(monkeypatch, loss):
    """The AR-607-size bench (243 rows in 27 configurations of 9, a parallel pair), its statistics
    read by blocks of 7 poses: every number of result.json as from J held whole to 1e-11 relative
    (measured: 1.5e-13; the sums over blocks differ in their last bits, which the inverses amplify
    by the problem's condition), every string and flag the same."""
    from calib.bench import BENCH_FIXED, bench_problem
    from calib.identify import CalibrationOptions, calibrate

    robot, data, _ = bench_problem(0)
    options = CalibrationOptions(fix=BENCH_FIXED, loss=loss)
    held = _numbers(calibrate(robot, data, options).to_json())
    monkeypatch.setattr(calib.model, "STATISTICS_CHUNK_POSES", 7)
    blocks = _numbers(calibrate(robot, data, options).to_json())
    assert held.keys() == blocks.keys()
    assert any(k.startswith(".parallel_tilt[0]") for k in held)
    for key, value in held.items():
        if isinstance(value, float) and not isinstance(value, bool):
            assert blocks[key] == pytest.approx(value, rel=1e-11, abs=1e-300), key
        else:
            assert blocks[key] == value, key
