r"""The one parameter space of the fit and the posterior: what $\theta$ holds and means.

The solver sees the O(1) vector $\theta = [f - f_\mathrm{ref}\ (\mathrm{Hz}),
\log(Q/Q_\mathrm{ref}),\ \tau\ (\mu\mathrm{s}),\ \log(g/g_\mathrm{ref}),
\ o_I,\ o_Q\ (\mathrm{LSB})]$ about a reference point (the starting estimate); the posterior samples
$[\theta, \log\sigma]$. Each entry is declared once, with its name, unit, transform
(`"shift"`, `"log"`, `"scale"`), prior and plot symbol; nothing else indexes $\theta$ by
position.

Public names: `Parameter`, `Derived`, `ParameterSpace`, `ParameterReference`, `Prior`,
`PriorContext`, the declarations `FREQUENCY`, ..., `PHASE_DELAY`, and the spaces
`RESONATOR`, `RESONATOR_WITH_OFFSETS`.

docs/design.md §6 (the constraint), §11 ("The time-domain fit", *Parameter space*).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from gyrojax.params import DriveMode, phase_delay_deg

__all__ = [
    "wrap_degrees",
    "GAIN_PRIOR_FACTOR",
    "NOISE",
    "PHASE_DELAY",
    "Q_PRIOR_BOUNDS",
    "RESONATOR",
    "RESONATOR_WITH_OFFSETS",
    "SIGMA_PRIOR_BOUNDS_LSB",
    "TRANSFORMS",
    "Derived",
    "Parameter",
    "ParameterReference",
    "ParameterSpace",
    "Prior",
    "PriorContext",
    "Quantity",
]

TRANSFORMS = ("shift", "log", "scale")
"""How an entry of $\\theta$ maps to its physical value (see the module docstring)."""

ROLES = ("resonator", "derived", "offset", "noise")
"""What a quantity describes; results report the resonator's parameters first, then the
derived quantities, then the nuisance parameters (offsets, noise) in their order."""

Q_PRIOR_BOUNDS = (10.0, 1e7)
"""The posterior's log-uniform prior on $Q$: any MEMS resonator, scale-free."""

GAIN_PRIOR_FACTOR = 1e3
"""The gain's log-uniform prior spans this factor either side of the least-squares value."""

SIGMA_PRIOR_BOUNDS_LSB = (1e-3, 1e4)
"""The ADC noise's log-uniform (Jeffreys) prior, LSB."""


class ParameterReference(eqx.Module):
    r"""Centre of the O(1) parameter vector: $f_\mathrm{ref}$, $Q_\mathrm{ref}$, $g_\mathrm{ref}$.

    The starting estimate; $\theta = 0$ there apart from the delay. Its fields are named
    after the parameters they are the reference of (`Parameter.reference`).

    **Arguments:**

    - `f_hz`: reference frequency, Hz.
    - `Q`: reference quality factor.
    - `gain`: reference gain, LSB/(code·s²).
    """

    f_hz: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    Q: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    gain: Float[Array, ""] = eqx.field(converter=jnp.asarray)

    @classmethod
    def of(cls, device: DriveMode) -> ParameterReference:
        """The reference at a `DriveMode` (its $f$, $Q$ and gain)."""
        return cls(device.f_hz, device.Q, device.gain)


class PriorContext(NamedTuple):
    """What the posterior's prior bounds depend on besides the reference point.

    - `sweep_start_hz`, `sweep_stop_hz`: the swept band.
    - `max_loop_delay_s`: the longest delay the model represents (its delay line).
    - `max_abs_data_lsb`: the largest $|D_I|$, $|D_Q|$ of the recording.
    """

    sweep_start_hz: float
    sweep_stop_hz: float
    max_loop_delay_s: float
    max_abs_data_lsb: float


@dataclass(frozen=True)
class Prior:
    r"""A prior flat in the parameter's $\theta$ coordinate, between two bounds.

    **Arguments:**

    - `description`: what it says, in words (for documentation and reports).
    - `bounds`: `PriorContext -> (lower, upper)`, in physical units (mapped to $\theta$
      by the parameter's transform), or directly in $\theta$ when `in_theta`.
    - `in_theta`: the bounds are $\theta$ values (a gain within a factor of its
      reference: $\pm\log$ of the factor).
    """

    description: str
    bounds: Callable[[PriorContext], tuple[float, float]]
    in_theta: bool = False


@dataclass(frozen=True, kw_only=True)
class Quantity:
    """What a result reports about one quantity: name, unit, symbol, role, format.

    **Arguments:**

    - `name`: the reported name, unit included (`"f_hz"`, `"loop_delay_s"`).
    - `unit`: the physical unit (`""` for none).
    - `symbol`: LaTeX symbol for plots (without `$`).
    - `description`: in words.
    - `role`: one of `ROLES`.
    - `fmt`: format spec of a value in tables.
    """

    name: str
    unit: str
    symbol: str
    description: str
    role: str = "resonator"
    fmt: str = ".6f"

    def __post_init__(self):
        if self.role not in ROLES:
            raise ValueError(f"{self.name}: role must be one of {ROLES}, got {self.role!r}")

    @property
    def label(self) -> str:
        """Axis label: the symbol and, if any, the unit in brackets."""
        return f"${self.symbol}$" + (f" [{self.unit}]" if self.unit else "")


@dataclass(frozen=True, kw_only=True)
class Parameter(Quantity):
    r"""One entry of the parameter vector $\theta$: what it holds and what it means.

    **Arguments:** those of `Quantity`, and

    - `coordinate`: the name of the $\theta$ entry (`"df_hz"`, `"log_q"`, `"tau_us"`).
    - `meaning`: what the entry holds, in words with its unit.
    - `transform`: one of `TRANSFORMS`.
    - `reference`: the `ParameterReference` field the transform is relative to, or None.
    - `scale`: for `"scale"`, the physical value of one unit of $\theta$.
    - `prior`: the posterior's `Prior`.
    """

    coordinate: str
    meaning: str
    transform: str
    prior: Prior
    reference: str | None = None
    scale: float = 1.0

    def __post_init__(self):
        super().__post_init__()
        if self.transform not in TRANSFORMS:
            raise ValueError(f"{self.name}: transform must be one of {TRANSFORMS}")
        if self.transform == "shift" and self.reference is None:
            raise ValueError(f"{self.name}: a shift needs a reference")

    def to_physical(self, theta, ref=None, *, xp=jnp):
        """Physical value of the entry `theta`, given the reference value `ref`.

        **Arguments:**

        - `theta`: the entry (array or float).
        - `ref`: the reference value (required iff `self.reference` is set).
        - `xp`: the array module (`jax.numpy`, `numpy` or `math`).
        """
        if self.transform == "shift":
            return ref + theta
        if self.transform == "log":
            return xp.exp(theta) if ref is None else ref * xp.exp(theta)
        return theta if self.scale == 1.0 else theta * self.scale

    def from_physical(self, value, ref=None, *, xp=jnp):
        """Inverse of `to_physical`: the entry of $\\theta$ for a physical `value`."""
        if self.transform == "shift":
            return value - ref
        if self.transform == "log":
            return xp.log(value) if ref is None else xp.log(value / ref)
        return value if self.scale == 1.0 else value * (1.0 / self.scale)

    def prior_bounds(self, ref: float | None, context: PriorContext) -> tuple[float, float]:
        """The prior's bounds in $\\theta$ (floats), given the reference value `ref`."""
        lower, upper = self.prior.bounds(context)
        if self.prior.in_theta:
            return lower, upper
        return (
            self.from_physical(lower, ref, xp=math),
            self.from_physical(upper, ref, xp=math),
        )


@dataclass(frozen=True, kw_only=True)
class Derived(Quantity):
    """A reported quantity that is a function of the parameters (not an entry of $\\theta$).

    **Arguments:** those of `Quantity`, and

    - `function`: `(physical values by name, sample_rate_hz) -> value`, differentiable.
    """

    function: Callable[[Mapping[str, Array], float], Array]
    role: str = "derived"


FREQUENCY = Parameter(
    name="f_hz",
    unit="Hz",
    symbol="f",
    description="natural frequency of the drive mode",
    fmt=".9f",
    coordinate="df_hz",
    meaning="f - f_ref (Hz)",
    transform="shift",
    reference="f_hz",
    prior=Prior(
        "uniform on the swept band (the resonance is inside the sweep)",
        lambda c: (c.sweep_start_hz, c.sweep_stop_hz),
    ),
)
QUALITY = Parameter(
    name="Q",
    unit="",
    symbol="Q",
    description="quality factor",
    fmt=".4f",
    coordinate="log_q",
    meaning="log(Q/Q_ref)",
    transform="log",
    reference="Q",
    prior=Prior(
        f"log-uniform on [{Q_PRIOR_BOUNDS[0]:g}, {Q_PRIOR_BOUNDS[1]:g}] (any MEMS resonator)",
        lambda c: Q_PRIOR_BOUNDS,
    ),
)
DELAY = Parameter(
    name="loop_delay_s",
    unit="s",
    symbol=r"\tau",
    description="lumped transport delay of the loop",
    fmt=".6e",
    coordinate="tau_us",
    meaning="tau (µs)",
    transform="scale",
    scale=1e-6,
    prior=Prior(
        "uniform on [0, tau_max): a causal delay no longer than the model's delay line",
        lambda c: (0.0, c.max_loop_delay_s),
    ),
)
GAIN = Parameter(
    name="gain",
    unit="LSB/(code·s²)",
    symbol="g",
    description=(
        "ADC reading per unit drive: (LSB per metre of displacement) x (m/s² of modal "
        "acceleration per DAC code), so that g·H(f) with H in s² is LSB per code"
    ),
    fmt=".9e",
    coordinate="log_gain",
    meaning="log(g/g_ref)",
    transform="log",
    reference="gain",
    prior=Prior(
        f"log-uniform within a factor {GAIN_PRIOR_FACTOR:g} of the least-squares value",
        lambda c: (-math.log(GAIN_PRIOR_FACTOR), math.log(GAIN_PRIOR_FACTOR)),
        in_theta=True,
    ),
)


def _offset(channel: str) -> Parameter:
    """The constant offset of $D_I$ or $D_Q$ (`channel` "I" or "Q"), in LSB."""
    name = f"offset_{channel.lower()}"
    return Parameter(
        name=name,
        unit="LSB",
        symbol=f"o_{channel}",
        description=f"constant offset of D_{channel}",
        role="offset",
        coordinate=name,
        meaning=f"o_{channel} (LSB)",
        transform="scale",
        prior=Prior(
            "uniform within ± the largest |D|",
            lambda c: (-c.max_abs_data_lsb, c.max_abs_data_lsb),
        ),
    )


OFFSET_I = _offset("I")
OFFSET_Q = _offset("Q")
NOISE = Parameter(
    name="noise_lsb",
    unit="LSB",
    symbol=r"\sigma",
    description="ADC noise per controller sample (rounding included)",
    role="noise",
    coordinate="log_sigma",
    meaning="log(sigma/LSB)",
    transform="log",
    prior=Prior(
        f"log-uniform on [{SIGMA_PRIOR_BOUNDS_LSB[0]:g}, {SIGMA_PRIOR_BOUNDS_LSB[1]:g}] LSB "
        f"(Jeffreys, scale-free)",
        lambda c: SIGMA_PRIOR_BOUNDS_LSB,
    ),
)
"""The noise level the posterior samples with the fit's parameters (`with_noise`)."""

PHASE_DELAY = Derived(
    name="phase_delay_deg",
    unit="deg",
    symbol=r"\varphi_e",
    description="electronics phase delay at the fitted f, -360° f (tau + Ts/2)",
    function=lambda p, fs: phase_delay_deg(p["f_hz"], p["loop_delay_s"], fs),
)
"""$\\varphi_e = -360^\\circ f(\\tau + T_s/2)$ at the fitted $f$ (docs/design.md §3); its
uncertainty follows from the joint covariance of $f$ and $\\tau$."""

_DEVICE_FIELDS = ("f_hz", "Q", "loop_delay_s", "gain")
_OFFSET_NAMES = ("offset_i", "offset_q")


@dataclass(frozen=True)
class ParameterSpace:
    r"""The ordered parameters of $\theta$ and the quantities derived from them.

    Hashable and immutable: it travels as a static field through `jit` and `vmap`, and a
    problem built with an equal space reuses the compiled code. Use the two spaces of
    the fit, `ParameterSpace.resonator(offsets=...)`, and `with_noise()` for the
    posterior's sampling coordinates.

    **Arguments:**

    - `parameters`: the entries of $\theta$, in order.
    - `derived`: the reported functions of them (the phase delay).
    """

    parameters: tuple[Parameter, ...]
    derived: tuple[Derived, ...] = (PHASE_DELAY,)
    _index: dict = field(init=False, repr=False, compare=False, hash=False)

    def __post_init__(self):
        names = [q.name for q in (*self.parameters, *self.derived)]
        if len(set(names)) != len(names):
            raise ValueError(f"parameter space has repeated names: {names}")
        object.__setattr__(self, "_index", {p.name: i for i, p in enumerate(self.parameters)})

    @staticmethod
    def resonator(offsets: bool = False) -> ParameterSpace:
        """The fit's space: $f$, $Q$, $\\tau$, gain, and the DC offsets when `offsets`."""
        return RESONATOR_WITH_OFFSETS if offsets else RESONATOR

    def with_noise(self) -> ParameterSpace:
        """This space followed by `NOISE` ($\\log\\sigma$): the posterior's coordinates."""
        return ParameterSpace((*self.parameters, NOISE), self.derived)

    # --- the parameters -----------------------------------------------------------

    def __len__(self) -> int:
        return len(self.parameters)

    def __iter__(self) -> Iterator[Parameter]:
        return iter(self.parameters)

    def __contains__(self, name: str) -> bool:
        return name in self._index

    def __getitem__(self, name: str) -> Parameter:
        return self.parameters[self.index(name)]

    def index(self, name: str) -> int:
        """Position of the parameter `name` in $\\theta$."""
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"no parameter {name!r} (has {self.names})") from None

    @property
    def names(self) -> tuple[str, ...]:
        """Reported names of the entries of $\\theta$, in order."""
        return tuple(p.name for p in self.parameters)

    @property
    def coordinates(self) -> tuple[str, ...]:
        """Names of the entries of $\\theta$ themselves (`"df_hz"`, `"log_q"`, ...)."""
        return tuple(p.coordinate for p in self.parameters)

    @property
    def has_offsets(self) -> bool:
        """Whether $\\theta$ holds the DC offsets $o_I$, $o_Q$."""
        return _OFFSET_NAMES[0] in self._index

    @property
    def offset_slice(self) -> slice:
        """Where the offsets $(o_I, o_Q)$ sit in $\\theta$ (a space with offsets only)."""
        i = self.index(_OFFSET_NAMES[0])
        if self.index(_OFFSET_NAMES[1]) != i + 1:
            raise ValueError("the offsets must be adjacent in theta")
        return slice(i, i + 2)

    def reference_value(self, parameter: Parameter, ref: ParameterReference | None):
        """The reference value of `parameter` in `ref` (None if it has none)."""
        return None if parameter.reference is None else getattr(ref, parameter.reference)

    def value(self, name: str, theta, ref: ParameterReference | None = None):
        """Physical value of the parameter `name` at $\\theta$."""
        p = self[name]
        return p.to_physical(theta[self.index(name)], self.reference_value(p, ref))

    # --- theta <-> physical ---------------------------------------------------------

    def to_physical(self, theta, ref: ParameterReference | None = None) -> dict[str, Array]:
        """$\\theta \\mapsto$ physical values by name (differentiable)."""
        return {
            p.name: p.to_physical(theta[i], self.reference_value(p, ref))
            for i, p in enumerate(self.parameters)
        }

    def from_physical(self, values: Mapping, ref: ParameterReference | None = None) -> Array:
        """Physical values by name $\\mapsto \\theta$ (every parameter's name is needed)."""
        return jnp.stack(
            [
                p.from_physical(jnp.asarray(values[p.name], float), self.reference_value(p, ref))
                for p in self.parameters
            ]
        )

    def offsets(self, theta) -> Array:
        """$(o_I, o_Q)$ in LSB at $\\theta$; zeros for a space without offsets."""
        if not self.has_offsets:
            return jnp.zeros(2, jnp.asarray(theta).dtype)
        return theta[self.offset_slice]

    def to_device(self, theta, ref: ParameterReference) -> tuple[DriveMode, Array]:
        """$\\theta \\mapsto$ (`DriveMode`, `(offset_i, offset_q)` in LSB; zeros if absent)."""
        phys = self.to_physical(theta, ref)
        return DriveMode(*(phys[n] for n in _DEVICE_FIELDS)), self.offsets(theta)

    def from_device(self, device: DriveMode, ref: ParameterReference, offsets=None) -> Array:
        """Inverse of `to_device`; `offsets` (default zeros) is read only if the space has them."""
        values = {n: getattr(device, n) for n in _DEVICE_FIELDS}
        if self.has_offsets:
            o = jnp.zeros(2) if offsets is None else jnp.asarray(offsets, float)
            values.update(zip(_OFFSET_NAMES, o, strict=True))
        return self.from_physical(values, ref)

    # --- what results report -------------------------------------------------------

    @property
    def reported_names(self) -> tuple[str, ...]:
        """The reported quantities (docs/design.md §5): the resonator's parameters, the derived
        quantities, then the nuisance parameters (offsets, noise) in their order."""
        first = [p.name for p in self.parameters if p.role == "resonator"]
        rest = [p.name for p in self.parameters if p.role != "resonator"]
        return (*first, *(d.name for d in self.derived), *rest)

    def quantity(self, name: str) -> Quantity:
        """The `Parameter` or `Derived` reported as `name` (units, symbol, format)."""
        if name in self._index:
            return self[name]
        for d in self.derived:
            if d.name == name:
                return d
        raise KeyError(f"no quantity {name!r} (has {self.reported_names})")

    def reported(self, theta, ref: ParameterReference, sample_rate_hz: float) -> Array:
        """The `reported_names` quantities as a differentiable function of $\\theta$."""
        values = self.to_physical(theta, ref)
        for d in self.derived:
            values[d.name] = d.function(values, sample_rate_hz)
        return jnp.stack([values[n] for n in self.reported_names])

    def reported_covariance(self, theta, theta_cov, ref: ParameterReference, sample_rate_hz):
        r"""Values and covariance of `reported_names` by linear propagation.

        The covariance is $G\Sigma_\theta G^\top$ with
        $G = \partial(\text{reported})/\partial\theta$ by forward-mode autodiff; this is
        how `phase_delay_deg` gets its standard deviation from the correlated $f$ and
        $\tau$.

        **Returns:** `(values, covariance)` as numpy arrays.
        """
        values, G = _reported_and_jacobian(self, jnp.asarray(theta), ref, sample_rate_hz)
        values, G = np.asarray(values), np.asarray(G)
        with np.errstate(invalid="ignore", over="ignore"):  # a failed fit may carry inf/NaN
            return values, G @ np.asarray(theta_cov) @ G.T

    # --- the posterior's priors ------------------------------------------------------

    def prior_bounds(self, ref: ParameterReference, context: PriorContext):
        """Lower and upper prior bounds of every entry of $\\theta$ (numpy arrays)."""
        bounds = [
            p.prior_bounds(
                None if p.reference is None else float(self.reference_value(p, ref)), context
            )
            for p in self.parameters
        ]
        lower, upper = zip(*bounds, strict=True)
        return np.asarray(lower), np.asarray(upper)


@eqx.filter_jit
def _reported_and_jacobian(space: ParameterSpace, theta, ref, sample_rate_hz):
    def fn(t):
        return space.reported(t, ref, sample_rate_hz)

    return fn(theta), jax.jacfwd(fn)(theta)


RESONATOR = ParameterSpace((FREQUENCY, QUALITY, DELAY, GAIN))
"""$\\theta = [f - f_\\mathrm{ref}, \\log(Q/Q_\\mathrm{ref}), \\tau\\,(\\mu s),
\\log(g/g_\\mathrm{ref})]$: the resonator alone."""

RESONATOR_WITH_OFFSETS = ParameterSpace((FREQUENCY, QUALITY, DELAY, GAIN, OFFSET_I, OFFSET_Q))
"""`RESONATOR` followed by the DC offsets $o_I$, $o_Q$ (LSB)."""


def wrap_degrees(phi_deg, upper: float = 180.0) -> float:
    """`phi_deg` on the branch (`upper` − 360, `upper`]: the one phase wrap of the fits.

    `upper=0` is the delay branch of $\varphi_e$ (a sweep's $\tau \\in [-T_s/2,
    1/f - T_s/2)$, `fitting.sweep.steady_state`); 180 a reference phase's (−180, 180]."""
    wrapped = (float(phi_deg) - upper) % 360.0 + upper - 360.0
    return wrapped + 360.0 if wrapped <= upper - 360.0 + 1e-12 else wrapped
