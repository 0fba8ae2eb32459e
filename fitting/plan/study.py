"""A planning study from PLAN.toml (or `--quick`), run and written as plan.md, plan.json, a figure.

`PlanStudy` (`from_toml`, `quick`) holds the controller (a sidecar to copy it from), the
`fitting.plan.design.DeviceClass`, the `Targets`, the families' grids and the objective (least
duration, or best σ at a duration); `run_plan` searches, refines the best design's
duration and band (`fitting.plan.refine`), and writes `DIR/plan.json`, `DIR/plan.md`,
`DIR/front.png` and `DIR/recommended.json` (resumable from `DIR/plan_cache.json`).
docs/design.md §17; every key is in data/plan_example.toml.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gyrojax.datasets import bundled_path
from gyrojax.errors import ConfigError
from gyrojax.io import atomic_write_text, config_from_sidecar, read_sidecar, sidecar_from_config
from gyrojax.sweep import SweepConfig

from .design import (
    FIT_NAMES,
    Candidate,
    DeviceClass,
    Evaluation,
    JacobianBank,
    PlanResult,
    Prediction,
    Targets,
    amplitude_limit,
    design_values,
    family_candidates,
    feasible,
    search,
)

__all__ = ["PlanStudy", "run_plan"]

QUICK_FAMILIES = {
    "chirp": {"half_span_hz": [0.75, 1.0], "duration_s": [2.0, 3.0, 4.0, 6.0]},
    "multisine": {"half_span_hz": [0.75], "n_tones": [12], "duration_s": [3.0, 4.0, 6.0]},
    "stepped": {"half_span_hz": [0.75], "step_hz": [0.1], "dwell_s": [0.1875, 0.25, 0.375]},
}
"""The small default search of `--quick`, every amplitude at its clipping limit. Every
family shares the chirps' durations (16 stepped levels of 0.1875, 0.25, 0.375 s: 3, 4,
6 s), so each duration compiles once."""

QUICK_SPREAD = {"f_hz": 0.2, "Q": 0.05, "loop_delay_s": 0.0, "gain": 0.05}
"""The device spread `--quick` plans for around the paper's gyro: ±0.2 Hz, ±5 % Q and gain."""

QUICK_TARGET_DEG = 0.01

OBJECTIVES = ("least-duration", "best-std")
"""Least duration meeting every target for the worst device; or the least worst target
ratio (best σ) with every design at one given duration."""


@dataclass(frozen=True)
class PlanStudy:
    """What to plan: the controller's `base` config, the device class, targets, families."""

    base: SweepConfig
    devices: DeviceClass
    targets: Targets
    families: dict
    reference: SweepConfig | None = None
    source: str = "<memory>"
    objective: str = "least-duration"
    duration_s: float | None = None
    """With `objective = "best-std"`: the one duration every design is given."""
    refine: bool = True
    max_amplitude: float | None = None
    """The DAC's full-scale drive code (`[controller] max_amplitude`), if it limits."""

    def __post_init__(self):
        if self.objective not in OBJECTIVES:
            raise ConfigError(
                f"{self.source}: key 'objective.kind' must be one of {', '.join(OBJECTIVES)}, "
                f"got {self.objective!r}"
            )
        if self.objective == "best-std" and not (
            isinstance(self.duration_s, int | float) and self.duration_s > 0
        ):
            raise ConfigError(
                f"{self.source}: key 'objective.duration_s' must be > 0 for the best-std "
                f"objective, got {self.duration_s!r}"
            )

    def at_duration(self, duration_s: float) -> PlanStudy:
        """The same study with the objective "best σ at `duration_s`"."""
        return dataclasses.replace(self, objective="best-std", duration_s=float(duration_s))

    @classmethod
    def quick(cls) -> PlanStudy:
        """The paper's gyro on the bundled chirp's controller, at the noise where that 20 s
        ±2 Hz chirp gives σ(φe) = 0.01° (found by one prediction), target 0.01°."""
        path = bundled_path("chirp_20s.json")
        meta, file = read_sidecar(path)
        ref = config_from_sidecar(meta, file)
        t = meta["truth"]
        nominal = DeviceClass(t["f_hz"], t["Q"], t["loop_delay_s"], t["gain"], 1.0)
        from .design import predict

        unit = predict(ref, nominal.nominal, 0.0, JacobianBank(batch=1))
        unit = unit.std("phase_delay_deg") / math.sqrt(1 / 12)
        sigma = QUICK_TARGET_DEG / unit
        noise = math.sqrt(max(sigma**2 - (1.0 / 12.0 if ref.adc_bits else 0.0), 0.0))
        spread = {f"spread_{k}": v for k, v in QUICK_SPREAD.items()}
        devices = dataclasses.replace(nominal, noise_lsb=noise, **spread)
        return cls(
            ref,
            devices,
            Targets({"phase_delay_deg": QUICK_TARGET_DEG}),
            QUICK_FAMILIES,
            reference=ref,
            source="--quick",
        )

    @classmethod
    def from_toml(cls, path: Path) -> PlanStudy:
        """Read PLAN.toml (keys of data/plan_example.toml); `ConfigError` names the key."""
        try:
            doc = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise ConfigError(f"{path}: cannot read the plan: {e}") from None

        def need(table, key, where):
            if key not in table:
                raise ConfigError(f"{path}: missing key '{where}{key}'")
            return table[key]

        ctl = need(doc, "controller", "")
        like = Path(need(ctl, "like", "controller."))
        if not like.is_absolute():
            like = Path(path).parent / like
        meta, file = read_sidecar(like)
        base = config_from_sidecar(meta, file)
        for k in ctl:
            if k not in ("like", "max_amplitude"):
                raise ConfigError(f"{path}: unknown key 'controller.{k}' (like, max_amplitude)")
        max_amplitude = ctl.get("max_amplitude")
        if max_amplitude is not None and not (
            isinstance(max_amplitude, int | float)
            and not isinstance(max_amplitude, bool)
            and max_amplitude > 0
        ):
            raise ConfigError(
                f"{path}: key 'controller.max_amplitude' must be a number > 0, "
                f"got {max_amplitude!r}"
            )
        dev = need(doc, "device", "")
        vals = {}
        for k in ("f_hz", "Q", "loop_delay_s", "gain", "noise_lsb"):
            v = need(dev, k, "device.")
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
                raise ConfigError(f"{path}: key 'device.{k}' must be a finite number, got {v!r}")
            vals[k] = float(v)
        spread = dev.get("spread", {})
        for k, v in spread.items():
            if k not in ("f_hz", "Q", "loop_delay_s", "gain"):
                raise ConfigError(f"{path}: unknown key 'device.spread.{k}'")
            if not isinstance(v, int | float) or not v >= 0:
                raise ConfigError(f"{path}: key 'device.spread.{k}' must be >= 0, got {v!r}")
            vals[f"spread_{k}"] = float(v)
        targets = need(doc, "targets", "")
        for k, v in targets.items():
            if k not in FIT_NAMES:
                raise ConfigError(f"{path}: key 'targets.{k}' is not one of {', '.join(FIT_NAMES)}")
            if not isinstance(v, int | float) or not v > 0:
                raise ConfigError(f"{path}: key 'targets.{k}' must be > 0, got {v!r}")
        if not targets:
            raise ConfigError(f"{path}: [targets] names no σ target")
        fams = need(doc, "families", "")
        needs = {
            "chirp": ("half_span_hz", "duration_s"),
            "stepped": ("half_span_hz", "step_hz", "dwell_s"),
            "multisine": ("half_span_hz", "n_tones", "duration_s"),
        }
        for name, spec in fams.items():
            if name not in needs:
                raise ConfigError(
                    f"{path}: unknown family 'families.{name}' (chirp, stepped, multisine)"
                )
            for k in needs[name]:
                v = need(spec, k, f"families.{name}.")
                if not isinstance(v, list) or not v:
                    raise ConfigError(f"{path}: key 'families.{name}.{k}' must be a non-empty list")
        objective = doc.get("objective", {})
        for k in objective:
            if k not in ("kind", "duration_s", "refine"):
                raise ConfigError(f"{path}: unknown key 'objective.{k}' (kind, duration_s, refine)")
        refine = objective.get("refine", True)
        if not isinstance(refine, bool):
            raise ConfigError(f"{path}: key 'objective.refine' must be true or false")
        return cls(
            base,
            DeviceClass(**vals),
            Targets(dict(targets)),
            fams,
            reference=base,
            source=str(path),
            objective=objective.get("kind", "least-duration"),
            duration_s=objective.get("duration_s"),
            refine=refine,
            max_amplitude=None if max_amplitude is None else float(max_amplitude),
        )

    def grids(self) -> list[tuple[str, dict]]:
        """The families' grids; for "best-std" every duration set to `duration_s` (a
        stepped design's dwell: `duration_s` over its number of levels, per span and step)."""
        if self.objective != "best-std":
            return list(self.families.items())
        out = []
        for name, spec in self.families.items():
            if name != "stepped":
                out.append((name, {**spec, "duration_s": [self.duration_s]}))
                continue
            for h in spec["half_span_hz"]:
                for step in spec["step_hz"]:
                    levels = round(2.0 * h / step) + 1
                    one = {"half_span_hz": [h], "step_hz": [step]}
                    out.append((name, {**spec, **one, "dwell_s": [self.duration_s / levels]}))
        return out

    def candidates(self) -> list[Candidate]:
        out = []
        for name, spec in self.grids():
            try:
                out.extend(
                    family_candidates(
                        name, spec, self.base, self.devices.f_hz, self.devices, self.max_amplitude
                    )
                )
            except (ValueError, ConfigError) as e:
                raise ConfigError(f"{self.source}: families.{name}: {e}") from None
        return out


def _pred_json(p: Prediction) -> dict:
    return {
        "values": p.values.tolist(),
        "covariance": p.covariance.tolist(),
        "noise_lsb": p.noise_lsb,
    }


def _pred_of(d: dict) -> Prediction:
    return Prediction(
        FIT_NAMES, np.asarray(d["values"]), np.asarray(d["covariance"]), d["noise_lsb"]
    )


def _load_cache(path: Path) -> dict:
    if not path.exists():
        return {}
    raw = json.loads(path.read_text())
    out = {}
    for k, v in raw.items():
        out[k] = {"nominal": _pred_of(v["nominal"])}
        if "class" in v:
            out[k]["class"] = [_pred_of(p) for p in v["class"]]
    return out


def _save_cache(path: Path, cache: dict) -> None:
    raw = {}
    for k, v in cache.items():
        raw[k] = {"nominal": _pred_json(v["nominal"])}
        if "class" in v:
            raw[k]["class"] = [_pred_json(p) for p in v["class"]]
    atomic_write_text(path, json.dumps(raw))


def _refined(study: PlanStudy, best, evals, bank, cache):
    """One step on the duration of the shortest feasible chirp or multisine: the duration
    where the worst target ratio, interpolated as a power of the duration between the
    last infeasible and the first feasible grid point, reaches 1 (rounded up to 0.1 s)."""
    fam = best.candidate.family
    if fam not in ("chirp", "multisine"):
        return None
    same = [
        e
        for e in evals
        if e.candidate.family == fam
        and {k: v for k, v in e.candidate.params.items() if k != "duration_s"}
        == {k: v for k, v in best.candidate.params.items() if k != "duration_s"}
        and e.candidate.duration_s < best.candidate.duration_s
    ]
    if not same:
        return None
    prev = max(same, key=lambda e: e.candidate.duration_s)
    r1 = study.targets.worst_ratio(best.worst)
    # The shorter design's worst device is not evaluated: scale its nominal ratio by the
    # worst-to-nominal ratio of the feasible one.
    r0 = study.targets.worst_ratio(prev.nominal.stds()) * r1
    r0 /= study.targets.worst_ratio(best.nominal.stds())
    t0, t1 = prev.candidate.duration_s, best.candidate.duration_s
    if not (r0 > 1 >= r1) or r0 <= r1:
        return None
    slope = math.log(r1 / r0) / math.log(t1 / t0)
    t = t0 * (1.0 / r0) ** (1.0 / slope)
    t = math.ceil(t * 10.0) / 10.0
    if not t0 < t < t1:
        return None
    st = dataclasses.replace(best.candidate.config.stimulus, duration_s=t)
    params = {**best.candidate.params, "duration_s": t}
    cand = Candidate(fam, params, dataclasses.replace(best.candidate.config, stimulus=st))
    ev = search([cand], study.devices, study.targets, bank=bank, cache=cache)[0]
    return ev if feasible(ev, study.targets) else None


def _with_duration(c: Candidate, t: float):
    """The stimulus and report parameters of `c` lasting `t` (a stepped sweep: its dwell
    `t` over its levels, the levels kept)."""
    st = c.config.stimulus.with_duration(t)
    return st, {**c.params, **design_values(c.params, st)}


def _shortened(study: PlanStudy, best, bank, cache):
    """The refined design at the duration its worst ratio $r$ allows, $T r^2$ (σ² ∝ 1/T),
    rounded up to 0.1 s, or if that misses, half-way back to $T$; kept if feasible."""
    t = best.candidate.duration_s
    t_new = math.ceil(t * study.targets.worst_ratio(best.worst) ** 2 * 10.0) / 10.0
    for _ in range(2):
        if not 0 < t_new < t:
            return None
        st, params = _with_duration(best.candidate, t_new)
        cfg = dataclasses.replace(best.candidate.config, stimulus=st)
        ev = search(
            [Candidate(best.candidate.family, params, cfg)],
            study.devices,
            study.targets,
            bank=bank,
            cache=cache,
        )[0]
        if feasible(ev, study.targets):
            return ev
        t_new = math.ceil(0.5 * (t_new + t) * 10.0) / 10.0
    return None


def run_plan(study: PlanStudy, out: Path | None = None, progress=None) -> PlanResult:
    """Search `study`; with `out`, write plan.json, plan.md, front.png there (module docstring).

    Least duration: the shortest feasible grid design, its duration interpolated, its band
    refined by gradient (`fitting.plan.refine.refine_band`) and its duration cut to what
    the refined σ allows. Best σ at a duration: the design with the least worst-device
    target ratio among those within the constraints, its band refined.
    """
    from .refine import REFINED_FAMILIES, refine_band

    cache_path = None if out is None else Path(out) / "plan_cache.json"
    cache = _load_cache(cache_path) if cache_path is not None else {}
    bank = JacobianBank()
    cands = study.candidates()
    best_std = study.objective == "best-std"
    evals = search(
        cands,
        study.devices,
        Targets({}) if best_std else study.targets,
        bank=bank,
        progress=progress,
        cache=cache,
        whole_class=best_std,
    )
    if best_std:
        ok = [e for e in evals if e.checked_class and not e.violations]
        best = min(ok, key=lambda e: study.targets.worst_ratio(e.worst)) if ok else None
    else:
        ok = [e for e in evals if feasible(e, study.targets)]
        best = min(ok, key=lambda e: e.candidate.duration_s) if ok else None
        if best is not None:
            better = _refined(study, best, evals, bank, cache)
            if better is not None:
                evals.append(better)
                best = better
    refinement = None
    if best is not None and study.refine and best.candidate.family in REFINED_FAMILIES:
        refinement = refine_band(best, study.devices, study.targets, bank=bank, cache=cache)
        if refinement.evaluation is not best:
            best = refinement.evaluation
            evals.append(best)
            if not best_std:
                shorter = _shortened(study, best, bank, cache)
                if shorter is not None:
                    evals.append(shorter)
                    best = shorter
    reference = None
    if study.reference is not None:
        ref_c = Candidate(
            "reference", {"stimulus": study.reference.stimulus.to_json()}, study.reference
        )
        # Only its nominal σ is reported: the class is not evaluated for it.
        key = f"reference:{sorted(ref_c.params['stimulus'].items())}"
        if key not in cache:
            # A bank of batch 1, as `PlanStudy.quick` calibrates with: one compilation.
            nominal = JacobianBank(batch=1).predict_many(
                [(study.reference, study.devices.nominal)], study.devices.noise_lsb
            )
            cache[key] = {"nominal": nominal[0]}
        reference = Evaluation(ref_c, cache[key]["nominal"])
    if cache_path is not None:
        _save_cache(cache_path, cache)
    result = PlanResult(evals, best, reference, refinement=refinement)
    if out is not None:
        write_plan(study, result, Path(out))
    return result


def plan_json(study: PlanStudy, result: PlanResult) -> dict:
    best = result.recommended
    doc = {
        "format": "gyrojax-plan/1",
        "source": study.source,
        "assumed": study.devices.assumed(),
        "spread": {
            k: getattr(study.devices, f"spread_{k}") for k in ("f_hz", "Q", "loop_delay_s", "gain")
        },
        "targets": study.targets.std,
        "objective": {"kind": study.objective, "duration_s": study.duration_s},
        "recommended": None,
        "reference": None,
        "candidates": [e.to_json() for e in result.evaluations],
    }
    if best is not None:
        limit = chosen_amplitude(study, result)
        doc["recommended"] = {
            "family": best.candidate.family,
            "params": best.candidate.params,
            "duration_s": best.candidate.duration_s,
            "sidecar": recommended_sidecar(study, result),
            "amplitude": None if limit is None else limit.to_json(),
            "predicted_std": best.nominal.stds(),
            "worst_std": best.worst,
            "worst_device": best.worst_device,
            "targets_met": study.targets.met(best.worst),
            "refinement": None if result.refinement is None else result.refinement.to_json(),
        }
    if result.reference is not None:
        doc["reference"] = {
            "stimulus": result.reference.candidate.config.stimulus.to_json(),
            "duration_s": result.reference.candidate.duration_s,
            "predicted_std": result.reference.nominal.stds(),
        }
    return doc


def recommended_sidecar(study: PlanStudy, result: PlanResult) -> dict:
    """The recommended design's `gyrojax-sweep/1` sidecar, without `truth`, with the device
    planned for as `assumed` (what `gyrojax simulate sweep --like` simulates)."""
    cfg = result.recommended.candidate.config
    return sidecar_from_config(
        cfg, adc_noise_lsb=study.devices.noise_lsb, extra={"assumed": study.devices.assumed()}
    )


def chosen_amplitude(study: PlanStudy, result: PlanResult):
    """The `AmplitudeLimit` of the recommendation when the planner chose its amplitude."""
    best = result.recommended
    if best is None or "amplitude" not in best.candidate.params:
        return None
    return amplitude_limit(best.candidate.config, study.devices, study.max_amplitude)


def _fmt(v: float) -> str:
    return f"{v:.3g}"


def _fmt_param(v) -> str:
    if isinstance(v, list | tuple):  # a refined band
        return "–".join(f"{x:.7g}" for x in v)
    return f"{v:g}"


def _refinement_lines(study: PlanStudy, result: PlanResult) -> list[str]:
    ref = result.refinement
    best = result.recommended
    lines = []
    if not study.targets.met(best.worst):
        lines += ["**The targets are not met at this duration** (the best σ it allows).", ""]
    if ref is None:
        return lines
    first, last = ref.history[0], ref.history[-1]
    band = best.candidate.config.stimulus
    lines.append(
        f"Band refined by gradient through the Fisher information: worst target ratio "
        f"{first[1]:.4g} → {last[1]:.4g} in {len(ref.history) - 1} accepted steps "
        f"(band {band.start_hz:.6g}–{band.stop_hz:.6g} Hz; stopped: {ref.stopped})."
    )
    lines += [f"Active constraint: {a}." for a in ref.active]
    return [*lines, ""]


def _amplitude_lines(study: PlanStudy, result: PlanResult) -> list[str]:
    limit = chosen_amplitude(study, result)
    if limit is None:
        return []
    return [
        f"Active constraint: amplitude {limit.amplitude:g}, the largest with {limit.constraint}. "
        "Every σ scales as 1/amplitude (the chain is linear in the drive), so the planner "
        "drives each design at this limit.",
        "",
    ]


def plan_markdown(study: PlanStudy, result: PlanResult) -> str:
    d = study.devices
    lines = [
        "# Identification sweep plan",
        "",
        f"Plan from `{study.source}`. Device: f = {d.f_hz:g} Hz (±{d.spread_f_hz:g}), "
        f"Q = {d.Q:g} (±{100 * d.spread_Q:g} %), τ = {d.loop_delay_s:.4g} s "
        f"(±{d.spread_loop_delay_s:g}), gain = {d.gain:.4g} (±{100 * d.spread_gain:g} %); "
        f"ADC noise {d.noise_lsb:.4g} LSB per controller sample "
        f"({study.base.adc_bits or 'ideal'} bits).",
        "Targets: " + ", ".join(f"σ({k}) ≤ {v:g}" for k, v in study.targets.std.items()) + ".",
        "Objective: "
        + (
            f"the best σ (least worst-device target ratio) at {study.duration_s:g} s."
            if study.objective == "best-std"
            else "the least duration meeting every target for the worst device."
        ),
        "",
    ]
    best = result.recommended
    if best is None:
        lines += ["**No candidate meets every target for the worst device.** Constraints hit:", ""]
        seen = sorted({v for e in result.evaluations for v in e.violations})
        lines += [f"- {v}" for v in seen] or ["- (none: the targets need longer sweeps)"]
        return "\n".join(lines) + "\n"
    st = best.candidate.config.stimulus.to_json()
    lines += [
        f"## Recommended: {best.candidate.family}, {best.candidate.duration_s:g} s",
        "",
        "Sidecar stimulus block (the whole sidecar, without `truth`, is `recommended.json` "
        "here and `recommended.sidecar` in plan.json):",
        "",
        "```json",
        json.dumps(st, indent=2),
        "```",
        "",
        "Simulate it for the device planned for (its `assumed` block; the device options "
        "`--f-hz`, `--q`, `--gain`, `--loop-delay-s` replace its values), from this folder:",
        "",
        "```",
        "gyrojax simulate sweep --like recommended.json --out sweep",
        "```",
        "",
        *_amplitude_lines(study, result),
        *_refinement_lines(study, result),
        "| parameter | σ nominal | σ worst device | worst device |",
        "|---|---|---|---|",
    ]
    for n in FIT_NAMES:
        lines.append(
            f"| {n} | {_fmt(best.nominal.std(n))} | {_fmt(best.worst[n])} "
            f"| {best.worst_device[n]} |"
        )
    ref = result.reference
    if ref is not None:
        s_ref = ref.nominal.std("phase_delay_deg")
        s_rec = best.nominal.std("phase_delay_deg")
        t_ref = ref.candidate.duration_s
        # Time at equal σ(φe): σ² scales as 1/T on the reference's own design family.
        t_eq = t_ref * (s_ref / s_rec) ** 2
        lines += [
            "",
            f"Reference (the controller's own sweep, {t_ref:g} s): σ(φe) = {_fmt(s_ref)}° nominal. "
            f"The recommendation gives {_fmt(s_rec)}° in {best.candidate.duration_s:g} s; "
            f"the reference would need about {t_eq:.3g} s for that (σ² ∝ 1/T): "
            f"{t_eq / best.candidate.duration_s:.3g}× as long.",
        ]
        a_rec = best.candidate.config.stimulus.amplitude
        a_ref = ref.candidate.config.stimulus.amplitude
        if a_rec != a_ref:
            # sigma proportional to 1/a: the reference driven at the recommendation's amplitude.
            t_same = t_eq * (a_ref / a_rec) ** 2
            lines.append(
                f"Driven at the same amplitude {a_rec:g} (the reference's is {a_ref:g}; σ ∝ 1/a), "
                f"the reference would need about {t_same:.3g} s: "
                f"{t_same / best.candidate.duration_s:.3g}× as long."
            )
    lines += ["", "## Front", "", "![σ(φe) against duration](front.png)", ""]
    lines += [
        "| family | parameters | duration s | σ(φe) nominal ° | feasible |",
        "|---|---|---|---|---|",
    ]
    for e in sorted(result.evaluations, key=lambda e: (e.candidate.family, e.candidate.duration_s)):
        if feasible(e, study.targets):
            why = "yes"
        elif e.violations:
            why = "; ".join(e.violations)
        elif not e.checked_class and study.targets.met(e.nominal.stds()):
            why = "meets the targets nominally; class not evaluated (a shorter design is feasible)"
        else:
            why = "misses target"
        p = ", ".join(f"{k}={_fmt_param(v)}" for k, v in e.candidate.params.items())
        lines.append(
            f"| {e.candidate.family} | {p} | {e.candidate.duration_s:g} | "
            f"{_fmt(e.nominal.std('phase_delay_deg'))} | {why} |"
        )
    return "\n".join(lines) + "\n"


def plot_front(study: PlanStudy, result: PlanResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for fam in sorted({e.candidate.family for e in result.evaluations}):
        pts: dict = {}
        for e in result.evaluations:
            if e.candidate.family == fam and not e.violations:
                t = e.candidate.duration_s
                s = e.nominal.std("phase_delay_deg")
                pts[t] = min(pts.get(t, np.inf), s)
        if pts:
            ts = sorted(pts)
            ax.loglog(ts, [pts[t] for t in ts], "o-", label=fam)
    if "phase_delay_deg" in study.targets.std:
        ax.axhline(study.targets.std["phase_delay_deg"], color="k", ls="--", lw=1, label="target")
    if result.reference is not None:
        r = result.reference
        ax.plot(
            [r.candidate.duration_s],
            [r.nominal.std("phase_delay_deg")],
            "k*",
            ms=10,
            label="reference sweep",
        )
    if result.recommended is not None:
        b = result.recommended
        ax.plot(
            [b.candidate.duration_s],
            [b.nominal.std("phase_delay_deg")],
            "rs",
            mfc="none",
            ms=12,
            label="recommended",
        )
    ax.set_xlabel("duration (s)")
    ax.set_ylabel("predicted σ(φe) (deg), nominal device")
    ax.set_title("Best σ(φe) per duration (designs within the constraints)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    tmp.replace(path)


def write_plan(study: PlanStudy, result: PlanResult, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "plan.json", json.dumps(plan_json(study, result), indent=2) + "\n")
    atomic_write_text(out / "plan.md", plan_markdown(study, result))
    if result.recommended is not None:
        sidecar = json.dumps(recommended_sidecar(study, result), indent=2) + "\n"
        atomic_write_text(out / "recommended.json", sidecar)
    plot_front(study, result, out / "front.png")
