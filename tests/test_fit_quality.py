"""Goodness of fit: mismatch is flagged and widened for, spikes are found and dropped.

Oracles: recordings simulated with a *modified* chain (the exact chain of
`gyrojax.sweep.SweepModel` with a drift, a feedthrough, a cubic stiffness, another LPF or
another stimulus than the sidecar says) and fitted with the nominal one, over seeded noise
realisations; recordings with spikes of known size at known rows; the fit of the same
recording without them. See `fitting.quality` for the statistics.
"""

from __future__ import annotations

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fitting
from fitting.clock import with_clock_uncertainty
from fitting.quality import (
    ALPHA,
    coloured_energy,
    find_outliers,
    ljung_box,
    lpf_peak_gain,
    outlier_threshold,
)
from fitting.sweep.fit import TimeDomainFitter, check_recording_values
from gyrojax.errors import RecordingError
from gyrojax.io import SweepRecording, write_sweep
from gyrojax.params import DriveMode
from gyrojax.plant import discretize_drive_mode
from gyrojax.stimulus import Chirp
from gyrojax.sweep import SweepConfig, SweepModel, adc_noise
from gyrojax.synthetic import synthesize_sweep, truth_block

NAMES = ("f_hz", "Q", "loop_delay_s", "gain", "phase_delay_deg")
NOISE_LSB = 3.0

# A 2 s chirp across a Q = 2000 resonator (ring-down 0.19 s): 400 k steps, ~0.5 s a fit.
CONFIG = SweepConfig(Chirp(3435.0, 3439.0, 2.0), adc_bits=20)
DEVICE = DriveMode(3437.0, 2000.0, 2e-6, 1e10)


# --- the mismatched chain -----------------------------------------------------------


@eqx.filter_jit
def _measure(model: SweepModel, device: DriveMode, noise, feedthrough, cubic):
    """ADC noise, quantisation and demodulation of `SweepModel.measure`, plus

    - `feedthrough` (LSB per DAC code): the DAC's output reaches the ADC directly, one
      sample late: $x_m = g\\,x + c\\,u_{k-1}$;
    - `cubic` ($\\beta$, per unit $x^2$): the stiffness $\\omega^2(1 + \\beta x^2)$, to first
      order in $\\beta$: the linear plant driven by $-\\omega^2\\beta x^3$ of the linear
      response (midpoint-held), added to it. Exact to $O(\\beta^2)$, far below the noise.
    """
    cfg = model.config
    dec, rows = cfg.decimation, cfg.n_rows
    x = model.displacement(device)  # (dec, rows), sample k = n*dec + j at [j, n]
    if cubic is not None:
        xt = x.T.reshape(-1)
        w = 2.0 * jnp.pi * device.f_hz
        force = -(w**2) * cubic * xt**3
        held = 0.5 * (force + jnp.concatenate([force[1:], force[-1:]]))
        plant, _ = discretize_drive_mode(
            DriveMode(device.f_hz, device.Q, 0.0, 1.0), cfg.sample_rate_hz
        )
        g = plant.gamma0[:, 0] + plant.gamma1[:, 0]

        def step(s, f):
            return plant.Ad @ s + g * f, s[0]

        _, dx = jax.lax.scan(step, jnp.zeros(2), held)
        x = x + dx.reshape(rows, dec).T
    xm = device.gain * x
    if feedthrough is not None:
        nbuf = cfg.delay_line_length
        u = jax.lax.dynamic_slice(model.drive_code, (nbuf - 1,), (rows * dec,))
        xm = xm + feedthrough * u.reshape(rows, dec).T
    xm = xm + noise.T
    full = 2.0 ** (cfg.adc_bits - 1)
    return model.demodulate(jnp.clip(jnp.round(xm), -full, full - 1))


def _peak_displacement(model: SweepModel, device: DriveMode) -> float:
    return float(jnp.max(jnp.abs(model.displacement(device))))


# Each mismatch at a realistic level (per unit of what it perturbs):
MISMATCHES = {
    # The ADC/front-end gain drifts linearly by 1e-4 over the 2 s sweep (a preamplifier's
    # ~100 ppm/K warming by 1 K); truth is the mean gain.
    "gain-drift-1e-4": ("gain_drift", 1e-4),
    # Capacitive drive-to-sense feedthrough at -60 dB of the resonant peak reading.
    "feedthrough-60dB": ("feedthrough", 1e-3),
    # Cubic (Duffing) stiffness shifting f by 1 ppm at the sweep's peak amplitude: a mode
    # with 100 ppm at a 10 µm operating amplitude, swept at 1 µm.
    "cubic-1ppm": ("cubic", 1e-6),
    # The LPF's cutoff is 1 % above what the sidecar says (20.2 Hz for 20 Hz).
    "lpf-cutoff-1%": ("lpf", 0.01),
    # The controller's clock drifts by 0.1 ppm over the sweep (a crystal at ~1 ppm/K
    # warming by 0.1 K): the DDS frequency ends 0.1 ppm above the sidecar's stop.
    "drive-frequency-drift-0.1ppm": ("drift", 1e-7),
}


@pytest.fixture(scope="module")
def nominal():
    model = SweepModel(CONFIG)
    return model, TimeDomainFitter(CONFIG, model)


def mismatched(kind: str, level: float, seed: int, models: dict) -> SweepRecording:
    """A recording of `DEVICE` on `CONFIG` made by the chain with one mismatch.

    `models` maps each simulated configuration to its `SweepModel` and the peak noise-free
    displacement of `DEVICE` on it (the same for every seed: computed once per
    configuration, not once per recording)."""
    sim_cfg = CONFIG
    if kind == "lpf":
        sim_cfg = dataclasses.replace(CONFIG, lpf_cutoff_hz=CONFIG.lpf_cutoff_hz * (1 + level))
    elif kind == "drift":
        st = CONFIG.stimulus
        drifted = dataclasses.replace(st, stop_hz=st.stop_hz * (1 + level))
        sim_cfg = dataclasses.replace(CONFIG, stimulus=drifted)
    if sim_cfg not in models:
        sim_model = SweepModel(sim_cfg)
        models[sim_cfg] = sim_model, _peak_displacement(sim_model, DEVICE)
    model, x_pk = models[sim_cfg]
    feed = level * float(DEVICE.gain) * x_pk if kind == "feedthrough" else None
    cubic = (level / 0.375) / x_pk**2 if kind == "cubic" else None
    noise = adc_noise(jax.random.PRNGKey(seed), sim_cfg, NOISE_LSB)
    d_i, d_q = (np.asarray(d) for d in _measure(model, DEVICE, noise, feed, cubic))
    if kind == "gain_drift":
        t = CONFIG.time_s
        ramp = 1.0 + level * (t / t[-1] - 0.5)
        d_i, d_q = d_i * ramp, d_q * ramp
    return SweepRecording(
        config=CONFIG,
        time_s=CONFIG.time_s,
        freq_hz=CONFIG.freq_hz,
        d_i=d_i,
        d_q=d_q,
        truth=truth_block(DEVICE, CONFIG, NOISE_LSB),
    )


# --- the statistics on their own -------------------------------------------------------


def test_ljung_box_and_coloured_energy(rng):
    """White noise passes; AR(1) with rho = 0.2 over 4000 rows fails by far."""
    white = rng.normal(size=(4000, 2))
    rho, q, dof, p = ljung_box(white)
    assert dof == 40 and p > ALPHA and np.all(np.abs(rho) < 4 / np.sqrt(4000))
    ar = np.empty_like(white)
    ar[0] = white[0]
    for t in range(1, ar.shape[0]):
        ar[t] = 0.2 * ar[t - 1] + white[t]
    assert ljung_box(ar)[3] < 1e-12
    # The lag-1 energy: ~0 (sd sqrt(N)) for white noise, ~N rho sigma^2 for AR(1).
    assert coloured_energy(white) < 4 * np.sqrt(white.size)
    e = coloured_energy(ar) / (white.size * np.var(ar))
    assert 0.17 < e < 0.23


def test_lpf_peak_gain_is_the_impulse_response_l1_norm():
    """Scale-free: 1 for order 1; 1.0903 for order 2, the analog prototype's (an independent
    `scipy.signal.impulse` of butter(2, 1, analog=True) integrates to 1.09033)."""
    import scipy.signal

    for fc in (20.0, 0.001, 2000.0):
        sos1 = scipy.signal.butter(1, fc, fs=200_000.0, output="sos")
        sos2 = scipy.signal.butter(2, fc, fs=200_000.0, output="sos")
        assert lpf_peak_gain(sos1) == pytest.approx(1.0, abs=1e-9)
        assert lpf_peak_gain(sos2) == pytest.approx(1.09033, rel=2e-3)


SMALL = SweepConfig(Chirp(3420.0, 3455.0, 1.0), adc_bits=20)
SMALL_DEVICE = DriveMode(3437.0, 400.0, 3e-6, 1e10)


@pytest.fixture(scope="module")
def small():
    """A 1 s chirp of a Q = 400 resonator (200 k steps, ~0.1 s a fit) and its clean fit."""
    model = SweepModel(SMALL)
    fitter = TimeDomainFitter(SMALL, model)
    rec = synthesize_sweep(SMALL_DEVICE, SMALL, NOISE_LSB, seed=3, model=model)
    return model, fitter, rec, fitting.fit_sweep(rec, fitter=fitter)


@pytest.mark.slow
def test_outliers_in_exact_row_noise(small, rng):
    """Row noise with the whitener's own correlation (`color` of white noise), plus one
    spike: found at its entry, sized to 1 % (its std is ~1e-3 LSB), nothing else; pure
    noise: nothing."""
    _, fitter, _, _ = small
    W = fitter.whitener
    noise = W.color(NOISE_LSB * rng.normal(size=(W.n_rows, 2)))
    white = np.asarray(W.whiten(jnp.asarray(noise)))
    assert find_outliers(W, white)[0] == ()
    for index, channel in ((417, 1), (0, 0), (W.n_rows - 1, 1)):
        spiked = noise.copy()
        spiked[index, channel] -= 2.0  # residual = model - data: a +2 LSB spike in the data
        found, basis, more = find_outliers(W, np.asarray(W.whiten(jnp.asarray(spiked))))
        assert [(o.index, o.channel) for o in found] == [(index, channel)] and not more
        assert found[0].size_lsb == pytest.approx(2.0, rel=1e-2)
        assert found[0].row == index + 2 and found[0].column == ("d_i", "d_q")[channel]
        assert found[0].z > outlier_threshold(white.size)
        np.testing.assert_allclose(basis.T @ basis, np.eye(1), atol=1e-12)


# --- every fit reports its quality ---------------------------------------------------


@pytest.mark.slow
def test_clean_fit_is_white_and_not_widened(small):
    _, _, rec, result = small
    q = result.quality
    assert q.white and not q.widened and q.outliers == () and not q.exceeds_noise
    # chi2/dof against the stated noise sqrt(3^2 + 1/12): ~1 within its 4 sd.
    assert abs(q.chi2_dof - 1.0) < 4.0 * np.sqrt(2.0 / q.dof)
    assert q.stated_noise_lsb == pytest.approx(np.sqrt(9.0 + 1.0 / 12.0))
    assert result.notes == ()
    block = json.loads(json.dumps(result.to_json()))["quality"]
    assert block["white"] is True and block["std_inflation"] == 1.0
    assert block["ljung_box"]["lags"] == 20 and block["ljung_box"]["p_value"] > ALPHA
    assert len(block["autocorrelation"]["d_i"]) == 20 and block["outliers"] == []
    assert block["noise"]["exceeds"] is False


@pytest.mark.slow
def test_table_states_units_and_one_sigma(small):
    _, _, rec, result = small
    text = result.table(rec.truth)
    head = text.splitlines()[0].split()
    assert head[:4] == ["parameter", "unit", "value", "±1σ"] and "err/std" in head
    units = {line.split()[0]: line.split()[1] for line in text.splitlines()[1:]}
    assert units["f_hz"] == "Hz" and units["loop_delay_s"] == "s"
    assert units["phase_delay_deg"] == "deg" and units["Q"] == "-"
    assert units["gain"] == result.space.quantity("gain").unit
    assert "widened" not in text


# --- spikes ----------------------------------------------------------------------------


def _spiked(rec: SweepRecording, index: int, column: str, size: float) -> SweepRecording:
    values = np.asarray(getattr(rec, column), dtype=np.float64).copy()
    values[index] += size
    return dataclasses.replace(rec, **{column: values})


@pytest.mark.slow
def test_a_spike_is_reported_by_its_csv_row(small, tmp_path):
    """300 LSB in one d_i row: today's σ̂ and std ~1e4× inflated, no hint. Now the note
    names the row as the CSV's line (checked against the written file), and robust=True
    gives back the clean fit."""
    _, fitter, rec, clean = small
    index = 401
    bad = _spiked(rec, index, "d_i", 300.0)
    csv, _ = write_sweep(tmp_path / "spiked", bad)
    line = csv.read_text().splitlines()[index + 2 - 1]  # CSV row N is line N (1-based)
    assert float(line.split(",")[2]) == pytest.approx(bad.d_i[index])
    plain = fitting.fit_sweep(bad, fitter=fitter, check=False)
    (o,) = plain.quality.outliers
    assert (o.row, o.column) == (index + 2, "d_i") and o.size_lsb == pytest.approx(300, rel=1e-3)
    assert any(f"row {index + 2} (d_i" in n and "robust=True" in n for n in plain.notes)
    assert plain.std("f_hz") > 100 * clean.std("f_hz")  # what the spike does unmasked
    with pytest.raises(fitting.NotIdentified, match=f"row {index + 2} \\(d_i\\) is an isolated"):
        fitting.fit_sweep(bad, fitter=fitter)
    robust = fitting.fit_sweep(bad, fitter=fitter, robust=True)
    (o,) = robust.quality.outliers
    assert (o.row, o.column) == (index + 2, "d_i") and robust.quality.robust
    assert robust.quality.white and not robust.quality.widened
    assert any("left out of the fit" in n for n in robust.notes)
    assert robust.residual_rms == pytest.approx(clean.residual_rms, rel=0.01)
    assert robust.residual_rows[index, 0] == pytest.approx(-300.0, abs=1.0)  # for plots
    for n in NAMES:  # one entry of 2000 dropped: the clean fit, to a small part of its std
        assert abs(robust.value(n) - clean.value(n)) < 0.2 * clean.std(n)
        assert robust.std(n) == pytest.approx(clean.std(n), rel=0.02)
    block = robust.to_json()["quality"]
    assert block["robust"] is True and block["outliers"][0]["row"] == index + 2


@pytest.mark.slow
def test_robust_fit_of_gross_spikes(small):
    """Spikes 70× and 35× the resonance's peak |D| (within the ADC's reach): the robust
    fit's start (a running median) and first solve (the spikes seen at the start profiled
    out) ignore them, and it gives back the clean fit."""
    _, fitter, rec, clean = small
    bad = _spiked(_spiked(rec, 150, "d_q", 2e5), 700, "d_i", -1e5)
    robust = fitting.fit_sweep(bad, fitter=fitter, robust=True)
    assert sorted((o.row, o.column) for o in robust.quality.outliers) == [
        (152, "d_q"),
        (702, "d_i"),
    ]
    for n in NAMES:
        assert abs(robust.value(n) - clean.value(n)) < 0.2 * clean.std(n)
    plain = fitting.fit_sweep(bad, fitter=fitter, check=False)
    assert {(o.row, o.column) for o in plain.quality.outliers} >= {(152, "d_q")}


@pytest.mark.slow
def test_values_no_adc_can_read_are_refused(small):
    """Beyond full scale × the LPF's peak gain (20 bit, 2nd order: 5.7e5 LSB), or not
    finite: a RecordingError naming row (index + 2) and column, before any fit."""
    _, fitter, rec, _ = small
    check_recording_values(rec)  # a real recording passes
    edge = _spiked(rec, 10, "d_q", 2**19 * 1.09 - float(rec.d_q[10]))
    check_recording_values(edge)  # within the LPF's overshoot of full scale: possible
    for size, words in ((1e6, "[0-9.]+ is beyond .* full scale 524288"), (np.nan, "not finite")):
        with pytest.raises(RecordingError, match=f"row 125, column 'd_q'.*{words}"):
            fitting.fit_sweep(_spiked(rec, 123, "d_q", size), fitter=fitter)
    ideal = dataclasses.replace(rec, config=dataclasses.replace(SMALL, adc_bits=None))
    with pytest.raises(RecordingError, match="row 3, column 'd_i'.*2\\^53"):
        fitting.fit_sweep(_spiked(ideal, 1, "d_i", 1e300))


# --- injected mismatch: converged, flagged, covered ------------------------------------

N_SEEDS = 20
MIN_WITHIN_2SIGMA = 16
"""Binomial(20, 0.9545): P(fewer than 16 within 2σ) = 0.17 % for an honest std."""
MISMATCH_SEEDS = 10
MISMATCH_MIN_WITHIN_2SIGMA = 7
"""Binomial(10, 0.9545): P(fewer than 7 within 2σ) = 0.07 % for an honest std. A mismatch
must be flagged on every seed and its widened std must cover; ten seeds show both (a
flag missed on 1 recording in 4 would pass ten seeds with probability 6 %), and the
clean recordings, whose false-alarm rate is the finer claim, keep twenty."""


@pytest.fixture(scope="module")
def mismatch_runs(nominal):
    """No mismatch over 20 seeds, each mismatch over 10, fitted with the one compiled
    nominal fit."""
    model, fitter = nominal
    models = {CONFIG: (model, _peak_displacement(model, DEVICE))}
    runs = {}
    for name, (kind, level) in {"none": ("none", 0.0), **MISMATCHES}.items():
        runs[name] = []
        for seed in range(N_SEEDS if name == "none" else MISMATCH_SEEDS):
            rec = mismatched(kind, level, 500 + seed, models)
            runs[name].append((rec, fitting.fit_sweep(rec, fitter=fitter, check=False)))
    return runs


def _z(runs):
    return np.array([[(r.value(n) - rec.truth[n]) / r.std(n) for n in NAMES] for rec, r in runs])


@pytest.mark.slow
def test_clean_recordings_are_not_flagged(mismatch_runs):
    runs = mismatch_runs["none"]
    assert all(r.converged and r.quality.outliers == () for _, r in runs)
    assert sum(not r.quality.white for _, r in runs) <= 1  # P(>= 2 of 20 at 1e-3): 2e-4
    z = _z(runs)
    assert np.all(np.sum(np.abs(z) <= 2.0, axis=0) >= MIN_WITHIN_2SIGMA), z
    # mean z² of 20 honest z-scores: chi²_20/20, 0.1 % and 99.9 % quantiles 0.30, 2.27.
    assert np.all((np.mean(z**2, axis=0) > 0.30) & (np.mean(z**2, axis=0) < 2.27)), z


@pytest.mark.slow
@pytest.mark.parametrize("name", list(MISMATCHES))
def test_mismatch_is_flagged_and_its_widened_std_covers(mismatch_runs, name):
    """Converged, flagged (not white, std widened, a note), no false spikes, and the
    widened std covers the error on ≥ 7 of 10 seeds for every parameter (measured: 10).

    Without the widening the errors are 10–300 std (σ̂-scaled): the misfit is far above
    the noise. The drive-frequency drift is the exception that cannot be covered: a
    wrong drive frequency is a wrong reference for f, the fitted f follows it (by the
    drift while the resonance is crossed, ~2e-4 Hz here) and no residual test sees it
    for what it is; the other parameters are covered.
    """
    runs = mismatch_runs[name]
    assert all(r.converged for _, r in runs)
    for _, r in runs:
        q = r.quality
        assert not q.white and q.widened and q.outliers == ()
        assert any("not white" in n for n in r.notes)
        assert "widened" in r.table()
    z = _z(runs)
    unwidened = z * np.array([[r.quality.std_inflation] for _, r in runs])
    assert np.max(np.abs(unwidened)) > 10.0  # a mismatch the unwidened std do not cover
    within = np.sum(np.abs(z) <= 2.0, axis=0)
    covered = [n != "f_hz" or not name.startswith("drive-frequency") for n in NAMES]
    for n, ok, w in zip(NAMES, covered, within, strict=True):
        if ok:
            assert w >= MISMATCH_MIN_WITHIN_2SIGMA, (n, w, z[:, NAMES.index(n)])
    if name.startswith("drive-frequency"):
        st = CONFIG.stimulus
        drift = st.stop_hz * MISMATCHES[name][1]  # drive-frequency error at the end
        err = np.array([r.value("f_hz") - rec.truth["f_hz"] for rec, r in runs])
        assert np.all((err < -0.25 * drift) & (err > -drift)), (err, drift)
        # Stated as the clock's uncertainty (`--clock-ppm`, its 0.1 ppm), f is covered.
        ppm = 1e6 * MISMATCHES[name][1]
        stated = [(rec, with_clock_uncertainty(r, ppm)) for rec, r in runs]
        z_f = [(w.value("f_hz") - rec.truth["f_hz"]) / w.std("f_hz") for rec, w in stated]
        assert np.sum(np.abs(z_f) <= 2.0) >= MISMATCH_MIN_WITHIN_2SIGMA, z_f


# --- the command line ----------------------------------------------------------------


@pytest.mark.slow
def test_cli_reports_the_spike_and_fits_robustly(small, tmp_path, capsys):
    """`gyrojax fit` of a recording with a spike: exit 6 with the row and the advice;
    `--robust`: exit 0, the row in the notes and the JSON, the quality line printed."""
    from gyrojax.cli import main

    _, _, rec, _ = small
    csv, _ = write_sweep(tmp_path / "spiked", _spiked(rec, 999, "d_q", -300.0))
    assert main(["fit", str(csv)]) == 6
    err = capsys.readouterr().err
    assert "NotIdentified" in err and "row 1001 (d_q) is an isolated spike" in err
    assert "--robust" in err
    out_json = tmp_path / "fit.json"
    assert main(["fit", str(csv), "--robust", "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    assert "±1σ" in out and "quality: residual white" in out and "row 1001 (d_q" in out
    quality = json.loads(out_json.read_text())["quality"]
    assert quality["robust"] is True and [o["row"] for o in quality["outliers"]] == [1001]
    assert main(["fit", str(csv), "--robust", "--noise-lsb", "6"]) == 0
    assert "exceeds" not in capsys.readouterr().out  # 3 LSB is below the stated 6


@pytest.mark.slow
def test_no_fit_reads_truth(small):
    """Deleting the recording's `truth`, or making it wildly wrong, changes no fitted number,
    std or quality verdict: the χ² reference is the sidecar's `controller.adc_noise_lsb`."""
    _, fitter, rec, fit = small
    wrong = {k: 7.0 * v + 1.0 for k, v in rec.truth.items()}
    for truth in (None, wrong):
        other = fitting.fit_sweep(dataclasses.replace(rec, truth=truth), fitter=fitter)
        np.testing.assert_array_equal(other.values, fit.values)
        np.testing.assert_array_equal(other.covariance, fit.covariance)
        assert other.quality.summary() == fit.quality.summary()
    # The stated noise is what the level test reads: without it there is no level test.
    unstated = fitting.fit_sweep(dataclasses.replace(rec, adc_noise_lsb=None), fitter=fitter)
    assert unstated.quality.summary() != fit.quality.summary()
