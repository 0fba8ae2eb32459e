r"""Goodness of fit of a time-domain sweep fit: whiteness, noise level, spikes, widened std.

`assess` reports, for every fit (`FitQuality`): the Ljung–Box whiteness of the whitened
residual (the flag), its level against a stated ADC noise, the widened covariance when
the residual is not white (`discrepancy_inflation`: statistical std and a bound on the
misfit's bias in quadrature), and isolated spikes (`find_outliers`, the additive-outlier
test with a Bonferroni bound), reported by CSV line; `fit_sweep(robust=True)` profiles
the spikes out.

Public names: `assess`, `FitQuality`, `discrepancy_inflation`, `find_outliers`,
`WHITENESS_LAGS`, `ALPHA`, `OUTLIER_ALPHA`.

docs/design.md §11 ("Goodness of fit") derives each test and says why the widening is not
a HAC sandwich.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal
import scipy.special
import scipy.stats

from .covariance import robust_sigma
from .interfaces import AbstractQuality
from .whitening import whiten_rows

__all__ = [
    "ALPHA",
    "CHANNELS",
    "MAX_OUTLIERS",
    "OUTLIER_ALPHA",
    "WHITENESS_LAGS",
    "WHITE_REFERENCE",
    "FitQuality",
    "Outlier",
    "assess",
    "coloured_energy",
    "csv_row",
    "discrepancy_inflation",
    "find_outliers",
    "ljung_box",
    "lpf_peak_gain",
    "noise_chi2",
    "outlier_threshold",
]

ALPHA = 1e-3
"""False-alarm probability of the whiteness test (and of the noise-level test) per fit."""

WHITENESS_LAGS = 20
"""Lags $1..K$ of the Ljung–Box statistic (a misfit smooth over rows shows at all of them)."""

OUTLIER_ALPHA = 1e-3
"""Family-wise false-alarm probability of the spike test over all entries of a recording."""

WHITE_REFERENCE = 0.1
r"""A whitener with a floor (`fitting.whitening.FIT_FLOOR`) leaves pure noise white only to
within its deficit $N - N_\mathrm{eff}$ (the floor band's missing variance), which biases
each $\rho_k$ by up to $(N - N_\mathrm{eff})/N$ and the Ljung–Box $Q$ by up to
$K(N - N_\mathrm{eff})^2/N$: the test is run where the deficit is below this many
$\sqrt N$ (a bias of at most 1 % of $K$), and skipped otherwise (0.17 N and 0.04 N in
`tests/test_fit_robustness.py`)."""

MAX_OUTLIERS = 16
"""Most spikes sought (and masked by a robust fit); more is not 'isolated spikes'."""

CHANNELS = ("d_i", "d_q")
"""The recording's columns of the residual's two channels."""

_MAX_IMPULSE = 2_000_000  # longest impulse response summed for lpf_peak_gain
_EXACT_IMPULSES = 64  # rows from the start whose impulse response norm is computed exactly


def csv_row(index: int) -> int:
    """The CSV line of data row `index` (0-based): index + 2, the header being line 1."""
    return int(index) + 2


# --- whiteness, noise level, widening ------------------------------------------------


def ljung_box(white, lags: int = WHITENESS_LAGS):
    r"""Autocorrelation and Ljung–Box test of a whitened residual, channels independent.

    **Arguments:**

    - `white`: shape (rows, channels).
    - `lags`: $K$ (capped at rows − 1).

    **Returns:** `(rho, q, dof, p_value)`: $\rho_{k,c}$ (K, channels), $Q$ summed over the
    channels, its degrees of freedom $K \cdot$ channels and the $\chi^2$ upper tail.
    """
    w = np.asarray(white, dtype=np.float64)
    n = w.shape[0]
    k = max(1, min(int(lags), n - 1))
    c0 = np.sum(w * w, axis=0)
    c0 = np.where(c0 > 0, c0, 1.0)
    rho = np.array([np.sum(w[j:] * w[:-j], axis=0) / c0 for j in range(1, k + 1)])
    q = float(n * (n + 2) * np.sum(rho**2 / (n - np.arange(1, k + 1))[:, None]))
    dof = k * w.shape[1]
    return rho, q, dof, float(scipy.stats.chi2.sf(q, dof))


def coloured_energy(white) -> float:
    r"""$E = \max(0, \sum_c\sum_t w_{t,c}w_{t+1,c})$: the residual's energy that is not white.

    Zero on average for white noise (standard deviation $\sigma^2\sqrt{N}$); the energy of a
    misfit that is smooth over a few rows.
    """
    w = np.asarray(white, dtype=np.float64)
    return max(0.0, float(np.sum(w[1:] * w[:-1])))


def noise_chi2(white, dof: float, noise_lsb: float):
    r"""$\chi^2/\nu$ of the whitened residual against a stated ADC noise, and its p-value.

    **Arguments:**

    - `white`: the whitened residual, LSB.
    - `dof`: $\nu$, entries less fitted parameters.
    - `noise_lsb`: $\sigma_0$ per controller sample (quantisation included), > 0.

    **Returns:** `(chi2_per_dof, p_value)`, the p-value of an excess ($\chi^2_\nu$ upper tail).
    """
    chi2 = float(np.sum(np.square(white))) / noise_lsb**2
    return chi2 / dof, float(scipy.stats.chi2.sf(chi2, dof))


def discrepancy_inflation(energy: float, sigma: float, n_params: int) -> float:
    r"""Std factor $\sqrt{1 + \kappa E/\hat\sigma^2}$, $\kappa = p$ (module docstring, item 3)."""
    if not (sigma > 0 and math.isfinite(sigma)):
        return 1.0
    return math.sqrt(1.0 + n_params * energy / sigma**2)


# --- spikes ----------------------------------------------------------------------


class Outlier(NamedTuple):
    """One isolated spike: data `index` (0-based row), `channel` (0: d_i, 1: d_q), its
    additive-outlier statistic `|z|` and its size in the data, `size_lsb` (data − model)."""

    index: int
    channel: int
    z: float
    size_lsb: float

    @property
    def row(self) -> int:
        """The CSV line (index + 2)."""
        return csv_row(self.index)

    @property
    def column(self) -> str:
        return CHANNELS[self.channel]

    def to_json(self) -> dict:
        return {
            "row": self.row,
            "column": self.column,
            "z": float(self.z),
            "size_lsb": float(self.size_lsb),
        }


def outlier_threshold(n_entries: int, alpha: float = OUTLIER_ALPHA) -> float:
    """Bonferroni bound $\\Phi^{-1}(1 - \\alpha/2N)$ on $|z|$ over `n_entries` entries."""
    return float(-scipy.special.ndtri(alpha / (2.0 * max(1, n_entries))))


@eqx.filter_jit
def _whiten_transpose(whitener, white):
    return jax.linear_transpose(whitener.whiten, white)(white)[0]


def impulse_norms(whitener) -> np.ndarray:
    r"""$\lVert u_t\rVert = \lVert We_t\rVert$ for every row $t$ (one channel).

    Exact for the first rows (a batch of impulses); from there the Kalman gains are
    stationary and $u_t$ is the stationary impulse response $h$ truncated by the end of
    the recording, $\lVert u_t\rVert^2 = \sum_{k < \text{rows} - t} h_k^2$.
    """
    n = whitener.n_rows
    m = min(n, _EXACT_IMPULSES + 1)
    eye = np.zeros((n, m))
    eye[np.arange(m), np.arange(m)] = 1.0
    u = np.asarray(whiten_rows(whitener, jnp.asarray(eye)))
    norms2 = np.empty(n)
    norms2[:m] = np.sum(u**2, axis=0)
    if n > m:
        h2 = u[m - 1 :, m - 1] ** 2  # impulse response from row m - 1, length n - m + 1
        tail = np.cumsum(h2[::-1])[::-1]  # tail[j] = sum_{k >= j} h2[k]
        total = tail[0]
        # u_t for t >= m: sum of h2[:n - t] = total - tail[n - t]  (tail has n - m + 1 entries)
        norms2[m:] = total - tail[n - np.arange(m, n)]
    return np.sqrt(norms2)


def _impulse(whitener, index: int, channel: int) -> np.ndarray:
    e = np.zeros((whitener.n_rows, 2))
    e[index, channel] = 1.0
    return np.asarray(whiten_rows(whitener, jnp.asarray(e)))


def find_outliers(
    whitener,
    white,
    *,
    alpha: float = OUTLIER_ALPHA,
    max_outliers: int = MAX_OUTLIERS,
):
    r"""Isolated spikes in the rows, from the whitened residual (module docstring, item 4).

    **Arguments:**

    - `whitener`: the `RowNoiseWhitener` that whitened the residual.
    - `white`: the whitened residual model − data, (rows, 2), LSB.
    - `alpha`: family-wise false-alarm probability.
    - `max_outliers`: most spikes sought.

    **Returns:** `(outliers, basis, more)`: the `Outlier`s (largest first), an orthonormal
    basis of their whitened impulse responses, shape (rows · 2, len(outliers)) in the
    layout of the flattened residual, and whether more entries than `max_outliers` were
    beyond the bound.
    """
    w0 = np.asarray(white, dtype=np.float64)
    rows = w0.shape[0]
    flat0 = w0.reshape(-1)
    scale = robust_sigma(flat0)
    if not (scale > 0 and math.isfinite(scale)):
        return (), np.zeros((flat0.size, 0)), False
    norms = impulse_norms(whitener)
    thr = outlier_threshold(flat0.size, alpha)
    w = w0.copy()
    found: list[tuple[int, int, float]] = []
    cols: list[np.ndarray] = []
    units: list[np.ndarray] = []
    more = False
    while True:
        z = np.asarray(_whiten_transpose(whitener, jnp.asarray(w))) / (scale * norms[:, None])
        for i, c, _ in found:
            z[i, c] = 0.0
        i, c = np.unravel_index(int(np.argmax(np.abs(z))), z.shape)
        if not abs(z[i, c]) > thr:
            break
        if len(found) == max_outliers:
            more = True
            break
        found.append((int(i), int(c), float(abs(z[i, c]))))
        u = _impulse(whitener, int(i), int(c)).reshape(-1)
        units.append(u)
        q = u.copy()
        for prev in cols:
            q -= prev * (prev @ q)
        q /= np.linalg.norm(q)
        cols.append(q)
        flat = w.reshape(-1)
        w = (flat - q * (q @ flat)).reshape(rows, 2)
    if not found:
        return (), np.zeros((flat0.size, 0)), more
    U = np.stack(units, axis=1)
    amp = np.linalg.lstsq(U, flat0, rcond=None)[0]  # residual = model - data: spike = -amp
    outliers = tuple(Outlier(i, c, z, -float(a)) for (i, c, z), a in zip(found, amp, strict=True))
    return outliers, np.stack(cols, axis=1), more


def lpf_peak_gain(sos) -> float:
    r"""$\lVert h\rVert_1$ of an LPF: the largest $|y|$ it can output for $|x| \le 1$.

    The demodulated rows are the LPF of the ADC reading times a unit sine, so
    $|D| \le 2^{b-1}\lVert h\rVert_1$ (1.09 for a 2nd-order Butterworth, 1.90 for 12th);
    summed over the impulse response until it has decayed to round-off.
    """
    sos = np.asarray(sos, dtype=np.float64)
    radius = max(float(np.max(np.abs(np.roots(s[3:])), initial=0.0)) for s in sos)
    n = 16 if radius <= 0.0 else int(40.0 / max(1e-300, -math.log(radius))) + 16
    if n > _MAX_IMPULSE:
        # A cutoff this far below the sample rate: the analog prototype's norm (the digital
        # filter's tends to it as cutoff/rate -> 0), from the same design at 1e-3.
        order = int(np.sum(np.where(sos[:, 5] == 0, 1, 2)))  # a first-order section has a2 = 0
        return lpf_peak_gain(scipy.signal.butter(order, 1e-3, fs=1.0, output="sos"))
    x = np.zeros(n)
    x[0] = 1.0
    return float(np.sum(np.abs(scipy.signal.sosfilt(sos, x))))


# --- the report ------------------------------------------------------------------


@dataclass(frozen=True)
class FitQuality(AbstractQuality):
    r"""Goodness of fit of one time-domain fit (module docstring).

    **Arguments:**

    - `autocorrelation`: $\rho_{k,c}$, shape (K, 2); `ljung_box`, `ljung_box_dof`,
      `ljung_box_p`: the whiteness test.
    - `stated_noise_lsb`: $\sigma_0$ the noise level is tested against (quantisation
      included), or None; `chi2_dof`, `chi2_p`: $\chi^2/\nu$ against it and its p-value.
    - `sigma_lsb`: the fit's $\hat\sigma$; `dof`: $\nu$.
    - `coloured_chi2`: $E/\hat\sigma^2$, the residual's non-white energy in units of
      $\hat\sigma^2$.
    - `std_inflation`: the factor the reported std carry (1 when white).
    - `n_params`: $p$ ($\kappa$ of the widening).
    - `outliers`: the isolated spikes (`Outlier`); `more_outliers`: more than
      `MAX_OUTLIERS` entries were beyond `outlier_z`, the bound on $|z|$.
    - `robust`: the spikes were profiled out of the fit (`fit_sweep(robust=True)`).
    - `whiteness_tested`: False where the whitener's floor (`fitting.whitening`) makes the
      whitened noise itself coloured beyond what the test tolerates (`WHITE_REFERENCE`):
      then nothing is flagged or widened.
    """

    autocorrelation: np.ndarray
    ljung_box: float
    ljung_box_dof: int
    ljung_box_p: float
    sigma_lsb: float
    dof: float
    coloured_chi2: float
    std_inflation: float
    n_params: int
    stated_noise_lsb: float | None = None
    chi2_dof: float | None = None
    chi2_p: float | None = None
    outliers: tuple[Outlier, ...] = ()
    more_outliers: bool = False
    outlier_z: float = float("inf")
    robust: bool = False
    whiteness_tested: bool = True
    alpha: float = ALPHA
    lags: int = field(init=False)

    def __post_init__(self):
        object.__setattr__(self, "lags", int(np.shape(self.autocorrelation)[0]))

    @property
    def white(self) -> bool:
        """The residual passed the whiteness test (True where it was not tested)."""
        return not (self.whiteness_tested and self.ljung_box_p < self.alpha)

    @property
    def exceeds_noise(self) -> bool:
        """The residual is significantly above the stated ADC noise (None: not stated)."""
        return self.chi2_p is not None and self.chi2_p < self.alpha

    @property
    def widened(self) -> bool:
        return self.std_inflation > 1.0

    widening_reason = "the residual is not white"

    @property
    def flags(self) -> tuple[str, ...]:
        return ("not-white",) if self.widened else ()

    def summary(self) -> str:
        """One line: whiteness, noise level, spikes, widening."""
        rho1 = ", ".join(f"{r:.3f}" for r in self.autocorrelation[0])
        verdict = "NOT white" if not self.white else "white"
        if not self.whiteness_tested:
            verdict = "not tested for whiteness (floored whitener)"
        parts = [
            f"quality: residual {verdict} (Ljung–Box "
            f"Q = {self.ljung_box:.4g} over lags 1–{self.lags} of d_i, d_q, "
            f"p = {self.ljung_box_p:.2g}; lag-1 autocorrelation {rho1})"
        ]
        if self.chi2_dof is not None:
            parts.append(
                f"χ²/dof = {self.chi2_dof:.4g} against the stated ADC noise "
                f"{self.stated_noise_lsb:.4g} LSB (p = {self.chi2_p:.2g})"
            )
        if self.outliers:
            parts.append(f"{len(self.outliers)}{'+' if self.more_outliers else ''} spike(s)")
        parts.append(f"std ×{self.std_inflation:.3g}" if self.widened else "std not widened")
        return "; ".join(parts)

    def notes(self) -> tuple[str, ...]:
        """The result's remarks on mismatch and spikes (warnings for a person)."""
        out = []
        if not self.white:
            if self.widened:
                then = (
                    f"every std is widened ×{self.std_inflation:.3g} to bound the misfit's "
                    f"bias (fitting.quality)"
                )
            else:
                then = "its non-white part is not smooth over rows: the std are not widened"
            cause = (
                "the spikes below"
                if self.outliers and not self.robust
                else "a drift, an offset or feedthrough (fit_offsets, CLI --offsets), an LPF "
                "or stimulus other than the sidecar's, a nonlinearity"
            )
            out.append(
                f"the residual is not white at the noise level (Ljung–Box p = "
                f"{self.ljung_box_p:.2g}, lag-1 autocorrelation "
                f"{', '.join(f'{r:.3f}' for r in self.autocorrelation[0])}): the model "
                f"does not describe the recording to within its noise ({cause}); {then}"
            )
        if self.exceeds_noise:
            out.append(
                f"the residual exceeds the stated ADC noise {self.stated_noise_lsb:.4g} LSB: "
                f"χ²/dof = {self.chi2_dof:.4g} (p = {self.chi2_p:.2g}); the std use the "
                f"fitted {self.sigma_lsb:.4g} LSB"
            )
        if self.outliers:
            shown = ", ".join(
                f"{o.row} ({o.column}, {o.size_lsb:+.4g} LSB, z = {o.z:.3g})"
                for o in self.outliers[:8]
            )
            if len(self.outliers) > 8 or self.more_outliers:
                shown += ", ..."
            one = len(self.outliers) == 1 and not self.more_outliers
            which = f"row {shown} is an isolated spike" if one else f"rows {shown} are spikes"
            if self.robust:
                out.append(
                    f"{which} beyond {self.outlier_z:.3g} σ of the additive-outlier test; "
                    f"left out of the fit (robust)"
                )
            else:
                out.append(
                    f"{which} beyond {self.outlier_z:.3g} σ of the additive-outlier test: "
                    f"{'it inflates' if one else 'they inflate'} the residual σ and every "
                    f"std; check {'it' if one else 'them'}, or fit with robust=True "
                    f"(CLI --robust)"
                )
        if self.more_outliers and self.robust:
            out.append(
                f"more than {MAX_OUTLIERS} entries lie beyond the spike bound: the residual "
                f"is not a few isolated spikes, only the largest {MAX_OUTLIERS} were left out"
            )
        return tuple(out)

    def to_json(self) -> dict:
        """The `quality` block of `gyrojax-fit/1`."""
        noise = None
        if self.chi2_dof is not None:
            noise = {
                "stated_noise_lsb": float(self.stated_noise_lsb),
                "chi2_dof": float(self.chi2_dof),
                "dof": float(self.dof),
                "p_value": float(self.chi2_p),
                "exceeds": bool(self.exceeds_noise),
            }
        return {
            "white": bool(self.white),
            "whiteness_tested": bool(self.whiteness_tested),
            "alpha": float(self.alpha),
            "ljung_box": {
                "lags": self.lags,
                "q": float(self.ljung_box),
                "dof": int(self.ljung_box_dof),
                "p_value": float(self.ljung_box_p),
            },
            "autocorrelation": {
                ch: [float(v) for v in self.autocorrelation[:, i]] for i, ch in enumerate(CHANNELS)
            },
            "noise": noise,
            "sigma_lsb": float(self.sigma_lsb),
            "coloured_chi2": float(self.coloured_chi2),
            "std_inflation": float(self.std_inflation),
            "std_method": "discrepancy bound, kappa = p" if self.widened else None,
            "outliers": [o.to_json() for o in self.outliers],
            "more_outliers": bool(self.more_outliers),
            "outlier_threshold_z": float(self.outlier_z),
            "robust": bool(self.robust),
        }


def assess(
    white,
    *,
    sigma: float,
    dof: float,
    n_params: int,
    stated_noise_lsb: float | None = None,
    outliers: tuple[Outlier, ...] = (),
    more_outliers: bool = False,
    outlier_z: float = float("inf"),
    robust: bool = False,
    reference_deficit: float = 0.0,
) -> FitQuality:
    """The `FitQuality` of a whitened residual (module docstring).

    **Arguments:**

    - `white`: the whitened residual, (rows, 2), LSB (spikes profiled out when robust).
    - `sigma`, `dof`: the fit's $\\hat\\sigma$ and $\\nu$.
    - `n_params`: fitted parameters $p$ (the resonator's and the offsets, not the spikes).
    - `stated_noise_lsb`: the ADC noise to test the level against (quantisation
      included), or None.
    - `outliers`, `more_outliers`, `outlier_z`, `robust`: from `find_outliers`.
    - `reference_deficit`: entries less the whitener's effective entries (its floor's
      share of the noise, `RowNoiseWhitener.degrees_of_freedom`); beyond
      `WHITE_REFERENCE` × √entries the whiteness is not tested.
    """
    w = np.asarray(white, dtype=np.float64)
    rho, q, q_dof, p = ljung_box(w)
    tested = reference_deficit <= WHITE_REFERENCE * math.sqrt(w.size)
    energy = coloured_energy(w)
    coloured = energy / sigma**2 if sigma > 0 else 0.0
    chi2_dof = chi2_p = None
    if stated_noise_lsb is not None and stated_noise_lsb > 0:
        chi2_dof, chi2_p = noise_chi2(w, dof, stated_noise_lsb)
    white_ok = not (tested and p < ALPHA)
    inflation = 1.0 if white_ok else discrepancy_inflation(energy, sigma, n_params)
    return FitQuality(
        autocorrelation=rho,
        ljung_box=q,
        ljung_box_dof=q_dof,
        ljung_box_p=p,
        sigma_lsb=float(sigma),
        dof=float(dof),
        coloured_chi2=float(coloured),
        std_inflation=float(inflation),
        n_params=int(n_params),
        stated_noise_lsb=None if chi2_dof is None else float(stated_noise_lsb),
        chi2_dof=chi2_dof,
        chi2_p=chi2_p,
        outliers=tuple(outliers),
        more_outliers=bool(more_outliers),
        outlier_z=float(outlier_z),
        robust=bool(robust),
        whiteness_tested=bool(tested),
    )
