"""`gyrojax reproduce`: the experiments at tiny sizes, the table, the command, resume.

Tiny sizes test the plumbing (finite values, units, files, resume), not the physics:
their runs are seconds long. The quick and full runs' tables are
docs/reproduction_*/reproduction.md.
"""

import json
import math

import jax
import numpy as np
import pytest

from fitting.reproduce import experiments, stream
from fitting.reproduce.report import reproduction_markdown, write_report
from fitting.reproduce.results import CALIBRATED, ExperimentResult, Row
from fitting.reproduce.runner import Reproduction, run_reproduction
from fitting.reproduce.sizes import QUICK, TINY
from gyrojax.cli import main
from gyrojax.loop import run_closed_loop
from gyrojax.scenario import build_scenario

CALIBRATED_ROWS = {"sweeps": 1, "compensation": 1, "zro": 4, "scale-factor": 1, "temperature": 3}
"""Rows matched by construction (docs/design.md §9): φe; T_c; ZRO raw/compensated, raw bias
stability, raw ARW; compensated scale factor; φ0 span and both ZRO tempcos."""

UNITS = {
    "sweeps": {"deg", "LSB", "%"},
    "compensation": {"s", "deg", "%"},
    "zro": {"deg/s", "deg/h", "deg/h/rtHz"},
    "scale-factor": {"LSB/(deg/s)", "ppm"},
    "temperature": {"deg", "deg/s/degC", "Hz"},
}


def _run_tiny(name, tmp_path):
    kwargs = {"folder": tmp_path / name} if name in experiments.STREAMED else {}
    return experiments.EXPERIMENTS[name](TINY, 3, **kwargs)


@pytest.mark.parametrize(
    "name",
    [
        pytest.param("sweeps", marks=pytest.mark.slow),  # two fits: ~45 s
        "compensation",
        pytest.param("zro", marks=pytest.mark.slow),
        "scale-factor",
        pytest.param("temperature", marks=pytest.mark.slow),
    ],
)
def test_experiment_at_tiny_size(name, tmp_path):
    """Every row has a finite simulated value (bias instability may be "not read" on a
    record this short, and says so), its figure, its unit; calibrated rows name the
    figure; the result survives its JSON."""
    result = _run_tiny(name, tmp_path)
    assert result.name == name and result.rows
    assert {r.unit for r in result.rows} <= UNITS[name]
    for row in result.rows:
        assert row.figure in result.figures
        if row.simulated is None:
            assert "bias instability" in row.quantity and "not read" in row.note
        else:
            assert math.isfinite(row.simulated), row
        if row.calibrated_from:
            assert row.calibrated_from.startswith("Fig. ")
    assert sum(r.status == CALIBRATED for r in result.rows) == CALIBRATED_ROWS[name]
    back = ExperimentResult.from_json(json.loads(json.dumps(result.to_json())))
    assert [r.simulated for r in back.rows] == [r.simulated for r in result.rows]


def _fake(name, rows):
    return ExperimentResult(name, tuple(sorted({r.figure for r in rows})), rows, {}, {}, 1.0)


def test_table_marks_calibrated_rows():
    """reproduction.md says "calibrated (match by construction)" and from which figure for
    calibrated rows, "prediction" for the others, and states the sizes used."""
    rows = [
        Row("Fig. 16", "ZRO without compensation", -0.717, -0.71, "deg/s", "Fig. 16: couplings"),
        Row("Fig. 17", "bias instability", 0.338, 0.1, "deg/h", None, "no flicker | noise"),
        Row("Fig. 17", "other", None, None, "deg/h", None, "not read"),
    ]
    rep = Reproduction({"zro": _fake("zro", rows)}, QUICK, 0)
    text = reproduction_markdown(rep)
    lines = {line.split("|")[2].strip(): line for line in text.splitlines() if "| Fig." in line}
    assert "**calibrated** (match by construction)" in lines["ZRO without compensation"]
    assert "**Fig. 16: couplings**" in lines["ZRO without compensation"]
    assert "| prediction |" in lines["bias instability"]
    assert "no flicker \\| noise" in lines["bias instability"]  # pipes escaped
    assert "| — | — |" in lines["other"]
    assert "Quick sizes" in text and "120 s" in text
    assert rows[0].status == CALIBRATED


def test_report_files(tmp_path):
    """write_report writes the table and one PNG per experiment, from saved series only."""
    rows = [Row("Fig. 13", "settling", 10.0, 9.0, "s", "Fig. 13: T_c")]
    t = np.linspace(0, 40, 400)
    series = {"time_s": t, "phi0_deg_0": -5.5 * (1 - np.exp(-np.maximum(t - 20, 0) / 2.5))}
    res = ExperimentResult("compensation", ("Fig. 13",), rows, series, {"switch_on_s": 20.0})
    files = write_report(Reproduction({"compensation": res}, QUICK, 0), tmp_path)
    assert (tmp_path / "reproduction.md").read_text().count("| Fig. 13 |") == 1
    assert (tmp_path / "fig13_compensation.png").read_bytes()[:4] == b"\x89PNG"
    assert set(files) == {"compensation", "table"}


@pytest.mark.slow
def test_streamed_run_resumes_bit_for_bit(tmp_path):
    """A streamed run interrupted after a chunk resumes from the saved state and gives the
    same bins as one uninterrupted call of run_closed_loop; a finished run recomputes
    nothing."""
    sc = build_scenario("paper", duration_s=1.2)
    folder = tmp_path / "run"
    chans = ("rate_dps", "comp_phase_deg")

    class Stop(Exception):
        pass

    def stop(c):
        if c == 1:
            raise Stop

    kw = dict(channels=chans, bin_s=0.1, chunk_s=0.4)
    with pytest.raises(Stop):
        stream.streamed_run(sc.params, sc.config, 7, folder, on_chunk=stop, **kw)
    before = stream.CHUNK_COUNTER["computed"]
    run = stream.streamed_run(sc.params, sc.config, 7, folder, **kw)
    assert (run.chunks_loaded, run.chunks_computed) == (2, 1)
    assert stream.CHUNK_COUNTER["computed"] - before == 1
    tel = run_closed_loop(sc.params, sc.config, jax.random.PRNGKey(7))
    for ch in chans:
        want = np.asarray(getattr(tel, ch)).reshape(-1, 100).mean(axis=1)
        np.testing.assert_array_equal(run.bins[ch], want)
    again = stream.streamed_run(sc.params, sc.config, 7, folder, **kw)
    assert (again.chunks_loaded, again.chunks_computed) == (3, 0)
    # another run (another seed) in the same folder starts over
    other = stream.streamed_run(sc.params, sc.config, 8, folder, **kw)
    assert other.chunks_computed == 3


@pytest.mark.slow
def test_runner_resumes_an_interrupted_experiment(tmp_path):
    """The ZRO experiment killed part way: the rerun resumes its streamed runs from the
    saved chunks (computes only the rest) and writes NAME.json; a third run loads it and
    computes nothing (same file, same mtime); other sizes recompute it, resuming the runs
    they share from their chunks.

    At the tiny sizes of `test_experiment_at_tiny_size[zro]` (4 + 6 s in 2 s chunks: 5
    chunks a run), so the chunk programs it compiled are reused here."""
    sizes = TINY
    assert (sizes.zro_warmup_s + sizes.zro_record_s) / sizes.chunk_s == 5

    def interrupt(c):
        if c == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_reproduction(tmp_path, sizes, only=("zro",), on_chunk=interrupt)
    assert not (tmp_path / "experiments" / "zro.json").exists()
    before = stream.CHUNK_COUNTER["computed"]
    rep = run_reproduction(tmp_path, sizes, only=("zro",))
    assert rep.computed == ["zro"]
    assert stream.CHUNK_COUNTER["computed"] - before == 3 + 5  # raw: 3 of 5 left; comp: 5
    path = tmp_path / "experiments" / "zro.json"
    mtime = path.stat().st_mtime_ns
    before = stream.CHUNK_COUNTER["computed"]
    rep2 = run_reproduction(tmp_path, sizes, only=("zro",))
    assert rep2.loaded == ["zro"] and rep2.computed == []
    assert stream.CHUNK_COUNTER["computed"] == before
    assert path.stat().st_mtime_ns == mtime
    assert [r.simulated for r in rep2.results["zro"].rows] == [
        r.simulated for r in rep.results["zro"].rows
    ]
    # other sizes: recomputed, not loaded; of its runs only the second compensated one is
    # new (the raw and the first compensated run resume from their 5 saved chunks each)
    before = stream.CHUNK_COUNTER["computed"]
    rep3 = run_reproduction(tmp_path, sizes.with_(zro_compensated_runs=2), only=("zro",))
    assert rep3.computed == ["zro"]
    assert stream.CHUNK_COUNTER["computed"] - before == 5


@pytest.mark.slow
def test_command_quick_only_one_experiment(tmp_path, capsys, monkeypatch):
    """`gyrojax reproduce --quick --only compensation --out DIR` writes reproduction.md and
    its PNG, prints the table; a rerun loads the saved result. The command's plumbing is
    what is tested: `--quick` reads the tiny sizes here (the experiment at those sizes is
    `test_experiment_at_tiny_size`'s)."""
    import fitting.reproduce.sizes as sizes

    monkeypatch.setattr(sizes, "QUICK", TINY)
    out = tmp_path / "rep"
    argv = ["reproduce", "--quick", "--only", "compensation", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    text = (out / "reproduction.md").read_text()
    assert "Fig. 13" in text and "calibrated" in text and "prediction" in text
    assert (out / "fig13_compensation.png").stat().st_size > 1000
    assert json.loads((out / "experiments" / "compensation.json").read_text())["rows"]
    assert "1 experiment(s) computed" in capsys.readouterr().out
    assert main(argv) == 0
    assert "0 experiment(s) computed, 1 loaded" in capsys.readouterr().out


def test_command_refuses_unknown_experiment(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--only", "fig99", "--out", str(tmp_path / "x")])
    assert exc.value.code == 2
    assert "--only" in capsys.readouterr().err


def test_reproduce_help_imports_no_jax():
    """`gyrojax reproduce --help` lists the experiments without importing JAX or fitting."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from gyrojax.cli import main\n"
        "try:\n"
        "    main(['reproduce', '--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "assert 'jax' not in sys.modules and 'fitting' not in sys.modules\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "scale-factor" in out.stdout and "--quick" in out.stdout


@pytest.mark.slow
def test_fig15_loop_is_linear_and_the_tone_leak_is_a_line():
    """docs/design.md §9's argument why the loop shows no Fig. 15 nonlinearity, measured.

    Noise off, compensator on (as the `scale-factor` preset), rates 0, ±50, ±200 °/s for
    5 s each, read over each dwell's second half. The least-squares residual is below
    10 ppm of full scale (measured 4.9 and 1.5; the paper's 27-126): the FTR has settled
    (it decays at ≥ 4.5 rad/s, e^{-11} of a step after 2.5 s) and the ADC's rounding is
    the rest. The reference tone's Coriolis leak is a line at Δf_r = 80 Hz in the rate
    output that grows with Ω (a proportional line gives 4× from 50 to 200 °/s; the
    zero-rate line, 4e-6 °/s, the tone's own leak and the rounding, adds or subtracts:
    more than 3× asserted) and stays below 1e-6 of the rate (measured 1.9e-7): of zero
    mean over a dwell, and even fully rectified below 1 ppm, against the paper's 126.
    """
    from gyrojax.calibration import constant_environment, paper_params
    from gyrojax.loop import Environment, LoopConfig

    start, dwell, rates = 6.0, 5.0, [0.0, 50.0, -50.0, 200.0, -200.0]
    times = [0.0] + [start + i * dwell for i in range(len(rates) - 1)]
    cfg = LoopConfig(duration_s=start + (len(rates) - 1) * dwell, noise=False)
    env = constant_environment()
    env = Environment(np.array(times), np.array(rates), env.temperature_times_s, env.temperature_c)
    design = {"compensation_on_s": 1.0, "compensator_time_constant_s": 0.5}
    params = paper_params(cfg, environment=env, design=design)
    tel = jax.tree.map(
        np.asarray, jax.jit(lambda p: run_closed_loop(p, cfg, jax.random.PRNGKey(0)))(params)
    )
    windows = [(0.5 * start, start)] + [
        (start + (i + 0.5) * dwell, start + (i + 1) * dwell) for i in range(len(rates) - 1)
    ]
    means, lines = [], []
    for lo, hi in windows:
        w = (tel.time_s > lo) & (tel.time_s <= hi)
        means.append(tel.rate_out[w].mean())
        y = tel.rate_dps[w] - tel.rate_dps[w].mean()
        f = np.fft.rfftfreq(y.size, 1e-3)
        spectrum = np.abs(np.fft.rfft(y)) * 2.0 / y.size
        k = int(np.argmin(np.abs(f - 80.0)))
        lines.append(spectrum[k - 1 : k + 2].max())
    r, out = np.array(rates), np.array(means)
    for limit in (50.0, 200.0):
        m = np.abs(r) <= limit
        k, b = np.polyfit(r[m], out[m], 1)
        assert np.abs(out[m] - (k * r[m] + b)).max() / (abs(k) * limit) < 10e-6
    assert min(lines[3], lines[4]) > 3.0 * max(lines[1], lines[2])
    assert max(lines[3], lines[4]) / 200.0 < 1e-6
