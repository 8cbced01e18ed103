"""How many training cases' first-order gradients are non-finite (masked) at a tune config's
start, with the fallen state fed into the discarded steps (`safe_after_fall = False`, the
held-state behaviour) and with a safe state instead (the default, the double-where pattern).

    python scripts/masked_cases.py tune_race_cpu --n 32 [--json out.json]

Both use the config's training spec (remat, untaped prefix, windows) and its start schedule;
they differ only in that flag, so the count difference is what the safe state fixes. A case
that diverges while alive (NaN in the step that is kept) stays masked either way.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import numpy as np

from hoap2_mjx.jobs import tune as T
from hoap2_mjx.jobs.tune.objective import make_context, value_and_grad_fn
from hoap2_mjx.jobs.tune.params import init_params
from hoap2_mjx.sim import cases


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--n", type=int, default=32, help="training cases (drawn like the config's)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    cfg = T.load_tune_config(a.config)
    batch = cases.sample(cfg.scenarios, a.n, cfg.train.seed)
    ctx = make_context(cfg)
    u = init_params(cfg.run.params.schedule, cfg.params)
    out = {"config": a.config, "n": a.n, "device": jax.devices()[0].device_kind}
    for name, safe in (("held_state", False), ("safe_state", True)):
        c = dataclasses.replace(ctx, spec=dataclasses.replace(ctx.spec, safe_after_fall=safe))
        t0 = time.perf_counter()
        (loss, aux), _ = jax.block_until_ready(value_and_grad_fn(c.spec)(u, batch, c))
        ok = np.asarray(aux["case_ok"], bool)
        nonfinite = ~np.isfinite(np.asarray(aux["per_scenario"]))  # cases whose loss itself is not finite
        out[name] = {"masked": int((~ok).sum()), "masked_cases": np.flatnonzero(~ok).tolist(),
                     "diverged": int(aux["diverged"]), "upright": float(aux["upright"]),
                     "loss": float(loss), "wall_s": round(time.perf_counter() - t0, 1),
                     "nonfinite_loss": int(nonfinite.sum())}
        print(f"{name}: masked {out[name]['masked']}/{a.n} {out[name]['masked_cases']}, diverged "
              f"{out[name]['diverged']}, upright {out[name]['upright']:.3f}, loss {float(loss):.4f} "
              f"({out[name]['wall_s']} s incl. compile)", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
