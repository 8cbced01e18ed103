"""A sweep cell against `simulate` of the same config: the settle test of the issue's cell.

    python scripts/cell_vs_simulate.py [--chunks 4 16]

The cell (0.02 m, descent 0.1 s, D_ω 40, a 20 ms damper window, 1.3 s) in a sweep chunk of
each size, and alone through `simulate.run` (the unbatched full rollout). Prints the survival,
cause and end CoM speed of each. Host side.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from hoap2_mjx.jobs import simulate, sweep
from hoap2_mjx.sim import batch

SWEEP = {"name": "cell", "base": "paper_obstacle", "chunk_size": 4, "duration": 1.3,
         "axes": {"scenario.obstacle_height": [0.02], "controller.step.descent": [0.09, 0.1, 0.11, 0.12]},
         "schedules": {"s": {"preset": "paper_obstacle", "D_omega": 40.0, "damper_duration": 0.02}}}
KEYS = ("survived", "cause", "t_td", "impact_speed", "final_com_speed", "peak_lC")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--chunks", type=int, nargs="+", default=[4, 16])
    a = ap.parse_args()
    sw = sweep.parse_sweep(SWEEP, "cell.toml")
    eng = sweep.Engine.get(sw.base.joints)
    rows = {}
    for c in a.chunks:
        run = sweep.chunk_function(sw, eng)
        m = batch.evaluate(run, lambda ids: sweep.cell_inputs(sw, ids), sw.n_cells, c)
        rows[f"chunk {c}"] = m
    sims = []
    for i, d in enumerate(sw.axes[1].values):
        cfg = dataclasses.replace(sw.base, params=dataclasses.replace(
            sw.base.params, schedule=sw.schedules[0][1], step=dataclasses.replace(sw.base.params.step, descent=d)))
        met, _ = simulate.run(cfg, eng)
        sims.append(met)
    rows["simulate"] = {k: np.array([float(s[k]) for s in sims]) for k in KEYS}
    for name, m in rows.items():
        print(name, " | ".join(f"{k} " + " ".join(f"{float(v):.6g}" for v in np.asarray(m[k])) for k in KEYS), flush=True)


if __name__ == "__main__":
    main()
