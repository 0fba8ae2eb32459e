"""The failures of identification, re-exported from `gyrojax.errors` (one hierarchy).

Inside jit a failed solve is a value (`fitting.solver.SolveOutput`); at the edge it becomes one
of these. Exit codes belong to the command-line layer (`gyrojax.commands.exit_codes`).
"""

from gyrojax.errors import ChainNotConverged as ChainNotConverged
from gyrojax.errors import FitError as FitError
from gyrojax.errors import FitNotConverged as FitNotConverged
from gyrojax.errors import NotIdentified as NotIdentified
from gyrojax.errors import ParameterNotIdentified as ParameterNotIdentified
from gyrojax.errors import RecordingTooShort as RecordingTooShort
from gyrojax.errors import ResonanceNotInSweep as ResonanceNotInSweep
from gyrojax.errors import SurrogateMismatch as SurrogateMismatch
