r"""The closed loop of the paper (Fig. 1, Fig. 6) as one jit-compiled scan.

ADC, DDS, demodulation with $\varphi_0$, the controllers every $M$ steps (PLL, AGC, FTR,
the online compensator of Eq. 30) and the DAC through the delayed-ZOH plant, solved a
block of $M$ steps at a time (plant block kernels, LPF block filters). Physical values
are array leaves of `LoopParams` (vmappable, no recompilation); structure is the static
`LoopConfig`. Modules: `params`, `config`, `channels` (the `Telemetry` schema), `plant`,
`step` (`control_block`), `run` (the scans and drivers), `tangent` (forward-mode lanes),
`noise_response` (the linear response to the noise), `design` (`design_controller`).
docs/design.md §3 and §4.
"""

from .channels import TELEMETRY_CHANNELS as TELEMETRY_CHANNELS
from .channels import TELEMETRY_UNITS as TELEMETRY_UNITS
from .channels import Telemetry as Telemetry
from .config import LoopConfig as LoopConfig
from .controller import LoopDesign as LoopDesign
from .controller import design_controller as design_controller
from .params import DEG as DEG
from .params import TWO_PI as TWO_PI
from .params import Controller as Controller
from .params import Electronics as Electronics
from .params import Environment as Environment
from .params import LoopParams as LoopParams
from .params import NoiseParams as NoiseParams
from .params import Thermal as Thermal
from .params import with_drive_mode as with_drive_mode
from .plant import effective_loop_delay_s as effective_loop_delay_s
from .plant import effective_resonator as effective_resonator
from .run import closed_loop_jvp as closed_loop_jvp
from .run import iter_closed_loop_chunks as iter_closed_loop_chunks
from .run import run_closed_loop as run_closed_loop
from .run import run_closed_loop_jit as run_closed_loop_jit
from .run import simulate_closed_loop as simulate_closed_loop
from .step import LOCK_FRACTION as LOCK_FRACTION
from .step import LoopState as LoopState
from .step import initial_state as initial_state
