"""The optimistix solver against the answers recorded before the move onto optimistix.

`tests/data/solver_reference.json` was written by `tests/solver_cases.py` with the
previous, hand-written Levenberg–Marquardt (and scipy's `least_squares` for the
steady-state, table and P-F start fits). Each case is refitted and compared by
`solver_cases.assert_matches_reference`: here, or, for a fit another test already makes,
in that test (`ELSEWHERE`), so that no fit runs twice.
"""

from __future__ import annotations

import pathlib

import pytest
from solver_cases import CASES, assert_matches_reference

ELSEWHERE = {
    "chirp_20s": "test_fit.py",
    "stepped_6012_exact": "test_fit_robustness.py",
    "stepped_6012_floor": "test_fit_robustness.py",
    "chirp_4480_exact": "test_fit_robustness.py",
    "chirp_4480_floor": "test_fit_robustness.py",
    "closed_loop_pf_8s": "test_closed_loop_fit.py",
}
"""Cases compared by the test file that fits them anyway."""

HERE = tuple(n for n in CASES if n not in ELSEWHERE)


@pytest.mark.slow
@pytest.mark.parametrize("name", HERE)
def test_same_answers_as_before(name):
    assert_matches_reference(name, CASES[name]())


def test_every_case_is_compared_somewhere():
    """A case listed in `ELSEWHERE` is compared by name in that file."""
    tests = pathlib.Path(__file__).parent
    for name, file in ELSEWHERE.items():
        assert name in CASES
        text = (tests / file).read_text()
        assert "assert_matches_reference" in text and f'"{name}"' in text, (name, file)
