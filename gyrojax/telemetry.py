r"""Closed-loop telemetry on disk: `gyrojax-telemetry/1` (docs/design.md §4, §5).

`STEM.csv` holds the decimated channels of `gyrojax.loop.TELEMETRY_CHANNELS` (header row,
SI units, one row per output sample) and `STEM.json` the whole configuration that
produced them, so that `config_from_telemetry_sidecar` rebuilds the exact run; `truth`
gives the drive mode in the sweep sidecar's conventions and the compensator's predicted
fixed point. Malformed input raises `RecordingError` naming file and key, through the
rules of `gyrojax.validation`.

Public names: `write_telemetry`, `TelemetryWriter` (streamed chunks), `read_telemetry`,
`TelemetryRecording`, `telemetry_sidecar`, `truth_block`,
`config_from_telemetry_sidecar`, `sidecar_seed`, `TELEMETRY_FORMAT`, `REQUIRED_COLUMNS`.

docs/design.md §5 ("Telemetry") lists every key of the sidecar.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import _x64  # noqa: F401
from .analytic import compensator_fixed_point_deg, compensator_residual_phase_deg
from .errors import RecordingError
from .io import (
    atomic_write_files,
    format_csv,
    format_json,
    new_file_mode,
    read_csv_columns,
    write_temp_beside,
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
from .validation import (
    LPF_KIND,
    adc_bits_key,
    check_format,
    config_errors_at,
    csv_path_of,
    first_mistimed_row,
    flag,
    lpf_block,
    number,
    number_list,
    read_sidecar,
    section,
    stem_files,
)

TELEMETRY_FORMAT = "gyrojax-telemetry/1"
OLD_SIDECAR_NOISE_GENERATOR = "threefry"
"""`LoopConfig.noise_generator` of a sidecar without `noise.generator` (written before it)."""
REQUIRED_COLUMNS = ("time_s", "drive_freq_hz", "comp_phase_deg", "drive_amplitude")
REQUIRED_COLUMNS += ("rate_out", "quad_out")

_SCALAR_MODULES = {
    "resonator": Resonator,
    "electronics": Electronics,
    "thermal": Thermal,
}
_TABLES = ("rate_times_s", "rate_dps", "temperature_times_s", "temperature_c")
_SETPOINT_TABLES = ("phase_setpoint_times_s", "phase_setpoint_deg")
"""`Environment`'s phase-setpoint program, written under `controller` (a controller's
register program, not the world's); an older sidecar without it holds 0."""
_LOOP_CONFIG_KEYS = {
    "sample_rate_hz": "controller.sample_rate_hz",
    "duration_s": "simulation.duration_s",
    "decimation": "output.decimation",
    "control_decimation": "controller.control_decimation",
    "demod_lpf_order": "controller.demod_lpf.order",
    "demod_lpf_cutoff_hz": "controller.demod_lpf.cutoff_hz",
    "reference_lpf_order": "controller.reference_lpf.order",
    "reference_lpf_cutoff_hz": "controller.reference_lpf.cutoff_hz",
    "adc_bits": "controller.adc_bits",
    "noise": "noise.enabled",
    "compensation": "controller.compensation",
    "time_varying_plant": "simulation.time_varying_plant",
    "plant_update_rows": "simulation.plant_update_rows",
    "rate_interpolation": "simulation.rate_interpolation",
    "max_loop_delay_s": "simulation.max_loop_delay_s",
    "noise_generator": "noise.generator",
    "rate_noise": "noise.rate_noise",
    "flicker_sections": "noise.flicker_sections",
}
"""The sidecar key of each `LoopConfig` field, for messages."""


def _float_list(values) -> list[float]:
    return [float(v) for v in np.asarray(values).reshape(-1)]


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
            "kind": LPF_KIND,
            "order": config.demod_lpf_order,
            "cutoff_hz": config.demod_lpf_cutoff_hz,
        },
        "reference_lpf": {
            "kind": LPF_KIND,
            "order": config.reference_lpf_order,
            "cutoff_hz": config.reference_lpf_cutoff_hz,
        },
        "adc_bits": config.adc_bits,
        "compensation": config.compensation,
        **ctl,
        **{k: _float_list(getattr(params.environment, k)) for k in _SETPOINT_TABLES},
    }
    env = params.environment
    noise = {
        "enabled": config.noise,
        "generator": config.noise_generator,
        "rate_noise": config.rate_noise,
        "flicker_sections": config.flicker_sections,
        **_module_dict(params.noise),
    }
    return {
        "format": TELEMETRY_FORMAT,
        "controller": controller,
        "electronics": _module_dict(params.electronics),
        "resonator": _module_dict(params.resonator),
        "environment": {k: _float_list(getattr(env, k)) for k in _TABLES},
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


def _module(cls, d, where, file):
    """`cls` from the numbers at `where`; a field with a default may be absent (older
    sidecars were written before it existed)."""
    values = {}
    for f in cls.__dataclass_fields__.values():
        optional = {} if f.default is dataclasses.MISSING else {"default": f.default}
        values[f.name] = number(d, f.name, where, file, **optional)
    return cls(**values)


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
    check_format(meta, TELEMETRY_FORMAT, file)
    ctl = section(meta, "controller", "", file)
    sim = section(meta, "simulation", "", file)
    out = section(meta, "output", "", file)
    noise = section(meta, "noise", "", file)
    env = section(meta, "environment", "", file)
    fs = number(ctl, "sample_rate_hz", "controller", file, positive=True)
    demod = lpf_block(ctl, "demod_lpf", "controller", file, sample_rate_hz=fs)
    ref = lpf_block(ctl, "reference_lpf", "controller", file, sample_rate_hz=fs)
    adc_bits = adc_bits_key(ctl, "controller", file)
    interp = sim.get("rate_interpolation", "hold")
    # Older sidecars have no `noise.generator`: they were written with threefry.
    generator = noise.get("generator", OLD_SIDECAR_NOISE_GENERATOR)
    # The sample rate, the LPF blocks and the ADC width are read with the rules above;
    # every other value is checked once, by `LoopConfig` itself, and its `ConfigError`
    # is reported at the key the field comes from.
    with config_errors_at(file, _LOOP_CONFIG_KEYS):
        config = LoopConfig(
            sample_rate_hz=fs,
            duration_s=number(sim, "duration_s", "simulation", file),
            decimation=number(out, "decimation", "output", file, integer=True),
            control_decimation=number(ctl, "control_decimation", "controller", file, integer=True),
            demod_lpf_order=demod[0],
            demod_lpf_cutoff_hz=demod[1],
            reference_lpf_order=ref[0],
            reference_lpf_cutoff_hz=ref[1],
            adc_bits=adc_bits,
            noise=flag(noise, "enabled", "noise", file),
            compensation=flag(ctl, "compensation", "controller", file),
            time_varying_plant=flag(sim, "time_varying_plant", "simulation", file),
            plant_update_rows=number(sim, "plant_update_rows", "simulation", file, integer=True),
            rate_interpolation=interp,
            max_loop_delay_s=number(sim, "max_loop_delay_s", "simulation", file),
            noise_generator=generator,
            # Older sidecars were written before the rate noise: off, the default count.
            rate_noise=flag(noise, "rate_noise", "noise", file) if "rate_noise" in noise else False,
            flicker_sections=number(
                noise,
                "flicker_sections",
                "noise",
                file,
                integer=True,
                default=LoopConfig.flicker_sections,
            ),
        )
    tables = {k: number_list(env, k, "environment", file) for k in _TABLES}
    where = dict.fromkeys(_TABLES, "environment")
    if any(k in ctl for k in _SETPOINT_TABLES):
        tables.update({k: number_list(ctl, k, "controller", file) for k in _SETPOINT_TABLES})
        where.update(dict.fromkeys(_SETPOINT_TABLES, "controller"))
    pairs = [("rate_times_s", "rate_dps"), ("temperature_times_s", "temperature_c")]
    pairs += [_SETPOINT_TABLES] if _SETPOINT_TABLES[0] in tables else []
    for t, vals in pairs:
        if tables[t].shape != tables[vals].shape:
            raise RecordingError(
                f"{file}: keys '{where[t]}.{t}' and '{where[vals]}.{vals}' differ in length"
            )
        if np.any(np.diff(tables[t]) <= 0):
            raise RecordingError(f"{file}: key '{where[t]}.{t}' must increase strictly")
    params = LoopParams(
        resonator=_module(Resonator, section(meta, "resonator", "", file), "resonator", file),
        electronics=_module(
            Electronics, section(meta, "electronics", "", file), "electronics", file
        ),
        controller=_module(Controller, ctl, "controller", file),
        environment=Environment(**tables),
        thermal=_module(Thermal, section(meta, "thermal", "", file), "thermal", file),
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
    csv_file, json_file = stem_files(stem)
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


class TelemetryWriter:
    """Stream a run's telemetry to `STEM.csv` + `STEM.json`, chunk by chunk, atomically.

    A context manager: entering it opens two temporary files beside the targets (in the
    same folder, so that the renames are atomic) and writes the CSV header; `write`
    appends the rows of one chunk; a clean exit, once all `config.n_rows` rows are in,
    writes the sidecar and renames both files into place (CSV first, as
    `write_telemetry`). An exception, a `KeyboardInterrupt` or a short run removes the
    temporary files and leaves the targets as they were. The bytes are those of
    `write_telemetry` on the whole run (the rows go through the same `format_csv`), and
    memory is that of one chunk:

    ```python
    with TelemetryWriter(stem, params, config, seed=0) as out:
        for chunk in iter_closed_loop_chunks(params, config, key):
            out.write(chunk)
    ```

    **Arguments:** as `write_telemetry`, less the telemetry. The sidecar is built (and
    a value JSON cannot hold refused) before any file is touched.
    """

    def __init__(
        self,
        stem,
        params: LoopParams,
        config: LoopConfig,
        *,
        seed: int,
        scenario: str | None = None,
        generator: str = "gyrojax.loop",
    ):
        self.csv_file, self.json_file = stem_files(stem)
        self.config = config
        self.rows = 0
        meta = telemetry_sidecar(params, config, seed=seed, scenario=scenario, generator=generator)
        self._sidecar = format_json(meta).encode("utf-8")
        self._header = ",".join(TELEMETRY_CHANNELS) + "\n"
        self._csv = self._csv_tmp = None

    def __enter__(self) -> TelemetryWriter:
        if self._csv_tmp is not None:
            raise RuntimeError(f"TelemetryWriter({self.csv_file}) is already open")
        folder = self.csv_file.parent
        folder.mkdir(parents=True, exist_ok=True)
        fd, self._csv_tmp = tempfile.mkstemp(
            prefix=f".{self.csv_file.name}.", suffix=".tmp", dir=folder
        )
        try:
            self._csv = os.fdopen(fd, "wb")
            self._csv.write(self._header.encode("utf-8"))
        except BaseException:
            self._discard()
            raise
        return self

    def write(self, telemetry: Telemetry) -> None:
        """Append the rows of one chunk (a `Telemetry` of equal-length 1-D columns)."""
        if self._csv is None:
            raise RuntimeError(f"TelemetryWriter({self.csv_file}) is not open (use `with`)")
        columns = {name: np.asarray(getattr(telemetry, name)) for name in TELEMETRY_CHANNELS}
        n = columns["time_s"].shape[0] if columns["time_s"].ndim == 1 else None
        for name, values in columns.items():
            if n is None or values.shape != (n,):
                expected = "a 1-D column" if n is None else f"({n},) like 'time_s'"
                raise ValueError(
                    f"TelemetryWriter({self.csv_file}): column '{name}' has shape "
                    f"{values.shape}, expected {expected}"
                )
        if self.rows + n > self.config.n_rows:
            raise ValueError(
                f"TelemetryWriter({self.csv_file}): {self.rows + n} rows, but the run has "
                f"{self.config.n_rows}"
            )
        text = format_csv(columns)
        # `format_csv` is the header line, then one line per row: keep the rows only.
        self._csv.write(text[len(self._header) :].encode("utf-8"))
        self.rows += n

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self._discard()
            return
        try:
            if self.rows != self.config.n_rows:
                raise ValueError(
                    f"TelemetryWriter({self.csv_file}): {self.rows} rows written, but the "
                    f"run has {self.config.n_rows}; nothing was written"
                )
            self._csv.close()
            os.chmod(self._csv_tmp, new_file_mode())
            json_tmp = write_temp_beside(self.json_file, self._sidecar)
            try:
                os.replace(self._csv_tmp, self.csv_file)
                os.replace(json_tmp, self.json_file)
            except BaseException:
                if os.path.exists(json_tmp):
                    os.unlink(json_tmp)
                raise
        except BaseException:
            self._discard()
            raise
        self._csv = self._csv_tmp = None

    def _discard(self) -> None:
        """Close and remove the temporary CSV (the targets are untouched)."""
        if self._csv is not None:
            self._csv.close()
        if self._csv_tmp is not None and os.path.exists(self._csv_tmp):
            os.unlink(self._csv_tmp)
        self._csv = self._csv_tmp = None


def read_telemetry(path, sidecar: dict | None = None) -> TelemetryRecording:
    """Read and validate a `gyrojax-telemetry/1` recording (`STEM`, `.csv` or `.json`);
    `sidecar`: its sidecar already parsed (`gyrojax.validation.read_sidecar`), or None."""
    csv_file = csv_path_of(path)
    meta, side = read_sidecar(csv_file, sidecar)
    config, params = config_from_telemetry_sidecar(meta, side)
    cols = read_csv_columns(csv_file, REQUIRED_COLUMNS)
    n = len(cols["time_s"])
    if n != config.n_rows:
        raise RecordingError(
            f"{csv_file}: {n} data rows, but the sidecar's duration and decimation give "
            f"{config.n_rows}"
        )
    expected = config.time_s
    i = first_mistimed_row(cols["time_s"], expected, config.sample_period_s)
    if i is not None:
        raise RecordingError(
            f"{csv_file}: row {i + 2}, column 'time_s': {float(cols['time_s'][i])!r} does not "
            f"match the sidecar's timing (expected {float(expected[i])!r})"
        )
    return TelemetryRecording(cols, meta, config, params, csv_file, sidecar_seed(meta, side))


def sidecar_seed(meta: dict, file="<sidecar>") -> int:
    """`simulation.seed` of a (validated) telemetry sidecar: an integer >= 0, 0 if absent
    or null."""
    sim = meta["simulation"]
    if sim.get("seed") is None:
        return 0
    seed = number(sim, "seed", "simulation", file, integer=True)
    if seed < 0:
        raise RecordingError(f"{file}: key 'simulation.seed' must be >= 0, got {seed}")
    return seed
