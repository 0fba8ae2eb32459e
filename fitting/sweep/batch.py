"""The sweep fit pipeline, for one recording or many of one configuration.

`fit_many` runs every stage of a time-domain fit (`fitting.sweep.fit`, module
docstring) over a list of recordings: the starts on the CPU (`estimate_start`,
`fit_envelope`), then each solve stage (the first solve, the delay-branch refits, the
robust refits) as one jitted, `vmap`ped solve over the recordings it concerns, sharing
the fitter's model and whitener; a stage of one recording is the plain jitted solve.
`fit_sweep` is its one-recording case, `gyrojax fit --summary` its many-recording one.
docs/design.md §11 ("One pipeline").
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from gyrojax.errors import GyrojaxError
from gyrojax.io import SweepRecording
from gyrojax.params import DriveMode

from ..result import FitResult
from ..solver import SolveOutput, solve
from .envelope import fit_envelope
from .fit import (
    MODELS,
    ROBUST_PASSES,
    TimeDomainFitter,
    TimeDomainProblem,
    _despiked,
    _find_spikes,
    _with_spikes,
    check_recording_values,
    check_result,
    delay_branch_shift,
    solve_time_domain,
    stated_noise_lsb,
)
from .model import recording_rows
from .steady_state import estimate_start, fit_steady_state

__all__ = ["fit_many"]


def _shared(problem: TimeDomainProblem):
    """The parts every problem of one fitter shares (not stacked in a batch)."""
    return problem.model, problem.whitener


def _is_none(x) -> bool:
    return x is None


@eqx.filter_jit
def _solve_stacked(shared, stacked, max_steps: int):
    def one(p):
        return solve(eqx.tree_at(_shared, p, shared, is_leaf=_is_none), max_steps=max_steps)

    return jax.vmap(one)(stacked)


def solve_all(problems: Sequence[TimeDomainProblem], max_steps: int) -> list[SolveOutput]:
    """Solve problems of one fitter, on the host, in order: those of one kind and parameter
    space together in one `vmap`ped solve, a lone one by `solve_time_domain`."""
    outs: list = [None] * len(problems)
    groups: dict = {}
    for i, p in enumerate(problems):
        groups.setdefault((type(p), p.space), []).append(i)
    for idx in groups.values():
        if len(idx) == 1:
            outs[idx[0]] = jax.device_get(solve_time_domain(problems[idx[0]], max_steps))
            continue
        bare = [eqx.tree_at(_shared, problems[i], (None, None)) for i in idx]
        stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *bare)
        batch = jax.device_get(_solve_stacked(_shared(problems[idx[0]]), stacked, max_steps))
        for j, i in enumerate(idx):
            outs[i] = jax.tree_util.tree_map(lambda x, j=j: np.asarray(x)[j], batch)
    return outs


@dataclasses.dataclass
class _Fit:
    """One recording's way through the pipeline."""

    recording: SweepRecording
    data: np.ndarray
    coarse: DriveMode
    problem: TimeDomainProblem
    spikes: tuple
    out: SolveOutput | None = None
    notes: tuple = ()
    error: GyrojaxError | None = None


def _start(rec, fitter, fit_offsets, robust) -> _Fit:
    """Checks, start, envelope refinement and first problem of one recording."""
    check_recording_values(rec)
    start_from = _despiked(rec) if robust else rec
    coarse = fit_envelope(start_from, estimate_start(start_from)).device
    data = recording_rows(rec)
    problem = fitter.problem(data, coarse, rec.freq_hz, fit_offsets)
    spikes = ((), np.zeros((data.size, 0)), False)
    if robust:  # gross spikes would drag the first solve: profile those seen at the start
        spikes = _find_spikes(problem, problem.theta0)
        problem = _with_spikes(problem, spikes[1])
    return _Fit(rec, data, coarse, problem, spikes)


def _refit(fitter, fit, device, offsets, fit_offsets, spikes) -> TimeDomainProblem:
    base = fitter.problem(
        fit.data, device, fit.recording.freq_hz, fit_offsets, offsets if fit_offsets else None
    )
    return _with_spikes(base, spikes[1])


def _branch_stage(fitter, fits, fit_offsets, max_steps) -> None:
    """Refit from the delay moved onto the reported branch where the solve ended off it."""
    ts = fitter.config.sample_period_s
    moved, alts = [], []
    for fit in fits:
        device, offsets = fit.problem.device(fit.out.theta)
        shift = delay_branch_shift(device, ts)
        if bool(fit.out.successful) and shift != 0:
            f = float(device.f_hz)
            dev = DriveMode(f, device.Q, float(device.loop_delay_s) + shift / f, device.gain)
            moved.append((fit, shift))
            alts.append(_refit(fitter, fit, dev, offsets, fit_offsets, fit.spikes))
    for (fit, shift), problem, alt in zip(moved, alts, solve_all(alts, max_steps), strict=True):
        loss = float(np.sum(np.asarray(fit.out.residual) ** 2))
        alt_loss = float(np.sum(np.asarray(alt.residual) ** 2))
        if bool(alt.successful) and alt_loss <= loss:
            fit.out, fit.problem = alt, problem
            fit.notes = (f"delay moved by {shift:+d}/f onto the branch [-Ts/2, 1/f - Ts/2)",)


def _robust_stage(fitter, fits, fit_offsets, max_steps) -> None:
    """Re-seek the spikes in the unprojected residual at the solution and refit until the
    set no longer changes (a start's misfit can hide spikes or mimic one)."""
    pending = list(fits)
    for _ in range(ROBUST_PASSES):
        again = []
        for fit in pending:
            theta = fit.out.theta if np.all(np.isfinite(fit.out.theta)) else fit.problem.theta0
            found = _find_spikes(fit.problem, theta)
            same = {o[:2] for o in found[0]} == {o[:2] for o in fit.spikes[0]}
            if same and np.all(np.isfinite(fit.out.theta)):
                continue
            fit.spikes = found
            device, offsets = fit.problem.device(theta)
            fit.problem = _refit(fitter, fit, device, offsets, fit_offsets, found)
            again.append(fit)
        if not again:
            return
        for fit, out in zip(again, solve_all([f.problem for f in again], max_steps), strict=True):
            fit.out = out
        pending = again


def fit_many(
    recordings: Sequence[SweepRecording],
    *,
    model: str = "time-domain",
    fitter: TimeDomainFitter | None = None,
    fit_offsets: bool = False,
    max_steps: int = 64,
    check: bool = True,
    robust: bool = False,
    noise_lsb: float | None = None,
    return_errors: bool = False,
) -> list:
    """`fit_sweep` of every recording (one `SweepConfig`), each solve stage batched.

    **Arguments:**

    - `recordings`: recordings with identical configurations (same shapes).
    - `model`, `fitter`, `fit_offsets`, `max_steps`, `robust`, `noise_lsb`: as in
      `fit_sweep` (`fitter`: a prebuilt `TimeDomainFitter` for that configuration).
    - `check`: refuse results that cannot be trusted (`fit_sweep`); with `check=False`
      every result is returned and `converged` tells them apart.
    - `return_errors`: put a recording's `GyrojaxError` (a `FitError`, a
      `RecordingError`) in its place instead of raising the first.

    **Returns:** one `FitResult` (or error) per recording, in order: the numbers
    `fit_sweep` gives each one, up to the round-off of a batched solve.
    """
    if model not in MODELS:
        raise ValueError(f"model must be one of {MODELS}, got {model!r}")
    if not recordings:
        return []
    t0 = time.perf_counter()
    cfg = recordings[0].config
    for r in recordings[1:]:
        if r.config != cfg:
            raise ValueError(
                f"fit_many: {r.name} has another sweep configuration than "
                f"{recordings[0].name}; a batch shares one"
            )
    if fitter is not None and fitter.config != cfg:
        raise ValueError(f"{recordings[0].name}: fitter was built for another sweep configuration")

    def outcome(fn, *a):
        try:
            return fn(*a)
        except GyrojaxError as e:
            if not return_errors:
                raise
            return e

    if model == "steady-state":

        def steady(rec):
            check_recording_values(rec)
            start = estimate_start(_despiked(rec) if robust else rec)
            result = fit_steady_state(
                rec,
                fit_offsets=fit_offsets,
                start=start,
                stated_noise_lsb=stated_noise_lsb(rec, noise_lsb),
            )
            return check_result(result, rec) if check else result

        return [outcome(steady, rec) for rec in recordings]
    fitter = TimeDomainFitter(cfg) if fitter is None else fitter
    started = [outcome(_start, rec, fitter, fit_offsets, robust) for rec in recordings]
    fits = [f for f in started if isinstance(f, _Fit)]
    for fit, out in zip(fits, solve_all([f.problem for f in fits], max_steps), strict=True):
        fit.out = out
    _branch_stage(fitter, fits, fit_offsets, max_steps)
    if robust:
        _robust_stage(fitter, fits, fit_offsets, max_steps)
    wall = (time.perf_counter() - t0) / len(recordings)
    batched = (f"batched solve of {len(recordings)} recordings",) if len(recordings) > 1 else ()

    def result(fit: _Fit) -> FitResult:
        rec = fit.recording
        res = fit.problem.fit_result(
            fit.out,
            stated_noise_lsb=stated_noise_lsb(rec, noise_lsb),
            outliers=(fit.spikes[0], fit.spikes[2]) if robust else None,
            robust=robust,
            start=fit.coarse,
            input=rec.name,
            wall_s=wall,
            notes=(*fit.notes, *batched),
        )
        return check_result(res, rec) if check else res

    return [outcome(result, f) if isinstance(f, _Fit) else f for f in started]
