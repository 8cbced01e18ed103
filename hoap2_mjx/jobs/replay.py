"""Re-run chosen cells of a finished sweep with signals and render them (never stored frames).

A cell is fixed by `select` = {axis: value} (nearest grid value) for every sweep axis; the
schedule axis may be left free, and then every schedule is rendered side by side (e.g. damped vs
undamped at the same impact).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from hoap2_mjx.outputs import render
from hoap2_mjx.jobs import simulate, sweep
from hoap2_mjx.config import RunConfig


def cell_configs(sweep_dir, select: dict) -> list[tuple[str, RunConfig]]:
    """The run configs of the selected cells (every schedule unless `select` fixes one). In a
    sweep with replicas, `select["replica"]` = r picks replica r's perturbed rollout (default:
    the unperturbed cell)."""
    sw = sweep.load_sweep(Path(sweep_dir) / "sweep.toml")
    select = dict(select)
    replica = select.pop("replica", None)
    if replica is not None and not (float(replica).is_integer() and 0 <= int(replica) < sw.replicas):
        raise ValueError(f"--select replica={replica}: the sweep has replicas 0..{sw.replicas - 1}")
    missing = [a.name for a in sw.axes if a.name not in select]
    if missing:
        raise ValueError(f"--select must fix every sweep axis; missing: {', '.join(missing)}")
    unknown = set(select) - {a.name for a in sw.axes} - {"schedule"}
    if unknown:
        raise ValueError(f"--select {sorted(unknown)[0]}: not an axis (axes: {', '.join(a.name for a in sw.axes)}, schedule)")
    names = [n for n, _ in sw.schedules]
    if "schedule" in select and select["schedule"] not in names:
        raise ValueError(f"--select schedule={select['schedule']}: not one of {', '.join(names)}")
    picks = [select["schedule"]] if "schedule" in select else names
    out = []
    for name in picks:
        s_i = names.index(name)
        ids = [s_i]
        for ax in sw.axes:
            ids.append(int(np.argmin(np.abs(np.asarray(ax.values) - float(select[ax.name])))))
        flat = np.ravel_multi_index(tuple(ids), sw.shape)
        params, scen = (sweep.cell_inputs(sw, np.array([flat])) if replica is None else
                        sweep.rollout_inputs(sw, np.array([flat * sw.replicas + int(replica)])))
        take = lambda tree: type(tree)(**{f.name: (take(getattr(tree, f.name))
                                                    if dataclasses.is_dataclass(getattr(tree, f.name))
                                                    else float(getattr(tree, f.name)[0]))
                                           for f in dataclasses.fields(tree)})
        label = name + ", " + ", ".join(f"{ax.name}={ax.values[i]:.4g}" for ax, i in zip(sw.axes, ids[1:]))
        label += "" if replica is None else f", replica {int(replica)}"
        out.append((label, dataclasses.replace(sw.base, name=label, params=take(params), scenario=take(scen))))
    return out


def render_cells(sweep_dir, select: dict, out_path, camera: str = "side", width: int = 480,
                 height: int = 360, log=print) -> Path:
    cfgs = cell_configs(sweep_dir, select)
    eng = simulate.Engine.get(cfgs[0][1].joints)  # the sweep's base: one structure for every cell
    frames, labels = [], []
    for label, cfg in cfgs:
        met, sig = simulate.run(cfg, eng)
        log(f"{label}: survived={bool(met['survived'])} impact_speed={float(met['impact_speed']):.3f} m/s")
        m_plant = simulate.plant_model(cfg, eng, sig)
        frames.append(render.render_frames(m_plant, sig["qpos"], camera=camera, width=width, height=height))
        labels.append(f"{label}: {'survived' if met['survived'] else 'fell'}")
    tiled = render.side_by_side(frames, labels) if len(frames) > 1 else frames[0]
    t = sig["time"]
    fps = 1.0 / float(t[1] - t[0]) if len(t) > 1 else 30.0
    return render.write_video(tiled, out_path, fps=min(fps, 100.0))
