"""`fitting.interfaces`: every fit's quality is an `AbstractQuality`, and a failure's data
are the exception's declared fields (`NotIdentified`), never attributes set on it."""

from __future__ import annotations

import math

import pytest

from fitting.closed_loop.fit import ClosedLoopQuality
from fitting.interfaces import AbstractQuality, AbstractResult
from fitting.quality import FitQuality
from fitting.result import FitResult
from fitting.table.fit import fit_response_table
from fitting.table.quality import TableQuality
from fitting.table.result import ResponseFit
from gyrojax.datasets import bundled_path
from gyrojax.errors import NotIdentified
from gyrojax.table_io import read_response_table


def test_every_quality_and_result_implements_the_interface():
    for cls in (FitQuality, ClosedLoopQuality, TableQuality):
        assert issubclass(cls, AbstractQuality) and not cls.__abstractmethods__
    for cls in (FitResult, ResponseFit):
        assert issubclass(cls, AbstractResult) and not cls.__abstractmethods__


def test_closed_loop_quality_answers_the_summary_questions():
    q = ClosedLoopQuality(
        channels=("d_i",),
        noise=(1.0,),
        noise_ratio=(1.0,),
        bandwidth_rows=3,
        correlation_inflation=(2.0,),
        hac_ratio=(1.0,),
        level_chi2=30.0,
        level_dof=4,
        level_p=1e-6,
        std_inflation=2.5,
        noise_runs=8,
    )
    assert q.widened and q.flags == ("settled-level-mismatch",)
    assert q.chi2_dof == 7.5 and "settled levels" in q.widening_reason


@pytest.fixture(scope="module")
def lab_table():
    return read_response_table(bundled_path("lab_table_example.csv"))


def test_a_table_fit_that_cannot_identify_the_delay_says_so_in_fields(lab_table):
    with pytest.raises(NotIdentified) as info:
        fit_response_table(lab_table, fit_delay=True)
    e = info.value
    assert e.parameters == ("delay_slope_s",) and e.reason == "std"
    assert e.std > 90.0 / (360.0 * 3436.0)  # beyond the refusal limit a quarter turn
    assert e.relative_std == pytest.approx(e.std / abs(e.value), rel=1e-12)
    assert set(vars(e)) == {"parameters", "relative_std", "value", "std", "reason"}
    # The automatic choice holds the delay and quotes the refused fit's numbers.
    held = fit_response_table(lab_table)
    (note,) = [n for n in held.notes if "delay slope is not identified" in n]
    assert f"tau = {e.value:.3g} ± {e.std:.3g} s" in note
    assert isinstance(held.quality, TableQuality)
    q = held.quality
    assert q.widened == bool(q.flags) and math.isfinite(q.chi2_dof)
    assert held.to_json()["quality"]["flags"] == list(q.flags)
