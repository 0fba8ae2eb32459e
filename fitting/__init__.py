"""Identification of a sweep recording: $f$, $Q$, loop delay and gain with honest errors.

Public API (the rest is private to its module; docs/design.md §6, §10, §11):
- fits: `fit_sweep`, `fit_steady_state` (the Lorentzian baseline), `fit_many` (the
  batched pipeline of `fit_sweep`), `estimate_start`, `fit_envelope`, `plot_fit`, `FitResult`,
  `AbstractResult`, `AbstractQuality` (what every fit returns)
- derivatives of a fit in its data and design: `sweep_sensitivity`, `SweepSensitivity`
- models: `TimeDomainFitter`, `TimeDomainModel`, `RowNoiseWhitener`, `solve_time_domain`,
  `recording_rows`; parameter space: `ParameterSpace`, `Parameter`, `Derived`,
  `ParameterReference`, `Prior`, `PriorContext`
- errors: `FitError`, `ResonanceNotInSweep`, `RecordingTooShort`, `FitNotConverged`,
  `NotIdentified` (alias `ParameterNotIdentified`), `ChainNotConverged`, `SurrogateMismatch`
- posterior: `sweep_posterior`, `PosteriorResult`, `plot_corner`
- the online compensator: `online_reading`, `posterior_draws`, `compare_online`,
  `predict_online_phase`, `plot_compare`"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

import gyrojax  # noqa: F401  (float64 in JAX, before JAX loads)

from .errors import ChainNotConverged as ChainNotConverged
from .errors import FitError as FitError
from .errors import FitNotConverged as FitNotConverged
from .errors import NotIdentified as NotIdentified
from .errors import ParameterNotIdentified as ParameterNotIdentified
from .errors import RecordingTooShort as RecordingTooShort
from .errors import ResonanceNotInSweep as ResonanceNotInSweep
from .errors import SurrogateMismatch as SurrogateMismatch

_LAZY = {
    "AbstractQuality": ".interfaces",
    "AbstractResult": ".interfaces",
    "compare_online": ".compare.online",
    "Derived": ".parameters",
    "EnvelopeModel": ".sweep.envelope",
    "estimate_start": ".sweep.steady_state",
    "fit_closed_loop": ".closed_loop.fit",
    "fit_envelope": ".sweep.envelope",
    "fit_many": ".sweep.batch",
    "fit_response_table": ".table.fit",
    "fit_steady_state": ".sweep.steady_state",
    "fit_sweep": ".sweep.fit",
    "FitResult": ".result",
    "online_reading": ".compare.online",
    "Parameter": ".parameters",
    "ParameterReference": ".parameters",
    "ParameterSpace": ".parameters",
    "plot_compare": ".compare.plots",
    "plot_corner": ".posterior.plots",
    "plot_fit": ".sweep.plots",
    "posterior_draws": ".compare.online",
    "PosteriorResult": ".posterior.sweep",
    "predict_online_phase": ".compare.online",
    "Prior": ".parameters",
    "PriorContext": ".parameters",
    "recording_rows": ".sweep.model",
    "ResponseFit": ".table.result",
    "RowNoiseWhitener": ".whitening",
    "solve_time_domain": ".sweep.fit",
    "StartEstimate": ".sweep.steady_state",
    "steady_state_response": ".sweep.model",
    "sweep_posterior": ".posterior.sweep",
    "sweep_sensitivity": ".sweep.sensitivity",
    "SweepSensitivity": ".sweep.sensitivity",
    "TimeDomainFitter": ".sweep.fit",
    "TimeDomainModel": ".sweep.model",
}

__all__ = [
    "ChainNotConverged",
    "FitError",
    "FitNotConverged",
    "NotIdentified",
    "ParameterNotIdentified",
    "RecordingTooShort",
    "ResonanceNotInSweep",
    "SurrogateMismatch",
    *_LAZY,
]


def __getattr__(name: str):
    try:
        module = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'fitting' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


if TYPE_CHECKING:  # the same names, for type checkers and editors
    from .closed_loop.fit import fit_closed_loop as fit_closed_loop
    from .compare.online import compare_online as compare_online
    from .compare.online import online_reading as online_reading
    from .compare.online import posterior_draws as posterior_draws
    from .compare.online import predict_online_phase as predict_online_phase
    from .compare.plots import plot_compare as plot_compare
    from .interfaces import AbstractQuality as AbstractQuality
    from .interfaces import AbstractResult as AbstractResult
    from .parameters import Derived as Derived
    from .parameters import Parameter as Parameter
    from .parameters import ParameterReference as ParameterReference
    from .parameters import ParameterSpace as ParameterSpace
    from .parameters import Prior as Prior
    from .parameters import PriorContext as PriorContext
    from .posterior.plots import plot_corner as plot_corner
    from .posterior.sweep import PosteriorResult as PosteriorResult
    from .posterior.sweep import sweep_posterior as sweep_posterior
    from .result import FitResult as FitResult
    from .sweep.batch import fit_many as fit_many
    from .sweep.envelope import EnvelopeModel as EnvelopeModel
    from .sweep.envelope import fit_envelope as fit_envelope
    from .sweep.fit import TimeDomainFitter as TimeDomainFitter
    from .sweep.fit import fit_sweep as fit_sweep
    from .sweep.fit import solve_time_domain as solve_time_domain
    from .sweep.model import TimeDomainModel as TimeDomainModel
    from .sweep.model import recording_rows as recording_rows
    from .sweep.model import steady_state_response as steady_state_response
    from .sweep.plots import plot_fit as plot_fit
    from .sweep.sensitivity import SweepSensitivity as SweepSensitivity
    from .sweep.sensitivity import sweep_sensitivity as sweep_sensitivity
    from .sweep.steady_state import StartEstimate as StartEstimate
    from .sweep.steady_state import estimate_start as estimate_start
    from .sweep.steady_state import fit_steady_state as fit_steady_state
    from .table.fit import fit_response_table as fit_response_table
    from .table.result import ResponseFit as ResponseFit
    from .whitening import RowNoiseWhitener as RowNoiseWhitener
