"""Recordings on disk: `gyrojax-sweep/1` (docs/design.md §5) read, validated and written.

A recording is `STEM.csv` (header row, SI units) plus the JSON sidecar `STEM.json`.
Every malformed input raises `RecordingError` with one message that names the file, the
row or key, and what was expected. "Row N" in a message is line N of the CSV file, the
header being row 1. Unknown extra sidecar keys are kept on read (`SweepRecording.sidecar`)
and otherwise ignored. The readers of sidecar values, the stem names and the rules each
value must meet (LPF order, cutoff below Nyquist, ADC width, row-time tolerance) are
those of `gyrojax.validation`, shared with telemetry and with `SweepConfig` itself.

Writes are atomic: each file goes to a temporary file in the same folder and is renamed
into place, so a reader never sees a half-written file, and a failed write leaves neither
a partial file nor a temporary one behind.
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

from .errors import RecordingError
from .stimulus import STIMULUS_KINDS, stimulus_kind_names
from .sweep import SweepConfig
from .validation import (
    LPF_KIND,
    adc_bits_key,
    check_format,
    check_nonnegative,
    check_positive,
    config_errors_at,
    csv_path_of,
    first_mistimed_row,
    lpf_block,
    number,
    read_sidecar,
    section,
    sidecar_path,
    stem_files,
)

__all__ = [
    "FREQ_TOLERANCE_HZ",
    "SWEEP_COLUMNS",
    "SWEEP_FORMAT",
    "SWEEP_KEYS",
    "TRUTH_KEYS",
    "RecordingError",
    "SweepRecording",
    "assumed_from_sidecar",
    "atomic_write_bytes",
    "atomic_write_files",
    "atomic_write_text",
    "config_from_sidecar",
    "csv_path_of",
    "format_csv",
    "format_json",
    "read_csv_columns",
    "read_sidecar",
    "read_sweep",
    "sidecar_from_config",
    "sidecar_path",
    "truth_from_sidecar",
    "write_json",
    "write_sweep",
]

SWEEP_FORMAT = "gyrojax-sweep/1"
SWEEP_COLUMNS = ("time_s", "freq_hz", "d_i", "d_q")
SWEEP_KEYS = ("format", "controller", "stimulus", "lpf", "output", "units", "truth")
"""The sidecar keys of docs/design.md §5, in the order they are written; others are extras."""
TRUTH_KEYS = ("f_hz", "Q", "loop_delay_s", "gain", "noise_lsb")
"""The `truth` keys a simulation needs (`phase_delay_deg` is derived from them)."""

# freq_hz is the DDS frequency the sidecar's stimulus defines. 1 mHz tolerates rounded
# printing and is far below the resonator's 0.42 Hz bandwidth, so no tolerated mismatch
# can matter to a fit. (The row-time tolerance, shared with telemetry, is
# `gyrojax.validation.ROW_TIME_TOLERANCE_SAMPLES`.)
FREQ_TOLERANCE_HZ = 1e-3

_SWEEP_CONFIG_KEYS = {
    "sample_rate_hz": "controller.sample_rate_hz",
    "demod_phase_deg": "controller.demod_phase_deg",
    "adc_bits": "controller.adc_bits",
    "lpf_order": "lpf.order",
    "lpf_cutoff_hz": "lpf.cutoff_hz",
    "decimation": "output.decimation",
    "stimulus.dwell_s": "stimulus.dwell_s",
}
"""The sidecar key of each `SweepConfig` field, for messages."""
_STIMULUS_COMMON = ("amplitude", "start_hz", "stop_hz")
"""The keys every stimulus has, read (and checked) before the kind's own."""


@dataclass
class SweepRecording:
    """One sweep recording in memory: the rows, the static config and the sidecar.

    **Arguments:**

    - `config`: the `SweepConfig` the sidecar describes.
    - `time_s`, `freq_hz`, `d_i`, `d_q`: the CSV columns, one entry per output row.
    - `truth`: the sidecar's `truth` block (synthetic recordings only), else `None`. No
      fit reads it; it is printed beside the fitted values.
    - `sidecar`: the whole sidecar as read, unknown extra keys included. On write, the
      keys of docs/design.md §5 are regenerated from `config` and `truth`; the others are
      written back unchanged after them.
    - `path`: the CSV file it was read from, if any.
    - `adc_noise_lsb`: the ADC's stated noise per controller sample, LSB rms, before
      quantisation (`controller.adc_noise_lsb`; the simulator writes it, a measured
      recording may state its converter's datasheet value), else `None`. The sweep fit
      tests its residual's level against it.
    """

    config: SweepConfig
    time_s: np.ndarray
    freq_hz: np.ndarray
    d_i: np.ndarray
    d_q: np.ndarray
    truth: dict | None = None
    sidecar: dict = field(default_factory=dict)
    path: Path | None = None
    adc_noise_lsb: float | None = None

    @property
    def name(self) -> str:
        return str(self.path) if self.path is not None else "<memory>"


# --- sidecar ---------------------------------------------------------------------


def config_from_sidecar(meta: dict, file: str | Path) -> SweepConfig:
    """Validate a `gyrojax-sweep/1` sidecar and build its `SweepConfig`.

    **Arguments:**

    - `meta`: the parsed sidecar.
    - `file`: its path, for messages.

    **Returns:** the `SweepConfig`; raises `RecordingError` naming the offending key.
    """
    check_format(meta, SWEEP_FORMAT, file)
    ctl = section(meta, "controller", "", file)
    fs = number(ctl, "sample_rate_hz", "controller", file, positive=True)
    phi0 = number(ctl, "demod_phase_deg", "controller", file, default=0.0)
    adc_bits = adc_bits_key(ctl, "controller", file)

    stim = section(meta, "stimulus", "", file)
    kinds = stimulus_kind_names()
    if "kind" not in stim:
        raise RecordingError(f"{file}: missing key 'stimulus.kind' (expected {kinds})")
    kind = stim["kind"]
    if not isinstance(kind, str) or kind not in STIMULUS_KINDS:
        raise RecordingError(f"{file}: key 'stimulus.kind' is {kind!r}, expected {kinds}")
    cls = STIMULUS_KINDS[kind]
    keys = {name: number(stim, name, "stimulus", file) for name in _STIMULUS_COMMON}
    for name in cls.sidecar_keys:
        integer = name in cls.integer_keys
        keys[name] = number(stim, name, "stimulus", file, integer=integer)
    with config_errors_at(file, {name: f"stimulus.{name}" for name in keys}):
        stimulus = cls(**keys)
    # Keys a stimulus derives (a stepped sweep's duration_s) are optional; when given they
    # must agree with what the other keys make.
    for name, expected in stimulus.to_json().items():
        if name == "kind" or name in keys or name not in stim:
            continue
        given = number(stim, name, "stimulus", file)
        if not math.isclose(given, expected, rel_tol=1e-9):
            raise RecordingError(
                f"{file}: key 'stimulus.{name}' = {given!r} contradicts the other "
                f"'stimulus' keys, {stimulus.describe()} (expected {expected!r})"
            )

    order, cutoff = lpf_block(meta, "lpf", "", file, sample_rate_hz=fs)
    out = section(meta, "output", "", file)
    dec = number(out, "decimation", "output", file, integer=True)
    with config_errors_at(file, _SWEEP_CONFIG_KEYS):
        return SweepConfig(
            stimulus=stimulus,
            sample_rate_hz=fs,
            demod_phase_deg=phi0,
            lpf_order=order,
            lpf_cutoff_hz=cutoff,
            decimation=dec,
            adc_bits=adc_bits,
        )


def truth_from_sidecar(meta: dict, file: str | Path) -> dict:
    """Validate the sidecar's `truth` block (docs/design.md §5) and return it as floats.

    `f_hz`, `Q`, `loop_delay_s`, `gain` and `noise_lsb` are required; `phase_delay_deg`
    is derived from them and not needed. A recording without `truth` (a measured one)
    is an error here, since only synthetic recordings carry one.
    """
    if "truth" not in meta:
        raise RecordingError(
            f"{file}: missing key 'truth' (only synthetic recordings carry the device that "
            f"made them; expected keys {', '.join(TRUTH_KEYS)})"
        )
    truth = section(meta, "truth", "", file)
    rules = {"f_hz": check_positive, "Q": check_positive, "gain": check_positive}
    return {
        k: number(truth, k, "truth", file, check=rules.get(k, check_nonnegative))
        for k in TRUTH_KEYS
    }


def assumed_from_sidecar(meta: dict, file: str | Path) -> dict | None:
    """The sidecar's `assumed` block (the device `gyrojax plan` planned for, keys of
    `TRUTH_KEYS`) validated as floats, or None where absent."""
    if "assumed" not in meta:
        return None
    assumed = section(meta, "assumed", "", file)
    rules = {"f_hz": check_positive, "Q": check_positive, "gain": check_positive}
    return {
        k: number(assumed, k, "assumed", file, check=rules.get(k, check_nonnegative))
        for k in TRUTH_KEYS
    }


def sidecar_from_config(
    config: SweepConfig, truth: dict | None = None, extra=None, adc_noise_lsb=None
) -> dict:
    """The `gyrojax-sweep/1` sidecar for `config`; `extra` keys follow the standard ones."""
    controller = {
        "sample_rate_hz": config.sample_rate_hz,
        "demod_phase_deg": config.demod_phase_deg,
    }
    if config.adc_bits is not None:
        controller["adc_bits"] = config.adc_bits
    if adc_noise_lsb is not None:
        controller["adc_noise_lsb"] = float(adc_noise_lsb)
    meta = {
        "format": SWEEP_FORMAT,
        "controller": controller,
        "stimulus": config.stimulus.to_json(),
        "lpf": {
            "kind": LPF_KIND,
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


def read_csv_columns(path: str | Path, columns) -> dict[str, np.ndarray]:
    """Read a numeric CSV with a header row, requiring `columns`; extra columns are kept.

    Blank lines are allowed only at the end of the file, so that data row $i$ (from 0)
    is always row $i + 2$ of the file in messages.
    """
    try:
        fh = open(path, newline="", encoding="utf-8-sig")  # a BOM (Excel) is not data
    except FileNotFoundError:
        raise RecordingError(f"{path}: file not found") from None
    except OSError as e:
        raise RecordingError(f"{path}: cannot open ({e.strerror})") from None
    with fh:
        reader = csv.reader(fh)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise RecordingError(f"{path}: empty file, expected a header row") from None
        except (UnicodeDecodeError, csv.Error) as e:
            raise RecordingError(f"{path}: row 1: unreadable header ({e})") from None
        dup = sorted({h for h in header if header.count(h) > 1})
        if dup:
            raise RecordingError(f"{path}: row 1: column '{dup[0]}' appears more than once")
        missing = [c for c in columns if c not in header]
        if missing:
            raise RecordingError(
                f"{path}: missing column '{missing[0]}' (header has {', '.join(header)}; "
                f"expected {', '.join(columns)})"
            )
        rows = []
        blank_at = None
        lineno = 1
        try:
            for lineno, row in enumerate(reader, start=2):
                if not row or all(not c.strip() for c in row):
                    blank_at = blank_at or lineno
                    continue
                if blank_at is not None:
                    raise RecordingError(
                        f"{path}: row {blank_at} is blank but data follows at row {lineno} "
                        f"(blank lines are allowed only at the end)"
                    )
                if len(row) != len(header):
                    raise RecordingError(
                        f"{path}: row {lineno} has {len(row)} fields, expected {len(header)}"
                    )
                rows.append(row)
        except (UnicodeDecodeError, csv.Error) as e:
            raise RecordingError(f"{path}: row {lineno + 1}: unreadable ({e})") from None
    try:
        # NumPy parses text as `float` does, all cells in one call.
        values = np.array(rows, dtype=np.float64).reshape(len(rows), len(header))
    except ValueError:
        values = None
    if values is None or not np.all(np.isfinite(values)):
        values = _cell_by_cell(path, header, rows)
    return {h: np.ascontiguousarray(values[:, i]) for i, h in enumerate(header)}


def _cell_by_cell(path, header, rows) -> np.ndarray:
    """The cells as floats (rows, columns), row by row; the first that is not a finite
    number raises a `RecordingError` naming its row (data row $i$ is file row $i + 2$:
    blank lines come only at the end) and column."""
    out = np.empty((len(rows), len(header)))
    for i, row in enumerate(rows):
        lineno = i + 2
        for j, (h, cell) in enumerate(zip(header, row, strict=True)):
            try:
                v = float(cell)
            except ValueError:
                raise RecordingError(
                    f"{path}: row {lineno}, column '{h}': {cell!r} is not a number"
                ) from None
            if not math.isfinite(v):
                raise RecordingError(f"{path}: row {lineno}, column '{h}': {cell!r} is not finite")
            out[i, j] = v
    return out


def _check_rows(path: str | Path, cols, config: SweepConfig):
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
            f"{path}: row {i + 2}, column 'time_s': {float(t[i])!r} does not increase "
            f"(previous row has {float(t[i - 1])!r})"
        )
    expected = config.time_s
    i = first_mistimed_row(t, expected, config.sample_period_s)
    if i is not None:
        raise RecordingError(
            f"{path}: row {i + 2}, column 'time_s': {float(t[i])!r} does not match sample "
            f"k = {config.row_steps[i]} of the sidecar's timing (expected {float(expected[i])!r})"
        )
    f = cols["freq_hz"]
    f_expected = config.freq_hz
    off = np.nonzero(np.abs(f - f_expected) > FREQ_TOLERANCE_HZ)[0]
    if off.size:
        i = int(off[0])
        raise RecordingError(
            f"{path}: row {i + 2}, column 'freq_hz': {float(f[i])!r} is not the sidecar's stimulus "
            f"frequency at sample k = {config.row_steps[i]} (expected {float(f_expected[i])!r})"
        )


def read_sweep(path, sidecar: dict | None = None) -> SweepRecording:
    """Read and validate a `gyrojax-sweep/1` recording.

    **Arguments:**

    - `path`: `STEM`, `STEM.csv` or `STEM.json`; both files must exist.
    - `sidecar`: its sidecar already parsed (`gyrojax.validation.read_sidecar`), or None.

    **Returns:** a `SweepRecording`. Raises `RecordingError` on any nonconformity.
    """
    path = csv_path_of(path)
    meta, side = read_sidecar(path, sidecar)
    config = config_from_sidecar(meta, side)
    cols = read_csv_columns(path, SWEEP_COLUMNS)
    _check_rows(path, cols, config)
    truth = meta.get("truth")
    if truth is not None and not isinstance(truth, dict):
        raise RecordingError(
            f"{side}: 'truth' must be a JSON object (the simulated device's values, for "
            f"the printed truth columns), got {type(truth).__name__}"
        )
    return SweepRecording(
        config=config,
        time_s=cols["time_s"],
        freq_hz=cols["freq_hz"],
        d_i=cols["d_i"],
        d_q=cols["d_q"],
        truth=truth,
        sidecar=meta,
        path=path,
        adc_noise_lsb=adc_noise_key(meta, side),
    )


def adc_noise_key(meta: dict, file) -> float | None:
    """`controller.adc_noise_lsb` of a sweep sidecar (≥ 0), or None where absent."""
    ctl = meta.get("controller") or {}
    if ctl.get("adc_noise_lsb") is None:
        return None
    return number(ctl, "adc_noise_lsb", "controller", file, check=check_nonnegative)


# --- atomic writes ----------------------------------------------------------------


def new_file_mode() -> int:
    """The mode `open()` gives a new file under the current umask (mkstemp gives 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def write_temp_beside(path: Path, data: bytes) -> str:
    """Write `data` to a new temporary file beside `path`; returns its name."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, new_file_mode())
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return tmp


def atomic_write_files(files: dict) -> None:
    """Write several files `{path: bytes or str}` so that a failure leaves none changed.

    Every file is first written in full to a temporary file beside its target; only when
    all are written are they renamed into place, in the given order. A failure while
    writing removes every temporary file and leaves the targets untouched.
    """
    temps = []
    try:
        for path, data in files.items():
            if isinstance(data, str):
                data = data.encode("utf-8")
            temps.append((write_temp_beside(Path(path), data), Path(path)))
        for tmp, path in temps:
            os.replace(tmp, path)
    except BaseException:
        for tmp, _ in temps:
            if os.path.exists(tmp):
                os.unlink(tmp)
        raise


def atomic_write_text(path, text: str) -> None:
    """Write `text` (UTF-8) to `path` through a temporary file in the same folder."""
    atomic_write_files({Path(path): text})


def atomic_write_bytes(path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file in the same folder."""
    atomic_write_files({Path(path): data})


def format_json(obj) -> str:
    """Indented JSON text with a final newline; NaN/inf are refused, not written."""
    return json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n"


def write_json(path, obj) -> None:
    """Write `obj` as indented JSON, atomically."""
    atomic_write_text(path, format_json(obj))


def format_csv(columns: dict[str, np.ndarray]) -> str:
    """CSV text with `repr`-exact floats (float64 round-trips bit for bit)."""
    names = list(columns)
    arrays = [np.asarray(columns[n], dtype=np.float64) for n in names]
    n = arrays[0].shape[0] if arrays and arrays[0].ndim == 1 else None
    if n is None or any(a.shape != (n,) for a in arrays):
        lines = [",".join(names)]
        for row in zip(*arrays, strict=True):
            lines.append(",".join(repr(float(v)) for v in row))
        return "\n".join(lines) + "\n"
    # The same bytes in one C-level pass: `%r` of a Python float is its `repr`, and
    # `tolist()` gives the exact Python floats (~15 % faster than a loop over rows).
    cells = np.column_stack(arrays).ravel().tolist()
    row = ",".join(["%r"] * len(names)) + "\n"
    return ",".join(names) + "\n" + (row * n) % tuple(cells)


def write_sweep(stem, recording: SweepRecording) -> tuple[Path, Path]:
    """Write `STEM.csv` and `STEM.json` together (`atomic_write_files`).

    The standard sidecar keys come from `recording.config` and `recording.truth`; the
    other keys of `recording.sidecar` are kept, after them.

    **Returns:** `(csv_path, json_path)`.
    """
    csv_file, json_file = stem_files(stem)
    n = recording.config.n_rows
    columns = {
        "time_s": recording.time_s,
        "freq_hz": recording.freq_hz,
        "d_i": recording.d_i,
        "d_q": recording.d_q,
    }
    for name, values in columns.items():
        if np.shape(values) != (n,):
            raise ValueError(
                f"write_sweep({csv_file}): column '{name}' has shape {np.shape(values)}, "
                f"expected ({n},) rows for this config"
            )
    extra = {k: v for k, v in (recording.sidecar or {}).items() if k not in SWEEP_KEYS}
    meta = sidecar_from_config(recording.config, recording.truth, extra, recording.adc_noise_lsb)
    # Both texts are built before anything touches the disk, so a formatting error
    # (a NaN in the sidecar, say) writes nothing.
    files = {csv_file: format_csv(columns), json_file: format_json(meta)}
    atomic_write_files(files)
    return csv_file, json_file
