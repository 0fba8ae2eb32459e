r"""Gradient refinement of a sweep design's band through the Fisher information.

`stimulus_arrays` rebuilds the drive code and the mixer references of a chirp, a multisine
or a stepped sweep (its level count and dwell fixed) in JAX as functions of its band
$(f_0, f_1)$ (duration fixed: the shapes stay).
`band_std` is the predicted σ of named parameters, $\sigma_n^2 = \sigma^2 G_n
(J^\top J)^{-1} G_n^\top$, differentiable in the band by forward mode through the chain's
own Jacobian; `refine_band` takes projected gradient steps on the worst device's worst
target ratio, the band kept covering every device's resonance and below Nyquist, each step
checked on the whole class (`fitting.plan.design.search`). docs/design.md §17.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from gyrojax.params import DriveMode
from gyrojax.sweep import SweepConfig

from ..parameters import _reported_and_jacobian
from .design import (
    FIT_NAMES,
    Candidate,
    DeviceClass,
    Evaluation,
    JacobianBank,
    Targets,
    check_constraints,
    design_values,
    effective_noise_lsb,
    search,
)

__all__ = ["REFINED_FAMILIES", "RefineResult", "band_std", "refine_band", "stimulus_arrays"]


def _frac(x):
    return x - jnp.floor(x)


def stimulus_arrays(config: SweepConfig, band):
    """`(drive_code, ref_sin, ref_cos)` of `gyrojax.sweep.SweepModel` for `config`'s
    stimulus with its band replaced by `band = (start_hz, stop_hz)` (traceable)."""
    st = config.stimulus
    fs = config.sample_rate_hz
    dec, rows = config.decimation, config.n_rows
    n = rows * dec
    nbuf = config.delay_line_length
    start, stop = band[0], band[1]
    k = np.arange(n + 1)
    u, phase = st.band_drive(k, fs, start, stop)  # ValueError: no continuous band
    drive = jnp.concatenate([jnp.zeros(nbuf), u])  # u_k for k = -nbuf .. n
    arg = 2.0 * jnp.pi * phase[:n] + math.radians(config.demod_phase_deg)
    return drive, jnp.sin(arg).reshape(rows, dec).T, jnp.cos(arg).reshape(rows, dec).T


def _problem(bank: JacobianBank, config: SweepConfig, device: DriveMode):
    return bank.problems(config, [device])[0]


@eqx.filter_jit
def _band_std(problem, config_static, band, names_idx, sigma):
    config = config_static.value
    drive, rs, rc = stimulus_arrays(config, band)
    model = eqx.tree_at(
        lambda m: (m.sweep.drive_code, m.sweep.ref_sin, m.sweep.ref_cos),
        problem.model,
        (drive, rs, rc),
    )
    problem = eqx.tree_at(lambda p: p.model, problem, model)
    _, jac = problem.residual_and_jacobian(jnp.zeros_like(problem.theta0))
    J = jac / problem.scale
    _, G = _reported_and_jacobian(problem.space, problem.theta0, problem.ref, config.sample_rate_hz)
    G = G[jnp.asarray(names_idx)]
    # sigma_n^2 = sigma^2 G_n F^{-1} G_n^T with F = J^T J, through the QR of J.
    # Columns normalised first: the triangle then carries only their correlations.
    norm = jnp.sqrt(jnp.sum(J * J, axis=0))
    R = jnp.linalg.qr(J / norm)[1]
    G = G / norm
    W = jax.scipy.linalg.solve_triangular(R, G.T, trans="T", lower=False)
    return sigma * jnp.sqrt(jnp.sum(W * W, axis=0))


def _canonical_band(config: SweepConfig) -> SweepConfig:
    """`config` with its band set to 1–2 Hz (a stepped sweep's step to keep its levels): the
    band enters `_band_std` as an argument, so every band of one design shares a compile."""
    return dataclasses.replace(config, stimulus=config.stimulus.with_band(1.0, 2.0))


class _Static(eqx.Module):
    value: SweepConfig = eqx.field(static=True)


def band_std(
    bank: JacobianBank,
    config: SweepConfig,
    device: DriveMode,
    noise_lsb: float,
    names=FIT_NAMES,
    band=None,
    *,
    gradient: bool = False,
):
    """Predicted σ of `names` for `config` with its band replaced by `band` (default: its own).

    **Returns:** the σ (numpy, one per name), and with `gradient` their Jacobian with
    respect to `(start_hz, stop_hz)` (forward mode, shape `(len(names), 2)`).
    """
    st = config.stimulus
    band = jnp.asarray([st.start_hz, st.stop_hz] if band is None else band, jnp.float64)
    problem = _problem(bank, config, device)
    space_names = tuple(problem.space.reported_names)
    idx = tuple(space_names.index(n) for n in names)
    sigma = effective_noise_lsb(noise_lsb, config.adc_bits)

    static = _Static(_canonical_band(config))

    def fn(b):
        return _band_std(problem, static, b, idx, sigma)

    if not gradient:
        return np.asarray(fn(band))
    value, jac = _value_and_jacfwd(fn, band)
    return np.asarray(value), np.asarray(jac)


def _value_and_jacfwd(fn, x):
    def pushed(v):
        return jax.jvp(fn, (x,), (v,))

    values, cols = jax.vmap(pushed, out_axes=(None, 1))(jnp.eye(x.shape[0]))
    return values, cols


@dataclasses.dataclass
class RefineResult:
    """The refined evaluation, the steps taken (band, worst ratio), why it stopped, and
    the constraints active at the end (named)."""

    evaluation: Evaluation
    history: list
    stopped: str
    active: list = dataclasses.field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "steps": [{"band_hz": b, "worst_ratio": r} for b, r in self.history],
            "stopped": self.stopped,
            "active_constraints": self.active,
        }


REFINED_FAMILIES = ("chirp", "multisine", "stepped")
"""The families with a continuous band: a stepped sweep's at its fixed level count and
dwell (its step the band over the levels less one)."""


def _with_band(c: Candidate, band) -> Candidate:
    band = [float(band[0]), float(band[1])]
    st = c.config.stimulus.with_band(*band)
    params = {**c.params, **design_values(c.params, st)}
    params["band_hz"] = [round(band[0], 6), round(band[1], 6)]
    return Candidate(c.family, params, dataclasses.replace(c.config, stimulus=st))


def _worst(ev: Evaluation, targets: Targets):
    name = max(targets.std, key=lambda n: ev.worst[n] / targets.std[n])
    return ev.worst[name] / targets.std[name], name, ev.worst_device[name]


def _class_eval(c: Candidate, devices: DeviceClass, bank, cache) -> Evaluation:
    """The candidate's evaluation over the whole class (every target treated as met)."""
    return search([c], devices, Targets({}), bank=bank, cache=cache)[0]


def refine_band(
    ev: Evaluation,
    devices: DeviceClass,
    targets: Targets,
    *,
    bank: JacobianBank | None = None,
    cache: dict | None = None,
    steps: int = 3,
    first_step: float = 0.25,
) -> RefineResult:
    r"""Projected gradient steps on the band of a chirp, multisine or stepped sweep
    (`REFINED_FAMILIES`; module docstring).

    The objective is the worst target ratio $\max_{n,d}\sigma_n(d)/t_n$ over the class;
    each step moves along minus the gradient of the active (device, target) pair, by
    `first_step` times the band's width at most, projected onto the feasible bands
    ($f_0$ at most and $f_1$ at least `DeviceClass.required_band`, $f_1$ below Nyquist),
    and halved until the class's worst ratio falls (at most four halvings), so the result
    is never worse than `ev`.

    **Returns:** the `RefineResult`.
    """
    bank = JacobianBank() if bank is None else bank
    cache = {} if cache is None else cache
    cand = ev.candidate
    if cand.family not in REFINED_FAMILIES:
        return RefineResult(ev, [], f"a {cand.family} design has no continuous band")
    if not ev.checked_class:
        ev = _class_eval(cand, devices, bank, cache)
    lo_req, hi_req = devices.required_band()
    nyquist = 0.5 * cand.config.sample_rate_hz
    best = ev
    ratio, name, label = _worst(best, targets)
    st0 = best.candidate.config.stimulus
    history = [([st0.start_hz, st0.stop_hz], ratio)]
    stopped = f"{steps} steps"
    for _ in range(steps):
        st = best.candidate.config.stimulus
        band = np.array([st.start_hz, st.stop_hz])
        dev = dict(devices.devices())[label]
        _, g = band_std(bank, best.candidate.config, dev, devices.noise_lsb, (name,), gradient=True)
        g = g[0] / targets.std[name]
        if not np.all(np.isfinite(g)) or not np.any(g):
            stopped = "gradient zero or not finite"
            break
        width = band[1] - band[0]
        direction = -g / np.max(np.abs(g))
        alpha = first_step * width
        accepted = False
        for _ in range(5):
            trial = band + alpha * direction
            trial = np.array([min(trial[0], lo_req), min(max(trial[1], hi_req), 0.999 * nyquist)])
            if np.allclose(trial, band, rtol=0, atol=1e-9 * width):
                break
            c = _with_band(best.candidate, trial)
            if check_constraints(c, devices):
                alpha *= 0.5
                continue
            trial_ev = _class_eval(c, devices, bank, cache)
            r, n2, l2 = _worst(trial_ev, targets)
            if r < ratio and not trial_ev.violations:
                best, ratio, name, label = trial_ev, r, n2, l2
                history.append((trial.tolist(), r))
                accepted = True
                break
            alpha *= 0.5
        if not accepted:
            stopped = "no descent along the projected gradient"
            break
    st = best.candidate.config.stimulus
    active = []
    tol = 1e-9 * (st.stop_hz - st.start_hz)
    why = "the resonance inside the band for every device"
    if st.start_hz >= lo_req - tol:
        active.append(f"band start at {lo_req:.7g} Hz: {why}")
    if st.stop_hz <= hi_req + tol:
        active.append(f"band stop at {hi_req:.7g} Hz: {why}")
    if st.stop_hz >= 0.999 * nyquist - tol:
        active.append("band stop at Nyquist")
    return RefineResult(best, history, stopped, active)
