r"""Closed-loop telemetry on disk: `gyrojax-telemetry/1` (DESIGN Sec. 4, 5).

`STEM.csv` holds the decimated channels of `gyrojax.loop.TELEMETRY_CHANNELS` (header row,
SI units, one row per output sample) and `STEM.json` the whole configuration that
produced them, so that `config_from_telemetry_sidecar` rebuilds the exact run:

```json
{
  "format": "gyrojax-telemetry/1",
  "controller": {"sample_rate_hz": 200000.0, "control_decimation": 20,
                 "demod_lpf": {"kind": "butterworth", "order": 4, "cutoff_hz": 20.0},
                 "reference_lpf": {"kind": "butterworth", "order": 6, "cutoff_hz": 7.0},
                 "adc_bits": 16, "compensation": true, "f_center_hz": 3436.88, ...},
  "electronics": {...}, "resonator": {...}, "environment": {...}, "thermal": {...},
  "noise": {"enabled": true, ...},
  "simulation": {"duration_s": 60.0, "seed": 0, "scenario": "paper", ...},
  "output": {"decimation": 200, "rate_hz": 1000.0},
  "columns": ["time_s", ...], "units": {...},
  "truth": {"f_hz": ..., "Q": ..., "loop_delay_s": ..., "phase_delay_deg": ...,
            "reference_offset_hz": 80.0, "gain": ..., "compensator_fixed_point_deg": ...}
}
```

`truth` follows the sweep sidecar's conventions for the drive mode (`f_hz` = $f_x$,
`Q` = $Q_x$, `gain` = ADC gain × DAC gain, `phase_delay_deg` = $\varphi_e(f_x)$ of DESIGN
Sec. 3 including the carrier trim), plus the compensator's predicted fixed point
$\varphi_e(f_r)+\varepsilon$ at $f_d = f_x$ (`gyrojax.analytic`), at the temperature of
$t = 0$. Malformed input raises `gyrojax.io.RecordingError` naming file and key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import _x64  # noqa: F401
from .analytic import compensator_fixed_point_deg, compensator_residual_phase_deg
from .io import (
    RecordingError,
    atomic_write_files,
    csv_path_of,
    format_csv,
    format_json,
    read_csv_columns,
    read_sidecar,
)
from .loop import (
    TELEMETRY_CHANNELS,
    TELEMETRY_UNITS,
    Controller,
    Electronics,
    Environment,
    LoopConfig,
    LoopParams,
    NoiseParams,
    Telemetry,
    Thermal,
    effective_loop_delay_s,
    effective_resonator,
)
from .params import Resonator, phase_delay_deg

TELEMETRY_FORMAT = "gyrojax-telemetry/1"
REQUIRED_COLUMNS = ("time_s", "drive_freq_hz", "comp_phase_deg", "drive_amplitude")
REQUIRED_COLUMNS += ("rate_out", "quad_out")

_SCALAR_MODULES = {
    "resonator": Resonator,
    "electronics": Electronics,
    "thermal": Thermal,
}
_TABLES = ("rate_times_s", "rate_dps", "temperature_times_s", "temperature_c")


def _module_dict(module) -> dict:
    return {k: float(getattr(module, k)) for k in module.__dataclass_fields__}


def truth_block(params: LoopParams, config: LoopConfig) -> dict:
    """The sidecar `truth`: the drive mode as a sweep sidecar states it, plus the compensator."""
    fs = config.sample_rate_hz
    t0 = float(np.asarray(params.environment.temperature_c)[0])
    res = effective_resonator(params, t0)
    tau = float(effective_loop_delay_s(params, config, t0, 0.0))
    f, Q = float(res.fx_hz), float(res.Qx)
    el, ctl = params.electronics, params.controller
    offset = float(ctl.reference_offset_hz)
    trim = float(el.carrier_phase_deg)
    return {
        "f_hz": f,
        "Q": Q,
        "loop_delay_s": tau,
        "phase_delay_deg": float(phase_delay_deg(f, tau, fs)) + trim,
        "reference_offset_hz": offset,
        "gain": float(el.adc_gain_x) * float(el.dac_gain_x),
        "fy_hz": float(res.fy_hz),
        "Qy": float(res.Qy),
        "kxy": float(res.kxy),
        "kyx": float(res.kyx),
        "dxy": float(res.dxy),
        "dyx": float(res.dyx),
        "compensator_fixed_point_deg": float(compensator_fixed_point_deg(f, offset, f, Q, tau, fs))
        + trim,
        "compensator_residual_deg": float(compensator_residual_phase_deg(f, offset, f, Q)),
    }


def telemetry_sidecar(
    params: LoopParams,
    config: LoopConfig,
    *,
    seed: int,
    scenario: str | None = None,
    generator: str = "gyrojax.loop",
) -> dict:
    """The `gyrojax-telemetry/1` sidecar of a run (everything needed to repeat it)."""
    ctl = _module_dict(params.controller)
    controller = {
        "sample_rate_hz": config.sample_rate_hz,
        "control_decimation": config.control_decimation,
        "demod_lpf": {
            "kind": "butterworth",
            "order": config.demod_lpf_order,
            "cutoff_hz": config.demod_lpf_cutoff_hz,
        },
        "reference_lpf": {
            "kind": "butterworth",
            "order": config.reference_lpf_order,
            "cutoff_hz": config.reference_lpf_cutoff_hz,
        },
        "adc_bits": config.adc_bits,
        "compensation": config.compensation,
        **ctl,
    }
    env = params.environment
    noise = {"enabled": config.noise, **_module_dict(params.noise)}
    return {
        "format": TELEMETRY_FORMAT,
        "controller": controller,
        "electronics": _module_dict(params.electronics),
        "resonator": _module_dict(params.resonator),
        "environment": {k: [float(v) for v in np.asarray(getattr(env, k))] for k in _TABLES},
        "thermal": _module_dict(params.thermal),
        "noise": noise,
        "simulation": {
            "generator": generator,
            "scenario": scenario,
            "seed": int(seed),
            "duration_s": config.duration_s,
            "time_varying_plant": config.time_varying_plant,
            "plant_update_rows": config.plant_update_rows,
            "rate_interpolation": config.rate_interpolation,
            "max_loop_delay_s": config.max_loop_delay_s,
        },
        "output": {"decimation": config.decimation, "rate_hz": config.output_rate_hz},
        "columns": list(TELEMETRY_CHANNELS),
        "units": dict(TELEMETRY_UNITS),
        "truth": truth_block(params, config),
    }


# --- validation -------------------------------------------------------------------


def _section(meta, key, file) -> dict:
    v = meta.get(key)
    if not isinstance(v, dict):
        raise RecordingError(f"{file}: missing key '{key}' (expected an object)")
    return v


def _number(d, key, where, file, *, positive=False, integer=False):
    if key not in d:
        raise RecordingError(f"{file}: missing key '{where}.{key}'")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise RecordingError(f"{file}: key '{where}.{key}' must be a finite number, got {v!r}")
    if integer and v != int(v):
        raise RecordingError(f"{file}: key '{where}.{key}' must be an integer, got {v!r}")
    if positive and not v > 0:
        raise RecordingError(f"{file}: key '{where}.{key}' must be > 0, got {v!r}")
    return int(v) if integer else float(v)


def _flag(d, key, where, file) -> bool:
    v = d.get(key)
    if not isinstance(v, bool):
        raise RecordingError(f"{file}: key '{where}.{key}' must be true or false, got {v!r}")
    return v


def _lpf(ctl, key, file) -> tuple[int, float]:
    d = ctl.get(key)
    if not isinstance(d, dict):
        raise RecordingError(f"{file}: missing key 'controller.{key}' (expected an object)")
    if d.get("kind", "butterworth") != "butterworth":
        raise RecordingError(
            f"{file}: key 'controller.{key}.kind' is {d.get('kind')!r}, expected 'butterworth'"
        )
    where = f"controller.{key}"
    order = _number(d, "order", where, file, positive=True, integer=True)
    return order, _number(d, "cutoff_hz", where, file, positive=True)


def _module(cls, d, where, file):
    return cls(**{k: _number(d, k, where, file) for k in cls.__dataclass_fields__})


def config_from_telemetry_sidecar(meta: dict, file="<sidecar>") -> tuple[LoopConfig, LoopParams]:
    """Rebuild the static `LoopConfig` and the `LoopParams` a telemetry sidecar records.

    The result reruns the recorded simulation (`run_closed_loop(params, config,
    PRNGKey(meta["simulation"]["seed"]))`) bit for bit; for a posterior-predictive
    check replace the device with `gyrojax.loop.with_drive_mode`.

    **Arguments:**

    - `meta`: the parsed sidecar (`gyrojax.io.read_sidecar`).
    - `file`: the sidecar's name, for error messages.

    **Returns:** `(config, params)`; raises `RecordingError` on a malformed sidecar.
    """
    if not isinstance(meta, dict):
        raise RecordingError(f"{file}: sidecar must be a JSON object")
    fmt = meta.get("format")
    if fmt != TELEMETRY_FORMAT:
        raise RecordingError(f"{file}: key 'format' is {fmt!r}, expected '{TELEMETRY_FORMAT}'")
    ctl = _section(meta, "controller", file)
    sim = _section(meta, "simulation", file)
    out = _section(meta, "output", file)
    noise = _section(meta, "noise", file)
    env = _section(meta, "environment", file)
    demod = _lpf(ctl, "demod_lpf", file)
    ref = _lpf(ctl, "reference_lpf", file)
    adc_bits = ctl.get("adc_bits")
    if adc_bits is not None:
        adc_bits = _number(ctl, "adc_bits", "controller", file, integer=True)
    interp = sim.get("rate_interpolation", "hold")
    try:
        config = LoopConfig(
            sample_rate_hz=_number(ctl, "sample_rate_hz", "controller", file, positive=True),
            duration_s=_number(sim, "duration_s", "simulation", file, positive=True),
            decimation=_number(out, "decimation", "output", file, positive=True, integer=True),
            control_decimation=_number(
                ctl, "control_decimation", "controller", file, positive=True, integer=True
            ),
            demod_lpf_order=demod[0],
            demod_lpf_cutoff_hz=demod[1],
            reference_lpf_order=ref[0],
            reference_lpf_cutoff_hz=ref[1],
            adc_bits=adc_bits,
            noise=_flag(noise, "enabled", "noise", file),
            compensation=_flag(ctl, "compensation", "controller", file),
            time_varying_plant=_flag(sim, "time_varying_plant", "simulation", file),
            plant_update_rows=_number(
                sim, "plant_update_rows", "simulation", file, positive=True, integer=True
            ),
            rate_interpolation=interp,
            max_loop_delay_s=_number(sim, "max_loop_delay_s", "simulation", file),
        )
    except ValueError as e:
        raise RecordingError(f"{file}: {e}") from None
    tables = {}
    for k in _TABLES:
        v = env.get(k)
        if (
            not isinstance(v, list)
            or not v
            or not all(
                isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                for x in v
            )
        ):
            raise RecordingError(
                f"{file}: key 'environment.{k}' must be a non-empty list of finite numbers"
            )
        tables[k] = np.asarray(v, dtype=np.float64)
    for t, vals in (("rate_times_s", "rate_dps"), ("temperature_times_s", "temperature_c")):
        if tables[t].shape != tables[vals].shape:
            raise RecordingError(
                f"{file}: keys 'environment.{t}' and 'environment.{vals}' differ in length"
            )
        if np.any(np.diff(tables[t]) <= 0):
            raise RecordingError(f"{file}: key 'environment.{t}' must increase strictly")
    params = LoopParams(
        resonator=_module(Resonator, _section(meta, "resonator", file), "resonator", file),
        electronics=_module(Electronics, _section(meta, "electronics", file), "electronics", file),
        controller=_module(Controller, ctl, "controller", file),
        environment=Environment(**tables),
        thermal=_module(Thermal, _section(meta, "thermal", file), "thermal", file),
        noise=_module(NoiseParams, noise, "noise", file),
    )
    return config, params


# --- files ------------------------------------------------------------------------


@dataclass
class TelemetryRecording:
    """A telemetry recording in memory: CSV columns, sidecar, and what it rebuilds."""

    columns: dict
    sidecar: dict
    config: LoopConfig
    params: LoopParams
    path: Path | None = None
    seed: int = field(default=0)

    def __getitem__(self, name):
        return self.columns[name]


def _stem_files(stem) -> tuple[Path, Path]:
    stem = Path(stem)
    if stem.suffix in (".csv", ".json"):
        stem = stem.with_suffix("")
    return stem.with_name(stem.name + ".csv"), stem.with_name(stem.name + ".json")


def write_telemetry(
    stem,
    telemetry: Telemetry,
    params: LoopParams,
    config: LoopConfig,
    *,
    seed: int,
    scenario: str | None = None,
    generator: str = "gyrojax.loop",
) -> tuple[Path, Path]:
    """Write `STEM.csv` and `STEM.json` together (atomically, `gyrojax.io`).

    **Returns:** `(csv_path, json_path)`.
    """
    csv_file, json_file = _stem_files(stem)
    columns = {name: np.asarray(getattr(telemetry, name)) for name in TELEMETRY_CHANNELS}
    for name, values in columns.items():
        if values.shape != (config.n_rows,):
            raise ValueError(
                f"write_telemetry({csv_file}): column '{name}' has shape {values.shape}, "
                f"expected ({config.n_rows},)"
            )
    meta = telemetry_sidecar(params, config, seed=seed, scenario=scenario, generator=generator)
    atomic_write_files({csv_file: format_csv(columns), json_file: format_json(meta)})
    return csv_file, json_file


def read_telemetry(path) -> TelemetryRecording:
    """Read and validate a `gyrojax-telemetry/1` recording (`STEM`, `.csv` or `.json`)."""
    csv_file = csv_path_of(path)
    meta, side = read_sidecar(csv_file)
    config, params = config_from_telemetry_sidecar(meta, side)
    cols = read_csv_columns(csv_file, REQUIRED_COLUMNS)
    n = len(cols["time_s"])
    if n != config.n_rows:
        raise RecordingError(
            f"{csv_file}: {n} data rows, but the sidecar's duration and decimation give "
            f"{config.n_rows}"
        )
    expected = config.time_s
    off = np.nonzero(np.abs(cols["time_s"] - expected) > 0.25 * config.sample_period_s)[0]
    if off.size:
        i = int(off[0])
        raise RecordingError(
            f"{csv_file}: row {i + 2}, column 'time_s': {cols['time_s'][i]!r} does not match "
            f"the sidecar's timing (expected {expected[i]!r})"
        )
    seed = meta["simulation"].get("seed", 0)
    return TelemetryRecording(cols, meta, config, params, csv_file, int(seed or 0))
