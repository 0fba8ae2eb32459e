"""Recordings on disk: `gyrojax-sweep/1` (DESIGN Sec. 5) read, validated and written.

A recording is `STEM.csv` (header row, SI units) plus the JSON sidecar `STEM.json`.
Every malformed input raises `RecordingError` with one message that names the file, the
row or key, and what was expected. Writes are atomic: each file goes to a temporary file
in the same folder and is renamed into place, so a reader never sees half a recording.
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .stimulus import Chirp, Stepped
from .sweep import SweepConfig

SWEEP_FORMAT = "gyrojax-sweep/1"
SWEEP_COLUMNS = ("time_s", "freq_hz", "d_i", "d_q")


class RecordingError(ValueError):
    """A recording that does not conform; the message names file, row/key and expectation."""


@dataclass
class SweepRecording:
    """One sweep recording in memory: the rows, the static config and the sidecar."""

    config: SweepConfig
    time_s: np.ndarray
    freq_hz: np.ndarray
    d_i: np.ndarray
    d_q: np.ndarray
    truth: dict | None = None
    sidecar: dict = field(default_factory=dict)
    path: Path | None = None

    @property
    def name(self) -> str:
        return str(self.path) if self.path is not None else "<memory>"


def sidecar_path(csv_path) -> Path:
    return Path(csv_path).with_suffix(".json")


def csv_path_of(path) -> Path:
    """Accept `STEM`, `STEM.csv` or `STEM.json` and return `STEM.csv`."""
    p = Path(path)
    return p.with_suffix(".csv") if p.suffix in (".json", "") else p


# --- sidecar ---------------------------------------------------------------------


def _get(d: dict, key: str, where: str, file: Path, kind=float):
    if not isinstance(d, dict) or key not in d:
        raise RecordingError(f"{file}: missing key '{where}{key}'")
    v = d[key]
    if kind is float:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise RecordingError(f"{file}: key '{where}{key}' must be a finite number, got {v!r}")
        return float(v)
    if kind is int:
        if isinstance(v, bool) or not isinstance(v, int | float) or v != int(v):
            raise RecordingError(f"{file}: key '{where}{key}' must be an integer, got {v!r}")
        return int(v)
    if not isinstance(v, kind):
        raise RecordingError(f"{file}: key '{where}{key}' must be {kind.__name__}, got {v!r}")
    return v


def _positive(v, key, file):
    if not v > 0:
        raise RecordingError(f"{file}: key '{key}' must be > 0, got {v!r}")
    return v


def config_from_sidecar(meta: dict, file: Path) -> SweepConfig:
    """Validate a `gyrojax-sweep/1` sidecar and build its `SweepConfig`."""
    if not isinstance(meta, dict):
        raise RecordingError(f"{file}: sidecar must be a JSON object")
    fmt = meta.get("format")
    if fmt is None:
        raise RecordingError(f"{file}: missing key 'format' (expected '{SWEEP_FORMAT}')")
    if fmt != SWEEP_FORMAT:
        raise RecordingError(f"{file}: key 'format' is {fmt!r}, expected '{SWEEP_FORMAT}'")
    ctl = _get(meta, "controller", "", file, dict)
    fs = _get(ctl, "sample_rate_hz", "controller.", file)
    fs = _positive(fs, "controller.sample_rate_hz", file)
    phi0 = float(ctl.get("demod_phase_deg", 0.0))
    adc_bits = ctl.get("adc_bits")
    if adc_bits is not None:
        adc_bits = _get(ctl, "adc_bits", "controller.", file, int)
        if not 2 <= adc_bits <= 32:
            raise RecordingError(
                f"{file}: key 'controller.adc_bits' must be in 2..32, got {adc_bits}"
            )

    stim = _get(meta, "stimulus", "", file, dict)
    kind = stim.get("kind")
    amplitude = _get(stim, "amplitude", "stimulus.", file)
    start = _get(stim, "start_hz", "stimulus.", file)
    stop = _get(stim, "stop_hz", "stimulus.", file)
    if not 0 < start < stop:
        raise RecordingError(
            f"{file}: stimulus must sweep upwards from a positive start_hz, got "
            f"start_hz={start}, stop_hz={stop}"
        )
    if kind == "chirp":
        dur = _positive(_get(stim, "duration_s", "stimulus.", file), "stimulus.duration_s", file)
        stimulus = Chirp(start, stop, dur, amplitude)
    elif kind == "stepped":
        step = _positive(_get(stim, "step_hz", "stimulus.", file), "stimulus.step_hz", file)
        dwell = _positive(_get(stim, "dwell_s", "stimulus.", file), "stimulus.dwell_s", file)
        stimulus = Stepped(start, stop, step, dwell, amplitude)
    else:
        raise RecordingError(
            f"{file}: key 'stimulus.kind' is {kind!r}, expected 'chirp' or 'stepped'"
        )

    lpf = _get(meta, "lpf", "", file, dict)
    lpf_kind = lpf.get("kind", "butterworth")
    if lpf_kind != "butterworth":
        raise RecordingError(f"{file}: key 'lpf.kind' is {lpf_kind!r}, expected 'butterworth'")
    order = _get(lpf, "order", "lpf.", file, int)
    if not 1 <= order <= 12:
        raise RecordingError(f"{file}: key 'lpf.order' must be in 1..12, got {order}")
    cutoff = _positive(_get(lpf, "cutoff_hz", "lpf.", file), "lpf.cutoff_hz", file)
    if cutoff >= 0.5 * fs:
        raise RecordingError(
            f"{file}: key 'lpf.cutoff_hz' = {cutoff:g} Hz must be below Nyquist "
            f"(sample_rate_hz/2 = {0.5 * fs:g} Hz)"
        )
    out = _get(meta, "output", "", file, dict)
    dec = _get(out, "decimation", "output.", file, int)
    if dec < 1:
        raise RecordingError(f"{file}: key 'output.decimation' must be >= 1, got {dec}")
    return SweepConfig(
        stimulus=stimulus,
        sample_rate_hz=fs,
        demod_phase_deg=phi0,
        lpf_order=order,
        lpf_cutoff_hz=cutoff,
        decimation=dec,
        adc_bits=adc_bits,
    )


def sidecar_from_config(config: SweepConfig, truth: dict | None = None, extra=None) -> dict:
    controller = {
        "sample_rate_hz": config.sample_rate_hz,
        "demod_phase_deg": config.demod_phase_deg,
    }
    if config.adc_bits is not None:
        controller["adc_bits"] = config.adc_bits
    meta = {
        "format": SWEEP_FORMAT,
        "controller": controller,
        "stimulus": config.stimulus.to_json(),
        "lpf": {
            "kind": "butterworth",
            "order": config.lpf_order,
            "cutoff_hz": config.lpf_cutoff_hz,
        },
        "output": {"decimation": config.decimation},
        "units": {"d_i": "LSB", "d_q": "LSB"},
    }
    if truth is not None:
        meta["truth"] = dict(truth)
    if extra:
        for k, v in extra.items():
            meta.setdefault(k, v)
    return meta


# --- CSV ------------------------------------------------------------------------


def read_csv_columns(path: Path, columns) -> dict[str, np.ndarray]:
    """Read a numeric CSV with a header, requiring `columns`; extra columns are kept."""
    try:
        fh = open(path, newline="")
    except FileNotFoundError:
        raise RecordingError(f"{path}: file not found") from None
    with fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise RecordingError(f"{path}: empty file, expected a header row") from None
        missing = [c for c in columns if c not in header]
        if missing:
            raise RecordingError(
                f"{path}: missing column '{missing[0]}' (header has {', '.join(header)}; "
                f"expected {', '.join(columns)})"
            )
        cols = {h: [] for h in header}
        for lineno, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != len(header):
                raise RecordingError(
                    f"{path}: row {lineno} has {len(row)} fields, expected {len(header)}"
                )
            for h, cell in zip(header, row, strict=True):
                try:
                    v = float(cell)
                except ValueError:
                    raise RecordingError(
                        f"{path}: row {lineno}, column '{h}': {cell!r} is not a number"
                    ) from None
                if not math.isfinite(v):
                    raise RecordingError(
                        f"{path}: row {lineno}, column '{h}': {cell!r} is not finite"
                    )
                cols[h].append(v)
    return {h: np.asarray(v, dtype=np.float64) for h, v in cols.items()}


def _check_rows(path: Path, cols, config: SweepConfig):
    n = len(cols["time_s"])
    if n != config.n_rows:
        raise RecordingError(
            f"{path}: {n} data rows, but the sidecar's stimulus "
            f"({config.n_steps} controller samples) and decimation {config.decimation} "
            f"give {config.n_rows}"
        )
    t = cols["time_s"]
    bad = np.nonzero(np.diff(t) <= 0)[0]
    if bad.size:
        i = int(bad[0]) + 1
        raise RecordingError(
            f"{path}: row {i + 2}, column 'time_s': {t[i]!r} does not increase "
            f"(previous row has {t[i - 1]!r})"
        )
    expected = config.time_s
    tol = 1e-6 * config.sample_period_s
    off = np.nonzero(np.abs(t - expected) > tol + 1e-12 * np.abs(expected))[0]
    if off.size:
        i = int(off[0])
        raise RecordingError(
            f"{path}: row {i + 2}, column 'time_s': {t[i]!r} does not match sample "
            f"k = {config.row_steps[i]} of the sidecar's timing (expected {expected[i]!r})"
        )


def read_sweep(path) -> SweepRecording:
    """Read and validate a `gyrojax-sweep/1` recording (`STEM.csv` + `STEM.json`)."""
    path = csv_path_of(path)
    side = sidecar_path(path)
    if not side.exists():
        raise RecordingError(f"{side}: missing sidecar for {path} (expected STEM.json beside it)")
    try:
        meta = json.loads(side.read_text())
    except json.JSONDecodeError as e:
        raise RecordingError(f"{side}: not valid JSON ({e})") from None
    config = config_from_sidecar(meta, side)
    cols = read_csv_columns(path, SWEEP_COLUMNS)
    _check_rows(path, cols, config)
    return SweepRecording(
        config=config,
        time_s=cols["time_s"],
        freq_hz=cols["freq_hz"],
        d_i=cols["d_i"],
        d_q=cols["d_q"],
        truth=meta.get("truth"),
        sidecar=meta,
        path=path,
    )


# --- atomic writes ----------------------------------------------------------------


def atomic_write_text(path, text: str) -> None:
    """Write `text` to `path` through a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", newline="") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path, obj) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def format_csv(columns: dict[str, np.ndarray]) -> str:
    """CSV text with `repr`-exact floats (float64 round-trips bit for bit)."""
    names = list(columns)
    arrays = [np.asarray(columns[n], dtype=np.float64) for n in names]
    lines = [",".join(names)]
    for row in zip(*arrays, strict=True):
        lines.append(",".join(repr(float(v)) for v in row))
    return "\n".join(lines) + "\n"


def write_sweep(stem, recording: SweepRecording) -> tuple[Path, Path]:
    """Write `STEM.csv` and `STEM.json`; returns both paths. The CSV is written first."""
    stem = Path(stem)
    csv_file = stem.with_suffix(".csv")
    json_file = stem.with_suffix(".json")
    meta = dict(recording.sidecar) if recording.sidecar else {}
    meta.update(sidecar_from_config(recording.config, recording.truth))
    for k, v in (recording.sidecar or {}).items():
        if k not in ("format", "controller", "stimulus", "lpf", "output", "units", "truth"):
            meta[k] = v
    columns = {
        "time_s": recording.time_s,
        "freq_hz": recording.freq_hz,
        "d_i": recording.d_i,
        "d_q": recording.d_q,
    }
    text = format_csv(columns)
    atomic_write_text(csv_file, text)
    write_json(json_file, meta)
    return csv_file, json_file
