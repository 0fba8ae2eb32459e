"""The telemetry schema: `Telemetry`'s fields are the channels, in CSV column order."""

from __future__ import annotations

from typing import NamedTuple

from jaxtyping import Array


class Telemetry(NamedTuple):
    """Decimated telemetry, one entry per output row (docs/design.md §4); see `TELEMETRY_UNITS`.

    Each value is the controller's register at the last step of the row, $k=(n+1)D-1$.
    `temperature_c`, `input_rate_dps`, `true_loop_delay_s` and `true_phase_delay_deg`
    (at the drive frequency) are the simulated truth, not controller estimates.
    """

    time_s: Array
    drive_freq_hz: Array
    comp_phase_deg: Array
    phase_setpoint_deg: Array
    drive_amplitude: Array
    amplitude: Array
    d_i: Array
    d_q: Array
    d_ref: Array
    rate_out: Array
    quad_out: Array
    rate_dps: Array
    temperature_c: Array
    input_rate_dps: Array
    true_loop_delay_s: Array
    true_phase_delay_deg: Array


TELEMETRY_CHANNELS: tuple[str, ...] = Telemetry._fields
"""Telemetry channels (docs/design.md §4), in CSV column order. Units in `TELEMETRY_UNITS`."""

TELEMETRY_UNITS = {
    "time_s": "s",
    "drive_freq_hz": "Hz",
    "comp_phase_deg": "deg",
    "phase_setpoint_deg": "deg",
    "drive_amplitude": "drive DAC code",
    "amplitude": "LSB",
    "d_i": "LSB",
    "d_q": "LSB",
    "d_ref": "LSB",
    "rate_out": "sense DAC code",
    "quad_out": "sense DAC code",
    "rate_dps": "deg/s",
    "temperature_c": "degC",
    "input_rate_dps": "deg/s",
    "true_loop_delay_s": "s",
    "true_phase_delay_deg": "deg",
}
"""Unit of each channel of `Telemetry`."""

if tuple(TELEMETRY_UNITS) != TELEMETRY_CHANNELS:
    raise AssertionError("TELEMETRY_UNITS must list the channels of Telemetry, in order")
