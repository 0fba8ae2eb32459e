"""The numbers the paper publishes, in one place (plain Python: no JAX to import them).

From *Online compensation of phase delay error based on the phase-frequency
characteristic*, Table 1 (the gyro's drive and sense modes) and Sec. 5 (the phase
delay of the uncompensated loop at the drive resonance).
"""

FX_HZ = 3436.88
"""Drive-mode natural frequency $f_x$ (Table 1)."""
FY_HZ = 3457.12
"""Sense-mode natural frequency $f_y$ (Table 1)."""
QX = 8129.82
"""Drive-mode quality factor $Q_x$ (Table 1)."""
QY = 1262.92
"""Sense-mode quality factor $Q_y$ (Table 1)."""
MASS_KG = 6.70e-7
"""Modal mass $m$ (Table 1)."""
AMPLITUDE_M = 5e-6
"""Drive amplitude setpoint $A_x$ (Table 1)."""
SAMPLE_RATE_HZ = 200_000.0
"""Controller sample rate $f_s$ of the FPGA loop."""
PHASE_DELAY_DEG = -5.56
"""Loop phase delay $\\varphi_e$ at the drive resonance that the paper's compensator finds."""

# Measured figures of Sec. 5 (the simulated instrument is calibrated to some of these:
# `gyrojax.calibration` says which).
ZRO_RAW_DPS = -0.71
"""Zero-rate output without compensation, °/s (Fig. 16)."""
ZRO_COMPENSATED_DPS = -0.21
"""Zero-rate output with compensation, °/s (Fig. 16)."""
ZRO_TEMPCO_RAW_DPS_PER_C = -0.009
"""ZRO temperature sensitivity without compensation, °/s/°C (Fig. 18)."""
ZRO_TEMPCO_COMPENSATED_DPS_PER_C = -0.003
"""ZRO temperature sensitivity with compensation, °/s/°C (Fig. 18)."""
COMP_PHASE_SPAN_DEG = 0.78
"""Change of the compensation phase from −20 to 40 °C, degrees (Fig. 18)."""
ARW_DPH_RTHZ = 0.77
"""Angle random walk, °/h/√Hz (Fig. 17)."""
BIAS_STABILITY_RAW_DPH = 23.301
"""Bias stability without compensation, °/h: std of the 1 s means of 60 min (Fig. 16)."""
ZRO_SAMPLE_S = 1.0
"""Fig. 16's ZRO was logged at 1 Hz for 60 min."""
SCALE_FACTOR_CODE_PER_DPS = 6537.0
"""Compensated scale factor, output code per °/s (Fig. 15)."""
REFERENCE_OFFSET_HZ = 80.0
"""Offset of the compensator's reference tone from the drive frequency, $\\Delta f_r$."""
