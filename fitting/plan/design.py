r"""Sweep planning: the Cramér–Rao covariance of a design, and the search for the shortest.

`predict(config, device, noise_lsb)` is the covariance a time-domain fit of such a
recording reports: $\sigma^2(J^\top J)^{-1}$ with $J$ the whitened Jacobian of the exact
chain per unit ADC $\sigma$ at the true $\theta$ (`fitting.sweep.fit.TimeDomainProblem`),
$\sigma^2$ the ADC noise plus quantisation's 1/12 LSB², mapped to the reported names
(`fitting.result.FitResult.from_theta`). `JacobianBank` evaluates many designs of one
shape with one compilation (the stimulus enters as arrays), vmapped over candidates.
`DeviceClass`, `Targets`, `Candidate`, `family_candidates`, `check_constraints` and
`search` evaluate candidates for the worst device of the class (the objectives are in
`fitting.plan.study`); `PlanResult` holds the answer. docs/design.md §17.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from gyrojax.params import DriveMode
from gyrojax.stimulus import STIMULUS_KINDS
from gyrojax.sweep import SweepConfig, SweepModel

from ..covariance import normal_inverse
from ..parameters import ParameterSpace
from ..sweep.fit import MAX_RELATIVE_STD_Q, TimeDomainFitter

__all__ = [
    "FIT_NAMES",
    "Candidate",
    "DeviceClass",
    "JacobianBank",
    "PlanResult",
    "Prediction",
    "AmplitudeLimit",
    "Targets",
    "amplitude_limit",
    "check_constraints",
    "design_values",
    "effective_noise_lsb",
    "family_candidates",
    "predict",
    "search",
    "worst_peak_reading",
]

FIT_NAMES = ("f_hz", "Q", "loop_delay_s", "gain", "phase_delay_deg")
"""The `gyrojax-fit/1` names a prediction reports."""

BAND_MARGIN_WIDTHS = 1.0
"""The resonance is 'inside the band' when the band covers $f \\pm$ this many half-power
widths $f/Q$ for every device of the class (the fit's start needs the peak and both
half-power points inside the sweep)."""


def design_values(params: dict, stimulus) -> dict:
    """The values of a candidate's report parameters `params` that are the stimulus's own
    design values (its `sidecar_keys`), read back from `stimulus` after it changed."""
    return {k: round(float(getattr(stimulus, k)), 9) for k in stimulus.sidecar_keys if k in params}


def effective_noise_lsb(noise_lsb: float, adc_bits: int | None) -> float:
    """The white noise per controller sample a fit sees: $\\sqrt{\\sigma^2 + 1/12}$ if quantised."""
    return math.sqrt(noise_lsb**2 + (1.0 / 12.0 if adc_bits is not None else 0.0))


@dataclass(frozen=True)
class Prediction:
    """The predicted covariance of one design for one device.

    **Arguments:** `names` (`FIT_NAMES`), `values` (the device's), `covariance` (of the
    names), `noise_lsb` (the effective $\\sigma$ it is scaled by).
    """

    names: tuple[str, ...]
    values: np.ndarray
    covariance: np.ndarray
    noise_lsb: float

    def std(self, name: str) -> float:
        i = self.names.index(name)
        return float(math.sqrt(max(self.covariance[i, i], 0.0)))

    def stds(self) -> dict[str, float]:
        return {n: self.std(n) for n in self.names}


def _structure_key(config: SweepConfig):
    """What a compiled Jacobian depends on besides the stimulus's arrays."""
    return (
        config.n_rows,
        config.decimation,
        config.sample_rate_hz,
        config.lpf_order,
        config.lpf_cutoff_hz,
        config.demod_phase_deg,
        config.adc_bits,
    )


@eqx.filter_jit
def _unit_jacobians(problems):
    """Whitened Jacobians per unit σ in θ for a stack of problems (vmapped)."""

    def one(problem):
        _, jac = problem.residual_and_jacobian(jnp.zeros_like(problem.theta0))
        return jac / problem.scale

    return eqx.filter_vmap(one)(problems)


def _sharded(tree):
    """Every array of a stacked batch split along its first axis over the host's devices."""
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("batch",))
    spec = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("batch"))
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, spec) if eqx.is_array(x) else x, tree)


class JacobianBank:
    """Whitened Jacobians of the exact chain, one compilation per sweep shape.

    Designs that differ only in their stimulus (same rows, decimation, LPF, rate, ADC)
    share a `TimeDomainFitter` built for the first of them: the drive code and the mixer
    references are arrays, swapped in per design, so a search over bands, tones and
    steps of one duration compiles once. Candidates are evaluated vmapped in batches of
    `batch` (the last padded, so that a shape compiles once); with several devices (e.g.
    `--xla_force_host_platform_device_count`) and `shard`, the batch is rounded up to a
    multiple of the devices and split over them.
    """

    def __init__(self, batch: int = 4, shard: bool = True):
        self.batch = batch
        self.shard = shard and jax.device_count() > 1
        self._fitters: dict = {}
        self._last = None

    def fitter(self, config: SweepConfig) -> TimeDomainFitter:
        if self._last is not None and self._last[0] == config:
            return self._last[1]  # the devices of one design: its arrays built once
        fitter = self._fitter(config)
        self._last = (config, fitter)
        return fitter

    def _fitter(self, config: SweepConfig) -> TimeDomainFitter:
        key = _structure_key(config)
        if key not in self._fitters:
            self._fitters[key] = TimeDomainFitter(config)
        base = self._fitters[key]
        if base.config == config:
            return base
        fresh = SweepModel(config)  # numpy arrays only; its config is not traced
        model = eqx.tree_at(
            lambda m: (m.sweep.drive_code, m.sweep.ref_sin, m.sweep.ref_cos),
            base.model,
            (fresh.drive_code, fresh.ref_sin, fresh.ref_cos),
        )
        return eqx.tree_at(lambda f: f.model, base, model)

    def problems(self, config: SweepConfig, devices):
        fitter = self.fitter(config)
        out = []
        for device in devices:
            data = np.zeros((config.n_rows, 2))
            out.append(fitter.problem(data, device, config.freq_hz))
        return out

    def jacobians(self, config_devices) -> list[np.ndarray]:
        """θ-Jacobians per unit σ for `(config, device)` pairs (all of one shape per call)."""
        problems = []
        for config, device in config_devices:
            problems.extend(self.problems(config, [device]))
        out = []
        n_dev = jax.device_count() if self.shard else 1
        size = -(-max(self.batch, n_dev) // n_dev) * n_dev  # a multiple of the devices
        for i in range(0, len(problems), size):
            chunk = problems[i : i + size]
            # Every batch padded to the full size: one compilation per sweep shape, not one
            # per batch length too (a compilation costs ~20 evaluations of a batch).
            padded = chunk + [chunk[-1]] * (size - len(chunk))
            stacked = jax.tree_util.tree_map(
                lambda *xs: jnp.stack(xs) if eqx.is_array(xs[0]) else xs[0], *padded
            )
            if n_dev > 1:
                stacked = _sharded(stacked)
            jac = np.asarray(jax.device_get(_unit_jacobians(stacked)))
            out.extend(jac[j] for j in range(len(chunk)))
        self._last_problems = problems
        return out

    def predict_many(self, config_devices, noise_lsb: float) -> list[Prediction]:
        """`predict` for each `(config, device)` pair, sharing compilations."""
        jacs = self.jacobians(config_devices)
        problems = self._last_problems
        preds = []
        for (config, _), jac, problem in zip(config_devices, jacs, problems, strict=True):
            preds.append(_prediction(jac, problem, config, noise_lsb))
        return preds


def _prediction(jac, problem, config: SweepConfig, noise_lsb: float) -> Prediction:
    sigma = effective_noise_lsb(noise_lsb, config.adc_bits)
    inv = normal_inverse(jac)  # NaN where not finite, infinite where rank-deficient
    cov = sigma**2 * inv if np.all(np.isfinite(inv)) else inv
    space: ParameterSpace = problem.space
    values, rep = space.reported_covariance(problem.theta0, cov, problem.ref, config.sample_rate_hz)
    names = tuple(space.reported_names)
    idx = [names.index(n) for n in FIT_NAMES]
    rep = np.asarray(rep)[np.ix_(idx, idx)]
    return Prediction(FIT_NAMES, np.asarray(values)[idx], rep, sigma)


def predict(
    config: SweepConfig, device: DriveMode, noise_lsb: float, bank: JacobianBank | None = None
) -> Prediction:
    """The Cramér–Rao covariance of a time-domain fit of `config` recorded from `device`.

    **Arguments:**

    - `config`: the sweep design (stimulus, controller, LPF, ADC).
    - `device`: the drive mode the recording comes from (the truth).
    - `noise_lsb`: the ADC noise per controller sample before quantisation, LSB rms.
    - `bank`: a `JacobianBank` to share compilations with (optional).

    **Returns:** the `Prediction` (covariance of `FIT_NAMES`).
    """
    bank = JacobianBank() if bank is None else bank
    return bank.predict_many([(config, device)], noise_lsb)[0]


# --- the device class, the targets, the candidates ----------------------------------


@dataclass(frozen=True)
class DeviceClass:
    """Nominal drive mode and ± spreads of a product (the worst device is sought among them).

    **Arguments:** `f_hz`, `Q`, `loop_delay_s`, `gain` (nominal); `spread_f_hz` (±Hz),
    `spread_Q` and `spread_gain` (± relative), `spread_loop_delay_s` (±s); `noise_lsb`
    (ADC noise per controller sample, LSB rms).
    """

    f_hz: float
    Q: float
    loop_delay_s: float
    gain: float
    noise_lsb: float
    spread_f_hz: float = 0.0
    spread_Q: float = 0.0
    spread_loop_delay_s: float = 0.0
    spread_gain: float = 0.0

    @property
    def nominal(self) -> DriveMode:
        return DriveMode(self.f_hz, self.Q, self.loop_delay_s, self.gain)

    def devices(self) -> list[tuple[str, DriveMode]]:
        """The nominal device and each spread's two extremes, one at a time, named."""
        out = [("nominal", self.nominal)]
        pairs = (
            ("f_hz", self.spread_f_hz, False),
            ("Q", self.spread_Q, True),
            ("loop_delay_s", self.spread_loop_delay_s, False),
            ("gain", self.spread_gain, True),
        )
        for name, s, relative in pairs:
            if s <= 0:
                continue
            for sign in (-1.0, 1.0):
                v = getattr(self, name)
                moved = v * (1.0 + sign * s) if relative else v + sign * s
                out.append(
                    (
                        f"{name}{'-' if sign < 0 else '+'}",
                        dataclasses.replace(self.nominal, **{name: moved}),
                    )
                )
        return out

    def f_range(self) -> tuple[float, float]:
        return self.f_hz - self.spread_f_hz, self.f_hz + self.spread_f_hz

    def q_range(self) -> tuple[float, float]:
        return self.Q * (1.0 - self.spread_Q), self.Q * (1.0 + self.spread_Q)

    def required_band(self) -> tuple[float, float]:
        """The band every device's resonance needs (`BAND_MARGIN_WIDTHS`)."""
        lo, hi = self.f_range()
        q_lo = self.q_range()[0]
        return lo - BAND_MARGIN_WIDTHS * lo / q_lo, hi + BAND_MARGIN_WIDTHS * hi / q_lo

    def assumed(self) -> dict:
        return {
            "f_hz": self.f_hz,
            "Q": self.Q,
            "loop_delay_s": self.loop_delay_s,
            "gain": self.gain,
            "noise_lsb": self.noise_lsb,
        }


@dataclass(frozen=True)
class Targets:
    """σ targets by `gyrojax-fit/1` name (absent: no target)."""

    std: dict

    def met(self, stds: dict) -> bool:
        return all(stds[n] <= v for n, v in self.std.items())

    def worst_ratio(self, stds: dict) -> float:
        return max(stds[n] / v for n, v in self.std.items())


@dataclass(frozen=True)
class Candidate:
    """One design: its family, its parameters (for the report) and its `SweepConfig`."""

    family: str
    params: dict
    config: SweepConfig

    @property
    def duration_s(self) -> float:
        return self.config.n_steps / self.config.sample_rate_hz


def family_candidates(
    family: str,
    spec: dict,
    base: SweepConfig,
    centre_hz: float,
    devices: DeviceClass | None = None,
    max_amplitude: float | None = None,
):
    """The candidates of one design family from its grid `spec` (docs/design.md §17).

    chirp: `half_span_hz`, `duration_s`; stepped: `half_span_hz`, `step_hz`, `dwell_s`;
    multisine: `half_span_hz`, `n_tones`, `duration_s` (lists). `amplitude`: one value, or
    `"max"` (the default with `devices`): per candidate the largest that does not clip
    (`amplitude_limit`, σ ∝ 1/a); without `devices` the default is `base`'s amplitude.
    """
    if family not in STIMULUS_KINDS:
        raise ValueError(f"unknown design family {family!r} ({', '.join(STIMULUS_KINDS)})")
    cls = STIMULUS_KINDS[family]
    amp = spec.get("amplitude", "max" if devices is not None else base.stimulus.amplitude)
    if amp == "max" and devices is None:
        raise ValueError("amplitude 'max' needs the device class")
    if amp != "max" and not (
        isinstance(amp, int | float) and not isinstance(amp, bool) and amp > 0
    ):
        raise ValueError(f"amplitude must be a number > 0 or 'max', got {amp!r}")
    # The grid's keys: the stimulus's own constructor fields, in their order.
    keys = [f.name for f in dataclasses.fields(cls) if f.name not in _COMMON_FIELDS]
    out = []
    for h in spec["half_span_hz"]:
        for values in itertools.product(*(spec[k] for k in keys)):
            given = dict(zip(keys, values, strict=True))
            own = {k: int(v) if k in cls.integer_keys else float(v) for k, v in given.items()}
            p = {"half_span_hz": h, **given, **{k: own[k] for k in cls.integer_keys}}
            a = 1.0 if amp == "max" else float(amp)
            st = cls(start_hz=centre_hz - h, stop_hz=centre_hz + h, amplitude=a, **own)
            cfg = dataclasses.replace(base, stimulus=st)
            if amp == "max":
                limit = amplitude_limit(cfg, devices, max_amplitude)
                cfg = dataclasses.replace(
                    cfg, stimulus=dataclasses.replace(st, amplitude=limit.amplitude)
                )
                p["amplitude"] = limit.amplitude
            out.append(Candidate(family, p, cfg))
    return out


_COMMON_FIELDS = ("start_hz", "stop_hz", "amplitude")


def peak_reading_lsb(config: SweepConfig, device: DriveMode) -> float:
    r"""Bound on the steady-state $|x_m|$: $a g|H(f)|$ at the peak $Q/\omega^2$ for a sweep,
    $\sum_m a_m g|H(f_m)|$ for a multisine (each tone at its own gain; triangle inequality)."""
    return config.stimulus.peak_reading_bound(
        float(device.f_hz), float(device.Q), float(device.gain)
    )


PEAK_SCAN_POINTS = 201
"""Frequencies across the class's f range at which the worst peak reading is sought (a
multisine's bound peaks where f meets a tone; 201 points resolve the half-power width
$f/Q$ of the small test chain 250-fold)."""


def worst_peak_reading(config: SweepConfig, devices: DeviceClass) -> tuple[float, DriveMode]:
    r"""The largest `peak_reading_lsb` over the spread and the device giving it.

    $|H|$ grows with Q and the reading with the gain, so the worst device has Q and gain
    at the top of their spreads; its f is scanned across the f range (`PEAK_SCAN_POINTS`,
    endpoints included: a single sine's $Q/\omega^2$ is largest at the lowest f).
    """
    q_hi = devices.Q * (1.0 + devices.spread_Q)
    g_hi = devices.gain * (1.0 + devices.spread_gain)
    lo, hi = devices.f_range()
    fs = np.linspace(lo, hi, PEAK_SCAN_POINTS) if hi > lo else np.array([lo])
    peaks = [config.stimulus.peak_reading_bound(float(f), q_hi, g_hi) for f in fs]
    i = int(np.argmax(peaks))
    return float(peaks[i]), DriveMode(float(fs[i]), q_hi, devices.loop_delay_s, g_hi)


def adc_headroom_lsb(config: SweepConfig, devices: DeviceClass) -> float | None:
    """Full scale $2^{b-1}$ less 4σ of noise: the largest peak reading that does not clip."""
    if config.adc_bits is None:
        return None
    return 2.0 ** (config.adc_bits - 1) - 4.0 * devices.noise_lsb


@dataclass(frozen=True)
class AmplitudeLimit:
    """The largest drive amplitude of a design, and the constraint that sets it."""

    amplitude: float
    constraint: str
    worst_device: DriveMode | None = None

    def to_json(self) -> dict:
        d = self.worst_device
        return {
            "amplitude": self.amplitude,
            "active_constraint": self.constraint,
            "worst_device": None
            if d is None
            else {"f_hz": float(d.f_hz), "Q": float(d.Q), "gain": float(d.gain)},
        }


def _round_down(x: float, digits: int = 4) -> float:
    e = math.floor(math.log10(x)) - (digits - 1)
    return math.floor(x / 10.0**e) * 10.0**e


def amplitude_limit(
    config: SweepConfig, devices: DeviceClass, max_amplitude: float | None = None
) -> AmplitudeLimit:
    r"""The largest amplitude of `config`'s stimulus (rounded down to 4 digits) that does not
    clip the ADC at the resonance peak of the worst device (`worst_peak_reading`), nor
    exceed `max_amplitude` (the DAC's full-scale code, if given).

    Every σ of a design scales as $1/a$ at a fixed noise (the chain is linear in the drive,
    so $J \propto a$), so the best amplitude is always this limit: a constraint, named.
    """
    headroom = adc_headroom_lsb(config, devices)
    if headroom is None and max_amplitude is None:
        raise ValueError("amplitude 'max' needs an ADC word length or a DAC limit (max_amplitude)")
    a0 = config.stimulus.amplitude
    adc = None
    if headroom is not None:
        peak, worst = worst_peak_reading(config, devices)
        adc = headroom / (peak / a0)
    if max_amplitude is not None and (adc is None or max_amplitude <= adc):
        return AmplitudeLimit(
            float(max_amplitude), f"the DAC's full-scale code {max_amplitude:g}", None
        )
    if adc <= 0:
        raise ValueError("the ADC noise alone fills the ADC's range: no amplitude fits")
    a = _round_down(adc)
    why = (
        f"no ADC clipping at the resonance peak of the worst device (f = {worst.f_hz:.6g} Hz, "
        f"Q = {worst.Q:.6g}, gain = {worst.gain:.4g}): peak reading plus 4σ of noise "
        f"below 2^{config.adc_bits - 1} LSB"
    )
    return AmplitudeLimit(a, why, worst)


def check_constraints(candidate: Candidate, devices: DeviceClass) -> list[str]:
    """The hardware constraints a candidate violates, named (empty: feasible)."""
    cfg = candidate.config
    st = cfg.stimulus
    bad = []
    if max(st.start_hz, st.stop_hz) >= 0.5 * cfg.sample_rate_hz:
        bad.append("stimulus at or above Nyquist")
    lo, hi = devices.required_band()
    if not (st.start_hz <= lo and st.stop_hz >= hi):
        bad.append(f"resonance not inside the band for every device (needs {lo:.4f}–{hi:.4f} Hz)")
    headroom = adc_headroom_lsb(cfg, devices)
    if headroom is not None:
        peak, _ = worst_peak_reading(cfg, devices)
        full = 2.0 ** (cfg.adc_bits - 1)
        if peak >= headroom:
            bad.append(
                f"ADC clips at the resonance peak ({peak + full - headroom:.3g} >= {full:.0f} LSB)"
            )
    return bad


# --- the search -------------------------------------------------------------------


@dataclass
class Evaluation:
    """One candidate's predictions: nominal, worst device, and why it is infeasible."""

    candidate: Candidate
    nominal: Prediction
    worst: dict = field(default_factory=dict)  # name -> worst std over the devices
    worst_device: dict = field(default_factory=dict)  # name -> device label
    violations: list = field(default_factory=list)
    checked_class: bool = False

    def to_json(self) -> dict:
        return {
            "family": self.candidate.family,
            "params": self.candidate.params,
            "duration_s": self.candidate.duration_s,
            "nominal_std": self.nominal.stds(),
            "worst_std": self.worst,
            "worst_device": self.worst_device,
            "violations": self.violations,
            "checked_class": self.checked_class,
        }


def _group_by_shape(cands):
    groups: dict = {}
    for c in cands:
        groups.setdefault(_structure_key(c.config), []).append(c)
    return list(groups.values())


def _q_identified(stds: dict, q: float) -> bool:
    return stds["Q"] / q <= MAX_RELATIVE_STD_Q


def search(
    candidates: list[Candidate],
    devices: DeviceClass,
    targets: Targets,
    *,
    bank: JacobianBank | None = None,
    progress: Callable[[int], None] | None = None,
    cache: dict | None = None,
    whole_class: bool = False,
) -> list[Evaluation]:
    """Evaluate `candidates` for the nominal device, then the class for those that pass.

    A candidate is feasible when no hardware constraint is violated (`check_constraints`,
    and Q identified: relative std <= `MAX_RELATIVE_STD_Q` for every device) and every
    target is met for the worst device; the class (`DeviceClass.devices`) is evaluated
    only for candidates that meet the targets nominally, shortest first, until one per
    family is feasible (with `whole_class`: every one that meets them nominally). `cache`
    (key -> `Evaluation`-like dict) skips work already done.

    **Returns:** the `Evaluation` of every candidate.
    """
    bank = JacobianBank() if bank is None else bank
    cache = {} if cache is None else cache
    evals: list[Evaluation] = []
    for group in _group_by_shape(candidates):
        todo = [c for c in group if _key(c) not in cache]
        preds = bank.predict_many([(c.config, devices.nominal) for c in todo], devices.noise_lsb)
        for c, p in zip(todo, preds, strict=True):
            cache[_key(c)] = {"nominal": p}
        for c in group:
            ev = Evaluation(c, cache[_key(c)]["nominal"], violations=check_constraints(c, devices))
            evals.append(ev)
            if progress is not None:
                progress(1)
    class_devices = devices.devices()
    for family in sorted({e.candidate.family for e in evals}):
        mine = sorted(
            (e for e in evals if e.candidate.family == family), key=lambda e: e.candidate.duration_s
        )
        for ev in mine:
            if ev.violations or not targets.met(ev.nominal.stds()):
                continue
            key = _key(ev.candidate)
            if "class" not in cache[key]:
                pairs = [(ev.candidate.config, d) for _, d in class_devices]
                cache[key]["class"] = bank.predict_many(pairs, devices.noise_lsb)
            preds = cache[key]["class"]
            ev.checked_class = True
            for n in FIT_NAMES:
                stds = [p.std(n) for p in preds]
                i = int(np.argmax(stds))
                ev.worst[n] = stds[i]
                ev.worst_device[n] = class_devices[i][0]
            for (label, d), p in zip(class_devices, preds, strict=True):
                if not _q_identified(p.stds(), float(d.Q)):
                    ev.violations.append(f"Q not identified for device {label}")
            if not whole_class and not ev.violations and targets.met(ev.worst):
                break
    return evals


def _key(c: Candidate) -> str:
    return f"{c.family}:{sorted(c.params.items())}:{c.config.stimulus.amplitude}"


def feasible(ev: Evaluation, targets: Targets) -> bool:
    return ev.checked_class and not ev.violations and targets.met(ev.worst)


@dataclass
class PlanResult:
    """The evaluations, the recommendation (shortest feasible) and the reference design."""

    evaluations: list[Evaluation]
    recommended: Evaluation | None
    reference: Evaluation | None = None
    reference_equal_duration_s: float | None = None
    refinement: object | None = None
    """The `fitting.plan.refine.RefineResult` of the recommendation's band, if refined."""
