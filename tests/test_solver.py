"""The optimistix-built solver on small problems with independent answers.

Oracles: scipy's MINPACK Levenberg–Marquardt (`scipy.optimize.least_squares`) for the
optimum, the closed-form linear least-squares solution and its covariance, and finite
differences of re-solves for the implicit derivative of the solution.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy.optimize
from jaxtyping import Array, Float

import gyrojax  # noqa: F401  (float64)
from fitting.covariance import covariance_from_jacobian
from fitting.solver import (
    ResidualProblem,
    StatisticalLevenbergMarquardt,
    problem_residual,
    solve,
    solve_stepwise,
    spd_solve,
)

T = np.linspace(0.0, 4.0, 200)
TRUE = np.array([2.0, 0.7, 0.3])  # amplitude, decay rate, offset
NOISE = 0.01


class Decay(ResidualProblem):
    """$a e^{-kt} + c$ against data, θ = (a, k, c) = θ0 + y."""

    theta0: Float[Array, " 3"]
    scale: Float[Array, " 3"]
    t: Float[Array, " n"]
    data: Float[Array, " n"]

    def residual_theta(self, theta):
        a, k, c = theta
        return a * jnp.exp(-k * self.t) + c - self.data


class Line(ResidualProblem):
    """A linear model $X\\theta$ against data (the solution is closed-form)."""

    theta0: Float[Array, " 2"]
    scale: Float[Array, " 2"]
    x: Float[Array, "n 2"]
    data: Float[Array, " n"]

    def residual_theta(self, theta):
        return self.x @ theta - self.data


def _decay(seed, start=(1.0, 1.5, 0.0)):
    rng = np.random.default_rng(seed)
    data = TRUE[0] * np.exp(-TRUE[1] * T) + TRUE[2] + NOISE * rng.standard_normal(T.size)
    return Decay(jnp.asarray(start), jnp.ones(3), jnp.asarray(T), jnp.asarray(data))


solve_jit = eqx.filter_jit(solve)


def test_optimum_and_covariance_match_scipy():
    problem = _decay(0)
    out = solve_jit(problem)
    assert bool(out.successful)

    def fun(theta):
        return np.asarray(problem.residual_theta(jnp.asarray(theta)))

    ref = scipy.optimize.least_squares(fun, np.asarray(problem.theta0), method="lm", xtol=1e-15)
    cov, _ = covariance_from_jacobian(out.jacobian, out.residual)
    std = np.sqrt(np.diag(cov))
    # Stopped within 0.1 σ, then one Gauss–Newton step: the error left is second order
    # in that step times the model's curvature in σ units (≪ 1e-3 σ for this model).
    assert np.all(np.abs(np.asarray(out.theta) - ref.x) <= 1e-3 * std)
    ref_cov, _ = covariance_from_jacobian(ref.jac, ref.fun)
    # The covariance uses the Jacobian of the last accepted point, < 0.1 σ from the
    # optimum. The columns' largest relative change per unit k is t_max = 4, and
    # σ_k ≈ 3e-3, so J moves by ≤ 4 · 0.1 · 3e-3 = 1.2e-3 and J^T J by twice that.
    np.testing.assert_allclose(cov, ref_cov, rtol=2 * 2 * 4 * 0.1 * 3e-3)


def test_linear_problem_in_one_step_with_closed_form_covariance(rng):
    x = np.stack([np.ones(50), np.linspace(-1, 1, 50)], axis=1)
    data = x @ np.array([3.0, -2.0]) + 0.1 * rng.standard_normal(50)
    out = solve_jit(Line(jnp.zeros(2), jnp.ones(2), jnp.asarray(x), jnp.asarray(data)))
    exact, *_ = np.linalg.lstsq(x, data, rcond=None)
    # Linear: the first step is damped (INITIAL_DAMPING, 1e-3 of the scaled diagonal), so
    # it stops short by that fraction; the second is within atol and the final
    # Gauss–Newton step lands on the optimum to round-off.
    np.testing.assert_allclose(np.asarray(out.theta), exact, rtol=1e-12, atol=1e-12)
    assert int(out.num_steps) <= 3
    resid = x @ exact - data
    expect = resid @ resid / (50 - 2) * np.linalg.inv(x.T @ x)
    cov, _ = covariance_from_jacobian(out.jacobian, out.residual)
    np.testing.assert_allclose(cov, expect, rtol=1e-10, atol=1e-14 * np.abs(expect).max())


@pytest.mark.slow
def test_vmap_equals_one_at_a_time():
    problems = [_decay(s, start=(1.0 + 0.2 * s, 1.0, 0.1)) for s in range(3)]
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *problems)
    batch = eqx.filter_jit(eqx.filter_vmap(solve))(stacked)
    for i, p in enumerate(problems):
        one = solve_jit(p)
        # Members that stopped keep their state: the same iterates, to round-off.
        np.testing.assert_allclose(batch.theta[i], one.theta, rtol=1e-12)
        assert int(batch.num_steps[i]) == int(one.num_steps)


@pytest.mark.slow
def test_exact_data_terminate_with_a_known_noise():
    # Noise-free data: the residual vanishes, so an estimated σ never lets the step fall
    # below atol; with the residual's scale stated the solve ends at the truth.
    x = np.stack([np.ones(4), np.arange(4.0)], axis=1)
    line = Line(jnp.zeros(2), jnp.ones(2), jnp.asarray(x), jnp.asarray(x @ np.array([1.0, 2.0])))
    unknown = solve_jit(line)
    assert not bool(unknown.successful)
    known = eqx.filter_jit(lambda p: solve(p, noise=1.0))(line)
    assert bool(known.successful)
    np.testing.assert_allclose(np.asarray(known.theta), [1.0, 2.0], rtol=1e-12)


def test_non_finite_start_is_a_failure_value_not_an_exception():
    problem = _decay(0, start=(1.0, np.nan, 0.0))
    out = solve_jit(problem)
    assert not bool(out.successful)
    assert int(out.num_steps) == 1


@pytest.mark.slow
def test_implicit_derivative_of_the_solution_matches_finite_differences():
    problem = _decay(1)

    def fitted(data):
        # Solved to round-off (atol 1e-8 σ) so that re-solves differ by the data alone.
        return solve(eqx.tree_at(lambda p: p.data, problem, data), atol=1e-8).theta

    jac = np.asarray(jax.jit(jax.jacfwd(fitted))(problem.data))  # (3, n)
    fitted = jax.jit(fitted)
    # Central differences of re-solves in a few data entries, h = 1e-2 of the noise: the
    # solution is smooth on the scale of σ, so truncation (h² relative) is ~1e-4 of the
    # derivative's own scale at worst; each re-solve ends at round-off (~1e-13 of θ),
    # i.e. 1e-13/h ≈ 1e-9 of the derivative.
    h = 1e-2 * NOISE
    for i in (0, 57, 199):
        e = jnp.zeros(T.size).at[i].set(h)
        fd = (np.asarray(fitted(problem.data + e)) - np.asarray(fitted(problem.data - e))) / (2 * h)
        np.testing.assert_allclose(jac[:, i], fd, rtol=1e-4, atol=1e-6 * np.abs(jac).max())


def test_custom_jvp_is_the_problem_jacobian():
    problem = _decay(2)
    y = jnp.array([0.1, -0.2, 0.05])
    t = jnp.array([0.3, 1.0, -2.0])
    _, lin = jax.jvp(lambda z: problem_residual(z, problem), (y,), (t,))
    _, ref = jax.jvp(problem.residual, (y,), (t,))
    np.testing.assert_allclose(lin, ref, rtol=1e-13)


@pytest.mark.slow
@pytest.mark.parametrize("atol", [0.1, 1e-3])
def test_stops_at_the_stated_step_length(atol):
    problem = _decay(3)
    sol = optx.least_squares(
        problem_residual,
        StatisticalLevenbergMarquardt(atol),
        jnp.zeros(3),
        args=problem,
        throw=False,
    )
    assert sol.result == optx.RESULTS.successful
    assert float(sol.stats["final_step_sigma"]) < atol


@pytest.mark.parametrize("atol", [0.1, 1e-3])
def test_contraction_stop_lands_within_atol_of_the_optimum(atol):
    """The contraction stop (`contraction=True`) trusts $\\rho/(1-\\rho)\\,\\ell_k$ in place
    of one more evaluation. Oracle: scipy's MINPACK optimum run to round-off. From starts
    near and far, the result is within `atol` std of it (Mahalanobis, `NOISE` per entry),
    the estimate `remaining_sigma` is not below the true distance (up to the 1e-6 std at
    which two converged solves here agree: the plain stop at 1e-3 lands 1e-8..4e-7 std from
    scipy's point), and the stop never costs more evaluations than the plain one."""
    saved = 0
    for seed in range(3):
        for start in [(1.0, 1.5, 0.0), (1.8, 0.8, 0.25), (3.0, 0.3, 0.5)]:
            problem = _decay(seed, start)
            ref = scipy.optimize.least_squares(
                lambda th, p=problem: np.asarray(p.residual_theta(jnp.asarray(th))),
                TRUE,
                xtol=1e-15,
                ftol=1e-15,
                gtol=1e-15,
            ).x
            fast = solve_stepwise(problem, atol=atol, noise=NOISE, contraction=True)
            plain = solve_stepwise(problem, atol=atol, noise=NOISE)
            assert bool(fast.successful)
            jac = np.asarray(fast.jacobian)
            d = np.asarray(fast.theta) - ref
            distance = float(np.sqrt(d @ jac.T @ jac @ d)) / NOISE
            assert distance < atol
            assert float(fast.remaining_sigma) >= distance - 1e-6
            assert int(fast.num_steps) <= int(plain.num_steps)
            saved += int(plain.num_steps) - int(fast.num_steps)
    assert saved > 0  # it does stop early somewhere (else the test shows nothing)


def test_stepwise_solves_of_new_problems_reuse_one_compilation():
    """Each `solve_stepwise` makes its own solver, a static argument of its programs: two
    instances must be equal, or every fit of a new recording compiles them again (the
    closed-loop fit's three programs, seconds each). Oracle: JAX's own count of traces of
    the residual, once for the first solve and not again for a second problem."""
    a = StatisticalLevenbergMarquardt(1e-3, noise=1.0)
    assert eqx.tree_equal(a, StatisticalLevenbergMarquardt(1e-3, noise=1.0))
    traces = []

    class Counted(Decay):
        def residual_theta(self, theta):
            traces.append(1)  # runs when traced, not when a compiled program runs
            return super().residual_theta(theta)

    def counted(seed):
        p = _decay(seed)
        return Counted(p.theta0, p.scale, p.t, p.data)

    first = solve_stepwise(counted(1), max_steps=30)
    n_first = len(traces)
    second = solve_stepwise(counted(2), max_steps=30)
    assert bool(first.successful) and bool(second.successful)
    assert n_first > 0 and len(traces) == n_first


@pytest.mark.parametrize("p", [1, 2, 4, 7])
def test_spd_solve_matches_scipy(p):
    """`spd_solve` (elimination without pivoting) against LAPACK's `scipy.linalg.solve`,
    on equilibrated SPD matrices (unit diagonal, as the solver passes them) of condition
    1 to 1e8. Each solver's normwise backward error is a few p·eps, so each forward error
    is at most cond(A)·3p·eps (Wilkinson's bound for elimination with growth factor 1);
    the two differ by at most the sum."""
    import scipy.linalg

    rng = np.random.default_rng(p)
    solve = jax.jit(spd_solve)
    for log_cond in (0.0, 3.0, 8.0):
        q = np.linalg.qr(rng.standard_normal((p, p)))[0]
        a = q @ np.diag(np.logspace(0.0, -log_cond, p)) @ q.T
        d = np.sqrt(np.diag(a))
        a = a / np.outer(d, d)
        b = rng.standard_normal(p)
        x = np.asarray(solve(jnp.asarray(a), jnp.asarray(b)))
        ref = scipy.linalg.solve(a, b, assume_a="pos")
        bound = 2 * np.linalg.cond(a) * 3 * p * np.finfo(float).eps
        assert np.linalg.norm(x - ref) <= bound * np.linalg.norm(ref), (p, log_cond)
