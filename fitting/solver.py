r"""The least-squares machinery shared by every fit: problem, solver, Jacobian, covariance.

A `ResidualProblem` maps the solver's coordinates $y$ to a residual vector through
$\theta = \theta_0 + s\odot y$, where $\theta$ is the O(1) parameter vector of
`fitting.model` and $s$ is a per-parameter scale (an a-priori standard deviation), so
that one unit of $y$ is one nominal standard deviation and tolerances mean fractions of
it.

The solver is optimistix's Levenberg–Marquardt with forward-mode derivatives. Two
details make it suit a residual computed from millions of controller steps:

- **One forward pass per Jacobian.** optimistix linearises the residual (`jac="fwd"`
  runs `jax.linearize` and materialises the Jacobian column by column). The residual
  here carries a custom JVP that computes the full Jacobian in one `jax.jacfwd` pass
  (all tangents at once, primal shared), so linearisation stores only the small
  (rows × p) Jacobian instead of every intermediate of the scan. Measured on the
  20 s chirp: 0.6 s per Jacobian against 1.6 s for `linearize` + `vmap`.
- **Termination on the parameter step only.** optimistix stops when both the step in
  $y$ and the change of every residual are below tolerance. The residual of a 4 M-step
  model carries round-off of ~1e-4 of the noise per row (whitening amplifies the
  model's 1e-12 relative round-off), so a residual test would never pass at a tolerance
  that means anything; the norm below therefore measures parameter steps and treats
  residual changes as converged. With $y$ in units of standard deviations, `atol=1e-3`
  stops once a step moves no parameter by more than 0.1 % of its standard deviation.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

__all__ = ["ResidualProblem", "SolveOutput", "covariance_from_jacobian", "solve"]

DEFAULT_ATOL = 1e-3
"""Stop when no parameter moves by more than this many (nominal) standard deviations."""


class ResidualProblem(eqx.Module):
    r"""A residual vector as a function of solver coordinates $y$, $\theta = \theta_0 + s\,y$.

    Subclasses hold the data and the model and implement `residual_theta`.

    **Arguments:**

    - `theta0`: the starting parameter vector $\theta_0$.
    - `scale`: the per-parameter scale $s$ (one nominal standard deviation).
    """

    theta0: eqx.AbstractVar[Float[Array, " p"]]
    scale: eqx.AbstractVar[Float[Array, " p"]]

    @abc.abstractmethod
    def residual_theta(self, theta: Float[Array, " p"]) -> Float[Array, " n"]:
        """Residual vector at parameter vector `theta`."""

    def theta(self, y: Float[Array, " p"]) -> Float[Array, " p"]:
        return self.theta0 + self.scale * y

    def residual(self, y: Float[Array, " p"]) -> Float[Array, " n"]:
        return self.residual_theta(self.theta(y))


@eqx.filter_custom_jvp
def _residual(y, problem):
    return problem.residual(y)


@_residual.def_jvp
def _residual_jvp(primals, tangents):
    y, problem = primals
    t_y, _ = tangents
    jac, r = jax.jacfwd(lambda z: (problem.residual(z),) * 2, has_aux=True)(y)
    return r, jac @ t_y


def _solver_fn(y, problem):
    return _residual(y, problem)


class _ParameterStepNorm(eqx.Module):
    """Max-norm of a parameter step; residual-sized vectors count as converged (see above)."""

    n_params: int = eqx.field(static=True)

    def __call__(self, x):
        leaves = jax.tree_util.tree_leaves(x)
        if sum(leaf.size for leaf in leaves) == self.n_params:
            return optx.max_norm(x)
        return jnp.zeros(())


def _quiet(**kwargs):
    del kwargs


class LevenbergMarquardt(optx.AbstractGaussNewton):
    """optimistix's Levenberg–Marquardt (damped Newton descent, classical trust region),
    terminating on the parameter step alone.

    Assembled from optimistix's parts like `optx.LevenbergMarquardt`; the only change is
    `terminate`: with residual changes ignored, the first step (which compares $y_0$ with
    itself) would stop at once, so at least two accepted steps are required.

    **Arguments:**

    - `atol`: largest parameter step, in solver units, that counts as converged.
    - `n_params`: length of the parameter vector (tells steps from residuals).
    """

    rtol: float
    atol: float
    norm: _ParameterStepNorm
    descent: optx.DampedNewtonDescent
    search: optx.ClassicalTrustRegion
    verbose: Callable[..., None]

    def __init__(self, atol: float, n_params: int):
        self.rtol = 0.0
        self.atol = atol
        self.norm = _ParameterStepNorm(n_params)
        self.descent = optx.DampedNewtonDescent(linear_solver=lx.QR())
        self.search = optx.ClassicalTrustRegion()
        self.verbose = _quiet

    def terminate(self, fn, y, args, options, state, tags):
        done, result = super().terminate(fn, y, args, options, state, tags)
        return done & (state.num_accepted_steps >= 2), result


class SolveOutput(NamedTuple):
    """What `solve` returns (arrays; batched along a leading axis under `vmap`).

    - `y`: solution in solver coordinates; `theta`: the parameter vector.
    - `successful`: optimistix reported success; `num_steps`: solver steps taken.
    - `residual`, `jacobian`: residual vector and $\\partial r/\\partial\\theta$ at the solution.
    """

    y: Float[Array, " p"]
    theta: Float[Array, " p"]
    successful: Array
    num_steps: Int[Array, ""]
    residual: Float[Array, " n"]
    jacobian: Float[Array, "n p"]


def solve(problem: ResidualProblem, *, max_steps: int = 64, atol: float = DEFAULT_ATOL):
    r"""Levenberg–Marquardt on `problem` from $y = 0$ (jit-compatible, `vmap`-able).

    **Arguments:**

    - `problem`: a `ResidualProblem`.
    - `max_steps`: most solver steps (accepted or rejected) before giving up.
    - `atol`: step tolerance in nominal standard deviations.

    **Returns:** a `SolveOutput`. Failure is a value (`successful` false), never an
    exception, so a batch of fits runs to the end.
    """
    n = problem.theta0.shape[0]
    solver = LevenbergMarquardt(atol, n)
    y0 = jnp.zeros(n, problem.theta0.dtype)
    sol = optx.least_squares(
        _solver_fn,
        solver,
        y0,
        args=problem,
        options={"jac": "fwd"},
        max_steps=max_steps,
        throw=False,
    )
    f_info = sol.state.f_info
    jac_y = f_info.jac.as_matrix()
    return SolveOutput(
        y=sol.value,
        theta=problem.theta(sol.value),
        successful=sol.result == optx.RESULTS.successful,
        num_steps=sol.stats["num_steps"],
        residual=f_info.residual,
        jacobian=jac_y / problem.scale,
    )


solve_jit = eqx.filter_jit(solve)
"""`solve` compiled once per problem structure (shapes), reused across recordings."""


def covariance_from_jacobian(jacobian, residual, n_params: int | None = None):
    r"""Gauss–Newton covariance $\hat\sigma^2 (J^\top J)^{-1}$, $\hat\sigma^2 = r^\top r/(N-p)$.

    Exact for a linear Gaussian model whose residuals are independent with a common
    variance, which is what whitening makes of the recording's rows.

    **Returns:** `(covariance, sigma_hat)`.
    """
    J = np.asarray(jacobian, dtype=np.float64)
    r = np.asarray(residual, dtype=np.float64)
    p = J.shape[1] if n_params is None else n_params
    sigma2 = float(r @ r) / (r.size - p)
    # Solve through the QR factor rather than inverting J^T J (squares the condition).
    _, R = np.linalg.qr(J)
    Rinv = np.linalg.solve(R, np.eye(R.shape[0]))
    return sigma2 * Rinv @ Rinv.T, float(np.sqrt(sigma2))
