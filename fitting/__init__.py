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

from gyrojax import _x64  # noqa: F401

from .batch import fit_many as fit_many
from .compare import compare_online as compare_online
from .compare import online_reading as online_reading
from .compare import posterior_draws as posterior_draws
from .compare import predict_online_phase as predict_online_phase
from .compare_plots import plot_compare as plot_compare
from .envelope import EnvelopeModel as EnvelopeModel
from .envelope import fit_envelope as fit_envelope
from .errors import ChainNotConverged as ChainNotConverged
from .errors import FitError as FitError
from .errors import FitNotConverged as FitNotConverged
from .errors import NotIdentified as NotIdentified
from .errors import ParameterNotIdentified as ParameterNotIdentified
from .errors import RecordingTooShort as RecordingTooShort
from .errors import ResonanceNotInSweep as ResonanceNotInSweep
from .errors import SurrogateMismatch as SurrogateMismatch
from .interfaces import AbstractQuality as AbstractQuality
from .interfaces import AbstractResult as AbstractResult
from .least_squares import TimeDomainFitter as TimeDomainFitter
from .least_squares import fit_sweep as fit_sweep
from .least_squares import solve_time_domain as solve_time_domain
from .model import TimeDomainModel as TimeDomainModel
from .model import recording_rows as recording_rows
from .model import steady_state_response as steady_state_response
from .noise import RowNoiseWhitener as RowNoiseWhitener
from .parameters import Derived as Derived
from .parameters import Parameter as Parameter
from .parameters import ParameterReference as ParameterReference
from .parameters import ParameterSpace as ParameterSpace
from .parameters import Prior as Prior
from .parameters import PriorContext as PriorContext
from .plots import plot_fit as plot_fit
from .posterior import PosteriorResult as PosteriorResult
from .posterior import sweep_posterior as sweep_posterior
from .posterior_plots import plot_corner as plot_corner
from .result import FitResult as FitResult
from .sensitivity import SweepSensitivity as SweepSensitivity
from .sensitivity import sweep_sensitivity as sweep_sensitivity
from .steady_state import StartEstimate as StartEstimate
from .steady_state import estimate_start as estimate_start
from .steady_state import fit_steady_state as fit_steady_state
