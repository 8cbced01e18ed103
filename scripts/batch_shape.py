"""Does a sweep cell's result depend on the compiled batch shape? (the chunk size)

    python scripts/batch_shape.py [SWEEP] --chunks 16 32 64 [--single N] [--pads 8 16] [--out FILE.json]

Runs every cell of SWEEP (default: the README's default sweep) through the sweep's chunk
evaluator at each chunk size (one compile per size), and the first N cells alone through
`Engine.single` (what `hoap2-mjx simulate` runs); reports per metric the largest difference
between sizes and the cells whose survival flips. Host side; prints and writes JSON.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from hoap2_mjx.jobs import sweep
from hoap2_mjx.sim import batch

KEYS = ("survived", "cause", "t_td", "impact_speed", "peak_lC", "final_com_speed", "t_fall")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("sweep", nargs="?", default="default")
    ap.add_argument("--chunks", type=int, nargs="+", default=[16, 32, 64])
    ap.add_argument("--single", type=int, default=0)
    ap.add_argument("--pads", type=int, nargs="*", default=[],
                    help="also the --single cells alone, each in a chunk of this size (padded copies)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    sw = sweep.load_sweep(a.sweep)
    eng = sweep.Engine.get(sw.base.joints)
    res, timing = {}, {}
    for c in a.chunks:
        t0 = time.perf_counter()
        run = sweep.chunk_function(sw, eng)
        m = batch.evaluate(run, lambda ids: sweep.cell_inputs(sw, ids), sw.n_cells, c)
        res[f"chunk{c}"] = {k: np.asarray(m[k]) for k in KEYS}
        timing[f"chunk{c}"] = time.perf_counter() - t0
        print(f"chunk {c}: {timing[f'chunk{c}']:.1f} s, survival {np.mean(m['survived']):.4f}", flush=True)
    if a.single:
        import jax
        f = eng.single(sweep.chunk_spec(sw, eng))
        t0 = time.perf_counter()
        rows = []
        for i in range(a.single):
            p, s = sweep.cell_inputs(sw, np.array([i]))
            p, s = jax.tree.map(lambda x: x[0], (p, s))
            rows.append(jax.tree.map(np.asarray, f(p, s, sw.base.fall)[0]))
        res["single"] = {k: np.array([r[k] for r in rows]) for k in KEYS}
        timing["single"] = time.perf_counter() - t0
    for pad in a.pads:
        run = sweep.chunk_function(sw, eng)
        t0 = time.perf_counter()
        rows = []
        for i in range(a.single):
            m = batch.evaluate(run, lambda ids, i=i: sweep.cell_inputs(sw, np.full(len(ids), i)), 1, pad)
            rows.append({k: m[k][0] for k in KEYS})
        res[f"alone_in_{pad}"] = {k: np.array([r[k] for r in rows]) for k in KEYS}
        timing[f"alone_in_{pad}"] = time.perf_counter() - t0
    import os
    report_flags = os.environ.get("XLA_FLAGS", "")
    print("XLA_FLAGS:", report_flags, flush=True)
    names = list(res)
    ref = res[names[0]]
    report = {"sweep": sw.name, "n_cells": sw.n_cells, "timing_s": timing, "pairs": {},
              "xla_flags": report_flags}
    for n in names[1:]:
        o = res[n]
        k_n = len(o["survived"])
        pair = {}
        for k in KEYS:
            x, y = ref[k][:k_n].astype(float), o[k].astype(float)
            both = np.isfinite(x) & np.isfinite(y)
            pair[k] = {"max_abs_diff": float(np.max(np.abs(x[both] - y[both]))) if both.any() else 0.0,
                       "cells_differ": int(np.sum((x != y) & ~(np.isnan(x) & np.isnan(y))))}
        pair["survival_flips"] = np.flatnonzero(ref["survived"][:k_n] != o["survived"]).tolist()
        pair["rate"] = [float(np.mean(ref["survived"][:k_n])), float(np.mean(o["survived"]))]
        report["pairs"][f"{names[0]} vs {n}"] = pair
        print(f"{names[0]} vs {n}: flips {pair['survival_flips']}; " + ", ".join(
            f"{k} {pair[k]['max_abs_diff']:.3g} ({pair[k]['cells_differ']} cells)" for k in KEYS), flush=True)
    if a.out:
        with open(a.out, "w") as fh:
            json.dump(report, fh, indent=1)


if __name__ == "__main__":
    main()
