"""One rollout of a run config with everything a reader needs: signals, metrics, figures.

Outputs in `out_dir`: signals.nc (labelled, NetCDF), summary.json (metrics, config, versions),
the paper's figures (Fig. 2 SAM, Fig. 3 CoP, tracking, torques, schedule), a snapshot strip
(Fig. 3-4 style) and, on request, a video.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from hoap2_mjx.outputs import plots, render, signals_io
from hoap2_mjx.plant import scenario as scen
from hoap2_mjx.config import RunConfig
from hoap2_mjx.outputs.json_io import write_json
from hoap2_mjx.sim.engine import Engine, provenance, to_numpy
from hoap2_mjx.sim.diagnostics import DOMEGA_GROUPS, MOTOR_GROUPS


def run(cfg: RunConfig, engine: Engine | None = None) -> tuple[dict, dict]:
    """(metrics, signals) of one rollout (NumPy)."""
    eng = engine or Engine.get(cfg.joints)
    met, sig = eng.single(cfg.spec(eng.dt))(cfg.params, cfg.scenario, cfg.fall)
    return to_numpy(met), to_numpy(sig)


def undamped(cfg: RunConfig) -> RunConfig:
    """The same run with the RAA damper removed (for the Fig. 2 comparison)."""
    sched = dataclasses.replace(cfg.params.schedule, damper_gain=0.0)
    return dataclasses.replace(cfg, name=f"{cfg.name} (no damping)",
                               params=dataclasses.replace(cfg.params, schedule=sched))


def plant_model(cfg: RunConfig, eng: Engine, signals: dict):
    """A CPU MjModel with the scenario's obstacle, for rendering."""
    heel = float(signals["foot_pos"][0, 1, 0]) + float(cfg.params.step.length) - float(eng.idx.sole_half_extent[0])
    return scen.apply_scenario_mj(eng.mj_model, cfg.scenario, eng.idx, heel)


def diagnostics(met: dict, group_limits: dict) -> dict:
    """The damper diagnostics of one rollout's metrics, grouped for summary.json (DamperDiag)."""
    vec = lambda f: [float(met[f.format(a)]) for a in "xyz"]
    return {
        "delta_omega_at_touchdown_rad_s": {g: vec(f"domega_td_{g}_{{}}") for g in DOMEGA_GROUPS},
        "damper_window_s": float(met["window_time"]),
        "window_ground_moment_impulse_Nms": {"commanded": vec("window_moment_cmd_{}"),
                                             "realised": vec("window_moment_real_{}")},
        "window_peak_ground_moment_Nm": {"commanded": float(met["window_peak_moment_cmd"]),
                                         "realised": float(met["window_peak_moment_real"])},
        "peak_torque_demand_Nm": {g: {"window": float(met[f"tau_peak_window_{g}"]),
                                      "run": float(met[f"tau_peak_{g}"]),
                                      "limit": group_limits[g] if np.isfinite(group_limits[g]) else None}
                                  for g in MOTOR_GROUPS},
    }


def simulate(cfg: RunConfig, out_dir, *, compare_undamped: bool = False, video: bool = False,
             snapshots: bool = True, log=print) -> dict:
    eng = Engine.get(cfg.joints)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    met, sig = run(cfg, eng)
    runs = [(cfg.name, sig)]
    extra = {}
    if compare_undamped and float(cfg.params.schedule.damper_gain) > 0:
        m2, s2 = run(undamped(cfg), eng)
        runs.append((f"{cfg.name} (no damping)", s2))
        extra["no_damping"] = m2
    prov = provenance()
    attrs = {"config": cfg.to_dict(), **prov}
    joint_names = [eng.mj_model.joint(i).name for i in range(1, eng.mj_model.njnt)]
    signals_io.write_signals(out / "signals.nc", sig, met, attrs, joint_names=joint_names)
    limits = np.asarray(scen.joint_torque_limits(cfg.scenario, eng.idx))
    group_limits = dict(zip(scen.MOTOR_GROUPS, np.asarray(scen.group_torque_limits(cfg.scenario)).tolist()))
    summary = {"metrics": met, **({"comparison": extra} if extra else {}),
               "damper_diagnostics": diagnostics(met, group_limits), "config": cfg.to_dict(),
               "provenance": prov}
    write_json(out / "summary.json", summary)
    files = plots.paper_figures(runs, eng.idx.sole_half_extent, joint_names, limits, out)
    diag_runs = [(cfg.name, met)] + ([("no damping", extra["no_damping"])] if extra else [])
    files.append(plots.damper_diagnostics(diag_runs, DOMEGA_GROUPS, group_limits, out / "damper_diagnostics.png"))
    if snapshots or video:
        try:
            m_plant = plant_model(cfg, eng, sig)
            t = sig["time"]
            if snapshots:
                times = [0.5, 0.65, float(min(met["t_td"], t[-1])), float(min(met["t_td"] + 0.03, t[-1])), 1.2, float(t[-1])]
                k = [int(np.argmin(np.abs(t - x))) for x in times]
                files.append(render.snapshot_strip(m_plant, sig["qpos"][k], t[k], out / "snapshots.png", n=len(k)))
            if video:
                frames = render.render_frames(m_plant, sig["qpos"], camera="side")
                fps = 1.0 / float(t[1] - t[0]) if len(t) > 1 else 30.0
                files.append(render.write_video(frames, out / "rollout.mp4", fps=min(fps, 100.0)))
        except render.RenderUnavailable as e:
            log(f"rendering skipped: {e}")
    summary["files"] = [str(f) for f in files]
    return summary
