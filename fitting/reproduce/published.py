"""The paper's Sec. 5 values the reproduction compares against (plain Python, no JAX).

From *Online compensation of phase delay error based on the phase-frequency
characteristic*, Sec. 5 and the captions of Figs. 5 and 13-18. The values the simulated
instrument is calibrated to live in `gyrojax.paper` and are re-exported here; the rest
are printed in the paper's text next to the figure named.
"""

from __future__ import annotations

from gyrojax import paper

# Fig. 5 (sweep with phi0 = 0) and Fig. 14 (sweeps before and after compensation)
PHASE_DELAY_DEG = paper.PHASE_DELAY_DEG
"""φe from the phase-frequency characteristic of the sweep, Fig. 5: −5.56°."""
RESIDUAL_IN_PHASE_BEFORE_LSB = 100_000.0
"""Residual in-phase demodulation D_I at the amplitude peak before compensation (Fig. 14)."""
RESIDUAL_IN_PHASE_AFTER_LSB = 2_000.0
"""... and after compensation (Fig. 14)."""
RESIDUAL_IN_PHASE_FALL_PCT = 98.0
"""The fall the paper states for Fig. 14 (100,000 → 2000 LSB)."""

# Fig. 13 (five runs of the compensator)
SETTLING_TIME_S = 10.0
"""The compensation phase is stable "after about 10 seconds" (Fig. 13)."""
SETTLED_SPREAD_DEG = 0.1
"""The five settled values deviate "within 0.1°" (Fig. 13)."""
SETTLED_VS_SWEEP_PCT = 0.2
"""Final compensation phase vs the sweep's φe: "within 0.2 %" (Fig. 13 against Fig. 5)."""
COMPENSATION_ON_S = 20.0
"""The compensation loop starts 20 s after the drive is stable (Fig. 13)."""

# Fig. 15 (scale factor over ±0.1 … ±200 °/s)
SCALE_FACTOR_RAW = 6388.0
"""Scale factor before compensation, LSB/(°/s) (Fig. 15)."""
SCALE_FACTOR_COMPENSATED = paper.SCALE_FACTOR_CODE_PER_DPS
"""... after compensation: 6537 LSB/(°/s) (Fig. 15)."""
NONLINEARITY_50_RAW_PPM = 48.53
NONLINEARITY_50_COMPENSATED_PPM = 27.41
"""Scale-factor nonlinearity within ±50 °/s before and after (Fig. 15)."""
NONLINEARITY_200_RAW_PPM = 62.80
NONLINEARITY_200_COMPENSATED_PPM = 125.63
"""... within ±200 °/s: worse after, the reference tone leaking at high rates (Fig. 15)."""

# Fig. 16 (ZRO, 60 min at 1 Hz) and Fig. 17 (Allan deviation)
ZRO_RECORD_S = 3600.0
"""The ZRO was recorded for 60 min, sampled at 1 Hz (Fig. 16)."""
ZRO_SAMPLE_S = paper.ZRO_SAMPLE_S
ZRO_RAW_DPS = -0.717
"""ZRO before compensation, as printed with Fig. 16 (−0.71 in the abstract)."""
ZRO_COMPENSATED_DPS = -0.210
"""ZRO after compensation, the mean of three tests (Fig. 16)."""
BIAS_STABILITY_RAW_DPH = paper.BIAS_STABILITY_RAW_DPH
"""Bias stability before compensation (Fig. 16; printed "°/s", meant °/h)."""
BIAS_STABILITY_COMPENSATED_DPH = 5.195
"""... after, the mean of three tests (Fig. 16; the abstract and conclusion say 4.49)."""
COMPENSATED_TESTS = 3
ARW_RAW_DPH_RTHZ = 0.766
ARW_COMPENSATED_DPH_RTHZ = 0.769
"""Angle random walk before and after (Fig. 17), °/h/√Hz."""
BIAS_INSTABILITY_RAW_DPH = 0.338
BIAS_INSTABILITY_COMPENSATED_DPH = 0.236
"""Bias instability before and after (Fig. 17), °/h; the paper states no Allan factor."""

# Fig. 18 (−20 → 40 °C)
COMP_PHASE_SPAN_DEG = paper.COMP_PHASE_SPAN_DEG
ZRO_TEMPCO_RAW_DPS_PER_C = paper.ZRO_TEMPCO_RAW_DPS_PER_C
ZRO_TEMPCO_COMPENSATED_DPS_PER_C = paper.ZRO_TEMPCO_COMPENSATED_DPS_PER_C
