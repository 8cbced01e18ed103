"""DESIGN §6.11: the paper's scenario with 1 vs 10 Newton iterations (t_td, peak force, |l_C|,
survival). Prints a Markdown table. CPU is fine: `python scripts/solver_iterations.py`."""
import dataclasses

import jax
import numpy as np

from hoap2_mjx import config
from hoap2_mjx.plant import dynamics, model
from hoap2_mjx.sim import rollout as R

rows = []
for iters in (1, 10):
    m = model.load()
    m.opt.iterations = iters
    idx, mx, tb = model.index(m), model.put(m), dynamics.body_tables(m)
    for name in ("paper_flat", "paper_obstacle_nodamping", "paper_obstacle"):
        cfg = config.load_config(name)
        spec = dataclasses.replace(cfg.spec(float(m.opt.timestep)), record_every=0)
        met = jax.tree.map(np.asarray, jax.jit(lambda p, s: R.rollout(mx, idx, tb, p, s, cfg.fall, spec)[0])(
            cfg.params, cfg.scenario))
        rows.append((iters, name, float(met["t_td"]), float(met["impact_speed"]), float(met["peak_impact_force"]),
                     float(met["peak_lC"]), bool(met["survived"]), int(met["cause"])))
print("| iterations | config | t_td (s) | impact speed (m/s) | peak swing-sole force, first 10 ms (N) | peak abs(l_C) after td | survived | cause |")
print("|---|---|---|---|---|---|---|---|")
for r in rows:
    print(f"| {r[0]} | {r[1]} | {r[2]:.3f} | {r[3]:.3f} | {r[4]:.0f} | {r[5]:.3f} | {r[6]} | {r[7]} |")
