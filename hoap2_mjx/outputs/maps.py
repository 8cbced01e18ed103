"""Survival maps from a sweep's labelled results (host-side, matplotlib).

Panels: one per schedule, side by side, same colour scale; difference maps against the first
schedule (e.g. damped − undamped); time-to-fall and peak-|l_C| maps. Axes other than the two
plotted are reduced by the mean (survival rate) or fixed with `select={"axis": value}`.
When a map's axes are (obstacle height, descent) the measured impact speed is drawn as contours.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import xarray as xr  # noqa: E402

from hoap2_mjx.plant.bodies import BODY_MODELS  # noqa: E402
from hoap2_mjx.outputs.json_io import write_json  # noqa: E402

PAPER_POINT = {"obstacle_height": 0.02, "descent": 0.09}  # Table 2: 0.02 m, impact 1.045 m/s
# Axis names for the plots; the unit comes from the results (each axis coordinate's "units"
# attribute, written by the sweep from the config reference).
LABELS = {"obstacle_height": "obstacle height", "descent": "swing descent time",
          "D_omega": "D_ω", "damper_duration": "damper duration",
          "damper_delay": "damper delay", "K_X_impact": "post-impact K_X",
          "friction": "friction", "contact_timeconst": "contact time constant",
          "obstacle_offset": "obstacle rear edge − heel", "apex": "swing apex"}


def axis_label(da: xr.DataArray, name: str) -> str:
    """`LABELS[name] (unit)`, the unit from the coordinate's "units" attribute (none for "-")."""
    unit = da[name].attrs.get("units", "-") if name in da.coords else "-"
    return LABELS.get(name, name) + ("" if unit in ("", "-") else f" ({unit})")


def parse_select(items) -> dict:
    """['axis=value', ...] -> {axis: float} (body_model=<name> -> its code)."""
    out = {}
    for it in items or ():
        if "=" not in it:
            raise ValueError(f"--select expects axis=value, got {it!r}")
        k, v = it.split("=", 1)
        v = "inf" if v.strip().lower() == "none" else v  # an absent limit (torque_limit=none)
        if k.strip() == "body_model" and v.strip() in BODY_MODELS:  # by name: the axis holds codes
            v = str(BODY_MODELS.index(v.strip()))
        out[k.strip()] = float(v) if k.strip() != "schedule" else v.strip()
    return out


def select_cells(ds: xr.Dataset, select: dict) -> xr.Dataset:
    """`ds` with the axes of `select` fixed (the nearest value; exact for schedule and inf)."""
    for k, v in select.items():
        if k not in ds.dims:
            raise ValueError(f"--select {k}: not an axis of this sweep (axes: {', '.join(ds.dims)})")
        exact = k == "schedule" or np.isinf(v)  # nearest is undefined at inf
        ds = ds.sel({k: v}, method=None if exact else "nearest")
    return ds


def reduce_to_2d(ds: xr.Dataset, x: str, y: str, select: dict) -> xr.Dataset:
    ds = select_cells(ds, select)
    others = [d for d in ds.dims if d not in (x, y, "schedule")]
    return ds.mean(others) if others else ds


def _grid(da: xr.DataArray, x: str, y: str):
    da = da.transpose(y, x)
    return da[x].values, da[y].values, da.values


def _panel(ax, da, x, y, vmin, vmax, cmap, title, speed=None):
    xs, ys, z = _grid(da, x, y)
    im = ax.pcolormesh(xs, ys, z, vmin=vmin, vmax=vmax, cmap=cmap, shading="nearest")
    if speed is not None and len(xs) > 1 and len(ys) > 1:
        _, _, sp = _grid(speed, x, y)
        cs = ax.contour(xs, ys, sp, levels=[0.25, 0.5, 0.75, 1.0, 1.25], colors="k", linewidths=0.7)
        ax.clabel(cs, fmt="%.2f m/s", fontsize=7)
    px, py = PAPER_POINT.get(x), PAPER_POINT.get(y)
    if px is not None and py is not None:
        ax.plot([px], [py], marker="*", ms=14, mfc="w", mec="k", ls="none", label="paper (Table 2)")
        ax.legend(loc="upper right", fontsize=7)
    ax.set_title(title)
    ax.set_xlabel(axis_label(da, x))
    ax.set_ylabel(axis_label(da, y))
    return im


def rate_summary(ds: xr.Dataset, select: dict | None = None) -> dict:
    """Per schedule, over the cells left after `select`: the survival rate (no fall and settled
    at the end: what the maps draw) and the no-fall rate (did not fall: the paper's count)."""
    select = select or {}
    d = select_cells(ds, select)
    scheds = [str(s) for s in d["schedule"].values] if "schedule" in d.dims else [str(select.get("schedule"))]
    out = {}
    refs = [r for r in REFERENCE_SCHEDULES if r in scheds]
    for s in scheds:
        di = d.sel(schedule=s) if "schedule" in d.dims else d
        out[s] = {"cells": int(di["survived"].size),
                  "survival_rate": float(di["survived"].astype(float).mean()),
                  "no_fall_rate": float(1.0 - di["fallen"].astype(float).mean())}
        for r in refs:
            if r == s:
                continue
            mine, ref = di["survived"].values.astype(bool), d.sel(schedule=r)["survived"].values.astype(bool)
            out[s][f"vs_{r}"] = {"rescued": int(np.sum(mine & ~ref)), "broken": int(np.sum(~mine & ref)),
                                 "reference_falls": int(np.sum(~ref))}
    return out


# the schedules a map's other schedules are counted against (cells rescued / broken), when present
REFERENCE_SCHEDULES = ("no_damping", "paper")


def summary_lines(summary: dict) -> list[str]:
    lines = []
    for s, r in summary.items():
        vs = "".join(f"; vs {k[3:]}: {v['rescued']} rescued, {v['broken']} broken"
                     for k, v in r.items() if k.startswith("vs_"))
        lines.append(f"{s}: survival {r['survival_rate']:.1%} (no fall and settled), no-fall "
                     f"{r['no_fall_rate']:.1%} (the paper's count), {r['cells']} cells{vs}")
    return lines


def survival_maps(ds: xr.Dataset, out_dir, x: str | None = None, y: str | None = None,
                  select: dict | None = None, fmt=("png", "pdf")) -> list[Path]:
    """Write survival, difference, time-to-fall and peak-|l_C| maps; returns the files."""
    select = select or {}
    axes = [d for d in ds["survived"].dims if d != "schedule" and d not in select]
    if x is None or y is None:
        if len(axes) < 2:
            raise ValueError(f"need two free axes to draw a map, have {axes}")
        x, y = (x or axes[0]), (y or (axes[1] if axes[1] != x else axes[0]))
    d2 = reduce_to_2d(ds, x, y, select)
    scheds = list(d2["schedule"].values) if "schedule" in d2.dims else [select.get("schedule")]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n_red = int(np.prod([ds.sizes[d] for d in ds["survived"].dims if d not in (x, y, "schedule") and d not in select]))
    note = f" (mean over {n_red} cells of the other axes)" if n_red > 1 else ""
    files = []
    speed = d2["impact_speed"].isel(schedule=0) if "schedule" in d2["impact_speed"].dims else d2["impact_speed"]

    def figure(var, title, cmap, vmin, vmax, label, diff=False):
        sel = scheds[1:] if diff else scheds
        if not sel:
            return
        fig, axs = plt.subplots(1, len(sel), figsize=(4.6 * len(sel) + 1.2, 4.0), squeeze=False,
                                constrained_layout=True)
        for ax, s in zip(axs[0], sel):
            da = d2[var].sel(schedule=s) if "schedule" in d2[var].dims else d2[var]
            if diff:
                da = da - d2[var].sel(schedule=scheds[0])
            im = _panel(ax, da, x, y, vmin, vmax, cmap, f"{s}" + (f" − {scheds[0]}" if diff else ""), speed)
        fig.colorbar(im, ax=axs[0].tolist(), label=label)
        fig.suptitle(title + note, fontsize=10)
        for ext in fmt:
            p = out / f"{var}{'_diff' if diff else ''}_{x}_{y}.{ext}"
            fig.savefig(p, dpi=130)
            files.append(p)
        plt.close(fig)

    d2 = d2.assign(survival=d2["survived"].astype(float))
    summary = rate_summary(ds, select)
    write_json(out / "summary.json", {"select": select, "schedules": summary})  # non-finite: null
    rates = "; ".join(f"{s} {r['survival_rate']:.1%} (no-fall {r['no_fall_rate']:.1%})" for s, r in summary.items())
    figure("survival", "Survival = no fall and settled at the end; fall criteria in the results' attrs\n"
           + rates, "RdYlGn", 0, 1, "survival")
    figure("survival", "Survival difference against the first schedule", "RdBu", -1, 1, "Δ survival", diff=True)
    tf = d2["t_fall"].where(np.isfinite(d2["t_fall"]))
    d2 = d2.assign(time_to_fall=tf)
    figure("time_to_fall", "Time of fall (blank: survived)", "viridis", float(np.nanmin(tf)) if np.isfinite(tf).any() else 0, 2.5, "t_fall (s)")
    figure("peak_lC", "Peak |l_C| after touchdown", "magma", 0, float(np.nanpercentile(d2["peak_lC"], 95)) or 1, "kg m²/s")
    return files + [out / "summary.json"]  # the figures first (notebooks show files[0])
