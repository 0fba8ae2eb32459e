"""The outcome of a fit: values, standard deviations, covariance, and the `gyrojax-fit/1` JSON."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from gyrojax.params import DriveMode

from .model import DERIVED_NAMES, ParameterReference, derived_parameters, theta_to_device

__all__ = ["FIT_FORMAT", "REPORTED", "FitResult", "derived_covariance"]

FIT_FORMAT = "gyrojax-fit/1"

REPORTED = ("f_hz", "Q", "loop_delay_s", "gain", "phase_delay_deg")
"""Parameters every fit result carries (DESIGN Sec. 5), in this order."""

_UNITS = {
    "f_hz": "Hz",
    "Q": "",
    "loop_delay_s": "s",
    "gain": "LSB/(m·code)",
    "phase_delay_deg": "deg",
    "offset_i": "LSB",
    "offset_q": "LSB",
}


def derived_covariance(theta, theta_cov, ref: ParameterReference, sample_rate_hz: float):
    r"""Values and covariance of `DERIVED_NAMES` by linear propagation, $G\Sigma_\theta G^\top$.

    $G = \partial(\text{derived})/\partial\theta$ by forward-mode autodiff; this is how
    `phase_delay_deg` gets its standard deviation from the correlated $f$ and $\tau$.
    """
    theta = jnp.asarray(theta)
    values, G = _derived_and_jacobian(theta, ref, sample_rate_hz)
    values, G = np.asarray(values), np.asarray(G)
    with np.errstate(invalid="ignore", over="ignore"):  # a failed fit may carry inf/NaN
        return values, G @ np.asarray(theta_cov) @ G.T


@eqx.filter_jit
def _derived_and_jacobian(theta, ref, sample_rate_hz):
    p = theta.shape[0]
    full = jnp.zeros(6, theta.dtype)

    def fn(t):
        return derived_parameters(full.at[:p].set(t), ref, sample_rate_hz)

    return fn(theta), jax.jacfwd(fn)(theta)


@dataclass(frozen=True)
class FitResult:
    """One fitted recording.

    **Arguments:**

    - `model`: `"time-domain"` or `"steady-state"`.
    - `names`, `values`, `covariance`: the reported quantities (`DERIVED_NAMES`, offsets
      included only when fitted) and their joint covariance.
    - `converged`, `iterations`: solver outcome.
    - `residual_rms`: RMS of data − model over the $D_I$, $D_Q$ rows, LSB.
    - `noise_lsb`: the ADC noise per controller sample the fit infers (time-domain:
      from the whitened residual, i.e. the likelihood's $\\hat\\sigma$); `None` for the
      steady-state baseline, whose covariance assumes independent rows.
    - `device`: the fitted `DriveMode`; `offsets`: fitted DC offsets (zeros if not fitted).
    - `start`: the starting `DriveMode` the solver was given.
    - `input`: where the data came from; `wall_s`: fit time.
    - `notes`: remarks on how the result was obtained.
    - `residual_rows`: model − data per row, shape (rows, 2) (for plots).
    - `final_step_sigma`: the last Gauss–Newton step, in standard deviations (how far
      from the optimum the solver's previous point was; `None` for scipy's fits).
    """

    model: str
    names: tuple[str, ...]
    values: np.ndarray
    covariance: np.ndarray
    converged: bool
    iterations: int
    residual_rms: float
    noise_lsb: float | None
    device: DriveMode
    offsets: np.ndarray
    start: DriveMode
    input: str = "<memory>"
    wall_s: float = float("nan")
    notes: tuple[str, ...] = field(default_factory=tuple)
    residual_rows: np.ndarray | None = field(default=None, repr=False, compare=False)
    final_step_sigma: float | None = None

    @classmethod
    def from_theta(
        cls,
        *,
        model: str,
        theta,
        theta_cov,
        ref: ParameterReference,
        sample_rate_hz: float,
        fit_offsets: bool,
        **kw,
    ) -> FitResult:
        values, cov = derived_covariance(theta, theta_cov, ref, sample_rate_hz)
        n = len(DERIVED_NAMES) if fit_offsets else len(REPORTED)
        device, offsets = theta_to_device(jnp.asarray(theta), ref)
        return cls(
            model=model,
            names=DERIVED_NAMES[:n],
            values=values[:n],
            covariance=cov[:n, :n],
            device=jax.tree_util.tree_map(lambda x: jnp.asarray(float(x)), device),
            offsets=np.asarray(offsets),
            **kw,
        )

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"fit result has no parameter {name!r} (has {self.names})") from None

    def value(self, name: str) -> float:
        return float(self.values[self.index(name)])

    def std(self, name: str) -> float:
        i = self.index(name)
        return float(math.sqrt(max(self.covariance[i, i], 0.0)))

    def correlation(self) -> np.ndarray:
        d = np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.covariance / np.outer(d, d)

    def to_json(self) -> dict:
        """The `gyrojax-fit/1` object of DESIGN Sec. 5 (plus covariance and noise)."""
        params = {n: {"value": self.value(n), "std": self.std(n)} for n in self.names}
        return {
            "format": FIT_FORMAT,
            "parameters": params,
            "converged": bool(self.converged),
            "iterations": int(self.iterations),
            "residual_rms": float(self.residual_rms),
            "model": self.model,
            "input": self.input,
            "noise_lsb": None if self.noise_lsb is None else float(self.noise_lsb),
            "covariance": {
                "names": list(self.names),
                "matrix": [[float(v) for v in row] for row in self.covariance],
            },
            "final_step_sigma": self.final_step_sigma,
            "wall_s": float(self.wall_s),
            "notes": list(self.notes),
        }

    def table(self, truth: dict | None = None) -> str:
        """A short text table: value ± std, and truth, error and error/std when known."""
        head = f"{'parameter':<16} {'value':>20} {'std':>11}"
        if truth:
            head += f" {'truth':>20} {'error':>11} {'err/std':>8}"
        lines = [head]
        for n in self.names:
            v, s = self.value(n), self.std(n)
            row = f"{n:<16} {_fmt(n, v):>20} {s:>11.3g}"
            if truth and n in truth:
                t = float(truth[n])
                err = v - t
                z = err / s if s > 0 else float("inf")
                row += f" {_fmt(n, t):>20} {err:>11.3g} {z:>8.2f}"
            lines.append(row)
        return "\n".join(lines)


def _fmt(name: str, v: float) -> str:
    if name == "f_hz":
        return f"{v:.9f}"
    if name == "loop_delay_s":
        return f"{v:.6e}"
    if name in ("gain",):
        return f"{v:.9e}"
    if name == "Q":
        return f"{v:.4f}"
    return f"{v:.6f}"
