r"""The least-squares machinery shared by every fit: problem, solver, Jacobian, covariance.

A `ResidualProblem` maps the solver's coordinates $y$ to a residual vector through
$\theta = \theta_0 + s\odot y$, where $\theta$ is the O(1) parameter vector of
`fitting.model` and $s$ a per-parameter scale (a multiple of a nominal standard
deviation).

`solve` is a Levenberg–Marquardt written for a residual computed from millions of
controller steps and whitened by a filter of large dynamic range (`fitting.noise`):

- **One forward pass per trial point.** `ResidualProblem.residual_and_jacobian` gives the
  residual and the full (rows × p) Jacobian together (`TimeDomainProblem`: three
  tangents through the chain, primal shared); every trial point, accepted or not, costs
  one such pass and `num_steps` counts them.
- **Marquardt scaling.** The damping is $\lambda D^2$ with $D$ the running maximum of the
  Jacobian's column norms (MINPACK), and the p×p systems are solved equilibrated, so the
  iteration does not depend on the solver units. optimistix's $\lambda I$ did: on the
  stepped 6012.5 Hz recording of the issue (6.5 M steps, 4th-order 10 Hz LPF at 1 kHz
  rows) the units taken from the steady-state Jacobian, whose frequency steps whitening
  amplifies, were ~5e5 times too small, and the trust region needed 18 accepted steps of
  growth before the first useful one.
- **Statistical termination.** Stop when the Gauss–Newton step from the last accepted
  point is shorter than `atol` = 0.1 standard deviations in the Mahalanobis metric,
  $L = \lVert J\delta\rVert/\hat\sigma$ (which bounds every marginal); then one undamped
  Gauss–Newton step, without a loss comparison and without another evaluation.
- **Acceptance that round-off cannot decide.** The whitened residual carries the model's
  round-off amplified by the whitener (up to 1.4e8 at the row Nyquist frequency for that
  LPF) and it is not smooth in $\theta$. Measured on the issue's two recordings, the
  loss $r^\top r$ at points 1e-6 σ apart differs from its quadratic model by 3.3e3 rms
  (6012.5 Hz: $\hat\sigma^2$ = 104, i.e. $\Delta\chi^2 \approx 30$; the whitened
  round-off is 0.16 σ per row) and by 0.43 (4480 Hz chirp: $\Delta\chi^2$ = 0.05),
  while a Gauss–Newton step of length $L$ predicts a decrease of $L^2$ in $\chi^2$. A
  trust region's accept/reject is therefore a coin toss for every step inside ~5 σ
  (6012.5 Hz) or ~0.2 σ (4480 Hz) of the optimum: optimistix's rejected the steps from
  0.24 σ with loss changes of +4e3 to +1.2e4 against a predicted −6, shrank the trust
  region and, on the same recording with ±1e-6 LSB jitter, stopped 4 times in 5 on its
  Cauchy test (steps below 0.1 solver units) without success: `FitNotConverged` at the
  truth whatever `max_steps`. The Gauss–Newton step itself is not jittery ($J^\top r$
  projects the round-off onto smooth columns): pure Gauss–Newton iterates at the optimum
  scatter by 5e-4 σ (6012.5 Hz) and 5e-5 σ (4480 Hz). So within `LINEAR_SIGMA` = 10 σ a
  trial point is also accepted when its own Gauss–Newton step is shorter than the
  accepted point's: there $\chi^2 - \chi^2_\min = L^2$ to relative accuracy ~$L/\ell$,
  $\ell$ the scale of the model's curvature in standard deviations, which is > 100
  wherever $Q$ is identified to 1 % (the check `fit_sweep` applies). Far from the
  optimum, where predicted decreases dwarf the jitter, the classical ratio test decides.
  On those recordings the solver now takes 3 evaluations (optimistix: 25, or a failure),
  the same recording with ±1e-6 LSB jitter always converges, and the answers move by
  less than 3e-3 σ (the exact likelihood's own sensitivity to that jitter; 2e-5 σ with
  the whitener's floor, `fitting.noise`).
- **Final Gauss–Newton step.** From within 0.1 σ, where the model is linear far beyond
  the noise, the undamped step lands at the round-off floor (a test re-evaluates the
  returned point). The Jacobian of the last accepted point gives the covariance;
  `SolveOutput.final_step_sigma` reports the length of that final step.
"""

from __future__ import annotations

import abc
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

__all__ = ["ResidualProblem", "SolveOutput", "covariance_from_jacobian", "solve"]

DEFAULT_ATOL = 0.1
"""Levenberg–Marquardt stops when the Gauss–Newton step from its accepted point is shorter
than this, in standard deviations (Mahalanobis); the final Gauss–Newton step takes the rest."""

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

    def residual_size(self) -> int:
        """Length of the residual vector (static). Traced once by default; subclasses
        that know it say so, and `solve` then traces the residual only inside its loop."""
        return jax.eval_shape(self.residual, jnp.zeros_like(self.theta0)).shape[0]

    def residual_and_jacobian(self, y: Float[Array, " p"]):
        """`(r, ∂r/∂y)` in one forward pass (`jax.jacfwd`, all tangents at once).

        Subclasses may exploit structure (parameters the residual is linear in).
        """
        jac, r = jax.jacfwd(lambda z: (self.residual(z),) * 2, has_aux=True)(y)
        return r, jac


class SolveOutput(NamedTuple):
    """What `solve` returns (arrays; batched along a leading axis under `vmap`).

    - `y`: solution in solver coordinates; `theta`: the parameter vector.
    - `successful`: the Gauss–Newton step from the last accepted point was shorter than
      `atol` standard deviations and everything is finite; `num_steps`: residual and
      Jacobian evaluations (accepted or rejected trial points).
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


class _Local(NamedTuple):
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
    return jnp.linalg.solve(scaled + damping * eye, rhs / diag) / diag


def _safe_diag(hess):
    d = jnp.sqrt(jnp.diagonal(hess))
    return jnp.where(d > 0, d, 1.0)


def _local_model(jac, residual) -> _Local:
    r"""Gauss–Newton step $\delta = -(J^\top J)^{-1}J^\top r$ and its length in std units.

    The length is $\lVert J\delta\rVert/\hat\sigma = \sqrt{g^\top H^{-1}g}/\hat\sigma$,
    $\hat\sigma^2 = r^\top r/N$: the distance to the optimum of the local linear model in
    the metric of the parameters' covariance, which bounds every marginal (and any
    derived quantity) in its standard deviations. Its square is the decrease of
    $\chi^2 = r^\top r/\hat\sigma^2$ the step predicts.
    """
    loss = jnp.sum(residual**2)
    grad = jac.T @ residual
    hess = jac.T @ jac
    step = -_equilibrated_solve(hess, grad, _safe_diag(hess), 0.0)
    sigma2 = loss / residual.size
    length = jnp.sqrt(jnp.maximum(-(grad @ step), 0.0) / sigma2)
    return _Local(loss, grad, hess, step, length)


class _State(NamedTuple):
    y: Float[Array, " p"]  # last accepted point
    residual: Float[Array, " n"]
    jac: Float[Array, "n p"]
    local: _Local
    diag: Float[Array, " p"]  # Marquardt scaling: running max of column norms of J
    damping: Float[Array, ""]
    y_eval: Float[Array, " p"]  # next trial point
    num_steps: Int[Array, ""]
    num_accepted: Int[Array, ""]
    done: Array


def _where(pred, a, b):
    return jax.tree_util.tree_map(lambda x, z: jnp.where(pred, x, z), a, b)


def solve(problem: ResidualProblem, *, max_steps: int = 64, atol: float = DEFAULT_ATOL):
    r"""Levenberg–Marquardt on `problem` from $y = 0$, then one Gauss–Newton step.

    jit-compatible and `vmap`-able (a batch runs until its last member stops; members
    that stopped keep their state).

    **Arguments:**

    - `problem`: a `ResidualProblem`.
    - `max_steps`: most residual-and-Jacobian evaluations (accepted or rejected trials).
    - `atol`: Levenberg–Marquardt's Gauss–Newton-step tolerance, in standard deviations.

    **Returns:** a `SolveOutput`. Failure is a value (`successful` false), never an
    exception, so a batch of fits runs to the end.
    """
    p = problem.theta0.shape[0]
    dtype = problem.theta0.dtype
    y0 = jnp.zeros(p, dtype)
    n = problem.residual_size()
    zero_r = jnp.zeros(n, dtype)
    zero_j = jnp.zeros((n, p), dtype)
    inf = jnp.asarray(jnp.inf, dtype)
    init = _State(
        y=y0,
        residual=zero_r,
        jac=zero_j,
        local=_Local(inf, jnp.zeros(p, dtype), jnp.eye(p, dtype=dtype), jnp.zeros(p, dtype), inf),
        diag=jnp.zeros(p, dtype),
        damping=jnp.asarray(INITIAL_DAMPING, dtype),
        y_eval=y0,
        num_steps=jnp.asarray(0),
        num_accepted=jnp.asarray(0),
        done=jnp.asarray(False),
    )

    def body(s: _State) -> _State:
        r, jac = problem.residual_and_jacobian(s.y_eval)
        trial = _local_model(jac, r)
        finite = jnp.isfinite(trial.loss) & jnp.all(jnp.isfinite(jac)) & jnp.isfinite(trial.length)
        first = s.num_accepted == 0
        # Classical trust-region test against the Gauss–Newton model of the accepted point.
        d = s.y_eval - s.y
        predicted = 2.0 * (s.local.grad @ d) + d @ s.local.hess @ d  # <= 0
        actual = trial.loss - s.local.loss
        ratio = jnp.where(predicted < 0, actual / jnp.where(predicted < 0, predicted, -1.0), 0.0)
        by_loss = (predicted < 0) & (ratio >= _ACCEPT_RATIO)
        # Statistical test: within LINEAR_SIGMA of the optimum, closer in the Mahalanobis
        # metric of the local model (robust to the loss's round-off; module docstring).
        by_length = (s.local.length < LINEAR_SIGMA) & (trial.length < s.local.length)
        accept = finite & (first | by_loss | by_length)
        good = by_length | (ratio > _GOOD_RATIO)
        damping = jnp.where(
            accept, jnp.where(good & ~first, s.damping * _RELAX, s.damping), s.damping * _TIGHTEN
        )
        damping = jnp.clip(damping, _MIN_DAMPING, _MAX_DAMPING)
        y = jnp.where(accept, s.y_eval, s.y)
        residual = jnp.where(accept, r, s.residual)
        jac_acc = jnp.where(accept, jac, s.jac)
        local = _where(accept, trial, s.local)
        diag = jnp.where(accept, jnp.maximum(s.diag, jnp.sqrt(jnp.diagonal(trial.hess))), s.diag)
        num_accepted = s.num_accepted + accept.astype(s.num_accepted.dtype)
        num_steps = s.num_steps + 1
        safe = jnp.where(diag > 0, diag, 1.0)
        y_eval = y - _equilibrated_solve(local.hess, local.grad, safe, damping)
        converged = (num_accepted >= 1) & (local.length < atol)
        done = converged | (num_steps >= max_steps) | (num_accepted == 0)
        new = _State(
            y, residual, jac_acc, local, diag, damping, y_eval, num_steps, num_accepted, done
        )
        return _where(s.done, s, new)

    s = jax.lax.while_loop(lambda s: ~s.done, body, init)
    # The final step is within `atol` standard deviations, where the model is linear to
    # far better than the noise: its residual is the linear prediction r + J·δ (exact to
    # second order in δ) and the Jacobian is the one at the last accepted point.
    step = s.local.step
    length = s.local.length
    y = s.y + step
    r = s.residual + s.jac @ step
    ok = (s.num_accepted >= 1) & (length < atol) & jnp.all(jnp.isfinite(r))
    return SolveOutput(
        y=y,
        theta=problem.theta(y),
        successful=ok,
        num_steps=s.num_steps,
        residual=r,
        jacobian=s.jac / problem.scale,
        final_step_sigma=length,
    )


def covariance_from_jacobian(jacobian, residual, n_params: int | None = None, n_effective=None):
    r"""Gauss–Newton covariance $\hat\sigma^2 (J^\top J)^{-1}$, $\hat\sigma^2 = r^\top r/(N-p)$.

    Exact for a linear Gaussian model whose residuals are independent with a common
    variance, which is what whitening makes of the recording's rows. A rank-deficient
    Jacobian gives an infinite covariance, a non-finite one NaN (the checks refuse both).

    **Arguments:**

    - `jacobian`, `residual`: whitened, at the solution.
    - `n_params`: fitted parameters $p$ (default: the Jacobian's columns).
    - `n_effective`: the expected $r^\top r/\sigma^2$ of pure noise, $N$ (default: the
      number of residual entries). A whitener with a floor
      (`fitting.noise.RowNoiseWhitener.degrees_of_freedom`) has fewer.

    **Returns:** `(covariance, sigma_hat)`.
    """
    J = np.asarray(jacobian, dtype=np.float64)
    r = np.asarray(residual, dtype=np.float64)
    p = J.shape[1] if n_params is None else n_params
    n = r.size if n_effective is None else float(n_effective)
    sigma2 = float(r @ r) / (n - p)
    # Solve through the QR factor rather than inverting J^T J (squares the condition).
    if not (np.all(np.isfinite(J)) and np.isfinite(sigma2)):
        return np.full((J.shape[1], J.shape[1]), np.nan), float("nan")
    _, R = np.linalg.qr(J)
    d = np.abs(np.diag(R))
    if d.min() <= 1e-13 * d.max():  # rank-deficient: some combination is not identified
        return np.full((J.shape[1], J.shape[1]), np.inf), float(np.sqrt(sigma2))
    Rinv = np.linalg.solve(R, np.eye(R.shape[0]))
    return sigma2 * Rinv @ Rinv.T, float(np.sqrt(sigma2))
