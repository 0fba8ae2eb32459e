r"""Sweep stimuli of docs/design.md §5: the DDS frequency $f_k$ and phase $\theta_k$ per sample.

$\theta_0 = 0$ and $\theta_{k+1} = \theta_k + 2\pi f_k T_s$, so $\theta_k = 2\pi T_s\sum_{j<k} f_j$;
`Chirp` and `Stepped` have that sum in closed form, evaluated here in float64 on integer
sample indices (exact integer arithmetic for $k(k-1)/2$), wrapped to cycles in [0, 1);
their drive code is $u_k = a\sin\theta_k$. `Multisine` drives a sum of tones with
Schroeder phases (`Multisine.drive`) and demodulates at its band centre (§5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .errors import ConfigError
from .validation import check_band, check_positive


@dataclass(frozen=True)
class Chirp:
    """Linear chirp: $f_k = f_0 + (f_1 - f_0)\\,k/N$, $N = \\mathrm{round}(T f_s)$."""

    start_hz: float
    stop_hz: float
    duration_s: float
    amplitude: float = 1.0
    kind: ClassVar[str] = "chirp"
    """The sidecar's `stimulus.kind`; fixed by the class, not a field."""

    def __post_init__(self):
        check_band(self.start_hz, self.stop_hz)
        check_positive(self.duration_s, "duration_s")
        check_positive(self.amplitude, "amplitude")

    def n_steps(self, sample_rate_hz: float) -> int:
        return int(round(self.duration_s * sample_rate_hz))

    def freq_hz(self, k, sample_rate_hz: float):
        n = self.n_steps(sample_rate_hz)
        return self.start_hz + (self.stop_hz - self.start_hz) * (np.asarray(k) / n)

    def phase_cycles(self, k, sample_rate_hz: float):
        k = np.asarray(k, dtype=np.int64)
        n = self.n_steps(sample_rate_hz)
        ts = 1.0 / sample_rate_hz
        # sum_{j<k} f_j = f0 k + (f1 - f0)/N * k(k-1)/2
        tri = (k * (k - 1) // 2).astype(np.float64)
        a = _frac(self.start_hz * ts * k.astype(np.float64))
        b = _frac((self.stop_hz - self.start_hz) * ts / n * tri)
        return _frac(a + b)

    def to_json(self) -> dict:
        return {
            "kind": self.kind,
            "start_hz": self.start_hz,
            "stop_hz": self.stop_hz,
            "duration_s": self.duration_s,
            "amplitude": self.amplitude,
        }


@dataclass(frozen=True)
class Stepped:
    """Stepped sine: $f_k = f_0 + \\Delta f\\,\\min(\\lfloor k/M\\rfloor, S-1)$, $M$ per dwell."""

    start_hz: float
    stop_hz: float
    step_hz: float
    dwell_s: float
    amplitude: float = 1.0
    kind: ClassVar[str] = "stepped"
    """The sidecar's `stimulus.kind`; fixed by the class, not a field."""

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

    def dwell_steps(self, sample_rate_hz: float) -> int:
        return int(round(self.dwell_s * sample_rate_hz))

    def n_steps(self, sample_rate_hz: float) -> int:
        return self.n_levels * self.dwell_steps(sample_rate_hz)

    def level(self, k, sample_rate_hz: float):
        m = self.dwell_steps(sample_rate_hz)
        return np.minimum(np.asarray(k, dtype=np.int64) // m, self.n_levels - 1)

    def freq_hz(self, k, sample_rate_hz: float):
        return self.start_hz + self.step_hz * self.level(k, sample_rate_hz)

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


@dataclass(frozen=True)
class Multisine:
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
    """The sidecar's `stimulus.kind`; fixed by the class, not a field."""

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

    def to_json(self) -> dict:
        return {
            "kind": self.kind,
            "start_hz": self.start_hz,
            "stop_hz": self.stop_hz,
            "n_tones": int(self.n_tones),
            "duration_s": self.duration_s,
            "amplitude": self.amplitude,
        }


Stimulus = Chirp | Stepped | Multisine


def _frac(x):
    return x - np.floor(x)
