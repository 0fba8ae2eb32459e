"""`gyrojax.commands.kinds`: every recording kind detects and reads its own files, and a
new kind is one registry entry that `gyrojax fit` (one file, `--summary`) then uses."""

from __future__ import annotations

import csv
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from fitting.interfaces import AbstractQuality, AbstractResult
from gyrojax.cli import main
from gyrojax.commands import kinds
from gyrojax.commands.kinds import KINDS, SWEEP, TABLE, TELEMETRY, RecordingKind, detect_kind
from gyrojax.datasets import DEFAULT_SWEEP, bundled_path
from gyrojax.errors import RecordingError


def _fit_args(*argv):
    """The parsed `gyrojax fit` options (the defaults the kinds' functions see)."""
    import argparse

    from gyrojax.commands import fit

    parser = argparse.ArgumentParser()
    fit.register(parser.add_subparsers())
    return parser.parse_args(["fit", *argv])


EXAMPLES = {
    "sweep": DEFAULT_SWEEP,
    "telemetry": "online_paper.csv",
    "table": "lab_table_example.csv",
}


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.name)
def test_each_kind_detects_and_reads_its_example(kind, tmp_path):
    src = bundled_path(EXAMPLES[kind.name])
    for suffix in (".csv", ".json"):
        if src.with_suffix(suffix).exists():
            shutil.copy(src.with_suffix(suffix), tmp_path / f"rec{suffix}")
    path = tmp_path / "rec.csv"
    assert detect_kind(path) is kind
    if kind.sidecar_format is not None:  # the sidecar given instead of the CSV
        assert detect_kind(tmp_path / "rec.json") is kind
    args = _fit_args(str(path))
    kind.check_options(args)
    recording = kind.read(args, path)
    assert Path(recording.path) == path
    # Every other kind's reader refuses it (no kind reads another's files by accident).
    for other in KINDS:
        if other is not kind and other is not TABLE:
            with pytest.raises(RecordingError):
                other.read(args, path)


@pytest.mark.slow
def test_table_kind_fits_and_reports(capsys):
    path = bundled_path(EXAMPLES["table"])
    args = _fit_args(str(path))
    result = TABLE.fit(args, TABLE.read(args, path))
    assert isinstance(result, AbstractResult) and isinstance(result.quality, AbstractQuality)
    TABLE.report(TABLE.read(args, path), result)
    assert "frequency-response table" in capsys.readouterr().out


def test_options_of_another_kind_are_refused():
    from gyrojax.commands.options import UsageError

    with pytest.raises(UsageError, match="--modes applies to frequency-response tables"):
        SWEEP.check_options(_fit_args("--modes", "2"))
    with pytest.raises(UsageError, match="--noise-lsb applies to sweep"):
        TABLE.check_options(_fit_args("--noise-lsb", "3"))
    with pytest.raises(UsageError, match="--robust does not apply to closed-loop"):
        TELEMETRY.check_options(_fit_args("--robust"))


def test_outputs_and_missing_files_are_no_kind(tmp_path):
    (tmp_path / "out.json").write_text('{"format": "gyrojax-fit/1"}')
    with pytest.raises(RecordingError, match="result of an earlier run"):
        detect_kind(tmp_path / "out.json")
    with pytest.raises(RecordingError, match="does not exist"):
        detect_kind(tmp_path / "nothing.csv")
    assert detect_kind(None) is SWEEP


# --- a new kind: one entry ----------------------------------------------------------


@dataclass(frozen=True)
class _Quality(AbstractQuality):
    std_inflation: float = 2.0
    chi2_dof: float | None = 1.5
    flags: tuple[str, ...] = ("made-up",)
    widened = True
    widening_reason = "made up"

    def summary(self):
        return "quality: made up"

    def notes(self):
        return ()

    def to_json(self):
        return {"std_inflation": self.std_inflation}


@dataclass(frozen=True)
class _Result(AbstractResult):
    values: np.ndarray
    covariance: np.ndarray
    names: tuple[str, ...] = ("f_hz", "Q")
    model = "lines"
    quality: AbstractQuality | None = _Quality()
    notes: tuple[str, ...] = ("from a .lines file",)
    wall_s: float = 0.0

    def summary_name(self, quantity):
        return quantity if quantity in self.names else None

    def to_json(self):
        return {"format": "gyrojax-fit/1", "model": self.model}

    def table(self, truth=None):
        return "\n".join(f"{n} {self.value(n)!r} ± {self.std(n)!r}" for n in self.names)


def _lines_kind():
    """A file of two numbers, f and Q, fitted as themselves with std 1 and 2."""

    def fit(args, values):
        return _Result(np.asarray(values), np.diag([1.0, 4.0]))

    return RecordingKind(
        name="lines",
        sidecar_format=None,
        detect=lambda path, has_sidecar: path.suffix == ".lines",
        read_as_table=False,
        check_options=lambda args: None,
        read=lambda args, path, sidecar=None: [float(v) for v in Path(path).read_text().split()],
        fit=fit,
        report=lambda values, result: print(result.table()),
        plot=lambda values, result, out: None,
    )


def test_a_new_kind_is_one_entry(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(kinds, "KINDS", (kinds.SWEEP, kinds.TELEMETRY, _lines_kind(), TABLE))
    (tmp_path / "a.lines").write_text("3436.5 98000\n")
    assert main(["fit", str(tmp_path / "a.lines")]) == 0
    out = capsys.readouterr().out
    assert "f_hz 3436.5 ± 1.0" in out and "Q 98000.0 ± 2.0" in out
    assert "note: from a .lines file" in out
    # --summary reads the row through AbstractResult and AbstractQuality.
    summary = tmp_path / "summary.csv"
    assert main(["fit", str(tmp_path / "a.lines"), "--summary", str(summary)]) == 0
    (row,) = csv.DictReader(summary.open())
    assert (row["model"], row["status"], row["f_hz"], row["Q_std"]) == (
        "lines",
        "ok-widened",
        "3436.5",
        "2.0",
    )
    assert (row["loop_delay_s"], row["chi2_dof"], row["quality_flags"]) == ("", "1.5", "made-up")
    assert (row["std_inflation"], row["notes"]) == ("2", "from a .lines file")


def test_every_kind_specific_option_is_refused_where_it_does_not_apply():
    """Each row of `FIT_OPTIONS`, given alone, passes the kinds it lists and is refused,
    naming the flag, by every other kind."""
    from gyrojax.commands.kinds import FIT_OPTIONS
    from gyrojax.commands.options import UsageError

    values = {"--model": "steady-state", "--noise-lsb": "3", "--phase-unit": "rad"}
    values |= {"--columns": "f=freq", "--s-param": "S21", "--modes": "2"}
    for flag, _, applies_to, _ in FIT_OPTIONS:
        args = _fit_args(flag, *([values[flag]] if flag in values else []))
        for kind in KINDS:
            if kind.name in applies_to:
                kind.check_options(args)
            else:
                with pytest.raises(UsageError, match=flag):
                    kind.check_options(args)
