"""A replica sweep at several chunk sizes: do the rates and cells move by less than their intervals?

    python scripts/replica_chunks.py [SWEEP] --chunks 32 64 --out DIR

Runs SWEEP (default: default_replicas) once per chunk size into DIR/chunk<C> (results.nc, maps,
summary.json), then reports per schedule the survival rate with its Wilson interval at each size,
the cells whose survival probability differs between sizes and whether each is a marked
(knife-edge: interval straddles 0.5) cell, and the binary outcomes that flip. Writes
DIR/replica_chunks.json. Host side.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from hoap2_mjx.jobs import sweep
from hoap2_mjx.outputs import maps
from hoap2_mjx.sim import replicas


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("sweep", nargs="?", default="default_replicas")
    ap.add_argument("--chunks", type=int, nargs="+", default=[32, 64])
    ap.add_argument("--out", default="out/replica_chunks")
    a = ap.parse_args()
    sw0 = sweep.load_sweep(a.sweep)
    out = Path(a.out)
    ds, timing, summ = {}, {}, {}
    for c in a.chunks:
        sw = dataclasses.replace(sw0, chunk_size=c)
        t0 = time.perf_counter()
        path = sweep.run_sweep(sw, out / f"chunk{c}", progress=False)
        timing[c] = time.perf_counter() - t0
        ds[c] = sweep.open_results(path.parent)
        maps.survival_maps(ds[c], out / f"chunk{c}" / "maps", "obstacle_height", "descent", fmt=("png",))
        summ[c] = maps.rate_summary(ds[c])
        print(f"chunk {c}: {timing[c]:.1f} s; " + "; ".join(maps.summary_lines(summ[c])), flush=True)
    ref = a.chunks[0]
    R = sw0.replicas
    report = {"sweep": sw0.name, "replicas": R, "n_cells": sw0.n_cells, "timing_s": timing,
              "summary": {c: summ[c] for c in a.chunks}, "pairs": {}}
    for c in a.chunks[1:]:
        pr = {}
        for s in [str(x) for x in ds[ref]["schedule"].values]:
            d0, d1 = ds[ref].sel(schedule=s), ds[c].sel(schedule=s)
            k0, k1 = d0["survived"].sum("replica").values, d1["survived"].sum("replica").values
            _, lo0, hi0 = replicas.wilson(k0, R)
            marked = replicas.straddles(lo0, hi0)
            moved = k0 != k1
            flips = int(np.sum(d0["survived"].values != d1["survived"].values))
            r0, r1 = summ[ref][s], summ[c][s]
            half = (r0["survival_interval"][1] - r0["survival_interval"][0]) / 2
            pr[s] = {"rate": [r0["survival_rate"], r1["survival_rate"]],
                     "rate_change": r1["survival_rate"] - r0["survival_rate"],
                     "interval_half_width": half,
                     "rollout_flips": flips, "cells_whose_probability_moved": int(moved.sum()),
                     "of_them_marked": int((moved & marked).sum()),
                     "largest_probability_change": float(np.max(np.abs(k1 - k0)) / R) if moved.any() else 0.0,
                     "blowups": [r0.get("blowups"), r1.get("blowups")]}
            print(f"{s}: chunk {ref} vs {c}: rate {r0['survival_rate']:.4f} -> {r1['survival_rate']:.4f} "
                  f"(interval half-width {half:.4f}); {flips} rollouts flip; {int(moved.sum())} cells move, "
                  f"{int((moved & marked).sum())} of them marked", flush=True)
        report["pairs"][f"{ref} vs {c}"] = pr
    (out / "replica_chunks.json").write_text(json.dumps(report, indent=1, default=float))


if __name__ == "__main__":
    main()
