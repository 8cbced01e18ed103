"""Survival of the future-work map by region (host side, reads a sweep's results.nc).

    python scripts/future_regions.py OUT_DIR [--json FILE]

For a sweep over obstacle height (< 0: a step down) x descent x schedules with replicas
(sweeps/cpu_map_future.toml): per schedule (the controller's variants), the survival rate over each region's rollouts (step down h < 0, flat h = 0, obstacle
h > 0, and among the obstacle's rollouts those whose first contact was a side face: toe trips)
with its Wilson interval over the region's cells (n = cells: a cell's replicas are not
independent draws of the map), and against the paper's schedule the cells rescued / broken, counted only where the cells' Wilson intervals
over their replicas separate, and where the cell's probability moved by at least 1/2; paired
rollout by rollout (the same draws), the paper's falls saved and survivals broken, over the map
and per region of the paper's rollout (step down, flat, obstacle top, toe trip).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from hoap2_mjx.jobs import sweep
from hoap2_mjx.sim import metrics, replicas

REGIONS = ("step_down", "flat", "obstacle")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    ds = sweep.open_results(Path(a.out))
    h = ds["obstacle_height"].values
    region = np.where(h < -1e-4, "step_down", np.where(h > 1e-4, "obstacle", "flat"))
    R = ds.sizes["replica"]
    res = {}
    ref = ds.sel(schedule="paper")
    k_ref = ref["survived"].sum("replica").values
    _, lo_ref, hi_ref = replicas.wilson(k_ref, R)
    for s in [str(x) for x in ds["schedule"].values]:
        d = ds.sel(schedule=s)
        surv = d["survived"].values.astype(float)  # (h, descent, replica)
        k = surv.sum(-1)
        _, lo, hi = replicas.wilson(k, R)
        above, below = replicas.separated(lo, hi, lo_ref, hi_ref)
        row = {}
        for r in REGIONS:
            m = region == r
            cells = k[m] / R
            p, clo, chi = replicas.wilson(cells.sum(), cells.size)
            row[r] = {"rate": float(p), "interval": [float(clo), float(chi)], "cells": int(cells.size),
                      "rescued_separated": int(above[m].sum()), "broken_separated": int(below[m].sum()),
                      "rescued_half": int(((k[m] - k_ref[m]) / R >= 0.5).sum()),
                      "broken_half": int(((k_ref[m] - k[m]) / R >= 0.5).sum())}
        side = d["impact_side"].values.astype(bool) & (region == "obstacle")[:, None, None]
        row["toe_trip_rollouts"] = {"n": int(side.sum()), "survived": int((surv.astype(bool) & side).sum())}
        fm = d["fall_mode"].values
        row["fall_modes"] = {metrics.FALL_MODE_NAMES[i]: int((fm == i).sum()) for i in range(len(metrics.FALL_MODE_NAMES))}
        row["all"] = {"rate": float(surv.mean())}
        # paired against the paper's schedule rollout by rollout (the same replica draws): the
        # share of its falls saved net, and of its survivals broken
        s_ref = ref["survived"].values.astype(bool)
        saved, broken = int((surv.astype(bool) & ~s_ref).sum()), int((~surv.astype(bool) & s_ref).sum())
        row["paired"] = {"saved": saved, "broken": broken, "paper_falls": int((~s_ref).sum()),
                         "paper_survivals": int(s_ref.sum()),
                         "net_saved_share": (saved - broken) / max(int((~s_ref).sum()), 1),
                         "broken_share": broken / max(int(s_ref.sum()), 1)}
        # ... per region of the paper's rollout: step down, flat, obstacle (first contact on its
        # top) and the paper's toe trips (first contact on the obstacle's side face)
        trip_ref = ref["impact_side"].values.astype(bool) & (region == "obstacle")[:, None, None]
        where = {"step_down": (region == "step_down")[:, None, None] & ~trip_ref,
                 "flat": (region == "flat")[:, None, None] & ~trip_ref,
                 "obstacle_top": (region == "obstacle")[:, None, None] & ~trip_ref, "toe_trip": trip_ref}
        sb = surv.astype(bool)
        row["paired_by_region"] = {r: {"rollouts": int(w.sum()), "saved": int((sb & ~s_ref & w).sum()),
                                       "broken": int((~sb & s_ref & w).sum())} for r, w in where.items()}
        descents = ds["descent"].values
        row["by_descent"] = {r: {f"{float(t):.3f}": float(surv[region == r][:, j].mean())
                                 for j, t in enumerate(descents)} for r in REGIONS}
        res[s] = row
        print(f"{s:16s}: " + "; ".join(
            f"{r} {100 * row[r]['rate']:.1f}% [{100 * row[r]['interval'][0]:.0f}, {100 * row[r]['interval'][1]:.0f}]"
            f" (+{row[r]['rescued_separated']}/-{row[r]['broken_separated']})" for r in REGIONS)
            + f"; toe trips {row['toe_trip_rollouts']['survived']}/{row['toe_trip_rollouts']['n']} survive"
            + f"; all {100 * row['all']['rate']:.1f}%"
            + f"; paired: {row['paired']['saved']} saved, {row['paired']['broken']} broken"
              f" ({100 * row['paired']['net_saved_share']:.0f}% of the paper's falls net,"
              f" {100 * row['paired']['broken_share']:.1f}% of its survivals broken)")
        print(f"{'':16s}  paired by region: " + "; ".join(
            f"{r} +{v['saved']}/-{v['broken']} of {v['rollouts']}" for r, v in row["paired_by_region"].items()))
        for r in REGIONS:
            print(f"{'':16s}  {r:9s} by descent: " + " ".join(
                f"{t} {100 * v:.0f}%" for t, v in row["by_descent"][r].items()))
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
