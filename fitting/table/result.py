"""The result of a table fit, `ResponseFit`: its values and covariance, JSON and text table.

The constants are what the result reports with it: the model's name, what a table
identifies, the outlier threshold, and the unit and print format of each quantity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..interfaces import AbstractResult
from ..result import FIT_FORMAT
from .model import response_model

if TYPE_CHECKING:
    from .quality import TableQuality

__all__ = [
    "FORMATS",
    "IDENTIFIES",
    "MODE_QUANTITIES",
    "MODEL_NAME",
    "OUTLIER_SIGMA",
    "PARAMETER_UNITS",
    "ResponseFit",
]

MODEL_NAME = "response-table"
HUBER_C = 1.345
"""Huber's threshold in units of the scale: 95 % efficiency for Gaussian noise."""
OUTLIER_SIGMA = 5.0
"""Rows whose complex residual exceeds this many robust σ are reported as outliers."""
IDENTIFIES = (
    "A table of settled responses identifies the resonance (f_hz, Q), the gain (table "
    "unit per s^2 of compliance, all converter gains included), the delay's slope "
    "(delay_slope_s: the phase falls by 360*tau degrees per Hz across the band) and a "
    "reference phase (reference_phase_deg at reference_freq_hz, relative to the "
    "instrument's phase zero); it does not identify the controller's absolute phase delay "
    "phi_e = -360 f (tau + Ts/2) of a sweep recording, whose phase reference is the "
    "controller's demodulator, not the instrument's."
)
PARAMETER_UNITS = {
    "f_hz": "Hz",
    "Q": "-",
    "gain": "unit/s^2",
    "delay_slope_s": "s",
    "reference_phase_deg": "deg",
    "background_re": "unit",
    "background_im": "unit",
    "bandwidth_hz": "Hz",
    "peak_amplitude": "unit",
}
"""Units of the reported quantities; "unit" is the table's response unit."""
FORMATS = {
    "f_hz": ".6f",
    "Q": ".2f",
    "gain": ".6g",
    "delay_slope_s": ".4g",
    "reference_phase_deg": ".4f",
    "background_re": ".4g",
    "background_im": ".4g",
    "bandwidth_hz": ".6f",
    "peak_amplitude": ".6g",
}
"""Print format of each reported quantity (text table, error messages); a further mode's
`f_hz_2`, ... has the format and unit of `f_hz`."""
MODE_QUANTITIES = (
    "f_hz",
    "Q",
    "gain",
    "reference_phase_deg",
    "bandwidth_hz",
    "peak_amplitude",
)
"""What each mode reports (`ResponseFit.modes_json`)."""


@dataclass(frozen=True)
class ResponseFit(AbstractResult):
    """One fitted frequency-response table.

    **Arguments:**

    - `names`, `values`, `covariance`: the reported quantities (fitted parameters, then
      the derived `bandwidth_hz` $= f/Q$ and `peak_amplitude` $= gQ/\\omega_0^2$), and
      their joint covariance.
    - `fixed`: parameters held, `{name: value}` (`delay_slope_s`, `background_re`,
      `background_im` when not fitted).
    - `reference_freq_hz`: $f_\\mathrm{ref}$ of `reference_phase_deg`.
    - `converged`, `iterations`: the solver's outcome and its function evaluations.
    - `residual_rms`: RMS of data − model over the $2N$ real components of the rows
      fitted, table unit.
    - `noise`: the iid noise σ per real component the covariance uses (least squares:
      from the residual with $2N - p$ degrees of freedom; robust: the MAD scale).
    - `loss`: `"linear"`, `"huber"` or `"soft_l1"`.
    - `outlier_rows`: file rows beyond `OUTLIER_SIGMA` robust σ.
    - `diagnostics`: counts, band, degrees of freedom, MAD noise, lag-1 correlations.
    - `start`: the starting values.
    - `input`, `columns`, `phase_unit`: where the table came from and how it was read.
    - `notes`: remarks on the result; `wall_s`: fit time.
    - `quality`: the verdict, a `fitting.table.quality.TableQuality`: flags, noise
      reference, `chi2_dof`, `std_inflation`; `covariance` is then the widened one and
      `covariance_unwidened` the iid one.
    - `residual`: data − model per row in file order (complex, for plots).
    """

    names: tuple[str, ...]
    values: np.ndarray
    covariance: np.ndarray
    fixed: dict
    reference_freq_hz: float
    converged: bool
    iterations: int
    residual_rms: float
    noise: float
    loss: str
    outlier_rows: tuple[int, ...]
    diagnostics: dict
    start: dict
    input: str = "<memory>"
    columns: dict = field(default_factory=dict)
    phase_unit: str | None = None
    notes: tuple[str, ...] = ()
    wall_s: float = float("nan")
    quality: TableQuality | None = None
    covariance_unwidened: np.ndarray | None = field(default=None, repr=False, compare=False)
    residual: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def n_modes(self) -> int:
        """How many resonances the fit holds (`f_hz`, then `f_hz_2`, ...)."""
        return 1 + sum(1 for n in self.names if n.startswith("f_hz_"))

    def mode_names(self, k: int) -> dict:
        """`{quantity: name}` of mode `k` (1: `f_hz`, ...; 2: `f_hz_2`, ...)."""
        sfx = "" if k == 1 else f"_{k}"
        return {q: q + sfx for q in MODE_QUANTITIES}

    def std_unwidened(self, name: str) -> float:
        if self.covariance_unwidened is None or name not in self.names:
            return self.std(name)
        i = self.index(name)
        return float(math.sqrt(max(self.covariance_unwidened[i, i], 0.0)))

    model = MODEL_NAME
    """The model's name, as in the JSON (a class attribute: one model for every table)."""

    def summary_name(self, quantity: str) -> str | None:
        # The delay slope is the table's loop delay; its phase reference is the
        # instrument's, not the controller's, so it reports no phase delay.
        name = {"loop_delay_s": "delay_slope_s", "phase_delay_deg": None}.get(quantity, quantity)
        return name if name in self.names else None

    def response(self, freq_hz):
        """The fitted complex response at `freq_hz` (Hz): every mode, the delay, the
        background."""
        out = complex(self.value("background_re"), self.value("background_im"))
        for k in range(1, self.n_modes + 1):
            m = self.mode_names(k)
            out = out + response_model(
                freq_hz,
                f_hz=self.value(m["f_hz"]),
                Q=self.value(m["Q"]),
                gain=self.value(m["gain"]),
                delay_slope_s=self.value("delay_slope_s"),
                reference_phase_deg=self.value(m["reference_phase_deg"]),
                reference_freq_hz=self.reference_freq_hz,
            )
        return out

    def to_json(self) -> dict:
        """The `gyrojax-fit/1` object of a table fit (the sweep fit's shape, plus the
        table's own keys: `fixed`, `reference_freq_hz`, `identifies`, `outliers`, ...)."""
        return {
            "format": FIT_FORMAT,
            "model": MODEL_NAME,
            "input": self.input,
            "converged": bool(self.converged),
            "iterations": int(self.iterations),
            "parameters": {
                n: {
                    "value": self.value(n),
                    "std": self.std(n),
                    "std_unwidened": self.std_unwidened(n),
                }
                for n in self.names
            },
            "units": {n: PARAMETER_UNITS[_base(n)] for n in (*self.names, *self.fixed)},
            "fixed": {k: float(v) for k, v in self.fixed.items()},
            "reference_freq_hz": float(self.reference_freq_hz),
            "residual_rms": float(self.residual_rms),
            "noise": float(self.noise),
            "loss": self.loss,
            "identifies": IDENTIFIES,
            "outliers": [int(r) for r in self.outlier_rows],
            "outlier_threshold_sigma": OUTLIER_SIGMA,
            "diagnostics": dict(self.diagnostics),
            "table": {"columns": dict(self.columns), "phase_unit": self.phase_unit},
            "covariance": {
                "names": list(self.names),
                "matrix": [[float(v) for v in row] for row in self.covariance],
            },
            "start": {k: float(v) for k, v in self.start.items()},
            "wall_s": float(self.wall_s),
            "notes": list(self.notes),
            "quality": None if self.quality is None else _finite(self.quality.to_json()),
            **({"modes": self.modes_json()} if self.n_modes > 1 else {}),
        }

    def modes_json(self) -> list:
        """Per mode (mode 1 first: the one whose peak the start found), `{quantity:
        {value, std, std_unwidened}}` of f_hz, Q, gain, reference_phase_deg,
        bandwidth_hz and peak_amplitude."""
        return [
            {
                q: {
                    "name": n,
                    "value": self.value(n),
                    "std": self.std(n),
                    "std_unwidened": self.std_unwidened(n),
                }
                for q, n in self.mode_names(k).items()
            }
            for k in range(1, self.n_modes + 1)
        ]

    def table(self, truth: dict | None = None) -> str:
        """A text table: value ±1σ per quantity (the value to the digits its std supports),
        truth, error, error/std when known; a last line when the std are widened."""
        from ..posterior.sampling import format_at_spread, format_spread

        head = f"{'parameter':<20} {'unit':<9} {'value':>20} {'±1σ':>11}"
        if truth:
            head += f" {'truth':>20} {'error':>11} {'err/std':>8}"
        lines = [head]
        for n in (*self.names, *self.fixed):
            fmt = FORMATS[_base(n)]
            v, s = self.value(n), self.std(n)
            shown = format_at_spread(v, s) if n in self.names and s > 0 else f"{v:{fmt}}"
            line = f"{n:<20} {PARAMETER_UNITS[_base(n)]:<9} {shown:>20} "
            line += f"{format_spread(s):>11}" if n in self.names else f"{'(fixed)':>11}"
            if truth and n in truth:
                t = float(truth[n])
                err = v - t
                ratio = f"{err / s:>8.2f}" if s > 0 else f"{'-':>8}"
                line += f" {t:>20{fmt}} {err:>11.3g} {ratio}"
            lines.append(line)
        q = self.quality
        if q is not None and q.widened:
            lines.append(f"±1σ widened ×{q.std_inflation:.3g} ({q.widening_reason}; see the notes)")
        return "\n".join(lines)


def _base(name: str) -> str:
    """`f_hz_2` -> `f_hz`: the quantity a further mode's parameter is."""
    head, _, tail = name.rpartition("_")
    return head if tail.isdigit() and head else name


def _finite(obj):
    """`obj` with non-finite floats as None (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj
