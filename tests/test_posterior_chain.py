"""Chain files of the posterior: refused when unreadable or of another target, resumed
exactly, written in blocks without changing the samples; and the table's digits.

The recording is the small synthetic sweep of `tests/test_posterior.py` (1 kHz, Q 2000,
3 s chirp at 50 kHz); the least-squares fit is done once and the chains are short
(12 walkers, tens of steps): what is tested is bookkeeping, not convergence.
"""

import dataclasses
import json
import math
from unittest import mock

import emcee
import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fitting.posterior.sampling as sampling
import gyrojax as gj
from fitting.parameters import ParameterSpace
from fitting.posterior.sampling import (
    ChainDiagnostics,
    format_at_spread,
    format_spread,
    open_backend,
    run_ensemble,
)
from fitting.posterior.surrogate import SurrogateCheck
from fitting.posterior.sweep import PosteriorResult, sweep_posterior
from fitting.result import FitResult
from fitting.sweep.fit import TimeDomainFitter, fit_sweep
from gyrojax.cli import main
from gyrojax.errors import RecordingError
from gyrojax.io import read_sweep, write_sweep
from gyrojax.synthetic import synthesize_sweep

CONFIG = gj.SweepConfig(
    gj.Chirp(998.0, 1002.0, 3.0, 1.0),
    sample_rate_hz=50_000.0,
    decimation=50,
    lpf_order=2,
    lpf_cutoff_hz=20.0,
    adc_bits=16,
)
DEVICE = gj.DriveMode(1000.0, 2000.0, 4.0e-6, 2e6)
WALKERS = 12


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A recording on disk (read back, so it has a file name), its fit and fitter."""
    model = gj.SweepModel(CONFIG)
    fitter = TimeDomainFitter(CONFIG, model)
    folder = tmp_path_factory.mktemp("rec")
    write_sweep(folder / "a", synthesize_sweep(DEVICE, CONFIG, 2.0, 7, model=model))
    rec = read_sweep(folder / "a.csv")
    return rec, fit_sweep(rec, fitter=fitter), fitter


def _posterior(setup, n_steps, **kw):
    rec, fit, fitter = kw.pop("recording", setup[0]), setup[1], setup[2]
    return sweep_posterior(
        rec, n_walkers=WALKERS, n_steps=n_steps, seed=3, fit=fit, fitter=fitter, **kw
    )


def _refused(excinfo, *names):
    msg = str(excinfo.value)
    assert "\n" not in msg and "--fresh" in msg, msg
    for name in names:
        assert str(name) in msg, (name, msg)
    return msg


# --- refused chain files ---------------------------------------------------------


@pytest.mark.slow
def test_a_file_that_is_not_hdf5_is_refused(setup, tmp_path):
    chain = tmp_path / "chain.h5"
    chain.write_text("step,walker,f_hz\n1,2,3\n")
    with pytest.raises(RecordingError) as e:
        _posterior(setup, 20, chain_path=chain)
    _refused(e, chain)
    assert "not an HDF5" in str(e.value)
    assert chain.read_text().startswith("step,walker")  # left alone


@pytest.mark.slow
def test_a_truncated_chain_file_is_refused(setup, tmp_path):
    chain = tmp_path / "chain.h5"
    _posterior(setup, 20, chain_path=chain)
    data = chain.read_bytes()
    chain.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError) as e:
        _posterior(setup, 40, chain_path=chain)
    _refused(e, chain)
    # --fresh starts over whatever the file held.
    post = _posterior(setup, 20, chain_path=chain, fresh=True)
    assert post.diagnostics.n_steps == 20


@pytest.mark.slow
def test_a_chain_of_another_recording_is_refused(setup, tmp_path):
    rec, fit, fitter = setup
    chain = tmp_path / "chain.h5"
    _posterior(setup, 20, chain_path=chain)
    # Another recording: the same sweep with other noise in one channel (the fit is
    # reused, so only the data differ), under another file name.
    rng = np.random.default_rng(0)
    other = dataclasses.replace(
        rec, d_i=rec.d_i + rng.normal(size=rec.d_i.shape), path=rec.path.with_name("b.csv")
    )
    with pytest.raises(RecordingError) as e:
        _posterior(setup, 40, chain_path=chain, recording=other)
    msg = _refused(e, chain, rec.path, other.path)
    assert "fingerprint" in msg
    # Another posterior setting (the walkers) is a chain of another shape: refused too.
    with pytest.raises(ValueError, match="--fresh"):
        sweep_posterior(rec, n_walkers=14, n_steps=40, fit=fit, fitter=fitter, chain_path=chain)
    # The file is untouched by the refusals.
    stored = emcee.backends.HDFBackend(str(chain), name="gyrojax", read_only=True)
    assert stored.iteration == 20


@pytest.mark.slow
def test_a_chain_without_fingerprint_is_refused(setup, tmp_path):
    chain = tmp_path / "old.h5"
    # What an older gyrojax wrote: emcee's layout, no fingerprint.
    backend = emcee.backends.HDFBackend(str(chain), name="gyrojax")
    backend.reset(WALKERS, 5)
    p0 = np.random.default_rng(1).normal(size=(WALKERS, 5))
    run_ensemble(lambda x: -0.5 * np.sum(x**2, axis=1), p0, 10, seed=0, backend=backend)
    with pytest.raises(RecordingError) as e:
        _posterior(setup, 40, chain_path=chain)
    assert "without a fingerprint" in _refused(e, chain)


@pytest.mark.slow
def test_cli_refuses_in_one_line_and_writes_nothing(setup, tmp_path, capsys):
    rec = setup[0]
    out, plot = tmp_path / "post.json", tmp_path / "corner.png"
    chain = tmp_path / "chain.h5"
    args = [str(rec.path), "--walkers", str(WALKERS), "--steps", "20", "--no-progress"]
    outputs = ["--json", str(out), "--plot", str(plot), "--chain", str(chain)]
    chain.write_bytes(b"\x00" * 100)
    assert main(["posterior", *args, *outputs]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(chain) in err and "--fresh" in err, err
    assert not out.exists() and not plot.exists()
    # A chain of another recording, through the command line.
    chain.unlink()
    assert main(["posterior", *args, "--chain", str(chain)]) == 7  # 20 steps: not converged
    capsys.readouterr()
    other = rec.path.with_name("other")
    write_sweep(other, dataclasses.replace(rec, d_q=rec.d_q + 1.0))
    args[0] = str(other) + ".csv"
    assert main(["posterior", *args, "--steps", "40", *outputs]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for name in (chain, rec.path, args[0], "--fresh"):
        assert str(name) in err, (name, err)
    assert not out.exists() and not plot.exists()
    # --fresh overwrites it.
    assert main(["posterior", *args, "--fresh", "--json", str(out), "--chain", str(chain)]) == 7
    assert json.loads(out.read_text())["diagnostics"]["n_steps"] == 20


# --- resume and block writing ----------------------------------------------------


@pytest.mark.slow
def test_resumed_and_blocked_chains_equal_one_run_in_memory(setup, tmp_path, monkeypatch):
    whole = _posterior(setup, 90)  # no chain file: in memory, one go
    monkeypatch.setattr(sampling, "BLOCK_STEPS", 7)  # many blocks, one cut mid-block
    chain = tmp_path / "chain.h5"
    first = _posterior(setup, 40, chain_path=chain)
    assert first.diagnostics.n_steps == 40
    resumed = _posterior(setup, 90, chain_path=chain)
    assert resumed.diagnostics.n_steps == 90
    np.testing.assert_array_equal(resumed.samples, whole.samples)
    assert resumed.diagnostics.acceptance == pytest.approx(whole.diagnostics.acceptance, 1e-12)
    stored = emcee.backends.HDFBackend(str(chain), name="gyrojax", read_only=True)
    assert stored.get_chain().shape == (90, WALKERS, 5)
    # The same file, read by h5py: emcee's layout plus the fingerprint.
    with h5py.File(chain, "r") as f:
        assert len(f["gyrojax"].attrs["gyrojax_fingerprint"]) == 64


def _toy():
    return jax.jit(jax.vmap(lambda th: -0.5 * jnp.sum(th**2))), np.random.default_rng(0).normal(
        size=(8, 2)
    )


def test_interrupted_run_resumes_from_its_last_block_exactly(tmp_path):
    log_prob, p0 = _toy()
    whole = run_ensemble(log_prob, p0, 60, seed=4).get_chain()
    calls = {"n": 0}

    def interrupted(x):
        # One call for the initial walkers, then two per step (the stretch move moves
        # the two halves of the ensemble in turn): Ctrl-C in the middle of step 24.
        calls["n"] += 1
        if calls["n"] > 1 + 2 * 23:
            raise KeyboardInterrupt
        return log_prob(x)

    path = tmp_path / "chain.h5"
    with pytest.raises(KeyboardInterrupt):
        run_ensemble(
            interrupted, p0, 60, seed=4, backend=open_backend(path, 8, 2, True), block_steps=10
        )
    backend = open_backend(path, 8, 2, fresh=False)
    # Blocks of 10 steps: 20 written as they came, the 3 of the unfinished block on the
    # interrupt; the half-done step 24 is not.
    assert backend.iteration == 23
    chain = run_ensemble(log_prob, p0, 60, seed=4, backend=backend, block_steps=10).get_chain()
    np.testing.assert_array_equal(chain, whole)


# --- digits ------------------------------------------------------------------------


def test_quantiles_print_with_the_digits_their_spread_needs():
    # The case: Q near 3436.88 with a std of 1.3e-8.
    mean, std = 3436.8812345678, 1.3e-8
    q05, q95 = mean - 1.645 * std, mean + 1.645 * std
    cells = [format_at_spread(v, std) for v in (q05, mean, q95)]
    assert len(set(cells)) == 3, cells
    assert cells[1] == "3436.881234568"
    assert format_spread(std) == "1.3e-08"
    assert format_at_spread(4.0123e-6, 5e-8) == "4.012e-06"
    assert format_at_spread(1999853.0, 500.0) == "1999850"
    assert format_at_spread(-5.04912, 0.018) == "-5.049"
    assert format_spread(0.018) == "0.018"
    assert format_at_spread(1.5, 0.0) == "1.5"  # no spread: 10 significant digits
    for mean, std in [(1.0, 3e-11), (999.9, 3e-11), (2e6, 2.2e-5), (2e-7, 1e-10)] + [
        (m, s) for m in (1.0, 999.9, 2e6) for s in (2.2e-5, 0.7, 40.0)
    ]:
        a, b = format_at_spread(mean - std, std), format_at_spread(mean + std, std)
        assert a != b and math.isclose(float(b) - float(a), 2 * std, rel_tol=0.1), (a, b)


def test_table_states_units_and_one_sigma():
    space = ParameterSpace.resonator().with_noise()
    summary = {
        n: {"mean": 1.0, "std": 1.0, "q05": -0.6, "q50": 1.0, "q95": 2.6}
        for n in space.reported_names
    }
    summary["Q"] = {"mean": 3436.88, "std": 1.3e-8, "q05": 3436.88 - 2.1e-8, "q50": 3436.88}
    summary["Q"]["q95"] = 3436.88 + 2.1e-8
    # The table reads the names, the summary and the truth only: the samples are none and the
    # chain's diagnostics, surrogate check and fit are stand-ins of their declared types.
    samples = np.empty((0, len(space.reported_names)))
    stand_ins = [mock.Mock(spec=t) for t in (ChainDiagnostics, SurrogateCheck, FitResult)]
    post = PosteriorResult(space, samples, summary, *stand_ins, "x.csv", 0.0)
    lines = post.table().splitlines()
    head = lines[0].split()
    assert head[:2] == ["parameter", "unit"] and "(1σ)" in lines[0] and "±" in lines[0]
    row = next(line.split() for line in lines if line.startswith("Q "))
    assert row[2:5] == ["3436.880000000", "±", "1.3e-08"]
    assert row[5] != row[6]  # q05, q95
    f_row = next(line.split() for line in lines if line.startswith("f_hz"))
    assert f_row[1] == "Hz"
