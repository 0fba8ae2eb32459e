"""Gradient refinement of a design's band (`fitting.plan.refine`) and the best-σ objective.

Oracles: the numpy stimulus arrays of `fitting.sweep.model.TimeDomainModel`,
`fitting.plan.design.predict` (an independent path: numpy arrays, no band tracing; its
batched form `JacobianBank.predict_many`),
central finite differences of it,
and the grid's own evaluations. The small chain of tests/test_plan.py.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fitting.plan.design import (
    FIT_NAMES,
    DeviceClass,
    JacobianBank,
    Targets,
    check_constraints,
    family_candidates,
    search,
)
from fitting.plan.refine import band_std, refine_band, stimulus_arrays
from fitting.plan.study import PlanStudy, run_plan
from fitting.sweep.model import TimeDomainModel
from gyrojax.params import DriveMode
from gyrojax.stimulus import Chirp, Multisine, Stepped
from gyrojax.sweep import SweepConfig

DEVICE = DriveMode(1000.0, 500.0, 20e-6, 1e7)
NOISE = 2.0
BASE = dict(sample_rate_hz=20_000.0, decimation=20, lpf_order=2, lpf_cutoff_hz=20.0, adc_bits=20)
DESIGNS = {
    "chirp": SweepConfig(Chirp(990.0, 1010.0, 1.5), **BASE),
    "multisine": SweepConfig(Multisine(997.0, 1003.0, 7, 1.5), **BASE),
    "stepped": SweepConfig(Stepped(994.0, 1006.0, 1.0, 0.12), **BASE),
}


@pytest.fixture(scope="module")
def bank():
    return JacobianBank()


@pytest.mark.parametrize("name", list(DESIGNS))
def test_traced_stimulus_is_the_models(name):
    cfg = DESIGNS[name]
    model = TimeDomainModel(cfg).sweep
    st = cfg.stimulus
    traced = stimulus_arrays(cfg, np.array([st.start_hz, st.stop_hz]))
    for got, want in zip(traced, (model.drive_code, model.ref_sin, model.ref_cos), strict=True):
        assert got.shape == want.shape
        # The same float64 operations in JAX and numpy: a few ulp of sin's argument.
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(DESIGNS))
def test_band_gradient_agrees_with_finite_differences(name, bank):
    cfg = DESIGNS[name]
    st = cfg.stimulus
    band = np.array([st.start_hz, st.stop_hz])
    std, jac = band_std(bank, cfg, DEVICE, NOISE, gradient=True)
    # `predict` of the design and of its 8 shifted bands (steps h in {0.02, 0.01} Hz on
    # either edge, plus and minus), in one `predict_many`: 3 batches, not 9 of one each.
    steps = [(h, j) for j in range(2) for h in (0.02, 0.01)]
    shifted = [(band + sign * h * np.eye(2)[j]) for h, j in steps for sign in (1, -1)]
    preds = bank.predict_many([(cfg, DEVICE), *((_banded(cfg, b), DEVICE) for b in shifted)], NOISE)
    pred = preds[0]
    # The same covariance by another route (QR of the normalised Jacobian vs of J itself):
    # measured 3e-13 relative.
    np.testing.assert_allclose(std, [pred.std(n) for n in FIT_NAMES], rtol=1e-9)
    fd = {}
    for k, (h, j) in enumerate(steps):
        plus, minus = preds[1 + 2 * k].stds(), preds[2 + 2 * k].stds()
        fd[h, j] = np.array([(plus[n] - minus[n]) / (2 * h) for n in FIT_NAMES])

    for j in range(2):
        # Central differences err by O(h^2): the difference between steps h and h/2 is
        # 3/4 of the error at h, so twice it bounds the error at h/2 (rounding: 1e-13 of
        # sigma over h = 0.01 Hz, far below).
        coarse, fine = fd[0.02, j], fd[0.01, j]
        bound = 2.0 * np.abs(coarse - fine) + 1e-9 * np.abs(fine)
        assert np.all(np.abs(jac[:, j] - fine) <= bound), (j, jac[:, j], fine, bound)
        # The test is not vacuous: the bound is far below the derivative itself.
        assert np.all(bound < 0.05 * np.abs(fine))


def _banded(cfg, band):
    st = dataclasses.replace(cfg.stimulus, start_hz=float(band[0]), stop_hz=float(band[1]))
    if isinstance(st, Stepped):  # the same levels: the step follows the band
        st = dataclasses.replace(st, step_hz=(band[1] - band[0]) / (cfg.stimulus.n_levels - 1))
        assert st.n_levels == cfg.stimulus.n_levels
    return dataclasses.replace(cfg, stimulus=st)


@pytest.mark.slow
def test_best_std_at_a_duration_and_its_refinement():
    devices = DeviceClass(
        1000.0, 500.0, 20e-6, 1e7, NOISE, spread_f_hz=0.5, spread_Q=0.05, spread_gain=0.05
    )
    target = 0.025
    study = PlanStudy(
        SweepConfig(Chirp(990.0, 1010.0, 1.0), **BASE),
        devices,
        Targets({"phase_delay_deg": target}),
        {"chirp": {"half_span_hz": [5.0, 10.0], "duration_s": [0.5, 2.0], "amplitude": 1.0}},
    ).at_duration(1.0)
    result = run_plan(study)
    grid = [e for e in result.evaluations if "band_hz" not in e.candidate.params]
    assert {e.candidate.duration_s for e in grid} == {1.0} and len(grid) == 2
    assert all(e.checked_class for e in grid)
    # The grid's best: the least worst-device sigma, from the evaluations themselves.
    grid_best = min(grid, key=lambda e: e.worst["phase_delay_deg"])
    refinement = result.refinement
    assert refinement is not None and refinement.history[0][1] == pytest.approx(
        grid_best.worst["phase_delay_deg"] / target, rel=1e-12
    )
    best = result.recommended
    assert best.candidate.duration_s == 1.0
    # Never worse than the grid's best; each accepted step lowers the worst ratio.
    assert best.worst["phase_delay_deg"] <= grid_best.worst["phase_delay_deg"]
    ratios = [r for _, r in refinement.history]
    assert all(b < a for a, b in zip(ratios, ratios[1:], strict=False))
    # The constraints hold at the refined band (the resonance inside it for every device).
    assert check_constraints(best.candidate, devices) == []
    lo, hi = devices.required_band()
    st = best.candidate.config.stimulus
    assert st.start_hz <= lo and st.stop_hz >= hi
    # Its worst sigma is what predict gives for the class (independent of the cache).
    preds = JacobianBank().predict_many(
        [(best.candidate.config, d) for _, d in devices.devices()], NOISE
    )
    worst = max(p.std("phase_delay_deg") for p in preds)
    assert best.worst["phase_delay_deg"] == pytest.approx(worst, rel=1e-9)


@pytest.mark.slow
def test_stepped_band_refinement_is_never_worse_than_the_grid(bank):
    """A stepped design's band refined at its level count and dwell: each accepted step
    lowers the class's worst ratio, the levels and dwell are kept, the constraints hold,
    and the refined σ is what `predict` gives for the class."""
    devices = DeviceClass(
        1000.0, 500.0, 20e-6, 1e7, NOISE, spread_f_hz=0.5, spread_Q=0.05, spread_gain=0.05
    )
    targets = Targets({"phase_delay_deg": 0.025})
    (cand,) = family_candidates(
        "stepped",
        {"half_span_hz": [6.0], "step_hz": [1.0], "dwell_s": [0.12], "amplitude": 1.0},
        DESIGNS["stepped"],
        1000.0,
        devices,
    )
    grid = search([cand], devices, Targets({}), bank=bank)[0]
    res = refine_band(grid, devices, targets, bank=bank)
    ratios = [r for _, r in res.history]
    assert ratios[0] == pytest.approx(grid.worst["phase_delay_deg"] / 0.025, rel=1e-12)
    assert len(ratios) >= 2, res.stopped  # it moved: the test is not vacuous
    assert all(b < a for a, b in zip(ratios, ratios[1:], strict=False))
    st = res.evaluation.candidate.config.stimulus
    assert isinstance(st, Stepped) and st.n_levels == cand.config.stimulus.n_levels
    assert st.dwell_s == cand.config.stimulus.dwell_s
    assert check_constraints(res.evaluation.candidate, devices) == []
    preds = JacobianBank().predict_many(
        [(res.evaluation.candidate.config, d) for _, d in devices.devices()], NOISE
    )
    worst = max(p.std("phase_delay_deg") for p in preds)
    assert res.evaluation.worst["phase_delay_deg"] == pytest.approx(worst, rel=1e-9)
    assert worst <= grid.worst["phase_delay_deg"]
