"""Which terms of the cut loss rank schedules by 2.5 s survival? (host side, reads `tune rank`.)

    python scripts/viability_weights.py RANK_DIR [CONFIG]

Reads RANK_DIR/rank_costs.npz (every term per schedule and case, from `hoap2-mjx tune rank`) and
the config's weights and transform, and prints Spearman's ρ(−L, survival) over the schedules for
the config's loss, the loss without its terminal viability terms, each terminal term alone (with
the cut integrals and the fall penalty), and the terminal terms alone. Weights chosen here are
chosen on these rollouts: the halves A / B (even / odd schedules) say whether a choice carries
over. Writes RANK_DIR/viability_weights.json.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from hoap2_mjx.config.tune import load_tune_config
from hoap2_mjx.jobs.tune.rank import _loss, spearman
from hoap2_mjx.sim import metrics


def main():
    rank_dir = Path(sys.argv[1])
    cfg = load_tune_config(sys.argv[2] if len(sys.argv) > 2 else json.loads((rank_dir / "rank.json").read_text())["config"])
    z = np.load(rank_dir / "rank_costs.npz")
    costs = {t: z[f"after_{t}"] for t in metrics.LOSS_TERMS}
    surv = z["survived"].astype(float).mean(axis=1)
    w = dict(cfg.weights)
    none = {t: 0.0 for t in metrics.TERMINAL_TERMS}
    variants = {"config": w, "no_terminal": {**w, **none},
                "terminal_only": {**{t: 0.0 for t in metrics.COST_TERMS}, **{t: w[t] or 1.0 for t in metrics.TERMINAL_TERMS}},
                "fall_only": {**{t: 0.0 for t in metrics.LOSS_TERMS}, "fall": w["fall"] or 100.0}}
    for t in metrics.TERMINAL_TERMS:
        variants[f"+{t} only"] = {**w, **none, t: w[t] or 1.0}
    res = {}
    half = np.arange(len(surv)) % 2
    for name, wv in variants.items():
        L = _loss(costs, wv, cfg.objective.transform)
        ok = np.isfinite(L)
        res[name] = {"rho": spearman(-L[ok], surv[ok]),
                     "rho_A": spearman(-L[ok & (half == 0)], surv[ok & (half == 0)]),
                     "rho_B": spearman(-L[ok & (half == 1)], surv[ok & (half == 1)])}
        print(f"{name:22s} rho {res[name]['rho']:+.3f}  (A {res[name]['rho_A']:+.3f}, B {res[name]['rho_B']:+.3f})")
    (rank_dir / "viability_weights.json").write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
