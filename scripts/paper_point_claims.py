"""The paper's three claims at the paper's point for any run config (a tuned schedule, say):
the obstacle step with the config's schedule survives, the same without the damper
(damper_gain = 0) falls, and the config's schedule on the flat floor survives.

    python scripts/paper_point_claims.py docs/figures/race_future_rise_cpu/tuned_cma.toml [--json F]
"""
from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from hoap2_mjx.config import load_config
from hoap2_mjx.jobs.simulate import undamped
from hoap2_mjx.sim.engine import Engine, to_numpy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    cfg = load_config(a.config)
    flat = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, obstacle_height=0.0))
    runs = {"obstacle": cfg, "obstacle, no damper": undamped(cfg), "flat floor": flat}
    want = {"obstacle": True, "obstacle, no damper": False, "flat floor": True}
    eng = Engine.get(cfg.joints)
    f = eng.single(cfg.spec(eng.dt))
    out = {}
    for name, c in runs.items():
        met = to_numpy(f(c.params, c.scenario, c.fall)[0])
        out[name] = {"survived": bool(met["survived"]), "t_fall": float(met["t_fall"]),
                     "cause": int(met["cause"]), "claim": want[name],
                     "holds": bool(met["survived"]) == want[name]}
        print(f"{name:22s} survived {out[name]['survived']!s:5s} (claim: {want[name]}) t_fall {out[name]['t_fall']:.3f}"
              f" -> {'holds' if out[name]['holds'] else 'FAILS'}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"config": a.config, "runs": out, "all_hold": all(v["holds"] for v in out.values())}, fh, indent=1)
    print("all three hold" if all(v["holds"] for v in out.values()) else "NOT all hold")


if __name__ == "__main__":
    main()
