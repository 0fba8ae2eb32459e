r"""How many modes a lab table holds: the residual's peak test, confirmed by an F test.

`choose_modes(table, fit, fit_more, modes=..., robust=...)` adds modes to a one-mode
`ResponseFit` one at a time by `MODES_CRITERION` (or up to `modes`), `fit_more(previous,
candidate)` fitting one more; `fitting.table.fit.fit_response_table` calls it.

Public names: `choose_modes`, `MAX_MODES`, `MODES_ALPHA`, `MODES_GRID`, `MODES_EXPLAINED`,
`MODES_LEFT_SD`, `MODES_CRITERION`.

docs/design.md §5 ("Lab tables: several modes").
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import scipy.stats

from gyrojax.errors import FitNotConverged, NotIdentified, RecordingError, ResonanceNotInSweep
from gyrojax.table_io import ResponseTable

from .result import HUBER_C, ResponseFit
from .start import mode_candidate

__all__ = [
    "MAX_MODES",
    "MODES_ALPHA",
    "MODES_CRITERION",
    "MODES_EXPLAINED",
    "MODES_GRID",
    "MODES_LEFT_SD",
    "choose_modes",
]

MAX_MODES = 4
"""The most modes `fit_response_table` chooses by itself (`modes=N` fits any number)."""
MODES_ALPHA = 1e-3
"""The false-alarm probability of the modes test over its whole grid of trials."""
MODES_GRID = (400, 40)
"""Trial frequencies × linewidths of the residual's peak test (`mode_candidate`)."""
MODES_EXPLAINED = 0.9
"""A further mode must leave a residual at the noise reference (repeats or second
differences, `fitting.table.quality.point_noise`) within `MODES_LEFT_SD` of its spread,
or remove at least this fraction of the residual's excess over it: a misfit of the peak's
shape (a nonlinear or drifting resonance) that a second resonance only partly mimics is
not taken for one."""
MODES_LEFT_SD = 3.0
MODES_CRITERION = (
    "the residual's peak test (the best resonator in the residual, chi2 with 2 dof against "
    "the noise, Bonferroni over its grid at 1e-3), confirmed by an F test of the fit with "
    "the mode, which must leave a residual at the noise or remove 90 % of its excess"
)


def choose_modes(
    table: ResponseTable, result: ResponseFit, fit_more, *, modes: int | None, robust: bool
) -> ResponseFit:
    """The fit with as many modes as `table` holds (`modes=None`, by `MODES_CRITERION`, at
    most `MAX_MODES`; one for a robust fit) or `modes`, from the one-mode `result`;
    `fit_more(previous, candidate)` is the fit with one mode more than `previous`.
    Raises `NotIdentified` (naming its frequency) for a mode found but not identified."""
    # A robust fit's down-weighted residual is not the white noise the peak test assumes
    # (a spike left a 12σ "mode" in a one-mode test table): it chooses no modes itself.
    want = (1 if robust else MAX_MODES) if modes is None else modes
    while result.n_modes < want:
        test = _another_mode(table, result)
        if modes is None and not test["found"]:
            break
        cand = test["candidate"]
        try:
            more = fit_more(result, cand)
        except (NotIdentified, FitNotConverged, ResonanceNotInSweep, RecordingError) as e:
            n = result.n_modes
            raise NotIdentified(
                f"{table.name}: the residual of the {n}-mode fit holds another resonance "
                f"near {cand.f_hz:.6g} Hz (Q ~ {cand.Q:.3g}, "
                f"{math.sqrt(test['statistic']):.3g}σ), but a {n + 1}-mode fit does not "
                f"identify it: {str(e).split(': ', 1)[-1]}"
                + (f"; modes={n} (CLI --modes {n}) fits {n} anyway" if modes is None else "")
            ) from e
        if modes is None:
            verdict = _accept_mode(result, more, test)
            if not verdict["accepted"] and verdict["f_passed"] and more.n_modes < want:
                # Several modes: one more may explain only part; two more a white residual.
                ahead = _look_ahead(table, fit_more, more)
                if ahead is not None:
                    more, verdict = ahead
            if not verdict["accepted"]:
                result = replace(
                    result,
                    notes=(*result.notes, verdict["note"]),
                    quality=replace(result.quality, modes_test=verdict["record"]),
                )
                break
            more = replace(more, quality=replace(more.quality, modes_test=verdict["record"]))
        result = more
    if modes is not None:
        test = _another_mode(table, result)
        if test["found"]:
            c = test["candidate"]
            result = replace(
                result,
                notes=(
                    *result.notes,
                    f"the residual of this {result.n_modes}-mode fit holds another resonance "
                    f"near {c.f_hz:.6g} Hz (Q ~ {c.Q:.3g}; the residual's peak test "
                    f"{test['statistic']:.3g} > {test['threshold']:.3g}): modes=None (CLI "
                    f"--modes auto) decides whether to fit it",
                ),
            )
    if modes is None and result.n_modes > 1:
        result = replace(
            result,
            notes=(
                *result.notes,
                f"{result.n_modes} modes are fitted: the residual of the "
                f"{result.n_modes - 1}-mode fit held another resonance "
                f"(chosen by {MODES_CRITERION}); modes=1 (CLI --modes 1) fits one",
            ),
        )
    return result


def _look_ahead(table, fit_more, more: ResponseFit):
    """`(fit, verdict)` with one mode more than `more` (two more than the fit before it)
    when that mode is found by the peak test and leaves a residual at the noise
    (`_accept_mode`'s `white`), else None."""
    test = _another_mode(table, more)
    if not test["found"]:
        return None
    try:
        two = fit_more(more, test["candidate"])
    except (NotIdentified, FitNotConverged, ResonanceNotInSweep, RecordingError, OverflowError):
        return None
    verdict = _accept_mode(more, two, test)
    if not (verdict["f_passed"] and verdict["white"]):
        return None
    return two, verdict


def _another_mode(table: ResponseTable, result: ResponseFit) -> dict:
    r"""The residual's peak test: the resonator closest to the residual (`mode_candidate`)
    and its $T = \Delta\mathrm{RSS}/\sigma^2$ ($\chi^2_2$ for one trial under white noise,
    σ the fit's noise) against $2\ln(M/\alpha)$, α = `MODES_ALPHA` over the M trials of
    the grid (Bonferroni)."""
    order = np.argsort(table.freq_hz, kind="stable")
    f = np.asarray(table.freq_hz, dtype=np.float64)[order]
    res = np.asarray(result.residual)[order]
    keep = ~np.isin(np.asarray(table.rows)[order], np.asarray(result.outlier_rows, int))
    sigma = float(result.noise)
    if result.loss != "linear" and sigma > 0:
        # A robust fit's residual enters as its loss sees it: each component clipped at the
        # Huber threshold, so a spike it down-weights cannot pose as a resonance.
        c = HUBER_C * sigma
        res = np.clip(res.real, -c, c) + 1j * np.clip(res.imag, -c, c)
    cand = mode_candidate(f[keep], res[keep], n_freq=MODES_GRID[0], n_q=MODES_GRID[1])
    if cand is None or not sigma > 0:
        return {"found": False, "candidate": cand, "statistic": 0.0, "threshold": math.inf}
    stat = cand.delta_rss / sigma**2
    threshold = 2.0 * math.log(MODES_GRID[0] * MODES_GRID[1] / MODES_ALPHA)
    return {"found": stat > threshold, "candidate": cand, "statistic": stat, "threshold": threshold}


def _accept_mode(fewer: ResponseFit, more: ResponseFit, test: dict) -> dict:
    r"""Whether the fit with one mode more is the table's description (`MODES_CRITERION`):
    an F test of the residual sums, $F = (\Delta\mathrm{RSS}/4)/(\mathrm{RSS}'/\nu')$
    against the same Bonferroni level as the peak test, and the new mode explaining at
    least `MODES_EXPLAINED` of the residual's excess over the noise reference (a smooth
    misfit that a resonance only partly mimics is no mode)."""
    q0, q1 = fewer.quality, more.quality
    dof0, dof1 = fewer.diagnostics["dof"], more.diagnostics["dof"]
    rss0, rss1 = q0.sigma_residual**2 * dof0, q1.sigma_residual**2 * dof1
    f_stat = ((rss0 - rss1) / 4.0) / (rss1 / dof1) if rss1 > 0 else math.inf
    f_limit = float(scipy.stats.f.isf(MODES_ALPHA / (MODES_GRID[0] * MODES_GRID[1]), 4, dof1))
    # What is left above the noise reference, against its own spread (chi2 and the
    # reference's uncertainty): white noise leaves 0 ± sd.
    ref, ref_dof = q1.sigma_reference, q1.reference_dof
    if math.isfinite(ref) and ref > 0 and ref_dof > 0:
        left = rss1 - dof1 * ref**2
        sd = ref**2 * math.sqrt(2.0 * dof1 + 2.0 * dof1**2 / ref_dof)
        excess = rss0 - dof0 * ref**2
        explained = (rss0 - rss1) / excess if excess > 0 else 1.0
        white = left <= MODES_LEFT_SD * sd
    else:
        explained, white = 1.0, True
    accepted = f_stat > f_limit and (white or explained >= MODES_EXPLAINED)
    cand = test["candidate"]
    k = more.n_modes
    record = {
        "criterion": MODES_CRITERION,
        "candidate_f_hz": cand.f_hz,
        "candidate_Q": cand.Q,
        "peak_statistic": test["statistic"],
        "peak_threshold": test["threshold"],
        "f_statistic": f_stat,
        "f_limit": f_limit,
        "explained_fraction": explained,
        "explained_limit": MODES_EXPLAINED,
        "accepted": bool(accepted),
    }
    note = (
        f"the residual has structure near {cand.f_hz:.6g} Hz that one more resonance "
        + (
            f"would describe only in part ({100 * explained:.0f} % of the residual's excess "
            f"over the noise)"
            if f_stat > f_limit
            else f"does not describe (F = {f_stat:.3g} ≤ {f_limit:.3g})"
        )
        + f": no further mode is fitted (a peak whose shape is not a resonator's: a "
        f"nonlinear or drifting resonance?), the misfit widens the std; modes={k} "
        f"(CLI --modes {k}) fits {k} modes anyway"
    )
    return {
        "accepted": bool(accepted),
        "f_passed": bool(f_stat > f_limit),
        "white": bool(white),
        "record": record,
        "note": note,
    }
