r"""The least-squares machinery shared by every fit: problem, solver, Jacobian, covariance.

A `ResidualProblem` maps the solver's coordinates $y$ to a residual vector through
$\theta = \theta_0 + s\odot y$, where $\theta$ is the O(1) parameter vector of
`fitting.model` and $s$ a per-parameter scale (a multiple of a nominal standard
deviation), so that the solver works on a well-scaled problem.

The solver is optimistix's Levenberg–Marquardt with forward-mode derivatives, then one
Gauss–Newton step. Three details make it suit a residual computed from millions of
controller steps:

- **One forward pass per Jacobian.** optimistix linearises the residual (`jac="fwd"`
  runs `jax.linearize` and materialises the Jacobian column by column). The residual
  here carries a custom JVP that computes the full Jacobian in one forward pass
  (`ResidualProblem.residual_and_jacobian`: all tangents at once, primal shared), so
  linearisation stores only the small (rows × p) Jacobian instead of every
  intermediate of the scan. Measured on the 20 s chirp: 0.5 s per Jacobian against
  1.6 s for `linearize` + `vmap`.
- **Statistical termination.** The whitened residual of a 4 M-step model carries
  round-off of ~1e-4 of the noise per row (whitening amplifies the model's ~1e-12
  relative round-off), so near the optimum the loss jitters by ~0.1 (of ~2e5) between
  nearby points: residual-change tests never pass, and a trust region's accept/reject
  decision becomes a coin toss once the predicted reduction falls below that jitter.
  `LevenbergMarquardt` below therefore also stops when the Gauss–Newton step from the
  last accepted point is shorter than `atol` standard deviations in the Mahalanobis
  metric, $\lVert J\delta\rVert/\hat\sigma$ (which bounds every marginal).
- **Final Gauss–Newton step.** From there (within 0.1 σ, where the model is linear far
  beyond the noise) one undamped Gauss–Newton step is taken without a loss comparison
  and without another evaluation: it lands at the round-off floor (a test re-evaluates
  the returned point and finds ~1e-3 σ left). The Jacobian of the last accepted point
  gives the covariance. `SolveOutput.final_step_sigma` reports the length of that
  final step.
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

DEFAULT_ATOL = 0.1
"""Levenberg–Marquardt stops when the Gauss–Newton step is shorter than this, in standard
deviations (Mahalanobis); the final Gauss–Newton step then takes the rest."""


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

    def residual_and_jacobian(self, y: Float[Array, " p"]):
        """`(r, ∂r/∂y)` in one forward pass (`jax.jacfwd`, all tangents at once).

        Subclasses may exploit structure (parameters the residual is linear in).
        """
        jac, r = jax.jacfwd(lambda z: (self.residual(z),) * 2, has_aux=True)(y)
        return r, jac


@eqx.filter_custom_jvp
def _residual(y, problem):
    return problem.residual(y)


@_residual.def_jvp
def _residual_jvp(primals, tangents):
    y, problem = primals
    t_y, _ = tangents
    r, jac = problem.residual_and_jacobian(y)
    return r, jac @ t_y


def _solver_fn(y, problem):
    return _residual(y, problem)


def _quiet(**kwargs):
    del kwargs


class LevenbergMarquardt(optx.AbstractGaussNewton):
    r"""optimistix's Levenberg–Marquardt that also stops when the Gauss–Newton step is short.

    Assembled from optimistix's parts exactly like `optx.LevenbergMarquardt` (damped
    Newton descent, classical trust region, Cauchy termination). Its `terminate` adds
    one test: at the last accepted point, the undamped Gauss–Newton step
    $\delta = -J^+ r$ is shorter than `atol` standard deviations,
    $\lVert J\delta\rVert < $ `atol` $\cdot\hat\sigma$. That is convergence in the
    statistical sense, and it does not depend on whether the next trial is accepted,
    which near the optimum is decided by the model's round-off (see the module
    docstring).

    **Arguments:**

    - `atol`: tolerance on the Gauss–Newton step, in standard deviations (it also serves
      optimistix's own Cauchy test on the step in solver units).
    """

    rtol: float
    atol: float
    norm: Callable
    descent: optx.DampedNewtonDescent
    search: optx.ClassicalTrustRegion
    verbose: Callable[..., None]

    def __init__(self, atol: float):
        self.rtol = 0.0
        self.atol = atol
        self.norm = optx.max_norm
        self.descent = optx.DampedNewtonDescent(linear_solver=lx.QR())
        self.search = optx.ClassicalTrustRegion()
        self.verbose = _quiet

    def terminate(self, fn, y, args, options, state, tags):
        done, result = super().terminate(fn, y, args, options, state, tags)
        _, length = _gauss_newton_step(state.f_info.jac.as_matrix(), state.f_info.residual)
        # Before the first acceptance f_info holds zeros (a zero Jacobian, a zero step).
        small = (length < self.atol) & (state.num_accepted_steps >= 1)
        return done | small, result


class SolveOutput(NamedTuple):
    """What `solve` returns (arrays; batched along a leading axis under `vmap`).

    - `y`: solution in solver coordinates; `theta`: the parameter vector.
    - `successful`: optimistix reported success and the final step is short;
      `num_steps`: Levenberg–Marquardt steps taken (each evaluates one Jacobian).
    - `residual`, `jacobian`: residual vector and $\\partial r/\\partial\\theta$ at the solution.
    - `final_step_sigma`: length of the final Gauss–Newton step, in standard deviations
      (Mahalanobis).
    """

    y: Float[Array, " p"]
    theta: Float[Array, " p"]
    successful: Array
    num_steps: Int[Array, ""]
    residual: Float[Array, " n"]
    jacobian: Float[Array, "n p"]
    final_step_sigma: Float[Array, ""]


def _gauss_newton_step(jac, residual):
    """Undamped step $-J^+r$ and its length $\\lVert J\\delta\\rVert/\\hat\\sigma$ in std units.

    Normal equations: $J$ has a handful of well-scaled columns (condition number of
    $J^\\top J$ ~ 10 in solver units), so squaring it costs nothing, and a p×p solve
    compiles and runs far faster than an SVD of the (rows × p) matrix.
    """
    step = -jnp.linalg.solve(jac.T @ jac, jac.T @ residual)
    sigma = jnp.sqrt(jnp.sum(residual**2) / residual.size)
    return step, jnp.sqrt(jnp.sum((jac @ step) ** 2)) / sigma


def solve(problem: ResidualProblem, *, max_steps: int = 64, atol: float = DEFAULT_ATOL):
    r"""Levenberg–Marquardt on `problem` from $y = 0$, then one Gauss–Newton step.

    jit-compatible and `vmap`-able (a batch runs until its last member stops).

    **Arguments:**

    - `problem`: a `ResidualProblem`.
    - `max_steps`: most Levenberg–Marquardt steps (accepted or rejected).
    - `atol`: Levenberg–Marquardt's Gauss–Newton-step tolerance, in standard deviations.

    **Returns:** a `SolveOutput`. Failure is a value (`successful` false), never an
    exception, so a batch of fits runs to the end.
    """
    n = problem.theta0.shape[0]
    solver = LevenbergMarquardt(atol)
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
    step, length = _gauss_newton_step(jac_y, f_info.residual)
    # The final step is within `atol` standard deviations, where the model is linear to
    # far better than the noise: its residual is the linear prediction r + J·δ (exact to
    # second order in δ) and the Jacobian is the one at the last accepted point.
    y = sol.value + step
    r = f_info.residual + jac_y @ step
    ok = (sol.result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(r)) & (length < atol)
    return SolveOutput(
        y=y,
        theta=problem.theta(y),
        successful=ok,
        num_steps=sol.stats["num_steps"],
        residual=r,
        jacobian=jac_y / problem.scale,
        final_step_sigma=length,
    )


def covariance_from_jacobian(jacobian, residual, n_params: int | None = None):
    r"""Gauss–Newton covariance $\hat\sigma^2 (J^\top J)^{-1}$, $\hat\sigma^2 = r^\top r/(N-p)$.

    Exact for a linear Gaussian model whose residuals are independent with a common
    variance, which is what whitening makes of the recording's rows. A rank-deficient
    Jacobian gives an infinite covariance, a non-finite one NaN (the checks refuse both).

    **Returns:** `(covariance, sigma_hat)`.
    """
    J = np.asarray(jacobian, dtype=np.float64)
    r = np.asarray(residual, dtype=np.float64)
    p = J.shape[1] if n_params is None else n_params
    sigma2 = float(r @ r) / (r.size - p)
    # Solve through the QR factor rather than inverting J^T J (squares the condition).
    if not (np.all(np.isfinite(J)) and np.isfinite(sigma2)):
        return np.full((J.shape[1], J.shape[1]), np.nan), float("nan")
    _, R = np.linalg.qr(J)
    d = np.abs(np.diag(R))
    if d.min() <= 1e-13 * d.max():  # rank-deficient: some combination is not identified
        return np.full((J.shape[1], J.shape[1]), np.inf), float(np.sqrt(sigma2))
    Rinv = np.linalg.solve(R, np.eye(R.shape[0]))
    return sigma2 * Rinv @ Rinv.T, float(np.sqrt(sigma2))
