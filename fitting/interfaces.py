r"""What every fit returns: one abstract result and one abstract quality.

`AbstractResult` (names, values, covariance; `value`, `std`, `index`, `correlation`;
`to_json`, `table`) and `AbstractQuality` (`widened`, `std_inflation`, `summary`, `notes`,
`to_json`) are what the sweep, table and closed-loop fits share and what `--summary` and
the CLI read. Concrete results implement the abstract parts, as equinox's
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

    std_inflation: float
    """The factor the std were widened by (1 when not widened): a field of every quality."""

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

    names: tuple[str, ...]
    """The reported quantities, in the order of `values` (a field or a property)."""
    values: np.ndarray
    covariance: np.ndarray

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
        return float(self.values[self.index(name)])

    def std(self, name: str) -> float:
        i = self.index(name)
        return float(math.sqrt(max(self.covariance[i, i], 0.0)))

    def correlation(self) -> np.ndarray:
        d = np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.covariance / np.outer(d, d)
