"""The fast paths of issue 14 agree with the slow ones they replace (no timings here:
speed is measured in docs/benchmarks.md)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
import zipfile
import zlib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import perturbed_truth, random_configs, random_robot, synthesize
from scipy.spatial.transform import Rotation

import calib.threads as threads
from calib.bench import BENCH_FIXED, bench_problem, scipy_2point
from calib.covariance import uncertainty
from calib.errors import ParameterError, RegistrationError
from calib.identifiability import analyze, whitened_jacobian
from calib.identify import CalibrationOptions, calibrate, initial_parameters
from calib.ik import ik_residuals, single_pose, solve_ik
from calib.kinematics import tool_poses
from calib.model import CalibrationModel
from calib.oct.errors import VolumeError
from calib.oct.volume import MAX_MEMBER_BYTES, OCTVolume, load_volume, save_volume
from calib.parameters import ParameterLayout, ct_from_transform, nominal_vector
from calib.registration import kabsch_rotation, register_moment
from calib.robust import normal_inverse, standardized_residuals, weighted_normal_matrix
from calib.solvers import SolverOptions
from calib.uncertainty import configurations, sandwich

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- BLAS threads


def test_limit_sets_all_three_when_the_user_chose_none():
    env = {"PATH": "/bin", "OMP_NUM_THREADS": " "}  # blank counts as unset
    changed = threads.limit_blas_threads(env)
    assert changed == {name: "1" for name in threads.THREAD_VARIABLES}
    assert all(env[name] == "1" for name in threads.THREAD_VARIABLES) and env["PATH"] == "/bin"


@pytest.mark.parametrize("name", threads.THREAD_VARIABLES)
def test_an_explicit_user_value_wins(name):
    env = {name: "3"}
    assert threads.limit_blas_threads(env) == {}
    assert env == {name: "3"}


def test_threads_module_needs_no_numpy():
    """Loaded on its own (as an entry point may, before numpy), it imports no numpy."""
    code = (
        "import importlib.util, sys\n"
        f"spec = importlib.util.spec_from_file_location('t', {str(ROOT / 'calib' / 'threads.py')!r})\n"
        "mod = importlib.util.module_from_spec(spec); spec.loader.exec_module(mod)\n"
        "mod.limit_blas_threads()\n"
        "assert 'numpy' not in sys.modules, 'numpy imported'\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in threads.THREAD_VARIABLES}
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert res.returncode == 0, res.stderr


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs 2 cores to tell 1 thread from the default")
@pytest.mark.parametrize("user, expected", [({}, 1), ({"OPENBLAS_NUM_THREADS": "2"}, 2)])
def test_pools_follow_the_limit_even_after_numpy_loaded(user, expected):
    code = (
        "import numpy, calib.threads as t\n"  # numpy first: the run-time fallback must act
        "t.limit_blas_threads()\n"
        "print(sorted({p['num_threads'] for p in t.blas_info()}))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in threads.THREAD_VARIABLES}
    env.update(user, PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"[{expected}]"


PINNED_IN_THREADS = """
import json, threading, time
import numpy
import calib.threads as t

def now():
    return sorted({p["num_threads"] for p in t.blas_info()})

@t.one_blas_thread
def work(seconds, seen):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        seen.append(now())
        time.sleep(0.01)

before = now()
work(0.05, [])  # in the main thread first: threadpoolctl then let no other thread set the pools
short, long = [], []
a = threading.Thread(target=work, args=(0.3, short))
b = threading.Thread(target=work, args=(0.9, long))
a.start(); time.sleep(0.1); b.start(); a.join()
after_short = now()
b.join()
print(json.dumps([before, sorted({str(x) for x in short + long}), after_short, now()]))
"""


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="needs 2 cores to tell 1 thread from the default")
def test_pinned_calls_overlapping_in_threads_share_one_limit():
    """calib.design.design (one_blas_thread) in two overlapping threads: the first to leave had
    restored the caller's count under the other, and the last left the process at one thread for
    good; after a pinned call in the main thread, one in a worker ran at the caller's count (the
    library audit). Now every pinned moment sees one thread, and the caller's count comes back."""
    env = {k: v for k, v in os.environ.items() if k not in threads.THREAD_VARIABLES}
    env.update(PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, "-c", PINNED_IN_THREADS], capture_output=True, text=True, env=env,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    before, seen, after_short, after = json.loads(res.stdout)
    assert before != [1] and seen == ["[1]"] and after_short == [1] and after == before, res.stdout


def test_blas_threads_context_restores():
    before = sorted(p["num_threads"] for p in threads.blas_info())
    with threads.blas_threads(1):
        assert {p["num_threads"] for p in threads.blas_info()} == {1}
    assert sorted(p["num_threads"] for p in threads.blas_info()) == before
    with threads.blas_threads(None):
        assert sorted(p["num_threads"] for p in threads.blas_info()) == before


# --------------------------------------------------------------------------- registration


def _align_vectors_rotation(M):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return Rotation.align_vectors(M.T, np.eye(3))[0].as_matrix()


@pytest.mark.parametrize("flip", [False, True])
def test_kabsch_matches_scipy_align_vectors(rng, flip):
    """The rotation of the previous implementation, to rounding, for det(M) of both signs."""
    for _ in range(200):
        M = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-4, 4)
        if flip != (np.linalg.det(M) < 0):
            M[:, 0] = -M[:, 0]
        R, s = kabsch_rotation(M)
        np.testing.assert_allclose(R, _align_vectors_rotation(M), rtol=0, atol=1e-12)
        np.testing.assert_allclose(R.T @ R, np.eye(3), rtol=0, atol=1e-14)
        assert np.linalg.det(R) > 0
        # s are the eigenvalues of K = M R^T (symmetric at the optimum).
        K = M @ R.T
        np.testing.assert_allclose(K, K.T, rtol=0, atol=1e-12 * np.abs(M).max())
        np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(0.5 * (K + K.T))), np.sort(s),
                                   rtol=0, atol=1e-12 * np.abs(M).max())


def test_degeneracy_still_detected(rng):
    """Collinear points (M of rank 1): the rotation about the line is free."""
    line = rng.normal(size=3)
    M = np.outer(rng.normal(size=3), line)
    with pytest.raises(RegistrationError, match="collinear"):
        register_moment(M, np.zeros(3), np.zeros(3), 7)
    with pytest.raises(RegistrationError):
        register_moment(np.zeros((3, 3)), np.zeros(3), np.zeros(3), 7)
    # A rank-2 moment with det guard: still unique (two independent directions).
    M2 = rng.normal(size=(3, 2)) @ rng.normal(size=(2, 3))
    reg = register_moment(M2, np.zeros(3), np.zeros(3), 7)
    np.testing.assert_allclose(reg.R, _align_vectors_rotation(M2), rtol=0, atol=1e-10)
    assert np.linalg.eigvalsh(reg.H)[0] > 0


# --------------------------------------------------------------------------- identifiability


@pytest.mark.parametrize("kind, n", [("T", 60), ("P", 30), ("T", 2)])
def test_analyze_singular_values_are_those_of_the_full_scaled_jacobian(rng, kind, n):
    """The R-factor route reports the SVD of the m x n scaled Jacobian itself (n=2: m < n)."""
    robot = random_robot(rng, kind=kind)
    truth = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, n)
    tau = rng.uniform(5, 60, (n, robot.n_joints))
    model = CalibrationModel(robot, synthesize(robot, truth, q, tau, rng.integers(0, 3, n)))
    beta = initial_parameters(model)
    free = list(model.layout.names)
    rep = analyze(model, beta, free)
    Jw = whitened_jacobian(model, beta)[:, model.layout.indices(free)]
    norms = np.linalg.norm(Jw, axis=0)
    keep = [k for k, name in enumerate(free) if name not in rep.redundant]
    s = np.linalg.svd(Jw[:, keep] / norms[keep], compute_uv=False)
    s = np.concatenate([s, np.zeros(len(keep) - s.size)])
    np.testing.assert_allclose(rep.singular_values, s, rtol=0, atol=1e-12 * s[0])
    if n >= 30:
        assert {"d1", "theta1"} <= set(rep.suggested_fixed)


# --------------------------------------------------------------------------- OCT volume files


def _deflated_size(raw: bytes, level: int) -> int:
    c = zlib.compressobj(level, zlib.DEFLATED, -15)  # raw deflate, as in a zip member
    return len(c.compress(raw) + c.flush())


def test_saved_volume_is_deflated_at_level_one_and_numpy_loadable(tmp_path, rng):
    # Compressible (background plus a speckled band), so levels 1 and 6 differ in size.
    data = np.full((16, 32, 64), 30, np.uint8)
    data[:, :, 20:24] = rng.integers(100, 200, (16, 32, 4), dtype=np.uint8)
    vol = OCTVolume(data, np.array([1e-5, 2e-5, 3e-6]), rng.normal(size=3), (1, 0, 2))
    path = tmp_path / "v.npz"
    save_volume(path, vol)
    with zipfile.ZipFile(path) as zf:
        infos = zf.infolist()
        assert sorted(i.filename for i in infos) == ["axes.npy", "origin_m.npy", "spacing_m.npy", "volume.npy"]
        assert all(i.compress_type == zipfile.ZIP_DEFLATED for i in infos)
        info = zf.getinfo("volume.npy")
        raw = zf.read(info)
        assert _deflated_size(raw, 1) != _deflated_size(raw, 6)
        assert info.compress_size == _deflated_size(raw, 1)
    with np.load(path, allow_pickle=False) as npz:
        np.testing.assert_array_equal(npz["volume"], vol.volume)
        assert npz["axes"].dtype == np.int64 and npz["spacing_m"].dtype == np.float64
    assert [p.name for p in tmp_path.iterdir()] == ["v.npz"]  # no temporary left


def _forge_volume_header(tmp_path, shape, suffix=".npy"):
    """A valid archive whose volume.npy header claims ``shape`` over a 2x3x4 payload (members named
    with ``suffix``: np.load reads them without .npy too)."""
    arrays = {"volume": np.zeros((2, 3, 4), np.uint8), "spacing_m": np.full(3, 1e-5), "origin_m": np.zeros(3),
              "axes": np.array([1, 0, 2], np.int64)}
    path = tmp_path / "forged.npz"
    with zipfile.ZipFile(path, "w") as zf:
        for key, arr in arrays.items():
            with zf.open(f"{key}{suffix}", "w") as fh:
                if key == "volume":
                    np.lib.format.write_array_header_1_0(fh, {"descr": "|u1", "fortran_order": False, "shape": shape})
                    fh.write(arr.tobytes())
                else:
                    np.lib.format.write_array(fh, arr)
    return path


@pytest.mark.parametrize("suffix", [".npy", ""])  # without .npy the size check was skipped: MemoryError
@pytest.mark.parametrize("shape, message", [
    ((100_000, 100_000, 100_000), "over the 4 GiB limit"),  # 10^15 voxels
    ((20, 30, 40), "claims shape (20, 30, 40) (24000 bytes) but holds 24 bytes"),
])
def test_header_claiming_too_much_is_a_volume_error_not_memory_error(tmp_path, shape, message, suffix):
    path = _forge_volume_header(tmp_path, shape, suffix)
    with pytest.raises(VolumeError) as info:
        load_volume(path)
    assert message in str(info.value) and str(path) in str(info.value) and "key 'volume'" in str(info.value)
    assert MAX_MEMBER_BYTES == 4 * 2**30


def test_honest_header_still_loads(tmp_path):
    path = _forge_volume_header(tmp_path, (2, 3, 4))
    assert load_volume(path).shape == (2, 3, 4)


# --------------------------------------------------------------------------- bench peer


def test_scipy_2point_peer_reaches_the_nested_optimum():
    """The peer baseline calibrates the same problem: same free set, same optimum."""
    robot, data, _ = bench_problem(0)
    case, cost, res = scipy_2point(robot, data)
    ref = calibrate(robot, data, CalibrationOptions(scheme="nested", fix=BENCH_FIXED))
    assert res.x.size == len(ref.free) - 6  # the kinematic free parameters; CT is registered
    assert case.converged and case.iterations >= 1
    assert abs(cost - ref.solve.cost) <= 1e-8 * ref.solve.cost
    assert 0.0 < case.jacobian_share < 1.0
    assert case.total_s > case.time_per_iteration_s > 0.0


# --------------------------------------------------------------------------- IK fast path


@pytest.mark.parametrize("kinds, extended, with_tau", [("RRRRRR", True, True), ("RRPRRR", False, True),
                                                      ("RRPR", True, False), ("PRRRRR", True, True)])
def test_single_pose_equals_batched_tool_poses(rng, kinds, extended, with_tau):
    """The float chain walk is tool_poses for N = 1: pose and joint twists."""
    robot = random_robot(rng, kinds=kinds, extended=extended)
    beta = perturbed_truth(robot, rng)[:-6]
    h = robot.n_joints
    for _ in range(10):
        q = random_configs(robot, rng, 1)[0]
        tau = rng.normal(0, 30, h) if with_tau else None
        tool = int(rng.integers(0, len(robot.tools)))
        ref = tool_poses(robot, beta, q[None], None if tau is None else tau[None], np.array([tool]), joint_twists=True)
        fast = single_pose(robot, beta, q, tau, tool, jacobian=True)
        np.testing.assert_allclose(fast.p, ref.p[0], rtol=0, atol=1e-14)
        np.testing.assert_allclose(fast.R, ref.R[0], rtol=0, atol=1e-14)
        np.testing.assert_allclose(fast.dp_q, ref.point_derivative(ref.omega_q, ref.v_q)[0], rtol=0, atol=1e-14)
        np.testing.assert_allclose(fast.omega_q, ref.omega_q[0], rtol=0, atol=1e-15)  # unit axes: a few ulp
        plain = single_pose(robot, beta, q, tau, tool)
        assert plain.dp_q is None and np.array_equal(plain.p, fast.p) and np.array_equal(plain.R, fast.R)


def test_ik_jacobian_matches_finite_differences_of_the_fast_residual(rng):
    robot = random_robot(rng, kinds="RRPRRR")
    beta = perturbed_truth(robot, rng)[:-6]
    q = random_configs(robot, rng, 1)[0]
    tau = rng.normal(0, 30, robot.n_joints)
    R_t = Rotation.random(random_state=rng).as_matrix()
    p_t = rng.normal(size=3)
    r, J = ik_residuals(robot, beta, q, p_t, target_R=R_t, tau=tau, tool=1)
    assert r.shape == (12,) and J.shape == (12, robot.n_joints)
    for i in range(robot.n_joints):
        dq = np.zeros(robot.n_joints)
        dq[i] = 1e-6
        rp, _ = ik_residuals(robot, beta, q + dq, p_t, target_R=R_t, tau=tau, tool=1)
        rm, _ = ik_residuals(robot, beta, q - dq, p_t, target_R=R_t, tau=tau, tool=1)
        np.testing.assert_allclose((rp - rm) / 2e-6, J[:, i], rtol=0, atol=1e-8)


@pytest.mark.parametrize("method", ["lm", "lm+trf", "lm-first"])
@pytest.mark.parametrize("kind", ["P", "PZ", "T"])
def test_ik_lm_method_reaches_targets_deterministically(kind, method):
    rng = np.random.default_rng([7, len(kind)])
    robot = random_robot(rng, kinds="RRPRRR")
    beta = perturbed_truth(robot, rng)[:-6]
    lo, hi = robot.joint_limits.T
    solved = 0
    for _ in range(6):
        q_true = rng.uniform(0.7 * lo, 0.7 * hi)
        tau = rng.normal(0, 30, robot.n_joints)
        ref = tool_poses(robot, beta, q_true[None], tau[None], np.array([1]))
        target = {"P": {}, "PZ": {"target_z": ref.R[0, :, 2]}, "T": {"target_R": ref.R[0]}}[kind]
        args = (robot, beta, ref.p[0])
        res = solve_ik(*args, tool=1, tau=tau, n_starts=8, rng=5, method=method, **target)
        again = solve_ik(*args, tool=1, tau=tau, n_starts=8, rng=5, method=method, **target)
        assert np.array_equal(res.q, again.q) and res.starts_tried == again.starts_tried
        assert np.all(res.q >= lo) and np.all(res.q <= hi)
        if res.success:
            solved += 1
            got = tool_poses(robot, beta, res.q[None], tau[None], np.array([1]))
            assert np.linalg.norm(got.p[0] - ref.p[0]) <= 1e-9
            if kind != "P":
                assert np.linalg.norm(got.R[0, :, 2] - ref.R[0, :, 2]) <= 1e-9
            if kind == "T":
                assert np.linalg.norm(got.R[0] - ref.R[0]) <= 1e-9
        # From the true configuration as q0 the first start must succeed.
        near = solve_ik(*args, tool=1, tau=tau, q0=q_true + 0.01, n_starts=1, method=method, **target)
        assert near.success and near.starts_tried == 1
    assert solved >= 4


def test_ik_lm_first_runs_trf_once_and_only_when_no_lm_start_succeeds(monkeypatch):
    """method="lm-first": a target LM reaches costs no trf run; one no start reaches costs
    exactly one, from the closest LM end, and the result is no worse than that end."""
    import calib.ik as ik

    calls = []
    real = ik.least_squares

    def counted(*args, **kwargs):
        calls.append(np.array(args[1]))
        return real(*args, **kwargs)

    monkeypatch.setattr(ik, "least_squares", counted)
    rng = np.random.default_rng(11)
    robot = random_robot(rng)
    beta = perturbed_truth(robot, rng)[:-6]
    q_true = rng.uniform(*(0.5 * robot.joint_limits.T))
    p = tool_poses(robot, beta, q_true[None], None, np.array([0])).p[0]
    res = solve_ik(robot, beta, p, q0=q_true + 0.01, n_starts=4, rng=1, method="lm-first")
    assert res.success and calls == []
    far = p + np.array([10.0, 0.0, 0.0])  # 10 m away: no start reaches it
    res = solve_ik(robot, beta, far, n_starts=4, rng=1, method="lm-first")
    assert not res.success and res.starts_tried == 4 and len(calls) == 1
    lm_only = solve_ik(robot, beta, far, n_starts=4, rng=1, method="lm")
    assert res.position_error_m <= lm_only.position_error_m
    assert np.array_equal(calls[0], np.clip(lm_only.q, *robot.joint_limits.T))  # trf started at the best LM end


def test_ik_unknown_method_is_a_parameter_error():
    robot = random_robot(np.random.default_rng(0))
    with pytest.raises(ParameterError, match=r"method: expected one of trf, lm, lm\+trf"):
        solve_ik(robot, perturbed_truth(robot, np.random.default_rng(1))[:-6], np.zeros(3), method="newton")


# --------------------------------------------------------------------------- re-analysis


def test_no_reanalysis_when_every_dependent_group_is_structural(rng):
    """A generic 6R robot seen by positions: only the base frame (5.3.3) groups {d1, CT} and
    {theta1, CT} are dependent, which hold for any geometry, so the identifiability analysis
    is not repeated at the estimate. (The base frame's cause text once held a ';', which the
    cause splitter read as a second, non-structural case, so the analysis always ran.)"""
    robot = random_robot(rng, kind="P")
    beta = perturbed_truth(robot, rng)
    q = random_configs(robot, rng, 60)
    tau = rng.normal(0, 30, q.shape)
    data = synthesize(robot, beta, q, tau, rng.integers(0, 3, 60), rng, noise=True)
    res = calibrate(robot, data, CalibrationOptions())
    causes = [g.cause for g in res.identifiability.dependent]
    assert causes and all(c.startswith("base frame (5.3.3)") for c in causes)
    assert set(res.fixed) == {"d1", "theta1"}
    assert res.identifiability_at_estimate is None


def test_calibrate_does_not_import_scipy(tmp_path):
    """``fkcal calibrate`` runs fkcal's own solver, rotations and chi-square tail: scipy
    (~0.55 s to import scipy.spatial and scipy.special with scipy 1.17 and numpy 2.4, half
    of a small calibration) is left to the commands and the ``--solver scipy`` backend that
    use it."""
    robot = random_robot(np.random.default_rng(2), kind="P")
    from calib.robot import robot_to_toml

    (tmp_path / "robot.toml").write_text(robot_to_toml(robot))
    rng = np.random.default_rng(3)
    q = random_configs(robot, rng, 40)
    data = synthesize(robot, perturbed_truth(robot, rng), q, rng.normal(0, 30, q.shape), rng.integers(0, 3, 40))
    rows = ["q1,q2,q3,q4,q5,q6,tool,tau1,tau2,tau3,tau4,tau5,tau6,px,py,pz"]
    rows += [",".join([*(repr(float(v)) for v in data.q[i]), str(int(data.tool[i])),
                       *(repr(float(v)) for v in [*data.tau[i], *data.p[i]])]) for i in range(40)]
    (tmp_path / "data.csv").write_text("\n".join(rows) + "\n")
    code = (
        "import sys\nfrom fkcal.cli import main\n"
        f"rc = main(['calibrate', '--robot', {str(tmp_path / 'robot.toml')!r}, '--data', "
        f"{str(tmp_path / 'data.csv')!r}, '--out', {str(tmp_path / 'result.json')!r}])\n"
        "assert rc == 0, rc\nassert not [m for m in sys.modules if m.startswith('scipy')], 'scipy imported'\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]


# --------------------------------------------------------------------------- post-solve statistics


def _np_unique_labels(q: np.ndarray) -> np.ndarray:
    """calib.uncertainty.configurations as it was: np.unique over rows, relabelled by first appearance."""
    _, first, inverse = np.unique(q, axis=0, return_index=True, return_inverse=True)
    relabel = np.empty_like(first)
    relabel[np.argsort(first)] = np.arange(first.size)
    return relabel[inverse.reshape(-1)]


def test_configurations_are_the_labels_of_np_unique_over_rows(rng):
    """Random repeats of few distinct rows (values from a small set, so rows share prefixes
    and the lexicographic sort decides on later columns), shuffled; -0.0 equals 0.0."""
    for _ in range(200):
        distinct = rng.choice([0.0, -0.0, 0.5, -1.0, 2.0], size=(rng.integers(1, 12), rng.integers(1, 7)))
        q = distinct[rng.integers(0, distinct.shape[0], rng.integers(1, 60))]
        np.testing.assert_array_equal(configurations(q), _np_unique_labels(q))
    q = np.array([[0.0, 1.0], [-0.0, 1.0], [1.0, 0.0], [0.0, 1.0]])
    assert configurations(q).tolist() == [0, 0, 1, 0]


def test_normal_inverse_is_rank_revealing_on_the_unit_diagonal_scaling(rng):
    """Full rank: the inverse, whatever the column scales (1e-6 .. 1e4). A column that is a
    combination of two others: those three are the null-space parameters, and the inverse
    is a {1,2}-inverse of A (A X A = A, X A X = X; the unit-diagonal scaling makes it differ
    from the Moore-Penrose one)."""
    J = rng.normal(size=(80, 6)) * np.array([1e-6, 1.0, 1e4, 3.0, 1e-2, 1.0])

    def scaled(A: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A and X on the unit-diagonal scale, where their entries are comparable."""
        d = np.sqrt(np.diag(A))
        return A / d[:, None] / d[None, :], X * d[:, None] * d[None, :]

    full = normal_inverse(J.T @ J)
    As, Xs = scaled(J.T @ J, full.inverse)
    np.testing.assert_allclose(Xs @ As, np.eye(6), atol=1e-12)
    assert not full.null.any()
    J[:, 4] = 2.0 * J[:, 1] - 0.5 * J[:, 3]
    deficient = normal_inverse(J.T @ J)
    assert np.flatnonzero(deficient.null).tolist() == [1, 3, 4]
    As, Xs = scaled(J.T @ J, deficient.inverse)
    np.testing.assert_allclose(As @ Xs @ As, As, atol=1e-12)
    np.testing.assert_allclose(Xs @ As @ Xs, Xs, atol=1e-9)


def test_sandwich_and_leverage_from_the_shared_inverse_equal_their_own():
    """diagnose computes one inverse of the weighted normal matrix (from the R factor of
    W^1/2 J) for the sandwich, the null space and the leverage; each function alone computes
    its own (from the normal matrix). With Huber weights (1 % of the rows 20 mm off), the
    result's sandwich std is bit-identical to the function's own and its standardized
    residuals agree to rounding (a shared inverse of the unweighted normal matrix would
    differ by percents)."""
    robot, data, _ = bench_problem(0)
    p = data.p.copy()
    p[[5, 40, 100]] += 0.02
    data = replace(data, p=p)
    res = calibrate(robot, data, CalibrationOptions(fix=BENCH_FIXED, loss="huber"))
    w = np.array([row["weight"] for row in res.rows])
    assert w.min() < 0.1  # the blunders are weighted down
    model = CalibrationModel(robot, data)
    r, J = model.jacobian(res.beta, np.array([res.names.index(n) for n in res.free]))
    cov = sandwich(r, J, configurations(data.q), 3, w).covariance
    # The result's sandwich takes the M-estimator's bread (psi' included), the function's own the IRLS one.
    from calib.robust import m_estimator_bread, threshold

    bread = normal_inverse(m_estimator_bread(J, r, 3, "huber", threshold(3))).inverse
    m_cov = sandwich(r, J, configurations(data.q), 3, w, bread).covariance
    assert [res.std_sandwich[n] for n in res.free] == np.sqrt(np.diag(m_cov)).tolist()
    t = standardized_residuals(r, J, 3, 3, w)
    np.testing.assert_allclose([row["standardized_residual"] for row in res.rows], t, rtol=1e-12, atol=0)
    inverse = normal_inverse(weighted_normal_matrix(J, 3, w)).inverse
    np.testing.assert_array_equal(sandwich(r, J, configurations(data.q), 3, w, inverse).covariance, cov)


def test_null_space_std_is_inf_even_at_zero_cost():
    """A zero column and a dependent pair: their std, std_apriori and scaled CRB are inf also
    when the cost (and with it the variance factor) is 0, where inf * 0 would be NaN."""
    J = np.random.default_rng(7).normal(size=(40, 5))
    J[:, 0] = 0.0
    J[:, 4] = 3.0 * J[:, 2]
    with np.errstate(invalid="ignore"):  # the null space's inf covariance entries times the factor 0
        unc = uncertainty(J, ("a", "b", "c", "d", "e"), 0.0, 40)
    assert unc.variance_factor == 0.0
    for values in (unc.std, unc.std_apriori, unc.scaled_crb):
        assert [n for n, v in values.items() if v == np.inf] == ["a", "c", "e"]
    assert unc.std["b"] == 0.0 and unc.std_apriori["b"] > 0.0 and unc.scaled_crb["b"] >= 1.0


def test_nominal_kinematic_is_the_kinematic_block_of_nominal(rng):
    for extended, compliance in [(True, True), (False, True), (True, False)]:
        robot = random_robot(rng, kinds="RRPRR", extended=extended, compliance=compliance)
        layout = ParameterLayout.for_robot(robot)
        np.testing.assert_array_equal(layout.nominal_kinematic(robot), nominal_vector(robot)[layout.kinematic])


@pytest.mark.parametrize(
    "case", ["converged", "last_trial_rejected", "huber"],
)
def test_nested_ct_is_the_registration_at_the_estimate(monkeypatch, case):
    """The nested scheme's CT comes from the registration of the solver's last evaluation when
    that was at the estimate; otherwise (a rejected last trial, or IRLS reweightings: another,
    weighted model) from a registration of its own. Either way it is bit-identical to a fresh
    registration at the estimate, and a converged plain solve evaluates no poses for a
    registration (the one at nominal shares the unit spread check's poses)."""
    robot, data, _ = bench_problem(0)
    solver = SolverOptions()
    if case == "last_trial_rejected":
        # No stopping rule: at the optimum, whether a trial lowers the cost is decided by
        # rounding, so take the first iteration cap whose last trial is rejected.
        for cap in range(5, 30):
            solver = SolverOptions(eps_f=0.0, eps_g=0.0, eps_beta=0.0, max_iterations=cap)
            if not calibrate(robot, data, CalibrationOptions(fix=BENCH_FIXED, solver=solver)).solve.history[-1].accepted:
                break
    if case == "huber":
        p = data.p.copy()
        p[[5, 40, 100]] += 0.02
        data = replace(data, p=p)
    standalone = []
    register = CalibrationModel.register

    def counting(self, beta_kin, poses=None):
        standalone.append(poses is None)
        return register(self, beta_kin, poses)

    monkeypatch.setattr(CalibrationModel, "register", counting)
    options = CalibrationOptions(fix=BENCH_FIXED, solver=solver, loss="huber" if case == "huber" else "linear")
    res = calibrate(robot, data, options)
    monkeypatch.undo()
    if case == "last_trial_rejected":
        assert not res.solve.history[-1].accepted
    weights = np.array([row["weight"] for row in res.rows]) if case == "huber" else None
    n_kin = ParameterLayout.for_robot(robot).n_kin
    reg = CalibrationModel(robot, data, weights).register(res.beta[:n_kin])
    assert res.beta[n_kin:].tobytes() == ct_from_transform(reg.T_cmm_base, robot.measurement.euler).tobytes()
    assert sum(standalone) == (0 if case == "converged" else 1)


def test_the_statistics_reuse_the_nested_solver_s_last_chain_walk(monkeypatch):
    """The statistics after a nested solve took the poses with twists at the solution again,
    though the solver's last Jacobian evaluation had walked the chain there (one of seven
    tool_poses calls of the AR-607-size calibration, ~0.2 of its 6 ms)."""
    import calib.model as model_module

    robot, data, _ = bench_problem(0)
    calls = []
    original = model_module.tool_poses

    def counting(*args, **kwargs):
        calls.append(kwargs.get("parameter_twists", False))
        return original(*args, **kwargs)

    monkeypatch.setattr(model_module, "tool_poses", counting)
    res = calibrate(robot, data, CalibrationOptions(fix=BENCH_FIXED))
    assert sum(calls) == res.solve.n_jacobian  # no walk with twists beyond the solver's own


@pytest.mark.parametrize("garble", [lambda h: b"garbage" + h[7:], lambda h: h.replace(b"(2, 3, 4)", b"(2, 3, 4))")[: len(h)]])
def test_a_garbled_npy_header_is_a_volume_error(tmp_path, garble):
    """numpy's tokenize.TokenError on a broken header dictionary was an internal error (exit 1)."""
    import io

    def npy(a):
        b = io.BytesIO()
        np.save(b, a)
        return b.getvalue()

    good = npy(np.zeros((2, 3, 4), np.uint8))
    n = int.from_bytes(good[8:10], "little")
    path = tmp_path / "garbled.npz"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("volume.npy", good[:10] + garble(good[10:10 + n]) + good[10 + n:])
        for key, arr in {"spacing_m": np.full(3, 1e-5), "origin_m": np.zeros(3), "axes": np.array([1, 0, 2])}.items():
            zf.writestr(f"{key}.npy", npy(arr))
    with pytest.raises(VolumeError, match="key 'volume' is unreadable"):
        load_volume(path)


def test_a_design_runs_with_one_blas_thread_whatever_the_caller_set(monkeypatch):
    """The point method's SLSQP path follows rounding: with OPENBLAS_NUM_THREADS=2 the README's IRISS
    design was other poses (D -367.547 against -367.692) and sweeps and scenario iriss other figures
    (the output-safety audit). The design runs pinned to one thread."""
    import calib.design.api as api
    from calib.bench import bench_problem

    seen = []
    real = api.pointwise_design

    def spy(*args, **kwargs):
        seen.append({p["num_threads"] for p in threads.blas_info()})
        return real(*args, **kwargs)

    monkeypatch.setattr(api, "pointwise_design", spy)
    robot = bench_problem(0)[0]
    with threads.blas_threads(2):
        inside = {p["num_threads"] for p in threads.blas_info()}
        api.design(robot, 12, method="point", pool_size=50, n_starts=1)
        assert {p["num_threads"] for p in threads.blas_info()} == inside  # the caller's setting is back
    assert seen == [{1}]
