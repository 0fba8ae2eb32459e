r"""Gradient refinement of a setting: forward-mode derivatives through the closed loop.

The objective of one noise-free, unquantised run of the nominal device,
$J = \sqrt{b^2 + b_0^2} + w\,T_p$ ($b$ the bias against the true phase delay, $T_p$ a
settling proxy in seconds), is differentiated with respect to $\Delta f_r$, $a_r$, $T_c$
by one `jax.jvp` per variable through `run_closed_loop` (`jacfwd` cannot pass the loop's
custom `vmap` rule); `refine` takes trust-limited gradient steps accepted only when $J$
falls.

Public names: `compensator_gain`, `RefineProblem`, `refine_problem`, `objective`,
`value`, `value_and_gradient`, `refine`.

docs/design.md §14 ("The refinement objective"), §7 (forward mode).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..calibration import paper_params
from ..loop import TWO_PI, LoopConfig, LoopParams, run_closed_loop
from .batch import setting_design, study_config
from .study import STATIC_AXES, Study


def compensator_gain(params: LoopParams, config: LoopConfig, offset_hz, amplitude, tc_s):
    r"""`comp_ki` of `design_controller` for $\Delta f_r$, $a_r$, $T_c$ (JAX, differentiable).

    $k_i = 1/(T_c\,\tfrac12 g_x x_r)$ with $x_r = k_x a_r\,\mathrm{sinc}(f_r/f_s) /
    |\omega_x^2 - \omega_r^2 + j\omega_x\omega_r/Q_x|$ at the nominal device of `params`.
    """
    r, el = params.resonator, params.electronics
    fs = config.sample_rate_hz
    wx = TWO_PI * r.fx_hz
    fr = r.fx_hz + offset_hz
    wr = TWO_PI * fr
    den = jnp.hypot(wx**2 - wr**2, wx * wr / r.Qx)
    x_ref = el.dac_gain_x * amplitude * jnp.sinc(fr / fs) / den
    return 1.0 / (tc_s * 0.5 * el.adc_gain_x * x_ref)


class RefineProblem(NamedTuple):
    """The refinement objective of one setting: base params, config, windows, θ0."""

    params: LoopParams
    config: LoopConfig
    variables: tuple
    theta0: np.ndarray
    fixed: dict  # the settings not refined: offset, amplitude, Tc
    window: np.ndarray  # bool (rows)
    after: np.ndarray  # bool (rows): t >= switch-on
    row_s: float
    weight: float
    floor: float
    lower: np.ndarray
    upper: np.ndarray


def refine_problem(study: Study, setting: dict) -> RefineProblem:
    """The objective of `setting` (a grid point, `{axis: value}`) under `study`."""
    static = {k: v for k, v in setting.items() if k in STATIC_AXES}
    config = study_config(study, static).with_(noise=False, adc_bits=None)
    design = setting_design(study, setting)
    params = paper_params(config, design=design)
    ctl = params.controller
    current = {
        "reference_offset_hz": float(ctl.reference_offset_hz),
        "reference_amplitude": float(ctl.reference_amplitude),
        "compensator_time_constant_s": float(design.get("compensator_time_constant_s", 2.5)),
    }
    spec = study.refine
    theta0 = np.array([current[v] for v in spec.variables])
    lower, upper = [], []
    out_rate = study.output_rate_hz
    physical = {
        "reference_offset_hz": (5.0, 0.4 * out_rate),
        "reference_amplitude": (1e-3, 1.0 - float(ctl.drive_limit)),
        "compensator_time_constant_s": (1e-3, study.duration_s),
    }
    for v, x0 in zip(spec.variables, theta0, strict=True):
        vals = study.values_of(v) or (x0,)
        lo = max(physical[v][0], 0.5 * min(min(vals), x0))
        hi = min(physical[v][1], 1.5 * max(max(vals), x0))
        lower.append(lo)
        upper.append(hi)
    rows = np.arange(config.n_rows)
    t = config.time_s
    window = rows >= config.n_rows - int(round(study.window_s * study.output_rate_hz))
    after = t >= float(ctl.compensation_on_s)
    return RefineProblem(
        params,
        config,
        spec.variables,
        theta0,
        current,
        window,
        after,
        1.0 / study.output_rate_hz,
        spec.settling_weight_deg_per_s,
        spec.bias_floor_deg,
        np.asarray(lower),
        np.asarray(upper),
    )


def objective(problem: RefineProblem, theta):
    """$J(\\theta)$ and its parts `{bias_deg, settling_proxy_s}` (JAX, differentiable)."""
    values = dict(problem.fixed)
    for i, v in enumerate(problem.variables):
        values[v] = theta[i]
    p = problem.params
    off, amp = values["reference_offset_hz"], values["reference_amplitude"]
    ki = compensator_gain(p, problem.config, off, amp, values["compensator_time_constant_s"])
    p = eqx.tree_at(
        lambda q: (
            q.controller.reference_offset_hz,
            q.controller.reference_amplitude,
            q.controller.comp_ki,
        ),
        p,
        (jnp.asarray(off, float), jnp.asarray(amp, float), ki),
    )
    tel = run_closed_loop(p, problem.config, jax.random.PRNGKey(0))
    w = jnp.asarray(problem.window, float)
    a = jnp.asarray(problem.after, float)
    phi = tel.comp_phase_deg
    bias = jnp.sum(w * (phi - tel.true_phase_delay_deg)) / jnp.sum(w)
    final = jnp.sum(w * phi) / jnp.sum(w)
    start = p.controller.demod_phase_deg
    ise = jnp.sum(a * (phi - final) ** 2) * problem.row_s
    proxy = 2.0 * ise / (start - final) ** 2
    j = jnp.sqrt(bias**2 + problem.floor**2) + problem.weight * proxy
    return j, {"bias_deg": bias, "settling_proxy_s": proxy}


_JVP_CACHE: dict = {}


def _jvp_fn(problem: RefineProblem):
    key = (problem.config, problem.variables, problem.window.tobytes(), problem.after.tobytes())
    if key not in _JVP_CACHE:

        def f(params, fixed, theta, tangent):
            prob = problem._replace(params=params, fixed=fixed)
            return jax.jvp(lambda th: objective(prob, th), (theta,), (tangent,), has_aux=True)

        _JVP_CACHE[key] = jax.jit(f)
    return _JVP_CACHE[key]


def value_and_gradient(problem: RefineProblem, theta) -> tuple[float, np.ndarray, dict]:
    """$J$, $\\partial J/\\partial\\theta$ (one `jax.jvp` per variable) and the parts."""
    fn = _jvp_fn(problem)
    theta = jnp.asarray(theta, float)
    grad = []
    j = parts = None
    for i in range(len(theta)):
        t = jnp.zeros_like(theta).at[i].set(1.0)
        j, dj, parts = fn(problem.params, problem.fixed, theta, t)
        grad.append(float(dj))
    return float(j), np.asarray(grad), {k: float(v) for k, v in parts.items()}


def value(problem: RefineProblem, theta) -> float:
    """$J(\\theta)$ alone (the same compiled function, zero tangent)."""
    fn = _jvp_fn(problem)
    theta = jnp.asarray(theta, float)
    j, _, _ = fn(problem.params, problem.fixed, theta, jnp.zeros_like(theta))
    return float(j)


def refine(problem: RefineProblem, steps: int, trust: float) -> dict:
    """Up to `steps` accepted gradient steps from `problem.theta0` (see the module docstring).

    **Returns:** `{variables, start, end, history}`: start and end each with `theta`
    (by name), `objective`, `gradient`, `bias_deg`, `settling_proxy_s`; `history` every
    evaluation in order.
    """
    theta = problem.theta0.copy()
    j, g, parts = value_and_gradient(problem, theta)
    history = [{"theta": theta.tolist(), "objective": j, "accepted": True, **parts}]
    start = {"theta": theta.copy(), "objective": j, "gradient": g.copy(), **parts}
    radius = trust
    accepted = 0
    tries = 0
    while accepted < steps and tries < 4 * steps:
        tries += 1
        gu = g * theta  # d J / d (relative change)
        if not np.any(np.abs(gu) > 0):
            break
        new = np.clip(
            theta * (1.0 - radius * gu / np.max(np.abs(gu))), problem.lower, problem.upper
        )
        if np.allclose(new, theta, rtol=1e-9, atol=0):
            break
        j_new, g_new, parts_new = value_and_gradient(problem, new)
        ok = bool(np.isfinite(j_new) and j_new < j)
        history.append({"theta": new.tolist(), "objective": j_new, "accepted": ok, **parts_new})
        if ok:
            theta, j, g, parts = new, j_new, g_new, parts_new
            accepted += 1
        else:
            radius *= 0.5
    end = {"theta": theta, "objective": j, "gradient": g, **parts}

    def named(d):
        return {
            "theta": dict(zip(problem.variables, map(float, d["theta"]), strict=True)),
            "objective": float(d["objective"]),
            "gradient": dict(zip(problem.variables, map(float, d["gradient"]), strict=True)),
            "bias_deg": d["bias_deg"],
            "settling_proxy_s": d["settling_proxy_s"],
        }

    return {
        "variables": list(problem.variables),
        "start": named(start),
        "end": named(end),
        "accepted_steps": accepted,
        "history": history,
    }
