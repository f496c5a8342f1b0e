"""The solvers on problems with known answers (thesis Algorithms 1 and 2, 2.22-2.27):
linear least squares, Rosenbrock, a rank-deficient problem; each stopping rule
(2.24-2.26) and the other statuses; step rejection; the iteration limit; both dampings;
the scipy backend's iteration limit."""

import numpy as np
import pytest

from calib.solvers import LAMBDA_MAX, SolverOptions, Status, solve


def _linear(A, b):
    """r = b - A x, J = -dr/dx = A."""
    fun = lambda x: b - A @ x  # noqa: E731
    return fun, lambda x: (fun(x), A)


def _rosenbrock():
    """Residuals (1 - x, 10 (y - x^2)): S = Rosenbrock, minimum 0 at (1, 1)."""
    fun = lambda x: np.array([1.0 - x[0], 10.0 * (x[1] - x[0] ** 2)])  # noqa: E731
    return fun, lambda x: (fun(x), np.array([[1.0, 0.0], [20.0 * x[0], -10.0]]))


@pytest.fixture
def linear():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(40, 5))
    b = A @ rng.normal(size=5) + rng.normal(0, 0.1, 40)  # a nonzero residual at the optimum
    return A, b, np.linalg.lstsq(A, b, rcond=None)[0]


@pytest.mark.parametrize("method,damping", [("gn", "marquardt"), ("lm", "marquardt"), ("lm", "identity")])
def test_linear_least_squares_matches_lstsq(linear, method, damping):
    A, b, x_ref = linear
    res = solve(*_linear(A, b), np.zeros(5), SolverOptions(method=method, damping=damping))
    assert res.converged, res.status
    # The stopping rule (2.26) with eps_f = 1e-9 leaves the cost within ~eps_f S of the
    # minimum, so x within sqrt(2 eps_f S / lambda_min(A^T A)) of it.
    S_min = float(np.sum((b - A @ x_ref) ** 2))
    tol = np.sqrt(2 * 1e-9 * S_min / np.linalg.eigvalsh(A.T @ A)[0])
    np.testing.assert_allclose(res.x, x_ref, rtol=0, atol=max(tol, 1e-12))
    assert res.cost == pytest.approx(S_min, rel=1e-8)
    if method == "gn":
        assert res.history[0].cost == pytest.approx(S_min, rel=1e-12)  # one Gauss-Newton step solves it (2.22)


@pytest.mark.parametrize("method,damping", [("gn", "marquardt"), ("lm", "marquardt"), ("lm", "identity")])
def test_rosenbrock_reaches_one_one(method, damping):
    opts = SolverOptions(method=method, damping=damping, eps_f=1e-15, eps_g=1e-14, eps_beta=1e-15)
    res = solve(*_rosenbrock(), np.array([-1.2, 1.0]), opts)
    assert res.converged, res.status
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-7)
    assert res.cost < 1e-14


@pytest.mark.parametrize("method", ["lm", "scipy"])
def test_rank_deficient_lm_lowers_cost_and_stays_off_the_null_direction(method):
    """x1 and x2 enter only as x1 + x2: LM and the scipy backend reach lstsq's cost,
    report a converged status, and do not walk along x1 - x2 (the null direction;
    scipy's MINPACK took it from 0.4 to -44)."""
    rng = np.random.default_rng(4)
    a = rng.normal(size=(30, 1))
    B = rng.normal(size=(30, 2))
    A = np.hstack([a, a, B])
    b = rng.normal(size=30)
    x0 = np.array([0.3, -0.1, 0.0, 0.0])
    res = solve(*_linear(A, b), x0, SolverOptions(method=method))
    S_min = float(np.sum((b - A @ np.linalg.lstsq(A, b, rcond=None)[0]) ** 2))
    S0 = float(np.sum(b**2))
    assert res.converged and res.code in (Status.ERROR_CHANGE, Status.GRADIENT, Status.STEP_SIZE), res.status
    assert res.cost < S0 and res.cost == pytest.approx(S_min, rel=1e-8)
    assert res.x[0] - res.x[1] == pytest.approx(x0[0] - x0[1], abs=1e-12)


@pytest.mark.parametrize("method", ["lm", "scipy"])
def test_rank_deficient_rounding_column_is_held(method):
    """A column at rounding level (1e-20 of the others) must not be normalized and
    stepped along: the parameter stays where it started."""
    rng = np.random.default_rng(5)
    A = rng.normal(size=(20, 3))
    A[:, 2] = 1e-20 * rng.normal(size=20)
    b = rng.normal(size=20)
    res = solve(*_linear(A, b), np.array([0.0, 0.0, 0.5]), SolverOptions(method=method))
    assert res.converged
    assert res.x[2] == 0.5
    np.testing.assert_allclose(res.x[:2], np.linalg.lstsq(A[:, :2], b, rcond=None)[0], atol=1e-8)


def test_scipy_backend_on_a_zero_jacobian_reports_a_zero_gradient():
    A = np.zeros((10, 2))
    res = solve(*_linear(A, np.ones(10)), np.array([0.5, -0.5]), SolverOptions(method="scipy"))
    assert res.code is Status.GRADIENT and res.converged
    np.testing.assert_array_equal(res.x, [0.5, -0.5])


def test_gradient_rule_2_24(linear):
    A, b, _ = linear
    res = solve(*_linear(A, b), np.zeros(5), SolverOptions(method="gn", eps_g=1e-6, eps_f=0.0, eps_beta=0.0))
    assert res.code is Status.GRADIENT and res.converged
    assert res.iterations == 1  # checked before the second step: one GN step zeroes J^T r
    assert res.status == "gradient (2.24)"


def test_step_size_rule_2_25():
    res = solve(*_rosenbrock(), np.array([-1.2, 1.0]), SolverOptions(eps_g=0.0, eps_f=0.0, eps_beta=1e-8))
    assert res.code is Status.STEP_SIZE and res.converged
    last = res.history[-1]
    assert last.accepted and last.step_norm < np.sqrt(2) * 1e-8 * np.max(np.maximum(np.abs(res.x), 1.0))


def test_error_change_rule_2_26(linear):
    A, b, _ = linear
    res = solve(*_linear(A, b), np.zeros(5), SolverOptions(method="lm", eps_g=0.0, eps_beta=0.0, eps_f=1e-6))
    assert res.code is Status.ERROR_CHANGE and res.converged
    c = [res.initial_cost] + [h.cost for h in res.history if h.accepted]
    assert abs(np.sqrt(c[-1]) - np.sqrt(c[-2])) < 1e-6 * np.sqrt(c[-2])
    assert abs(np.sqrt(c[-2]) - np.sqrt(c[-3])) >= 1e-6 * np.sqrt(c[-3])  # not one step earlier


def test_iteration_limit_is_reported_not_converged():
    res = solve(*_rosenbrock(), np.array([-1.2, 1.0]), SolverOptions(max_iterations=2, eps_f=0, eps_g=0, eps_beta=0))
    assert res.code is Status.MAX_ITERATIONS and not res.converged
    assert res.iterations == 2
    assert "maximum of 2 iterations" in res.status


def test_uphill_step_rejected_and_lambda_doubled():
    """With lambda0 tiny the first LM step is the GN step, which on Rosenbrock from
    (-1.2, 1) overshoots: it must be rejected (x unchanged) and lambda doubled."""
    res = solve(*_rosenbrock(), np.array([-1.2, 1.0]), SolverOptions(lambda0=1e-12))
    h = res.history
    rejected = [k for k in range(len(h) - 1) if not h[k].accepted]
    assert rejected, "expected an uphill trial step"
    for k in rejected:
        assert h[k + 1].lam == pytest.approx(2.0 * h[k].lam, rel=1e-15)
        before = res.initial_cost if k == 0 else h[k - 1].cost
        assert h[k].cost == before  # the cost reported is that of the x kept
    accepted = [k for k in range(len(h) - 1) if h[k].accepted]
    for k in accepted:
        assert h[k + 1].lam == pytest.approx(0.5 * h[k].lam, rel=1e-15)
    costs = [res.initial_cost] + [x.cost for x in h]
    assert all(b <= a for a, b in zip(costs, costs[1:], strict=False))  # LM never walks uphill
    assert res.converged


def test_gauss_newton_takes_every_step_and_reports_divergence():
    """GN has no step rejection (Algorithm 1): a non-finite trial cost ends the run as diverged."""
    x_start = np.array([0.0])
    fun = lambda x: np.array([1.0]) if x[0] == 0.0 else np.array([np.nan])  # noqa: E731
    res = solve(fun, lambda x: (fun(x), np.array([[1.0]])), x_start, SolverOptions(method="gn"))
    assert res.code is Status.DIVERGED and not res.converged


def test_lm_stalls_when_no_step_lowers_the_cost():
    fun = lambda x: np.array([1.0]) if x[0] == 0.0 else np.array([np.nan])  # noqa: E731
    res = solve(fun, lambda x: (fun(x), np.array([[1.0]])), np.array([0.0]), SolverOptions(max_iterations=500))
    assert res.code is Status.STALLED and not res.converged
    assert res.history[-1].lam > LAMBDA_MAX / 2
    assert np.array_equal(res.x, [0.0])


def test_precision_floor_is_converged():
    """Every trial raises the cost by a relative 2e-13 (a Jacobian that promises a
    decrease the residual cannot deliver at working precision): converged at the floor."""
    fun = lambda x: np.array([1.0 if x[0] == 0.0 else 1.0 + 1e-13])  # noqa: E731
    res = solve(fun, lambda x: (fun(x), np.array([[1.0]])), np.array([0.0]), SolverOptions(max_iterations=500))
    assert res.code is Status.PRECISION_FLOOR and res.converged


def test_no_free_parameters():
    fun = lambda x: np.array([1.0, 2.0])  # noqa: E731
    for method in ("lm", "gn", "scipy"):
        res = solve(fun, lambda x: (fun(x), np.zeros((2, 0))), np.zeros(0), SolverOptions(method=method))
        assert res.code is Status.NO_FREE_PARAMETERS and res.converged and res.iterations == 0
        assert res.cost == 5.0


def test_scipy_backend_converges_and_honours_the_iteration_limit():
    res = solve(*_rosenbrock(), np.array([-1.2, 1.0]), SolverOptions(method="scipy", eps_f=1e-15, eps_beta=1e-15))
    assert res.converged, res.status
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-7)
    limited = solve(*_rosenbrock(), np.array([-1.2, 1.0]), SolverOptions(method="scipy", max_iterations=3))
    assert limited.code is Status.MAX_ITERATIONS and not limited.converged
    assert limited.iterations <= 3


@pytest.mark.parametrize("eps_f", [0.0, 1e-17])
def test_scipy_backend_takes_an_error_tolerance_below_machine_epsilon(eps_f):
    """SolverOptions allows eps_f in [0, 1); scipy's lm raised ValueError below machine epsilon
    (``--solver scipy --eps-f 1e-17``: an internal error): it runs at epsilon instead."""
    res = solve(*_rosenbrock(), np.array([-1.2, 1.0]), SolverOptions(method="scipy", eps_f=eps_f))
    assert res.converged, res.status
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-7)


def test_status_values_are_the_json_contract():
    values = [s.value for s in Status]
    assert len(set(values)) == len(values)
    assert Status.LOCAL_MINIMUM_SUSPECTED.value == "local_minimum_suspected"
    assert Status("error change (2.26)") is Status.ERROR_CHANGE  # today's strings kept
    assert not Status.LOCAL_MINIMUM_SUSPECTED.converged and not Status.MAX_ITERATIONS.converged
    assert all(s.message for s in Status)
