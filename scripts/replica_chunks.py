"""A replica sweep at several chunk sizes: do the rates and cells move by less than their intervals?

    python scripts/replica_chunks.py [SWEEP] --chunks 32 64 [--full] [--only-run] --out DIR

Runs SWEEP (default: default_replicas) once per chunk size into DIR/chunk<C> (results.nc, maps,
summary.json), with --full also the first chunk size with every output (DIR/chunk<C>full: the
other compiled step), then reports per schedule the survival rate with its Wilson interval at each size,
the cells whose survival probability differs between sizes, whether each is a marked
(knife-edge: interval straddles 0.5) cell and how many moved outside the reference's 95 %
interval, and the binary outcomes that flip. A run whose results.nc is already in its folder is
read, not rerun (so device calls can run the sizes one at a time). Writes
DIR/replica_chunks.json. Host side.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import xarray as xr

from hoap2_mjx.jobs import sweep
from hoap2_mjx.outputs import maps
from hoap2_mjx.sim import replicas


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("sweep", nargs="?", default="default_replicas")
    ap.add_argument("--chunks", type=int, nargs="+", default=[32, 64])
    ap.add_argument("--out", default="out/replica_chunks")
    ap.add_argument("--full", action="store_true", help="also the first chunk size with outputs = full")
    ap.add_argument("--only-run", action="store_true", help="run what is missing, compare nothing")
    a = ap.parse_args()
    sw0 = sweep.load_sweep(a.sweep)
    out = Path(a.out)
    ds, timing, summ = {}, {}, {}
    runs = [(str(c), c, "survival") for c in a.chunks] + ([(f"{a.chunks[0]}full", a.chunks[0], "full")]
                                                          if a.full else [])
    for key, c, outputs in runs:
        sw = dataclasses.replace(sw0, chunk_size=c)
        folder = out / f"chunk{key}"
        if not (folder / "results.nc").is_file():
            t0 = time.perf_counter()
            sweep.run_sweep(sw, folder, progress=False, outputs=outputs)
            timing[key] = time.perf_counter() - t0
            print(f"chunk {key}: {timing[key]:.1f} s (outputs {outputs})", flush=True)
        counts = folder / "counts.nc"  # the survivors per cell (small: what a comparison needs)
        if not counts.is_file():
            d = sweep.open_results(folder)
            maps.survival_maps(d, folder / "maps", "obstacle_height", "descent", fmt=("png",))
            d["survived"].sum("replica").astype("int16").to_dataset(name="k").to_netcdf(counts)
            (folder / "summary_rates.json").write_text(json.dumps(maps.rate_summary(d), indent=1, default=float))
        if a.only_run:
            continue
        ds[key] = xr.open_dataset(counts)
        summ[key] = json.loads((folder / "summary_rates.json").read_text())
        print(f"chunk {key}: " + "; ".join(maps.summary_lines(summ[key])), flush=True)
    if a.only_run:
        return
    ref = runs[0][0]
    R = sw0.replicas
    import jax

    dev = jax.devices()[0]
    report = {"sweep": sw0.name, "replicas": R, "n_cells": sw0.n_cells, "timing_s": timing,
              "device": f"{dev.platform}:{dev.device_kind}",
              "summary": {k: summ[k] for k, _, _ in runs}, "pairs": {}}
    for c, _, _ in runs[1:]:
        pr = {}
        for s in [str(x) for x in ds[ref]["schedule"].values]:
            d0, d1 = ds[ref].sel(schedule=s), ds[c].sel(schedule=s)
            k0, k1 = d0["k"].values, d1["k"].values
            _, lo0, hi0 = replicas.wilson(k0, R)
            marked = replicas.straddles(lo0, hi0)
            moved = k0 != k1
            outside = (k1 / R < lo0) | (k1 / R > hi0)  # the other run's p outside this run's interval
            # rollouts that flip: at least |k1 − k0| per cell (the counts are what is kept)
            flips = int(np.sum(np.abs(k1.astype(int) - k0)))
            r0, r1 = summ[ref][s], summ[c][s]
            half = (r0["survival_interval"][1] - r0["survival_interval"][0]) / 2
            pr[s] = {"rate": [r0["survival_rate"], r1["survival_rate"]],
                     "rate_change": r1["survival_rate"] - r0["survival_rate"],
                     "interval_half_width": half,
                     "rollout_flips_at_least": flips, "cells_whose_probability_moved": int(moved.sum()),
                     "of_them_marked": int((moved & marked).sum()),
                     "cells_outside_interval": int(outside.sum()),
                     "fraction_outside_interval": float(outside.mean()),
                     "largest_probability_change": float(np.max(np.abs(k1 - k0)) / R) if moved.any() else 0.0,
                     "blowups": [r0.get("blowups"), r1.get("blowups")]}
            print(f"{s}: chunk {ref} vs {c}: rate {r0['survival_rate']:.4f} -> {r1['survival_rate']:.4f} "
                  f"(interval half-width {half:.4f}); at least {flips} rollouts flip; {int(moved.sum())} cells move, "
                  f"{int((moved & marked).sum())} of them marked, {int(outside.sum())} outside the interval "
                  f"({100 * outside.mean():.2f} %)", flush=True)
        report["pairs"][f"{ref} vs {c}"] = pr
    (out / "replica_chunks.json").write_text(json.dumps(report, indent=1, default=float))


if __name__ == "__main__":
    main()
