"""Rollout ``signals`` + ``metrics`` to and from NetCDF (xarray, engine "scipy" = netCDF3).

Layout of the file (open it with ``xr.open_dataset(path, engine="scipy")`` to browse):

- coordinate ``time`` (s) = ``signals["time"]``; every signal with that leading length is a
  data variable over ``time`` plus named component dims: ``xyz`` (labels x, y, z), ``xy``,
  ``foot`` (left, right), ``joint`` (25 hinges, 20 welded; labelled with ``joint_names`` when given), ``nq``
  (qpos), ``foot_wrench`` (F_ref: f, n of the left then right foot). A signal whose shape does
  not match its known layout (or an unknown key) gets generic dims ``time, <key>_dim1, ...``;
  one without the leading time axis gets ``<key>_dim0, ...``.
- netCDF3 has no bool / int64 / unsigned types: such arrays are stored cast (bool -> int8,
  int64 / uint32 -> int32, uint8 -> int16, uint16 -> int32, float16 -> float32) with the
  variable attribute ``orig_dtype``, and cast back on reading (int64 values must fit int32).
- ``metrics`` is one global attribute ``metrics`` holding a JSON object (bool, int, float incl.
  NaN / inf, str, lists; NumPy / JAX scalars and arrays are converted to Python values).
- user ``attrs``: str, int (that fits int32) and float values are stored as netCDF attributes
  as they are; everything else (bool, None, dict, list, big int, arrays) as a JSON string,
  listed in the global attribute ``_json_attrs`` so that reading decodes exactly those.

`read_signals` returns (signals: dict of NumPy arrays in the written order and dtypes,
metrics: dict, attrs: dict); `to_dataset` / `from_dataset` are the same without the file.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import xarray as xr

_RESERVED = ("metrics", "_json_attrs", "_signal_keys")
_LABELS = {"xyz": ["x", "y", "z"], "xy": ["x", "y"], "foot": ["left", "right"]}
# component dims of each known signal (after the leading time axis)
_LAYOUT: dict[str, tuple[str, ...]] = {
    "qpos": ("nq",), "com": ("xyz",), "com_vel": ("xyz",), "dcm": ("xyz",),
    "dcm_des": ("xyz",), "vrp_ref": ("xyz",), "l_C": ("xyz",), "delta_omega": ("xyz",),
    "cop": ("xy",), "cop_feet": ("foot", "xy"), "foot_force": ("foot",),
    "foot_pos": ("foot", "xyz"), "swing_des": ("xyz",), "tau": ("joint",),
    "F_ref": ("foot_wrench",),
}
_UNITS = {
    "time": "s", "com": "m", "com_vel": "m/s", "dcm": "m", "dcm_des": "m", "vrp_ref": "m",
    "l_C": "kg m2/s", "delta_omega": "rad/s", "cop": "m", "cop_feet": "m", "foot_force": "N",
    "foot_pos": "m", "swing_des": "m", "tau": "N m",
}
# netCDF3-safe storage type for each NumPy kind that netCDF3 lacks
_CAST = {"bool": "int8", "int64": "int32", "uint64": "int32", "uint32": "int32",
         "uint16": "int32", "uint8": "int16", "float16": "float32"}
_INT32 = np.iinfo(np.int32)


def _py(v):
    """A JSON-able Python value from NumPy / JAX scalars and arrays (recursively)."""
    if isinstance(v, np.generic):  # before the str / float checks: np.float64 is a float
        return v.item()
    if isinstance(v, Mapping):
        return {str(k): _py(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_py(x) for x in v]
    if isinstance(v, (str, bool, int, float)) or v is None:
        return v
    a = np.asarray(v)
    return a.item() if a.ndim == 0 else a.tolist()


def _store(a: np.ndarray, name: str) -> tuple[np.ndarray, dict]:
    dt = a.dtype.name
    if dt not in _CAST:
        if a.dtype.kind not in "ifSU":
            raise TypeError(f"signal {name!r}: dtype {dt} cannot be stored in netCDF3")
        return a, {}
    if a.dtype.kind in "iu" and a.size and (a.min() < _INT32.min or a.max() > _INT32.max):
        raise OverflowError(f"signal {name!r}: {dt} values do not fit the stored int32")
    return a.astype(_CAST[dt]), {"orig_dtype": dt}


def to_dataset(signals: Mapping, metrics: Mapping | None = None, attrs: Mapping | None = None,
               joint_names: Sequence[str] | None = None) -> xr.Dataset:
    """The `xr.Dataset` that `write_signals` writes (see the module docstring)."""
    arrays = {k: np.asarray(v) for k, v in signals.items()}
    if "time" not in arrays:
        raise KeyError("signals need a 'time' entry (the leading axis of every series)")
    time = arrays["time"]
    T = len(time)
    data_vars, coords = {}, {"time": ("time", time, {"units": "s"})}
    sizes: dict[str, int] = {}
    for key, a in arrays.items():
        if key == "time":
            continue
        if a.ndim >= 1 and a.shape[0] == T:
            dims = ("time",) + _LAYOUT.get(key, ())
            ok = len(dims) == a.ndim and all(
                len(_LABELS.get(d, range(a.shape[i]))) == a.shape[i]
                and sizes.get(d, a.shape[i]) == a.shape[i] for i, d in enumerate(dims))
            if not ok:
                dims = ("time",) + tuple(f"{key}_dim{i}" for i in range(1, a.ndim))
        else:
            dims = tuple(f"{key}_dim{i}" for i in range(a.ndim))
        sizes.update(zip(dims, a.shape))
        stored, var_attrs = _store(a, key)
        if key in _UNITS:
            var_attrs["units"] = _UNITS[key]
        data_vars[key] = (dims, stored, var_attrs)
    for d, labels in _LABELS.items():
        if d in sizes:
            coords[d] = (d, np.array(labels))
    if joint_names is not None and "joint" in sizes:
        if len(joint_names) != sizes["joint"]:
            raise ValueError(f"{len(joint_names)} joint names for {sizes['joint']} joints")
        coords["joint"] = ("joint", np.array([str(n) for n in joint_names]))

    g: dict = {}
    json_keys = []
    for k, v in (attrs or {}).items():
        k = str(k)
        if k in _RESERVED:
            raise ValueError(f"attrs key {k!r} is reserved")
        v = _py(v)
        if isinstance(v, str) or (isinstance(v, float) and math.isfinite(v)) or (
                isinstance(v, int) and not isinstance(v, bool)
                and _INT32.min <= v <= _INT32.max):
            g[k] = v
        else:
            g[k] = json.dumps(v)
            json_keys.append(k)
    g["_json_attrs"] = json.dumps(json_keys)
    g["_signal_keys"] = json.dumps(list(arrays))
    g["metrics"] = json.dumps(_py(dict(metrics or {})))
    return xr.Dataset(data_vars, coords=coords, attrs=g)


def from_dataset(ds: xr.Dataset) -> tuple[dict, dict, dict]:
    """(signals, metrics, attrs) back from a `to_dataset` / `write_signals` dataset."""
    keys = json.loads(ds.attrs.get("_signal_keys", "null")) or ["time", *ds.data_vars]
    signals = {}
    for k in keys:
        var = ds["time"] if k == "time" else ds[k]
        a = np.asarray(var.values)
        orig = var.attrs.get("orig_dtype", var.encoding.get("orig_dtype"))
        signals[k] = a.astype(orig) if orig else a
    metrics = json.loads(ds.attrs.get("metrics", "{}"))
    json_keys = set(json.loads(ds.attrs.get("_json_attrs", "[]")))
    attrs = {}
    for k, v in ds.attrs.items():
        if k in _RESERVED:
            continue
        if k in json_keys:
            attrs[k] = json.loads(v)
        elif isinstance(v, np.ndarray):
            attrs[k] = v.tolist()
        else:
            attrs[k] = _py(v)
    return signals, metrics, attrs


def write_signals(path, signals: Mapping, metrics: Mapping | None = None,
                  attrs: Mapping | None = None, *,
                  joint_names: Sequence[str] | None = None) -> Path:
    """Write one rollout to a NetCDF3 file (xarray, engine "scipy"); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    to_dataset(signals, metrics, attrs, joint_names).to_netcdf(path, engine="scipy")
    return path


def read_signals(path) -> tuple[dict, dict, dict]:
    """(signals, metrics, attrs) from a `write_signals` file, types as written."""
    with xr.open_dataset(path, engine="scipy", decode_times=False,
                         decode_timedelta=False) as ds:
        return from_dataset(ds.load())
