"""Batch sweeps: a cartesian grid of scenario/controller values, in fixed-size chunks through
one compiled function, sharded over devices, written as chunks finish, resumable, and
assembled into a labelled xarray Dataset.

Sweep file (TOML):

    name = "default"
    base = "paper_obstacle"        # run config (name or path) the cells start from
    chunk_size = 64                # rollouts per compiled call (a multiple of the devices)
    [axes]                         # dotted keys of the run config; values or a range
    "scenario.obstacle_height" = { start = 0.0, stop = 0.04, num = 9 }
    "controller.step.descent"  = { values = [0.07, 0.09, 0.11] }
    [schedules]                    # compared side by side (a "schedule" axis)
    no_damping = { preset = "paper_obstacle_nodamping" }
    paper      = { preset = "paper_obstacle" }
    tuned      = { file = "runs/tune/tuned_schedule.toml", D_omega = 50.0 }   # + overrides
                 # (a relative file is looked up next to the sweep file, then in the working folder)

Devices: each chunk's batch axis is sharded over all local devices (jax.sharding); under
jax.distributed each process takes the chunks k with k % process_count == process_index and
writes its own chunk files (no cross-host traffic); assembly reads all chunk files.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from hoap2_mjx import config as C
from hoap2_mjx.controller import schedule as Sch
from hoap2_mjx.engine import Engine, provenance, write_json

_TOP_KEYS = {"name", "description", "base", "chunk_size", "axes", "schedules", "duration"}
_AXIS_KEYS = {"values", "start", "stop", "num"}
_SCHED_KEYS = {"preset", "file"}


@dataclasses.dataclass(frozen=True)
class Axis:
    key: str  # dotted run-config key, e.g. "scenario.obstacle_height"
    values: tuple

    @property
    def name(self) -> str:
        return self.key.split(".")[-1]


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    name: str
    base: C.RunConfig
    axes: tuple[Axis, ...]
    schedules: tuple[tuple[str, Sch.GainSchedule], ...]
    chunk_size: int
    text: str  # the sweep file, kept with the results

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self.schedules),) + tuple(len(a.values) for a in self.axes)

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape))

    @property
    def n_chunks(self) -> int:
        return -(-self.n_cells // self.chunk_size)

    def digest(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]


def _err(src, msg):
    raise C.ConfigError(f"{src}: {msg}")


def _resolve_path(key: str, src: str):
    """'scenario.x' / 'controller.step.x' / 'step.x' -> (section, field)."""
    parts = key.split(".")
    if parts[0] == "controller":
        parts = parts[1:]
    if len(parts) != 2:
        _err(src, f"axis '{key}': expected 'scenario.<field>' or 'controller.<section>.<field>'")
    sec, field = parts
    base = C.RunConfig()
    holder = {"scenario": base.scenario, "fall": base.fall}.get(sec)
    if holder is None:
        holder = getattr(base.params, sec, None)
    if holder is None or not dataclasses.is_dataclass(holder):
        _err(src, f"axis '{key}': unknown section '{sec}'")
    names = [f.name for f in dataclasses.fields(holder)]
    if field not in names:
        _err(src, f"axis '{key}': unknown key '{field}' (allowed: {', '.join(names)})")
    return sec, field


def _unbounded(key: str) -> bool:
    """The axis' field defaults to inf (a limit), so "none" = inf is a valid value."""
    parts = key.split(".")
    if parts[0] != "scenario" or len(parts) != 2:
        return False
    default = getattr(C.RunConfig().scenario, parts[1], None)
    return isinstance(default, float) and np.isinf(default)


def _axis_values(key, spec, src) -> tuple:
    if not isinstance(spec, dict):
        spec = {"values": spec}
    bad = set(spec) - _AXIS_KEYS
    if bad:
        _err(src, f"unknown key 'axes.{key}.{sorted(bad)[0]}' (allowed: {', '.join(sorted(_AXIS_KEYS))})")
    if "values" in spec:
        vals = spec["values"]
        if not isinstance(vals, list) or not vals:
            _err(src, f"'axes.{key}.values' must be a non-empty list")
    else:
        try:
            start, stop, num = float(spec["start"]), float(spec["stop"]), int(spec["num"])
        except (KeyError, TypeError, ValueError):
            _err(src, f"'axes.{key}' needs 'values' or numeric 'start', 'stop' and integer 'num'")
        if num < 1:
            _err(src, f"'axes.{key}.num' must be >= 1, got {num}")
        vals = np.linspace(start, stop, num).tolist()
    out = []
    unbounded = _unbounded(key)
    for v in vals:
        if unbounded and isinstance(v, str) and v.strip().lower() == "none":
            v = float("inf")  # a limit that is absent (scenario.torque_limit*)
        elif isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            _err(src, f"'axes.{key}': values must be finite numbers, got {v!r}")
        out.append(float(v))
    return tuple(out)


def _schedule(name, spec, base: C.RunConfig, src) -> Sch.GainSchedule:
    if not isinstance(spec, dict):
        _err(src, f"'schedules.{name}' must be a table")
    fields = {f.name for f in dataclasses.fields(Sch.GainSchedule)}
    bad = set(spec) - _SCHED_KEYS - fields
    if bad:
        _err(src, f"unknown key 'schedules.{name}.{sorted(bad)[0]}'")
    if "file" in spec:  # relative paths: next to the sweep file first, then the working folder
        f = Path(spec["file"])
        if not f.is_absolute() and (Path(src).parent / f).is_file():
            f = Path(src).parent / f
        sched = C.load_config(f).params.schedule
    elif "preset" in spec:
        if spec["preset"] not in C.PRESETS:
            _err(src, f"'schedules.{name}.preset': unknown preset {spec['preset']!r} (allowed: {', '.join(C.PRESETS)})")
        sched = C.PRESETS[spec["preset"]]()
    else:
        sched = base.params.schedule
    over = {k: v for k, v in spec.items() if k in fields}
    sched = dataclasses.replace(sched, **over)
    # validate through the run-config checks (negative durations etc.)
    C.parse_config({**base.to_dict(), "controller": {**base.to_dict()["controller"],
                    "schedule": C._plain(sched)}}, f"{src} [schedules.{name}]")
    return sched


def parse_sweep(data: dict, src: str = "<dict>", text: str | None = None) -> SweepSpec:
    bad = set(data) - _TOP_KEYS
    if bad:
        _err(src, f"unknown key '{sorted(bad)[0]}' (allowed: {', '.join(sorted(_TOP_KEYS))})")
    base = C.load_config(data.get("base", C.DEFAULT_PRESET))
    if "duration" in data:
        base = C.parse_config({**base.to_dict(), "sim": {**base.to_dict()["sim"], "duration": data["duration"]}}, src)
    chunk = data.get("chunk_size", 64)
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        _err(src, f"'chunk_size' must be a positive integer, got {chunk!r}")
    axes = []
    for key, spec in (data.get("axes") or {}).items():
        _resolve_path(key, src)
        axes.append(Axis(key=key, values=_axis_values(key, spec, src)))
    scheds = data.get("schedules") or {"base": {}}
    schedules = tuple((n, _schedule(n, s, base, src)) for n, s in scheds.items())
    return SweepSpec(name=str(data.get("name", Path(src).stem)), base=base, axes=tuple(axes),
                     schedules=schedules, chunk_size=chunk,
                     text=text if text is not None else json.dumps(data, sort_keys=True))


def load_sweep(path) -> SweepSpec:
    p = Path(path)
    if not p.exists():
        packaged = Path(__file__).parent / "sweeps" / f"{path}.toml"
        if packaged.exists():
            p = packaged
        else:
            raise C.ConfigError(f"{path}: no such sweep file")
    text = p.read_text()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise C.ConfigError(f"{p}: invalid TOML: {e}") from None
    return parse_sweep(data, str(p), text)


# --------------------------------------------------------------------------- cells


def cell_inputs(sw: SweepSpec, flat_ids: np.ndarray):
    """(params, scenario) pytrees of (len(flat_ids),) float32 for the given flat cell ids.

    Vectorised: every leaf starts as the base value broadcast over the cells; the schedule
    axis and each sweep axis then overwrite their leaf by indexing a value table.
    """
    multi = np.unravel_index(np.asarray(flat_ids), sw.shape)
    n = len(flat_ids)
    base = sw.base
    full = lambda tree: jax.tree.map(lambda x: np.full(n, x, np.float32), tree)
    scheds = [s for _, s in sw.schedules]
    sched = jax.tree.map(lambda *vals: np.asarray(vals, np.float32)[multi[0]], *scheds)
    params = dataclasses.replace(full(base.params), schedule=sched)
    scen = full(base.scenario)
    for a_i, ax in enumerate(sw.axes):
        col = np.asarray(ax.values, np.float32)[multi[a_i + 1]]
        sec, field = _resolve_path(ax.key, "<sweep>")
        if sec == "scenario":
            scen = dataclasses.replace(scen, **{field: col})
        else:
            params = dataclasses.replace(params, **{sec: dataclasses.replace(getattr(params, sec), **{field: col})})
    return params, scen


def _mesh():
    return Mesh(np.array(jax.local_devices()), ("batch",))


def chunk_function(sw: SweepSpec, eng: Engine):
    """The one compiled function: (params[C], scenario[C]) -> metrics[C], batch-sharded."""
    spec = sw.base.spec(eng.dt)
    spec = dataclasses.replace(spec, record_every=0)
    f = eng.batched(spec)
    fall = sw.base.fall
    sharding = NamedSharding(_mesh(), PartitionSpec("batch"))

    def run(params, scen):
        params = jax.device_put(params, sharding)
        scen = jax.device_put(scen, sharding)
        return f(params, scen, fall)

    return run


def _chunk_path(out: Path, k: int) -> Path:
    return out / "chunks" / f"chunk_{k:06d}.npz"


def run_sweep(sw: SweepSpec, out_dir, *, resume: bool = False, progress: bool = True,
              max_chunks: int | None = None, log=print) -> Path | None:
    """Run (or resume) a sweep; returns the assembled results path when complete.

    Chunks are written atomically as they finish (tmp file + rename), so an interrupt loses at
    most the chunk in flight; `resume=True` skips the chunks already on disk. `max_chunks`
    stops after that many new chunks (tests use it to simulate an interruption).
    """
    from tqdm import tqdm

    eng = Engine.get()
    out = Path(out_dir)
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    meta_path = out / "sweep.json"
    ndev = jax.local_device_count()
    if sw.chunk_size % ndev:
        raise C.ConfigError(f"chunk_size={sw.chunk_size} must be a multiple of the {ndev} local devices")
    meta = {"name": sw.name, "digest": sw.digest(), "shape": sw.shape, "chunk_size": sw.chunk_size,
            "n_cells": sw.n_cells}
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        if old.get("digest") != sw.digest():
            raise C.ConfigError(f"{out}: holds results of a different sweep ({old.get('name')}); use another --out")
        if not resume and any((out / "chunks").iterdir()):
            raise C.ConfigError(f"{out}: has partial results; pass --resume to continue or use another --out")
    (out / "sweep.toml").write_text(sw.text)
    write_json(meta_path, meta)
    mine = [k for k in range(sw.n_chunks) if k % jax.process_count() == jax.process_index()]
    todo = [k for k in mine if not _chunk_path(out, k).exists()]
    if resume and len(todo) < len(mine):
        log(f"resuming: {len(mine) - len(todo)} of {len(mine)} chunks already done")
    run = chunk_function(sw, eng)
    bar = tqdm(total=len(todo) * sw.chunk_size, unit="rollout", disable=not progress, smoothing=0.1,
               desc=f"sweep {sw.name}")
    done = 0
    try:
        for k in todo:
            if max_chunks is not None and done >= max_chunks:
                return None
            ids = np.arange(k * sw.chunk_size, (k + 1) * sw.chunk_size)
            valid = ids < sw.n_cells
            ids_c = np.where(valid, ids, sw.n_cells - 1)  # pad the last chunk with its last cell
            params, scen = cell_inputs(sw, ids_c)
            met = jax.tree.map(np.asarray, run(params, scen))
            tmp = _chunk_path(out, k).with_suffix(".tmp.npz")
            np.savez(tmp, ids=ids[valid], **{m: v[valid] for m, v in met.items()})
            os.replace(tmp, _chunk_path(out, k))
            done += 1
            bar.update(sw.chunk_size)
    except KeyboardInterrupt:
        bar.close()
        log(f"interrupted: {done} new chunks saved in {out}; continue with --resume")
        raise
    bar.close()
    if all(_chunk_path(out, k).exists() for k in range(sw.n_chunks)):
        return assemble(sw, out)
    return None


def assemble(sw: SweepSpec, out: Path) -> Path:
    """Collect every chunk into results.nc: dims (schedule, *axes), one variable per metric."""
    values, seen = {}, np.zeros(sw.n_cells, int)
    for k in range(sw.n_chunks):
        with np.load(_chunk_path(out, k)) as z:
            ids = z["ids"]
            seen[ids] += 1
            for m in z.files:
                if m == "ids" or m in {a.name for a in sw.axes}:
                    continue
                arr = values.setdefault(m, np.full(sw.n_cells, np.nan if z[m].dtype.kind == "f" else 0,
                                                   z[m].dtype))
                arr[ids] = z[m]
    if not np.all(seen == 1):
        raise RuntimeError(f"cells computed {seen.min()}..{seen.max()} times; expected exactly once")
    dims = ("schedule",) + tuple(a.name for a in sw.axes)
    coords = {"schedule": [n for n, _ in sw.schedules]} | {a.name: list(a.values) for a in sw.axes}
    data = {}
    for m, v in values.items():
        v = v.reshape(sw.shape)
        if v.dtype == bool:
            v = v.astype(np.int8)
        elif v.dtype.kind == "i":
            v = v.astype(np.int32)
        data[m] = (dims, v)
    ds = xr.Dataset(data, coords=coords)
    ds.attrs.update({"sweep_name": sw.name, "sweep_file": sw.text,
                     "axis_keys": json.dumps({a.name: a.key for a in sw.axes}),
                     "schedules": json.dumps({n: C._plain(s) for n, s in sw.schedules}),
                     "base_config": json.dumps(sw.base.to_dict()),
                     "fall_criteria": json.dumps(C._plain(sw.base.fall)),
                     **{k: str(v) for k, v in provenance().items()}})
    path = out / "results.nc"
    ds.to_netcdf(path, engine="scipy")
    return path


def open_results(out_dir) -> xr.Dataset:
    return xr.load_dataset(Path(out_dir) / "results.nc", engine="scipy")
