"""The optimistix solver against the answers recorded before the move onto optimistix.

`tests/data/solver_reference.json` was written by `tests/solver_cases.py` with the
previous, hand-written Levenberg–Marquardt (and scipy's `least_squares` for the
steady-state, table and P-F start fits). Each case is refitted here: every parameter must
agree within 1e-3 of its reported standard deviation, and the time-domain fits must take
the same number of evaluations (the iteration is the same one, only its parts moved into
optimistix's descent, search and termination).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from solver_cases import CASES, REFERENCE

RECORDED = json.loads(REFERENCE.read_text())

SIGMA_TOL = 1e-3
"""Largest |θ_new − θ_old| in reported standard deviations (issue 18's bound)."""

START_RTOL = 1e-9
"""The P-F start has no std; both solves end where their relative step is < 1e-12
(scipy) or the Gauss–Newton step is far below the start's own scatter: 1e-9 relative."""

QUICK = (
    "chirp_20s",
    "short_offsets",
    "steady_state_chirp_20s",
    "lab_table",
    "pf_start_online_paper",
)
SLOW = tuple(n for n in CASES if n not in QUICK)


def _check(name):
    old = RECORDED[name]
    new = CASES[name]()
    assert new["names"] == old["names"]
    values, ref = np.asarray(new["values"]), np.asarray(old["values"])
    if old["std"] is None:
        np.testing.assert_allclose(values, ref, rtol=START_RTOL, err_msg=name)
        return
    z = (values - ref) / np.asarray(old["std"])
    assert np.all(np.abs(z) <= SIGMA_TOL), (name, dict(zip(old["names"], z, strict=True)))
    if old["iterations"] is not None and name.startswith(("chirp", "stepped", "short")):
        assert new["iterations"] == old["iterations"], name


@pytest.mark.slow
@pytest.mark.parametrize("name", QUICK)
def test_same_answers_as_before(name):
    _check(name)


@pytest.mark.slow
@pytest.mark.parametrize("name", SLOW)
def test_same_answers_as_before_slow(name):
    _check(name)
