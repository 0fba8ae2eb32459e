"""Why a fit refused to give numbers: one exception per failure, each with an exit code.

Inside jit a failed solve is a value (optimistix's `RESULTS`); at the edge it becomes one
of these, and the `gyrojax fit` command prints its message and exits with `exit_code`.
"""

from __future__ import annotations

__all__ = [
    "FitError",
    "FitNotConverged",
    "ParameterNotIdentified",
    "RecordingTooShort",
    "ResonanceNotInSweep",
]


class FitError(RuntimeError):
    """A fit that cannot give trustworthy numbers; the message says what happened."""

    exit_code = 3


class ResonanceNotInSweep(FitError):
    """The recording does not contain a resonance peak with both half-power points."""

    exit_code = 3


class RecordingTooShort(FitError):
    """The response has not rung down by the end of the recording (Q not identifiable)."""

    exit_code = 4


class FitNotConverged(FitError):
    """The least-squares solver stopped without meeting its tolerance."""

    exit_code = 5


class ParameterNotIdentified(FitError):
    """The fit converged but a parameter's standard deviation is too large to report."""

    exit_code = 6
