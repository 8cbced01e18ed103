"""Survival maps from a sweep's labelled results (host-side, matplotlib).

Panels: one per schedule, side by side, same colour scale; survival-probability maps (a cell's
rollouts: its replicas, k/n with a Wilson interval, knife-edge cells marked), difference maps
against the first schedule (e.g. damped − undamped; unresolved differences marked), a fall-mode
map (blow-ups marked), time-to-fall and peak-|l_C| maps. Axes other than the two plotted are
pooled (their rollouts count in the cell's k/n) or fixed with `select={"axis": value}`.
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
from hoap2_mjx.sim import replicas  # noqa: E402
from hoap2_mjx.sim.metrics import FALL_MODE_NAMES  # noqa: E402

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


def _replicas(ds: xr.Dataset) -> int:
    return int(ds.sizes.get("replica", 1))


def cell_counts(ds: xr.Dataset, var: str = "survived", keep=("schedule",)) -> tuple[xr.DataArray, int]:
    """(k, n): per cell of the dims in `keep`, the number of rollouts with `var` set, summed over
    every other dim (the replicas and the reduced axes), and the rollouts per cell n."""
    da = ds[var].astype(float)
    red = [d for d in da.dims if d not in keep]
    n = int(np.prod([da.sizes[d] for d in red])) if red else 1
    return (da.sum(red) if red else da), n


def rate_summary(ds: xr.Dataset, select: dict | None = None) -> dict:
    """Per schedule, over the rollouts left after `select`: the survival rate (no fall and settled
    at the end: what the maps draw) and the no-fall rate (did not fall: the paper's count), each
    with its Wilson interval over the rollouts (`replicas.wilson`). With replicas (R > 1): the
    cells whose survival interval straddles 0.5 (knife-edge), and cells rescued / broken against
    a reference schedule counted only where the two cells' intervals separate. R = 1: a cell has
    no interval and rescued / broken count the binary outcomes. With fall modes in the results:
    the rollouts of each `metrics.FallMode` (blow-ups among them)."""
    select = select or {}
    d = select_cells(ds, select)
    scheds = [str(s) for s in d["schedule"].values] if "schedule" in d.dims else [str(select.get("schedule"))]
    R = _replicas(d)
    cell_dims = [x for x in d["survived"].dims if x not in ("schedule", "replica")]
    out = {}
    refs = [r for r in REFERENCE_SCHEDULES if r in scheds]

    def cells_of(s):  # per cell: k survivors of R, its interval
        di = d.sel(schedule=s) if "schedule" in d.dims else d
        k, n = cell_counts(di, keep=tuple(cell_dims))
        return (k.values, *replicas.wilson(k.values, n)[1:])

    for s in scheds:
        di = d.sel(schedule=s) if "schedule" in d.dims else d
        n = int(di["survived"].size)
        k_s, k_nf = int(di["survived"].astype(int).sum()), int(n - di["fallen"].astype(int).sum())
        _, lo, hi = replicas.wilson(k_s, n)
        _, nlo, nhi = replicas.wilson(k_nf, n)
        r_s = {"cells": n // R, "survival_rate": k_s / n, "no_fall_rate": k_nf / n}
        if R > 1 or "fall_mode" in di:
            r_s |= {"rollouts": n, "replicas": R, "survival_interval": [float(lo), float(hi)],
                    "no_fall_interval": [float(nlo), float(nhi)]}
        if R > 1:
            _, clo, chi = cells_of(s)
            r_s["knife_edge_cells"] = int(np.sum(replicas.straddles(clo, chi)))
        if "fall_mode" in di:
            modes = di["fall_mode"].values.astype(int).ravel()
            r_s["fall_modes"] = {name: int(np.sum(modes == code)) for code, name in enumerate(FALL_MODE_NAMES)}
            r_s["blowups"] = r_s["fall_modes"]["blowup"]
        for r in refs:
            if r == s:
                continue
            if R > 1:
                _, lo_s, hi_s = cells_of(s)
                k_r, lo_r, hi_r = cells_of(r)
                up, down = replicas.separated(lo_s, hi_s, lo_r, hi_r)
                r_s[f"vs_{r}"] = {"rescued": int(np.sum(up)), "broken": int(np.sum(down)),
                                  "reference_falls": int(np.sum(k_r < R)), "counted": "intervals separate"}
            else:
                mine, ref = di["survived"].values.astype(bool), d.sel(schedule=r)["survived"].values.astype(bool)
                r_s[f"vs_{r}"] = {"rescued": int(np.sum(mine & ~ref)), "broken": int(np.sum(~mine & ref)),
                                  "reference_falls": int(np.sum(~ref))}
        out[s] = r_s
    return out


# the schedules a map's other schedules are counted against (cells rescued / broken), when present
REFERENCE_SCHEDULES = ("no_damping", "paper")


def _interval(r: dict, key: str) -> str:
    iv = r.get(key.replace("rate", "interval"))
    return f" [{iv[0]:.1%}, {iv[1]:.1%}]" if iv else ""


def summary_lines(summary: dict) -> list[str]:
    lines = []
    for s, r in summary.items():
        vs = "".join(f"; vs {k[3:]}: {v['rescued']} rescued, {v['broken']} broken"
                     + (" (intervals separate)" if "counted" in v else "")
                     for k, v in r.items() if k.startswith("vs_"))
        reps = f" x {r['replicas']} replicas, {r['knife_edge_cells']} knife-edge" if r.get("replicas", 1) > 1 else ""
        blow = f", {r['blowups']} blow-ups" if "blowups" in r else ""
        lines.append(f"{s}: survival {r['survival_rate']:.1%}{_interval(r, 'survival_rate')} (no fall and "
                     f"settled), no-fall {r['no_fall_rate']:.1%}{_interval(r, 'no_fall_rate')} (the paper's "
                     f"count), {r['cells']} cells{reps}{blow}{vs}")
    return lines


def _marks(ax, da, x, y, mask, marker, color, label):
    """Draw `marker` at the cells where `mask` (a DataArray over x, y) is set."""
    xs, ys, m = _grid(mask, x, y)
    yy, xx = np.nonzero(np.asarray(m, bool))
    if len(xx):
        ax.plot(xs[xx], ys[yy], ls="none", marker=marker, ms=5, mec=color, mfc=color if marker == "." else "none",
                label=label)
        ax.legend(loc="upper right", fontsize=7)


MODE_COLORS = ("#2ca02c", "#e377c2", "#ff7f0e", "#8c564b", "#9467bd", "#d62728", "#bcbd22")  # FallMode order


def survival_maps(ds: xr.Dataset, out_dir, x: str | None = None, y: str | None = None,
                  select: dict | None = None, fmt=("png", "pdf")) -> list[Path]:
    """Write survival-probability, difference, fall-mode, time-to-fall and peak-|l_C| maps and
    summary.json; returns the files.

    A cell's survival probability is k/n over its rollouts (its replicas, and the cells of the
    axes reduced away), with its Wilson interval; with replicas (R > 1) a dot marks the cells
    whose interval straddles 0.5 (knife-edge) on the probability maps, and the cells whose two
    intervals overlap (difference not resolved) on the difference maps; × marks a cell with a
    numerical blow-up. The fall-mode map shows each cell's most frequent `metrics.FallMode`.
    """
    select = select or {}
    axes = [d for d in ds["survived"].dims if d not in ("schedule", "replica") and d not in select]
    if x is None or y is None:
        if len(axes) < 2:
            raise ValueError(f"need two free axes to draw a map, have {axes}")
        x, y = (x or axes[0]), (y or (axes[1] if axes[1] != x else axes[0]))
    d = select_cells(ds, select)
    scheds = list(d["schedule"].values) if "schedule" in d.dims else [select.get("schedule")]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    R = _replicas(d)
    keep = ("schedule", x, y) if "schedule" in d.dims else (x, y)
    k, n = cell_counts(d, keep=keep)
    p, lo, hi = (xr.apply_ufunc(lambda v, i=i: replicas.wilson(v, n)[i], k) for i in range(3))
    n_red = n // R
    note = f" (over {n_red} cells of the other axes)" if n_red > 1 else ""
    note += f", {R} replicas per cell" if R > 1 else ""
    blow = cell_counts(d, "blowup", keep)[0] > 0 if "blowup" in d else None
    files = []
    speed_src = d["impact_speed"].mean("replica") if "replica" in d["impact_speed"].dims else d["impact_speed"]
    speed = reduce_to_2d(speed_src.to_dataset(), x, y, {})["impact_speed"]
    speed = speed.isel(schedule=0) if "schedule" in speed.dims else speed

    def pick(da, s):
        return da.sel(schedule=s) if "schedule" in da.dims else da

    def figure(fields, title, cmap, vmin, vmax, label, name, diff=False, marks=None, ticks=None):
        sel = scheds[1:] if diff else scheds
        if not sel:
            return
        fig, axs = plt.subplots(1, len(sel), figsize=(4.6 * len(sel) + 1.2, 4.0), squeeze=False,
                                constrained_layout=True)
        for ax, s in zip(axs[0], sel):
            da = pick(fields, s) - (pick(fields, scheds[0]) if diff else 0)
            im = _panel(ax, da, x, y, vmin, vmax, cmap, f"{s}" + (f" − {scheds[0]}" if diff else ""), speed)
            for mask, marker, color, lab in (marks(s) if marks else ()):
                _marks(ax, da, x, y, mask, marker, color, lab)
        cb = fig.colorbar(im, ax=axs[0].tolist(), label=label)
        if ticks is not None:
            cb.set_ticks(range(len(ticks)), labels=ticks)
        fig.suptitle(title + note, fontsize=10)
        for ext in fmt:
            path = out / f"{name}{'_diff' if diff else ''}_{x}_{y}.{ext}"
            fig.savefig(path, dpi=130)
            files.append(path)
        plt.close(fig)

    def prob_marks(s):
        m = []
        if R > 1:
            m.append((replicas.straddles(pick(lo, s), pick(hi, s)) & xr.ones_like(pick(p, s), bool),
                      ".", "k", "interval ∋ 0.5"))
        if blow is not None:
            m.append((pick(blow, s), "x", "m", "blow-up"))
        return m

    def diff_marks(s):
        if R == 1:
            return []
        up, down = replicas.separated(pick(lo, s), pick(hi, s), pick(lo, scheds[0]), pick(hi, scheds[0]))
        return [(~(up | down) & (pick(p, s) != pick(p, scheds[0])), ".", "k", "not resolved")]

    summary = rate_summary(ds, select)
    write_json(out / "summary.json", {"select": select, "schedules": summary})  # non-finite: null
    rates = "; ".join(f"{s} {r['survival_rate']:.1%}{_interval(r, 'survival_rate')}" for s, r in summary.items())
    figure(p, "Survival probability (no fall and settled at the end); fall criteria in the results' "
           "attrs\n" + rates, "RdYlGn", 0, 1, "survival probability", "survival", marks=prob_marks)
    figure(p, "Survival probability difference against the first schedule", "RdBu", -1, 1,
           "Δ survival probability", "survival", diff=True, marks=diff_marks)
    if "fall_mode" in d:
        modes = d["fall_mode"]
        red = [v for v in modes.dims if v not in keep]
        counts = xr.concat([(modes == c).sum(red) if red else (modes == c) for c in range(len(FALL_MODE_NAMES))],
                           "mode")
        mode = counts.argmax("mode").astype(float)
        cmap = matplotlib.colors.ListedColormap(MODE_COLORS)
        figure(mode, "Most frequent fall mode per cell (× = a numerical blow-up in the cell)", cmap, -0.5,
               len(FALL_MODE_NAMES) - 0.5, "fall mode", "fall_mode", ticks=[n.replace("_", " ") for n in FALL_MODE_NAMES],
               marks=lambda s: [(pick(blow, s), "x", "m", "blow-up")] if blow is not None else [])
    src = d
    tf = src["t_fall"].where(np.isfinite(src["t_fall"]))
    if "blowup" in src:  # a blow-up's fall time and peaks are not the robot's
        tf = tf.where(src["blowup"] == 0)
    red = [v for v in tf.dims if v not in keep]
    tf = tf.mean(red) if red else tf
    figure(tf, "Time of fall (mean over falls; blank: no fall; blow-ups excluded)", "viridis",
           float(np.nanmin(tf)) if np.isfinite(tf).any() else 0, 2.5, "t_fall (s)", "time_to_fall")
    lc = src["peak_lC"].where(src["blowup"] == 0) if "blowup" in src else src["peak_lC"]
    lc = lc.mean(red) if red else lc
    top = float(np.nanpercentile(lc, 95)) if np.isfinite(lc).any() else 1.0
    figure(lc, "Peak |l_C| after touchdown (blow-ups excluded)", "magma", 0, top or 1, "kg m²/s", "peak_lC")
    return files + [out / "summary.json"]  # the figures first (notebooks show files[0])
