"""`gyrojax compare` end to end on a noise-free closed loop of the bundled sweep's gyro.

Without noise the online compensator's reading is a deterministic function of the drive
mode, so the closed-loop posterior predictive (the same simulator over posterior draws,
whose φe spread is ~3e-6°) must reproduce the observed φ0 to far better than 1e-4°, and
the P-F formula must predict it to within the loop interaction that the formula leaves
out (the 80 Hz reference leaking through the 4th-order drive LPFs: +0.005° per
`tests/test_loop.py`), bounded here by the issue's 0.01°.
"""

import json
from pathlib import Path

import jax
import pytest

from gyrojax.calibration import paper_params
from gyrojax.cli import main
from gyrojax.loop import LoopConfig, simulate_closed_loop
from gyrojax.telemetry import write_telemetry

DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.mark.slow
def test_compare_noise_free_loop(tmp_path, capsys):
    # Compensator on at 2 s with a 0.5 s time constant: settled to 1e-6 deg by 8 s.
    config = LoopConfig(duration_s=8.0, noise=False, decimation=2000)
    params = paper_params(
        config, design={"compensation_on_s": 2.0, "compensator_time_constant_s": 0.5}
    )
    tel = simulate_closed_loop(params, config, jax.random.PRNGKey(0))
    write_telemetry(tmp_path / "tel", tel, params, config, seed=0)
    out = tmp_path / "cmp.json"
    plot = tmp_path / "cmp.png"
    code = main(
        [
            "compare",
            "--sweep",
            str(DATA / "chirp_20s.csv"),
            "--telemetry",
            str(tmp_path / "tel.csv"),
            "--draws",
            "4",
            "--walkers",
            "16",
            "--json",
            str(out),
            "--plot",
            str(plot),
            "--no-progress",
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "predicted P-F bias" in text and "closed-loop predictive" in text
    r = json.loads(out.read_text())
    assert r["format"] == "gyrojax-compare/1"
    pp = r["posterior_predictive"]
    assert abs(pp["observed_minus_predicted_deg"]) < 1e-4
    assert abs(pp["formula_prediction_deg"] - pp["mean"]) < 0.01
    assert abs(r["corrected_difference_deg"]) < 0.01
    # The uncorrected method is off by the predicted bias, +0.024 deg for Table 1.
    assert abs(r["difference_deg"] - r["predicted_bias_deg"]["mean"]) < 0.01
    assert plot.stat().st_size > 10_000
    # On the shipped chirp the posterior's fast likelihood matches the carrier-rate chain
    # at its most extreme draws to far below the noise: residuals within 1 % of sigma and
    # the log-likelihood within 0.05 nats (round-off of the 4 M-step chain is ~0.01 nats).
    assert r["posterior"]["surrogate_max_residual_error_sigma"] < 0.01
    assert r["posterior"]["surrogate_max_loglik_error_nats"] < 0.05
