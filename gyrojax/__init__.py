"""gyrojax: a differentiable JAX model of a MEMS Coriolis vibratory gyroscope.

Importing the package turns on float64 (`jax_enable_x64`). The public API:

- parameters: `DriveMode`, `Resonator`, `phase_delay_deg`, `loop_delay_from_phase`
- sweeps: `Chirp`, `Stepped`, `SweepConfig`, `SweepModel`, `simulate_sweep_reference`,
  `synthesize_sweep`, `adc_noise`, `paper_chirp_config`
- closed loop: `LoopConfig`, `LoopParams`, `run_closed_loop`, `simulate_closed_loop`,
  `with_drive_mode`, `design_controller`, `build_scenario`
- recordings: `read_sweep`, `write_sweep`, `SweepRecording`, `RecordingError`,
  `read_telemetry`, `write_telemetry`
- `analytic` (the paper's equations as oracles), `allan` (Allan deviation)
"""

from . import _x64  # noqa: F401
from . import allan as allan
from . import analytic as analytic
from .io import RecordingError as RecordingError
from .io import SweepRecording as SweepRecording
from .io import read_sweep as read_sweep
from .io import write_sweep as write_sweep
from .loop import LoopConfig as LoopConfig
from .loop import LoopParams as LoopParams
from .loop import design_controller as design_controller
from .loop import run_closed_loop as run_closed_loop
from .loop import simulate_closed_loop as simulate_closed_loop
from .loop import with_drive_mode as with_drive_mode
from .params import DriveMode as DriveMode
from .params import Resonator as Resonator
from .params import loop_delay_from_phase as loop_delay_from_phase
from .params import phase_delay_deg as phase_delay_deg
from .scenario import build_scenario as build_scenario
from .stimulus import Chirp as Chirp
from .stimulus import Stepped as Stepped
from .sweep import SweepConfig as SweepConfig
from .sweep import SweepModel as SweepModel
from .sweep import adc_noise as adc_noise
from .sweep import paper_chirp_config as paper_chirp_config
from .sweep import simulate_sweep_reference as simulate_sweep_reference
from .synthetic import synthesize_sweep as synthesize_sweep
from .telemetry import read_telemetry as read_telemetry
from .telemetry import write_telemetry as write_telemetry

__version__ = "0.1.0"
