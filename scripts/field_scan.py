"""Does the training loss slope along one tuned field the way survival does? (host side.)

    python scripts/field_scan.py CONFIG FIELD V1 V2 ... [--train N] [--out DIR]

At the config's start schedule with FIELD set to each value: every loss term of the training
loss (mean over the first N training scenarios, the training tau and horizon, its cut), the
loss itself, and binary survival at the validation duration (tau = 0) on the validation split.
A loss that ranks schedules by survival must fall where survival rises along the scan. Prints a
table and writes DIR/field_scan_<FIELD>.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hoap2_mjx.config.tune import load_tune_config
from hoap2_mjx.jobs.tune import specs
from hoap2_mjx.jobs.tune.objective import case_losses_fn, engine, make_context, training_set, validation_set
from hoap2_mjx.jobs.tune.params import init_params
from hoap2_mjx.sim import metrics


def evaluate(cfg, spec, tau, rows, schedules, judge=False):
    """case_losses of each schedule (λ, N) on `rows` (judge: the base config's fall criteria)."""
    ctx = make_context(cfg, spec, tau=tau, judge=judge)
    us = [init_params(s, cfg.params) for s in schedules]
    U = {n: jnp.asarray(np.repeat(np.array([[float(u[n])] for u in us]), len(rows), axis=1), jnp.float32)
         for n in cfg.params.names}
    return jax.device_get(case_losses_fn(spec)(U, rows, ctx))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("field")
    ap.add_argument("values", type=float, nargs="+")
    ap.add_argument("--train", type=int, default=32)
    ap.add_argument("--out", default="out/field_scan")
    a = ap.parse_args()
    cfg = load_tune_config(a.config)
    if a.field not in cfg.params.names:
        raise SystemExit(f"{a.field!r} is not a tuned field of {a.config} ({', '.join(cfg.params.names)})")
    eng = engine(cfg.run.joints)
    base = cfg.run.params.schedule
    scheds = [dataclasses.replace(base, **{a.field: v}) for v in a.values]
    train = training_set(cfg)
    train = train.take(np.arange(min(a.train, len(train))))
    tr = evaluate(cfg, specs.forward_spec(cfg, eng.dt), cfg.tau, train, scheds)
    va = evaluate(cfg, specs.validation_spec(cfg, eng.dt), 0.0, validation_set(cfg), scheds, judge=True)
    w = dict(cfg.weights)
    rows = []
    for i, v in enumerate(a.values):
        terms = {t: float(np.nanmean(tr["costs"][t][i])) for t in metrics.LOSS_TERMS if w[t] or t in metrics.TERMINAL_TERMS}
        rows.append({"value": v, "loss": float(np.nanmean(tr["loss"][i])),
                     "upright_train": float(1 - np.mean(tr["fallen"][i])),
                     "survival_validation": float(np.mean(va["survived"][i])),
                     "terms": terms})
    keys = list(rows[0]["terms"])
    print(f"{a.field:>10s} {'loss':>8s} {'upright':>7s} {'surv.val':>8s} " + " ".join(f"{k:>13s}" for k in keys))
    for r in rows:
        print(f"{r['value']:10.4g} {r['loss']:8.4f} {r['upright_train']:7.3f} {r['survival_validation']:8.3f} "
              + " ".join(f"{r['terms'][k]:13.4g}" for k in keys))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    dev = jax.devices()[0]
    (out / f"field_scan_{a.field}.json").write_text(json.dumps(
        {"config": a.config, "field": a.field, "device": f"{dev.platform}:{dev.device_kind}",
         "train_scenarios": len(train), "weights": w, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
