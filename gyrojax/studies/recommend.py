r"""The recommended setting, with why, and the Pareto front of bias, settling and ripple.

Per setting (a grid point over the compensator axes) the metrics are reduced over the
devices to their **worst case** over the devices that locked and settled (a production
line must meet its limits on every device); `yield` is the fraction of devices that
locked and settled, and a setting with any device that did not is not feasible (its
devices are reported, not averaged in).

The objective (`Objective`) is stated, not implied: minimise one metric subject to
`|bias| ≤ bias_limit_deg` (against the true $\varphi_e(f_d)$) and, when set, ripple,
ARW-penalty and jitter limits. If no setting is feasible the one with the smallest
relative violation is named, and the summary says that nothing met the limits.

The Pareto front is the set of settings (all devices locked and settled) that no other
beats in all of |bias|, settling time and ripple at once."""

from __future__ import annotations

import numpy as np
import xarray as xr

from .study import Study

AGGREGATED = {
    # name in the summary -> (dataset variable, how it is reduced over devices)
    "abs_bias_true_deg": ("bias_true_deg", "absmax"),
    "abs_bias_fixed_point_deg": ("bias_fixed_point_deg", "absmax"),
    "settling_time_s": ("settling_time_s", "max"),
    "ripple_dps": ("ripple_dps", "max"),
    "phi0_jitter_deg": ("phi0_jitter_deg", "max"),
    "arw_penalty": ("arw_penalty", "max"),
    "rate_noise_dph_rthz": ("rate_noise_dph_rthz", "max"),
    "abs_scale_factor_error_ppm": ("scale_factor_error_ppm", "absmax"),
    "phi0_final_deg": ("phi0_final_deg", "mean"),
    "bias_true_deg": ("bias_true_deg", "mean"),
}
PARETO_AXES = ("abs_bias_true_deg", "settling_time_s", "ripple_dps")


def per_setting(ds: xr.Dataset) -> xr.Dataset:
    """Worst case over the devices that locked and settled, plus `yield` (0..1)."""
    ok = ds["settled"] & ds["locked"]
    has_dev = "device" in ds.dims
    out = {}
    for name, (var, how) in AGGREGATED.items():
        x = ds[var].where(ok)
        if how == "absmax":
            x = abs(x)
        if has_dev:
            x = x.max("device") if how in ("max", "absmax") else x.mean("device")
        out[name] = x
    out["yield"] = ok.mean("device") if has_dev else ok.astype(float)
    return xr.Dataset(out)


def _limits(study: Study) -> dict:
    o = study.objective
    return {
        "abs_bias_true_deg": o.bias_limit_deg,
        "ripple_dps": o.ripple_limit_dps,
        "arw_penalty": o.arw_penalty_limit,
        "phi0_jitter_deg": o.jitter_limit_deg,
    }


def _flat(agg: xr.Dataset, names, dims) -> tuple[list[dict], dict]:
    """Settings (C order of `dims`) as `{axis: value}` and the flattened arrays."""
    stacked = agg.stack(setting=dims) if dims else agg.expand_dims("setting")
    coords = []
    for i in range(stacked.sizes["setting"]):
        coords.append({d: _py(stacked[d].values[i]) for d in dims})
    arrays = {n: np.asarray(stacked[n].values, float) for n in names}
    return coords, arrays


def _py(v):
    return np.asarray(v).item()


def pareto_mask(values: np.ndarray) -> np.ndarray:
    """Rows of `values` (n, k) that no other row beats in every column (NaN rows: no)."""
    ok = np.all(np.isfinite(values), axis=1)
    front = np.zeros(len(values), bool)
    for i in np.nonzero(ok)[0]:
        v = values[i]
        others = values[ok]
        dominated = np.any(np.all(others <= v, axis=1) & np.any(others < v, axis=1))
        front[i] = not dominated
    return front


def recommend(ds: xr.Dataset, study: Study) -> dict:
    """The recommendation block of the summary: setting, metrics, why, front, counts."""
    agg = per_setting(ds)
    names = [*AGGREGATED, "yield"]
    settings, a = _flat(agg, names, [ax.name for ax in study.axes])
    n = len(settings)
    limits = {k: v for k, v in _limits(study).items() if v is not None}
    minimise = study.objective.minimise
    all_ok = a["yield"] >= 1.0
    excluded = {"not locked or settled on every device": int(np.sum(~all_ok))}
    feasible = all_ok.copy()
    violation = np.zeros(n)
    for name, lim in limits.items():
        x = a[name]
        bad = ~(x <= lim)
        excluded[f"{name} > {lim:g}"] = int(np.sum(bad & all_ok))
        feasible &= ~bad
        violation = np.maximum(violation, np.where(np.isfinite(x), x / lim - 1.0, np.inf))
    target = a[minimise]
    rows = [dict(s) for s in settings]
    for i, r in enumerate(rows):
        r.update({k: (None if not np.isfinite(a[k][i]) else float(a[k][i])) for k in names})
        r["feasible"] = bool(feasible[i])
    front = pareto_mask(np.stack([a[k] for k in PARETO_AXES], axis=1)) & all_ok
    if feasible.any():
        cand = np.nonzero(feasible)[0]
        # Ties (settling is read at the trace resolution) go to the smaller |bias|.
        order = np.lexsort((a["abs_bias_true_deg"][cand], target[cand]))
        best = int(cand[order[0]])
        met = True
        why = (
            f"minimises {minimise} ({target[best]:.4g}) among the {len(cand)} of {n} "
            f"settings that lock and settle on every device"
            + "".join(f" and keep {k} <= {v:g}" for k, v in limits.items())
        )
    else:
        candidates = np.nonzero(all_ok)[0] if all_ok.any() else np.arange(n)
        best = int(candidates[np.argmin(violation[candidates])])
        met = False
        why = (
            "no setting meets the objective's limits"
            + ("" if all_ok.any() else " (none locked and settled on every device)")
            + f"; this one violates them least (largest relative excess "
            f"{violation[best]:.3g})"
        )
    return {
        "objective": {"minimise": minimise, "limits": limits},
        "met": met,
        "setting": settings[best],
        "metrics": {k: rows[best][k] for k in names},
        "why": why,
        "excluded": excluded,
        "pareto_front": [rows[i] for i in np.nonzero(front)[0]],
        "settings": rows,
        "index": best,
    }
