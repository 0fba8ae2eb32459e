r"""The one least-squares solver of every fit, built from optimistix's parts.

`StatisticalLevenbergMarquardt` is an `optx.AbstractGaussNewton` whose descent,
`MarquardtDescent`, damps the Gauss–Newton step by $\lambda D^2$ ($D$ the running maximum
of the Jacobian's column norms) and whose search, `StatisticalSearch`, accepts a trial
point by the classical ratio test far from the optimum and, within `LINEAR_SIGMA`
standard deviations of it, by a shorter Gauss–Newton step (the loss comparison is decided
by round-off there). It stops at a Gauss–Newton step under `atol` standard deviations and
`postprocess` takes that final undamped step. `solve(problem)` runs it through
`optx.least_squares` on a `ResidualProblem`, whose `residual_and_jacobian` (one forward
pass per trial point) enters as the residual's custom JVP. The covariance of a solution is
`fitting.covariance`'s. docs/design.md §11 explains every choice.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int, PyTree, Scalar

__all__ = [
    "MarquardtDescent",
    "ResidualProblem",
    "SolveOutput",
    "StatisticalLevenbergMarquardt",
    "StatisticalSearch",
    "gauss_newton_model",
    "solve",
    "solve_stepwise",
]

DEFAULT_ATOL = 0.1
"""The solver stops when the Gauss–Newton step from its accepted point is shorter than
this, in standard deviations (Mahalanobis); the final Gauss–Newton step takes the rest."""

LINEAR_SIGMA = 10.0
"""Within this many standard deviations of the optimum (Gauss–Newton step length) a trial
point is also accepted when its own Gauss–Newton step is shorter: there the quadratic model
is exact far below the noise, while the loss comparison is decided by round-off."""

INITIAL_DAMPING = 1e-3
"""Marquardt damping at the start, relative to the scaled diagonal of $J^\\top J$ (nearly
Gauss–Newton, which the envelope start affords)."""

_ACCEPT_RATIO = 0.01  # actual/predicted reduction below which a trial is rejected
_GOOD_RATIO = 0.75  # ... above which the damping is relaxed
_RELAX = 1.0 / 3.0
_TIGHTEN = 4.0
_MIN_DAMPING = 1e-12
_MAX_DAMPING = 1e12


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
def problem_residual(y, problem: ResidualProblem):
    """`problem.residual(y)`, differentiated by `problem.residual_and_jacobian`.

    The solver linearises this function once per trial point: the custom JVP makes that
    one structured forward pass (`TimeDomainProblem`: three tangents through the chain),
    and the linear map it leaves is the stored Jacobian. Tangents of the problem's own
    arrays (the recording, the design values) go through `jax.jvp` of the residual, so
    the solution is differentiable in them (`optx.ImplicitAdjoint`).
    """
    return problem.residual(y)


@problem_residual.def_jvp
def _problem_residual_jvp(primals, tangents):
    y, problem = primals
    t_y, t_problem = tangents
    r, jac = problem.residual_and_jacobian(y)
    t_out = jnp.zeros_like(r) if t_y is None else jac @ t_y
    if any(leaf is not None for leaf in jax.tree_util.tree_leaves(t_problem)):
        dynamic, static = eqx.partition(problem, eqx.is_inexact_array)
        t_dynamic = jax.tree_util.tree_map(
            lambda p, t: jnp.zeros_like(p) if t is None else t,
            dynamic,
            t_problem,
            is_leaf=lambda x: x is None,
        )
        _, t_args = jax.jvp(lambda d: eqx.combine(d, static).residual(y), (dynamic,), (t_dynamic,))
        t_out = t_out + t_args
    return r, t_out


class GaussNewtonModel(eqx.Module):
    """The Gauss–Newton model at one point: $g = J^\\top r$, $H = J^\\top J$, step, length."""

    loss: Float[Array, ""]
    grad: Float[Array, " p"]
    hess: Float[Array, "p p"]
    step: Float[Array, " p"]
    length: Float[Array, ""]


def _equilibrated_solve(hess, rhs, diag, damping):
    r"""$(H + \lambda D^2)^{-1}$ `rhs` through the equilibrated matrix $D^{-1}HD^{-1}$.

    $J$ has a handful of columns whose norms may differ by many orders of magnitude
    (solver units set from another model): scaled to a unit diagonal, $J^\top J$ is the
    parameters' correlation matrix, whose condition is intrinsic (~1e3 for $f$ and
    $\tau$), so the p×p normal equations lose nothing that matters.
    """
    scaled = hess / (diag[:, None] * diag[None, :])
    eye = jnp.eye(hess.shape[0], dtype=hess.dtype)
    return spd_solve(scaled + damping * eye, rhs / diag) / diag


def spd_solve(A, b):
    r"""$A^{-1}b$ for a small symmetric positive definite $A$ (p, p), $b$ (p,).

    Gaussian elimination without pivoting, then back substitution, both unrolled over
    the p columns: for a positive definite matrix the pivots are positive and the growth
    factor is 1, so no pivoting is needed (the backward error is Cholesky's, a few
    $p\varepsilon\lVert A\rVert$). The program is a few fused kernels per column;
    `jnp.linalg.solve` compiles an LU library call, its row permutation and two
    triangular solves into every solver program. A singular $A$ gives inf or NaN, as LU
    does.
    """
    p = A.shape[-1]
    M = jnp.concatenate([A, b[:, None]], axis=1)  # [A | b]
    idx = jnp.arange(p)
    for k in range(p):
        row = M[k] / M[k, k]
        M = M - ((idx > k) * M[:, k])[:, None] * row[None, :]
        M = M.at[k].set(row)
    x = M[:, p]  # the unit upper triangle's right-hand side
    for k in range(p - 1, 0, -1):
        x = x - (idx < k) * M[:, k] * x[k]
    return x


def _safe_diag(hess):
    d = jnp.sqrt(jnp.diagonal(hess))
    return jnp.where(d > 0, d, 1.0)


def gauss_newton_model(jac, residual, noise=None, noise_floor=0.0) -> GaussNewtonModel:
    r"""Gauss–Newton step $\delta = -(J^\top J)^{-1}J^\top r$ and its length in std units.

    The length is $\lVert J\delta\rVert/\hat\sigma = \sqrt{g^\top H^{-1}g}/\hat\sigma$,
    $\hat\sigma^2 = \max(r^\top r/N, $ `noise_floor`$^2)$ (or `noise`² where the
    residual's scale is known; the floor ends a fit of data without noise): the
    distance to the optimum of the local linear model in the metric of the parameters'
    covariance, which bounds every marginal (and any derived quantity) in its standard
    deviations. Its square is the decrease of $\chi^2 = r^\top r/\hat\sigma^2$ the step
    predicts.
    """
    loss = jnp.sum(residual**2)
    grad = jac.T @ residual
    hess = jac.T @ jac
    step = -_equilibrated_solve(hess, grad, _safe_diag(hess), 0.0)
    if noise is None:
        sigma2 = jnp.maximum(loss / residual.size, noise_floor**2)
    else:
        sigma2 = jnp.asarray(noise) ** 2
    length = jnp.sqrt(jnp.maximum(-(grad @ step), 0.0) / sigma2)
    return GaussNewtonModel(loss, grad, hess, step, length)


def _model_of(f_info: optx.FunctionInfo.ResidualJac, noise, floor) -> GaussNewtonModel:
    return gauss_newton_model(f_info.jac.as_matrix(), f_info.residual, noise, floor)


def _unit_model(p: int, dtype) -> GaussNewtonModel:
    inf = jnp.asarray(jnp.inf, dtype)
    zeros = jnp.zeros(p, dtype)
    return GaussNewtonModel(inf, zeros, jnp.eye(p, dtype=dtype), zeros, inf)


def _where(pred, a, b):
    return jax.tree_util.tree_map(lambda x, z: jnp.where(pred, x, z), a, b)


class _MarquardtState(eqx.Module):
    grad: Float[Array, " p"]  # g = J^T r at the last accepted point
    hess: Float[Array, "p p"]  # H = J^T J there
    diag: Float[Array, " p"]  # running maximum of the accepted Jacobians' column norms


class MarquardtDescent(optx.AbstractDescent):
    r"""Levenberg–Marquardt's damped step $-(H + \lambda D^2)^{-1}g$ with MINPACK's scaling.

    $D$ is the running maximum of the accepted Jacobians' column norms, so the iteration
    does not depend on the solver's units (optimistix's `DampedNewtonDescent` damps by
    $\lambda I$). The step size the search passes is $1/\lambda$. It keeps $g$ and $H$
    of the accepted point; that point's undamped step and its length in standard
    deviations are the search's (`StatisticalSearch`), which termination reads.
    """

    def init(self, y, f_info_struct) -> _MarquardtState:
        del f_info_struct
        p = y.shape[0]
        return _MarquardtState(jnp.zeros_like(y), jnp.eye(p, dtype=y.dtype), jnp.zeros_like(y))

    def query(self, y, f_info, state: _MarquardtState) -> _MarquardtState:
        jac, residual = f_info.jac.as_matrix(), f_info.residual
        hess = jac.T @ jac
        diag = jnp.maximum(state.diag, jnp.sqrt(jnp.diagonal(hess)))
        return _MarquardtState(jac.T @ residual, hess, diag)

    def step(self, step_size: Scalar, state: _MarquardtState):
        safe = jnp.where(state.diag > 0, state.diag, 1.0)
        damping = 1.0 / step_size
        step = -_equilibrated_solve(state.hess, state.grad, safe, damping)
        return step, optx.RESULTS.successful


class _SearchState(eqx.Module):
    damping: Float[Array, ""]
    accepted: GaussNewtonModel  # the Gauss–Newton model of the last accepted point
    previous_length: Float[Array, ""]  # the accepted point before it: its step length


class StatisticalSearch(optx.AbstractSearch):
    r"""Accept a trial point by loss far from the optimum, by step length near it.

    Far from the optimum the classical ratio of actual to predicted reduction decides
    (against the Gauss–Newton model of the accepted point). Within `linear_sigma`
    standard deviations (the accepted point's Gauss–Newton step length) a trial is also
    accepted when its own Gauss–Newton step is shorter: there the loss is decided by the
    whitened round-off while the step is not (docs/design.md §11). The step size it
    returns is $1/\lambda$ for `MarquardtDescent`.
    """

    initial_damping: float = INITIAL_DAMPING
    linear_sigma: float = LINEAR_SIGMA
    noise: float | None = None
    noise_floor: float = 0.0

    def init(self, y, f_info_struct) -> _SearchState:
        del f_info_struct
        damping = jnp.asarray(self.initial_damping, y.dtype)
        inf = jnp.asarray(jnp.inf, y.dtype)
        return _SearchState(damping, _unit_model(y.shape[0], y.dtype), inf)

    def step(self, first_step: Bool[Array, ""], y, y_eval, f_info, f_eval_info, state):
        del f_info
        trial = _model_of(f_eval_info, self.noise, self.noise_floor)
        jac = f_eval_info.jac.as_matrix()
        finite = jnp.isfinite(trial.loss) & jnp.all(jnp.isfinite(jac)) & jnp.isfinite(trial.length)
        last = state.accepted
        d = y_eval - y
        predicted = 2.0 * (last.grad @ d) + d @ last.hess @ d  # <= 0
        actual = trial.loss - last.loss
        ratio = jnp.where(predicted < 0, actual / jnp.where(predicted < 0, predicted, -1.0), 0.0)
        by_loss = (predicted < 0) & (ratio >= _ACCEPT_RATIO)
        by_length = (last.length < self.linear_sigma) & (trial.length < last.length)
        accept = finite & (first_step | by_loss | by_length)
        good = by_length | (ratio > _GOOD_RATIO)
        damping = jnp.where(
            accept,
            jnp.where(good & ~first_step, state.damping * _RELAX, state.damping),
            state.damping * _TIGHTEN,
        )
        damping = jnp.clip(damping, _MIN_DAMPING, _MAX_DAMPING)
        accepted = _where(accept, trial, last)
        previous = jnp.where(accept, last.length, state.previous_length)
        state = _SearchState(damping, accepted, previous)
        return 1.0 / damping, accept, optx.RESULTS.successful, state


def _quiet(**kw) -> None:
    """The solver's `verbose` hook: prints nothing."""


class StatisticalLevenbergMarquardt(optx.AbstractGaussNewton):
    r"""Levenberg–Marquardt with statistical acceptance and termination.

    `MarquardtDescent` and `StatisticalSearch` in optimistix's Gauss–Newton loop; it
    terminates when the accepted point's Gauss–Newton step is shorter than `atol`
    standard deviations, and `postprocess` takes that undamped step, with the residual
    its linear prediction $r + J\delta$ (exact to second order within `atol`) and the
    Jacobian of the accepted point. A first evaluation that is not finite ends the solve
    (`RESULTS.nonlinear_divergence`).

    **Arguments:**

    - `atol`: the Gauss–Newton step length at which the solve stops, in standard
      deviations (`DEFAULT_ATOL`).
    - `initial_damping`, `linear_sigma`: those of `StatisticalSearch`.
    - `noise`: the residual's standard deviation per entry where it is known (a residual
      already in units of its noise: 1.0); None estimates it as $r^\top r/N$, which a
      problem whose residual can vanish (as many equations as unknowns, or noise-free
      data) never lets fall below `atol`.
    - `noise_floor`: a least standard deviation for the estimated one (the model's own
      round-off in the residual's units), so that noise-free data end too.
    - `contraction`: also stop when the step just taken is estimated to leave the point
      within `atol` of the optimum: with $\rho = \ell_k/\ell_{k-1}$ the contraction of
      the last two accepted points' step lengths, when $\rho/(1-\rho)\,\ell_k <$ `atol`
      (the remaining steps' geometric sum; Hairer and Wanner's stop for simplified
      Newton, *Solving ODEs II* §IV.8; optimistix's `Newton` with
      `cauchy_termination=False`), and $\ell_k$ within `linear_sigma`, where the
      quadratic model holds. For problems whose evaluation costs seconds: it saves the
      evaluation that only confirms the step.
    """

    rtol: float
    atol: float
    norm: Callable[[PyTree], Scalar]
    descent: MarquardtDescent
    search: StatisticalSearch
    verbose: Callable[..., None]
    contraction: bool = eqx.field(static=True)

    def __init__(
        self,
        atol: float = DEFAULT_ATOL,
        initial_damping: float = INITIAL_DAMPING,
        linear_sigma: float = LINEAR_SIGMA,
        noise: float | None = None,
        noise_floor: float = 0.0,
        contraction: bool = False,
    ):
        self.rtol = 0.0
        self.contraction = contraction
        self.atol = atol
        self.norm = optx.max_norm
        self.descent = MarquardtDescent()
        self.search = StatisticalSearch(
            initial_damping=initial_damping,
            linear_sigma=linear_sigma,
            noise=noise,
            noise_floor=noise_floor,
        )
        # One function for every instance: the solver is a static argument of the
        # stepwise programs, and a fresh lambda per instance would recompile them per fit.
        self.verbose = _quiet

    def terminate(self, fn, y, args, options, state, tags):
        del fn, y, args, options, tags
        model = state.search_state.accepted
        accepted = state.num_accepted_steps >= 1
        failed = (state.num_steps >= 1) & ~accepted
        small = model.length < self.atol
        if self.contraction:  # where the quadratic model holds (`linear_sigma`) only
            near = model.length < self.search.linear_sigma
            small = small | (near & (_remaining(state.search_state) < self.atol))
        done = (accepted & small) | failed
        result = optx.RESULTS.where(
            failed, optx.RESULTS.nonlinear_divergence, optx.RESULTS.successful
        )
        return done, result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        del fn, args, options, tags, result
        model = state.search_state.accepted
        jac = state.f_info.jac.as_matrix()
        stats = {
            "residual": state.f_info.residual + jac @ model.step,
            "jacobian": jac,
            "final_step_sigma": model.length,
            "remaining_sigma": _remaining(state.search_state),
            "num_accepted": state.num_accepted_steps,
        }
        return y + model.step, aux, stats


def _remaining(search: _SearchState) -> Float[Array, ""]:
    r"""$\rho/(1-\rho)\,\ell_k$: the estimated distance from the optimum after the step
    from the accepted point (`contraction`); inf before two accepted points or when the
    step lengths do not contract ($\rho \ge 1$)."""
    length, previous = search.accepted.length, search.previous_length
    rate = length / previous  # where not `ok` (inf, 0/0, > 1) its value is not used
    ok = jnp.isfinite(previous) & (rate < 1.0)
    return jnp.where(ok, length * rate / (1.0 - rate), jnp.inf)


class SolveOutput(NamedTuple):
    """What `solve` returns (arrays; batched along a leading axis under `vmap`).

    - `y`: solution in solver coordinates; `theta`: the parameter vector.
    - `successful`: the Gauss–Newton step from the last accepted point was shorter than
      `atol` standard deviations and everything is finite; `num_steps`: residual and
      Jacobian evaluations (accepted or rejected trial points).
    - `residual`, `jacobian`: residual vector and $\\partial r/\\partial\\theta$ at the solution.
    - `final_step_sigma`: length of the final Gauss–Newton step, in standard deviations
      (Mahalanobis).
    - `remaining_sigma`: the estimated distance of `theta` from the optimum, in standard
      deviations, from the contraction of the last two steps (inf when unknown; see
      `StatisticalLevenbergMarquardt`'s `contraction`).
    """

    y: Float[Array, " p"]
    theta: Float[Array, " p"]
    successful: Array
    num_steps: Int[Array, ""]
    residual: Float[Array, " n"]
    jacobian: Float[Array, "n p"]
    final_step_sigma: Float[Array, ""]
    remaining_sigma: Float[Array, ""]


def solve(
    problem: ResidualProblem,
    *,
    max_steps: int = 64,
    atol: float = DEFAULT_ATOL,
    noise: float | None = None,
    noise_floor: float = 0.0,
    adjoint: optx.AbstractAdjoint | None = None,
) -> SolveOutput:
    r"""`StatisticalLevenbergMarquardt` on `problem` from $y = 0$, through `optx.least_squares`.

    jit-compatible and `vmap`-able (a batch runs until its last member stops; members
    that stopped keep their state), and differentiable in the problem's arrays by the
    implicit function theorem (`optx.ImplicitAdjoint`, the default `adjoint`).

    **Arguments:**

    - `problem`: a `ResidualProblem`.
    - `max_steps`: most residual-and-Jacobian evaluations (accepted or rejected trials).
    - `atol`: the Gauss–Newton-step tolerance, in standard deviations.
    - `noise`, `noise_floor`: the residual's known standard deviation per entry, or None;
      a least estimated one (`StatisticalLevenbergMarquardt`).
    - `adjoint`: optimistix's adjoint (default `optx.ImplicitAdjoint()`).

    **Returns:** a `SolveOutput`. Failure is a value (`successful` false), never an
    exception, so a batch of fits runs to the end.
    """
    y0 = jnp.zeros_like(problem.theta0)
    sol = optx.least_squares(
        problem_residual,
        StatisticalLevenbergMarquardt(atol, noise=noise, noise_floor=noise_floor),
        y0,
        args=problem,
        max_steps=max_steps,
        adjoint=optx.ImplicitAdjoint() if adjoint is None else adjoint,
        throw=False,
    )
    return _output(problem, sol.value, sol.result, sol.stats)


def _output(problem: ResidualProblem, sol_value, result, stats) -> SolveOutput:
    r = stats["residual"]
    ok = (result == optx.RESULTS.successful) & jnp.all(jnp.isfinite(r))
    return SolveOutput(
        y=sol_value,
        theta=problem.theta(sol_value),
        successful=ok,
        num_steps=stats["num_steps"],
        residual=r,
        jacobian=stats["jacobian"] / problem.scale,
        final_step_sigma=stats["final_step_sigma"],
        remaining_sigma=stats["remaining_sigma"],
    )


def _fn(y, problem):
    return problem_residual(y, problem), None


@eqx.filter_jit
def _init(solver, y, problem):
    f_struct, aux_struct = jax.eval_shape(lambda: _fn(y, problem))
    state = solver.init(_fn, y, problem, {}, f_struct, aux_struct, frozenset())
    return state


@eqx.filter_jit
def _step(solver, y, problem, state):
    y, state, _ = solver.step(_fn, y, problem, {}, state, frozenset())
    done, result = solver.terminate(_fn, y, problem, {}, state, frozenset())
    return y, state, done, result


@eqx.filter_jit
def _finish(solver, y, problem, state, result, num_steps):
    y, _, stats = solver.postprocess(_fn, y, None, problem, {}, state, frozenset(), result)
    return _output(problem, y, result, {**stats, "num_steps": num_steps})


def solve_stepwise(
    problem: ResidualProblem,
    *,
    max_steps: int = 64,
    atol: float = DEFAULT_ATOL,
    noise: float | None = None,
    contraction: bool = False,
    on_step: Callable[[int], None] | None = None,
) -> SolveOutput:
    """`solve`, stepped from Python: one jitted solver step (one evaluation) at a time.

    The same `StatisticalLevenbergMarquardt` and the same iterates; for problems whose
    evaluation takes seconds (the closed loop), so that a progress bar moves
    (`on_step(n)` after the n-th evaluation) and an interrupt lands between steps. Not
    `vmap`-able or differentiable (use `solve`). Every step reuses one compiled program.
    `contraction`: `StatisticalLevenbergMarquardt`'s.
    """
    solver = StatisticalLevenbergMarquardt(atol, noise=noise, contraction=contraction)
    y = jnp.zeros_like(problem.theta0)
    state = _init(solver, y, problem)
    result = optx.RESULTS.nonlinear_max_steps_reached
    n = 0
    while n < max_steps:
        y, state, done, step_result = _step(solver, y, problem, state)
        n += 1
        if on_step is not None:
            on_step(n)
        if bool(done):
            result = step_result
            break
    return _finish(solver, y, problem, state, result, np.asarray(n))  # an array: traced
