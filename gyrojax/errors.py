"""Why gyrojax refused to give an answer: one exception class per kind of failure.

Every failure the library raises on purpose is a `GyrojaxError` whose message is one line
saying what happened, where and what was expected; the classes carry no exit codes
(`gyrojax.commands.exit_codes.EXIT_CODES` maps them). Inside `jit` a failure is a value;
it becomes one of these at the edge.

Public names: `GyrojaxError`; `ConfigError`, `RecordingError` (both also `ValueError`);
`FitError` and its `ResonanceNotInSweep`, `RecordingTooShort`, `FitNotConverged`,
`NotIdentified` (alias `ParameterNotIdentified`), `ChainNotConverged`,
`SurrogateMismatch`; `CompensatorNotSettled`; the warning `AdcClipping`.

docs/design.md §12 (the hierarchy, what raises each, the exit codes).
"""

from __future__ import annotations

__all__ = [
    "AdcClipping",
    "ChainNotConverged",
    "CompensatorNotSettled",
    "ConfigError",
    "FitError",
    "FitNotConverged",
    "GyrojaxError",
    "NotIdentified",
    "ParameterNotIdentified",
    "RecordingError",
    "RecordingTooShort",
    "ResonanceNotInSweep",
    "SurrogateMismatch",
]


class GyrojaxError(Exception):
    """Base of every failure gyrojax raises on purpose; the message is for a person."""


class ConfigError(GyrojaxError, ValueError):
    """A configuration value outside its domain (an LPF order of 0, a negative rate, ...).

    Raised by the `__post_init__` of the static configs (`SweepConfig`, `LoopConfig`, ...);
    the message names the field and the accepted range.
    """


class RecordingError(GyrojaxError, ValueError):
    """A recording, sidecar or table that does not conform to its format.

    The message names the file, and the row, column or key where it applies.
    """


class FitError(GyrojaxError):
    """An identification that cannot give trustworthy numbers; the message says why."""


class ResonanceNotInSweep(FitError):
    """The recording does not contain a resonance peak with both half-power points."""


class RecordingTooShort(FitError):
    """The response has not rung down by the end of the recording (Q not identifiable)."""


class FitNotConverged(FitError):
    """The least-squares solver stopped without meeting its tolerance."""


class NotIdentified(FitError):
    """The data do not identify some parameters: their std is too large to report, or the
    Jacobian is singular (a combination of them does not move the model).

    **Arguments:** the message, and keywords `parameters` (the names not identified, a
    tuple; empty when unknown), `relative_std` (the offending relative std, if that is
    the reason), `value` and `std` (the offending parameter's value and std, when one
    parameter's std is the reason) and `reason` (`"std"`, `"singular"` or `"design"`: the
    recording cannot separate them by its design, e.g. a lock phase that never moves).
    """

    def __init__(
        self,
        message: str,
        *,
        parameters: tuple[str, ...] = (),
        relative_std: float | None = None,
        value: float | None = None,
        std: float | None = None,
        reason: str | None = None,
    ):
        super().__init__(message)
        self.parameters = tuple(parameters)
        self.relative_std = relative_std
        self.value = value
        self.std = std
        self.reason = reason


ParameterNotIdentified = NotIdentified
"""The name this failure had before `NotIdentified`; kept for existing callers."""


class ChainNotConverged(FitError):
    """The MCMC chain is shorter than the required number of autocorrelation times."""


class SurrogateMismatch(FitError):
    """The posterior's fast likelihood disagrees with the exact chain at its draws."""


class CompensatorNotSettled(GyrojaxError):
    """The online compensator has not run, or not settled, in the telemetry given."""


class AdcClipping(UserWarning):
    """A warning: simulated ADC readings exceeded the converter's full scale and clipped."""
