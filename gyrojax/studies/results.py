r"""A study's results: an `xarray.Dataset` over its axes, and its files.

`build_dataset` puts every metric of `POINT_METRICS` on the study's dimensions (its
axes in order, then `device` when devices were drawn), with the axis values as
coordinates, the drawn devices' quantities as `device_*` variables on `device` (for
the nominal device, scalar attributes), units in each variable's `units` attribute,
and the study (as JSON) and how it ran in the dataset's attributes.

`write_results(ds, folder)` writes `study.nc` (netCDF4 through h5netcdf),
`points.csv` (one row per point: the coordinates, then the metrics) and is what the
summary and plots are made from; each file is written to a temporary name beside its
target and renamed (a reader never sees half a file).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import xarray as xr

from .. import __version__
from ..io import atomic_write_text, new_file_mode
from .devices import DEVICE_FIELDS
from .metrics import METRIC_UNITS, POINT_METRICS
from .study import Study

DATASET_FORMAT = "gyrojax-design/1"
DEVICE_UNITS = {
    "fx_hz": "Hz",
    "fy_hz": "Hz",
    "Qx": "1",
    "Qy": "1",
    "loop_delay_s": "s",
    "kxy": "rad^2/s^2",
    "dxy": "rad/s",
}


def build_dataset(study: Study, metrics: dict, devices: dict, meta: dict) -> xr.Dataset:
    """The dataset of a finished study.

    `metrics`: `{(setting index, device index): point metrics}`; `devices`: the
    `device_table`; `meta`: how it ran (wall time, devices, ...), stored as attributes.
    """
    shape = study.shape
    n_dev = study.n_devices_or_nominal
    data = {}
    for name in POINT_METRICS:
        dtype = bool if name in ("locked", "settled") else float
        arr = np.empty(study.n_settings * n_dev, dtype=dtype)
        for (s, d), m in metrics.items():
            arr[s * n_dev + d] = m[name]
        data[name] = (study.dims, arr.reshape(shape), {"units": METRIC_UNITS[name]})
    data["abs_bias_true_deg"] = (
        study.dims,
        np.abs(data["bias_true_deg"][1]),
        {"units": "deg"},
    )
    coords = {a.name: (a.name, np.asarray(a.values), {"units": a.unit}) for a in study.axes}
    attrs = {
        "format": DATASET_FORMAT,
        "generator": f"gyrojax {__version__} design",
        "study": json.dumps(study.to_json()),
        "kinds": ",".join(study.kinds),
    }
    if study.devices:
        coords["device"] = ("device", np.arange(study.devices))
        for k in DEVICE_FIELDS:
            data[f"device_{k}"] = (("device",), np.asarray(devices[k]), {"units": DEVICE_UNITS[k]})
    else:
        for k in DEVICE_FIELDS:
            attrs[f"nominal_{k}"] = float(devices[k][0])
    for k, v in meta.items():
        attrs[k] = v
    return xr.Dataset(data, coords=coords, attrs=attrs)


def points_table(ds: xr.Dataset):
    """One row per point (a pandas DataFrame): the coordinates, then every variable."""
    names = [v for v in ds.data_vars if not str(v).startswith("device_")]
    df = ds[names].to_dataframe().reset_index()
    if "device" in ds.dims:
        for k in DEVICE_FIELDS:
            df[f"device_{k}"] = ds[f"device_{k}"].values[df["device"].to_numpy()]
    return df


def write_netcdf(ds: xr.Dataset, path) -> Path:
    """`ds` as netCDF4 (h5netcdf), atomically (a temporary file renamed into place)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        ds.to_netcdf(tmp, engine="h5netcdf")
        os.chmod(tmp, new_file_mode())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_points_csv(ds: xr.Dataset, path) -> Path:
    """`points_table(ds)` as CSV (floats as `repr`: shortest exact round trip), atomically."""
    text = points_table(ds).to_csv(index=False, float_format=lambda v: repr(float(v)))
    atomic_write_text(path, text)
    return Path(path)


def read_dataset(path) -> xr.Dataset:
    """A study's netCDF back (loaded, file closed)."""
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        return ds.load()
