r"""Lab frequency-response tables: settled responses, one row per frequency, no sidecar.

A frequency-response analyser, a lock-in's sweeper or a network analyser writes one row
per drive frequency with the settled complex response there. `read_response_table`
reads CSV/text (header names matched by base and unit, `,`/`;`/tab separators, decimal
commas, `#`/`%` comments), Touchstone and Nanonis files into a `ResponseTable`;
`fitting.table.fit.fit_response_table` fits it. Every malformed input is a
`RecordingError` naming the file, and the row (the file's line number) and column.

Public names: `read_response_table`, `ResponseTable`, `looks_like_response_table`,
`write_response_table`, `format_response_table`, `RECOGNISED_NAMES`, `COLUMN_ROLES`,
`SUPPORTED_FORMATS`.

docs/design.md §5 ("Lab tables": inputs, columns, units).
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import ConfigError, RecordingError

__all__ = [
    "ABSURD_VALUE",
    "COLUMN_ROLES",
    "MAX_FREQUENCY_HZ",
    "MAX_PHASE_TURNS",
    "RECOGNISED_NAMES",
    "ResponseTable",
    "format_response_table",
    "looks_like_response_table",
    "read_response_table",
    "write_response_table",
]

COLUMN_ROLES = ("freq_hz", "x", "y", "amplitude", "amplitude_db", "phase")
"""The keys a `columns` mapping may use."""
RECOGNISED_NAMES = {
    "freq_hz": ("freq_hz", "frequency", "frequency_hz", "freq"),
    "x": ("x",),
    "y": ("y",),
    "amplitude": ("amplitude", "r", "magnitude", "mag", "amp"),
    "amplitude_db": ("amplitude_db", "magnitude_db"),
    "phase": ("phase_deg", "phase_rad", "phase"),
}
"""The header names recognised for each role, lower case, in order of preference (as
shown in messages; a name is matched by its base, without a unit: `freq_khz`,
`Frequency (MHz)`, `mag_db`, `Amplitude (dBm)`, `phase_mdeg` are all recognised)."""
_BASES = {
    "freq_hz": ("freq", "frequency"),
    "x": ("x",),
    "y": ("y",),
    "amplitude": ("amplitude", "r", "magnitude", "mag", "amp"),
    "amplitude_db": (),
    "phase": ("phase",),
}
_UNIT_TOKENS = ("hz", "khz", "mhz", "ghz", "db", "dbm", "dbv", "dbu", "deg", "rad", "mdeg", "mrad")
"""Units written as a name's last `_` token (`freq_khz`, `amplitude_db`, `phase_rad`)."""
_PHASE_UNITS = {"deg": math.pi / 180.0, "rad": 1.0, "mdeg": math.pi / 180e3, "mrad": 1e-3}
"""Radians per unit of each phase unit understood."""
SUPPORTED_FORMATS = (
    "a CSV or text table with a header naming a frequency column and x,y or amplitude,phase "
    "(separated by , ; tab or spaces; #/% comment lines and a preamble before the header "
    "are skipped; Zurich Instruments LabOne sweeper exports are such tables)",
    "a Touchstone network-analyser file (.s1p, .s2p, ...; --s-param picks the parameter)",
    "a Nanonis frequency-sweep .dat ([DATA] with Frequency Shift, Center Frequency, "
    "Amplitude, Phase)",
    "plain numeric columns without a header, with --columns freq_hz=N,x=N,y=N (or "
    "amplitude=N,phase=N; N the column number from 1)",
)
"""What `read_response_table` reads, as its messages list them."""

ABSURD_VALUE = 1e100
"""No measured response, in any unit, is larger; squares of larger values overflow."""
MAX_FREQUENCY_HZ = 1e10
"""10 GHz: above any lock-in or MEMS resonator (and far below a float's range)."""
MAX_PHASE_TURNS = 1e4
"""A phase of more turns than this cannot come from a sweep (and trigonometry of huge
arguments loses every digit)."""
_MAX_DB = 20.0 * math.log10(ABSURD_VALUE)
_RAD_LIMIT = 2.0 * math.pi + 0.5
"""A phase in radians by LabOne's convention beyond this is taken for degrees."""
_RAD_SPAN = 1.5
"""A phase said to be in degrees, all within ±π and spanning more than this, is radians:
a resonance turns the phase by ~180° (~π rad), and in degrees a swing of 1.5° is a
resonance 100× below its background, which a table would not be taken of."""
_DEG_SPAN_LIMIT = 3600.0
"""A phase said to be in degrees spanning more than 10 turns is taken for millidegrees."""
_DECIMAL_COMMA = re.compile(r"[+-]?\d*,\d*(?:[eE][+-]?\d+)?")
_UNIT_SUFFIX = re.compile(r"^(.*?)\s*[\(\[]\s*([^\)\]]*?)\s*[\)\]]\s*$")
"""A header name ending in a unit in brackets: `Frequency (Hz)`, `phase [deg]`."""
_FREQUENCY_UNITS = {"hz": 1.0, "khz": 1e3, "MHz": 1e6, "ghz": 1e9, "mHz": 1e-3}
_DEG_TOKEN = re.compile(r"(?:^|[^a-z])(?:deg|degs|degree|degrees)(?:[^a-z]|$)|°")
_RAD_TOKEN = re.compile(r"(?:^|[^a-z])(?:rad|rads|radian|radians)(?:[^a-z]|$)")
_MDEG_TOKEN = re.compile(r"(?:^|[^a-z])(?:mdeg|millidegrees?)(?:[^a-z]|$)")
_MRAD_TOKEN = re.compile(r"(?:^|[^a-z])(?:mrad|milliradians?)(?:[^a-z]|$)")
_TOUCHSTONE_SUFFIX = re.compile(r"\.s\d+p$", re.IGNORECASE)
_TOUCHSTONE_OPTION = re.compile(r"^#\s*(?:hz|khz|mhz|ghz)\b", re.IGNORECASE)
_S_PARAM = re.compile(r"^s(\d)(\d)$|^s(\d+),(\d+)$", re.IGNORECASE)
_MAX_HEADER_SCAN = 2000
"""Lines searched for the header (a preamble is shorter)."""


@dataclass(frozen=True)
class ResponseTable:
    r"""A frequency-response table in memory: one settled complex response per row.

    Rows are kept in the file's order (the acquisition order, which drift follows);
    frequencies may repeat and need not be monotone.

    **Arguments:**

    - `freq_hz`: drive frequency of each row, Hz.
    - `response`: complex response $z = x + iy$ of each row, in the table's unit.
    - `rows`: the file line of each row (for messages); `2, 3, …` for a table made in
      memory.
    - `path`: the file it was read from, if any.
    - `columns`: `{role: header name as written}` for the columns used.
    - `phase_unit`: `"deg"` or `"rad"` when the response was given as amplitude and
      phase, else `None`.
    - `delimiter`: the field separator of the file.
    - `notes`: remarks on how the file was read.
    """

    freq_hz: np.ndarray
    response: np.ndarray
    rows: np.ndarray
    path: Path | None = None
    columns: dict = field(default_factory=dict)
    phase_unit: str | None = None
    delimiter: str | None = ","  # None: whitespace
    notes: tuple[str, ...] = ()

    @classmethod
    def from_arrays(cls, freq_hz, response, *, rows=None, name: str = "<memory>"):
        """A table from arrays, checked as a file's rows would be.

        **Arguments:**

        - `freq_hz`: frequencies, Hz, shape `(n,)`.
        - `response`: complex responses, shape `(n,)`.
        - `rows`: row numbers for messages (default `2, …, n + 1`, as if a header
          were row 1).
        - `name`: what to call the table in messages.

        **Returns:** a `ResponseTable`; raises `RecordingError` for non-finite, absurd or
        non-positive values, or fewer than two distinct frequencies.
        """
        f = np.asarray(freq_hz, dtype=np.float64).reshape(-1)
        z = np.asarray(response, dtype=np.complex128).reshape(-1)
        if f.shape != z.shape:
            raise RecordingError(
                f"{name}: {f.size} frequencies but {z.size} responses; one of each per row"
            )
        r = np.arange(2, f.size + 2) if rows is None else np.asarray(rows, dtype=np.int64)
        for i in range(f.size):
            _check_value(name, int(r[i]), "freq_hz", float(f[i]), "freq_hz")
            _check_value(name, int(r[i]), "x", float(z[i].real), "x")
            _check_value(name, int(r[i]), "y", float(z[i].imag), "y")
        _check_table(name, f, z, r)
        return cls(freq_hz=f, response=z, rows=r)

    @property
    def name(self) -> str:
        return str(self.path) if self.path is not None else "<memory>"

    @property
    def n_points(self) -> int:
        return int(self.freq_hz.size)

    @property
    def amplitude(self) -> np.ndarray:
        """$|z|$ per row."""
        return np.abs(self.response)

    @property
    def phase_deg(self) -> np.ndarray:
        """$\\arg z$ per row, degrees in $(-180, 180]$."""
        return np.degrees(np.angle(self.response))


# --- reading -------------------------------------------------------------------------


def read_response_table(
    path, columns: Mapping[str, str] | None = None, phase_unit=None, s_param: str | None = None
):
    """Read and validate a frequency-response table (see the module docstring).

    **Arguments:**

    - `path`: the CSV file.
    - `columns`: `{role: header name}` for columns whose names are not recognised;
      roles are `COLUMN_ROLES`. Mapped roles replace the recognised names; the others
      are still looked up. Mapping `x`/`y` selects the Cartesian form, `amplitude`,
      `amplitude_db` or `phase` the polar one.
    - `phase_unit`: `"deg"`, `"rad"`, `"mdeg"`, or `None` to take it from the column's
      name (`phase` alone is radians, LabOne's convention).
    - `s_param`: for a Touchstone file, which parameter (`"S21"`; default S21 of a
      two-port, S11 of a one-port).

    **Returns:** a `ResponseTable` in file order. Raises `RecordingError` naming file, row
    and column for any malformed input, `ConfigError` for a bad `columns` or
    `phase_unit` argument.
    """
    path = Path(path)
    mapping = _check_mapping(columns)
    if phase_unit is not None and phase_unit not in _PHASE_UNITS:
        raise ConfigError(
            f"phase_unit must be one of {', '.join(_PHASE_UNITS)}, got {phase_unit!r}"
        )
    _check_path(path)
    if _TOUCHSTONE_SUFFIX.search(path.name):
        if mapping or phase_unit is not None:
            raise ConfigError(
                f"{path}: a Touchstone file names its own columns; columns and phase_unit "
                f"(CLI --columns, --phase-unit) do not apply (--s-param picks the parameter)"
            )
        return _read_touchstone(path, s_param)
    if s_param is not None:
        raise ConfigError(
            f"{path}: s_param (CLI --s-param) applies to Touchstone files (.s1p, .s2p, ...)"
        )
    text = _read_text(path)
    lines = text.splitlines()
    header_at, data_at = _find_header(path, lines, mapping)
    if header_at is None:  # plain numeric columns: names are the column numbers
        header_row = data_at + 1
        delimiter = _delimiter(lines[data_at])
        n_fields = len(_split(lines[data_at], delimiter, path, header_row))
        names = [str(k + 1) for k in range(n_fields)]
        first_data = data_at
    else:
        header_row = header_at + 1
        delimiter = _delimiter(lines[header_at])
        names = _header_names(lines[header_at], delimiter, path, header_row)
        first_data = header_at + 1
    used, form = _choose_columns(path, header_row, names, mapping)
    notes = []
    if header_at is not None and _preamble_lines(lines, header_at):
        notes.append(
            f"{_preamble_lines(lines, header_at)} preamble lines before the header (row "
            f"{header_row}) were skipped"
        )
    freq_scale = _frequency_scale(path, header_row, names[used["freq_hz"]], notes)
    unit = None
    amp_db = form == "polar" and (
        "amplitude_db" in used or _is_db(names[used.get("amplitude", used.get("amplitude_db"))])
    )
    if form == "polar":
        unit, unit_said = _phase_unit(names[used["phase"]], phase_unit, "phase" in mapping, notes)

    cols = {role: [] for role in used}
    row_numbers = []
    decimal_comma = False
    for i in range(first_data, len(lines)):
        s = lines[i].strip()
        if not s or s[0] in "#%":
            continue
        row = i + 1
        fields = _split(lines[i], delimiter, path, row)
        if len(fields) == len(names) + 1 and not fields[-1].strip():
            fields.pop()
        if len(fields) != len(names):
            raise RecordingError(
                f"{path}: row {row} has {len(fields)} fields, the header (row {header_row}) "
                f"has {len(names)}"
            )
        for role, j in used.items():
            v, comma = _number(fields[j], delimiter, path, row, names[j])
            decimal_comma |= comma
            if role in ("freq_hz", "freq_center") and math.isfinite(v):
                v *= freq_scale
            check_role = "amplitude_db" if role == "amplitude" and amp_db else role
            if role == "freq_hz" and "freq_center" in used:
                check_role = "freq_shift"
            _check_value(path, row, names[j], v, check_role)
            cols[role].append(v)
        row_numbers.append(row)

    rows = np.asarray(row_numbers, dtype=np.int64)
    f = np.asarray(cols["freq_hz"], dtype=np.float64)
    if "freq_center" in used:
        f = f + np.asarray(cols["freq_center"], dtype=np.float64)
        notes.append(
            f"frequency = '{names[used['freq_center']]}' + '{names[used['freq_hz']]}' "
            f"(a Nanonis frequency sweep)"
        )
        for k in range(f.size):
            _check_value(path, int(rows[k]), names[used["freq_hz"]], float(f[k]), "freq_hz")
    if form == "cartesian":
        z = np.asarray(cols["x"], dtype=np.float64) + 1j * np.asarray(cols["y"], dtype=np.float64)
    else:
        amp_role = "amplitude" if "amplitude" in used else "amplitude_db"
        amp = np.asarray(cols[amp_role], dtype=np.float64)
        if amp_db:
            amp = 10.0 ** (amp / 20.0)
            notes.append(
                f"column '{names[used[amp_role]]}' was read as dB (amplitude "
                f"10^(dB/20); the dB reference scales the gain only, not f or Q)"
            )
        phase = np.asarray(cols["phase"], dtype=np.float64)
        _check_phase_span(path, rows, names[used["phase"]], phase, unit, unit_said)
        z = amp * np.exp(1j * phase * _PHASE_UNITS[unit])
    _check_table(path, f, z, rows)
    if decimal_comma:
        notes.append("numbers with a decimal comma were read as decimal points")
    return ResponseTable(
        freq_hz=f,
        response=z,
        rows=rows,
        path=path,
        columns={role: names[j] for role, j in used.items()},
        phase_unit=unit,
        delimiter=delimiter,
        notes=tuple(notes),
    )


def looks_like_response_table(path) -> bool:
    """Whether `path` is a table: a Touchstone name, or a header (after any preamble)
    that names a frequency and a response pair.

    Reads at most the first lines; never raises. A `gyrojax-sweep/1` recording (columns
    `time_s`, `d_i`, `d_q`) is not a table. For the command line, to choose between
    `read_sweep` and `read_response_table` when a CSV has no sidecar.
    """
    path = Path(path)
    if _TOUCHSTONE_SUFFIX.search(path.name):
        return path.is_file()
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as fh:
            lines = [line for _, line in zip(range(_MAX_HEADER_SCAN), fh, strict=False)]
        header_at, _ = _find_header(path, lines, {})
        if header_at is None:
            return False
        names = _header_names(lines[header_at], _delimiter(lines[header_at]), path, 1)
        return not {"d_i", "d_q"} <= {n.lower() for n in names}
    except (OSError, RecordingError, ConfigError):
        return False


# --- writing ------------------------------------------------------------------------

_STYLES = {
    "x_y": ("freq_hz", "x", "y"),
    "amplitude_phase_deg": ("freq_hz", "amplitude", "phase_deg"),
}


def format_response_table(
    freq_hz, response, *, style: str = "x_y", delimiter: str = ",", comments=()
) -> str:
    """CSV text of a table, floats written with `repr` (float64 reads back exactly).

    **Arguments:**

    - `freq_hz`, `response`: frequencies (Hz) and complex responses, in row order.
    - `style`: `"x_y"` (columns `freq_hz,x,y`) or `"amplitude_phase_deg"` (columns
      `freq_hz,amplitude,phase_deg`).
    - `delimiter`: `","`, `";"` or `"\\t"`.
    - `comments`: lines written first, each prefixed with `# `.

    **Returns:** the text, ending in a newline.
    """
    if style not in _STYLES:
        raise ConfigError(f"style must be one of {', '.join(_STYLES)}, got {style!r}")
    if delimiter not in (",", ";", "\t"):
        raise ConfigError(f"delimiter must be ',', ';' or a tab, got {delimiter!r}")
    f = np.asarray(freq_hz, dtype=np.float64).reshape(-1)
    z = np.asarray(response, dtype=np.complex128).reshape(-1)
    if style == "x_y":
        data = (f, z.real, z.imag)
    else:
        data = (f, np.abs(z), np.degrees(np.angle(z)))
    lines = [f"# {c}" for c in comments]
    lines.append(delimiter.join(_STYLES[style]))
    for row in zip(*data, strict=True):
        lines.append(delimiter.join(repr(float(v)) for v in row))
    return "\n".join(lines) + "\n"


def write_response_table(path, freq_hz, response, **kw) -> Path:
    """Write `format_response_table(freq_hz, response, **kw)` to `path`, atomically."""
    from .io import atomic_write_text

    atomic_write_text(path, format_response_table(freq_hz, response, **kw))
    return Path(path)


# --- private ------------------------------------------------------------------------


def _supported() -> str:
    return "supported: " + "; ".join(SUPPORTED_FORMATS)


def _check_path(path: Path) -> None:
    if path.is_dir():
        raise RecordingError(f"{path}: is a folder, not a table file ({_supported()})")
    if not path.exists():
        raise RecordingError(f"{path}: does not exist")


def _read_touchstone(path: Path, s_param: str | None) -> ResponseTable:
    """A Touchstone file through `skrf.Network`: frequency and one S-parameter."""
    try:
        import skrf
    except ImportError:  # a dependency: only a broken installation lacks it
        raise RecordingError(
            f"{path}: reading Touchstone needs scikit-rf (pip install scikit-rf)"
        ) from None
    try:
        net = skrf.Network(str(path))
    except Exception as e:  # skrf raises many kinds on a malformed file
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise RecordingError(f"{path}: not a readable Touchstone file ({msg})") from None
    ports = int(net.nports)
    if s_param is None:
        i, j = (1, 0) if ports >= 2 else (0, 0)
    else:
        m = _S_PARAM.match(s_param.strip())
        if not m:
            raise ConfigError(f"s_param must be like 'S21' or 'S1,2', got {s_param!r}")
        a, b = (m.group(1), m.group(2)) if m.group(1) else (m.group(3), m.group(4))
        i, j = int(a) - 1, int(b) - 1
        if not (0 <= i < ports and 0 <= j < ports):
            raise ConfigError(
                f"{path}: {s_param!r} is not a parameter of this {ports}-port file "
                f"(S11 .. S{ports}{ports})"
            )
    name = f"S{i + 1}{j + 1}"
    f = np.asarray(net.f, dtype=np.float64)
    z = np.asarray(net.s[:, i, j], dtype=np.complex128)
    rows = np.arange(1, f.size + 1)
    for k in range(f.size):
        _check_value(path, int(rows[k]), "frequency", float(f[k]), "freq_hz")
        _check_value(path, int(rows[k]), name, float(z[k].real), "x")
        _check_value(path, int(rows[k]), name, float(z[k].imag), "y")
    _check_table(path, f, z, rows)
    how = (
        "the default of a two-port"
        if s_param is None and ports >= 2
        else ("the only parameter of a one-port" if ports == 1 else "as asked")
    )
    z0 = np.unique(np.asarray(net.z0).real)
    notes = (
        f"Touchstone {ports}-port file read with scikit-rf: {name} ({how}), reference "
        f"impedance {', '.join(f'{v:g}' for v in z0)} ohm; rows are the file's data points "
        f"(1 = the first)",
    )
    return ResponseTable(
        freq_hz=f,
        response=z,
        rows=rows,
        path=path,
        columns={"freq_hz": "frequency", "s_param": name},
        phase_unit=None,
        delimiter=" ",
        notes=notes,
    )


def _is_numeric_line(line: str, path) -> bool:
    fields = _split(line, _delimiter(line), path, 0)
    if len(fields) and not fields[-1].strip():
        fields = fields[:-1]
    if len(fields) < 2:
        return False
    for cell in fields:
        c = cell.strip()
        try:
            float(c)
        except ValueError:
            if not (_DECIMAL_COMMA.fullmatch(c) and any(ch.isdigit() for ch in c)):
                return False
    return True


def _find_header(path, lines, mapping):
    """`(header index or None, first data index)`: the header is the line nearest
    before the data that names the columns; lines above it are a preamble."""
    candidates = []
    data_at = None
    for i, line in enumerate(lines[:_MAX_HEADER_SCAN]):
        s = line.strip()
        if not s or s[0] in "#%":
            continue
        if _is_numeric_line(line, path):
            data_at = i
            break
        candidates.append(i)
    if not candidates and data_at is None:
        raise RecordingError(
            f"{path}: no header row (the file is empty or holds only blank and #/% comment lines)"
        )
    first_error = None
    for i in candidates:
        names = _header_names(lines[i], _delimiter(lines[i]), path, i + 1)
        try:
            _choose_columns(path, i + 1, names, mapping)
        except RecordingError as e:
            first_error = first_error or e
            continue
        return i, data_at
    if candidates:
        if len(candidates) == 1 or data_at is None:
            raise first_error
        last = candidates[-1]
        names = _header_names(lines[last], _delimiter(lines[last]), path, last + 1)
        try:
            _choose_columns(path, last + 1, names, mapping)
        except RecordingError as e:
            raise RecordingError(
                f"{e} (rows {candidates[0] + 1}–{last} above it were read as a preamble); "
                f"{_supported()}"
            ) from None
    if data_at is not None and mapping and all(v.isdigit() for v in mapping.values()):
        return None, data_at
    k = len(_split(lines[data_at], _delimiter(lines[data_at]), path, data_at + 1))
    option = next((ln for ln in lines[:data_at] if _TOUCHSTONE_OPTION.match(ln.strip())), None)
    if option is not None:
        raise RecordingError(
            f"{path}: has a Touchstone option line {option.strip()!r}; name the file .s1p or "
            f".s2p (by its number of ports) to read it as Touchstone"
        )
    raise RecordingError(
        f"{path}: no header: row {data_at + 1}, the first data row, has {k} numeric "
        f"columns and no line above names them; say which is which with --columns "
        f"freq_hz=N,x=N,y=N (column numbers from 1); {_supported()}"
    )


def _header_names(line, delimiter, path, row) -> list[str]:
    header = _split(line, delimiter, path, row)
    while header and not header[-1].strip():
        header.pop()
    return [h.strip().strip("\"'").strip() for h in header]


def _preamble_lines(lines, header_at) -> int:
    return sum(1 for ln in lines[:header_at] if ln.strip() and ln.strip()[0] not in "#%")


def _is_db(name: str) -> bool:
    unit = _split_unit(name)[1]
    return unit is not None and unit.lower().startswith("db")


def _check_mapping(columns) -> dict:
    if columns is None:
        return {}
    if not isinstance(columns, Mapping):
        raise ConfigError(f"columns must be a mapping {{role: header name}}, got {columns!r}")
    out = {}
    for role, name in columns.items():
        if role not in COLUMN_ROLES:
            raise ConfigError(
                f"columns: unknown role {role!r} (roles are {', '.join(COLUMN_ROLES)})"
            )
        if not isinstance(name, str) or not name.strip():
            raise ConfigError(f"columns: the header name for {role!r} must be a non-empty string")
        out[role] = name.strip()
    cart = {"x", "y"} & out.keys()
    polar = {"amplitude", "amplitude_db", "phase"} & out.keys()
    if cart and polar:
        raise ConfigError(
            f"columns maps both Cartesian ({', '.join(sorted(cart))}) and polar "
            f"({', '.join(sorted(polar))}) roles; map x,y or amplitude,phase"
        )
    if {"amplitude", "amplitude_db"} <= out.keys():
        raise ConfigError("columns maps both 'amplitude' and 'amplitude_db'; map one")
    return out


def _read_text(path: Path) -> str:
    try:
        with open(path, encoding="utf-8-sig", newline="") as fh:
            return fh.read()
    except FileNotFoundError:
        raise RecordingError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise RecordingError(f"{path}: is a directory, expected a CSV file") from None
    except UnicodeDecodeError as e:
        raise RecordingError(f"{path}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise RecordingError(f"{path}: cannot open ({e.strerror})") from None


def _delimiter(header_line: str) -> str | None:
    """`;`, `,` or a tab if the line has one (in that order), else `None` (spaces)."""
    for d in (";", ",", "\t"):
        if d in header_line:
            return d
    return None


def _split(line: str, delimiter: str | None, path: Path, row: int) -> list[str]:
    if delimiter is None:
        return line.split()
    try:
        return next(csv.reader(io.StringIO(line), delimiter=delimiter), [])
    except csv.Error as e:
        raise RecordingError(f"{path}: row {row}: unreadable ({e})") from None


def _choose_columns(path, header_row, names, mapping):
    """`({role: index}, "cartesian" | "polar")`; raises `RecordingError` if lacking."""
    lower = [_base_name(n) for n in names]
    where = f"{path}: row {header_row} (header)"
    have = ", ".join(repr(n) for n in names if n) or "nothing"

    def index_of_mapped(role):
        want = mapping[role]
        hits = [j for j, n in enumerate(names) if n.lower() == want.lower()]
        if not hits:
            hits = [j for j, n in enumerate(lower) if n == _base_name(want)]
        if not hits:
            raise RecordingError(
                f"{where}: no column {want!r}, which columns maps to {role!r} (header has {have})"
            )
        if len(hits) > 1:
            raise RecordingError(f"{where}: column {want!r} appears more than once")
        return hits[0]

    def find(role):
        if role in mapping:
            return index_of_mapped(role)
        for candidate in _BASES[role]:
            hits = [j for j, n in enumerate(lower) if n == candidate]
            if len(hits) > 1:
                raise RecordingError(f"{where}: column {names[hits[0]]!r} appears more than once")
            if hits:
                return hits[0]
        return None

    def accepted(role):
        return "/".join(RECOGNISED_NAMES[role])

    hint = (
        "map other names with columns={'freq_hz': ..., 'amplitude': ..., 'phase': ...} "
        "(CLI --columns)"
    )
    freq = find("freq_hz")
    center = None
    if freq is None and "freq_hz" not in mapping:
        shift = [j for j, n in enumerate(lower) if n == "frequency_shift"]
        centre = [j for j, n in enumerate(lower) if n in ("center_frequency", "centre_frequency")]
        if len(shift) == 1 and len(centre) == 1:
            freq, center = shift[0], centre[0]
    if freq is None:
        raise RecordingError(
            f"{where}: missing a frequency column (accepted: {accepted('freq_hz')}; header "
            f"has {have}); {hint}"
        )
    if "freq_hz" not in mapping:
        others = [names[j] for j, n in enumerate(lower) if n in _BASES["freq_hz"] and j != freq]
        if others:
            raise RecordingError(
                f"{where}: both {names[freq]!r} and {others[0]!r} name a frequency; say "
                f"which with columns={{'freq_hz': ...}} (CLI --columns)"
            )
    mapped_polar = {"amplitude", "amplitude_db", "phase"} & mapping.keys()
    x = y = None
    if not mapped_polar:
        x, y = find("x"), find("y")
        if x is not None and y is not None:
            used = {"freq_hz": freq, "x": x, "y": y}
            if center is not None:
                used["freq_center"] = center
            return used, "cartesian"
    amp, amp_db, phase = find("amplitude"), find("amplitude_db"), find("phase")
    if "amplitude" in mapping:
        amp_db = None
    elif "amplitude_db" in mapping or (amp is None and amp_db is not None):
        amp = None
    if (amp is not None or amp_db is not None) and phase is not None:
        used = {"freq_hz": freq, "phase": phase}
        if amp is not None:
            used["amplitude"] = amp
        else:
            used["amplitude_db"] = amp_db
        if center is not None:
            used["freq_center"] = center
        return used, "polar"
    if x is not None or y is not None:
        missing = "y" if y is None else "x"
        raise RecordingError(
            f"{where}: has column {names[x if x is not None else y]!r} but no {missing!r}; "
            f"the response needs x and y, or amplitude and phase (header has {have}); {hint}"
        )
    if amp is not None or amp_db is not None:
        raise RecordingError(
            f"{where}: has an amplitude column but no phase column (accepted: "
            f"{accepted('phase')}; header has {have}); a fit needs the complex response; "
            f"{hint}"
        )
    if phase is not None:
        raise RecordingError(
            f"{where}: has a phase column but no amplitude column (accepted: "
            f"{accepted('amplitude')} or {accepted('amplitude_db')}; header has {have}); "
            f"{hint}"
        )
    raise RecordingError(
        f"{where}: missing the response columns: expected x and y, or an amplitude "
        f"({accepted('amplitude')}, or {accepted('amplitude_db')}) and a phase "
        f"({accepted('phase')}); header has {have}; {hint}"
    )


def _split_unit(name: str):
    """`(base, unit)`: a unit in brackets (`Freq (kHz)`) or as the last `_` token
    (`freq_khz`, `phase_deg`); base lower case with spaces as underscores."""
    m = _UNIT_SUFFIX.match(name.strip())
    if m and m.group(1).strip():
        return re.sub(r"\s+", "_", m.group(1).strip().lower()), m.group(2).strip()
    base = re.sub(r"\s+", "_", name.strip().lower())
    head, sep, tail = base.rpartition("_")
    if sep and head and tail in _UNIT_TOKENS:
        return head, tail
    return base, None


def _base_name(name: str) -> str:
    """`name` without its unit, lower case, spaces as underscores."""
    return _split_unit(name)[0]


def _frequency_scale(path, header_row: int, name: str, notes=None) -> float:
    """Hz per unit of the frequency column, from its unit (`Freq (kHz)`, `freq_mhz`)."""
    m = _UNIT_SUFFIX.match(name.strip())
    if not m or not m.group(1).strip():
        unit = _split_unit(name)[1]
        if unit is None or unit == "hz":
            return 1.0
        scale = {"khz": 1e3, "mhz": 1e6, "ghz": 1e9}.get(unit)
        if scale is None:
            raise RecordingError(
                f"{path}: row {header_row}, column '{name}': {unit!r} is not a frequency unit"
            )
        if notes is not None:
            shown = {"khz": "kHz", "mhz": "MHz", "ghz": "GHz"}[unit]
            notes.append(f"column '{name}' was read in {shown} (as its name says)")
        return scale
    unit = m.group(2).strip()
    scale = _FREQUENCY_UNITS.get(unit, _FREQUENCY_UNITS.get(unit.lower()))
    if scale is None or unit.lower() == "mhz" and unit not in ("MHz", "mHz"):
        raise RecordingError(
            f"{path}: row {header_row}, column '{name}': frequency unit {unit!r} is not "
            f"understood (Hz, kHz, MHz, GHz or mHz, as written)"
        )
    if notes is not None and scale != 1.0:
        notes.append(f"column '{name}' was read in {unit} (as its name says)")
    return scale


def _phase_unit(name: str, given, mapped: bool, notes=None):
    """`(unit, stated)`: the phase column's unit, and whether a name or the caller said it
    (not only LabOne's convention that plain `phase` is radians)."""
    low = name.lower()
    unit_token = _split_unit(name)[1]
    said = None
    if unit_token is not None and unit_token.lower() in _PHASE_UNITS:
        said = unit_token.lower()
    elif _MDEG_TOKEN.search(low):
        said = "mdeg"
    elif _MRAD_TOKEN.search(low):
        said = "mrad"
    elif _DEG_TOKEN.search(low):
        said = "deg"
    elif _RAD_TOKEN.search(low):
        said = "rad"
    if given is not None:
        if said is not None and said != given:
            if not mapped:
                raise ConfigError(
                    f"phase_unit={given!r} contradicts the phase column {name!r}, whose name "
                    f"says {said!r} (to read it as {given!r} anyway, map it: columns="
                    f"{{'phase': {name!r}}}, CLI --columns 'phase={name}')"
                )
            if notes is not None:
                notes.append(
                    f"the phase column '{name}' was read in {given}, as phase_unit says "
                    f"(its name says {said})"
                )
        return given, True
    if said is not None:
        return said, True
    if _base_name(name) == "phase":
        return "rad", False
    raise ConfigError(
        f"the phase column {name!r} does not say its unit: pass phase_unit='deg', 'rad' or "
        f"'mdeg' (CLI --phase-unit)"
    )


def _check_phase_span(path, rows, name, phase, unit, stated) -> None:
    """Refuse a phase column whose values contradict its unit (module docstring)."""
    if phase.size == 0:
        return
    k = int(np.argmax(np.abs(phase)))
    top, span = float(abs(phase[k])), float(np.ptp(phase))
    where = f"{path}: column '{name}'"
    if unit in ("rad", "mrad") and not stated and top > _RAD_LIMIT:
        raise RecordingError(
            f"{path}: row {rows[k]}, column '{name}': {float(phase[k])!r} "
            f"is beyond ±2π, so this column, read as radians (a column named "
            f"'phase' is radians, as LabOne writes it), looks like degrees; "
            f"pass phase_unit='deg' (CLI --phase-unit deg)"
        )
    if unit == "deg" and top <= math.pi + 1e-9 and span > _RAD_SPAN:
        raise RecordingError(
            f"{where}: read as degrees, but every value lies within ±π and they span "
            f"{span:.3g}: that is a phase in radians (a resonance turns the phase by ~180°); "
            f"rename the column, or map it with --columns 'phase={name}' --phase-unit rad"
        )
    if unit == "rad" and stated and top > _RAD_LIMIT and top <= 180.0 + 1e-6 and span > 2 * math.pi:
        raise RecordingError(
            f"{where}: read as radians, but the values reach {top:.4g} and span {span:.4g} "
            f"within ±180: that is a phase in degrees; rename the column, or map it with "
            f"--columns 'phase={name}' --phase-unit deg"
        )
    if unit == "deg" and span > _DEG_SPAN_LIMIT:
        raise RecordingError(
            f"{where}: read as degrees, the values span {span:.4g}° ({span / 360:.3g} turns): "
            f"millidegrees? map it with --columns 'phase={name}' --phase-unit mdeg"
        )
    if unit == "mdeg" and span <= 360.0:
        raise RecordingError(
            f"{where}: read as millidegrees, the values span only {span:.4g} mdeg "
            f"({span / 1e3:.3g}°) across the table: degrees or radians? map it with "
            f"--columns 'phase={name}' --phase-unit deg (or rad)"
        )


def _number(cell: str, delimiter: str | None, path, row: int, column: str):
    s = cell.strip()
    try:
        return float(s), False
    except ValueError:
        pass
    if delimiter != "," and _DECIMAL_COMMA.fullmatch(s) and any(c.isdigit() for c in s):
        try:
            return float(s.replace(",", ".")), True
        except ValueError:
            pass
    shown = s if len(s) <= 40 else s[:37] + "..."
    raise RecordingError(f"{path}: row {row}, column '{column}': {shown!r} is not a number")


def _check_value(path, row: int, column: str, v: float, role: str) -> None:
    where = f"{path}: row {row}, column '{column}'"
    if not math.isfinite(v):
        raise RecordingError(f"{where}: {v!r} is not finite")
    if role == "freq_shift":
        if abs(v) > MAX_FREQUENCY_HZ:
            raise RecordingError(f"{where}: frequency shift {v!r} Hz is absurd")
    elif role == "freq_hz":
        if v <= 0.0:
            raise RecordingError(f"{where}: frequency {v!r} Hz must be > 0")
        if v > MAX_FREQUENCY_HZ:
            raise RecordingError(
                f"{where}: frequency {v!r} Hz is absurd (above {MAX_FREQUENCY_HZ:g} Hz)"
            )
    elif role == "phase":
        if abs(v) > 360.0 * MAX_PHASE_TURNS:
            raise RecordingError(
                f"{where}: phase {v!r} is absurd (more than {MAX_PHASE_TURNS:g} turns)"
            )
    elif role == "amplitude_db":
        if abs(v) > _MAX_DB:
            raise RecordingError(f"{where}: {v!r} dB is absurd (beyond ±{_MAX_DB:g} dB)")
    else:
        if abs(v) > ABSURD_VALUE:
            raise RecordingError(f"{where}: {v!r} is absurd (beyond ±{ABSURD_VALUE:g})")
        if role == "amplitude" and v < 0.0:
            raise RecordingError(f"{where}: amplitude {v!r} is negative")


def _check_table(path, f, z, rows) -> None:
    n = f.size
    if n < 2:
        raise RecordingError(
            f"{path}: {n} data row{'s' if n != 1 else ''}; a table needs rows at many "
            f"frequencies across the resonance"
        )
    if np.all(f == f[0]):
        raise RecordingError(
            f"{path}: all {n} rows (rows {rows[0]}–{rows[-1]}) have frequency "
            f"{float(f[0])!r} Hz; a table must span a band"
        )
    if not np.any(z != 0):
        raise RecordingError(f"{path}: the response is zero in every row")
