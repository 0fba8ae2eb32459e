r"""What every fit returns: one abstract result and one abstract quality.

`AbstractResult` (`model`, names, values, covariance, `fixed`, `quality`, `notes`, `wall_s`;
`value`, `std`, `index`, `correlation`, `summary_name`; `to_json`, `table`) and
`AbstractQuality` (`widened`, `widening_reason`, `flags`, `std_inflation`, `chi2_dof`,
`summary`, `notes`, `to_json`) are what the sweep, table and closed-loop fits share and
what `--summary` and the CLI read. Concrete results implement the abstract parts, as equinox's
abstract-or-final rule asks: they are never subclassed further. docs/design.md §6.
"""

from __future__ import annotations

import abc
import math

import numpy as np

__all__ = ["AbstractQuality", "AbstractResult"]


class AbstractQuality(abc.ABC):
    """A fit's goodness of fit, and how it widened the std."""

    @property
    @abc.abstractmethod
    def widened(self) -> bool:
        """Whether the reported std are widened for a misfit."""

    @property
    @abc.abstractmethod
    def widening_reason(self) -> str:
        """Why the std are widened, in a few words (for the result's table)."""

    flags: tuple[str, ...]
    """Short names of what widened the std (empty when not widened): a field or property
    of every quality."""
    std_inflation: float
    """The factor the std were widened by (1 when not widened): a field of every quality."""
    chi2_dof: float | None
    """The misfit statistic over its degrees of freedom against the fit's noise reference
    (None where the fit has none): a field or property of every quality."""

    @abc.abstractmethod
    def summary(self) -> str:
        """One line for a person."""

    @abc.abstractmethod
    def notes(self) -> tuple[str, ...]:
        """Remarks a result carries (empty when all is well)."""

    @abc.abstractmethod
    def to_json(self) -> dict:
        """The JSON object of this quality."""


class AbstractResult(abc.ABC):
    """Fitted quantities with their joint covariance.

    Concrete results provide `names`, `values`, `covariance`, `to_json` and `table`; the
    accessors are shared here (one implementation).
    """

    model: str
    """The model's name, as in the JSON (`time-domain`, `response-table`, ...)."""
    names: tuple[str, ...]
    """The reported quantities, in the order of `values` (a field or a property)."""
    values: np.ndarray
    covariance: np.ndarray
    quality: AbstractQuality | None
    notes: tuple[str, ...]
    wall_s: float
    fixed: dict
    """Quantities held at a value rather than fitted (`value` gives it, `std` 0): a field
    or property of every result, empty where nothing is held."""

    @abc.abstractmethod
    def summary_name(self, quantity: str) -> str | None:
        """The name under which this result reports a sweep quantity (`f_hz`, `Q`,
        `loop_delay_s`, `gain`, `phase_delay_deg`: the `--summary` columns), or None."""

    @abc.abstractmethod
    def to_json(self) -> dict:
        """The result's JSON document (`gyrojax-fit/1`)."""

    @abc.abstractmethod
    def table(self, truth: dict | None = None) -> str:
        """A text table, with the truth beside the values when known."""

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"fit result has no parameter {name!r} (has {self.names})") from None

    def value(self, name: str) -> float:
        if name not in self.names and name in self.fixed:
            return float(self.fixed[name])
        return float(self.values[self.index(name)])

    def std(self, name: str) -> float:
        if name not in self.names and name in self.fixed:
            return 0.0
        i = self.index(name)
        return float(math.sqrt(max(self.covariance[i, i], 0.0)))

    def correlation(self) -> np.ndarray:
        d = np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.covariance / np.outer(d, d)
