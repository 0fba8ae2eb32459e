r"""Fitting a lab frequency-response table: $f$, $Q$, gain, delay slope and reference phase.

The model is `fitting.table.model.response_model`, the start `fitting.table.start`, the
result `fitting.table.result.ResponseFit`. A table identifies $f_0$, $Q$, $g$, the delay's
slope and a reference phase, not a sweep's absolute $\varphi_e$; a delay not identified
across a narrow band is held at 0 with a note. The fit is `fitting.solver.solve` on the
real and imaginary residuals, iid or robust (Huber, `soft_l1`, with Huber's sandwich
covariance); outliers are reported by file row, drift by lag-1 correlations. Several
modes: as many as `fitting.table.modes.choose_modes` finds, or `modes=N`.

Public names: `fit_response_table`, `circle_sense`, `HUBER_C`, `LOSSES`, `GROSS_FACTOR`,
`IDENTIFICATION_LIMITS`, `OUTLIER_SIGMA`, `MAX_MODES`, `MODES_ALPHA`, `MODES_CRITERION`.

docs/design.md §5 ("Lab tables": fit and errors, quality, several modes).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from gyrojax.errors import (
    ConfigError,
    NotIdentified,
    RecordingError,
    ResonanceNotInSweep,
)
from gyrojax.table_io import ResponseTable

from ..covariance import normal_inverse, robust_sigma
from ..parameters import wrap_degrees
from .model import response_model as response_model
from .modes import MAX_MODES as MAX_MODES
from .modes import MODES_ALPHA as MODES_ALPHA
from .modes import MODES_CRITERION as MODES_CRITERION
from .modes import choose_modes
from .problem import _Problem, _psi, _solve
from .quality import _clip, _drift_notes, _lag1, _level_notes, _local_departure, _local_scale
from .result import FORMATS
from .result import HUBER_C as HUBER_C
from .result import IDENTIFIES as IDENTIFIES
from .result import MODEL_NAME as MODEL_NAME
from .result import OUTLIER_SIGMA as OUTLIER_SIGMA
from .result import PARAMETER_UNITS as PARAMETER_UNITS
from .result import ResponseFit as ResponseFit
from .start import Layout, ModeCandidate, Start, starting_point

__all__ = [
    "GROSS_FACTOR",
    "HUBER_C",
    "IDENTIFICATION_LIMITS",
    "IDENTIFIES",
    "LOSSES",
    "MODEL_NAME",
    "OUTLIER_SIGMA",
    "PARAMETER_UNITS",
    "ResponseFit",
    "fit_response_table",
    "response_model",
]

LOSSES = ("huber", "soft_l1")
GROSS_FACTOR = 100.0
"""A row with $|z|$ above this many times the resonance's peak is no measurement of it: the
least-squares fit refuses the table (`RecordingError`), the robust fit leaves the row
out (its square would swamp the cost's precision)."""
PRECISION_FLOOR = 1e-12
"""The smallest noise scale, relative to the peak, taken as noise (below it the residual
is rounding: a table computed from the model)."""
ROBUST_PASSES = 6
"""At most this many robust solves, re-estimating the scale between them."""
IDENTIFICATION_LIMITS = {
    "f_hz": "the linewidth f/Q",
    "Q": "Q/2",
    "gain": "gain/2",
    "delay_slope_s": "1/(4 f): the delay's phase at the resonance known to worse than ±90°",
    "reference_phase_deg": "90°",
}
"""A converged fit is refused with `NotIdentified` when a std exceeds these (or is not
finite): beyond them the linearisation the std comes from means nothing."""


# --- the fit ----------------------------------------------------------------------


def fit_response_table(
    table: ResponseTable,
    *,
    fit_background: bool = True,
    fit_delay: bool | None = None,
    robust: bool = False,
    loss: str = "huber",
    reference_freq_hz: float | None = None,
    max_evaluations: int = 2000,
    conjugate: bool | None = None,
    modes: int | None = None,
) -> ResponseFit:
    """Fit the steady-state resonator model to a frequency-response table.

    **Arguments:**

    - `table`: the `ResponseTable` (any row order; frequencies may repeat).
    - `fit_background`: fit the complex feedthrough $b$ (default) or hold it at 0.
    - `fit_delay`: `True` fits the delay slope $\\tau$ (`NotIdentified` if the band cannot
      resolve it), `False` holds it at 0, `None` (default) fits it and, when the band
      cannot resolve it, holds it at 0 and says so in the notes. Across a band a few
      linewidths wide a delay is degenerate with the background to first order
      ($-i\\alpha\\delta L = \\tfrac{\\alpha f_0}{2Q}(L - 1)$ for a Lorentzian $L$ and phase
      slope $\\alpha$), so most resonance tables cannot; holding it at 0 then changes the
      other parameters by a fraction $\\pi\\tau f_0/Q$ of the peak, far below the noise.
    - `robust`: down-weight outliers with a robust loss (module docstring).
    - `loss`: the robust loss, `"huber"` (default) or `"soft_l1"`; used when `robust`.
    - `reference_freq_hz`: $f_\\mathrm{ref}$ of the reference phase; default the table
      frequency with the largest response.
    - `max_evaluations`: the solver's budget of model evaluations (per pass).
    - `conjugate`: `True` fits the complex conjugate of the table (an instrument whose
      phase convention is $e^{+i\\omega t}$), `False` the table as it is, `None`
      (default) decides from the sense in which the response circles with frequency
      (module docstring) and says so in a note when it conjugates.
    - `modes`: fit this many resonances (each its own f, Q, gain and phase under the
      common delay and background), or `None` (default): as many as the residual holds,
      up to `MAX_MODES`, by `MODES_CRITERION` (a mode the test finds but a fit with it
      cannot identify is `NotIdentified`, naming its frequency).

    **Returns:** a `ResponseFit`.

    **Raises:** `RecordingError` (fewer distinct frequencies than parameters),
    `ResonanceNotInSweep`, `FitNotConverged`, `NotIdentified` (module docstring);
    `ConfigError` for a bad argument.
    """
    t0 = time.perf_counter()
    if loss not in LOSSES:
        raise ConfigError(f"loss must be one of {', '.join(LOSSES)}, got {loss!r}")
    if isinstance(max_evaluations, bool) or not isinstance(max_evaluations, int):
        raise ConfigError(f"max_evaluations must be an integer, got {max_evaluations!r}")
    if max_evaluations < 1:
        raise ConfigError(f"max_evaluations must be >= 1, got {max_evaluations}")
    if fit_delay not in (None, True, False):
        raise ConfigError(f"fit_delay must be True, False or None, got {fit_delay!r}")
    if conjugate not in (None, True, False):
        raise ConfigError(f"conjugate must be True, False or None, got {conjugate!r}")
    table = _with_convention(_without_copies(table), conjugate)
    if reference_freq_hz is not None and not (
        isinstance(reference_freq_hz, int | float)
        and math.isfinite(reference_freq_hz)
        and reference_freq_hz >= 0
    ):
        raise ConfigError(
            f"reference_freq_hz must be a finite number >= 0, got {reference_freq_hz!r}"
        )
    if modes is not None and (isinstance(modes, bool) or not isinstance(modes, int) or modes < 1):
        raise ConfigError(f"modes must be an integer >= 1 or None (chosen), got {modes!r}")
    kw = dict(
        fit_background=bool(fit_background),
        robust=bool(robust),
        loss=loss,
        reference_freq_hz=reference_freq_hz,
        max_evaluations=max_evaluations,
    )
    result = _fit_delay_or_not(table, fit_delay, kw)
    result = choose_modes(
        table,
        result,
        lambda previous, candidate: _fit_delay_or_not(
            table, fit_delay, {**kw, "previous": previous, "candidate": candidate}
        ),
        modes=modes,
        robust=robust,
    )
    return replace(result, wall_s=time.perf_counter() - t0)


def _fit_delay_or_not(table: ResponseTable, fit_delay, kw) -> ResponseFit:
    """`_fit_once` with the delay fitted, held, or (None) fitted where the band resolves it."""
    if fit_delay is not None:
        return _fit_once(table, fit_delay=fit_delay, **kw)
    previous = kw.get("previous")
    if previous is not None and "delay_slope_s" in previous.fixed:
        # The delay was held for fewer modes: one more mode does not resolve it better.
        return _fit_once(table, fit_delay=False, **kw)
    try:
        return _fit_once(table, fit_delay=True, **kw)
    except (NotIdentified, RecordingError) as e:
        # RecordingError: too few frequencies for the delay's extra parameter.
        result = _fit_once(table, fit_delay=False, **kw)
        if isinstance(e, NotIdentified) and e.parameters == ("delay_slope_s",):
            f_hz = result.value("f_hz")
            why = (
                f"fitted, tau = {e.value:.3g} ± {e.std:.3g} s: its phase at "
                f"the resonance, 360 f tau, is known only to ±{360 * f_hz * e.std:.3g}°"
            )
        else:
            why = "with it fitted: " + str(e).split(": ", 1)[-1]
        return replace(
            result,
            notes=(
                *result.notes,
                f"the delay slope is not identified by this band and is held at 0 "
                f"(reference_phase_deg includes the delay's phase at reference_freq_hz; "
                f"across a few linewidths a delay looks like a background); {why}",
            ),
        )


def _start_from(previous: ResponseFit, st: Start, cand: ModeCandidate | None, fit_delay):
    """The start of a fit with the modes of `previous` (at its values) and `cand`."""
    v = previous.value
    tau = v("delay_slope_s") if fit_delay else 0.0
    extra = tuple(
        (v(f"f_hz_{k}"), v(f"Q_{k}"), v(f"gain_{k}"), v(f"reference_phase_deg_{k}"))
        for k in range(2, previous.n_modes + 1)
    )
    if cand is not None:
        extra = (*extra, cand.start(tau, previous.reference_freq_hz))
    return replace(
        st,
        f_hz=v("f_hz"),
        Q=v("Q"),
        gain=v("gain"),
        tau_s=tau,
        phase_deg=v("reference_phase_deg"),
        background=complex(v("background_re"), v("background_im")),
        reference_freq_hz=previous.reference_freq_hz,
        extra=extra,
    )


def _without_copies(table: ResponseTable) -> ResponseTable:
    """The table without the rows that repeat an earlier row exactly (frequency and
    response to the last bit), with a note: a copy is no new measurement (a repeated
    measurement has its own noise), and counted again it would shrink every std."""
    f = np.asarray(table.freq_hz, dtype=np.float64)
    z = np.asarray(table.response, dtype=np.complex128)
    _, first = np.unique(np.stack([f, z.real, z.imag], axis=1), axis=0, return_index=True)
    keep = np.zeros(f.size, dtype=bool)
    keep[first] = True
    if keep.all():
        return table
    rows = np.asarray(table.rows)
    copies = rows[~keep]
    shown = ", ".join(str(int(x)) for x in copies[:10]) + (" ..." if copies.size > 10 else "")
    return replace(
        table,
        freq_hz=f[keep],
        response=z[keep],
        rows=rows[keep],
        notes=(
            *table.notes,
            f"{copies.size} of {f.size} rows ({shown}) repeat an earlier row exactly, "
            f"frequency and response: copies (a table given twice?), not repeated "
            f"measurements, which would differ by their noise; each is counted once",
        ),
    )


def circle_sense(freq_hz, response) -> float:
    """The signed area (shoelace) of the response's path in frequency order, closed,
    in units of the largest $|z - \bar z|^2$: negative for this model's convention
    (the circle is traversed clockwise as $f$ rises), positive for $e^{+i\\omega t}$."""
    f = np.asarray(freq_hz, dtype=np.float64)
    z = np.asarray(response, dtype=np.complex128)
    fu, inv = np.unique(f, return_inverse=True)
    zu = np.zeros(fu.size, dtype=np.complex128)
    np.add.at(zu, inv, z)
    zu /= np.bincount(inv)
    zc = zu - np.mean(zu)
    scale = float(np.max(np.abs(zc)) ** 2)
    if not scale > 0:
        return 0.0
    area = 0.5 * float(np.sum((np.conj(zc) * np.roll(zc, -1)).imag))
    return area / scale


def _with_convention(table: ResponseTable, conjugate: bool | None) -> ResponseTable:
    r"""The table in this model's $e^{-i\omega t}$ convention, with a note if conjugated."""
    if conjugate is None:
        conjugate = circle_sense(table.freq_hz, table.response) > 0.0
        why = (
            "the response circles counter-clockwise as the frequency rises (its phase rises "
            "through the resonance): the instrument's phase convention is e^{+i omega t}, "
            "so the fit is of the table's complex conjugate (detected from the circle's sense; "
            "conjugate=False, CLI --no-conjugate, fits the table as it is)"
        )
    else:
        why = (
            "the fit is of the table's complex conjugate, as conjugate=True (CLI --conjugate) says"
        )
    if not conjugate:
        return table
    return replace(
        table,
        response=np.conj(table.response),
        notes=(
            *table.notes,
            why + "; reference_phase_deg and background_im are those of the conjugate",
        ),
    )


def _fit_once(
    table: ResponseTable,
    *,
    fit_background: bool,
    fit_delay: bool,
    robust: bool,
    loss: str,
    reference_freq_hz: float | None,
    max_evaluations: int,
    previous: ResponseFit | None = None,
    candidate: ModeCandidate | None = None,
) -> ResponseFit:
    """One fit with a fixed set of parameters (`fit_response_table`'s arguments); with
    `previous` and `candidate`, one mode more than `previous`, started from its values."""
    name = table.name
    order = np.argsort(table.freq_hz, kind="stable")
    f = np.asarray(table.freq_hz, dtype=np.float64)[order]
    z = np.asarray(table.response, dtype=np.complex128)[order]
    rows = np.asarray(table.rows)[order]
    n_modes = 1 if previous is None else previous.n_modes + (candidate is not None)
    lay = Layout(fit_delay, fit_background, n_modes)
    p = lay.p
    n_distinct = int(np.unique(f).size)
    if n_distinct < p:
        raise RecordingError(
            f"{name}: {n_distinct} distinct frequencies (in {f.size} rows) are fewer than the "
            f"{p} parameters fitted ({', '.join(lay.names)}); a table needs at least {p}, "
            f"and many more across the resonance for useful errors"
        )
    st = starting_point(f, z, rows, name, lay, reference_freq_hz)
    if previous is not None:
        st = _start_from(previous, st, candidate, fit_delay)
    notes = list(table.notes)
    gross = np.abs(z) > GROSS_FACTOR * st.scale
    if np.any(gross):
        k = int(np.flatnonzero(gross)[0])
        cols = table.columns
        where = (
            f"column '{cols['amplitude']}'"
            if "amplitude" in cols
            else f"columns '{cols.get('x', 'x')}', '{cols.get('y', 'y')}'"
        )
        ratio = abs(z[k]) / st.scale
        if not robust:
            raise RecordingError(
                f"{name}: row {rows[k]}, {where}: |z| = {abs(z[k]):.4g} is {ratio:.3g} times "
                f"the resonance's peak response ({st.scale:.4g}): a corrupted value? Remove "
                f"the row, or fit with robust=True (CLI --robust), which leaves such rows out"
                + (f" ({int(gross.sum())} rows are)" if gross.sum() > 1 else "")
            )
        gross_rows = ", ".join(str(int(x)) for x in np.sort(rows[gross])[:10])
        one = int(gross.sum()) == 1
        notes.append(
            f"{'row' if one else 'rows'} {gross_rows} (|z| above {GROSS_FACTOR:g} times the "
            f"resonance's peak response) {'is' if one else 'are'} left out of the fit"
        )
        f_fit, z_fit = f[~gross], z[~gross]
        if np.unique(f_fit).size < p:
            raise RecordingError(
                f"{name}: without the rows left out, {np.unique(f_fit).size} distinct "
                f"frequencies are fewer than the {p} parameters fitted"
            )
    else:
        f_fit, z_fit = f, z
    problem = _Problem(f_fit, z_fit, lay, st)
    theta0 = lay.theta0(st)
    n = 2 * f_fit.size

    if not robust:
        sol = _solve(problem, theta0, "linear", 1.0, max_evaluations, name)
        nfev = int(sol.nfev)
        used_loss = "linear"
    else:
        s = robust_sigma(problem.residual(theta0))
        theta, nfev = theta0, 0
        for _ in range(ROBUST_PASSES):
            scale = max(s, PRECISION_FLOOR)
            sol = _solve(problem, theta, loss, HUBER_C * scale, max_evaluations, name)
            nfev += int(sol.nfev)
            theta = sol.x
            s_new = robust_sigma(sol.fun)
            done = abs(s_new - s) <= 1e-3 * s
            s = s_new
            if done:
                break
        used_loss = loss
    theta = np.asarray(sol.x, dtype=np.float64)
    r = problem.residual(theta)
    J = problem.jacobian(theta)
    inv = normal_inverse(J)
    s_mad = robust_sigma(r)
    s_floor = max(s_mad, PRECISION_FLOOR)
    if not robust:
        sigma = math.sqrt(float(r @ r) / (n - p))
        cov_theta = sigma**2 * inv
        noise = sigma * st.scale
    else:
        u = r / s_floor
        psi, dpsi = _psi(u, loss)
        m = float(np.mean(dpsi))
        if not m > 0:
            raise NotIdentified(
                f"{name}: every residual lies beyond the robust loss's threshold; the robust "
                f"fit has no information (fit without robust=True to see why)"
            )
        k = 1.0 + (p / n) * float(np.var(dpsi)) / m**2
        cov_theta = k**2 * (float(np.sum(psi**2)) / (n - p)) / m**2 * s_floor**2 * inv
        noise = s_floor * st.scale

    from .quality import assess

    clip_at = OUTLIER_SIGMA * max(robust_sigma(r), PRECISION_FLOOR)
    cov_theta, cov_widened, quality, _ = assess(f_fit, J, r, cov_theta, p, clip_at)
    _, cov_unwidened, _ = _reported(theta, cov_theta, lay, st)
    values, cov, names = _reported(theta, cov_widened, lay, st)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.sqrt(np.diag(cov)) / np.sqrt(np.diag(cov_unwidened))
    inflation = {
        nm: float(ratio[i]) if np.isfinite(ratio[i]) else 1.0 for i, nm in enumerate(names)
    }
    quality = replace(
        quality,
        sigma_residual=quality.sigma_residual * st.scale,  # in the table's unit
        sigma_reference=quality.sigma_reference * st.scale,
        std_inflation=max(v for k, v in inflation.items() if _base(k) in ("f_hz", "Q", "gain")),
        std_inflation_by_parameter=inflation,
    )
    get = dict(zip(names, values, strict=True))
    for sfx in ["", *(f"_{k}" for k in range(2, lay.n_modes + 1))]:
        f0, q = get["f_hz" + sfx], get["Q" + sfx]
        lo, hi = f0 - 0.5 * f0 / q, f0 + 0.5 * f0 / q
        if lo < f[0] or hi > f[-1]:
            which = "resonance" if lay.n_modes == 1 else f"mode {sfx[1:] or 1}"
            raise ResonanceNotInSweep(
                f"{name}: the fitted {which} f = {f0:.6f} Hz with half-power points "
                f"{lo:.6f}–{hi:.6f} Hz (Q = {q:.4g}) is not inside the table's band "
                f"{f[0]:.6f}–{f[-1]:.6f} Hz: a table must hold both half-power points"
            )
    span = float(f[-1] - f[0])
    # What the table identifies is its information, not its misfit: the iid covariance.
    _check_identified(name, names, values, cov_unwidened)

    r_all = _Problem(f, z, lay, st).residual(theta) if np.any(gross) else r
    res_sorted = -(r_all[: f.size] + 1j * r_all[f.size :])  # data - model, peak units
    residual = np.empty_like(res_sorted)
    residual[order] = res_sorted
    # An outlier departs from its neighbours' residual, against the scale of such
    # departures nearby: a smooth systematic residual (a bent peak, a background ripple)
    # departs from the model, not from its neighbours.
    local = _local_departure(res_sorted)
    s_local = np.maximum(_local_scale(local), robust_sigma(np.r_[local.real, local.imag]))
    spiky = np.abs(local) > OUTLIER_SIGMA * s_local
    if np.any(spiky):  # again with the spikes out of their neighbours' medians
        spiky = np.abs(_local_departure(res_sorted, spiky)) > OUTLIER_SIGMA * s_local
    outliers = tuple(sorted(int(x) for x in rows[spiky]))
    clip = OUTLIER_SIGMA * s_floor
    fitted = np.empty_like(gross)
    fitted[order] = ~gross
    if s_mad > PRECISION_FLOOR:
        rho_rows = _lag1(_clip(residual[fitted], clip))
        # In frequency order: the quality's, over the means of repeated frequencies.
        rho_freq = quality.lag1_correlation
    else:  # a table without noise: the residual is rounding, its correlation means nothing
        rho_rows = rho_freq = 0.0
    rho_limit = 4.0 / math.sqrt(n)
    monotone = bool(np.all(np.diff(table.freq_hz) >= 0) or np.all(np.diff(table.freq_hz) <= 0))

    if outliers:
        shown = ", ".join(str(x) for x in outliers[:10]) + (" ..." if len(outliers) > 10 else "")
        one = len(outliers) == 1
        which = f"row {shown} lies" if one else f"rows {shown} lie"
        it, they = ("it", "it inflates") if one else ("them", "they inflate")
        if robust:
            notes.append(
                f"{which} more than {OUTLIER_SIGMA:g} robust σ from the model and its "
                f"neighbours; the {loss} loss down-weights {it}"
            )
        else:
            notes.append(
                f"{which} more than {OUTLIER_SIGMA:g} robust σ from the model and its "
                f"neighbours; {they} the "
                f"residual σ and every std: check {it}, or fit with robust=True (CLI --robust)"
            )
    notes += _drift_notes(rho_rows, rho_freq, rho_limit, monotone, quality)
    notes += _level_notes(quality)
    if fit_delay:
        i_tau = names.index("delay_slope_s")
        tau, tau_s = get["delay_slope_s"], math.sqrt(max(cov[i_tau, i_tau], 0.0))
        if abs(tau) < 2.0 * tau_s:
            notes.append(
                f"the delay slope is not resolved by this band: tau = {tau * 1e6:.3g} ± "
                f"{tau_s * 1e6:.3g} µs (a phase change of ±{360 * tau_s * span:.3g}° across "
                f"the {span:.4g} Hz span); fit_delay=False holds it at 0 if it is known to "
                f"be small"
            )

    fixed = {}
    if not fit_delay:
        fixed["delay_slope_s"] = 0.0
    if not fit_background:
        fixed["background_re"] = 0.0
        fixed["background_im"] = 0.0
    diagnostics = {
        "points": int(f.size),
        "points_fitted": int(f_fit.size),
        "distinct_frequencies": int(np.unique(f_fit).size),
        "band_hz": [float(f[0]), float(f[-1])],
        "dof": int(n - p),
        "noise_mad": float(s_mad * st.scale),
        "lag1_correlation_rows": float(rho_rows),
        "lag1_correlation_freq": float(rho_freq),
        "lag1_limit": float(rho_limit),
    }
    start = {
        "f_hz": st.f_hz,
        "Q": st.Q,
        "gain": st.gain,
        "delay_slope_s": st.tau_s,
        "reference_phase_deg": st.phase_deg,
        "background_re": st.background.real,
        "background_im": st.background.imag,
    }
    return ResponseFit(
        names=names,
        values=values,
        covariance=cov,
        fixed=fixed,
        reference_freq_hz=st.reference_freq_hz,
        converged=True,
        iterations=nfev,
        residual_rms=float(np.sqrt(np.mean(r**2))) * st.scale,
        noise=float(noise),
        loss=used_loss,
        outlier_rows=outliers,
        diagnostics=diagnostics,
        start=start,
        input=name,
        quality=quality,
        covariance_unwidened=cov_unwidened,
        columns=dict(table.columns),
        phase_unit=table.phase_unit,
        notes=tuple(notes),
        residual=residual * st.scale,
    )


def _reported(theta, cov_theta, lay: Layout, st: Start):
    """Values, covariance and names of the reported quantities (delta method): the fitted
    parameters, then `bandwidth_hz`, `peak_amplitude` of each mode (`_2`, ... after the first)."""
    p = lay.p
    names = list(lay.names)
    for k in range(1, lay.n_modes + 1):
        sfx = "" if k == 1 else f"_{k}"
        names += [f"bandwidth_hz{sfx}", f"peak_amplitude{sfx}"]
    values = np.zeros(len(names))
    D = np.zeros((len(names), p))
    if lay.fit_delay:
        values[lay.i_tau], D[lay.i_tau, lay.i_tau] = theta[lay.i_tau] * 1e-6, 1e-6
    if lay.fit_background:
        for k in (lay.i_b, lay.i_b + 1):
            values[k], D[k, k] = theta[k] * st.scale, st.scale
    starts = [(st.f_hz, st.Q, st.gain, st.phase_deg), *st.extra]
    at = [(0, 1, 2, lay.i_phi)] + [
        tuple(lay.i_extra + 4 * k + j for j in range(4)) for k in range(lay.n_modes - 1)
    ]
    for k, ((f_s, q_s, g_s, phi_s), (i_f, i_q, i_g, i_p)) in enumerate(
        zip(starts, at, strict=True)
    ):
        f0 = f_s + theta[i_f]
        # Clipped as the model clips them: a trial mode that wandered off stays finite here
        # and is refused by the mode tests, not by an overflow.
        q = q_s * math.exp(min(max(theta[i_q], -50.0), 50.0))
        g = g_s * math.exp(min(max(theta[i_g], -50.0), 50.0))
        w0 = 2.0 * math.pi * f0
        values[i_f], D[i_f, i_f] = f0, 1.0
        values[i_q], D[i_q, i_q] = q, q
        values[i_g], D[i_g, i_g] = g, g
        values[i_p], D[i_p, i_p] = wrap_degrees(phi_s + theta[i_p]), 1.0
        j = p + 2 * k
        bw = f0 / q
        values[j], D[j, i_f], D[j, i_q] = bw, 1.0 / q, -bw
        peak = g * q / w0**2
        values[j + 1] = peak
        D[j + 1, i_f], D[j + 1, i_q], D[j + 1, i_g] = -2.0 * peak / f0, peak, peak
    with np.errstate(invalid="ignore"):
        cov = D @ cov_theta @ D.T
    return values, cov, tuple(names)


def _base(name: str) -> str:
    """`f_hz_2` -> `f_hz`: the quantity a mode's parameter is."""
    head, _, tail = name.rpartition("_")
    return head if tail.isdigit() and head else name


def _check_identified(name, names, values, cov):
    get = dict(zip(names, values, strict=True))
    for i, n in enumerate(names):
        if _base(n) in ("bandwidth_hz", "peak_amplitude"):
            continue
        var = cov[i, i]
        if not (np.isfinite(var) and var >= 0):
            raise NotIdentified(
                f"{name}: {n} is not identified: its variance is {float(var)} (the table does "
                f"not constrain it, or it is degenerate with another parameter)"
            )
    for i, n in enumerate(names):
        s, v = math.sqrt(cov[i, i]), values[i]
        base = _base(n)
        sfx = n[len(base) :]
        limit = {
            "f_hz": get["f_hz" + sfx] / get["Q" + sfx] if base == "f_hz" else None,
            "Q": 0.5 * v,
            "gain": 0.5 * v,
            "delay_slope_s": 90.0 / (360.0 * get["f_hz"]),
            "reference_phase_deg": 90.0,
        }.get(base)
        if limit is not None and s > limit:
            raise NotIdentified(
                f"{name}: {n} = {v:{FORMATS[base]}} ± {s:.3g} is not identified by this table "
                f"(refused when its std exceeds {IDENTIFICATION_LIMITS[base]}); "
                + (
                    "fit_delay=False holds the delay slope at 0 (a band this narrow cannot "
                    "tell a delay from the background)"
                    if n == "delay_slope_s"
                    else "the table needs more points, or less noise, across the half-power band"
                ),
                parameters=(n,),
                relative_std=float(s / abs(v)) if v else None,
                value=float(v),
                std=float(s),
                reason="std",
            )
