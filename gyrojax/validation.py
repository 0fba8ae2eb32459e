"""One rule per fact: the domain rules of the static configs and the readers of sidecars.

- Rules: pure `check_*(value, ..., name=...)` functions that return the value or raise
  `ConfigError` starting with `name` and stating the accepted range; the constants beside
  them (`LPF_ORDER_MIN`, ..., `ROW_TIME_TOLERANCE_SAMPLES`) are the only copies.
- Sidecar readers: `section`, `number`, `flag`, `number_list`, `lpf_block`,
  `check_format` raise `RecordingError` naming the file and dotted key;
  `config_errors_at` turns a config's `ConfigError` into one.
- The stem convention of sweep and telemetry recordings (`STEM.csv` + `STEM.json`, named
  by `STEM`, `STEM.csv` or `STEM.json`): `stem_files`, `stem_of`, `csv_path_of`,
  `sidecar_path`, `read_sidecar`.

Used by `gyrojax.io`, `gyrojax.telemetry` and the configs. docs/design.md §12.
"""

from __future__ import annotations

import contextlib
import json
import math
import numbers
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import numpy as np

from .errors import ConfigError, RecordingError

__all__ = [
    "ADC_BITS_MAX",
    "ADC_BITS_MIN",
    "LPF_KIND",
    "LPF_ORDER_MAX",
    "LPF_ORDER_MIN",
    "ROW_TIME_TOLERANCE_SAMPLES",
    "check_adc_bits",
    "check_band",
    "check_either_way",
    "check_decimation",
    "check_finite",
    "check_format",
    "check_has_rows",
    "check_integer",
    "check_lpf_cutoff_hz",
    "check_lpf_order",
    "check_nonnegative",
    "check_positive",
    "check_sample_rate_hz",
    "config_errors_at",
    "csv_path_of",
    "dotted",
    "first_mistimed_row",
    "flag",
    "lpf_block",
    "number",
    "number_list",
    "read_sidecar",
    "section",
    "sidecar_path",
    "stem_files",
    "stem_of",
]

LPF_KIND = "butterworth"
"""The only demodulator LPF design either format describes (`gyrojax.dsp.LowPass`)."""
LPF_ORDER_MIN = 1
LPF_ORDER_MAX = 12
"""Butterworth orders accepted everywhere: the limit `gyrojax-sweep/1` sidecars always
had, now also that of telemetry sidecars and of the configs. The designs in gyrojax use
orders 2, 4 and 6."""
ADC_BITS_MIN = 2
ADC_BITS_MAX = 32
"""ADC widths accepted everywhere; an ideal (unquantised) ADC has no width: `None` in a
config, `null` or an absent key in a sidecar."""
ROW_TIME_TOLERANCE_SAMPLES = 0.25
"""How far, in controller sample periods, a recorded row's `time_s` may lie from the
time its sidecar implies. A quarter period identifies the sample unambiguously and
tolerates times printed with a few significant digits fewer than float64 holds."""


# --- rules -----------------------------------------------------------------------


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def check_finite(value, name: str) -> float:
    """A finite real number.

    **Arguments:**

    - `value`: the value to check.
    - `name`: what to call it in the message (a field, an option or a sidecar key).

    **Returns:** `float(value)`; raises `ConfigError` otherwise.
    """
    if not _is_real(value) or not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def check_positive(value, name: str) -> float:
    """A finite real number > 0 (a rate, a duration, a cutoff, a gain)."""
    if not _is_real(value) or not (value > 0 and math.isfinite(value)):
        raise ConfigError(f"{name} must be > 0, got {value!r}")
    return float(value)


def check_nonnegative(value, name: str) -> float:
    """A finite real number >= 0 (a delay, a noise level)."""
    if not _is_real(value) or not (value >= 0 and math.isfinite(value)):
        raise ConfigError(f"{name} must be >= 0, got {value!r}")
    return float(value)


def check_integer(value, name: str, minimum: int | None = None, maximum: int | None = None) -> int:
    """An integer (not a bool, not a float), optionally within `minimum..maximum`.

    The message states the range as `"in MIN..MAX"`, `">= MIN"` or `"<= MAX"`.
    """
    if not isinstance(value, numbers.Integral) or isinstance(value, bool):
        raise ConfigError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if minimum is not None and maximum is not None:
        if not minimum <= value <= maximum:
            raise ConfigError(f"{name} must be in {minimum}..{maximum}, got {value}")
    elif minimum is not None and value < minimum:
        raise ConfigError(f"{name} must be >= {minimum}, got {value}")
    elif maximum is not None and value > maximum:
        raise ConfigError(f"{name} must be <= {maximum}, got {value}")
    return value


def check_sample_rate_hz(value, name: str = "sample_rate_hz") -> float:
    """A controller sample rate: finite and > 0."""
    return check_positive(value, name)


def check_decimation(value, name: str = "decimation") -> int:
    """Controller samples per output row (or per loop update): an integer >= 1."""
    return check_integer(value, name, minimum=1)


def check_lpf_order(value, name: str = "lpf_order") -> int:
    """A Butterworth LPF order: an integer in `LPF_ORDER_MIN..LPF_ORDER_MAX` (1..12)."""
    return check_integer(value, name, minimum=LPF_ORDER_MIN, maximum=LPF_ORDER_MAX)


def check_lpf_cutoff_hz(value, sample_rate_hz: float, name: str = "lpf_cutoff_hz") -> float:
    """An LPF cutoff: > 0 and below the Nyquist frequency `sample_rate_hz / 2`.

    **Arguments:**

    - `value`: the cutoff in Hz.
    - `sample_rate_hz`: the rate the filter runs at (already checked).
    - `name`: what to call the cutoff in the message.
    """
    nyquist_hz = 0.5 * sample_rate_hz
    if not _is_real(value) or not (0.0 < value < nyquist_hz):
        shown = f"{value:g} Hz" if _is_real(value) else repr(value)
        raise ConfigError(
            f"{name} must be > 0 and below Nyquist (sample_rate_hz/2 = {nyquist_hz:g} Hz), "
            f"got {shown}"
        )
    return float(value)


def check_adc_bits(value, name: str = "adc_bits", *, ideal: str = "None") -> int | None:
    """An ADC width: `None` (an ideal, unquantised ADC) or an integer in 2..32.

    **Arguments:**

    - `value`: the width in bits, or `None`.
    - `name`: what to call it in the message.
    - `ideal`: how the caller spells "no quantisation", for the message (`"None"` in a
      config, `"null or absent"` in a sidecar, `"0"` on a command line that maps 0 to
      `None` before calling).

    **Returns:** the width as an `int`, or `None`.
    """
    if value is None:
        return None
    if not isinstance(value, numbers.Integral) or isinstance(value, bool):
        raise ConfigError(
            f"{name} must be an integer in {ADC_BITS_MIN}..{ADC_BITS_MAX} "
            f"({ideal} for an ideal ADC), got {value!r}"
        )
    if not ADC_BITS_MIN <= value <= ADC_BITS_MAX:
        raise ConfigError(
            f"{name} must be in {ADC_BITS_MIN}..{ADC_BITS_MAX} ({ideal} for an ideal ADC), "
            f"got {value}"
        )
    return int(value)


def check_band(
    start_hz, stop_hz, name: str = "start_hz", stop_name: str = "stop_hz"
) -> tuple[float, float]:
    """A sweep band from a positive start upwards: `0 < start_hz <= stop_hz`, both finite.

    `start_hz == stop_hz` is a constant tone (a one-level stepped sweep). The message
    starts with `name` (the start) and names `stop_name` after it.
    """
    ok = (
        _is_real(start_hz)
        and _is_real(stop_hz)
        and math.isfinite(start_hz)
        and math.isfinite(stop_hz)
        and 0 < start_hz <= stop_hz
    )
    if not ok:
        raise ConfigError(
            f"{name} must be > 0 and at most {stop_name} (a sweep runs upwards from a "
            f"positive start), got {name}={start_hz!r}, {stop_name}={stop_hz!r}"
        )
    return float(start_hz), float(stop_hz)


def check_either_way(
    start_hz, stop_hz, name: str = "start_hz", stop_name: str = "stop_hz"
) -> tuple[float, float]:
    """A band swept either way (a chirp up or down): both finite and positive."""
    ok = all(_is_real(v) and math.isfinite(v) and v > 0 for v in (start_hz, stop_hz))
    if not ok:
        raise ConfigError(
            f"{name} and {stop_name} must be finite and > 0 (a chirp may run up or down), "
            f"got {name}={start_hz!r}, {stop_name}={stop_hz!r}"
        )
    return float(start_hz), float(stop_hz)


def check_has_rows(n_steps: int, decimation: int, name: str = "decimation") -> int:
    """At least one output row: `n_steps // decimation >= 1`; returns the row count."""
    rows = n_steps // decimation
    if rows < 1:
        raise ConfigError(
            f"{name} = {decimation} exceeds the stimulus's {n_steps} controller samples, "
            f"so the recording has no rows"
        )
    return rows


def first_mistimed_row(time_s, expected_s, sample_period_s: float) -> int | None:
    """The first row whose time lies over `ROW_TIME_TOLERANCE_SAMPLES` from its sample.

    **Arguments:**

    - `time_s`: the recorded row times.
    - `expected_s`: the times the sidecar implies, same shape.
    - `sample_period_s`: the controller sample period.

    **Returns:** the row index (from 0) of the first mismatch, or `None` if all agree.
    """
    off = np.abs(np.asarray(time_s) - np.asarray(expected_s))
    bad = np.nonzero(off > ROW_TIME_TOLERANCE_SAMPLES * sample_period_s)[0]
    return int(bad[0]) if bad.size else None


# --- file names --------------------------------------------------------------------


def stem_of(path) -> Path:
    """The stem a path names: `STEM`, `STEM.csv` and `STEM.json` all give `STEM`.

    Only a final `.csv` or `.json` is removed, so a stem may contain dots (`run.v2`).
    """
    p = Path(path)
    return p.with_suffix("") if p.suffix in (".csv", ".json") else p


def stem_files(path) -> tuple[Path, Path]:
    """`(STEM.csv, STEM.json)` for a path given as `STEM`, `STEM.csv` or `STEM.json`."""
    stem = stem_of(path)
    return stem.with_name(stem.name + ".csv"), stem.with_name(stem.name + ".json")


def csv_path_of(path) -> Path:
    """`STEM.csv` for a path given as `STEM`, `STEM.csv` or `STEM.json`."""
    return stem_files(path)[0]


def sidecar_path(path) -> Path:
    """`STEM.json`, the sidecar beside `STEM.csv` (the path may also be `STEM`)."""
    return stem_files(path)[1]


def read_sidecar(path, parsed: dict | None = None) -> tuple[dict, Path]:
    """Load the JSON sidecar of a recording given as `STEM`, `STEM.csv` or `STEM.json`.

    `parsed`: the sidecar already parsed from that file (by the command that recognised
    the recording, `gyrojax.commands.kinds.detect`): used as it is, not re-read.

    **Returns:** `(sidecar, sidecar_file)`; the dict is not validated beyond being a JSON
    object. Raises `RecordingError` if the file is missing or is not a JSON object.
    """
    csv_file, side = stem_files(path)
    if parsed is not None:
        return parsed, side
    if not side.exists():
        raise RecordingError(
            f"{side}: missing sidecar for {csv_file} (expected STEM.json beside it)"
        )
    try:
        meta = json.loads(side.read_text(encoding="utf-8-sig"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RecordingError(f"{side}: not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise RecordingError(f"{side}: sidecar must be a JSON object, got {type(meta).__name__}")
    return meta, side


# --- sidecar readers ----------------------------------------------------------------

_MISSING = object()


def dotted(where: str, key: str) -> str:
    """The full key `where.key` (`key` alone at the top level, `where == ""`)."""
    return f"{where}.{key}" if where else key


def _label(where: str, key: str) -> str:
    return f"key '{dotted(where, key)}'"


def check_format(meta, expected: str, file) -> None:
    """Refuse a sidecar that is not a JSON object or whose `format` is not `expected`."""
    if not isinstance(meta, dict):
        raise RecordingError(f"{file}: sidecar must be a JSON object")
    if "format" not in meta:
        raise RecordingError(f"{file}: missing key 'format' (expected '{expected}')")
    if meta["format"] != expected:
        raise RecordingError(f"{file}: key 'format' is {meta['format']!r}, expected '{expected}'")


def section(d: dict, key: str, where: str, file) -> dict:
    """The JSON object at `where.key`.

    **Arguments:**

    - `d`: the object that holds it (the sidecar itself at the top level).
    - `key`: its key in `d`.
    - `where`: the dotted key of `d` (`""` at the top level), for messages.
    - `file`: the sidecar's path, for messages.
    """
    if key not in d:
        raise RecordingError(f"{file}: missing {_label(where, key)} (expected a JSON object)")
    v = d[key]
    if not isinstance(v, dict):
        raise RecordingError(f"{file}: {_label(where, key)} must be a JSON object, got {v!r}")
    return v


def _rule(file, where: str, key: str, rule: Callable, value):
    try:
        return rule(value, _label(where, key))
    except ConfigError as e:
        raise RecordingError(f"{file}: {e}") from None


def number(
    d: dict,
    key: str,
    where: str,
    file,
    *,
    integer: bool = False,
    positive: bool = False,
    check: Callable | None = None,
    default=_MISSING,
):
    """The finite number at `where.key`, optionally an integer, > 0, or passing a rule.

    **Arguments:**

    - `d`, `key`, `where`, `file`: as for `section`.
    - `integer`: require a whole number (`16` or `16.0`); returns an `int`.
    - `positive`: require > 0 (`check_positive`).
    - `check`: a rule `check(value, name)` (one of the `check_*` of this module) applied
      to the value; its `ConfigError` becomes a `RecordingError` naming file and key.
    - `default`: returned when the key is absent; without it the key is required.

    **Returns:** a `float`, or an `int` with `integer=True` (or what `check` returns).
    """
    if key not in d:
        if default is not _MISSING:
            return default
        raise RecordingError(f"{file}: missing {_label(where, key)}")
    v = d[key]
    if not _is_real(v) or not math.isfinite(v):
        raise RecordingError(f"{file}: {_label(where, key)} must be a finite number, got {v!r}")
    if integer:
        if v != int(v):
            raise RecordingError(f"{file}: {_label(where, key)} must be an integer, got {v!r}")
        v = int(v)
    else:
        v = float(v)
    if positive:
        v = type(v)(_rule(file, where, key, check_positive, v))
    if check is not None:
        v = _rule(file, where, key, check, v)
    return v


def flag(d: dict, key: str, where: str, file) -> bool:
    """The JSON boolean at `where.key` (required)."""
    v = d.get(key)
    if not isinstance(v, bool):
        raise RecordingError(f"{file}: {_label(where, key)} must be true or false, got {v!r}")
    return v


def number_list(d: dict, key: str, where: str, file) -> np.ndarray:
    """The non-empty JSON list of finite numbers at `where.key`, as a float64 array."""
    v = d.get(key)
    if not isinstance(v, list) or not v or not all(_is_real(x) and math.isfinite(x) for x in v):
        raise RecordingError(
            f"{file}: {_label(where, key)} must be a non-empty list of finite numbers"
        )
    return np.asarray(v, dtype=np.float64)


def lpf_block(d: dict, key: str, where: str, file, *, sample_rate_hz: float) -> tuple[int, float]:
    """The LPF object at `where.key`: `{"kind": "butterworth", "order": N, "cutoff_hz": f}`.

    `kind` may be absent (Butterworth); `order` must pass `check_lpf_order` and
    `cutoff_hz` `check_lpf_cutoff_hz` at `sample_rate_hz`.

    **Returns:** `(order, cutoff_hz)`.
    """
    lpf = section(d, key, where, file)
    here = dotted(where, key)
    kind = lpf.get("kind", LPF_KIND)
    if kind != LPF_KIND:
        raise RecordingError(f"{file}: {_label(here, 'kind')} is {kind!r}, expected '{LPF_KIND}'")
    order = number(lpf, "order", here, file, integer=True, check=check_lpf_order)
    cutoff_hz = number(
        lpf,
        "cutoff_hz",
        here,
        file,
        check=lambda v, name: check_lpf_cutoff_hz(v, sample_rate_hz, name),
    )
    return order, cutoff_hz


@contextlib.contextmanager
def config_errors_at(file, keys: Mapping[str, str]) -> Iterator[None]:
    """Turn a `ConfigError` raised inside the block into a `RecordingError` for `file`.

    Any other `ValueError` a config's `__post_init__` raises is treated the same way (a
    config not yet on these rules); a `RecordingError` passes through unchanged.

    A rule's message starts with the field it is about; where that field is one of
    `keys` (field name -> full sidecar key), the message names the sidecar key instead:
    `lpf_order must be in 1..12, got 0` becomes `FILE: key 'lpf.order' must be in 1..12,
    got 0`. Other messages are kept, after `FILE: `.

    **Arguments:**

    - `file`: the sidecar's path.
    - `keys`: the sidecar key of each config field the block builds.
    """
    try:
        yield
    except RecordingError:
        raise
    except ValueError as e:
        message = str(e)
        for field in sorted(keys, key=len, reverse=True):
            if message.startswith(field + " "):
                message = f"key '{keys[field]}'{message[len(field) :]}"
                break
        raise RecordingError(f"{file}: {message}") from None


def adc_bits_key(section: Mapping, where: str, file) -> int | None:
    """The ADC width of a sidecar section: `null` or absent for an ideal ADC, else 2..32."""
    if section.get("adc_bits") is None:
        return None
    return number(
        section,
        "adc_bits",
        where,
        file,
        integer=True,
        check=lambda v, name: check_adc_bits(v, name, ideal="null or absent"),
    )
