"""The posterior machinery on problems with known answers (no gyroscope involved)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fitting.posterior.sampling import diagnose, open_backend, run_ensemble, summarize
from fitting.posterior.surrogate import QuadraticSurrogate, check_surrogate, expand_residual


def _quadratic_residual(rng, m=50, p=3):
    c = jnp.asarray(rng.normal(size=m))
    J = jnp.asarray(rng.normal(size=(m, p)))
    H = jnp.asarray(rng.normal(size=(m, p, p)))
    H = 0.5 * (H + jnp.swapaxes(H, 1, 2))
    return lambda th: c + J @ th + 0.5 * jnp.einsum("mij,i,j->m", H, th, th)


def test_surrogate_is_exact_for_a_quadratic_residual(rng):
    # A residual that is exactly quadratic in theta has an exactly quartic sum of squares,
    # so the expansion about any point reproduces it everywhere up to round-off
    # (terms of size ~1e3 summed in float64: relative 1e-12).
    f = _quadratic_residual(rng)
    sur = QuadraticSurrogate.expand(f, jnp.array([0.3, -0.2, 0.1]))
    for th in rng.normal(size=(10, 3)) * 2.0:
        exact = float(jnp.sum(f(jnp.asarray(th)) ** 2))
        assert float(sur.sum_squares(th)) == pytest.approx(exact, rel=1e-12)


def test_surrogate_error_is_third_order_for_a_smooth_residual(rng):
    # r = exp(theta) * x - y is not polynomial; the second-order expansion has an O(d^3)
    # error, so halving the step divides the sum-of-squares error by ~8.
    x = jnp.asarray(rng.normal(size=40))
    y = jnp.asarray(rng.normal(size=40))
    f = lambda th: jnp.exp(th[0]) * x + th[1] - y
    th0 = jnp.array([0.1, 0.2])
    sur = QuadraticSurrogate.expand(f, th0)
    d = jnp.array([0.08, 0.0])
    errs = [
        abs(float(sur.sum_squares(th0 + s * d)) - float(jnp.sum(f(th0 + s * d) ** 2)))
        for s in (1.0, 0.5)
    ]
    assert 6.0 < errs[0] / errs[1] < 10.0
    check = check_surrogate(expand_residual(f, th0), f, [th0 + d], sigma=1.0)
    assert check.max_loglik_error_nats == pytest.approx(errs[0] / 2.0, rel=1e-9)


@pytest.mark.slow
def test_ensemble_recovers_a_known_gaussian_posterior(tmp_path):
    # Linear model with known noise: posterior N(mu, Sigma) in closed form.
    rng = np.random.default_rng(3)
    A = rng.normal(size=(30, 2))
    y = A @ np.array([1.0, -2.0]) + rng.normal(size=30)
    Sigma = np.linalg.inv(A.T @ A)
    mu = Sigma @ A.T @ y
    Aj, yj = jnp.asarray(A), jnp.asarray(y)
    log_prob = jax.jit(jax.vmap(lambda th: -0.5 * jnp.sum((Aj @ th - yj) ** 2)))
    p0 = mu + rng.normal(size=(16, 2)) * 0.1
    backend = open_backend(tmp_path / "chain.h5", 16, 2, fresh=True)
    sampler = run_ensemble(log_prob, p0, 2500, seed=1, backend=backend, progress=False)
    chain = sampler.get_chain()
    diag, samples = diagnose(chain, np.mean(sampler.acceptance_fraction))
    # The stretch move on a 2-d Gaussian has tau ~ 30 steps: 2500 steps is > 50 tau, and
    # the first 300 steps (< 50 tau) must be reported as not converged.
    assert diag.converged
    assert not diagnose(chain[:300], 0.5)[0].converged
    s = summarize(samples, ["a", "b"])
    # Monte Carlo error of a mean is std/sqrt(ESS); allow 4 of those.
    for i, n in enumerate("ab"):
        se = np.sqrt(Sigma[i, i] / diag.ess[i])
        assert abs(s[n]["mean"] - mu[i]) < 4 * se
        # std of a std estimate ~ std/sqrt(2 ESS); 4 of those, plus 2 % for the thinning.
        assert s[n]["std"] == pytest.approx(
            np.sqrt(Sigma[i, i]), rel=4 / np.sqrt(2 * diag.ess[i]) + 0.02
        )


def test_interrupted_chain_resumes_where_it_stopped(tmp_path):
    log_prob = jax.jit(jax.vmap(lambda th: -0.5 * jnp.sum(th**2)))
    p0 = np.random.default_rng(0).normal(size=(8, 2))
    path = tmp_path / "chain.h5"
    run_ensemble(
        log_prob, p0, 100, seed=5, backend=open_backend(path, 8, 2, fresh=True), progress=False
    )
    # A second run asked for 250 steps continues from step 100 instead of starting over.
    backend = open_backend(path, 8, 2, fresh=False)
    assert backend.iteration == 100
    first = backend.get_chain()[:100].copy()
    sampler = run_ensemble(log_prob, p0 + 100.0, 250, seed=5, backend=backend, progress=False)
    chain = sampler.get_chain()
    assert chain.shape == (250, 8, 2)
    np.testing.assert_array_equal(chain[:100], first)
    # Continuity: the first resumed positions are near the last stored ones, not at p0 + 100.
    assert np.max(np.abs(chain[100])) < 50.0
    with pytest.raises(ValueError, match="shape"):
        open_backend(path, 10, 2, fresh=False)
