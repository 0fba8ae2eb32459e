"""The table fit's least-squares problem: residuals in units of the peak, their analytic
Jacobian, and the solve (optimistix through `fitting.solver`; robust losses by
iteratively reweighted least squares)."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from gyrojax.errors import FitNotConverged

from ..solver import ResidualProblem, solve
from .result import HUBER_C
from .start import Layout, Start


class _Problem:
    """Residuals (model − data, in units of the peak) and their analytic Jacobian."""

    def __init__(self, f, z, lay: Layout, st: Start):
        self.f, self.z, self.lay, self.st = f, z, lay, st
        self.w = 2.0 * math.pi * f

    def _modes(self, theta):
        """`(w0, q, h, z)` of each mode, `z` its term in units of the peak (with the delay)."""
        lay, st = self.lay, self.st
        tau = theta[lay.i_tau] * 1e-6 if lay.fit_delay else 0.0
        rot = np.exp(-2j * math.pi * (self.f - st.reference_freq_hz) * tau)
        starts = [(st.f_hz, st.Q, st.gain, st.phase_deg), *st.extra]
        at = [(0, 1, 2, lay.i_phi)] + [
            tuple(lay.i_extra + 4 * k + j for j in range(4)) for k in range(len(st.extra))
        ]
        out = []
        for (f_s, q_s, g_s, phi_s), (i_f, i_q, i_g, i_p) in zip(starts, at, strict=True):
            f0 = f_s + theta[i_f]
            q = q_s * math.exp(min(max(theta[i_q], -50.0), 50.0))
            g = g_s * math.exp(min(max(theta[i_g], -50.0), 50.0))
            phi = math.radians(phi_s + theta[i_p])
            w0 = 2.0 * math.pi * f0
            h = 1.0 / ((w0 - self.w) * (w0 + self.w) + 1j * self.w * w0 / q)
            out.append((w0, q, h, g * h * rot * np.exp(-1j * phi) / st.scale))
        return out

    def residual(self, theta) -> np.ndarray:
        lay = self.lay
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            theta = np.asarray(theta, dtype=np.float64)
            d = sum(m[3] for m in self._modes(theta)) - self.z / self.st.scale
            if lay.fit_background:
                d = d + complex(theta[lay.i_b], theta[lay.i_b + 1])
        return np.concatenate([d.real, d.imag])

    def jacobian(self, theta) -> np.ndarray:
        lay = self.lay
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            modes = self._modes(np.asarray(theta, dtype=np.float64))
            w = self.w

            def mode_columns(w0, q, h, zr):
                return [
                    zr * h * (-(2.0 * w0 + 1j * w / q)) * 2.0 * math.pi,  # d/d f0 (Hz)
                    zr * h * (1j * w * w0 / q),  # d/d ln Q
                    zr,  # d/d ln g
                ]

            cols = mode_columns(*modes[0])
            if lay.fit_delay:
                zsum = sum(m[3] for m in modes)
                cols.append(zsum * (-2j * math.pi * (self.f - self.st.reference_freq_hz)) * 1e-6)
            cols.append(modes[0][3] * (-1j * math.pi / 180.0))  # d/d phi (deg)
            if lay.fit_background:
                one = np.ones_like(modes[0][3])
                cols += [one, 1j * one]
            for m in modes[1:]:
                cols += [*mode_columns(*m), m[3] * (-1j * math.pi / 180.0)]
            c = np.stack(cols, axis=-1)
        return np.concatenate([c.real, c.imag], axis=0)


def _solve(problem: _Problem, theta0, loss, f_scale, max_evaluations, name):
    """The one nonlinear solve of a table fit (`_solve_table`), checked."""
    r0 = problem.residual(theta0)
    if not np.all(np.isfinite(r0)):
        raise FitNotConverged(f"{name}: the model is not finite at the starting point")
    sol = _solve_table(problem, theta0, loss, f_scale, max_evaluations)
    if sol.status <= 0 or not np.all(np.isfinite(sol.x)):
        raise FitNotConverged(
            f"{name}: least squares stopped after {sol.nfev} evaluations without meeting "
            f"its tolerance ({sol.message})"
        )
    return sol


class _TableProblem(ResidualProblem):
    r"""`_Problem`'s residual in jax.numpy, each entry weighted by `weights` (IRLS).

    $\theta$ as `Layout` orders it; `start` holds $f_0$, $Q_0$, $g_0$, $\varphi_0$,
    $f_\mathrm{ref}$ and the peak scale of the `Start`.
    """

    theta0: Float[Array, " p"]
    scale: Float[Array, " p"]
    f: Float[Array, " n"]
    z: Float[Array, "2 n"]  # real and imaginary parts, in units of the peak
    weights: Float[Array, " m"]  # 2n: one per residual entry
    start: Float[Array, " 6"]
    i_tau: int | None = eqx.field(static=True)
    i_phi: int = eqx.field(static=True)
    i_b: int | None = eqx.field(static=True)
    extra: Float[Array, "modes 4"]  # f, Q, gain, phase (deg) of each further mode's start
    i_extra: int = eqx.field(static=True)

    @classmethod
    def of(cls, problem: _Problem, theta0, weights=None):
        st, lay = problem.st, problem.lay
        z = problem.z / st.scale
        n = problem.f.size
        return cls(
            theta0=jnp.asarray(theta0, dtype=float),
            scale=jnp.ones(len(theta0)),
            f=jnp.asarray(problem.f, dtype=float),
            z=jnp.stack([jnp.asarray(z.real), jnp.asarray(z.imag)]),
            weights=jnp.ones(2 * n) if weights is None else jnp.asarray(weights),
            start=jnp.array(
                [st.f_hz, st.Q, st.gain, st.phase_deg, st.reference_freq_hz, st.scale], float
            ),
            i_tau=lay.i_tau,
            i_phi=lay.i_phi,
            i_b=lay.i_b,
            extra=jnp.asarray(np.reshape(np.asarray(st.extra, float), (-1, 4))),
            i_extra=lay.i_extra,
        )

    def residual_theta(self, theta):
        f0_s, q_s, g_s, phi_s, f_ref, peak = self.start
        f0 = f0_s + theta[0]
        q = q_s * jnp.exp(jnp.clip(theta[1], -50.0, 50.0))
        g = g_s * jnp.exp(jnp.clip(theta[2], -50.0, 50.0))
        tau = 0.0 if self.i_tau is None else theta[self.i_tau] * 1e-6
        phi = jnp.deg2rad(phi_s + theta[self.i_phi])
        w, w0 = 2.0 * jnp.pi * self.f, 2.0 * jnp.pi * f0
        h = 1.0 / ((w0 - w) * (w0 + w) + 1j * w * w0 / q)
        zr = g * h * jnp.exp(-1j * phi)
        for k in range(self.extra.shape[0]):
            f_k, q_k, g_k, phi_k = self.extra[k]
            t = theta[self.i_extra + 4 * k : self.i_extra + 4 * k + 4]
            w_k = 2.0 * jnp.pi * (f_k + t[0])
            q_k = q_k * jnp.exp(jnp.clip(t[1], -50.0, 50.0))
            g_k = g_k * jnp.exp(jnp.clip(t[2], -50.0, 50.0))
            h_k = 1.0 / ((w_k - w) * (w_k + w) + 1j * w * w_k / q_k)
            zr = zr + g_k * h_k * jnp.exp(-1j * jnp.deg2rad(phi_k + t[3]))
        zr = zr * jnp.exp(-2j * jnp.pi * (self.f - f_ref) * tau) / peak
        if self.i_b is not None:
            zr = zr + theta[self.i_b] + 1j * theta[self.i_b + 1]
        d = jnp.concatenate([zr.real - self.z[0], zr.imag - self.z[1]])
        return self.weights * d


TABLE_NOISE_FLOOR = 1e-12
"""Least noise the table solve reads its step lengths against, in units of the peak
response: above the model's own round-off, so a noise-free table ends too."""

TABLE_ATOL = 1e-3
"""The table solve stops at a Gauss–Newton step of 1e-3 σ (cheap: one evaluation is a
few hundred complex numbers), then takes the final step."""

IRLS_RTOL = 1e-10
"""A robust solve's reweighting ends when no weight moves by more than this."""


@eqx.filter_jit
def _solve_weighted(problem: _TableProblem, max_steps: int):
    return solve(problem, max_steps=max_steps, atol=TABLE_ATOL, noise_floor=TABLE_NOISE_FLOOR)


def _robust_weights(r, loss, f_scale):
    r"""$\sqrt{\rho'(z)}$ at $z = (r/c)^2$: the weights whose least squares has the robust
    loss's stationary point (scipy's `huber`, `soft_l1` applied to each entry)."""
    z = (np.asarray(r) / f_scale) ** 2
    if loss == "huber":
        dr = np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    else:  # soft_l1
        dr = 1.0 / np.sqrt(1.0 + z)
    return np.sqrt(dr)


def _solve_table(problem: _Problem, x0, loss, f_scale, max_evaluations):
    """The nonlinear least-squares solve: `fitting.solver.solve` (optimistix), with a robust
    loss by iteratively reweighted least squares. Returns a namespace with `x`, `fun`
    (the unweighted residual), `nfev`, `status` (> 0: converged), `message`."""
    import types

    weights = None
    x = np.asarray(x0, dtype=np.float64)
    nfev = 0
    for _ in range(1 if loss == "linear" else 100):
        jp = _TableProblem.of(problem, x, weights)
        out = jax.device_get(_solve_weighted(jp, max_evaluations))
        nfev += int(out.num_steps)
        if not bool(out.successful):
            return types.SimpleNamespace(
                x=np.asarray(out.theta),
                fun=None,
                nfev=nfev,
                status=0,
                message=f"no Gauss-Newton step under {TABLE_ATOL:g} std",
            )
        x = np.asarray(out.theta)
        if loss == "linear":
            break
        new = _robust_weights(problem.residual(x), loss, f_scale)
        moved = weights is not None and np.max(np.abs(new - weights)) <= IRLS_RTOL
        weights = new
        if moved:
            break
    return types.SimpleNamespace(
        x=x, fun=problem.residual(x), nfev=nfev, status=1, message="converged"
    )


def _psi(u, loss):
    """$\\psi$ and $\\psi'$ of the robust loss at standardised residuals `u`."""
    c = HUBER_C
    if loss == "huber":
        return np.clip(u, -c, c), (np.abs(u) <= c).astype(np.float64)
    t = 1.0 + (u / c) ** 2  # soft_l1: rho = 2 c^2 (sqrt(1 + (u/c)^2) - 1)
    return u / np.sqrt(t), t**-1.5
