"""The plan's answer used as a test engineer would: its amplitude, and its sidecar simulated.

Oracles: the closed form $\\sigma \\propto 1/a$ and the resonance peak $a g Q/\\omega^2$ of
the worst device (amplitude, `fitting.plan.design.amplitude_limit`); the simulator's own
clipping count; and a fit of the recording `gyrojax simulate sweep --like recommended.json`
writes, against the device the plan assumed and the σ it predicted. The small chain of
tests/test_plan.py.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings

import numpy as np
import pytest

from fitting.plan.design import (
    FIT_NAMES,
    DeviceClass,
    JacobianBank,
    Targets,
    amplitude_limit,
    check_constraints,
    family_candidates,
    predict,
)
from fitting.plan.study import PlanStudy, run_plan
from fitting.sweep.fit import fit_sweep
from gyrojax.cli import main
from gyrojax.errors import AdcClipping
from gyrojax.io import read_sweep
from gyrojax.params import DriveMode, phase_delay_deg
from gyrojax.stimulus import Chirp
from gyrojax.sweep import SweepConfig
from gyrojax.synthetic import synthesize_sweep

DEVICE = DriveMode(1000.0, 500.0, 20e-6, 1e7)
NOISE = 2.0
BASE = dict(sample_rate_hz=20_000.0, decimation=20, lpf_order=2, lpf_cutoff_hz=20.0, adc_bits=20)
CLASS = DeviceClass(
    1000.0, 500.0, 20e-6, 1e7, NOISE, spread_f_hz=0.5, spread_Q=0.05, spread_gain=0.05
)


@pytest.fixture(scope="module")
def bank():
    return JacobianBank()


@pytest.mark.slow
def test_sigma_scales_as_one_over_amplitude(bank):
    """The chain is linear in the drive, so $J \\propto a$ and every σ $\\propto 1/a$. The
    two predictions differ only by the chain's round-off (1e-9 of max|D|, docs/design.md
    §11) through the Jacobian's conditioning: 1e-6 bounds it."""
    cfg = SweepConfig(Chirp(990.0, 1010.0, 0.5, amplitude=1.0), **BASE)
    loud = dataclasses.replace(cfg, stimulus=dataclasses.replace(cfg.stimulus, amplitude=3.7))
    quiet, strong = predict(cfg, DEVICE, NOISE, bank), predict(loud, DEVICE, NOISE, bank)
    for n in FIT_NAMES:
        assert quiet.std(n) / strong.std(n) == pytest.approx(3.7, rel=1e-6), n


@pytest.mark.slow
def test_chosen_amplitude_is_the_largest_without_clipping():
    (cand,) = family_candidates(
        "chirp",
        {"half_span_hz": [5.0], "duration_s": [0.5]},
        SweepConfig(Chirp(990.0, 1010.0, 0.5), **BASE),
        1000.0,
        CLASS,
    )
    a = cand.config.stimulus.amplitude
    assert cand.params["amplitude"] == a
    # Closed form: the worst device has the lowest f, the highest Q and gain; its
    # steady-state peak reading a g Q / omega^2 plus 4 sigma of noise meets 2^19 LSB.
    f_lo, q_hi, g_hi = 999.5, 500.0 * 1.05, 1e7 * 1.05
    per_unit = g_hi * q_hi / (2.0 * math.pi * f_lo) ** 2
    a_exact = (2.0**19 - 4.0 * NOISE) / per_unit
    # Rounded down to 4 significant digits: within 1e-3 below the exact limit.
    assert a <= a_exact < a * (1.0 + 1e-3)
    assert check_constraints(cand, CLASS) == []
    louder = dataclasses.replace(
        cand,
        config=dataclasses.replace(
            cand.config, stimulus=dataclasses.replace(cand.config.stimulus, amplitude=a * 1.001)
        ),
    )
    assert any("clips" in v for v in check_constraints(louder, CLASS))
    limit = amplitude_limit(cand.config, CLASS)
    assert limit.amplitude == a and "no ADC clipping" in limit.constraint
    assert limit.worst_device.f_hz == pytest.approx(f_lo, rel=1e-15)
    # The simulator agrees: the worst device driven at this amplitude clips no sample.
    worst = DriveMode(f_lo, q_hi, 20e-6, g_hi)
    with warnings.catch_warnings():
        warnings.simplefilter("error", AdcClipping)
        synthesize_sweep(worst, cand.config, noise_lsb=NOISE, seed=1)


def test_a_dac_limit_caps_the_amplitude():
    cfg = SweepConfig(Chirp(990.0, 1010.0, 0.5), **BASE)
    limit = amplitude_limit(cfg, CLASS, max_amplitude=50.0)
    assert limit.amplitude == 50.0 and "DAC" in limit.constraint


@pytest.fixture(scope="module")
def plan_dir(tmp_path_factory):
    """A plan of the small chain's class: chirps of 0.5 s and 1 s, amplitude chosen."""
    out = tmp_path_factory.mktemp("plan") / "p"
    study = PlanStudy(
        SweepConfig(Chirp(990.0, 1010.0, 1.0), **BASE),
        CLASS,
        Targets({"phase_delay_deg": 1e-4}),
        {"chirp": {"half_span_hz": [5.0], "duration_s": [0.5, 1.0]}},
        refine=False,
    )
    run_plan(study, out)
    return out


@pytest.mark.slow
def test_plan_names_the_amplitude_constraint(plan_dir):
    doc = json.loads((plan_dir / "plan.json").read_text())
    rec = doc["recommended"]
    a = rec["sidecar"]["stimulus"]["amplitude"]
    assert rec["amplitude"]["amplitude"] == a > 1.0
    assert "no ADC clipping at the resonance peak" in rec["amplitude"]["active_constraint"]
    text = (plan_dir / "plan.md").read_text()
    assert f"Active constraint: amplitude {a:g}" in text
    assert "gyrojax simulate sweep --like recommended.json" in text


@pytest.mark.slow
def test_recommended_sidecar_simulates_the_assumed_device(plan_dir, tmp_path, capsys):
    doc = json.loads((plan_dir / "plan.json").read_text())
    side = json.loads((plan_dir / "recommended.json").read_text())
    assert side == doc["recommended"]["sidecar"] and "truth" not in side
    assert side["assumed"] == doc["assumed"]
    stem = tmp_path / "sim"
    code = main(
        ["simulate", "sweep", "--like", str(plan_dir / "recommended.json"), "--out", str(stem)]
    )
    out = capsys.readouterr().out
    assert code == 0 and "the plan's 'assumed' device" in out, out
    rec = read_sweep(stem.with_suffix(".csv"))
    assumed = doc["assumed"]
    assert {k: rec.truth[k] for k in assumed} == assumed
    assert rec.config.stimulus.to_json() == side["stimulus"]
    fit = fit_sweep(rec)
    fs = rec.config.sample_rate_hz
    want = {
        "f_hz": assumed["f_hz"],
        "Q": assumed["Q"],
        "phase_delay_deg": phase_delay_deg(assumed["f_hz"], assumed["loop_delay_s"], fs),
    }
    for name, value in want.items():
        # One Gaussian error: within 4 of its sigma (three parameters: a 2e-4 rate).
        assert abs(fit.value(name) - value) < 4.0 * fit.std(name), name
    # One run, so the check on sigma is deterministic in the covariance: the fit reports
    # the prediction at its own point times sigma-hat / sigma. sigma-hat comes from ~2 x 500
    # innovations (rel. rms 1/sqrt(2 x 1000) = 2.2 %) and the Jacobian moves by ~1e-2 over
    # the fit's ~1 sigma error (tests/test_plan.py): 10 % is 4.5 rms of the first.
    predicted = doc["recommended"]["predicted_std"]
    for name in FIT_NAMES:
        assert fit.std(name) == pytest.approx(predicted[name], rel=0.10), name


@pytest.mark.slow
def test_like_device_options_replace_the_assumed_values(plan_dir, tmp_path, capsys):
    stem = tmp_path / "moved"
    argv = ["simulate", "sweep", "--like", str(plan_dir / "recommended.json")]
    code = main([*argv, "--f-hz", "1000.3", "--no-noise", "--out", str(stem)])
    out = capsys.readouterr().out
    assert code == 0 and "f_hz from --f-hz" in out and "Q from assumed" in out, out
    rec = read_sweep(stem.with_suffix(".csv"))
    assert rec.truth["f_hz"] == 1000.3 and rec.truth["Q"] == CLASS.Q
    # The sweep itself still comes from the sidecar.
    code = main([*argv, "--kind", "stepped", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert code == 2 and "--kind cannot be combined" in err
    assert not list(tmp_path.glob("x.*"))
    np.testing.assert_equal(rec.config.n_rows, 500)


@pytest.mark.slow
def test_a_bad_assumed_block_is_named(plan_dir, tmp_path, capsys):
    side = json.loads((plan_dir / "recommended.json").read_text())
    side["assumed"]["Q"] = -1.0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(side))
    code = main(["simulate", "sweep", "--like", str(bad), "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert code == 2 and "bad.json" in err and "assumed.Q" in err, err
    assert not list(tmp_path.glob("x.*"))
