"""Batch sweeps: a cartesian grid of cases (`hoap2_mjx.sim.cases`), in fixed-size chunks through one
compiled function (`batch.map_chunks`), sharded over devices, written as chunks finish,
resumable, and assembled into a labelled xarray Dataset. The sweep file and its validation:
`hoap2_mjx.config.sweep`.

Outputs: a sweep's rollouts compute `MAP_OUTPUTS` (RolloutSpec.outputs = "survival") unless
the caller asks for "full": the maps draw survival, time of fall, peak |l_C| after touchdown and
impact-speed contours, all among metrics.SURVIVAL_METRICS; results.nc then holds those metrics
only (attrs["outputs"]). `hoap2-mjx sweep --outputs full` keeps every metric (torque
saturation, CoP margin, costs, damper diagnostics) at the cost of the full step.

Devices: each chunk's batch axis is sharded over all local devices (jax.sharding); under
jax.distributed each process takes the chunks k with k % process_count == process_index and
writes its own chunk files (no cross-host traffic); assembly reads all chunk files.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import numpy as np
import xarray as xr

from hoap2_mjx.plant.bodies import BODY_MODELS
from hoap2_mjx.sim import batch, cases, replicas
from hoap2_mjx.config import schema
from hoap2_mjx.config import ConfigError
from hoap2_mjx.config.reference import FIELD_DOCS
from hoap2_mjx.outputs.json_io import write_json
from hoap2_mjx.sim.engine import Engine, provenance
from hoap2_mjx.config.sweep import Axis, SweepSpec, load_sweep, parse_sweep

__all__ = ["MAP_OUTPUTS", "Axis", "Engine", "SweepSpec", "assemble", "cell_cases", "cell_inputs",
           "chunk_function", "chunk_spec", "load_sweep", "open_results", "parse_sweep", "rollout_cases",
           "rollout_inputs", "run_sweep"]

# what a map needs (outputs.maps: survived, t_fall, peak_lC, impact_speed): the survival rollout
MAP_OUTPUTS = "survival"


# --------------------------------------------------------------------------- cells


def cell_cases(sw: SweepSpec, flat_ids: np.ndarray) -> cases.Cases:
    """The cases of the given flat cell ids: the schedule axis sets every schedule leaf from its
    table, each sweep axis its own leaf (on the base config: `Cases.inputs`)."""
    multi = np.unravel_index(np.asarray(flat_ids), sw.shape)
    sched_keys = [f"controller.schedule.{f.name}" for f in dataclasses.fields(sw.schedules[0][1])]
    table = [(k, [getattr(s, k.rsplit(".", 1)[1]) for _, s in sw.schedules]) for k in sched_keys]
    values = cases.grid_values(table, [multi[0]] * len(table))
    values.update(cases.grid_values([(a.key, a.values) for a in sw.axes], multi[1:]))
    return cases.Cases(values)


def cell_inputs(sw: SweepSpec, flat_ids: np.ndarray):
    """(params, scenario) pytrees of (len(flat_ids),) float32 for the given flat cell ids (the
    unperturbed cells: `rollout_inputs` adds the replicas)."""
    return cell_cases(sw, flat_ids).inputs(sw.base.params, sw.base.scenario)


def draw_key(sw: SweepSpec, flat_ids: np.ndarray) -> np.ndarray:
    """The replica draw key of each cell: its index over the sweep axes, without the schedule,
    so that every schedule meets the same perturbations in a grid cell (paired comparison)."""
    return np.asarray(flat_ids) % (sw.n_cells // len(sw.schedules))


def rollout_cases(sw: SweepSpec, rollout_ids: np.ndarray) -> cases.Cases:
    """The cases of the given rollout ids: rollout i·R + r is replica r of cell i, its
    perturbations (`replicas.perturb_cases`) drawn from (perturb.seed, the cell's draw key, r)."""
    ids = np.asarray(rollout_ids)
    cell, rep = ids // sw.replicas, ids % sw.replicas
    return replicas.perturb_cases(cell_cases(sw, cell), sw.base.params, sw.base.scenario, sw.perturb,
                                  draw_key(sw, cell), rep)


def rollout_inputs(sw: SweepSpec, rollout_ids: np.ndarray):
    """(params, scenario) pytrees of (len(rollout_ids),) float32: what a chunk runs."""
    return rollout_cases(sw, rollout_ids).inputs(sw.base.params, sw.base.scenario)


def chunk_spec(sw: SweepSpec, eng: Engine, outputs: str = MAP_OUTPUTS):
    """The static spec of the sweep's rollouts: the base config's, metrics only, `outputs`."""
    return dataclasses.replace(sw.base.spec(eng.dt), record_every=0, outputs=outputs)


def chunk_function(sw: SweepSpec, eng: Engine, outputs: str = MAP_OUTPUTS):
    """The one compiled function: (params[C], scenario[C]) -> metrics[C], batch-sharded."""
    return batch.evaluator(chunk_spec(sw, eng, outputs), sw.base.fall, eng)


def chunk_timing(written: list[float], chunk_size: int, steps: int) -> dict:
    """timing.json of a sweep process: the wall seconds from its first dispatch to each chunk's
    write and between writes; the steps/s (rollouts × steps of the padded chunks) of the whole
    process so far (its compile or cache load included: what a user waits for) and over the
    chunks after the first (once the compile is paid). On a GPU a chunk's dispatch returns only
    when it has run, and the next chunk is dispatched before the last one is written, so the
    last two writes come together: every interval but the last is one chunk's run."""
    out = {"chunk_size": chunk_size, "steps_per_rollout": steps, "chunk_written_s": written,
           "chunk_intervals_s": [b - a for a, b in zip(written, written[1:])],
           "first_chunk_s": written[0] if written else None}
    if written:
        out["steps_per_s"] = len(written) * chunk_size * steps / written[-1]
    if len(written) > 1:
        out["steps_per_s_after_first"] = (len(written) - 1) * chunk_size * steps / (written[-1] - written[0])
    return out


def _chunk_path(out: Path, k: int) -> Path:
    return out / "chunks" / f"chunk_{k:06d}.npz"


def run_sweep(sw: SweepSpec, out_dir, *, resume: bool = False, progress: bool = True,
              max_chunks: int | None = None, log=print, outputs: str = MAP_OUTPUTS) -> Path | None:
    """Run (or resume) a sweep; returns the assembled results path when complete.

    `outputs`: the RolloutSpec.outputs of its rollouts (MAP_OUTPUTS: what the maps draw; "full":
    every metric). A resumed sweep keeps the outputs it was started with.

    Chunks are written atomically as they finish (tmp file + rename), so an interrupt loses at
    most the two chunks in flight (the next one is queued on the device while the last one is
    written); `resume=True` skips the chunks already on disk. `max_chunks`
    stops after that many new chunks (tests use it to simulate an interruption).
    """
    from tqdm import tqdm

    eng = Engine.get(sw.base.joints)  # the joint structure is static: the base config's
    out = Path(out_dir)
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    meta_path = out / "sweep.json"
    ndev = jax.local_device_count()
    if sw.chunk_size % ndev:
        raise ConfigError(f"chunk_size={sw.chunk_size} must be a multiple of the {ndev} local devices")
    meta = {"name": sw.name, "digest": sw.digest(), "shape": sw.shape, "chunk_size": sw.chunk_size,
            "n_cells": sw.n_cells, "replicas": sw.replicas, "outputs": outputs}
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        if old.get("digest") != sw.digest():
            raise ConfigError(f"{out}: holds results of a different sweep ({old.get('name')}); use another --out")
        if old.get("chunk_size", sw.chunk_size) != sw.chunk_size and any((out / "chunks").iterdir()):
            raise ConfigError(f"{out}: started with chunk_size = {old['chunk_size']}, not {sw.chunk_size} (the "
                              "device's default when the sweep file sets none); set chunk_size = "
                              f"{old['chunk_size']} in the sweep file or use another --out")
        if old.get("outputs", "full") != outputs and any((out / "chunks").iterdir()):
            raise ConfigError(f"{out}: started with outputs={old.get('outputs', 'full')!r}, not {outputs!r}; "
                              "use that or another --out")
        if not resume and any((out / "chunks").iterdir()):
            raise ConfigError(f"{out}: has partial results; pass --resume to continue or use another --out")
    (out / "sweep.toml").write_text(sw.text)
    write_json(meta_path, meta)
    mine = [k for k in range(sw.n_chunks) if k % jax.process_count() == jax.process_index()]
    todo = [k for k in mine if not _chunk_path(out, k).exists()]
    if resume and len(todo) < len(mine):
        log(f"resuming: {len(mine) - len(todo)} of {len(mine)} chunks already done")
    run = chunk_function(sw, eng, outputs)
    steps = chunk_spec(sw, eng, outputs).horizon
    t0, written = time.perf_counter(), []
    bar = tqdm(total=len(todo) * sw.chunk_size, unit="rollout", disable=not progress, smoothing=0.1,
               desc=f"sweep {sw.name}")
    done = 0
    try:
        for k, ids, met in batch.map_chunks(run, lambda ids: rollout_inputs(sw, ids), sw.n_rollouts,
                                            sw.chunk_size, todo):
            tmp = _chunk_path(out, k).with_suffix(".tmp.npz")
            np.savez(tmp, ids=ids, **met)
            os.replace(tmp, _chunk_path(out, k))
            written.append(time.perf_counter() - t0)
            write_json(out / "timing.json", chunk_timing(written, sw.chunk_size, steps))
            done += 1
            bar.update(sw.chunk_size)
            if max_chunks is not None and done >= max_chunks and done < len(todo):
                return None
    except KeyboardInterrupt:
        bar.close()
        log(f"interrupted: {done} new chunks saved in {out}; continue with --resume")
        raise
    bar.close()
    if all(_chunk_path(out, k).exists() for k in range(sw.n_chunks)):
        return assemble(sw, out, outputs)
    return None


def assemble(sw: SweepSpec, out: Path, outputs: str = MAP_OUTPUTS) -> Path:
    """Collect every chunk into results.nc: dims (schedule, *axes), and "replica" last when the
    sweep has R > 1 replicas per cell; one variable per metric that the rollouts' `outputs`
    compute, the perturbations drawn (perturb_<leaf>, with replicas), and per cell the survival
    probability over its replicas with its Wilson interval (survival_p, survival_lo,
    survival_hi; R = 1: 0 or 1 and the interval of one rollout)."""
    values, seen = {}, np.zeros(sw.n_rollouts, int)
    for k in range(sw.n_chunks):
        with np.load(_chunk_path(out, k)) as z:
            ids = z["ids"]
            seen[ids] += 1
            for m in z.files:
                if m == "ids" or m in {a.name for a in sw.axes}:
                    continue
                arr = values.setdefault(m, np.full(sw.n_rollouts, np.nan if z[m].dtype.kind == "f" else 0,
                                                   z[m].dtype))
                arr[ids] = z[m]
    if not np.all(seen == 1):
        raise RuntimeError(f"rollouts computed {seen.min()}..{seen.max()} times; expected exactly once")
    dims = ("schedule",) + tuple(a.name for a in sw.axes)
    coords = {"schedule": [n for n, _ in sw.schedules]} | {a.name: list(a.values) for a in sw.axes}
    shape = sw.shape
    if sw.replicas > 1:
        dims, shape = dims + ("replica",), shape + (sw.replicas,)
        coords["replica"] = list(range(sw.replicas))
        drawn = rollout_cases(sw, np.arange(sw.n_rollouts)).values
        for key in replicas.DRAW_KEYS:
            if key in drawn:
                values[f"perturb_{key.rsplit('.', 1)[1]}"] = np.asarray(drawn[key])
    data = {}
    for m, v in values.items():
        v = v.reshape(shape)
        if v.dtype == bool:
            v = v.astype(np.int8)
        elif v.dtype.kind == "i":
            v = v.astype(np.int32)
        data[m] = (dims, v)
    surv = np.asarray(values["survived"], float).reshape(sw.shape + (sw.replicas,))
    p, lo, hi = replicas.wilson(surv.sum(-1), sw.replicas)
    cell_dims = dims[:len(sw.shape)]
    data |= {"survival_p": (cell_dims, p), "survival_lo": (cell_dims, lo), "survival_hi": (cell_dims, hi)}
    ds = xr.Dataset(data, coords=coords)
    for a in sw.axes:  # the unit of each axis, from the one table of units (the config reference)
        ds[a.name].attrs["units"] = FIELD_DOCS[a.key][0] if a.key in FIELD_DOCS else "-"
        if a.key == "scenario.body_model":  # codes on the axis; their names beside them
            ds[a.name].attrs["labels"] = ", ".join(f"{int(v)} = {BODY_MODELS[int(v)]}" for v in a.values)
    ds.attrs.update({"sweep_name": sw.name, "sweep_file": sw.text, "outputs": outputs,
                     "replicas": sw.replicas, "perturb": json.dumps(dataclasses.asdict(sw.perturb)),
                     "axis_keys": json.dumps({a.name: a.key for a in sw.axes}),
                     "schedules": json.dumps({n: schema.plain(s) for n, s in sw.schedules}),
                     "base_config": json.dumps(sw.base.to_dict()),
                     "fall_criteria": json.dumps(schema.plain(sw.base.fall)),
                     **{k: str(v) for k, v in provenance().items()}})
    path = out / "results.nc"
    ds.to_netcdf(path, engine="scipy")
    return path


def open_results(out_dir) -> xr.Dataset:
    return xr.load_dataset(Path(out_dir) / "results.nc", engine="scipy")
