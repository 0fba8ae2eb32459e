r"""The files of a finished study: dataset, table, summary with the recommendation, plots.

`write_report(run, folder)` writes, each atomically:

- `study.nc`: the `xarray.Dataset` (netCDF4 via h5netcdf, `gyrojax.studies.results`);
- `points.csv`: one row per point (coordinates, metrics, device quantities);
- `summary.json` (`gyrojax-design-summary/1`): the study, counts (points, locked,
  settled; the points that did not lock or settle are listed, not averaged in), the
  recommendation with its objective and why, the Pareto front, every setting's
  worst-case metrics, the refinement (if any) and how the run went;
- `heatmap.png` (when an axis varies) and `pareto.png`.

`refine_recommended` runs `gyrojax.studies.refine` from the recommended grid point and
evaluates the refined setting as a one-point study on the same devices and noise.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..figures import save_figure, use_agg
from ..io import write_json
from .recommend import per_setting, recommend
from .results import write_netcdf, write_points_csv
from .study import Axis, Study

SUMMARY_FORMAT = "gyrojax-design-summary/1"
FILES = {
    "dataset": "study.nc",
    "points": "points.csv",
    "summary": "summary.json",
    "heatmap": "heatmap.png",
    "pareto": "pareto.png",
}


def clean(obj):
    """JSON-safe: NaN and infinities become None, numpy scalars Python numbers."""
    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return clean(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _bad_points(ds) -> list[dict]:
    """Points that did not lock or did not settle: their coordinates and flags."""
    out = []
    bad = ~(ds["locked"] & ds["settled"])
    for idx in zip(*np.nonzero(bad.values), strict=True):
        where = {d: ds[d].values[i].item() for d, i in zip(bad.dims, idx, strict=True)}
        sel = {d: int(i) for d, i in zip(bad.dims, idx, strict=True)}
        out.append(
            {
                **where,
                "locked": bool(ds["locked"][sel]),
                "settled": bool(ds["settled"][sel]),
                "pll_error_max_deg": float(ds["pll_error_max_deg"][sel]),
                "settling_time_s": float(ds["settling_time_s"][sel]),
            }
        )
    return out


def refined_study(study: Study, setting: dict, theta: dict) -> Study:
    """A one-point study at `setting` with the refined values `theta` (same devices, seed)."""
    axes = tuple(Axis(a.name, (theta.get(a.name, setting[a.name]),)) for a in study.axes)
    design = dict(study.design)
    design.update({k: v for k, v in theta.items() if k not in setting})
    return study.with_(name=f"{study.name}-refined", axes=axes, design=design, heatmap_axes=None)


def refine_recommended(study: Study, setting: dict, *, progress=False) -> dict:
    """Refine the recommended `setting` by gradient steps and evaluate the result.

    The evaluation is a one-point study of the refined values on the study's devices
    and noise (not resumable: one point).
    """
    from .refine import refine, refine_problem
    from .runner import run_study

    problem = refine_problem(study, setting)
    result = refine(problem, study.refine.steps, study.refine.trust)
    one = refined_study(study, setting, result["end"]["theta"])
    run = run_study(one, None, progress=progress)
    agg = per_setting(run.dataset)
    result["evaluated"] = {k: float(np.asarray(agg[k].values).ravel()[0]) for k in agg}
    result["setting"] = {**setting, **result["end"]["theta"]}
    return result


def summary(run, rec: dict, refinement: dict | None, files: dict) -> dict:
    ds, study = run.dataset, run.study
    return clean(
        {
            "format": SUMMARY_FORMAT,
            "study": study.to_json(),
            "points": study.n_points,
            "settings": study.n_settings,
            "devices": study.devices,
            "kinds": list(study.kinds),
            "locked": int(ds["locked"].sum()),
            "settled": int((ds["locked"] & ds["settled"]).sum()),
            "not_locked_or_settled": _bad_points(ds),
            "recommendation": {k: v for k, v in rec.items() if k != "settings"},
            "settings_worst_case": rec["settings"],
            "refinement": refinement,
            "run": {
                "wall_s": run.wall_s,
                "devices": run.devices,
                "processes": run.processes,
                "trajectories": run.trajectories,
                "chunks_total": run.chunks_total,
                "chunks_computed": run.chunks_computed,
            },
            "files": files,
        }
    )


def write_report(run, folder, *, refinement: dict | None = None, plots: bool = True) -> dict:
    """Write the files of a finished `StudyRun` into `folder`; returns `{role: path}`."""
    folder = Path(folder)
    ds, study = run.dataset, run.study
    rec = recommend(ds, study)
    files = {"dataset": str(folder / FILES["dataset"]), "points": str(folder / FILES["points"])}
    write_netcdf(ds, files["dataset"])
    write_points_csv(ds, files["points"])
    if plots:
        import matplotlib.pyplot as plt

        from .plots import heatmap_figure, pareto_figure

        use_agg()
        fig = heatmap_figure(ds, study, rec)
        if fig is not None:
            files["heatmap"] = str(save_figure(fig, folder / FILES["heatmap"]))
            plt.close(fig)
        fig = pareto_figure(rec, study)
        files["pareto"] = str(save_figure(fig, folder / FILES["pareto"]))
        plt.close(fig)
    files["summary"] = str(folder / FILES["summary"])
    write_json(files["summary"], summary(run, rec, refinement, files))
    return files
