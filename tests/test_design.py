"""Design studies (`gyrojax.studies`, `gyrojax design`): metrics, sharding, resume, gradients.

One small noisy study (2 offsets × 2 drawn devices × 3 kinds = 12 trajectories of 1.5 s
at 200 kHz, blocks of 2) is run once in-process on one device and shared: its metrics
are checked against one unchunked `run_closed_loop`, against the paper's closed forms,
and bit for bit against the same study run by the CLI in a subprocess with 4 forced
host devices and against a run interrupted after two chunks and resumed.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr

from gyrojax import analytic
from gyrojax.calibration import paper_params
from gyrojax.cli import main
from gyrojax.errors import ConfigError
from gyrojax.loop import LoopConfig, Telemetry, design_controller, run_closed_loop
from gyrojax.studies.batch import group_trajectories, take
from gyrojax.studies.metrics import (
    WindowSpec,
    band_density_dph_rthz,
    chunk_statistics,
    merge_statistics,
    settling_time_s,
)
from gyrojax.studies.recommend import pareto_mask, per_setting, recommend
from gyrojax.studies.refine import (
    compensator_gain,
    refine,
    refine_problem,
    value,
    value_and_gradient,
)
from gyrojax.studies.results import build_dataset, read_dataset
from gyrojax.studies.runner import run_study, window_spec
from gyrojax.studies.study import Axis, Study, load_study, static_groups, study_from_dict

ROOT = Path(__file__).resolve().parents[1]

SMALL_TOML = """
[study]
name = "small"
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
count = 2
seed = 5
fx_hz_std = 0.1   # small: the PLL must settle within 1.5 s from the nominal centre
split_hz_std = 0.2

[metrics]
window_s = 0.6
arw_band_hz = [2.0, 20.0]
applied_rate_dps = 10.0
"""


@pytest.fixture(scope="module")
def small_toml(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("study") / "small.toml"
    path.write_text(SMALL_TOML)
    return path


@pytest.fixture(scope="module")
def small_dir(tmp_path_factory) -> Path:
    """The folder of the small study's resume files (`small`)."""
    return tmp_path_factory.mktemp("small_run")


@pytest.fixture(scope="module")
def small(small_toml, small_dir):
    """The small study run in-process on one device, with resume files in `small_dir`."""
    run = run_study(load_study(small_toml), small_dir)
    assert run.complete and run.devices == 1
    return run


# --- the study and its files (no simulation) ---------------------------------------------


def test_example_study_loads_and_bad_studies_are_refused(tmp_path):
    st = load_study(ROOT / "data" / "study_example.toml")
    assert st.dims == (
        "reference_offset_hz",
        "reference_amplitude",
        "compensator_time_constant_s",
        "device",
    )
    assert st.shape == (3, 2, 2, 3) and st.kinds == ("main", "off", "rated")
    assert st.heatmap_axes == ("reference_offset_hz", "compensator_time_constant_s")
    # LPF axes split the grid into compiled groups; the rest stay in one batch.
    two = Study(axes=(Axis("reference_lpf_order", (4, 6)), Axis("reference_amplitude", (0.2, 0.5))))
    groups = static_groups(two)
    assert [g for g, _ in groups] == [{"reference_lpf_order": 4}, {"reference_lpf_order": 6}]
    assert [idx for _, idx in groups] == [[0, 1], [2, 3]]
    bad = {
        "unknown axis": {"axes": {"gain": [1.0]}},
        "unknown table": {"axis": {}},
        "unknown key": {"study": {"durration_s": 3.0}},
        "window longer than the run after switch-on": {"metrics": {"window_s": 5.5}},
        "offset above 0.4x the telemetry rate": {"axes": {"reference_offset_hz": [450.0]}},
        "band below the window's resolution": {"metrics": {"arw_band_hz": [0.1, 5.0]}},
        "objective metric": {"objective": {"minimise": "speed"}},
        "repeated values": {"axes": {"reference_amplitude": [0.5, 0.5]}},
    }
    for why, doc in bad.items():
        with pytest.raises(ConfigError):
            study_from_dict(doc)
        assert why
    bad_file = tmp_path / "bad.toml"
    bad_file.write_text("[study\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_study(bad_file)


def test_design_help_imports_no_jax():
    code = (
        "import sys\nfrom gyrojax.cli import main\n"
        "try:\n    main(['design', '--help'])\nexcept SystemExit:\n    pass\n"
        "assert 'jax' not in sys.modules, 'design --help imported jax'\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "--refine" in proc.stdout and "STUDY.toml" in proc.stdout


# --- the estimators on signals with known answers -------------------------------------------


def test_chunked_estimators_recover_known_signals():
    """Ripple, moments and noise density of synthetic telemetry, split in chunks.

    Rate = DC + a·cos(2π·80 t + 0.3) + white noise of σ; the lock-in's error is the noise
    through a Hann window, σ·sqrt(Σw²)/Σw·2 ≈ 2σ·sqrt(1.5/N) (N rows): a = 1e-3 is
    recovered within 5 such standard errors. The Welch density of white noise at
    rate r is σ·sqrt(2/r)/√2 °/s/√Hz; with ~60 averaged bins the estimate is within 20 %.
    """
    rate_hz, n, chunk = 1000.0, 8000, 1000
    rng = np.random.default_rng(7)
    t = (np.arange(n) + 1) / rate_hz
    sigma = 1e-3
    rate = 0.2 + 1e-3 * np.cos(2 * np.pi * 80.0 * t + 0.3) + sigma * rng.standard_normal(n)
    phi = -5.5 + 1e-3 * rng.standard_normal(n)
    zeros = np.zeros(n)
    tel = Telemetry(
        t, 3436.9 + zeros, phi, zeros, zeros, 8192.0 + zeros, zeros, -8192.0 + zeros, zeros,
        zeros, zeros, rate, zeros, zeros, 2e-6 + zeros, -5.56 + zeros,
    )  # fmt: skip
    spec = WindowSpec(n, 2000, chunk, 10, 1.0 / rate_hz)
    params = paper_params(LoopConfig(duration_s=1.0))  # Δf_r = 80 Hz
    stats = []
    fn = jax.jit(lambda tl, r0: chunk_statistics(tl, params, r0, spec))
    for c in range(n // chunk):
        sl = slice(c * chunk, (c + 1) * chunk)
        part = Telemetry(*(jnp.asarray(a[sl]) for a in tel))
        stats.append(jax.tree.map(np.asarray, fn(part, c * chunk)))
    m = merge_statistics(stats, spec)
    win = slice(2000, n)
    np.testing.assert_allclose(m["mean"][1], rate[win].mean(), rtol=0, atol=1e-15)
    np.testing.assert_allclose(m["m2"][0], np.sum((phi[win] - phi[win].mean()) ** 2), rtol=1e-12)
    sw, swx, zr, zi, er, ei = m["lockin"]
    amp = 2 * np.hypot(zr - swx / sw * er, zi - swx / sw * ei) / sw
    se = 2 * sigma * np.sqrt(1.5 / (n - 2000))
    assert abs(amp - 1e-3) < 5 * se
    dens = band_density_dph_rthz(rate[win] - rate[win].mean(), rate_hz, (2.0, 50.0))
    expected = sigma * np.sqrt(2 / rate_hz) / np.sqrt(2) * 3600
    assert dens == pytest.approx(expected, rel=0.2)
    # Settling: the last exit from the band, on the trace's time grid.
    tt = np.arange(100) * 0.01
    tr = np.where(tt < 0.5, -5.0 * np.exp(-tt / 0.1), 0.0)
    assert settling_time_s(tr, tt, 0.0, 0.1, 0.0) == pytest.approx(0.4)


def test_recommendation_excludes_unlocked_devices_and_finds_the_front():
    study = Study(
        duration_s=3.0,
        window_s=1.0,
        arw_band_hz=(1.0, 10.0),
        axes=(Axis("reference_offset_hz", (60.0, 90.0, 200.0)),),
        devices=2,
    )
    metrics = {}
    bias = {0: 0.12, 1: 0.01, 2: -0.26}
    ripple = {0: 8e-6, 1: 4e-7, 2: 1e-9}
    for s in range(3):
        for d in range(2):
            m = {
                k: 0.0
                for k in (
                    "phi0_final_deg", "true_phase_delay_deg", "fixed_point_deg",
                    "bias_fixed_point_deg", "phi0_jitter_deg", "rate_mean_dps",
                    "rate_noise_dph_rthz", "rate_noise_off_dph_rthz", "scale_factor_error_ppm",
                    "drive_freq_hz", "pll_error_max_deg", "amplitude_error_max_rel",
                )
            }  # fmt: skip
            m.update(
                settling_time_s=0.5 + 0.1 * d,
                bias_true_deg=bias[s] * (1 + 0.5 * d),
                ripple_dps=ripple[s],
                arw_penalty=1.1,
                locked=True,
                settled=True,
            )
            metrics[(s, d)] = m
    # Device 1 of the 90 Hz setting did not lock: reported, not averaged in.
    metrics[(1, 1)].update(locked=False, settled=False, bias_true_deg=99.0)
    table = {k: np.zeros(2) for k in ("fx_hz", "fy_hz", "Qx", "Qy", "loop_delay_s", "kxy", "dxy")}
    ds = build_dataset(study, metrics, table, {})
    agg = per_setting(ds)
    assert float(agg["yield"][1]) == 0.5
    assert float(agg["abs_bias_true_deg"][1]) == pytest.approx(0.01)  # the locked device only
    rec = recommend(ds, study)
    assert not rec["met"] and rec["excluded"]["not locked or settled on every device"] == 1
    assert rec["setting"] == {"reference_offset_hz": 60.0}  # least violation of 0.02°
    front = pareto_mask(np.array([[1.0, 1.0], [0.5, 2.0], [2.0, 2.0], [np.nan, 0.0]]))
    assert front.tolist() == [True, True, False, False]


# --- the small study -------------------------------------------------------------------------


@pytest.mark.slow
def test_small_study_metrics(small):
    """Every point locks and settles; bias, ripple and the kinds behave as the physics says.

    Against the predicted fixed point φe(f_r) + ε the settled φ0 sits within the 4th-order
    drive LPF's leakage bias (+0.005° at 80 Hz, docs/design.md §4) plus 3 jitter standard
    deviations (a generous bound on the window mean's noise); against the true φe(f_d) it
    is off by ε + [φe(f_r) − φe(f_d)] (Table 1: +0.024° at 80 Hz, −0.06° at 160 Hz).
    """
    ds = small.dataset
    assert ds.sizes == {"reference_offset_hz": 2, "reference_amplitude": 1, "device": 2}
    assert bool(ds["locked"].all()) and bool(ds["settled"].all())
    jit = ds["phi0_jitter_deg"].values
    assert np.all(np.abs(ds["bias_fixed_point_deg"].values) < 0.005 + 3 * jit)
    fs = 200_000.0
    for off in (80.0, 160.0):
        sel = ds.sel(reference_offset_hz=off, reference_amplitude=0.5)
        for d in range(2):
            fx, q = float(ds["device_fx_hz"][d]), float(ds["device_Qx"][d])
            tau = float(ds["device_loop_delay_s"][d])
            fd = float(sel["drive_freq_hz"][d])
            expected = analytic.compensator_fixed_point_deg(fd, off, fx, q, tau, fs) - float(
                analytic.phase_delay_deg(fd, tau, fs)
            )
            got = float(sel["bias_true_deg"][d])
            assert got == pytest.approx(expected, abs=0.005 + 3 * float(sel["phi0_jitter_deg"][d]))
    # The Δfr line in the rate output falls with the offset (the LPFs attenuate it).
    r = ds["ripple_dps"]
    assert np.all(r.sel(reference_offset_hz=160.0).values < r.sel(reference_offset_hz=80.0).values)
    assert np.all(np.isfinite(ds["arw_penalty"].values)) and np.all(ds["arw_penalty"].values > 0)
    # 10 °/s read through the nominal scale factor: within 1 % (the loop phase's cos and
    # the lock off resonance; measured ≈ -0.2 %).
    assert np.all(np.abs(ds["scale_factor_error_ppm"].values) < 1e4)


@pytest.mark.slow
def test_settled_scale_factor_error_follows_eq17():
    """Noise off, ideal ADC, the nominal device, 8 s: the scale-factor error is Eq. 17's.

    Eq. 17 (`analytic.ftr_rate_output`): V_Ω per Ω is 2 A_x ω_d sin φx* / (k_y sinc(f_d/fs))
    with A_x held by the AGC, against the nominal 2 A_x ω_x / (k_y sinc(f_x/fs)); so the
    error is (f_d/f_x)(−sin φx*) sinc(f_x/fs)/sinc(f_d/fs) − 1, φx* the resonator's phase
    at the locked f_d (the compensator's bias: −0.16 ppm at 80 Hz, −4.8 ppm at 160 Hz).
    Measured agreement 0.01 ppm; the 0.1 ppm bound is 200× below what an unsettled 4 s
    run reads (−20 ppm of loop transient, docs/design.md §14).
    """
    study = study_from_dict(
        {
            "study": {
                "name": "sf",
                "duration_s": 8.0,
                "chunk_s": 4.0,
                "noise": False,
                "adc_bits": 0,
            },
            "design": {"compensation_on_s": 0.8},
            "axes": {"reference_offset_hz": [80.0, 160.0]},
            "devices": {"count": 0},
            "metrics": {"window_s": 2.0, "arw": False, "applied_rate_dps": 5.0},
        }
    )
    ds = run_study(study).dataset
    params = paper_params(LoopConfig())
    fx, q = float(params.resonator.fx_hz), float(params.resonator.Qx)
    fs = study.sample_rate_hz
    for off in (80.0, 160.0):
        point = ds.sel(reference_offset_hz=off)
        fd = float(point["drive_freq_hz"].values.ravel()[0])
        phi = np.radians(float(analytic.resonator_phase_deg(fd, fx, q)))
        expected = (fd / fx * -np.sin(phi) * np.sinc(fx / fs) / np.sinc(fd / fs) - 1.0) * 1e6
        got = float(point["scale_factor_error_ppm"].values.ravel()[0])
        assert got == pytest.approx(expected, abs=0.1), (off, got, expected)


@pytest.mark.slow
def test_chunked_metrics_equal_one_unchunked_run(small):
    """The study's chunk-accumulated metrics of one trajectory against one `run_closed_loop`.

    Different layouts (a batch of 2 in chunks vs one trajectory in one scan) round
    differently; the loop amplifies round-off to ~1e-9 of a channel's value over a run
    (measured between device counts: 1.2e-9° on φ0), so the budget is 1e-7 of each
    channel's range (docs/design.md §11): 6e-7° on φ0-derived numbers.
    """
    study = small.study
    static, settings = static_groups(study)[0]
    tr = group_trajectories(study, static, settings)
    i = 0  # setting 0 (80 Hz), device 0, kind main
    assert (tr.setting[i], tr.device[i], tr.kind[i]) == (0, 0, 0)
    leaves, keys = take(tr, np.array([i]))
    params = jax.tree.unflatten(
        jax.tree.structure(tr.params),
        [leaf[0] if b else leaf for leaf, b in zip(leaves, tr.batched, strict=True)],
    )
    tel = jax.tree.map(np.asarray, run_closed_loop(params, tr.config, keys[0]))
    spec, _ = window_spec(study, tr.config)
    w = slice(spec.window_row0, spec.n_rows)
    phi = tel.comp_phase_deg[w]
    sel = small.dataset.isel(reference_offset_hz=0, reference_amplitude=0, device=0)
    assert float(sel["phi0_final_deg"]) == pytest.approx(phi.mean(), abs=6e-7)
    assert float(sel["phi0_jitter_deg"]) == pytest.approx(phi.std(ddof=1), abs=6e-7)
    true = tel.true_phase_delay_deg[w].mean()
    assert float(sel["bias_true_deg"]) == pytest.approx(phi.mean() - true, abs=6e-7)
    # The ripple by a direct Hann-windowed lock-in over the window.
    x, t = tel.rate_dps[w], tel.time_s[w]
    u = (np.arange(len(x)) + 0.5) / len(x)
    hann = np.sin(np.pi * u) ** 2
    z = np.sum(hann * (x - np.sum(hann * x) / hann.sum()) * np.exp(-2j * np.pi * 80.0 * t))
    assert float(sel["ripple_dps"]) == pytest.approx(2 * abs(z) / hann.sum(), rel=1e-6)


@pytest.mark.slow
def test_sharded_over_four_devices_is_bit_identical(small, small_toml, tmp_path):
    """The CLI in a subprocess with 4 forced host devices: the same numbers, bit for bit.

    Blocks of `device_batch` trajectories run per device whatever the device count, so
    each device computes the same shapes as the single device did (see
    `gyrojax.studies.sharding`); the 12 trajectories are 6 blocks, i.e. 2 calls of 4
    devices, the second padded with copies.
    """
    out = tmp_path / "four"
    env = dict(
        os.environ,
        XLA_FLAGS="--xla_force_host_platform_device_count=4",
        JAX_COMPILATION_CACHE_DIR=str(tmp_path / "cache"),
    )
    proc = subprocess.run(
        [sys.executable, "-m", "gyrojax.cli", "design", "--config", str(small_toml), "--out",
         str(out), "--no-progress"],
        capture_output=True, text=True, env=env, cwd=ROOT,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "on 4 device(s)" in proc.stdout
    four = read_dataset(out / "study.nc")
    assert four.attrs["devices"] == 4
    one = small.dataset
    for name in one.data_vars:
        np.testing.assert_array_equal(four[name].values, one[name].values, err_msg=name)
    # The other files of the command.
    summary = json.loads((out / "summary.json").read_text())
    assert summary["points"] == 4 and summary["format"] == "gyrojax-design-summary/1"
    rows = (out / "points.csv").read_text().splitlines()
    assert len(rows) == 1 + 4 and rows[0].startswith("reference_offset_hz,reference_amplitude")
    assert (out / "pareto.png").stat().st_size > 0 and (out / "heatmap.png").stat().st_size > 0


@pytest.mark.slow
def test_interrupted_study_resumes_from_its_finished_chunks(small, small_toml, tmp_path):
    study = load_study(small_toml)
    first = run_study(study, tmp_path, max_chunks=2)
    assert not first.complete and first.chunks_computed == 2
    assert len(list((tmp_path / "chunks").rglob("stats-*.npz"))) == 2
    second = run_study(study, tmp_path)
    assert second.complete and second.chunks_computed == second.chunks_total - 2
    for name in small.dataset.data_vars:
        np.testing.assert_array_equal(
            second.dataset[name].values, small.dataset[name].values, err_msg=name
        )
    # Another study's chunks are refused, not mixed in.
    with pytest.raises(ConfigError, match="another study"):
        run_study(study.with_(seed=4), tmp_path)


# --- gradient refinement ------------------------------------------------------------------------


@pytest.mark.slow
def test_refinement_derivative_matches_central_differences():
    """dJ/dθ by `jax.jvp` through `run_closed_loop` against central differences (noise off).

    The central difference D(h) = g + c·h² + O(h⁴); D(2h) − D(h) = 3c·h², so the
    truncation error of D(h) is |D(2h) − D(h)|/3, doubled for the O(h⁴) rest. Round-off:
    J is a window mean of φ0 evaluated to ~1e-9° (the loop's round-off amplification,
    measured between layouts), which costs 2·1e-9/(2h) in D(h).
    """
    study = Study(
        duration_s=1.0,
        noise=False,
        design={"compensation_on_s": 0.2, "compensator_time_constant_s": 0.1},
        axes=(Axis("reference_offset_hz", (80.0,)),),
        window_s=0.4,
        arw=False,
        arw_band_hz=(5.0, 10.0),
    )
    problem = refine_problem(study, {"reference_offset_hz": 80.0})
    # The gain formula in JAX is design_controller's.
    fx = paper_params(problem.config)
    ki = design_controller(
        fx.resonator, fx.electronics, problem.config, compensator_time_constant_s=0.1,
        reference_offset_hz=80.0, reference_amplitude=0.5,
    ).controller.comp_ki  # fmt: skip
    assert float(compensator_gain(fx, problem.config, 80.0, 0.5, 0.1)) == pytest.approx(
        float(ki), rel=1e-12
    )
    theta = problem.theta0
    j, grad, parts = value_and_gradient(problem, theta)
    assert j == pytest.approx(np.hypot(parts["bias_deg"], 1e-4) + 0.01 * parts["settling_proxy_s"])
    for i in range(len(theta)):
        h = 1e-3 * theta[i]
        e = np.zeros_like(theta)
        e[i] = 1.0

        def d(step, e=e):
            return (value(problem, theta + step * e) - value(problem, theta - step * e)) / (
                2 * step
            )

        d1, d2 = d(h), d(2 * h)
        tol = 2 * abs(d2 - d1) / 3 + 2e-9 / (2 * h)
        assert abs(d1 - grad[i]) <= tol, (problem.variables[i], d1, grad[i], tol)
        assert abs(d1 - grad[i]) < 0.05 * abs(grad[i])
    # A refinement step lowers the objective (toward the bias-free offset near 87 Hz).
    r = refine(problem, steps=1, trust=0.1)
    assert r["accepted_steps"] == 1 and r["end"]["objective"] < r["start"]["objective"]
    assert r["end"]["theta"]["reference_offset_hz"] > 80.0


# --- the command --------------------------------------------------------------------------------


@pytest.mark.slow
def test_cli_quick_writes_dataset_table_summary_and_plots(tmp_path, capsys):
    out = tmp_path / "quick"
    assert main(["design", "--quick", "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "recommended:" in text
    ds = xr.open_dataset(out / "study.nc", engine="h5netcdf")
    try:
        assert ds.sizes["reference_offset_hz"] * ds.sizes["compensator_time_constant_s"] >= 8
        assert bool(ds["locked"].all())
    finally:
        ds.close()
    rows = (out / "points.csv").read_text().splitlines()
    assert len(rows) == 1 + 8
    summary = json.loads((out / "summary.json").read_text())
    rec = summary["recommendation"]
    assert set(rec["setting"]) == {"reference_offset_hz", "compensator_time_constant_s"}
    assert rec["why"] and rec["objective"]["minimise"] == "settling_time_s"
    assert rec["pareto_front"]
    for name in ("heatmap.png", "pareto.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # A rerun resumes from the finished chunks: nothing left to simulate.
    assert main(["design", "--quick", "--out", str(out), "--no-progress"]) == 0
    again = json.loads((out / "summary.json").read_text())
    assert again["run"]["chunks_computed"] == 0
    assert again["recommendation"]["setting"] == rec["setting"]


@pytest.mark.slow
def test_cli_refine_improves_the_recommended_setting(
    small, small_dir, small_toml, tmp_path, capsys
):
    """`--refine`: gradient steps from the recommended grid point, then its evaluation.

    The grid is the small study's: its finished chunks are copied in, so the command
    resumes with nothing left to simulate (a resume gives the same numbers:
    `test_interrupted_study_resumes_from_its_finished_chunks`) and what runs is the
    refinement and its evaluation."""
    out = tmp_path / "refined"
    shutil.copytree(small_dir / "chunks", out / "chunks")
    assert main(["design", "--config", str(small_toml), "--refine", "--out", str(out)]) == 0
    assert "refined (" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["run"]["chunks_computed"] == 0  # the grid came from the copied chunks
    ref = summary["refinement"]
    assert ref["end"]["objective"] <= ref["start"]["objective"]
    assert set(ref["end"]["theta"]) == set(ref["variables"])
    assert ref["evaluated"]["yield"] == 1.0  # the refined setting locks on every device


def test_distributed_launch_is_read_from_the_environment():
    from gyrojax.studies.sharding import distributed_requested

    assert not distributed_requested({})
    assert not distributed_requested({"SLURM_JOB_ID": "1", "SLURM_NTASKS": "1"})
    assert distributed_requested({"SLURM_JOB_ID": "1", "SLURM_NTASKS": "4"})
    assert distributed_requested({"OMPI_COMM_WORLD_SIZE": "2"})
    assert distributed_requested({"JAX_COORDINATOR_ADDRESS": "a:1234"})
    assert not distributed_requested({"JAX_COORDINATOR_ADDRESS": "a:1", "GYROJAX_DISTRIBUTED": "0"})
    assert distributed_requested({"GYROJAX_DISTRIBUTED": "1"})


def test_cpu_devices_option(monkeypatch):
    """`--cpu-devices`: a count or auto; it cannot change a JAX that has started."""
    import argparse

    from gyrojax.commands.design import configure_cpu_devices, cpu_devices

    assert cpu_devices("auto") is None and cpu_devices("3") == 3
    for bad in ("0", "-2", "two"):
        with pytest.raises(argparse.ArgumentTypeError, match="count >= 1"):
            cpu_devices(bad)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    # JAX is running in this process: auto is silent, an explicit count says why not.
    assert configure_cpu_devices(None) is None
    assert "ignored" in configure_cpu_devices(2)
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false"
