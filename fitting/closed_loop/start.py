r"""Where a closed-loop fit starts: settled levels and the P-F relations.

`settled_levels` reads each dwell's settled frequency and drive level, `locked_state`
evaluates the P-F relations of a linear resonator at a level, `pf_start` solves them for
$f_x$, $Q$, $\tau$ and the gain (a grid over $\varphi_e$, then the project's solver),
and `first_lock_row` finds where the drive loops first lock (the acquisition before it
is simulated, not fitted; `at_a_loop_limit`). docs/design.md §15.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from gyrojax.errors import NotIdentified
from gyrojax.params import DriveMode, loop_delay_from_phase, phase_delay_deg

from ..solver import ResidualProblem, solve

DEG = np.pi / 180.0

SETTLED_FRACTION = 0.4
"""The settled level of a dwell is the mean of its last 40 %: after a 30° step the drive
frequency settles to 1e-3 of the step in 1 s and the drive level in 2.2 s (3 s dwells)."""

MIN_DWELL_S = 0.5
"""Dwells shorter than this give no settled level."""

FREQ_SCALE = 1e-8
"""Relative scale of a settled frequency in `pf_start`'s residual: the P-F relation holds
at the pf-sweep's dwell tails to 5e-9 of the frequency."""

DRIVE_SCALE = 3e-4
"""Relative scale of a settled drive level: the AGC is the slowest loop, and 1.8 s into a
3 s dwell after a 30° step its level is still 2e-4 from the relation."""


LOCK_PHASE_DEG = 2.0
"""`first_lock_row`: the drive PLL's phase error is within this (the design studies'
lock criterion, docs/design.md §14) ..."""

LOCK_AMPLITUDE_FRACTION = 0.02
"""... and the amplitude within this fraction of the AGC's setpoint ..."""

LOCK_HOLD_S = 0.25
"""... for this long, with the AGC's drive below its limit and the PLL inside its range:
the loops are in lock and small-signal from there on (0.25 s: a few of the 2 Hz loops'
time constants, so a crossing of the bounds on the way in does not count)."""


def at_a_loop_limit(recording) -> np.ndarray:
    """Per row: the AGC's drive at its limit or the PLL's frequency at its range."""
    ctl = recording.params.controller
    drive = np.asarray(recording["drive_amplitude"], float)
    freq = np.asarray(recording["drive_freq_hz"], float)
    return (drive >= float(ctl.drive_limit)) | (
        np.abs(freq - float(ctl.f_center_hz)) >= float(ctl.pll_range_hz)
    )


def first_lock_row(recording) -> int:
    r"""The first row at which the drive loops hold lock: where the fit's rows begin.

    The acquisition from rest passes through the loops' nonlinear elements: the AGC's
    drive limit and its anti-windup hold, the PLL's range, the lock detector, the
    phase detector's wrap at ±180°. Where those switch moves in steps with the device,
    so the model's rows before lock are not a smooth function of $\theta$ and the loss
    over them has local minima (docs/design.md §15 has the case). Lock, read from the data:
    $|\mathrm{atan2}(D_I, -D_Q) + \varphi_s|$ within `LOCK_PHASE_DEG`, $|D|$ within
    `LOCK_AMPLITUDE_FRACTION` of $A_\mathrm{ref}$, the drive level below the limit and
    the frequency inside the PLL's range, all for `LOCK_HOLD_S`.

    Raises `NotIdentified` if the recording never holds lock that long.
    """
    t = np.asarray(recording["time_s"], float)
    d_i = np.asarray(recording["d_i"], float)
    d_q = np.asarray(recording["d_q"], float)
    ctl = recording.params.controller
    error = np.angle(np.exp(1j * (np.arctan2(d_i, -d_q) + setpoint_column(recording) * DEG)))
    a_ref = float(ctl.amplitude_ref)
    locked = (
        (np.abs(error) <= LOCK_PHASE_DEG * DEG)
        & (np.abs(np.hypot(d_i, d_q) - a_ref) <= LOCK_AMPLITUDE_FRACTION * a_ref)
        & ~at_a_loop_limit(recording)
    )
    # The first run of locked rows that lasts LOCK_HOLD_S.
    edges = np.flatnonzero(np.diff(np.concatenate([[0], locked.astype(np.int8), [0]])))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        if t[b - 1] - t[a] >= LOCK_HOLD_S:
            return int(a)
    raise NotIdentified(
        f"{recording.path}: the drive loops never hold lock for {LOCK_HOLD_S} s (phase "
        f"error within {LOCK_PHASE_DEG} deg, amplitude within "
        f"{100 * LOCK_AMPLITUDE_FRACTION:g} % of the AGC setpoint, drive below its limit)"
    )


@dataclass(frozen=True)
class SettledLevel:
    """The mean of one dwell's tail: where the lock sat and how hard the AGC drove."""

    start_s: float
    stop_s: float
    setpoint_deg: float
    demod_phase_deg: float
    freq_hz: float
    drive_amplitude: float

    @property
    def control_phase_deg(self) -> float:
        r"""$\varphi_s - \varphi_0$: the controller's share of $\psi$."""
        return self.setpoint_deg - self.demod_phase_deg


def settled_levels(recording) -> list[SettledLevel]:
    """The settled levels of a telemetry recording (`gyrojax.telemetry.TelemetryRecording`).

    Dwells run between the breakpoints of the phase-setpoint program and, with the
    compensator on, its switch-on time; each gives the means of its last
    `SETTLED_FRACTION` (at least two rows).
    """
    t = np.asarray(recording["time_s"])
    env, ctl = recording.params.environment, recording.params.controller
    end = float(t[-1])
    cuts = {float(x) for x in np.asarray(env.phase_setpoint_times_s) if 0.0 < x < end}
    if recording.config.compensation and 0.0 < float(ctl.compensation_on_s) < end:
        cuts.add(float(ctl.compensation_on_s))
    edges = [0.0, *sorted(cuts), end + 1e-9]
    setpoint = setpoint_column(recording)
    levels = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        if b - a < MIN_DWELL_S:
            continue
        tail = (t >= b - SETTLED_FRACTION * (b - a)) & (t < b)
        if tail.sum() < 2:
            continue
        levels.append(
            SettledLevel(
                start_s=a,
                stop_s=min(b, end),
                setpoint_deg=float(np.mean(setpoint[tail])),
                demod_phase_deg=float(np.mean(recording["comp_phase_deg"][tail])),
                freq_hz=float(np.mean(recording["drive_freq_hz"][tail])),
                drive_amplitude=float(np.mean(recording["drive_amplitude"][tail])),
            )
        )
    return levels


def setpoint_column(recording) -> np.ndarray:
    """The phase setpoint per row: the CSV column, or the sidecar's program (older files)."""
    if "phase_setpoint_deg" in recording.columns:
        return np.asarray(recording["phase_setpoint_deg"])
    from gyrojax.loop.plant import environment_phase_setpoint_deg

    t = np.asarray(recording["time_s"])
    ts = recording.config.sample_period_s
    row_start = t - (recording.config.decimation - 1) * ts
    return np.asarray(environment_phase_setpoint_deg(recording.params.environment, row_start))


def locked_state(
    fx_hz, Q, tau_s, gain, level: SettledLevel | _Levels, *, fs, trim_deg, amplitude_ref
):
    """Locked frequency and drive level of the P-F relations at a settled level.

    Array-generic: `level` needs only `control_phase_deg`, a number or an array of them
    (then every level at once; jax.numpy, so it is differentiable).

    The lock condition is solved by fixed-point iteration on $\\varphi_e(f)$ (it moves
    by 360° f τ per Hz, ~1e-5 of a degree per mHz, so three passes reach round-off).
    """
    import jax.numpy as jnp

    wx = 2.0 * jnp.pi * fx_hz
    f = fx_hz
    for _ in range(4):
        psi = (phase_delay_deg(f, tau_s, fs) + trim_deg + level.control_phase_deg) * DEG
        # Q(ω² − ωx²)/(ω ωx) = tan ψ, a quadratic in ω: ω² − (ωx tanψ/Q) ω − ωx² = 0.
        b = wx * jnp.tan(psi) / Q
        w = 0.5 * (b + jnp.sqrt(b * b + 4.0 * wx * wx))
        f = w / (2.0 * jnp.pi)
    h = 1.0 / jnp.hypot(wx * wx - w * w, w * wx / Q)
    drive = 2.0 * amplitude_ref / (gain * h * jnp.sinc(f / fs))
    return f, drive


class _Levels(eqx.Module):
    control_phase_deg: Float[Array, " levels"]


class _PFStartProblem(ResidualProblem):
    """The settled levels' P-F relations about a grid start, relative units.

    $\theta = (\\Delta f_x, \\Delta\\log Q, \\Delta\tau/1\\,\\mu s, \\Delta\\log g)$ about `base`;
    the frequency residual in units of `FREQ_SCALE` of each level's frequency, the drive
    level's in `DRIVE_SCALE`.
    """

    theta0: Float[Array, " 4"]
    scale: Float[Array, " 4"]
    base: Float[Array, " 4"]
    level: _Levels
    freq_hz: Float[Array, " levels"]
    drive: Float[Array, " levels"]
    fs: float = eqx.field(static=True)
    trim_deg: float = eqx.field(static=True)
    amplitude_ref: float = eqx.field(static=True)

    def residual_theta(self, x):
        fx, Q, tau, g = self.base
        fm, am = locked_state(
            fx + x[0],
            Q * jnp.exp(x[1]),
            tau + 1e-6 * x[2],
            g * jnp.exp(x[3]),
            self.level,
            fs=self.fs,
            trim_deg=self.trim_deg,
            amplitude_ref=self.amplitude_ref,
        )
        rf = (fm - self.freq_hz) / (FREQ_SCALE * self.freq_hz)
        ra = (am / self.drive - 1.0) / DRIVE_SCALE
        return jnp.stack([rf, ra], axis=1).reshape(-1)


PF_ATOL = 1e-3
"""The P-F start's solve stops at a Gauss–Newton step of 1e-3 of the relations' stated
scatter (`FREQ_SCALE`, `DRIVE_SCALE`; the residual is in those units, so its noise is 1):
cheap, a few levels, and two levels are as many equations as unknowns."""


@eqx.filter_jit
def _solve_pf(problem: _PFStartProblem):
    return solve(problem, max_steps=100, atol=PF_ATOL, noise=1.0)


def pf_start(recording) -> tuple[DriveMode, list[SettledLevel]]:
    """The drive mode that the recording's settled levels imply (the P-F relations).

    Raises `NotIdentified` when fewer than two levels with distinct control phases
    exist: one settled lock gives two equations for four unknowns.
    """
    levels = settled_levels(recording)
    phases = np.array([lv.control_phase_deg for lv in levels])
    if len(levels) < 2 or np.ptp(phases) < 0.5:
        raise NotIdentified(
            f"{recording.path}: a closed-loop fit needs the lock at two or more phases "
            f"(a phase-setpoint program such as the pf-sweep scenario, or the compensator "
            f"moving phi_0); this recording has {len(levels)} settled level(s) spanning "
            f"{np.ptp(phases) if len(levels) else 0.0:.3g} deg"
        )
    cfg, par = recording.config, recording.params
    fs = cfg.sample_rate_hz
    trim = float(par.electronics.carrier_phase_deg)
    a_ref = float(par.controller.amplitude_ref)
    f = np.array([lv.freq_hz for lv in levels])
    a = np.array([lv.drive_amplitude for lv in levels])

    # Grid over φe: f = fx + b tan(φe + ψc) and a cos(φe + ψc) = K f are then linear.
    best = None
    for phi_e in np.arange(-89.0, 89.0, 0.05):
        psi = (phi_e + phases) * DEG
        if np.max(np.abs(psi)) >= 89.0 * DEG:
            continue
        A = np.stack([np.ones_like(psi), np.tan(psi)], axis=1)
        (fx, b), *_ = np.linalg.lstsq(A, f, rcond=None)
        k = np.mean(a * np.cos(psi) / f)
        if b <= 0 or k <= 0:
            continue
        cost = np.sum(((A @ [fx, b]) - f) ** 2) / (FREQ_SCALE * np.mean(f)) ** 2
        cost += np.sum((k * f / np.cos(psi) / a - 1.0) ** 2) / DRIVE_SCALE**2
        if best is None or cost < best[0]:
            best = (cost, phi_e, fx, b, k)
    if best is None:
        raise NotIdentified(f"{recording.path}: the settled levels fit no P-F characteristic")
    _, phi_e, fx, b, k = best
    Q = fx / (2.0 * b)
    tau = float(loop_delay_from_phase(phi_e - trim, fx, fs))
    wx = 2.0 * np.pi * fx
    gain = 2.0 * a_ref * wx * 2.0 * np.pi / (Q * k * np.sinc(fx / fs))

    problem = _PFStartProblem(
        theta0=jnp.zeros(4),
        scale=jnp.ones(4),
        base=jnp.array([fx, Q, tau, gain]),
        level=_Levels(jnp.array(phases)),
        freq_hz=jnp.array(f),
        drive=jnp.array(a),
        fs=fs,
        trim_deg=trim,
        amplitude_ref=a_ref,
    )
    out = jax.device_get(_solve_pf(problem))
    if not bool(out.successful):
        raise NotIdentified(
            f"{recording.path}: the settled levels' P-F relations did not converge from the "
            f"grid start (last Gauss-Newton step {float(out.final_step_sigma):.3g} std)"
        )
    x = np.asarray(out.theta)
    device = DriveMode(
        f_hz=fx + x[0], Q=Q * np.exp(x[1]), loop_delay_s=tau + 1e-6 * x[2], gain=gain * np.exp(x[3])
    )
    return device, levels
