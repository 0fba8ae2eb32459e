r"""Devices off a production line: seeded draws about the paper's calibrated instrument.

`draw_devices` turns a study's `Tolerances` into one `Resonator` and `Electronics` per
draw (numpy Generator seeded by `Study.device_seed`, one fixed order of draws, so the
same seed gives the same devices on every machine and for every grid). The controller
is designed once, for the nominal device (`gyrojax.studies.batch`): the spread is what
the line's one design meets.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..loop import Electronics
from ..params import Resonator
from .study import Study

DEVICE_FIELDS = ("fx_hz", "fy_hz", "Qx", "Qy", "loop_delay_s", "kxy", "dxy")
"""The device quantities a study reports per draw (the `device` variables of its dataset)."""


class Device(NamedTuple):
    """One drawn device: its resonator and electronics (controller not included)."""

    resonator: Resonator
    electronics: Electronics


def device_table(study: Study, nominal: Device) -> dict[str, np.ndarray]:
    """`DEVICE_FIELDS` -> values, one per draw (the nominal device alone when none)."""
    r, el = nominal.resonator, nominal.electronics
    base = {
        "fx_hz": float(r.fx_hz),
        "fy_hz": float(r.fy_hz),
        "Qx": float(r.Qx),
        "Qy": float(r.Qy),
        "loop_delay_s": float(el.loop_delay_s),
        "kxy": float(r.kxy),
        "dxy": float(r.dxy),
    }
    n = study.devices
    if n == 0:
        return {k: np.array([v]) for k, v in base.items()}
    tol = study.tolerances
    g = np.random.default_rng(study.device_seed)
    z = g.standard_normal((n, 7))  # one fixed order: columns as below
    fx = base["fx_hz"] + tol.fx_hz_std * z[:, 0]
    split = (base["fy_hz"] - base["fx_hz"]) + tol.split_hz_std * z[:, 1]
    return {
        "fx_hz": fx,
        "fy_hz": fx + split,
        "Qx": base["Qx"] * (1.0 + tol.qx_rel_std * z[:, 2]),
        "Qy": base["Qy"] * (1.0 + tol.qy_rel_std * z[:, 3]),
        "loop_delay_s": np.maximum(0.0, base["loop_delay_s"] + tol.loop_delay_s_std * z[:, 4]),
        "kxy": base["kxy"] * (1.0 + tol.kxy_rel_std * z[:, 5]),
        "dxy": base["dxy"] * (1.0 + tol.dxy_rel_std * z[:, 6]),
    }


def draw_devices(study: Study, nominal: Device) -> list[Device]:
    """The study's devices (`device_table`), as `Device`s sharing the nominal converters."""
    table = device_table(study, nominal)
    r, el = nominal.resonator, nominal.electronics
    out = []
    for i in range(len(table["fx_hz"])):
        res = Resonator(
            fx_hz=table["fx_hz"][i],
            fy_hz=table["fy_hz"][i],
            Qx=table["Qx"][i],
            Qy=table["Qy"][i],
            kxy=table["kxy"][i],
            kyx=table["kxy"][i],
            dxy=table["dxy"][i],
            dyx=table["dxy"][i],
            mass_kg=r.mass_kg,
        )
        e = Electronics(
            loop_delay_s=table["loop_delay_s"][i],
            carrier_phase_deg=el.carrier_phase_deg,
            adc_gain_x=el.adc_gain_x,
            adc_gain_y=el.adc_gain_y,
            dac_gain_x=el.dac_gain_x,
            dac_gain_y=el.dac_gain_y,
        )
        out.append(Device(res, e))
    return out
