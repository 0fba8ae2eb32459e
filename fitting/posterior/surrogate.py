r"""A fast, exact-to-second-order model of the sweep likelihood for posterior sampling.

About the least-squares solution the whitened residual is expanded to second order,
$r(\hat\theta+\delta) \approx r_0 + J\delta + \tfrac12 H[\delta,\delta]$, with $J$, $H$ from
forward-mode derivatives of the exact chain; its sum of squares is then an exact quartic
in $\delta$, $S = s_0 + 2a^\top\delta + \delta^\top B\delta + C[\delta,\delta,\delta]
+ \tfrac14 D[\delta,\delta,\delta,\delta]$ ($a = J^\top r_0$,
$B = J^\top J + \sum_m r_{0,m}H_m$, $C_{kij} = \sum_m J_{mk}H_{mij}$,
$D_{ijkl} = \sum_m H_{mij}H_{mkl}$), $O(p^4)$ flops per evaluation whatever the recording's
length. `check_surrogate` measures the truncation error against the exact chain.

Public names: `expand_residual`, `Expansion`, `QuadraticSurrogate`, `check_surrogate`,
`SurrogateCheck`. docs/design.md §11 ("The posterior").
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import gyrojax  # noqa: F401  (float64)


class Expansion(NamedTuple):
    """Residual, Jacobian and second derivatives of a residual function at one point."""

    theta_hat: Float[Array, " p"]
    r0: Float[Array, " m"]
    J: Float[Array, "m p"]
    H: Float[Array, "m p p"]

    def predict(self, theta) -> Float[Array, " m"]:
        d = jnp.asarray(theta) - self.theta_hat
        return self.r0 + self.J @ d + 0.5 * jnp.einsum("mij,i,j->m", self.H, d, d)


@eqx.filter_jit
def _value_and_jacobian(residual_fn, theta):
    return residual_fn(theta), jax.jacfwd(residual_fn)(theta)


@eqx.filter_jit
def _jacobian_derivative(residual_fn, theta, v):
    return jax.jvp(jax.jacfwd(residual_fn), (theta,), (v,))[1]


@eqx.filter_jit
def _value(residual_fn, theta):
    return residual_fn(theta)


def expand_residual(residual_fn: Callable[[Array], Array], theta_hat) -> Expansion:
    r"""`Expansion` of `residual_fn` at `theta_hat`, all in forward mode.

    $H$ is built one direction at a time ($\partial J/\partial\theta_i$ by a `jvp` of
    `jacfwd`), so memory is that of one Jacobian evaluation, not of $p^2$ tangents; the
    residual has ~1e4–1e5 entries and the chain millions of steps, so reverse mode is
    never used. Pass a bound method of an equinox Module (e.g.
    `problem.residual_theta`) and the compiled derivatives are reused across problems of
    the same shapes.
    """
    theta_hat = jnp.asarray(theta_hat, dtype=jnp.float64)
    r0, J = _value_and_jacobian(residual_fn, theta_hat)
    eye = jnp.eye(theta_hat.shape[0], dtype=theta_hat.dtype)
    H = jnp.stack([_jacobian_derivative(residual_fn, theta_hat, e) for e in eye], axis=-1)
    H = 0.5 * (H + jnp.swapaxes(H, 1, 2))  # symmetric up to round-off; make it exact
    return Expansion(theta_hat, r0, J, H)


class QuadraticSurrogate(eqx.Module):
    """Sum of squares of a residual vector, exact to second order in the parameters.

    Build with `QuadraticSurrogate.expand(residual_fn, theta_hat)` (or
    `from_expansion`); `sum_squares(theta)` is jittable and vmappable.
    """

    theta_hat: Float[Array, " p"]
    s0: Float[Array, ""]
    a: Float[Array, " p"]
    B: Float[Array, "p p"]
    C: Float[Array, "p p p"]
    D: Float[Array, "p p p p"]
    n_residuals: int = eqx.field(static=True)

    @classmethod
    def from_expansion(cls, e: Expansion) -> QuadraticSurrogate:
        r0, J, H = e.r0, e.J, e.H
        return cls(
            theta_hat=e.theta_hat,
            s0=r0 @ r0,
            a=J.T @ r0,
            B=J.T @ J + jnp.einsum("m,mij->ij", r0, H),
            C=jnp.einsum("mk,mij->kij", J, H),
            D=jnp.einsum("mij,mkl->ijkl", H, H),
            n_residuals=int(r0.shape[0]),
        )

    @classmethod
    def expand(cls, residual_fn: Callable[[Array], Array], theta_hat) -> QuadraticSurrogate:
        """Expand `residual_fn` (theta -> whitened residual vector) about `theta_hat`."""
        return cls.from_expansion(expand_residual(residual_fn, theta_hat))

    def sum_squares(self, theta) -> Float[Array, ""]:
        d = jnp.asarray(theta) - self.theta_hat
        quad = d @ self.B @ d
        cubic = jnp.einsum("kij,k,i,j->", self.C, d, d, d)
        quartic = jnp.einsum("ijkl,i,j,k,l->", self.D, d, d, d, d)
        return self.s0 + 2.0 * (self.a @ d) + quad + cubic + 0.25 * quartic


class SurrogateCheck(NamedTuple):
    """Surrogate vs exact chain at a set of parameter points."""

    max_loglik_error_nats: float
    max_residual_error_sigma: float
    n_points: int


def check_surrogate(
    expansion: Expansion,
    residual_fn: Callable[[Array], Array],
    thetas,
    sigma: float,
) -> SurrogateCheck:
    r"""Compare the second-order model with the exact chain at `thetas` (posterior draws).

    Reports the largest log-likelihood error $|S_\text{sur}-S|/(2\sigma^2)$ in nats and
    the largest error of the predicted residual in units of the noise $\sigma$.
    """
    surrogate = QuadraticSurrogate.from_expansion(expansion)
    worst_nats = 0.0
    worst_sigma = 0.0
    thetas = np.atleast_2d(np.asarray(thetas))
    for th in thetas:
        r = _value(residual_fn, jnp.asarray(th))
        s_exact = float(r @ r)
        s_sur = float(surrogate.sum_squares(th))
        worst_nats = max(worst_nats, abs(s_sur - s_exact) / (2.0 * sigma**2))
        err = float(jnp.max(jnp.abs(expansion.predict(th) - r)))
        worst_sigma = max(worst_sigma, err / sigma)
    return SurrogateCheck(worst_nats, worst_sigma, len(thetas))
