"""Property-based: malformed recordings and telemetry end in `RecordingError`, nothing else.

Hypothesis draws random malformations of a valid sweep recording (a tiny chirp) and of
the bundled telemetry log (cells replaced by text, NaN, infinities, huge or empty
values; rows deleted, duplicated or cut; headers renamed; columns dropped; bytes that
are not UTF-8; sidecar keys deleted or set to values of any JSON type; a sidecar that is
not JSON). The readers must either accept the file (some malformations are harmless)
or raise `RecordingError` whose message names the file: no other exception, no
traceback for a user.
"""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gyrojax.errors import RecordingError
from gyrojax.io import SweepRecording, read_sweep, write_sweep
from gyrojax.stimulus import Chirp
from gyrojax.sweep import SweepConfig
from gyrojax.telemetry import read_telemetry

DATA = Path(__file__).resolve().parents[1] / "data"

TINY = SweepConfig(Chirp(3434.88, 3438.88, 0.01, 1.0), decimation=100, adc_bits=20)
"""0.01 s at 200 kHz: 20 rows (small, so each example reads in well under 1 ms)."""

CELLS = st.sampled_from(
    ["", " ", "nan", "NaN", "inf", "-inf", "1e300", "-1e300", "1e-400", "abc", "0x10",
     "1,2", "1;2", "'3'", "\"4\"", "--1", "1e", "+", "١٢", "\x00", "1 2"]
) | st.text(max_size=8)  # fmt: skip

JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner),
    max_leaves=4,
)


def _key_paths(obj, prefix=()):
    """Every key path of a JSON object, e.g. ('lpf', 'order')."""
    out = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.append((*prefix, k))
            out.extend(_key_paths(v, (*prefix, k)))
    return out


@st.composite
def malformation(draw, csv_text: str, meta: dict):
    """One random malformation: returns (csv bytes, sidecar text)."""
    lines = csv_text.splitlines()
    kind = draw(
        st.sampled_from(
            ["cell", "delete_row", "duplicate_row", "truncate", "header", "drop_column",
             "bytes", "delete_key", "set_key", "bad_json"]
        )
    )  # fmt: skip
    side = copy.deepcopy(meta)
    side_text = None
    n_cols = len(lines[0].split(","))
    row = draw(st.integers(0, len(lines) - 1))
    if kind == "cell":
        r = draw(st.integers(1, len(lines) - 1))
        c = draw(st.integers(0, n_cols - 1))
        parts = lines[r].split(",")
        parts[c] = draw(CELLS)
        lines[r] = ",".join(parts)
    elif kind == "delete_row":
        del lines[row]
    elif kind == "duplicate_row":
        lines.insert(row, lines[row])
    elif kind == "header":
        parts = lines[0].split(",")
        parts[draw(st.integers(0, n_cols - 1))] = draw(st.text(max_size=6))
        lines[0] = ",".join(parts)
    elif kind == "drop_column":
        c = draw(st.integers(0, n_cols - 1))
        lines = [",".join(p for i, p in enumerate(ln.split(",")) if i != c) for ln in lines]
    elif kind in ("delete_key", "set_key"):
        path = draw(st.sampled_from(_key_paths(side)))
        parent = side
        for k in path[:-1]:
            parent = parent[k]
        if kind == "delete_key":
            del parent[path[-1]]
        else:
            parent[path[-1]] = draw(JSON_VALUES)
    elif kind == "bad_json":
        text = json.dumps(meta)
        side_text = text[: draw(st.integers(0, len(text) - 1))]
    data = ("\n".join(lines) + "\n").encode()
    if kind == "truncate":
        data = data[: draw(st.integers(0, len(data) - 1))]
    elif kind == "bytes":
        at = draw(st.integers(0, len(data)))
        data = data[:at] + draw(st.binary(min_size=1, max_size=4)) + data[at:]
    if side_text is None:
        side_text = json.dumps(side)
    return data, side_text


def _check(read, folder: Path, stem: str, data: bytes, side_text: str):
    csv_file = folder / f"{stem}.csv"
    csv_file.write_bytes(data)
    (folder / f"{stem}.json").write_text(side_text)
    try:
        read(csv_file)
    except RecordingError as e:
        assert stem in str(e), str(e)  # the message names the file


@pytest.fixture(scope="module")
def sweep_files(tmp_path_factory):
    rng = np.random.default_rng(0)
    n = TINY.n_rows
    rec = SweepRecording(
        config=TINY,
        time_s=TINY.time_s,
        freq_hz=TINY.freq_hz,
        d_i=rng.standard_normal(n) * 1e3,
        d_q=rng.standard_normal(n) * 1e3,
        truth={"f_hz": 3436.88, "Q": 8129.82, "loop_delay_s": 2e-6, "gain": 1e10,
               "phase_delay_deg": -5.56, "noise_lsb": 3.0},
    )  # fmt: skip
    folder = tmp_path_factory.mktemp("sweep")
    csv_file, json_file = write_sweep(folder / "valid", rec)
    read_sweep(csv_file)  # the unmodified file is valid
    return csv_file.read_text(), json.loads(json_file.read_text())


@pytest.fixture(scope="module")
def telemetry_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tel")
    for suffix in (".csv", ".json"):
        shutil.copy(DATA / f"online_paper{suffix}", folder / f"valid{suffix}")
    read_telemetry(folder / "valid.csv")
    return (folder / "valid.csv").read_text(), json.loads((folder / "valid.json").read_text())


FUZZ = settings(
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@FUZZ
@given(data=st.data())
def test_sweep_reader_accepts_or_refuses_clearly(sweep_files, tmp_path, data):
    csv_text, meta = sweep_files
    blob, side = data.draw(malformation(csv_text, meta))
    _check(read_sweep, tmp_path, "fuzzed_sweep", blob, side)


@pytest.mark.slow
@settings(FUZZ, max_examples=100)
@given(data=st.data())
def test_telemetry_reader_accepts_or_refuses_clearly(telemetry_files, tmp_path, data):
    csv_text, meta = telemetry_files
    blob, side = data.draw(malformation(csv_text, meta))
    _check(read_telemetry, tmp_path, "fuzzed_telemetry", blob, side)
