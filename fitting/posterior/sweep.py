r"""Posterior of the resonator and the loop phase delay from one sweep (emcee).

The likelihood is exact through `RowNoiseWhitener`,
$\log p = -M\log\sigma - S(\theta)/2\sigma^2$, with $S$ evaluated by the quartic
`fitting.posterior.surrogate.QuadraticSurrogate` and checked against the exact chain at posterior
draws (above `MAX_SURROGATE_ERROR_NATS` an error). Priors are flat in the sampling
coordinates and declared with their parameters (`fitting.parameters`); the chain needs
50 integrated autocorrelation times; HDF5 chain files carry a `chain_fingerprint` and are
resumed only for the same target.

Public names: `sweep_posterior`, `PosteriorResult`, `SweepPosterior`, `chain_fingerprint`,
`MAX_SURROGATE_ERROR_NATS`, `MIN_AUTOCORR_TIMES`.

docs/design.md §11 ("The posterior"): priors, chain length, calibration; §5 the JSON.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from gyrojax.errors import ChainNotConverged, ConfigError, SurrogateMismatch
from gyrojax.io import SweepRecording, sidecar_from_config

from ..parameters import NOISE, ParameterReference, ParameterSpace, PriorContext
from ..result import FitResult, format_table
from ..sweep.fit import TimeDomainFitter, TimeDomainProblem, fit_sweep
from ..sweep.model import recording_rows
from .sampling import (
    ChainDiagnostics,
    diagnose,
    format_at_spread,
    format_spread,
    open_backend,
    read_chain_fingerprint,
    run_ensemble,
    summarize,
)
from .surrogate import (
    QuadraticSurrogate,
    SurrogateCheck,
    check_surrogate,
    expand_residual,
)

__all__ = [
    "POSTERIOR_FORMAT",
    "PosteriorResult",
    "SweepPosterior",
    "chain_fingerprint",
    "sweep_posterior",
]

POSTERIOR_FORMAT = "gyrojax-posterior/1"
MAX_SURROGATE_ERROR_NATS = 0.1
"""Largest log-likelihood error of the fast model at posterior draws that is accepted."""
MIN_AUTOCORR_TIMES = 50.0
CHAIN_FINGERPRINT = "gyrojax-chain/1"
"""Version of what `chain_fingerprint` hashes; a change refuses older chain files."""


class SweepPosterior:
    """Log-posterior of one sweep in sampling coordinates $x = [\\theta, \\log\\sigma]$.

    $\\theta$ is the O(1) parameter vector of `fitting.parameters` about the least-squares
    solution (`ref`), so $\\hat\\theta$ is (0, 0, τ̂ µs, 0[, offsets]); `space` is the
    fit's `ParameterSpace` and `sampling_space` the same followed by $\\log\\sigma$
    (`ParameterSpace.with_noise`), which holds the priors.

    **Arguments:**

    - `recording`: the sweep.
    - `fit`: its time-domain least-squares `FitResult` (from `fit_sweep`).
    - `fitter`: the `TimeDomainFitter` of its configuration (reused if given).
    """

    def __init__(self, recording: SweepRecording, fit: FitResult, fitter=None):
        cfg = recording.config
        self.recording = recording
        self.fit = fit
        self.fitter = TimeDomainFitter(cfg) if fitter is None else fitter
        self.space = fit.space
        self.sampling_space = self.space.with_noise()
        self.ref = ParameterReference.of(fit.device)
        self.theta_hat = self.space.from_device(fit.device, self.ref, fit.offsets)
        p = self.theta_hat.shape[0]
        data = recording_rows(recording)
        self.problem = TimeDomainProblem(
            model=self.fitter.model,
            whitener=self.fitter.whitener,
            data=jnp.asarray(data),
            ref=self.ref,
            theta0=self.theta_hat,
            scale=jnp.ones(p),
            space=self.space,
        )
        st = cfg.stimulus
        context = PriorContext(
            sweep_start_hz=st.start_hz,
            sweep_stop_hz=st.stop_hz,
            max_loop_delay_s=self.fitter.model.max_loop_delay_s,
            max_abs_data_lsb=float(np.max(np.abs(data))),
        )
        self.lower, self.upper = self.sampling_space.prior_bounds(self.ref, context)
        self.names = self.sampling_space.coordinates
        self.expansion = None
        self.surrogate: QuadraticSurrogate | None = None

    @property
    def fit_offsets(self) -> bool:
        return self.space.has_offsets

    @property
    def n_dim(self) -> int:
        return self.lower.shape[0]

    def build_surrogate(self) -> QuadraticSurrogate:
        # A bound method of the (equinox) problem: compiled once per sweep configuration.
        self.expansion = expand_residual(self.problem.residual_theta, self.theta_hat)
        self.surrogate = QuadraticSurrogate.from_expansion(self.expansion)
        return self.surrogate

    def log_prob_fn(self):
        """Log-posterior over (walkers, dims), one jitted vmapped call (emcee `vectorize`)."""
        sur = self.surrogate if self.surrogate is not None else self.build_surrogate()
        lo = jnp.asarray(self.lower)
        hi = jnp.asarray(self.upper)
        m = jnp.asarray(self.effective_residuals, dtype=jnp.float64)
        return lambda x: _log_prob_batch(sur, lo, hi, x, m)

    @property
    def effective_residuals(self) -> float:
        r"""The count $m$ in $-m\log\sigma$: whitened entries, or with the whitener's floor
        (`fitting.whitening.FIT_FLOOR`) their expected $\sum w^2/\sigma^2$, so that the noise
        level is not biased low by the floor's extra modelled variance."""
        return float(self.fitter.whitener.degrees_of_freedom(2))

    def initial_walkers(self, n_walkers: int, seed: int) -> np.ndarray:
        """Walkers drawn from the Laplace approximation at the least-squares solution."""
        sur = self.surrogate if self.surrogate is not None else self.build_surrogate()
        m = self.effective_residuals
        p = self.theta_hat.shape[0]
        sigma2 = float(sur.s0) / (m - p)
        cov = sigma2 * np.linalg.inv(np.asarray(sur.B))
        rng = np.random.default_rng(seed)
        theta = rng.multivariate_normal(np.asarray(self.theta_hat), cov, size=n_walkers)
        log_sigma = 0.5 * math.log(sigma2) + rng.normal(size=n_walkers) / math.sqrt(2 * m)
        x = np.concatenate([theta, log_sigma[:, None]], axis=1)
        return np.clip(x, self.lower, self.upper)

    def physical(self, x: np.ndarray) -> np.ndarray:
        """Samples in sampling coordinates -> columns of `physical_names`."""
        fs = self.recording.config.sample_rate_hz
        p = len(self.space)
        theta = jnp.asarray(x[:, :p])
        reported = np.asarray(jax.vmap(lambda t: self.space.reported(t, self.ref, fs))(theta))
        cols = dict(zip(self.space.reported_names, reported.T, strict=True))
        i_noise = self.sampling_space.index(NOISE.name)
        cols[NOISE.name] = NOISE.to_physical(x[:, i_noise], xp=np)
        return np.stack([cols[n] for n in self.physical_names], axis=1)

    @property
    def physical_names(self) -> tuple[str, ...]:
        """The reported quantities of the samples (`sampling_space.reported_names`)."""
        return self.sampling_space.reported_names


def _digits(values) -> list[str]:
    # 12 significant digits: the same least-squares solution hashes the same even if
    # its last bits move, while any change that matters to the target shows.
    return [f"{float(v):.12g}" for v in np.ravel(np.asarray(values, dtype=float))]


def chain_fingerprint(post: SweepPosterior, n_walkers: int) -> str:
    """SHA-256 of everything that defines the target a chain of `post` samples.

    Hashes the recording's rows (`time_s`, `freq_hz`, `d_i`, `d_q`), its configuration
    (the sidecar regenerated from `config`, without `truth`), the sampling coordinates,
    their reference point and least-squares solution (the chain's coordinates are
    relative to them), the prior bounds and the number of walkers. A chain file is
    resumed only under the same fingerprint.

    **Returns:** the hex digest.
    """
    h = hashlib.sha256()

    def add(tag: str, data: bytes) -> None:
        h.update(tag.encode() + b"\0" + len(data).to_bytes(8, "little") + data)

    rec = post.recording
    add("version", CHAIN_FINGERPRINT.encode())
    for name in ("time_s", "freq_hz", "d_i", "d_q"):
        add(name, np.ascontiguousarray(getattr(rec, name), dtype="<f8").tobytes())
    add("config", json.dumps(sidecar_from_config(rec.config), sort_keys=True).encode())
    ref = post.ref
    settings = {
        "coordinates": list(post.names),
        "reference": _digits([ref.f_hz, ref.Q, ref.gain]),
        "theta_hat": _digits(post.theta_hat),
        "lower": _digits(post.lower),
        "upper": _digits(post.upper),
        "n_walkers": int(n_walkers),
        "likelihood": "second-order expansion about theta_hat",
    }
    add("settings", json.dumps(settings, sort_keys=True).encode())
    return h.hexdigest()


@jax.jit  # called once per half-ensemble step: jax.jit's dispatch, not filter_jit's
def _log_prob_batch(sur: QuadraticSurrogate, lo, hi, x, m):

    def one(x):
        theta, log_sigma = x[:-1], x[-1]
        inside = jnp.all((x >= lo) & (x <= hi))
        s = sur.sum_squares(theta)
        ll = -m * log_sigma - 0.5 * s * jnp.exp(-2.0 * log_sigma)
        return jnp.where(inside, ll, -jnp.inf)

    return jax.vmap(one)(x)


@dataclass
class PosteriorResult:
    """A sampled posterior: summaries, diagnostics, the surrogate check and the samples.

    **Arguments:**

    - `space`: the sampling `ParameterSpace` (the fit's parameters and $\\log\\sigma$); its
      `reported_names` are `names`, the columns of `samples` and the keys of `summary`.
    - `samples`: the thinned draws after burn-in, in physical units, `(n, len(names))`.
    - `summary`: per name, mean, std and the 5 %, 50 %, 95 % quantiles.
    - `diagnostics`: the chain's `ChainDiagnostics`; `surrogate_check`: the fast
      likelihood against the exact chain.
    - `fit`: the least-squares `FitResult` the chain started from.
    - `input`, `wall_s`, `chain_path`, `truth`, `notes`: provenance.
    """

    space: ParameterSpace
    samples: np.ndarray
    summary: dict
    diagnostics: ChainDiagnostics
    surrogate_check: SurrogateCheck
    fit: FitResult
    input: str
    wall_s: float
    chain_path: str | None = None
    truth: dict | None = None
    notes: list = field(default_factory=list)

    @property
    def names(self) -> tuple[str, ...]:
        """The reported quantities, the columns of `samples`."""
        return self.space.reported_names

    @property
    def converged(self) -> bool:
        return self.diagnostics.converged

    def check_converged(self) -> PosteriorResult:
        """This result if its chain converged; else raise `ChainNotConverged`.

        **Raises:** `ChainNotConverged` when the chain is shorter than the required
        number of integrated autocorrelation times.
        """
        if not self.converged:
            d = self.diagnostics
            tau = float(np.max(d.autocorr_time))
            raise ChainNotConverged(
                f"{self.input}: posterior chain not converged: {d.n_steps} steps is fewer "
                f"than {d.min_autocorr_times:g} autocorrelation times ({tau:.1f} steps each); "
                f"run it longer or resume it from its chain file"
            )
        return self

    def column(self, name: str) -> np.ndarray:
        """The draws of the quantity `name` (a column of `samples`)."""
        return self.samples[:, self.names.index(name)]

    def draws(self, names) -> dict[str, np.ndarray]:
        """The draws of several quantities by name (`column` of each)."""
        return {n: self.column(n) for n in names}

    def to_json(self) -> dict:
        return {
            "format": POSTERIOR_FORMAT,
            "parameters": self.summary,
            "converged": self.converged,
            "diagnostics": self.diagnostics.to_json(self.space.coordinates),
            "acceptance_fraction": float(self.diagnostics.acceptance),
            "autocorr_time_max": float(np.max(self.diagnostics.autocorr_time)),
            "ess_min": float(np.min(self.diagnostics.ess)),
            "surrogate_check": {
                "max_loglik_error_nats": self.surrogate_check.max_loglik_error_nats,
                "max_residual_error_sigma": self.surrogate_check.max_residual_error_sigma,
                "points": self.surrogate_check.n_points,
            },
            "least_squares": self.fit.to_json()["parameters"],
            "model": "time-domain (second-order expansion of the exact chain)",
            "input": self.input,
            "chain": self.chain_path,
            "wall_s": self.wall_s,
            "notes": list(self.notes),
        }

    def table(self) -> str:
        """A text table: unit, mean ± std (1σ), the 90 % interval and the truth if known.

        Each row prints its numbers to the digits its spread needs (two significant
        digits of its std, `fitting.posterior.sampling.format_at_spread`), so the 5 % and 95 %
        quantiles differ however narrow the posterior is.
        """
        titles = ["mean ± std (1σ)", "q05", "q95"]
        if self.truth:
            titles += ["truth", "z"]
        rows = []
        for n in self.names:
            s = self.summary[n]
            std = s["std"]
            row = [
                f"{format_at_spread(s['mean'], std)} ± {format_spread(std)}",
                format_at_spread(s["q05"], std),
                format_at_spread(s["q95"], std),
            ]
            if self.truth and n in self.truth:
                t = float(self.truth[n])
                z = (s["mean"] - t) / std if std > 0 else float("inf")
                row += [format_at_spread(t, std), f"{z:.2f}"]
            rows.append((n, row))
        widths = [
            max([len(t)] + [len(r[i]) for _, r in rows if len(r) > i]) for i, t in enumerate(titles)
        ]
        table = format_table(self.space, list(zip(titles, widths, strict=True)), rows)
        return table + "\n(q05, q95: the 5 % and 95 % quantiles, a 90 % credible interval)"


def _check_points(x: np.ndarray, n: int, rng) -> np.ndarray:
    """The `n` draws farthest from the mean (Mahalanobis) plus random ones: the surrogate
    must hold where the posterior reaches, not only near its centre."""
    mu = x.mean(axis=0)
    cov = np.cov(x.T)
    z = np.einsum("ni,ij,nj->n", x - mu, np.linalg.pinv(cov), x - mu)
    far = np.argsort(z)[-(n // 2) :]
    rand = rng.choice(len(x), size=n - len(far), replace=False)
    return x[np.concatenate([far, rand])]


def sweep_posterior(
    recording: SweepRecording,
    *,
    n_walkers: int = 32,
    n_steps: int | None = None,
    max_steps: int = 20_000,
    seed: int = 0,
    chain_path=None,
    fresh: bool = False,
    fit: FitResult | None = None,
    fitter: TimeDomainFitter | None = None,
    progress: bool = False,
    check_points: int = 12,
) -> PosteriorResult:
    """Sample the posterior of f, Q, τ, gain (φe derived) and σ for one sweep.

    **Arguments:**

    - `recording`: the sweep (`gyrojax.io.read_sweep`).
    - `n_walkers`: emcee walkers (≥ 2 × dims).
    - `n_steps`: total chain length; `None` extends it until it spans 50 autocorrelation
      times (at most `max_steps`).
    - `seed`: seeds the initial walkers and emcee.
    - `chain_path`: HDF5 file for the chain; an existing chain of the same target
      (`chain_fingerprint`) is resumed (unless `fresh`). It is written in blocks, at
      little cost in speed (`fitting.posterior.sampling.run_ensemble`).
    - `fresh`: discard an existing `chain_path` and start over.
    - `fit`, `fitter`: a least-squares result / fitter to reuse.
    - `progress`: draw a progress bar on stderr (off unless asked).

    **Returns:** a `PosteriorResult`; a chain that falls short of 50 autocorrelation
    times is returned with `converged` False (`PosteriorResult.check_converged` raises
    `ChainNotConverged` for it).

    **Raises:** `FitError` from the least-squares fit; `SurrogateMismatch` if the fast
    model disagrees with the exact chain; `ConfigError` for too few walkers or a chain
    file of another shape; `RecordingError` naming `chain_path` if it is not a readable
    chain file (checked before the fit) or holds a chain of another target.
    """
    t0 = time.perf_counter()
    if chain_path is not None and not fresh and Path(chain_path).exists():
        read_chain_fingerprint(chain_path)  # an unreadable file fails before the fit
    if fit is None:
        fit = fit_sweep(recording, fitter=fitter)
    post = SweepPosterior(recording, fit, fitter)
    log_prob = post.log_prob_fn()
    if n_walkers < 2 * post.n_dim:
        raise ConfigError(
            f"need at least {2 * post.n_dim} walkers for {post.n_dim} dims, got {n_walkers}"
        )
    p0 = post.initial_walkers(n_walkers, seed)
    fingerprint = None if chain_path is None else chain_fingerprint(post, n_walkers)
    backend = open_backend(
        chain_path, n_walkers, post.n_dim, fresh, fingerprint=fingerprint, of=recording.name
    )
    target = n_steps if n_steps is not None else min(2000, max_steps)
    while True:
        sampler = run_ensemble(log_prob, p0, target, seed, backend=backend, progress=progress)
        diag, samples = diagnose(
            sampler.get_chain(), float(np.mean(sampler.acceptance_fraction)), MIN_AUTOCORR_TIMES
        )
        if n_steps is not None or diag.converged or target >= max_steps:
            break
        # Extend to 10 % beyond 50 autocorrelation times (tau itself is re-estimated).
        tau = float(np.max(diag.autocorr_time))
        target = min(max_steps, max(target + 1, math.ceil(1.1 * MIN_AUTOCORR_TIMES * tau)))
    rng = np.random.default_rng(seed + 7)
    pts = _check_points(samples, min(check_points, len(samples)), rng)
    sigma_hat = float(np.exp(np.median(samples[:, -1])))
    check = check_surrogate(post.expansion, post.problem.residual_theta, pts[:, :-1], sigma_hat)
    if check.max_loglik_error_nats > MAX_SURROGATE_ERROR_NATS:
        raise SurrogateMismatch(
            f"{recording.name}: the fast likelihood differs from the exact chain by "
            f"{check.max_loglik_error_nats:.3g} nats at posterior draws (limit "
            f"{MAX_SURROGATE_ERROR_NATS}); the posterior is too wide for a second-order "
            f"expansion"
        )
    phys = post.physical(samples)
    return PosteriorResult(
        space=post.sampling_space,
        samples=phys,
        summary=summarize(phys, post.physical_names),
        diagnostics=diag,
        surrogate_check=check,
        fit=fit,
        input=recording.name,
        wall_s=time.perf_counter() - t0,
        chain_path=None if chain_path is None else str(chain_path),
        truth=recording.truth,
    )
