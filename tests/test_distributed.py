"""Commands across processes (`gyrojax.distributed`, `gyrojax.commands.shard`).

Quick: the launch options and the environment, and `gyrojax fit --summary` split by
`--shard K/N` into partial summaries merged by `--merge`: the one-process summary row
for row. Slow (real `jax.distributed` runs of 2 processes on 127.0.0.1, a coordinator
on a free port from the OS, every subprocess bounded in time and killed on failure): a
small design study bit for bit equal to the one-process run;
a study whose second process is killed resumes to the same numbers; a fit batch over
2 processes gives the one-process summary.
"""

from __future__ import annotations

import csv
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gyrojax.cli import main
from gyrojax.datasets import bundled_path
from gyrojax.distributed import distributed_requested, is_loopback, split_address

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 240  # per subprocess: a loaded 2-core machine runs the 2-process study in ~1 min

TINY_TOML = """
[study]
name = "tiny"
duration_s = 1.5
seed = 3
chunk_s = 0.5
device_batch = 2

[design]
compensation_on_s = 0.3
compensator_time_constant_s = 0.15

[axes]
reference_offset_hz = [80.0, 160.0]
reference_amplitude = [0.5]

[devices]
count = 1
seed = 5
fx_hz_std = 0.1

[metrics]
window_s = 0.6
arw_band_hz = [2.0, 20.0]
applied_rate_dps = 10.0
"""


# --- launching -----------------------------------------------------------------------------


def test_launch_options_and_environment(capsys):
    from gyrojax.distributed import _check_slurm_step
    from gyrojax.errors import ConfigError

    assert split_address("127.0.0.1:1234") == ("127.0.0.1", 1234)
    assert split_address("[::1]:80") == ("::1", 80)
    for bad in ("127.0.0.1", "host:0", "host:70000", ":12"):
        with pytest.raises(ValueError):
            split_address(bad)
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("10.0.0.1") and not is_loopback("node17")
    # srun sets SLURM_STEP_NODELIST; a multi-task job outside srun is refused, not hung.
    step = {"SLURM_JOB_ID": "7", "SLURM_NTASKS": "4", "SLURM_STEP_NODELIST": "n[1-4]"}
    assert distributed_requested(step)
    _check_slurm_step(step)
    with pytest.raises(ConfigError, match="srun"):
        _check_slurm_step({"SLURM_JOB_ID": "7", "SLURM_NTASKS": "4"})
    # Bad options are usage errors (exit 2) before any work.
    for argv in (
        ["--shard", "2/2"],
        ["--shard", "1"],
        ["--coordinator", "127.0.0.1"],
        ["--num-processes", "0"],
    ):
        with pytest.raises(SystemExit) as e:
            main(["fit", "x.csv", "--summary", "s.csv", *argv])
        assert e.value.code == 2
    assert "expected K/N with 0 <= K < N" in capsys.readouterr().err
    assert main(["fit", "a.csv", "b.csv", "--shard", "0/2"]) == 2  # needs --summary
    assert "--summary" in capsys.readouterr().err


# --- batches: --shard K/N and --merge ------------------------------------------------------


def _tables(folder: Path) -> list[Path]:
    """Four synthetic lab tables (the bundled one, its response scaled by 1..4: gains
    differ, so rows in the wrong order would show) and one unreadable recording."""
    lines = bundled_path("lab_table_example.csv").read_text().splitlines()
    head = [i for i, line in enumerate(lines) if line.startswith("freq_hz")][0]
    paths = []
    for k in range(4):
        rows = []
        for line in lines[head + 1 :]:
            f, amp, ph = line.split(",")
            rows.append(f"{f},{float(amp) * (k + 1)!r},{ph}")
        path = folder / f"t{k}.csv"
        path.write_text("\n".join([*lines[: head + 1], *rows]) + "\n")
        paths.append(path)
    broken = folder / "t9.csv"
    broken.write_text("freq_hz,x\n1.0,2.0\n")
    return [*paths, broken]


def _rows(path: Path) -> list[dict]:
    """A summary's rows without the timing column (the one that differs between runs)."""
    with path.open(newline="") as f:
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(f)]


@pytest.fixture(scope="module")
def tables(tmp_path_factory):
    folder = tmp_path_factory.mktemp("tables")
    paths = [str(p) for p in _tables(folder)]
    one = folder / "one.csv"
    assert main(["fit", *paths, "--summary", str(one), "--no-progress"]) == 10  # t9 fails
    return folder, paths, one


@pytest.mark.slow
def test_shards_merge_into_the_one_process_summary(tables, capsys):
    folder, paths, one = tables
    reference = _rows(one)
    assert [r["file"] for r in reference] == paths
    assert len({r["gain"] for r in reference[:4]}) == 4
    parts = []
    for k in range(3):  # 5 recordings over 3 shards: 2, 2 and 1
        part = folder / f"part{k}.csv"
        code = main(["fit", *paths, "--summary", str(part), "--shard", f"{k}/3", "--no-progress"])
        assert code == (10 if k == 1 else 0)  # t9 is recording 4: shard 4 % 3 = 1
        assert [r["file"] for r in _rows(part)] == paths[k::3]
        parts.append(str(part))
    merged = folder / "merged.csv"
    code = main(["fit", *paths, "--summary", str(merged), "--merge", *parts[::-1]])
    assert code == 10  # the failed row is merged too, and still counts
    assert _rows(merged) == reference
    capsys.readouterr()
    # A part missing, given twice, or from other recordings: refused, naming it.
    for given, match in (
        (parts[:2], "t2.csv: no row"),
        ([*parts, parts[0]], "already has a row"),
    ):
        assert main(["fit", *paths, "--summary", str(merged), "--merge", *given]) == 2
        assert match in capsys.readouterr().err
    assert main(["fit", *paths[:4], "--summary", str(merged), "--merge", *parts]) == 2
    assert "not among the recordings" in capsys.readouterr().err
    foreign = folder / "foreign.csv"
    foreign.write_text("file,status\nx,ok\n")
    assert main(["fit", *paths, "--summary", str(merged), "--merge", str(foreign)]) == 2
    assert "columns" in capsys.readouterr().err


# --- real multi-process runs -----------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(args: list[str], n: int, cwd: Path, devices: int = 1) -> list[subprocess.Popen]:
    """`gyrojax ARGS` as n cooperating processes on 127.0.0.1 (each its own session)."""
    port = _free_port()
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    env.pop("GYROJAX_DISTRIBUTED", None)
    env["GYROJAX_HEARTBEAT_TIMEOUT_S"] = "20"  # a killed peer stops the others in ~20 s
    procs = []
    for k in range(n):
        dist = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n)]
        cmd = [sys.executable, "-m", "gyrojax.cli", *args, *dist, "--process-id", str(k)]
        log = (cwd / f"process{k}.log").open("w")
        procs.append(
            subprocess.Popen(
                cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT, start_new_session=True
            )
        )
    return procs


def _kill(procs) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _wait(procs, cwd: Path, timeout_s: float = TIMEOUT_S) -> list[int]:
    """Every process's exit code; all are killed when one is late (then the test fails)."""
    deadline = time.monotonic() + timeout_s
    try:
        for p in procs:
            p.wait(timeout=max(1.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
        _kill(procs)
        logs = [(cwd / f"process{k}.log").read_text()[-2000:] for k in range(len(procs))]
        pytest.fail(f"processes still running after {timeout_s} s: {logs}")
    finally:
        _kill(procs)
    return [p.returncode for p in procs]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny study (6 trajectories, 3 blocks of 2, 3 chunks) in-process, one device."""
    from gyrojax.studies.runner import run_study
    from gyrojax.studies.study import load_study

    folder = tmp_path_factory.mktemp("tiny")
    toml = folder / "tiny.toml"
    toml.write_text(TINY_TOML)
    run = run_study(load_study(toml))
    assert run.complete and run.devices == 1 and run.processes == 1
    return toml, run.dataset


def _assert_same(ds, reference) -> None:
    for name in reference.data_vars:
        np.testing.assert_array_equal(ds[name].values, reference[name].values, err_msg=name)


@pytest.mark.slow
def test_two_processes_give_the_one_process_study_bit_for_bit(tiny, tmp_path):
    """2 processes x 2 host devices (one call of 4 slots: 3 blocks and a padded one, two
    on each process) against one process on 1 device. (One process on 4 forced devices,
    padded calls included, gives the 1-device numbers bit for bit too:
    tests/test_design.py::test_sharded_over_four_devices_is_bit_identical.)"""
    from gyrojax.studies.results import read_dataset

    toml, reference = tiny
    out = tmp_path / "two"
    args = ["design", "--config", str(toml), "--out", str(out), "--no-progress"]
    args += ["--cpu-devices", "2"]
    assert _wait(_launch(args, 2, tmp_path, devices=2), tmp_path) == [0, 0]
    two = read_dataset(out / "study.nc")
    assert two.attrs["processes"] == 2 and two.attrs["devices"] == 4
    _assert_same(two, reference)
    assert "on 4 device(s)" in (tmp_path / "process0.log").read_text()
    assert not (tmp_path / "process1.log").read_text().count("wrote")  # process 0 writes
    # Each process saved the chunks of its own blocks: all 3 blocks, all 3 chunks.
    assert len(list((out / "chunks").rglob("stats-*.npz"))) == 9


@pytest.mark.slow
def test_a_study_whose_process_dies_resumes(tiny, tmp_path):
    """Process 1 killed once it has saved a chunk: what the two saved resumes (here in
    one process, another process count) to the same numbers, recomputing less."""
    from gyrojax.studies.runner import run_study
    from gyrojax.studies.study import load_study

    toml, reference = tiny
    out = tmp_path / "dies"
    args = ["design", "--config", str(toml), "--out", str(out), "--no-progress"]
    procs = _launch([*args, "--cpu-devices", "1"], 2, tmp_path)
    mark = out / "chunks" / "g00" / "b0001" / "state.npz"  # block 1 runs on process 1
    deadline = time.monotonic() + TIMEOUT_S
    try:
        while not mark.exists() and time.monotonic() < deadline and procs[1].poll() is None:
            time.sleep(0.2)
        assert mark.exists(), (tmp_path / "process1.log").read_text()[-2000:]
        os.killpg(procs[1].pid, signal.SIGKILL)
        codes = _wait(procs, tmp_path)  # process 0 must not hang: it fails, or it is killed
    finally:
        _kill(procs)
    assert codes[1] == -signal.SIGKILL
    resumed = run_study(load_study(toml), out)
    assert resumed.complete and 0 < resumed.chunks_computed < resumed.chunks_total
    _assert_same(resumed.dataset, reference)


@pytest.mark.slow
def test_a_fit_batch_over_two_processes_is_the_one_process_summary(tables, tmp_path):
    _, paths, one = tables
    out = tmp_path / "two.csv"
    args = ["fit", *paths, "--summary", str(out), "--no-progress"]
    assert _wait(_launch(args, 2, tmp_path), tmp_path) == [10, 10]  # both say t9 failed
    assert _rows(out) == _rows(one)
    logs = [(tmp_path / f"process{k}.log").read_text() for k in range(2)]
    assert "t0.csv: ok" in logs[0] and "t1.csv: ok" in logs[1]  # round-robin over processes
