"""gyrojax: a differentiable JAX model of a MEMS Coriolis vibratory gyroscope.

Importing the package turns on float64 (`jax_enable_x64`).
"""

from . import _x64  # noqa: F401
from .params import (
    DriveMode as DriveMode,
)
from .params import (
    Resonator as Resonator,
)
from .params import (
    loop_delay_from_phase as loop_delay_from_phase,
)
from .params import (
    phase_delay_deg as phase_delay_deg,
)
from .stimulus import Chirp as Chirp
from .stimulus import Stepped as Stepped
from .sweep import SweepConfig as SweepConfig
from .sweep import SweepModel as SweepModel
from .sweep import adc_noise as adc_noise
from .sweep import paper_chirp_config as paper_chirp_config
from .sweep import simulate_sweep_reference as simulate_sweep_reference

__version__ = "0.1.0"
