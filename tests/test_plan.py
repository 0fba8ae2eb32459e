"""The sweep planner (`fitting.plan.design`, docs/design.md §17) against fits of simulations.

Small, fast chain (f = 1 kHz, Q = 500, 20 kHz controller, 1 kHz rows) so that a fit takes
well under a second once compiled. The oracle is the fit itself: its reported covariance
(quick test), and the scatter of seeded fits (slow tests).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.stats

from fitting.plan.design import (
    FIT_NAMES,
    DeviceClass,
    JacobianBank,
    Targets,
    family_candidates,
    predict,
)
from fitting.plan.study import PlanStudy, run_plan
from fitting.sweep.fit import TimeDomainFitter, fit_sweep
from gyrojax.params import DriveMode
from gyrojax.stimulus import Chirp, Multisine, Stepped
from gyrojax.sweep import SweepConfig
from gyrojax.synthetic import synthesize_sweep

DEVICE = DriveMode(1000.0, 500.0, 20e-6, 1e7)
NOISE = 2.0
BASE = dict(sample_rate_hz=20_000.0, decimation=20, lpf_order=2, lpf_cutoff_hz=20.0, adc_bits=20)
DESIGNS = {
    "chirp": SweepConfig(Chirp(990.0, 1010.0, 1.5), **BASE),
    "stepped": SweepConfig(Stepped(994.0, 1006.0, 1.0, 0.12), **BASE),
    "multisine": SweepConfig(Multisine(997.0, 1003.0, 7, 1.5), **BASE),
}


@pytest.fixture(scope="module")
def bank():
    return JacobianBank()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["chirp", "multisine"])
def test_prediction_is_the_fits_reported_covariance(name, bank):
    cfg = DESIGNS[name]
    rec = synthesize_sweep(DEVICE, cfg, noise_lsb=NOISE, seed=3)
    fit = fit_sweep(rec)
    # At the fitted device the prediction is the fit's covariance up to sigma-hat / sigma,
    # except that the solver's Jacobian is that of its last accepted point, before the
    # final Gauss-Newton step of < 0.1 sigma (`fitting.solver.DEFAULT_ATOL`): a tenth of
    # the ~1e-3 change per sigma measured below, so 1e-3 bounds it (measured 1e-4).
    pred = predict(cfg, fit.device, NOISE, bank)
    s = fit.noise_lsb / pred.noise_lsb
    assert abs(s - 1.0) < 0.05  # sigma-hat from ~3000 innovations: 1.3 % rms
    idx = [fit.index(n) for n in FIT_NAMES]
    got = fit.covariance[np.ix_(idx, idx)] / s**2
    d = np.sqrt(np.diag(pred.covariance))
    np.testing.assert_allclose(got / np.outer(d, d), pred.covariance / np.outer(d, d), atol=1e-3)
    # At the truth the Jacobian differs by the ~1 sigma error of the fit: measured 1.2e-3
    # of the correlation scale on this seed; 1e-2 bounds it.
    at_truth = predict(cfg, DEVICE, NOISE, bank).covariance
    np.testing.assert_allclose(got / np.outer(d, d), at_truth / np.outer(d, d), atol=1e-2)


@pytest.mark.slow
def test_bank_swaps_the_stimulus_without_changing_the_answer(bank):
    """A design evaluated through another design's compiled chain (same shape) gives its
    own covariance: the fresh `predict` with a new bank is the oracle."""
    a = SweepConfig(Chirp(990.0, 1010.0, 1.5), **BASE)
    b = SweepConfig(Chirp(992.0, 1008.0, 1.5), **BASE)
    bank.predict_many([(a, DEVICE)], NOISE)
    shared = bank.predict_many([(b, DEVICE)], NOISE)[0]
    fresh = predict(b, DEVICE, NOISE, JacobianBank())
    np.testing.assert_allclose(shared.covariance, fresh.covariance, rtol=1e-9)


def test_constraints_are_named():
    devices = DeviceClass(1000.0, 500.0, 20e-6, 1e7, NOISE, spread_f_hz=5.0)
    narrow = family_candidates(
        "chirp", {"half_span_hz": [3.0], "duration_s": [1.0]}, DESIGNS["chirp"], 1000.0
    )
    from fitting.plan.design import check_constraints

    assert any("inside the band" in v for v in check_constraints(narrow[0], devices))
    loud = dataclasses.replace(devices, gain=1e12)
    wide = family_candidates(
        "chirp", {"half_span_hz": [12.0], "duration_s": [1.0]}, DESIGNS["chirp"], 1000.0
    )
    assert any("clips" in v for v in check_constraints(wide[0], loud))


def _scatter(cfg, pred, seeds):
    fitter = TimeDomainFitter(cfg)
    fits = [
        fit_sweep(synthesize_sweep(DEVICE, cfg, noise_lsb=NOISE, seed=s), fitter=fitter)
        for s in seeds
    ]
    vals = np.array([[f.value(n) for n in FIT_NAMES] for f in fits])
    own = np.array([[f.std(n) for n in FIT_NAMES] for f in fits])
    return vals, own


@pytest.mark.slow
@pytest.mark.parametrize("name", list(DESIGNS))
def test_fits_scatter_as_predicted(name, bank):
    cfg = DESIGNS[name]
    pred = predict(cfg, DEVICE, NOISE, bank)
    n = 20
    vals, own = _scatter(cfg, pred, range(100, 100 + n))
    truth = pred.values
    # Sample std about the truth of n Gaussian errors: n s^2 / sigma^2 ~ chi2(n); the
    # two-sided 99.8 % bounds (five parameters x three designs: a 3 % family-wise rate).
    lo, hi = (math.sqrt(scipy.stats.chi2.ppf(q, n) / n) for q in (0.001, 0.999))
    for j, name_ in enumerate(FIT_NAMES):
        ratio = math.sqrt(np.mean((vals[:, j] - truth[j]) ** 2)) / pred.std(name_)
        assert lo < ratio < hi, (name_, ratio, lo, hi)
        # The fits' own std: the prediction times sigma-hat / sigma (1.3 % rms) and a
        # Jacobian at the fitted point; 10 % is the tolerance.
        np.testing.assert_allclose(own[:, j], pred.std(name_), rtol=0.10)


@pytest.mark.slow
def test_recommended_design_meets_the_target_in_simulation():
    devices = DeviceClass(
        1000.0, 500.0, 20e-6, 1e7, NOISE, spread_f_hz=0.5, spread_Q=0.05, spread_gain=0.05
    )
    # The grid's nominal sigma(phi_e) runs 0.048 deg (0.5 s) to 0.019 deg (2 s) at 2 LSB:
    # 0.025 deg is met between 1 s and 2 s, so the duration refinement acts too. (With a 4 s
    # column too, longer than the shortest feasible design, the same design: measured.)
    target = 0.025  # deg
    study = PlanStudy(
        SweepConfig(Chirp(990.0, 1010.0, 1.0), **BASE),
        devices,
        Targets({"phase_delay_deg": target}),
        {
            "chirp": {
                "half_span_hz": [5.0, 10.0],
                "duration_s": [0.5, 1.0, 2.0],
                "amplitude": 1.0,
            }
        },
    )
    result = run_plan(study)
    best = result.recommended
    assert best is not None
    assert best.worst["phase_delay_deg"] <= target
    cfg = best.candidate.config
    fitter = TimeDomainFitter(cfg)
    class_devices = [d for _, d in devices.devices()]
    preds = JacobianBank().predict_many([(cfg, d) for d in class_devices], NOISE)
    j = FIT_NAMES.index("phase_delay_deg")
    for i, (dev, pred) in enumerate(zip(class_devices, preds, strict=True)):
        fit = fit_sweep(synthesize_sweep(dev, cfg, noise_lsb=NOISE, seed=200 + i), fitter=fitter)
        # Met at the predicted sigma: the reported std within 10 % of the prediction for
        # that device (the tolerance), so at most 1.1 x the target; the error
        # within 4 sigma (seven devices: a 4e-4 family-wise rate for Gaussian errors).
        p = pred.std("phase_delay_deg")
        assert fit.std("phase_delay_deg") == pytest.approx(p, rel=0.10)
        assert fit.std("phase_delay_deg") <= 1.10 * target
        assert abs(fit.value("phase_delay_deg") - pred.values[j]) < 4 * p


def test_plan_toml_reads_the_example_and_names_bad_keys(tmp_path):
    from pathlib import Path

    from gyrojax.errors import ConfigError

    example = Path(__file__).resolve().parents[1] / "data" / "plan_example.toml"
    study = PlanStudy.from_toml(example)
    assert study.objective == "least-duration" and study.refine is True
    assert study.targets.std == {"phase_delay_deg": 0.005}
    at = study.at_duration(4.0)
    assert {c.duration_s for c in at.candidates()} == {4.0}
    text = example.read_text().replace(
        'like = "chirp_20s.json"', f'like = "{example.parent / "chirp_20s.json"}"'
    )
    for old, new, fragment in [
        ('kind = "least-duration"', 'kind = "fastest"', "objective.kind"),
        ('kind = "least-duration"', 'kind = "best-std"', "objective.duration_s"),
        ("refine = true", "refine = 1", "objective.refine"),
        ("phase_delay_deg = 0.005", "phi = 0.005", "targets.phi"),
    ]:
        bad = tmp_path / "bad.toml"
        bad.write_text(text.replace(old, new))
        with pytest.raises(ConfigError, match=fragment.replace(".", r"\.")):
            PlanStudy.from_toml(bad)


def test_plan_cli_refuses_a_non_positive_duration(tmp_path, capsys):
    from gyrojax.cli import main

    code = main(["plan", "--quick", "--at-duration-s", "0", "--out", str(tmp_path / "p")])
    assert code == 2
    assert "--at-duration-s" in capsys.readouterr().err


SHARDED_SCRIPT = """
import json, sys
import jax
import numpy as np
import gyrojax  # x64
from fitting.plan.design import JacobianBank
from gyrojax.params import DriveMode
from gyrojax.stimulus import Chirp
from gyrojax.sweep import SweepConfig
base = dict(sample_rate_hz=20_000.0, decimation=20, lpf_order=2, lpf_cutoff_hz=20.0, adc_bits=20)
device = DriveMode(1000.0, 500.0, 20e-6, 1e7)
pairs = [(SweepConfig(Chirp(1000.0 - h, 1000.0 + h, 0.5), **base), device) for h in (4, 6, 8)]
sharded = JacobianBank(batch=2).predict_many(pairs, 2.0)
single = JacobianBank(batch=2, shard=False).predict_many(pairs, 2.0)
diff = max(float(np.max(np.abs(a.covariance / b.covariance - 1))) for a, b in zip(sharded, single))
ja = JacobianBank(batch=2).jacobians(pairs)
jb = JacobianBank(batch=2, shard=False).jacobians(pairs)
jdiff = max(float(np.max(np.abs(a - b)) / np.max(np.abs(b))) for a, b in zip(ja, jb))
print(json.dumps({"devices": jax.device_count(), "max_rel_diff": diff, "jac_diff": jdiff}))
"""


@pytest.mark.slow
def test_bank_sharded_over_host_devices_gives_the_same_covariances():
    """Three designs in batches of two over two forced host devices (the last padded):
    the same Jacobians as one device computes within the chain's round-off budget of 1e-9
    of max|J| (tests/test_sweep.py; XLA fuses and reassociates per partition: measured
    7.9e-12), so the same covariances to that times the Jacobian's conditioning
    (measured 1.2e-10 relative; bounded at 1e-8)."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    proc = subprocess.run(
        [sys.executable, "-c", SHARDED_SCRIPT],
        capture_output=True,
        text=True,
        env=env,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["devices"] == 2
    assert got["jac_diff"] < 1e-9
    assert got["max_rel_diff"] < 1e-8
