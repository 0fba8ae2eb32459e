"""The outcome of a fit: values, standard deviations, covariance, and the `gyrojax-fit/1` JSON."""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from gyrojax.params import DriveMode

from .interfaces import AbstractQuality, AbstractResult
from .parameters import ParameterReference, ParameterSpace

__all__ = ["FIT_FORMAT", "FitResult", "format_table"]

FIT_FORMAT = "gyrojax-fit/1"


@dataclass(frozen=True)
class FitResult(AbstractResult):
    """One fitted recording.

    **Arguments:**

    - `model`: `"time-domain"` or `"steady-state"`.
    - `space`: the fitted `ParameterSpace`; it names the reported quantities
      (`names`: `space.reported_names`, offsets included only when fitted) and gives
      their units and formats.
    - `values`, `covariance`: the reported quantities and their joint covariance.
    - `converged`, `iterations`: solver outcome.
    - `residual_rms`: RMS of data − model over the $D_I$, $D_Q$ rows, LSB (without the
      spikes a robust fit left out).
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
    - `quality`: the goodness of fit, an `AbstractQuality` (the time-domain fit's
      `fitting.quality.FitQuality`: whiteness, noise level, spikes, the std's widening;
      the closed-loop fit's `ClosedLoopQuality`; `None` for the steady-state baseline).
      Where the std are widened, `covariance` is the widened one.
    """

    model: str
    space: ParameterSpace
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
    quality: AbstractQuality | None = field(default=None, compare=False)

    @classmethod
    def from_theta(
        cls,
        *,
        model: str,
        theta,
        theta_cov,
        ref: ParameterReference,
        sample_rate_hz: float,
        space: ParameterSpace,
        **kw,
    ) -> FitResult:
        """The result at the parameter vector `theta` of `space` with covariance `theta_cov`.

        **Arguments:**

        - `model`: `"time-domain"` or `"steady-state"`.
        - `theta`, `theta_cov`: the solution and its covariance in $\\theta$.
        - `ref`: the `ParameterReference` of $\\theta$.
        - `sample_rate_hz`: the controller's rate (for the phase delay).
        - `space`: the `ParameterSpace` of $\\theta$.
        - `**kw`: the remaining fields of `FitResult`.
        """
        values, cov = space.reported_covariance(theta, theta_cov, ref, sample_rate_hz)
        device, offsets = space.to_device(jnp.asarray(theta), ref)
        return cls(
            model=model,
            space=space,
            values=values,
            covariance=cov,
            device=jax.tree_util.tree_map(lambda x: jnp.asarray(float(x)), device),
            offsets=np.asarray(offsets),
            **kw,
        )

    @property
    def names(self) -> tuple[str, ...]:
        """The reported quantities, in the order of `values` (`space.reported_names`)."""
        return self.space.reported_names

    @property
    def fixed(self) -> dict:
        """Nothing is held in a sweep or closed-loop fit."""
        return {}

    def summary_name(self, quantity: str) -> str | None:
        return quantity if quantity in self.names else None

    def to_json(self) -> dict:
        """The `gyrojax-fit/1` object of docs/design.md §5 (plus covariance and noise)."""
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
            "quality": None if self.quality is None else self.quality.to_json(),
        }

    def table(self, truth: dict | None = None) -> str:
        """A short text table: name, unit, value and its ±1σ (one standard deviation), and
        truth, error and error/std when known; a last line when the std are widened."""
        columns = [("value", 20), ("±1σ", 11)]
        if truth:
            columns += [("truth", 20), ("error", 11), ("err/std", 8)]
        rows = []
        for n in self.names:
            fmt = self.space.quantity(n).fmt
            v, s = self.value(n), self.std(n)
            row = [f"{v:{fmt}}", f"{s:.3g}"]
            if truth and n in truth:
                t = float(truth[n])
                err = v - t
                z = err / s if s > 0 else float("inf")
                row += [f"{t:{fmt}}", f"{err:.3g}", f"{z:.2f}"]
            rows.append((n, row))
        text = format_table(self.space, columns, rows)
        q = self.quality
        if q is not None and q.widened:
            text += f"\n±1σ widened ×{q.std_inflation:.3g}: {q.widening_reason} (see the notes)"
        return text


def format_table(space: ParameterSpace, columns, rows) -> str:
    """A text table of reported quantities: name, unit, then right-aligned columns.

    **Arguments:**

    - `space`: the `ParameterSpace` that gives each row's unit.
    - `columns`: `(title, width)` of the value columns.
    - `rows`: `(name, cells)` per row; a row may have fewer cells than columns.

    **Returns:** the table, one line per row after the header.
    """
    widths = [w for _, w in columns]
    head = f"{'parameter':<16} {'unit':<12} " + " ".join(f"{t:>{w}}" for t, w in columns)
    lines = [head]
    for name, cells in rows:
        unit = space.quantity(name).unit or "-"
        body = " ".join(f"{c:>{w}}" for c, w in zip(cells, widths, strict=False))
        lines.append(f"{name:<16} {unit:<12} {body}")
    return "\n".join(lines)
