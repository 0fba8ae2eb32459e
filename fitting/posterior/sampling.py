"""Ensemble MCMC plumbing: emcee with a jit+vmap log-probability, HDF5 resume, diagnostics.

Nothing here knows about gyroscopes; `fitting.posterior.sweep` supplies the log-probability and
the fingerprint that ties a chain file to the target it was sampled from.

**Chain files.** A chain is kept in emcee's HDF5 layout (group `gyrojax`, readable with
`emcee.backends.HDFBackend(path, name="gyrojax")`). `run_ensemble` samples in memory and
appends the steps to the file in blocks (`BLOCK_STEPS` steps or `BLOCK_SECONDS`, whichever
comes first), one file open per block instead of one per step, so that keeping the chain
costs little sampling speed. The block's rows are written before the step count and the
generator's state, so an interrupted run resumes from the last complete block (an
interrupt of Python, e.g. Ctrl-C, also writes the steps of the unfinished block first);
the resumed chain is step for step the chain of an uninterrupted run.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import emcee
import h5py
import numpy as np
from tqdm import tqdm  # plain text bars: no widget warning in notebooks

from gyrojax.errors import ConfigError, RecordingError

__all__ = [
    "BLOCK_SECONDS",
    "BLOCK_STEPS",
    "CHAIN_GROUP",
    "ChainDiagnostics",
    "diagnose",
    "format_at_spread",
    "open_backend",
    "read_chain_fingerprint",
    "run_ensemble",
    "spread_decimals",
    "summarize",
    "summary_statistics",
]

CHAIN_GROUP = "gyrojax"
"""The HDF5 group of a chain file (emcee's layout inside it)."""
BLOCK_STEPS = 250
"""Steps sampled in memory between two appends to an HDF5 chain file."""
BLOCK_SECONDS = 10.0
"""Longest time between two appends to an HDF5 chain file (slow log-probabilities)."""
FINGERPRINT_ATTR = "gyrojax_fingerprint"
FINGERPRINT_OF_ATTR = "gyrojax_fingerprint_of"
_RETRY = "use --fresh (fresh=True) to discard it, or another --chain path"


@dataclass(frozen=True)
class ChainDiagnostics:
    """What decides whether a chain can be trusted.

    - `acceptance`: mean acceptance fraction over walkers (0.2–0.5 is healthy for the
      stretch move).
    - `autocorr_time`: integrated autocorrelation time per parameter, in steps.
    - `n_steps`: steps in the chain; `converged` iff `n_steps >= min_autocorr_times * max(tau)`.
    - `ess`: effective sample size per parameter, `n_walkers * (n_steps - burn) / tau`.
    - `burn`, `thin`: what `samples` discarded and kept.
    """

    acceptance: float
    autocorr_time: np.ndarray
    n_steps: int
    n_walkers: int
    burn: int
    thin: int
    ess: np.ndarray
    min_autocorr_times: float

    @property
    def converged(self) -> bool:
        return bool(np.all(np.isfinite(self.autocorr_time))) and self.n_steps >= (
            self.min_autocorr_times * float(np.max(self.autocorr_time))
        )

    def to_json(self, names) -> dict:
        return {
            "acceptance_fraction": float(self.acceptance),
            "autocorr_time": {n: float(t) for n, t in zip(names, self.autocorr_time, strict=True)},
            "ess": {n: float(e) for n, e in zip(names, self.ess, strict=True)},
            "n_steps": int(self.n_steps),
            "n_walkers": int(self.n_walkers),
            "burn": int(self.burn),
            "thin": int(self.thin),
            "required_autocorr_times": float(self.min_autocorr_times),
            "converged": self.converged,
        }


# --- chain files --------------------------------------------------------------------


def _one_line(exc: BaseException) -> str:
    return re.sub(r"\s+", " ", str(exc)).strip() or type(exc).__name__


def read_chain_fingerprint(path) -> tuple[int, str | None, str | None]:
    """Check that `path` is a readable chain file and read what identifies its chain.

    **Returns:** `(steps, fingerprint, of)`: the number of stored steps, the fingerprint
    written with the chain (`None` for a chain of an older gyrojax, which wrote none) and
    what it was computed for (a recording's name).

    **Raises:** `RecordingError` naming the file if it is not HDF5, is truncated or
    damaged, or holds no gyrojax chain; the message says to use `--fresh` or another path.
    """
    try:
        if not h5py.is_hdf5(path):
            raise RecordingError(f"{path}: not an HDF5 chain file; {_RETRY}")
        with h5py.File(path, "r") as f:
            if CHAIN_GROUP not in f:
                raise RecordingError(
                    f"{path}: an HDF5 file without a gyrojax chain (no group "
                    f"'{CHAIN_GROUP}'); {_RETRY}"
                )
            g = f[CHAIN_GROUP]
            steps = int(g.attrs["iteration"])
            n_walkers, n_dim = int(g.attrs["nwalkers"]), int(g.attrs["ndim"])
            if g["chain"].shape[0] < steps or g["chain"].shape[1:] != (n_walkers, n_dim):
                raise RecordingError(
                    f"{path}: damaged chain file ({steps} steps recorded, dataset 'chain' "
                    f"of shape {g['chain'].shape}); {_RETRY}"
                )
            if steps:
                g["chain"][steps - 1]  # the last row must be readable (not truncated)
                g["log_prob"][steps - 1]
            fp = g.attrs.get(FINGERPRINT_ATTR)
            of = g.attrs.get(FINGERPRINT_OF_ATTR)
    except RecordingError:
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as e:
        raise RecordingError(
            f"{path}: unreadable chain file, truncated or damaged ({_one_line(e)}); {_RETRY}"
        ) from None
    return steps, None if fp is None else str(fp), None if of is None else str(of)


def _write_fingerprint(path, fingerprint: str | None, of: str | None) -> None:
    if fingerprint is None:
        return
    with h5py.File(path, "a") as f:
        f[CHAIN_GROUP].attrs[FINGERPRINT_ATTR] = fingerprint
        f[CHAIN_GROUP].attrs[FINGERPRINT_OF_ATTR] = "" if of is None else str(of)


def open_backend(
    path,
    n_walkers: int,
    n_dim: int,
    fresh: bool,
    fingerprint: str | None = None,
    of: str | None = None,
) -> emcee.backends.Backend:
    """HDF5 chain store (in memory if `path` is None); keeps an existing chain of the same
    shape and target unless `fresh`.

    **Arguments:**

    - `path`: the chain file, or `None` for a chain in memory.
    - `n_walkers`, `n_dim`: the ensemble's shape.
    - `fresh`: discard whatever is at `path` (the file is removed and written anew).
    - `fingerprint`: a digest of everything that defines the sampled target (data,
      configuration, priors, coordinates, walkers); stored with a new chain and, when
      given, required to match on resume. `of`: what it was computed for (a recording's
      name), for messages.

    **Raises:** `RecordingError` (a `ValueError`) naming the file if it is not a readable
    chain file, or (with `fingerprint`) holds a chain of another target or a chain
    without a fingerprint; `ConfigError` (a `ValueError`) if it holds a chain of another
    shape. Each message says to use `--fresh` or another path.
    """
    if path is None:
        backend = emcee.backends.Backend()
        backend.reset(n_walkers, n_dim)
        return backend
    path = Path(path)
    if fresh and (path.exists() or path.is_symlink()):
        path.unlink()
    steps = 0
    if path.exists():
        steps, stored, stored_of = read_chain_fingerprint(path)
    backend = emcee.backends.HDFBackend(str(path), name=CHAIN_GROUP)
    if steps == 0:
        backend.reset(n_walkers, n_dim)
        _write_fingerprint(path, fingerprint, of)
        return backend
    if fingerprint is not None and stored is None:
        raise RecordingError(
            f"{path}: holds a chain without a fingerprint (written by an older gyrojax), "
            f"which cannot be checked against {of or 'this target'}; {_RETRY}"
        )
    if backend.shape != (n_walkers, n_dim):
        raise ConfigError(
            f"{path}: holds a chain of shape (walkers, dims) = {backend.shape}, expected "
            f"{(n_walkers, n_dim)}; use another --chain file or --fresh"
        )
    if fingerprint is not None and stored != fingerprint:
        raise RecordingError(
            f"{path}: holds a chain sampled for {stored_of or 'another target'} (fingerprint "
            f"{stored[:12]}), not for {of or 'this target'} (fingerprint {fingerprint[:12]}): "
            f"another recording, configuration or posterior setting, and resuming would mix "
            f"the two; {_RETRY}"
        )
    return backend


def _append(backend, chain, log_prob, accepted, random_state) -> None:
    """Append steps (chain (k, walkers, dims), log_prob (k, walkers)) to `backend`.

    For a file the rows are written first and the step count last, in one open, so a
    file cut off in between still describes the steps before the block.
    """
    k = chain.shape[0]
    if isinstance(backend, emcee.backends.HDFBackend):
        with backend.open("a") as f:
            g = f[backend.name]
            it = int(g.attrs["iteration"])
            g["chain"].resize(it + k, axis=0)
            g["log_prob"].resize(it + k, axis=0)
            g["chain"][it : it + k] = chain
            g["log_prob"][it : it + k] = log_prob
            g["accepted"][:] = g["accepted"][...] + accepted
            for i, v in enumerate(random_state):
                g.attrs[f"random_state_{i}"] = v
            g.attrs["iteration"] = it + k
        return
    it = int(backend.iteration)
    backend.chain = np.concatenate([backend.chain[:it], chain], axis=0)
    backend.log_prob = np.concatenate([backend.log_prob[:it], log_prob], axis=0)
    backend.accepted = backend.accepted + accepted
    backend.random_state = random_state
    backend.iteration = it + k


def run_ensemble(
    log_prob_batch: Callable[[np.ndarray], np.ndarray],
    initial: np.ndarray,
    n_steps: int,
    seed: int,
    backend: emcee.backends.Backend | None = None,
    progress: bool = False,
    block_steps: int | None = None,
    block_seconds: float | None = None,
) -> emcee.EnsembleSampler:
    """Run (or resume) an emcee ensemble to `n_steps` total steps.

    The steps are sampled in memory and appended to `backend` when done, and to an HDF5
    `backend` also in blocks as they come (see the module docstring): the chain does not
    depend on the blocks, on whether `backend` is a file, or on where an earlier run
    stopped.

    **Arguments:**

    - `log_prob_batch`: maps (walkers, dims) to (walkers,) log-probabilities
      (`vectorize=True`; one jitted, vmapped call per step).
    - `initial`: (walkers, dims) starting positions; ignored when `backend` already holds
      steps, in which case sampling continues from its last state (positions,
      log-probabilities and the generator's state).
    - `n_steps`: total chain length wanted, counting steps already in `backend`.
    - `seed`: seeds emcee's generator for a new chain.
    - `backend`: where the chain is kept (`open_backend`); in memory if `None`.
    - `progress`: draw a tqdm bar on stderr (off unless asked).
    - `block_steps`, `block_seconds`: the longest block of an HDF5 `backend`, in steps
      and in seconds (default `BLOCK_STEPS`, `BLOCK_SECONDS`).

    **Returns:** the `EnsembleSampler`, its `backend` the whole chain.
    """
    n_walkers, n_dim = initial.shape
    block_steps = BLOCK_STEPS if block_steps is None else int(block_steps)
    block_seconds = BLOCK_SECONDS if block_seconds is None else float(block_seconds)
    if backend is None:
        backend = emcee.backends.Backend()
        backend.reset(n_walkers, n_dim)
    work = emcee.backends.Backend()
    work.reset(n_walkers, n_dim)
    sampler = emcee.EnsembleSampler(
        n_walkers,
        n_dim,
        lambda x: np.asarray(log_prob_batch(np.asarray(x))),
        vectorize=True,
        backend=work,
    )
    done = int(backend.iteration)
    if done == 0:
        start = emcee.State(np.asarray(initial, dtype=float))
        sampler.random_state = np.random.RandomState(seed).get_state()
    else:
        start = backend.get_last_sample()
        if start.random_state is None:  # a chain stored without its generator state
            start.random_state = np.random.RandomState(seed + done).get_state()
    remaining = max(0, int(n_steps) - done)
    if remaining:
        state = emcee.State(start, copy=True)
        flushed = 0
        flushed_accepted = np.zeros(n_walkers)

        def flush():
            nonlocal flushed, flushed_accepted
            n = int(work.iteration)
            if n > flushed:
                accepted = np.asarray(work.accepted, dtype=float)
                _append(
                    backend,
                    np.asarray(work.chain[flushed:n]),
                    np.asarray(work.log_prob[flushed:n]),
                    accepted - flushed_accepted,
                    work.random_state,
                )
                flushed, flushed_accepted = n, accepted.copy()

        to_file = isinstance(backend, emcee.backends.HDFBackend)
        last = time.perf_counter()
        with tqdm(total=int(n_steps), initial=done, desc="posterior", disable=not progress) as bar:
            try:
                steps = sampler.sample(
                    state, iterations=remaining, store=True, skip_initial_state_check=done > 0
                )
                for i, _ in enumerate(steps, start=1):
                    bar.update(1)
                    if to_file and (
                        i - flushed >= block_steps or time.perf_counter() - last >= block_seconds
                    ):
                        flush()
                        last = time.perf_counter()
            finally:
                flush()  # the steps of the unfinished block too, on an interrupt
    sampler.backend = backend
    return sampler


def diagnose(chain: np.ndarray, acceptance: float, min_autocorr_times: float = 50.0):
    """Autocorrelation time, ESS and burn-in/thinning for a (steps, walkers, dims) chain.

    Burn-in is 3 autocorrelation times (the walkers start from a draw of the Laplace
    approximation, so they are in the typical set almost at once) and the kept samples
    are thinned by half an autocorrelation time.
    """
    n_steps, n_walkers, _ = chain.shape
    tau = emcee.autocorr.integrated_time(chain, tol=0, quiet=True)
    tau_max = float(np.max(tau)) if np.all(np.isfinite(tau)) else float(n_steps)
    burn = min(int(np.ceil(3 * tau_max)), n_steps // 2)
    thin = max(1, int(0.5 * tau_max))
    ess = n_walkers * (n_steps - burn) / tau
    diag = ChainDiagnostics(
        acceptance=float(acceptance),
        autocorr_time=np.asarray(tau, dtype=float),
        n_steps=int(n_steps),
        n_walkers=int(n_walkers),
        burn=burn,
        thin=thin,
        ess=np.asarray(ess, dtype=float),
        min_autocorr_times=float(min_autocorr_times),
    )
    samples = chain[burn::thin].reshape(-1, chain.shape[-1])
    return diag, samples


def summary_statistics(draws) -> dict:
    """Mean, std (ddof 1) and the 5 %, 50 %, 95 % quantiles of one set of draws.

    The one summary of draws in `fitting`: posterior columns (`summarize`) and the
    derived draws of `fitting.compare.online` (docs/design.md §5 `gyrojax-posterior/1`).

    **Arguments:**

    - `draws`: a 1-d array of draws.

    **Returns:** `{"mean", "std", "q05", "q50", "q95"}` as floats.
    """
    x = np.asarray(draws, dtype=float)
    q05, q50, q95 = np.quantile(x, [0.05, 0.5, 0.95])
    return {
        "mean": float(np.mean(x)),
        "std": float(np.std(x, ddof=1)),
        "q05": float(q05),
        "q50": float(q50),
        "q95": float(q95),
    }


def summarize(samples: np.ndarray, names) -> dict:
    """`summary_statistics` of each column of `samples` (n, len(names)), keyed by name."""
    return {n: summary_statistics(samples[:, i]) for i, n in enumerate(names)}


# --- numbers with the digits their spread needs --------------------------------------


def spread_decimals(std: float, significant: int = 2) -> int | None:
    """Decimal places that show `std` with `significant` digits (negative: tens, ...).

    A value printed to these places differs from another one std away in its last
    digits, so the 5 % and 95 % quantiles of a posterior never print the same.
    `None` when `std` is zero or not finite (no spread to go by).
    """
    if not (math.isfinite(std) and std > 0):
        return None
    return significant - 1 - math.floor(math.log10(std))


def format_at_spread(value: float, std: float, significant: int = 2) -> str:
    """`value` rounded to the digits a spread `std` needs (`spread_decimals`).

    Fixed point for magnitudes in [1e-3, 1e7), else scientific with the same last
    digit; `.10g` when `std` gives nothing to go by.
    """
    value = float(value)
    decimals = spread_decimals(std, significant)
    if decimals is None or not math.isfinite(value):
        return f"{value:.10g}"
    mag = abs(value)
    if mag and (mag < 1e-3 or mag >= 1e7):
        exp = math.floor(math.log10(mag))
        return f"{value:.{max(0, exp + decimals)}e}"
    if decimals < 0:
        return f"{round(value, decimals):.0f}"
    return f"{value:.{decimals}f}"


def format_spread(std: float, significant: int = 2) -> str:
    """A std with `significant` digits (scientific for magnitudes outside [1e-3, 1e7))."""
    std = float(std)
    if not (math.isfinite(std) and std > 0):
        return f"{std:g}"
    if std < 1e-3 or std >= 1e7:
        return f"{std:.{significant - 1}e}"
    return format_at_spread(std, std, significant)
