"""The closed-loop scenarios by name, each with one line saying what it runs.

Plain data (no JAX), so that `gyrojax simulate closed-loop --help` lists them without
importing the simulator; `gyrojax.scenario.SCENARIOS` builds each one.
"""

SCENARIO_DESCRIPTIONS = {
    "paper": "zero rate at 25 degC, compensator on at 20 s (paper Fig. 13 and 16; 60 s)",
    "rate-steps": "rate steps 0, +-10, +-100 deg/s, 5 s each after a 5 s start (30 s)",
    "scale-factor": "the paper's scale-factor table +-0.1..+-200 deg/s, 2 s each (Fig. 15; 50 s)",
    "temperature": "temperature ramp -20 -> 40 degC with the delay's tempco (Fig. 18; 120 s)",
    "zro": "zero rate at 25 degC after switch-on (a 1 h warm-up), compensator on at 2 s, FTR "
    "at 2 Hz: the hour-long ZRO record (Fig. 16, 17; 3620 s)",
    "scale-factor-settled": "the scale-factor table with dwells long enough for the FTR to settle "
    "(Fig. 15; 10 s each, 226 s)",
    "pf-sweep": "closed-loop P-F sweep: the drive PLL's phase setpoint stepped -30..+30 deg "
    "in 10 deg steps, 3 s each after a 3 s lock, compensator off (24 s)",
}
"""Name -> description; the default duration in parentheses."""
