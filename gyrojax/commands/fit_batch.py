"""`gyrojax fit REC... --summary OUT.csv`: many recordings in one process, one row each.

A production test fits a folder of recordings (sweeps and lab tables, mixed). One
process pays the imports and the compilation once: sweeps of the same configuration go
through `fitting.fit_many` together (`gyrojax.commands.fit.fit_paths`), and JAX's
persistent cache keeps the compiled chain for the next process. A recording that fails
gets its row with the failure's name and message; the others still run; the exit code
says that some failed.
"""

from __future__ import annotations

import csv
import glob
import io
import math
import time
from pathlib import Path

SUMMARY_QUANTITIES = ("f_hz", "Q", "loop_delay_s", "gain", "phase_delay_deg")
"""The parameters of a summary row, each followed by its `_std` (names as in the JSON)."""

SUMMARY_COLUMNS = (
    "file",
    "status",
    "model",
    *(c for n in SUMMARY_QUANTITIES for c in (n, f"{n}_std")),
    "chi2_dof",
    "quality_flags",
    "std_inflation",
    "notes",
    "wall_s",
    "error",
)
"""Columns of `--summary`, in order. For a lab table, `loop_delay_s` is its delay slope
(when it is identified) and `phase_delay_deg` is empty: a table's phase reference is the
instrument's, not the controller's. `chi2_dof` is the quality's: against the stated ADC
noise (sweeps), the noise reference (tables), the settled-level test (closed loop)."""


class BatchIncomplete(Exception):
    """Some recordings of a batch failed; their summary rows say why (exit code 10)."""


def expand_inputs(patterns) -> list[str]:
    """Paths from the command line, with glob patterns expanded (sorted, de-duplicated).

    A pattern that matches nothing is kept as given, so that its row reports it.
    """
    out: list[str] = []
    for p in patterns:
        matches = sorted(glob.glob(p)) if any(ch in p for ch in "*?[") else [p]
        for m in matches or [p]:
            if m.endswith(".json") and Path(m).with_suffix(".csv").exists():
                m = str(Path(m).with_suffix(".csv"))  # STEM.json given: its CSV
            if m not in out:
                out.append(m)
    return out


def summary_row(path, result, wall_s: float) -> dict:
    """The summary row of a fit that succeeded: read from its `fitting.AbstractResult`
    (`summary_name` says which of its quantities fills each column)."""
    row = {"file": str(path), "status": "ok", "model": result.model, "error": ""}
    for quantity in SUMMARY_QUANTITIES:
        name = result.summary_name(quantity)
        row[quantity] = "" if name is None else repr(result.value(name))
        row[f"{quantity}_std"] = "" if name is None else repr(result.std(name))
    row.update(quality_columns(result))
    row["wall_s"] = f"{wall_s:.3f}"
    return row


def quality_columns(result) -> dict:
    """`chi2_dof`, `quality_flags`, `std_inflation`, `notes` of a summary row, from the
    result's `fitting.AbstractQuality` (empty without one) and its notes (joined with
    ` | `)."""
    q = result.quality
    chi2 = None if q is None else q.chi2_dof
    k = None if q is None else q.std_inflation
    return {
        "chi2_dof": "" if chi2 is None or not math.isfinite(chi2) else repr(float(chi2)),
        "quality_flags": "" if q is None else " ".join(q.flags),
        "std_inflation": "" if k is None or not math.isfinite(k) else f"{float(k):.4g}",
        "notes": " | ".join(str(n).replace("\n", " ") for n in result.notes),
    }


def without_outputs(paths, summary=None) -> tuple[list[str], list[str]]:
    """`(inputs, skipped)`: earlier runs' outputs (this run's `--summary`, any summary
    CSV, `gyrojax-fit/1` and other result JSON) are never inputs."""
    from .inputs import OUTPUT_FORMATS, is_summary_csv, json_format

    keep, skipped = [], []
    for p in paths:
        same = summary is not None and Path(p).resolve() == Path(summary).resolve()
        out = (
            same
            or (Path(p).is_file() and is_summary_csv(p))
            or (p.endswith(".json") and json_format(p) in OUTPUT_FORMATS)
        )
        (skipped if out else keep).append(p)
    return keep, skipped


OK_STATUSES = ("ok", "ok-widened")
"""Row statuses of a fit that succeeded (widened: its std carry a misfit's widening)."""


def failure_row(path, error: BaseException, wall_s: float) -> dict:
    row = dict.fromkeys(SUMMARY_COLUMNS, "")
    row.update(
        file=str(path),
        status=type(error).__name__,
        wall_s=f"{wall_s:.3f}",
        error=str(error).replace("\n", " "),
    )
    return row


def format_summary(rows) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=SUMMARY_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def run_batch(args, fit_all) -> int:
    """Fit every input with `fit_all(paths)`, which yields `(path, result or GyrojaxError,
    wall_s)` per path in order (`gyrojax.commands.fit.fit_paths`: one batched pipeline per
    configuration); write `--summary`; exit code.

    Typed failures (`gyrojax.errors`) become rows; anything else is a bug and stops the
    batch with its traceback.
    """
    from tqdm import tqdm

    from ..errors import GyrojaxError
    from ..io import atomic_write_text
    from .options import show_progress
    from .shard import batch_share

    paths, skipped = without_outputs(expand_inputs(args.recording), args.summary)
    for p in skipped:
        print(f"{p}: skipped, an output of an earlier run")
    share = batch_share(args, paths)  # --shard, --merge, jax.distributed (.shard)
    rows = []
    failed = 0
    t_all = time.perf_counter()
    bar = tqdm(
        total=len(share.paths), unit="recording", desc="fit", disable=not show_progress(args)
    )
    for path, result, wall_s in fit_all(share.paths):
        bar.update()
        if isinstance(result, GyrojaxError):
            rows.append(failure_row(path, result, wall_s))
            failed += 1
            print(f"{path}: {type(result).__name__}: {result}")
            continue
        row = summary_row(path, result, wall_s)
        row["status"] = "ok" if not row["quality_flags"] else "ok-widened"
        rows.append(row)
        phi = row["phase_delay_deg"]
        print(
            f"{path}: ok, f {float(row['f_hz']):.6f} Hz, Q {float(row['Q']):.6g}"
            + (f", phi_e {float(phi):.5f} deg" if phi else "")
            + f" ({row['wall_s']} s)"
        )
    bar.close()
    rows = share.combine(rows)
    failed = sum(row["status"] not in OK_STATUSES for row in rows)
    paths = [row["file"] for row in rows]
    if args.summary and share.writes:
        atomic_write_text(args.summary, format_summary(rows))
        print(f"wrote {args.summary}")
    print(
        f"{len(paths)} recordings, {len(paths) - failed} ok, {failed} failed, "
        f"{time.perf_counter() - t_all:.1f} s"
    )
    if failed:
        raise BatchIncomplete(
            f"{failed} of {len(paths)} recordings failed (their summary rows say why)"
        )
    return 0
