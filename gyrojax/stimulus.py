r"""Sweep stimuli of docs/design.md §5: the DDS frequency $f_k$ and phase $\theta_k$ per sample.

`AbstractStimulus` is what the simulator, the fits, the planner and the sidecar reader ask
of a stimulus; `AbstractSweptSine` adds $u_k = a\sin\theta_k$. `Chirp` and `Stepped` have
$\theta_k = 2\pi T_s\sum_{j<k} f_j$ in closed form on integer sample indices, wrapped to
cycles in [0, 1); `Multisine` drives a sum of Schroeder-phased tones and demodulates at its
band centre. `STIMULUS_KINDS` maps a sidecar's `stimulus.kind` to its class. Adding a
stimulus: docs/design.md §6, "Extension points".
"""

import abc
import dataclasses
import math
from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from . import _x64  # noqa: F401
from .errors import ConfigError
from .validation import check_band, check_either_way, check_positive

__all__ = ["STIMULUS_KINDS", "AbstractStimulus", "AbstractSweptSine", "Chirp", "Multisine"]
__all__ += ["Stepped", "stimulus_from_keys", "stimulus_kind_names"]


class AbstractStimulus(eqx.Module):
    r"""A drive that a `SweepConfig` plays from sample $k = 0$, and its demodulation reference.

    Every method takes the controller rate $f_s$ (`sample_rate_hz`); `k` are integer sample
    indices. Concrete stimuli fill every abstract part and are final.

    Class attributes:

    - `kind`: the sidecar's `stimulus.kind`.
    - `sidecar_keys`: the constructor's keys besides `start_hz`, `stop_hz` and
      `amplitude`, in the order a reader reads them; `integer_keys` those that are integers.
    - `swept`: True when the drive is one sine at the row's `freq_hz` (the steady-state and
      envelope models of `fitting` apply); False for a drive the time-domain model alone fits.
    """

    start_hz: eqx.AbstractVar[float]
    stop_hz: eqx.AbstractVar[float]
    duration_s: eqx.AbstractVar[float]
    amplitude: eqx.AbstractVar[float]
    kind: eqx.AbstractClassVar[str]
    sidecar_keys: eqx.AbstractClassVar[tuple[str, ...]]
    integer_keys: eqx.AbstractClassVar[tuple[str, ...]]
    swept: eqx.AbstractClassVar[bool]

    @property
    def band_hz(self) -> tuple[float, float]:
        """`(low, high)`: the band the stimulus covers, whichever way it runs."""
        return min(self.start_hz, self.stop_hz), max(self.start_hz, self.stop_hz)

    @abc.abstractmethod
    def n_steps(self, sample_rate_hz: float) -> int:
        """Controller samples the stimulus lasts."""

    @abc.abstractmethod
    def freq_hz(self, k, sample_rate_hz: float) -> np.ndarray:
        """The reference frequency $f_k$ (numpy)."""

    @abc.abstractmethod
    def phase_cycles(self, k, sample_rate_hz: float) -> np.ndarray:
        r"""The reference phase $\theta_k/2\pi$ in [0, 1) (numpy)."""

    @abc.abstractmethod
    def drive(self, k, sample_rate_hz: float) -> np.ndarray:
        """The drive code $u_k$ at the sample indices `k` >= 0 (numpy)."""

    @abc.abstractmethod
    def freq_fn(self, sample_rate_hz: float) -> Callable:
        """$k \\mapsto f_k$ on traced sample indices, for the per-sample recurrence."""

    @abc.abstractmethod
    def drive_fn(self, sample_rate_hz: float) -> Callable:
        """`(k, phase_cycles) -> u_k` on traced values, for the per-sample recurrence (the
        phase is the recurrence's own NCO, $\\theta_k/2\\pi$)."""

    @abc.abstractmethod
    def check_sample_rate(self, sample_rate_hz: float) -> None:
        """Raise `ConfigError` if the stimulus cannot be played at this rate."""

    @abc.abstractmethod
    def peak_reading_bound(self, f_hz: float, q: float, gain: float) -> float:
        r"""Bound on the steady-state $|x_m|$ of a resonator ($f$, $Q$, gain) this drives."""

    def band_drive(self, k, sample_rate_hz: float, start_hz, stop_hz):
        """`(u, phase)`: the drive code and reference phase (cycles) at the integer samples `k`
        (numpy) of this stimulus with its band replaced by `(start_hz, stop_hz)`, traceable in the
        band (the planner's gradient, `fitting.plan.refine`). Only stimuli with a
        continuous band have it."""
        raise ValueError(f"a {self.kind} sweep has no continuous band to refine")

    @abc.abstractmethod
    def describe(self) -> str:
        """The stimulus in a few words, for messages."""

    @abc.abstractmethod
    def to_json(self) -> dict:
        """The sidecar's `stimulus` object."""

    def with_band(self, start_hz: float, stop_hz: float) -> "AbstractStimulus":
        """The same design over another band (a stepped sweep keeps its level count)."""
        return dataclasses.replace(self, start_hz=start_hz, stop_hz=stop_hz)

    def with_duration(self, duration_s: float) -> "AbstractStimulus":
        """The same design lasting `duration_s` (a stepped sweep: its dwell, levels kept)."""
        return dataclasses.replace(self, duration_s=duration_s)


class AbstractSweptSine(AbstractStimulus):
    r"""A single sine $u_k = a\sin\theta_k$ whose frequency is the reference's $f_k$."""

    swept: ClassVar[bool] = True

    def drive(self, k, sample_rate_hz: float) -> np.ndarray:
        phase = self.phase_cycles(k, sample_rate_hz)
        return self.amplitude * np.sin(2.0 * np.pi * phase)

    def drive_fn(self, sample_rate_hz: float) -> Callable:
        amp = self.amplitude
        return lambda k, phase: amp * jnp.sin(2.0 * jnp.pi * phase)

    def peak_reading_bound(self, f_hz: float, q: float, gain: float) -> float:
        # a g |H| at the peak, |H| <= Q/omega^2.
        w0 = 2.0 * math.pi * f_hz
        return self.amplitude * gain * q / w0**2


class Chirp(AbstractSweptSine):
    """Linear chirp: $f_k = f_0 + (f_1 - f_0)\\,k/N$, $N = \\mathrm{round}(T f_s)$; up
    ($f_1 > f_0$) or down ($f_1 < f_0$)."""

    start_hz: float
    stop_hz: float
    duration_s: float
    amplitude: float = 1.0
    kind: ClassVar[str] = "chirp"
    sidecar_keys: ClassVar[tuple[str, ...]] = ("duration_s",)
    integer_keys: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self):
        check_either_way(self.start_hz, self.stop_hz)
        check_positive(self.duration_s, "duration_s")
        check_positive(self.amplitude, "amplitude")

    def n_steps(self, sample_rate_hz: float) -> int:
        return int(round(self.duration_s * sample_rate_hz))

    def freq_hz(self, k, sample_rate_hz: float):
        n = self.n_steps(sample_rate_hz)
        return self.start_hz + (self.stop_hz - self.start_hz) * (np.asarray(k) / n)

    def freq_fn(self, sample_rate_hz: float) -> Callable:
        n = self.n_steps(sample_rate_hz)
        f0, f1 = self.start_hz, self.stop_hz
        return lambda k: f0 + (f1 - f0) * (k / n)

    def phase_cycles(self, k, sample_rate_hz: float):
        k = np.asarray(k, dtype=np.int64)
        n = self.n_steps(sample_rate_hz)
        ts = 1.0 / sample_rate_hz
        # sum_{j<k} f_j = f0 k + (f1 - f0)/N * k(k-1)/2
        tri = (k * (k - 1) // 2).astype(np.float64)
        a = _frac(self.start_hz * ts * k.astype(np.float64))
        b = _frac((self.stop_hz - self.start_hz) * ts / n * tri)
        return _frac(a + b)

    def band_drive(self, kf, sample_rate_hz: float, start_hz, stop_hz):
        fs = sample_rate_hz
        k = np.asarray(kf, dtype=np.int64)
        tri = jnp.asarray((k * (k - 1) // 2).astype(np.float64))
        steps = self.n_steps(fs)
        phase = _jfrac(
            _jfrac(start_hz / fs * kf) + _jfrac((stop_hz - start_hz) / (fs * steps) * tri)
        )
        return self.amplitude * jnp.sin(2.0 * jnp.pi * phase), phase

    def check_sample_rate(self, sample_rate_hz: float) -> None:
        pass

    def describe(self) -> str:
        return f"a chirp {self.start_hz:g}–{self.stop_hz:g} Hz in {self.duration_s:g} s"

    def to_json(self) -> dict:
        return {
            "kind": self.kind,
            "start_hz": self.start_hz,
            "stop_hz": self.stop_hz,
            "duration_s": self.duration_s,
            "amplitude": self.amplitude,
        }


class Stepped(AbstractSweptSine):
    """Stepped sine: $f_k = f_0 + \\Delta f\\,\\min(\\lfloor k/M\\rfloor, S-1)$, $M$ per dwell."""

    start_hz: float
    stop_hz: float
    step_hz: float
    dwell_s: float
    amplitude: float = 1.0
    kind: ClassVar[str] = "stepped"
    sidecar_keys: ClassVar[tuple[str, ...]] = ("step_hz", "dwell_s")
    integer_keys: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self):
        check_band(self.start_hz, self.stop_hz)
        check_positive(self.step_hz, "step_hz")
        check_positive(self.dwell_s, "dwell_s")
        check_positive(self.amplitude, "amplitude")

    @property
    def n_levels(self) -> int:
        return int(round((self.stop_hz - self.start_hz) / self.step_hz)) + 1

    @property
    def duration_s(self) -> float:
        return self.n_levels * self.dwell_s

    def with_band(self, start_hz: float, stop_hz: float) -> "Stepped":
        n = self.n_levels
        if n < 2:
            raise ConfigError(f"{self.describe()}: one level has no band to move")
        step = (stop_hz - start_hz) / (n - 1)
        return dataclasses.replace(self, start_hz=start_hz, stop_hz=stop_hz, step_hz=step)

    def with_duration(self, duration_s: float) -> "Stepped":
        return dataclasses.replace(self, dwell_s=duration_s / self.n_levels)

    def dwell_steps(self, sample_rate_hz: float) -> int:
        return int(round(self.dwell_s * sample_rate_hz))

    def n_steps(self, sample_rate_hz: float) -> int:
        return self.n_levels * self.dwell_steps(sample_rate_hz)

    def level(self, k, sample_rate_hz: float):
        m = self.dwell_steps(sample_rate_hz)
        return np.minimum(np.asarray(k, dtype=np.int64) // m, self.n_levels - 1)

    def freq_hz(self, k, sample_rate_hz: float):
        return self.start_hz + self.step_hz * self.level(k, sample_rate_hz)

    def freq_fn(self, sample_rate_hz: float) -> Callable:
        m = self.dwell_steps(sample_rate_hz)
        f0, step, last = self.start_hz, self.step_hz, self.n_levels - 1
        return lambda k: f0 + step * jnp.minimum(k // m, last)

    def phase_cycles(self, k, sample_rate_hz: float):
        k = np.asarray(k, dtype=np.int64)
        ts = 1.0 / sample_rate_hz
        m = self.dwell_steps(sample_rate_hz)
        s = self.n_levels
        # sum_{j<k} min(floor(j/M), S-1): q full dwells below k, r samples into the next.
        q = np.minimum(k // m, s - 1)
        r = k - q * m
        levels = m * (q * (q - 1) // 2) + q * r
        a = _frac(self.start_hz * ts * k.astype(np.float64))
        b = _frac(self.step_hz * ts * levels.astype(np.float64))
        return _frac(a + b)

    def band_drive(self, kf, sample_rate_hz: float, start_hz, stop_hz):
        # The same levels and dwell: the step is the band over the level count less one.
        k = np.asarray(kf, dtype=np.int64)
        ts = 1.0 / sample_rate_hz
        m, s = self.dwell_steps(sample_rate_hz), self.n_levels
        if s < 2:
            raise ValueError("a stepped sweep of one level has no band to refine")
        q = np.minimum(k // m, s - 1)
        levels = jnp.asarray((m * (q * (q - 1) // 2) + q * (k - q * m)).astype(np.float64))
        step = (stop_hz - start_hz) / (s - 1)
        phase = _jfrac(
            _jfrac(start_hz * ts * jnp.asarray(k.astype(np.float64))) + _jfrac(step * ts * levels)
        )
        return self.amplitude * jnp.sin(2.0 * jnp.pi * phase), phase

    def check_sample_rate(self, sample_rate_hz: float) -> None:
        if self.dwell_steps(sample_rate_hz) < 1:
            raise ConfigError(
                f"stimulus.dwell_s = {self.dwell_s:g} s is shorter than one controller sample "
                f"(1/{sample_rate_hz:g} s)"
            )

    def describe(self) -> str:
        return f"{self.n_levels} steps of dwell_s {self.dwell_s!r} from {self.start_hz:g} Hz"

    def to_json(self) -> dict:
        return {
            "kind": self.kind,
            "start_hz": self.start_hz,
            "stop_hz": self.stop_hz,
            "step_hz": self.step_hz,
            "dwell_s": self.dwell_s,
            "duration_s": self.duration_s,
            "amplitude": self.amplitude,
        }


class Multisine(AbstractStimulus):
    r"""Schroeder-phased multisine: `n_tones` equally spaced tones from `start_hz` to `stop_hz`.

    Tone $m = 1..M$ at $f_m = f_0 + (m-1)(f_1 - f_0)/(M-1)$ with phase
    $\phi_m = -\pi m(m-1)/M$ (Schroeder: a low crest factor for a flat power spectrum);
    $u_k = (a/\sqrt M)\sum_m \sin(2\pi f_m kT_s + \phi_m)$, the power of one sine of
    amplitude $a$. The demodulator's reference is the band centre $f_c = (f_0 + f_1)/2$:
    $\theta_k = 2\pi f_c kT_s$, and the recording's `freq_hz` is $f_c$ on every row.
    """

    start_hz: float
    stop_hz: float
    n_tones: int
    duration_s: float
    amplitude: float = 1.0
    kind: ClassVar[str] = "multisine"
    sidecar_keys: ClassVar[tuple[str, ...]] = ("duration_s", "n_tones")
    integer_keys: ClassVar[tuple[str, ...]] = ("n_tones",)
    swept: ClassVar[bool] = False

    def __post_init__(self):
        check_band(self.start_hz, self.stop_hz)
        if not self.stop_hz > self.start_hz:
            raise ConfigError(
                f"stop_hz = {self.stop_hz!r} must be above start_hz = {self.start_hz!r} "
                f"for a multisine (its tones span the band)"
            )
        check_positive(self.duration_s, "duration_s")
        check_positive(self.amplitude, "amplitude")
        n = self.n_tones
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or not 2 <= n <= 1000:
            raise ConfigError(f"n_tones must be an integer in 2..1000, got {n!r}")

    @property
    def centre_hz(self) -> float:
        return 0.5 * (self.start_hz + self.stop_hz)

    @property
    def tone_hz(self) -> np.ndarray:
        """The tone frequencies $f_m$, ascending."""
        return np.linspace(self.start_hz, self.stop_hz, int(self.n_tones))

    @property
    def tone_phase_rad(self) -> np.ndarray:
        r"""The Schroeder phases $\phi_m = -\pi m(m-1)/M$."""
        m = np.arange(1, int(self.n_tones) + 1, dtype=np.float64)
        return -np.pi * m * (m - 1.0) / self.n_tones

    @property
    def tone_amplitude(self) -> float:
        r"""Each tone's amplitude $a/\sqrt M$."""
        return self.amplitude / math.sqrt(self.n_tones)

    def n_steps(self, sample_rate_hz: float) -> int:
        return int(round(self.duration_s * sample_rate_hz))

    def freq_hz(self, k, sample_rate_hz: float):
        return np.full(np.shape(k), self.centre_hz, dtype=np.float64)

    def freq_fn(self, sample_rate_hz: float) -> Callable:
        centre = self.centre_hz
        return lambda k: centre + 0.0 * k

    def phase_cycles(self, k, sample_rate_hz: float):
        k = np.asarray(k, dtype=np.int64)
        return _frac(self.centre_hz / sample_rate_hz * k.astype(np.float64))

    def drive(self, k, sample_rate_hz: float) -> np.ndarray:
        """The drive code $u_k$ at the sample indices `k` (>= 0), tone by tone."""
        k = np.asarray(k, dtype=np.int64).astype(np.float64)
        u = np.zeros(k.shape)
        for f, phi in zip(self.tone_hz, self.tone_phase_rad, strict=True):
            u += np.sin(2.0 * np.pi * _frac(f / sample_rate_hz * k) + phi)
        return self.tone_amplitude * u

    def drive_fn(self, sample_rate_hz: float) -> Callable:
        # The tone sum, each tone's phase wrapped as the DDS does.
        tones = jnp.asarray(self.tone_hz) * (1.0 / sample_rate_hz)
        phis = jnp.asarray(self.tone_phase_rad)
        amp = self.tone_amplitude

        def drive(k, phase):
            cyc = tones * k.astype(jnp.float64)
            return amp * jnp.sum(jnp.sin(2.0 * jnp.pi * (cyc - jnp.floor(cyc)) + phis))

        return drive

    def check_sample_rate(self, sample_rate_hz: float) -> None:
        pass

    def peak_reading_bound(self, f_hz: float, q: float, gain: float) -> float:
        # sum_m a_m g |H(f_m)|: each tone at its own gain (triangle inequality).
        w0 = 2.0 * math.pi * f_hz
        w = 2.0 * math.pi * self.tone_hz
        h = 1.0 / np.abs(w0 * w0 - w * w + 1j * w * w0 / q)
        return float(self.tone_amplitude * gain * np.sum(h))

    def band_drive(self, k, sample_rate_hz: float, start_hz, stop_hz):
        fs, m = sample_rate_hz, self.n_tones
        kf = jnp.asarray(np.asarray(k, dtype=np.int64), jnp.float64)
        tones = start_hz + (stop_hz - start_hz) * jnp.arange(m) / (m - 1)
        phis = jnp.asarray(self.tone_phase_rad)
        u = jnp.zeros(kf.shape)
        for i in range(m):  # one tone at a time: an (m, n) array would not fit a long sweep
            u = u + jnp.sin(2.0 * jnp.pi * _jfrac(tones[i] / fs * kf) + phis[i])
        return self.tone_amplitude * u, _jfrac(0.5 * (start_hz + stop_hz) / fs * kf)

    def describe(self) -> str:
        return (
            f"{self.n_tones} tones {self.start_hz:g}–{self.stop_hz:g} Hz for {self.duration_s:g} s"
        )

    def to_json(self) -> dict:
        return {
            "kind": self.kind,
            "start_hz": self.start_hz,
            "stop_hz": self.stop_hz,
            "n_tones": int(self.n_tones),
            "duration_s": self.duration_s,
            "amplitude": self.amplitude,
        }


STIMULUS_KINDS: dict[str, type[AbstractStimulus]] = {
    cls.kind: cls for cls in (Chirp, Stepped, Multisine)
}
"""The stimulus class of each sidecar `stimulus.kind`: a new stimulus is one entry here."""


def stimulus_from_keys(kind: str, keys: dict) -> "AbstractStimulus":
    """Build the stimulus of `kind` from its keys (`start_hz`, `stop_hz`, `amplitude` and
    the class's `sidecar_keys`); raises `ConfigError` for an unknown kind."""
    if kind not in STIMULUS_KINDS:
        raise ConfigError(f"unknown stimulus kind {kind!r} (expected {stimulus_kind_names()})")
    return STIMULUS_KINDS[kind](**keys)


def stimulus_kind_names() -> str:
    """The known kinds for a message: `'chirp', 'stepped' or 'multisine'`."""
    names = [repr(k) for k in STIMULUS_KINDS]
    return ", ".join(names[:-1]) + " or " + names[-1] if len(names) > 1 else names[0]


def _frac(x):
    return x - np.floor(x)


def _jfrac(x):
    return x - jnp.floor(x)
