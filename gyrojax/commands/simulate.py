"""`gyrojax simulate`: synthetic recordings from the simulated instrument.

`gyrojax simulate sweep` writes a `gyrojax-sweep/1` recording (docs/design.md §5): either a
new sweep described by options (defaults: the paper's resonator and a 20 s ±2 Hz chirp),
or, with `--like SIDECAR.json`, the sweep a sidecar describes, for the device of its
`truth` block, or without one (a plan's `recommended.json`) of its `assumed` block, the
device options, or their defaults. `gyrojax simulate closed-loop` comes from
`gyrojax.commands.closed_loop`.

The sweep is computed on the CPU whatever accelerator is present, so that a seed gives
the same bytes on every run (a 20 s sweep takes about 2 s there).
"""

from __future__ import annotations

import sys
import warnings

from .. import paper
from . import closed_loop
from .options import UsageError, add_noise, add_out_stem, add_seed

PAPER_F_HZ = paper.FX_HZ
PAPER_Q = paper.QX
PAPER_PHASE_DELAY_DEG = paper.PHASE_DELAY_DEG

DEFAULT_NOISE_LSB = 3.0
"""ADC noise of a new sweep, LSB rms per controller sample.

A full-scale sine of a 20-bit converter is $2^{19}/\\sqrt2$ = 370 728 LSB rms; precision
20-bit SAR ADCs specify an SNR of about 100–104 dB, i.e. 2.3–3.7 LSB rms of noise.
3 LSB rms is an SNR of 101.8 dB (16.6 effective bits). The rounding to integer LSB
adds its own $1/\\sqrt{12}$ = 0.29 LSB rms on top.
"""

DEFAULT_SPAN_HZ = {"chirp": 2.0, "stepped": 1.0, "multisine": 1.0}
"""Half-width of the default sweep around `--f-hz`, per stimulus kind."""

# Options of a new sweep: (flag, type, default, help). Every default is None in argparse
# so that `--like` can tell which ones were given; the defaults below fill in the rest.
SWEEP_OPTIONS = (
    ("--kind", str, "chirp", "stimulus: linear 'chirp', 'stepped' sine or 'multisine'"),
    (
        "--start-hz",
        float,
        None,
        "first frequency (default: f_hz - 2 Hz chirp, - 1 Hz stepped; a chirp runs down "
        "when it is above --stop-hz)",
    ),
    ("--stop-hz", float, None, "last frequency (default: f_hz + 2 Hz chirp, + 1 Hz stepped)"),
    ("--duration-s", float, 20.0, "chirp or multisine duration"),
    ("--n-tones", int, 12, "multisine: tones from --start-hz to --stop-hz (Schroeder phases)"),
    ("--step-hz", float, 0.1, "stepped sweep: frequency step"),
    ("--dwell-s", float, 2.0, "stepped sweep: time on each step"),
    ("--amplitude", float, 1.0, "drive code amplitude a, u_k = a sin(theta_k)"),
    ("--sample-rate-hz", float, 200_000.0, "controller sample rate f_s"),
    ("--decimation", int, 200, "controller samples per output row"),
    ("--lpf-order", int, 2, "Butterworth LPF order of the demodulator"),
    ("--lpf-cutoff-hz", float, 20.0, "LPF cutoff"),
    ("--demod-phase-deg", float, 0.0, "demodulation initial phase phi_0"),
    ("--adc-bits", int, 20, "ADC width; 0 for an unquantised ADC"),
    ("--f-hz", float, PAPER_F_HZ, "device: natural frequency of the drive mode"),
    ("--q", float, PAPER_Q, "device: quality factor"),
    ("--gain", float, 1e10, "device: ADC reading per unit displacement, LSB/m"),
)
DELAY_OPTIONS = (
    ("--loop-delay-s", float, None, "device: transport delay tau"),
    (
        "--phase-delay-deg",
        float,
        PAPER_PHASE_DELAY_DEG,
        "device: phase delay phi_e at f_hz, sets tau (docs/design.md §3)",
    ),
)
STIMULUS_KIND_NAMES = ("chirp", "stepped", "multisine")
"""`--kind`'s choices: the keys of `gyrojax.stimulus.STIMULUS_KINDS`, written out so that
`--help` does not import jax (a test checks they agree)."""
KIND_ONLY = {
    "duration_s": ("chirp", "multisine"),
    "n_tones": ("multisine",),
    "step_hz": ("stepped",),
    "dwell_s": ("stepped",),
}
"""The options only some kinds take: each kind's `sidecar_keys` (a test checks they agree)."""


def _dest(flag: str) -> str:
    return flag.lstrip("-").replace("-", "_")


def register(subparsers) -> None:
    """Add `simulate` with its `sweep` and `closed-loop` subcommands."""
    parser = subparsers.add_parser(
        "simulate",
        help="simulate recordings (sweeps, the closed loop)",
        description="Simulate the instrument and write recordings with their sidecars.",
    )
    sub = parser.add_subparsers(dest="simulate_command", metavar="WHAT", required=True)
    _register_sweep(sub)
    closed_loop.register(sub)


def _register_sweep(sub) -> None:
    p = sub.add_parser(
        "sweep",
        help="simulate an open-loop frequency sweep recording (gyrojax-sweep/1)",
        description=(
            "Simulate an open-loop frequency sweep of the drive mode and write STEM.csv and "
            "STEM.json (gyrojax-sweep/1, with a 'truth' block). With --like, re-simulate the "
            "sweep and device a synthetic recording's sidecar describes; otherwise describe "
            "a new sweep with the options below (defaults: the paper's resonator, a 20 s "
            "+-2 Hz chirp at 200 kHz)."
        ),
    )
    add_out_stem(p)
    p.add_argument(
        "--like",
        metavar="SIDECAR",
        help="re-simulate the sweep this sidecar (STEM.json) describes. With a 'truth' block "
        "(a synthetic recording) that device, combined only with --seed, --noise/--no-noise, "
        "--noise-lsb. Without one (a plan's recommended.json, a measured recording) the "
        "device is its 'assumed' block (written by gyrojax plan) where present, each value "
        "replaceable by the device options (--f-hz, --q, --gain, --loop-delay-s or "
        "--phase-delay-deg), else those options or their defaults; the noise is "
        "--noise-lsb, else assumed.noise_lsb, else controller.adc_noise_lsb, else the "
        "default. A printed line says which device was simulated and from where",
    )
    add_noise(
        p,
        "add white Gaussian ADC noise, or with --no-noise only the ADC's rounding "
        "(default: --noise)",
    )
    p.add_argument(
        "--noise-lsb",
        type=float,
        default=None,
        help=f"ADC noise, LSB rms per controller sample (default: {DEFAULT_NOISE_LSB:g}, "
        "or with --like the sidecar's truth.noise_lsb, assumed.noise_lsb or "
        "controller.adc_noise_lsb)",
    )
    add_seed(p, default=None, what="the noise (default: 0, or the seed the --like sidecar records)")
    group = p.add_argument_group("new sweep (not with --like)")
    for flag, kind, default, text in SWEEP_OPTIONS:
        extra = {"choices": STIMULUS_KIND_NAMES} if flag == "--kind" else {}
        if default is not None:
            text = f"{text} (default: {default:g})" if kind is not str else f"{text} ({default})"
        group.add_argument(flag, type=kind, default=None, help=text, **extra)
    delay = group.add_mutually_exclusive_group()
    for flag, kind, default, text in DELAY_OPTIONS:
        if default is not None:
            text = f"{text} (default: {default:g})"
        delay.add_argument(flag, type=kind, default=None, help=text)
    p.set_defaults(func=run_sweep)


def run_sweep(args) -> int:
    """`gyrojax simulate sweep`: build device and config, simulate, write, summarise."""
    import jax

    from ..errors import AdcClipping
    from ..io import write_sweep
    from ..params import DriveMode, phase_delay_deg
    from ..sweep import MAX_LOOP_DELAY_S
    from ..synthetic import synthesize_sweep

    # A malformed --like sidecar is a RecordingError, an impossible sweep a ConfigError
    # (SweepConfig refuses it): both reach gyrojax.cli as exit 2 with their message.
    if args.like is not None:
        truth, config, noise_lsb, seed = _like(args)
    else:
        truth, config, noise_lsb, seed = _new(args)

    f_hz, tau = truth["f_hz"], truth["loop_delay_s"]
    if not 0.0 <= tau <= MAX_LOOP_DELAY_S:
        raise UsageError(
            f"loop delay {tau:g} s is outside 0..{MAX_LOOP_DELAY_S:g} s, the range the sweep "
            f"model represents (phase delay {phase_delay_deg(f_hz, tau, config.sample_rate_hz):g}"
            f" deg at {f_hz:g} Hz)"
        )
    with jax.default_device(jax.devices("cpu")[0]), warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always", AdcClipping)
        device = DriveMode(f_hz, truth["Q"], tau, truth["gain"])
        recording = synthesize_sweep(device, config, noise_lsb=noise_lsb, seed=seed)
    recording.sidecar = {"simulation": {"generator": "gyrojax simulate sweep", "seed": seed}}
    csv_file, json_file = write_sweep(args.out, recording)

    st = config.stimulus
    noise = f"noise {noise_lsb:g} LSB rms, seed {seed}" if noise_lsb else "no ADC noise"
    phi = recording.truth["phase_delay_deg"]
    print(
        f"wrote {csv_file} and {json_file}: {st.kind} {st.start_hz:g}-{st.stop_hz:g} Hz over "
        f"{st.duration_s:g} s, {config.n_rows} rows; f {f_hz:g} Hz, Q {truth['Q']:g}, "
        f"phase delay {phi:.3f} deg (tau {tau * 1e6:.4f} us); {noise}"
    )
    for warning in w:
        print(f"warning: {warning.message}", file=sys.stderr)
    return 0


def _noise(args, default: float) -> float:
    if args.noise_lsb is not None and not args.noise_lsb >= 0:
        raise UsageError(f"--noise-lsb must be >= 0, got {args.noise_lsb:g}")
    if not args.noise:
        if args.noise_lsb:
            raise UsageError(f"--no-noise contradicts --noise-lsb {args.noise_lsb:g}")
        return 0.0
    return default if args.noise_lsb is None else args.noise_lsb


def _seed(args, default: int) -> int:
    seed = default if args.seed is None else args.seed
    if not 0 <= seed < 2**63:
        raise UsageError(f"--seed must be in 0..2**63-1, got {seed}")
    return seed


DEVICE_FLAGS = {"--f-hz": "f_hz", "--q": "Q", "--gain": "gain"}
"""The device options a truth-less `--like` sidecar takes (with `DELAY_OPTIONS`)."""


def _like(args):
    from ..io import config_from_sidecar, read_sidecar, truth_from_sidecar

    meta, side = read_sidecar(args.like)
    has_truth = "truth" in meta
    allowed = () if has_truth else (*DEVICE_FLAGS, *(flag for flag, *_ in DELAY_OPTIONS))
    given = [
        flag
        for flag, *_ in SWEEP_OPTIONS + DELAY_OPTIONS
        if getattr(args, _dest(flag)) is not None and flag not in allowed
    ]
    if given:
        also = "" if has_truth else "; without 'truth' also the device options"
        raise UsageError(
            f"--like takes the sweep{' and the device' if has_truth else ''} from its sidecar; "
            f"{given[0]} cannot be combined with it (only --seed, --noise/--no-noise, "
            f"--noise-lsb{also})"
        )
    config = config_from_sidecar(meta, side)
    recorded = meta.get("simulation", {})
    recorded_seed = recorded.get("seed", 0) if isinstance(recorded, dict) else 0
    if isinstance(recorded_seed, bool) or not isinstance(recorded_seed, int):
        raise UsageError(f"{side}: key 'simulation.seed' must be an integer, got {recorded_seed!r}")
    if has_truth:
        truth = truth_from_sidecar(meta, side)
        print(f"device: {_describe(truth)} (the 'truth' block of {side})")
        return truth, config, _noise(args, truth["noise_lsb"]), _seed(args, recorded_seed)
    truth, origin = _untruthful_device(args, meta, side, config)
    print(f"device: {_describe(truth)} ({origin})")
    return truth, config, _noise(args, truth["noise_lsb"]), _seed(args, recorded_seed)


def _describe(truth: dict) -> str:
    return (
        f"f {truth['f_hz']:.10g} Hz, Q {truth['Q']:.8g}, tau {truth['loop_delay_s']:.6g} s, "
        f"gain {truth['gain']:.6g}"
    )


def _untruthful_device(args, meta: dict, side, config):
    """The device for a sidecar without `truth`: its `assumed` block (gyrojax plan's), each
    value replaceable by an option; without the block the options or their defaults."""
    from ..io import adc_noise_key, assumed_from_sidecar
    from ..params import loop_delay_from_phase

    assumed = assumed_from_sidecar(meta, side)
    defaults = {flag: default for flag, _, default, _ in SWEEP_OPTIONS + DELAY_OPTIONS}
    truth, origin = {}, {}
    for flag, key in DEVICE_FLAGS.items():
        value = getattr(args, _dest(flag))
        if value is not None:
            if not value > 0:
                raise UsageError(f"{flag} must be > 0, got {value:g}")
            truth[key], origin[key] = float(value), flag
        elif assumed is not None:
            truth[key], origin[key] = assumed[key], "assumed"
        else:
            truth[key], origin[key] = float(defaults[flag]), "default"
    fs = config.sample_rate_hz
    if args.loop_delay_s is not None:
        truth["loop_delay_s"], origin["loop_delay_s"] = args.loop_delay_s, "--loop-delay-s"
    elif args.phase_delay_deg is not None:
        tau = float(loop_delay_from_phase(args.phase_delay_deg, truth["f_hz"], fs))
        truth["loop_delay_s"], origin["loop_delay_s"] = tau, "--phase-delay-deg"
    elif assumed is not None:
        truth["loop_delay_s"], origin["loop_delay_s"] = assumed["loop_delay_s"], "assumed"
    else:
        phi = defaults["--phase-delay-deg"]
        tau = float(loop_delay_from_phase(phi, truth["f_hz"], fs))
        truth["loop_delay_s"], origin["loop_delay_s"] = tau, f"default phase delay {phi:g} deg"
    recorded_noise = adc_noise_key(meta, side)
    if assumed is not None:
        truth["noise_lsb"], origin["noise_lsb"] = assumed["noise_lsb"], "assumed"
    elif recorded_noise is not None:
        truth["noise_lsb"], origin["noise_lsb"] = recorded_noise, "controller.adc_noise_lsb"
    else:
        truth["noise_lsb"], origin["noise_lsb"] = DEFAULT_NOISE_LSB, "default"
    if args.noise_lsb is not None:
        origin["noise_lsb"] = "--noise-lsb"
    if all(v == "assumed" for v in origin.values()):
        return truth, f"the plan's 'assumed' device in {side}"
    where = f"{side} has no 'truth'" + ("" if assumed is None else ", its 'assumed' block")
    return truth, where + "; " + ", ".join(f"{k} from {v}" for k, v in origin.items())


def _new(args):
    from ..params import loop_delay_from_phase
    from ..stimulus import STIMULUS_KINDS
    from ..sweep import SweepConfig
    from ..validation import check_adc_bits, check_band, check_either_way, check_positive

    opt = {}
    for flag, _, default, _ in SWEEP_OPTIONS + DELAY_OPTIONS:
        value = getattr(args, _dest(flag))
        opt[_dest(flag)] = default if value is None else value
    kind = opt["kind"]
    for name, only in KIND_ONLY.items():
        if getattr(args, name) is not None and kind not in only:
            flag = "--" + name.replace("_", "-")
            raise UsageError(f"{flag} applies to --kind {' or '.join(only)}, not --kind {kind}")
    for name in ("f_hz", "q", "gain", "amplitude"):
        check_positive(opt[name], f"--{name.replace('_', '-')}")

    f_hz, fs = opt["f_hz"], opt["sample_rate_hz"]
    span = DEFAULT_SPAN_HZ[kind]
    # round() keeps f +- span at the decimal the user typed (3436.88 - 2 -> 3434.88).
    start = round(f_hz - span, 9) if opt["start_hz"] is None else opt["start_hz"]
    stop = round(f_hz + span, 9) if opt["stop_hz"] is None else opt["stop_hz"]
    # The library's rules, named by the options (ConfigError: exit 2).
    band_rule = check_either_way if kind == "chirp" else check_band  # a chirp may run down
    band_rule(start, stop, "--start-hz", "--stop-hz")
    cls = STIMULUS_KINDS[kind]
    for name in cls.sidecar_keys:
        if name not in cls.integer_keys:
            check_positive(opt[name], f"--{name.replace('_', '-')}")
    own = {name: opt[name] for name in cls.sidecar_keys}
    stimulus = cls(start_hz=start, stop_hz=stop, amplitude=opt["amplitude"], **own)
    check_adc_bits(opt["adc_bits"] or None, "--adc-bits", ideal="0")
    config = SweepConfig(
        stimulus=stimulus,
        sample_rate_hz=fs,
        demod_phase_deg=opt["demod_phase_deg"],
        lpf_order=opt["lpf_order"],
        lpf_cutoff_hz=opt["lpf_cutoff_hz"],
        decimation=opt["decimation"],
        adc_bits=opt["adc_bits"] or None,
    )
    if opt["loop_delay_s"] is not None:
        tau = opt["loop_delay_s"]
    else:
        tau = float(loop_delay_from_phase(opt["phase_delay_deg"], f_hz, fs))
    truth = {"f_hz": f_hz, "Q": opt["q"], "loop_delay_s": tau, "gain": opt["gain"]}
    return truth, config, _noise(args, DEFAULT_NOISE_LSB), _seed(args, 0)
