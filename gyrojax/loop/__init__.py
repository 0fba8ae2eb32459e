r"""The closed loop of the paper (Fig. 1, Fig. 6, docs/design.md §4) as one jit-compiled scan.

At every controller step $k$ (rate $f_s$, docs/design.md §3):

1. ADC: $x_m = g_x x(kT_s)$, $y_m = g_y y(kT_s)$ (+ pick-off noise), rounded to LSB.
2. DDS: drive phase $\theta_k$, reference phase $\theta_{r,k}$ (cycles, wrapped).
3. Demodulation with $\varphi_0$ on every reference: $D_I, D_Q$ of $x_m$ and $D_{yI},
   D_{yQ}$ of $y_m$ with $\sin/\cos(\theta_k+\varphi_0)$, $D_{ref}$ of $x_m$ with
   $\cos(\theta_{r,k}+\varphi_0)$ (Eqs. 18, 19, 26), each through its Butterworth LPF.
4. Every $M$ steps, the controllers (one vector PI update): PLL on
   $e = \mathrm{atan2}(D_I, -D_Q)$ sets $f_k = f_c + \Delta f$; AGC on
   $A_{ref} - \mathrm{hypot}(D_I, D_Q)$ sets the drive amplitude $a_d\in[0, a_{max}]$;
   FTR integrators on $D_{yI}, D_{yQ}$ give $V_\Omega, V_Q$; the compensator
   integrates $-D_{ref}$ into $\varphi_0$ (Eq. 30).
5. DAC: $u_x = a_d\sin\theta_k + a_r\sin\theta_{r,k}$,
   $u_y = -(V_\Omega\sin\theta_k + V_Q\cos\theta_k)$; both pass through the same delay
   line and the exact delayed-ZOH plant of `gyrojax.plant` (Eq. 1 with $\Omega$ in the
   state matrix through `discretize_rate_expansion`).

Structure. A scan over output rows (decimation inside, memory O(rows)); inside a row
the rate $\Omega$, the temperature and the plant matrices are constant (the plant is
re-discretised every `plant_update_rows` rows when `LoopConfig.time_varying_plant`).
The loop registers are updated every $M$ = `control_decimation` steps (a registered
pipeline; $M = 1$ updates them every step), and each block of $M$ steps is solved at
once: the plant through block kernels ($p = P s_0 + KF$ on the block's DAC forces, the
same numbers as $M$ single steps, `plant.BlockKernels`), the LPFs through block filters
(`gyrojax.dsp.block_filter`), the carriers by rotating precomputed DDS tables. XLA's
CPU backend pays per operation and per carry leaf, so this turns ~20 small kernels per
step into ~25 per block; the carry is a handful of small arrays (`LoopState`), and all
five PI updates are one vector operation. An independent per-sample implementation
(`benchmarks/bench_closed_loop.py`, numba) agrees to 1e-9 (tests).

Everything physical is an array leaf of `LoopParams` (no recompilation when a value
changes, `vmap`-able over any of them); everything structural is in the frozen
`LoopConfig` (static).

Layout: `params` (the parameter trees), `config` (`LoopConfig`), `channels` (the
`Telemetry` schema), `plant` (the device at a given time and the block kernels), `step`
(`control_block` over the named `LoopState`), `run` (the scans and the drivers),
`design` (`design_controller`).
"""

from .channels import TELEMETRY_CHANNELS as TELEMETRY_CHANNELS
from .channels import TELEMETRY_UNITS as TELEMETRY_UNITS
from .channels import Telemetry as Telemetry
from .config import LoopConfig as LoopConfig
from .design import LoopDesign as LoopDesign
from .design import design_controller as design_controller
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
