r"""What a design study is: its axes, device spread, metrics, objective and refinement.

A `Study` is plain data (no JAX here: the command line reads and checks it before any
heavy import). Its points are every combination of the values of its `axes` (a grid
over compensator settings, `SETTING_AXES`) times `devices` seeded draws of the device
from its production `Tolerances` (none: the nominal device only). Axes that change the
static `LoopConfig` (LPF orders and cutoffs, `STATIC_AXES`) split the points into
separately compiled groups (`static_groups`); within a group every point is an array
leaf and the group runs as `vmap`ped batches (`gyrojax.studies.runner`).

`load_study` reads a STUDY.toml (`data/study_example.toml` documents every key);
`quick_study` is the study of `gyrojax design --quick`.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from ..errors import ConfigError

SETTING_AXES = {
    # name -> (unit, where it goes): "design" = a `design_controller` keyword (array
    # leaves of the controller), "config" = a static `LoopConfig` field.
    "reference_offset_hz": ("Hz", "design"),
    "reference_amplitude": ("code", "design"),
    "compensator_time_constant_s": ("s", "design"),
    "reference_lpf_order": ("", "config"),
    "reference_lpf_cutoff_hz": ("Hz", "config"),
    "demod_lpf_order": ("", "config"),
    "demod_lpf_cutoff_hz": ("Hz", "config"),
}
"""The compensator settings a study may sweep, with unit and kind."""
STATIC_AXES = tuple(k for k, (_, kind) in SETTING_AXES.items() if kind == "config")
INTEGER_AXES = ("reference_lpf_order", "demod_lpf_order")
DESIGN_KEYS = (
    "amplitude_m",
    "pll_crossover_hz",
    "agc_crossover_hz",
    "pi_zero_ratio",
    "ftr_crossover_hz",
    "compensator_time_constant_s",
    "reference_offset_hz",
    "reference_amplitude",
    "drive_limit",
    "pll_range_hz",
    "reference_on_s",
    "compensation_on_s",
)
"""The `design_controller` keywords a study's `[design]` table may hold."""
DEFAULT_DESIGN = {"compensation_on_s": 1.0, "compensator_time_constant_s": 0.25}
MINIMISABLE = (
    "settling_time_s",
    "abs_bias_true_deg",
    "abs_bias_fixed_point_deg",
    "ripple_dps",
    "phi0_jitter_deg",
    "arw_penalty",
)
"""Metrics an `Objective` may minimise (worst case over the devices of a setting)."""
REFINE_VARIABLES = ("reference_offset_hz", "reference_amplitude", "compensator_time_constant_s")


@dataclass(frozen=True)
class Axis:
    """One study axis: a `SETTING_AXES` name and its values (a grid line)."""

    name: str
    values: tuple

    def __post_init__(self):
        if self.name not in SETTING_AXES:
            raise ConfigError(
                f"axis {self.name!r} is not a study setting; choose from {', '.join(SETTING_AXES)}"
            )
        vals = tuple(self.values)
        if not vals:
            raise ConfigError(f"axis {self.name}: needs at least one value")
        cast = int if self.name in INTEGER_AXES else float
        try:
            vals = tuple(cast(v) for v in vals)
        except (TypeError, ValueError):
            raise ConfigError(f"axis {self.name}: values must be numbers, got {vals}") from None
        if len(set(vals)) != len(vals):
            raise ConfigError(f"axis {self.name}: values must be distinct, got {vals}")
        if not all(math.isfinite(v) and v > 0 for v in vals):
            raise ConfigError(f"axis {self.name}: values must be finite and > 0, got {vals}")
        object.__setattr__(self, "values", vals)

    @property
    def unit(self) -> str:
        return SETTING_AXES[self.name][0]

    @property
    def static(self) -> bool:
        return self.name in STATIC_AXES


@dataclass(frozen=True)
class Tolerances:
    r"""Production spread of the device, one standard deviation of a Gaussian each.

    Draws are about the paper's calibrated instrument (`gyrojax.calibration`); the
    controller stays the one designed for the nominal device (one design per line).

    - `fx_hz_std`: drive frequency $f_x$ (Hz).
    - `split_hz_std`: mode split $f_y - f_x$ (Hz), independent of $f_x$.
    - `qx_rel_std`, `qy_rel_std`: relative $Q_x$, $Q_y$.
    - `loop_delay_s_std`: loop delay $\tau$ (s; 50 ns is 0.06° at $f_x$).
    - `kxy_rel_std`, `dxy_rel_std`: relative quadrature and damping couplings (the pair
      stays symmetric).
    """

    fx_hz_std: float = 1.0
    split_hz_std: float = 0.5
    qx_rel_std: float = 0.05
    qy_rel_std: float = 0.05
    loop_delay_s_std: float = 50e-9
    kxy_rel_std: float = 0.2
    dxy_rel_std: float = 0.2

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"devices.{f.name} must be a finite number >= 0, got {v!r}")
        for name in ("qx_rel_std", "qy_rel_std"):
            if getattr(self, name) >= 0.3:
                raise ConfigError(f"devices.{name} must be < 0.3 (Q stays positive)")


@dataclass(frozen=True)
class Objective:
    """The stated objective: minimise `minimise` subject to the limits (None: no limit).

    Each metric is the worst case over the devices of a setting, and a setting is
    feasible only when every device locked and settled.
    """

    minimise: str = "settling_time_s"
    bias_limit_deg: float | None = 0.02
    ripple_limit_dps: float | None = None
    arw_penalty_limit: float | None = None
    jitter_limit_deg: float | None = None

    def __post_init__(self):
        if self.minimise not in MINIMISABLE:
            raise ConfigError(
                f"objective.minimise must be one of {', '.join(MINIMISABLE)}, got {self.minimise!r}"
            )
        for name in ("bias_limit_deg", "ripple_limit_dps", "arw_penalty_limit", "jitter_limit_deg"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int | float) and v > 0):
                raise ConfigError(f"objective.{name} must be a number > 0, got {v!r}")


@dataclass(frozen=True)
class RefineSpec:
    r"""Gradient refinement of the recommended setting (`gyrojax.studies.refine`).

    Objective $J = \sqrt{b^2 + b_0^2} + w\,T_p$: $b$ the settled bias against the true
    $\varphi_e(f_d)$ (deg), $b_0$ = `bias_floor_deg` smooths $|b|$ at 0, $T_p$ the
    settling proxy (s) and $w$ = `settling_weight_deg_per_s`.

    - `variables`: continuous settings to move (`REFINE_VARIABLES`).
    - `steps`: accepted gradient steps at most.
    - `trust`: largest step, as a fraction of each variable's value.
    """

    variables: tuple = REFINE_VARIABLES
    steps: int = 3
    settling_weight_deg_per_s: float = 0.01
    bias_floor_deg: float = 1e-4
    trust: float = 0.2

    def __post_init__(self):
        vs = tuple(self.variables)
        bad = [v for v in vs if v not in REFINE_VARIABLES]
        if bad or not vs or len(set(vs)) != len(vs):
            raise ConfigError(
                f"refine.variables must be distinct names from {', '.join(REFINE_VARIABLES)}, "
                f"got {list(vs)}"
            )
        object.__setattr__(self, "variables", vs)
        if not (isinstance(self.steps, int) and 1 <= self.steps <= 50):
            raise ConfigError(f"refine.steps must be an integer in 1..50, got {self.steps!r}")
        for name in ("settling_weight_deg_per_s", "bias_floor_deg"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and v >= 0):
                raise ConfigError(f"refine.{name} must be a number >= 0, got {v!r}")
        if not (0 < self.trust <= 0.5):
            raise ConfigError(f"refine.trust must be in (0, 0.5], got {self.trust!r}")


@dataclass(frozen=True)
class Study:
    r"""A design study (every field has a default; `load_study` reads one from TOML).

    **Run:** `name`; `duration_s`, `sample_rate_hz`, `decimation` (telemetry rows),
    `noise`, `adc_bits` (None: ideal ADC), `time_varying_plant` (needed for the delay
    drift), `seed` (noise; each device draw has its own noise key, shared by all
    settings); `design` (fixed `design_controller` keywords, `DESIGN_KEYS`).

    **Grid:** `axes` (`Axis` each; none: one point), `devices` (number of draws, 0 = the
    nominal device only), `device_seed`, `tolerances`.

    **Metrics** (`gyrojax.studies.metrics`): steady values over the last `window_s` of the
    run; settling to `settle_band_deg` from the φ0 trace at `trace_rate_hz`;
    `arw` (compare the rate-noise density in `arw_band_hz` with the same point with
    injection off; needs `noise`); `applied_rate_dps` (a scale-factor run at that
    constant rate, or None).

    **Execution:** `chunk_s` (simulated seconds per compiled call; state and metrics are
    saved after each, so a study resumes), `device_batch` (trajectories per device per
    call: results do not depend on the number of devices for a given value).

    **Output:** `objective`, `refine`, `heatmap_axes` (two axis names, or None: the
    first two with more than one value).
    """

    name: str = "study"
    duration_s: float = 6.0
    sample_rate_hz: float = 200_000.0
    decimation: int = 200
    noise: bool = True
    adc_bits: int | None = 16
    time_varying_plant: bool = False
    seed: int = 0
    design: dict = field(default_factory=lambda: dict(DEFAULT_DESIGN))
    axes: tuple = ()
    devices: int = 0
    device_seed: int = 1
    tolerances: Tolerances = Tolerances()
    window_s: float = 2.0
    settle_band_deg: float = 0.1
    trace_rate_hz: float = 100.0
    arw: bool = True
    arw_band_hz: tuple = (0.5, 5.0)
    applied_rate_dps: float | None = None
    chunk_s: float = 1.0
    device_batch: int = 8
    objective: Objective = Objective()
    refine: RefineSpec = RefineSpec()
    heatmap_axes: tuple | None = None

    def __post_init__(self):
        axes = tuple(a if isinstance(a, Axis) else Axis(*a) for a in self.axes)
        names = [a.name for a in axes]
        if len(set(names)) != len(names):
            raise ConfigError(f"axes: each setting may appear once, got {names}")
        object.__setattr__(self, "axes", axes)
        design = dict(self.design)
        bad = [k for k in design if k not in DESIGN_KEYS]
        if bad:
            raise ConfigError(
                f"design: unknown keys {bad}; design_controller takes {', '.join(DESIGN_KEYS)}"
            )
        object.__setattr__(self, "design", design)
        object.__setattr__(self, "arw_band_hz", tuple(float(v) for v in self.arw_band_hz))
        if self.heatmap_axes is not None:
            hm = tuple(self.heatmap_axes)
            if len(hm) != 2 or hm[0] == hm[1] or not set(hm) <= set(names):
                raise ConfigError(f"plot.heatmap must name two different study axes, got {hm}")
            object.__setattr__(self, "heatmap_axes", hm)
        self._check()

    def _check(self):
        def positive(name):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"study.{name} must be a finite number > 0, got {v!r}")
            return v

        for name in ("duration_s", "sample_rate_hz", "window_s", "settle_band_deg"):
            positive(name)
        for name in ("decimation", "device_batch"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"study.{name} must be an integer >= 1, got {v!r}")
        if not (isinstance(self.devices, int) and 0 <= self.devices <= 100_000):
            raise ConfigError(
                f"devices.count must be an integer in 0..100000, got {self.devices!r}"
            )
        for name in ("seed", "device_seed"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 0 <= v < 2**63):
                raise ConfigError(f"study.{name} must be an integer in 0..2**63-1, got {v!r}")
        out_rate = self.output_rate_hz
        trace = positive("trace_rate_hz")
        ratio = out_rate / trace
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(
                f"study.trace_rate_hz ({trace:g}) must divide the telemetry rate ({out_rate:g} Hz)"
            )
        positive("chunk_s")
        on = self.compensation_on_s
        if self.duration_s - self.window_s <= on:
            raise ConfigError(
                f"study.window_s ({self.window_s:g} s) must end the run after the compensator "
                f"switches on at {on:g} s and has time to settle: duration_s "
                f"({self.duration_s:g}) - window_s must be > {on:g}"
            )
        lo, hi = self.arw_band_hz if len(self.arw_band_hz) == 2 else (0.0, 0.0)
        if not 0 < lo < hi < 0.5 * trace:
            raise ConfigError(
                f"metrics.arw_band_hz must be [low, high] with 0 < low < high < half the "
                f"trace rate ({0.5 * trace:g} Hz), got {list(self.arw_band_hz)}"
            )
        if self.arw and self.noise and 1.0 / lo > self.window_s:
            raise ConfigError(
                f"metrics.arw_band_hz: the lowest frequency {lo:g} Hz needs a window of at "
                f"least {1.0 / lo:g} s, metrics window_s is {self.window_s:g} s"
            )
        for off in self.values_of("reference_offset_hz"):
            if not off < 0.4 * out_rate:
                raise ConfigError(
                    f"reference_offset_hz {off:g} Hz: the rate-output ripple at the offset "
                    f"is read from the telemetry, which needs offsets below 0.4x its rate "
                    f"({0.4 * out_rate:g} Hz); lower study.decimation"
                )
        o = self.objective
        if (o.minimise == "arw_penalty" or o.arw_penalty_limit is not None) and not (
            self.arw and self.noise
        ):
            raise ConfigError(
                "objective: the ARW penalty is measured only with study.noise and metrics.arw on"
            )
        if self.applied_rate_dps is not None and not (
            math.isfinite(self.applied_rate_dps) and self.applied_rate_dps != 0
        ):
            raise ConfigError(
                f"metrics.applied_rate_dps must be a nonzero number, got {self.applied_rate_dps!r}"
            )

    # --- derived ---------------------------------------------------------------------

    @property
    def output_rate_hz(self) -> float:
        return self.sample_rate_hz / self.decimation

    @property
    def compensation_on_s(self) -> float:
        return float(self.design.get("compensation_on_s", 20.0))

    @property
    def shape(self) -> tuple[int, ...]:
        """The dataset's shape: the axes in order, then `device` when devices > 0."""
        return tuple(len(a.values) for a in self.axes) + ((self.devices,) if self.devices else ())

    @property
    def dims(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.axes) + (("device",) if self.devices else ())

    @property
    def n_settings(self) -> int:
        return math.prod(len(a.values) for a in self.axes)

    @property
    def n_points(self) -> int:
        return self.n_settings * max(1, self.devices)

    @property
    def n_devices_or_nominal(self) -> int:
        return max(1, self.devices)

    @property
    def kinds(self) -> tuple[str, ...]:
        """Runs per point: `main`, `off` (injection off, for the ARW penalty), `rated`."""
        kinds = ["main"]
        if self.arw and self.noise:
            kinds.append("off")
        if self.applied_rate_dps is not None:
            kinds.append("rated")
        return tuple(kinds)

    def values_of(self, name: str) -> tuple:
        """The values `name` takes in the study (its axis, else the fixed value)."""
        for a in self.axes:
            if a.name == name:
                return a.values
        if name in self.design:
            return (self.design[name],)
        defaults = {"reference_offset_hz": 80.0, "reference_amplitude": 0.5}
        return (defaults[name],) if name in defaults else ()

    def settings(self) -> list[dict]:
        """Every grid point as `{axis: value}`, in C order of `axes`."""
        names = [a.name for a in self.axes]
        return [dict(zip(names, v, strict=True)) for v in itertools.product(*self.values_of_axes)]

    @property
    def values_of_axes(self) -> list[tuple]:
        return [a.values for a in self.axes]

    def with_(self, **changes) -> Study:
        return replace(self, **changes)

    def to_json(self) -> dict:
        d = asdict(self)
        d["axes"] = {a.name: list(a.values) for a in self.axes}
        d["arw_band_hz"] = list(self.arw_band_hz)
        d["refine"]["variables"] = list(self.refine.variables)
        d["heatmap_axes"] = None if self.heatmap_axes is None else list(self.heatmap_axes)
        return d

    def digest(self) -> str:
        """A hash of everything that changes a result (resume refuses another study's)."""
        d = self.to_json()
        for k in ("objective", "refine", "heatmap_axes", "name"):
            d.pop(k)
        text = json.dumps(d, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def static_groups(study: Study) -> list[tuple[dict, list[int]]]:
    """The settings grouped by their static part: `[(static fields, [setting index])]`.

    Points that differ in an LPF order or cutoff need their own compilation; the groups
    come in order of first appearance on the grid.
    """
    groups: dict[tuple, list[int]] = {}
    for i, s in enumerate(study.settings()):
        key = tuple((k, s[k]) for k in STATIC_AXES if k in s)
        groups.setdefault(key, []).append(i)
    return [(dict(k), idx) for k, idx in groups.items()]


# --- TOML -------------------------------------------------------------------------------

_STUDY_KEYS = {
    "name",
    "duration_s",
    "sample_rate_hz",
    "decimation",
    "noise",
    "adc_bits",
    "time_varying_plant",
    "seed",
    "chunk_s",
    "device_batch",
}
_METRIC_KEYS = {
    "window_s",
    "settle_band_deg",
    "trace_rate_hz",
    "arw",
    "arw_band_hz",
    "applied_rate_dps",
}
_SECTIONS = ("study", "design", "axes", "devices", "metrics", "objective", "refine", "plot")


def _take(table: dict, allowed, where: str) -> dict:
    if not isinstance(table, dict):
        raise ConfigError(f"[{where}] must be a table")
    bad = sorted(set(table) - set(allowed))
    if bad:
        raise ConfigError(f"[{where}]: unknown keys {bad}; known: {', '.join(sorted(allowed))}")
    return dict(table)


def study_from_dict(doc: dict, where: str = "study") -> Study:
    """A `Study` from the tables of a STUDY.toml (see `data/study_example.toml`)."""
    bad = sorted(set(doc) - set(_SECTIONS))
    if bad:
        raise ConfigError(f"{where}: unknown tables {bad}; known: {', '.join(_SECTIONS)}")
    kw = _take(doc.get("study", {}), _STUDY_KEYS, "study")
    if kw.get("adc_bits", 16) == 0:
        kw["adc_bits"] = None  # TOML has no null: 0 means an ideal ADC
    kw.update(_take(doc.get("metrics", {}), _METRIC_KEYS, "metrics"))
    if "arw_band_hz" in kw:
        kw["arw_band_hz"] = tuple(kw["arw_band_hz"])
    design = dict(DEFAULT_DESIGN)
    design.update(_take(doc.get("design", {}), DESIGN_KEYS, "design"))
    kw["design"] = design
    axes = _take(doc.get("axes", {}), SETTING_AXES, "axes")
    for name, vals in axes.items():
        if not isinstance(vals, list):
            raise ConfigError(f"[axes] {name} must be a list of values, got {vals!r}")
    kw["axes"] = tuple(Axis(k, tuple(v)) for k, v in axes.items())
    dev = _take(
        doc.get("devices", {}), {"count", "seed"} | {f.name for f in fields(Tolerances)}, "devices"
    )
    kw["devices"] = dev.pop("count", 0)
    kw["device_seed"] = dev.pop("seed", 1)
    kw["tolerances"] = Tolerances(**dev)
    kw["objective"] = Objective(
        **_take(doc.get("objective", {}), {f.name for f in fields(Objective)}, "objective")
    )
    ref = _take(doc.get("refine", {}), {f.name for f in fields(RefineSpec)}, "refine")
    if "variables" in ref:
        ref["variables"] = tuple(ref["variables"])
    kw["refine"] = RefineSpec(**ref)
    plot = _take(doc.get("plot", {}), {"heatmap"}, "plot")
    if "heatmap" in plot:
        kw["heatmap_axes"] = tuple(plot["heatmap"])
    try:
        return Study(**kw)
    except TypeError as e:  # a wrongly typed value reaching a dataclass
        raise ConfigError(f"{where}: {e}") from None


def load_study(path) -> Study:
    """Read a STUDY.toml; a missing file, bad TOML or a bad value is a `ConfigError`."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such study file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    try:
        return study_from_dict(doc, str(path))
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def quick_study() -> Study:
    """`gyrojax design --quick`: 8 settings (Δf_r × $T_c$), 3 s at 200 kHz, noise on.

    Fast compensators ($T_c$ = 0.1 and 0.2 s, switched on at 0.5 s) so that φ0 settles
    within the run; each point's ARW penalty against the same point with injection
    off. The objective: the fastest settling with |bias| ≤ 0.02° and an ARW penalty of
    at most 1.5 (a fast φ0 loop passes more noise into φ0, which mixes the quadrature
    into the rate output).
    """
    return Study(
        name="quick",
        duration_s=3.0,
        design={"compensation_on_s": 0.5, "reference_amplitude": 0.5},
        axes=(
            Axis("reference_offset_hz", (60.0, 90.0, 120.0, 200.0)),
            Axis("compensator_time_constant_s", (0.1, 0.2)),
        ),
        window_s=1.0,
        arw_band_hz=(1.0, 10.0),
        device_batch=16,
        objective=Objective(bias_limit_deg=0.02, arw_penalty_limit=1.5),
    )
