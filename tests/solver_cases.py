"""Fits whose answers were recorded before the least-squares solver moved onto optimistix.

`CASES` maps a name to a function that builds a recording and fits it as the tests and the
shipped data do: the bundled chirp and stepped sweeps, short chirps (plain, with offsets,
robust with a spike), the two high-order-LPF recordings of `test_fit_robustness` (exact
and floored whitener), the steady-state baseline, the lab table and the closed-loop P-F
start. `python tests/solver_cases.py NAME...` records them into
`tests/data/solver_reference.json`; `assert_matches_reference` compares a refit with it
(in `tests/test_solver_reference.py`, or in the test that already fits that case).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys

import numpy as np

REFERENCE = pathlib.Path(__file__).parent / "data" / "solver_reference.json"

SIGMA_TOL = 1e-3
"""Largest |θ_new − θ_old| in reported standard deviations (issue 18's bound)."""

START_RTOL = 1e-9
"""The P-F start has no std; both solves end where their relative step is < 1e-12
(scipy) or the Gauss–Newton step is far below the start's own scatter: 1e-9 relative."""


def assert_matches_reference(name: str, new: dict) -> None:
    """`new` (a `summary`) against the answer recorded for case `name`: every parameter
    within `SIGMA_TOL` of its reported std (`START_RTOL` relative where there is none),
    and the time-domain fits in the same number of evaluations (the iteration is the
    same one, only its parts moved into optimistix's descent, search and termination)."""
    old = json.loads(REFERENCE.read_text())[name]
    assert new["names"] == old["names"]
    values, ref = np.asarray(new["values"]), np.asarray(old["values"])
    if old["std"] is None:
        np.testing.assert_allclose(values, ref, rtol=START_RTOL, err_msg=name)
        return
    z = (values - ref) / np.asarray(old["std"])
    assert np.all(np.abs(z) <= SIGMA_TOL), (name, dict(zip(old["names"], z, strict=True)))
    if old["iterations"] is not None and name.startswith(("chirp", "stepped", "short")):
        assert new["iterations"] == old["iterations"], name


def summary(result) -> dict:
    return {
        "names": list(result.names),
        "values": [float(v) for v in result.values],
        "std": [float(result.std(n)) for n in result.names],
        "iterations": int(result.iterations),
    }


def _bundled(name, **kw):
    import fitting
    from gyrojax.datasets import bundled_path
    from gyrojax.io import read_sweep

    return summary(fitting.fit_sweep(read_sweep(bundled_path(name)), **kw))


def _short(seed, *, fit_offsets=False, spike=None, robust=False):
    import fitting
    from gyrojax import DriveMode, paper_chirp_config
    from gyrojax.synthetic import synthesize_sweep

    config = paper_chirp_config(duration_s=4.0, span_hz=2.0)
    rec = synthesize_sweep(DriveMode.paper(), config, 3.0, seed=seed)
    if spike is not None:
        d_q = np.array(rec.d_q, dtype=np.float64)
        d_q[spike] += 400.0
        rec = dataclasses.replace(rec, d_q=d_q)
    return summary(fitting.fit_sweep(rec, fit_offsets=fit_offsets, robust=robust))


def _robustness(kind, whitener):
    import equinox as eqx

    import fitting
    from fitting.whitening import FIT_FLOOR
    from gyrojax import Chirp, DriveMode, Stepped, SweepConfig
    from gyrojax.synthetic import synthesize_sweep

    if kind == "stepped":
        device = DriveMode(6012.5, 2e4, 7.3e-6, 1e10)
        config = SweepConfig(
            Stepped(6011.5, 6013.5, 0.25, 1.0),
            sample_rate_hz=250e3,
            decimation=250,
            lpf_order=4,
            lpf_cutoff_hz=10.0,
            adc_bits=20,
        )
        noise = 10.0
    else:
        device = DriveMode(4480.0, 1.2e4, 3.1e-6, 1e9)
        config = SweepConfig(
            Chirp(4479.0, 4480.8, 9.0),
            sample_rate_hz=200e3,
            decimation=200,
            lpf_order=3,
            lpf_cutoff_hz=15.0,
            demod_phase_deg=-4.0,
            adc_bits=16,
        )
        noise = 3.0
    rec = synthesize_sweep(device, config, noise, seed=0)
    fitter = fitting.TimeDomainFitter(config)
    floor = FIT_FLOOR if whitener == "floor" else 0.0
    fitter = eqx.tree_at(
        lambda f: f.whitener, fitter, fitting.RowNoiseWhitener.from_config(config, floor)
    )
    return summary(fitting.fit_sweep(rec, fitter=fitter, check=False))


def _steady_state():
    import fitting
    from gyrojax.datasets import DEFAULT_SWEEP, bundled_path
    from gyrojax.io import read_sweep

    rec = read_sweep(bundled_path(DEFAULT_SWEEP))
    return summary(fitting.fit_sweep(rec, model="steady-state", check=False))


def _lab_table(robust):
    from fitting.table.fit import fit_response_table
    from gyrojax.datasets import bundled_path
    from gyrojax.table_io import read_response_table

    table = read_response_table(bundled_path("lab_table_example.csv"))
    return summary(fit_response_table(table, robust=robust))


def _pf_start():
    from fitting.closed_loop.start import pf_start
    from gyrojax.datasets import bundled_path
    from gyrojax.telemetry import read_telemetry

    device, _ = pf_start(read_telemetry(bundled_path("online_paper.csv")))
    names = ["f_hz", "Q", "loop_delay_s", "gain"]
    values = [float(getattr(device, n)) for n in names]
    return {"names": names, "values": values, "std": None, "iterations": None}


def _closed_loop():
    import tempfile

    import jax

    from fitting.closed_loop.fit import fit_closed_loop
    from gyrojax.loop import simulate_closed_loop
    from gyrojax.scenario import build_scenario
    from gyrojax.telemetry import read_telemetry, write_telemetry

    sc = build_scenario("pf-sweep", duration_s=8.0)
    tel = simulate_closed_loop(sc.params, sc.config, jax.random.PRNGKey(3))
    with tempfile.TemporaryDirectory() as tmp:
        stem = pathlib.Path(tmp) / "pf"
        write_telemetry(stem, tel, sc.params, sc.config, seed=3, scenario=sc.name)
        rec = read_telemetry(f"{stem}.csv")
        return summary(fit_closed_loop(rec, noise_runs=8, covariance="simulated"))


CASES = {
    "chirp_20s": lambda: _bundled("chirp_20s.csv"),
    "stepped": lambda: _bundled("stepped.csv"),
    "short_seed11": lambda: _short(11),
    "short_offsets": lambda: _short(5, fit_offsets=True),
    "short_robust_spike": lambda: _short(7, spike=1234, robust=True),
    "stepped_6012_exact": lambda: _robustness("stepped", "exact"),
    "stepped_6012_floor": lambda: _robustness("stepped", "floor"),
    "chirp_4480_exact": lambda: _robustness("chirp", "exact"),
    "chirp_4480_floor": lambda: _robustness("chirp", "floor"),
    "steady_state_chirp_20s": _steady_state,
    "lab_table": lambda: _lab_table(False),
    "lab_table_robust": lambda: _lab_table(True),
    "pf_start_online_paper": _pf_start,
    "closed_loop_pf_8s": _closed_loop,
}


def main(names) -> None:
    import gyrojax  # noqa: F401  (float64)

    recorded = json.loads(REFERENCE.read_text()) if REFERENCE.exists() else {}
    for name in names or CASES:
        recorded[name] = CASES[name]()
        print(name, recorded[name], flush=True)
    REFERENCE.parent.mkdir(exist_ok=True)
    REFERENCE.write_text(json.dumps(recorded, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
