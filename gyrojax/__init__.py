"""gyrojax: a differentiable JAX model of a MEMS Coriolis vibratory gyroscope.

Importing it turns on float64 and adds its XLA:CPU flags (`gyrojax._xla_flags`); the
names below load on first use, so `import gyrojax` (and `gyrojax --help`) imports no JAX
until one is needed (docs/design.md §6, §7, §10). The public API:

- parameters: `DriveMode`, `Resonator`, `phase_delay_deg`, `loop_delay_from_phase`
- sweeps: `AbstractStimulus`, `Chirp`, `Stepped`, `Multisine`, `SweepConfig`, `SweepModel`,
  `simulate_sweep_reference`, `synthesize_sweep`, `adc_noise`, `paper_chirp_config`
- closed loop: `LoopConfig`, `LoopParams`, `run_closed_loop`, `simulate_closed_loop`,
  `iter_closed_loop_chunks`, `with_drive_mode`, `design_controller`, `build_scenario`
- recordings: `read_sweep`, `write_sweep`, `SweepRecording`, `read_telemetry`,
  `write_telemetry`
- failures: `GyrojaxError` and its subclasses (`gyrojax.errors`)
- modules: `analytic` (the paper's equations as oracles), `allan`, `paper`"""

from __future__ import annotations

import importlib
import os
import sys
from typing import TYPE_CHECKING

from . import _xla_flags
from .errors import ConfigError as ConfigError
from .errors import GyrojaxError as GyrojaxError
from .errors import RecordingError as RecordingError

__version__ = "0.1.0"

_xla_flags.apply_cpu_flags()  # before JAX's backend starts

if "jax" in sys.modules:  # already imported: switch it now
    from . import _x64  # noqa: F401
else:  # read by JAX when it is first imported
    os.environ["JAX_ENABLE_X64"] = "1"

_LAZY = {
    "allan": (".allan", None),
    "analytic": (".analytic", None),
    "paper": (".paper", None),
    "SweepRecording": (".io", "SweepRecording"),
    "read_sweep": (".io", "read_sweep"),
    "write_sweep": (".io", "write_sweep"),
    "LoopConfig": (".loop", "LoopConfig"),
    "LoopParams": (".loop", "LoopParams"),
    "design_controller": (".loop", "design_controller"),
    "run_closed_loop": (".loop", "run_closed_loop"),
    "simulate_closed_loop": (".loop", "simulate_closed_loop"),
    "iter_closed_loop_chunks": (".loop", "iter_closed_loop_chunks"),
    "with_drive_mode": (".loop", "with_drive_mode"),
    "DriveMode": (".params", "DriveMode"),
    "Resonator": (".params", "Resonator"),
    "loop_delay_from_phase": (".params", "loop_delay_from_phase"),
    "phase_delay_deg": (".params", "phase_delay_deg"),
    "build_scenario": (".scenario", "build_scenario"),
    "AbstractStimulus": (".stimulus", "AbstractStimulus"),
    "Chirp": (".stimulus", "Chirp"),
    "Multisine": (".stimulus", "Multisine"),
    "Stepped": (".stimulus", "Stepped"),
    "SweepConfig": (".sweep", "SweepConfig"),
    "SweepModel": (".sweep", "SweepModel"),
    "adc_noise": (".sweep", "adc_noise"),
    "paper_chirp_config": (".sweep", "paper_chirp_config"),
    "simulate_sweep_reference": (".sweep", "simulate_sweep_reference"),
    "synthesize_sweep": (".synthetic", "synthesize_sweep"),
    "read_telemetry": (".telemetry", "read_telemetry"),
    "write_telemetry": (".telemetry", "write_telemetry"),
}

__all__ = ["ConfigError", "GyrojaxError", "RecordingError", *_LAZY]


def __getattr__(name: str):
    try:
        module, attr = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'gyrojax' has no attribute {name!r}") from None
    value = importlib.import_module(module, __name__)
    if attr is not None:
        value = getattr(value, attr)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


if TYPE_CHECKING:  # the same names, for type checkers and editors
    from . import allan as allan
    from . import analytic as analytic
    from . import paper as paper
    from .io import SweepRecording as SweepRecording
    from .io import read_sweep as read_sweep
    from .io import write_sweep as write_sweep
    from .loop import LoopConfig as LoopConfig
    from .loop import LoopParams as LoopParams
    from .loop import design_controller as design_controller
    from .loop import iter_closed_loop_chunks as iter_closed_loop_chunks
    from .loop import run_closed_loop as run_closed_loop
    from .loop import simulate_closed_loop as simulate_closed_loop
    from .loop import with_drive_mode as with_drive_mode
    from .params import DriveMode as DriveMode
    from .params import Resonator as Resonator
    from .params import loop_delay_from_phase as loop_delay_from_phase
    from .params import phase_delay_deg as phase_delay_deg
    from .scenario import build_scenario as build_scenario
    from .stimulus import AbstractStimulus as AbstractStimulus
    from .stimulus import Chirp as Chirp
    from .stimulus import Multisine as Multisine
    from .stimulus import Stepped as Stepped
    from .sweep import SweepConfig as SweepConfig
    from .sweep import SweepModel as SweepModel
    from .sweep import adc_noise as adc_noise
    from .sweep import paper_chirp_config as paper_chirp_config
    from .sweep import simulate_sweep_reference as simulate_sweep_reference
    from .synthetic import synthesize_sweep as synthesize_sweep
    from .telemetry import read_telemetry as read_telemetry
    from .telemetry import write_telemetry as write_telemetry
