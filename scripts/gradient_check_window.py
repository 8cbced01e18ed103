"""jax.grad against central differences (h = 0.1, 0.03) for a tune config (argument; default
tune_future_window_cpu) at a schedule
no run tuned on (u ~ U(-1.5, 1.5), NumPy seed 7), the first 4 training scenarios (fewer if the set is smaller), one random unit
direction (seed 11). Writes /tmp/gradcheck.json (kept as
docs/figures/race_future_window_cpu/gradient_check.json). Host side, ~5 min on 2 CPU cores."""
import json, sys, numpy as np
from hoap2_mjx.config.tune import as_config
from hoap2_mjx.jobs.tune.checks import gradient_check
from hoap2_mjx.jobs.tune.objective import make_context, training_set
from hoap2_mjx.jobs.tune.params import apply
cfg = as_config(sys.argv[1] if len(sys.argv) > 1 else "tune_future_window_cpu")
names = list(cfg.params.names)
u = dict(zip(names, np.random.default_rng(7).uniform(-1.5, 1.5, len(names)).astype(np.float32).tolist()))
print("u", u)
import jax.numpy as jnp
sch = apply({n: jnp.float32(v) for n, v in u.items()}, cfg.run.params.schedule, cfg.params)
print("schedule", {n: float(getattr(sch, n)) for n in names})
ctx = make_context(cfg)
full = training_set(cfg)
batch = full.take(np.arange(min(4, len(full))))
out = {}
for h in (0.1, 0.03):
    r = gradient_check(cfg, [u], batch, h=h, directions="random", seed=11, ctx=ctx)[0]
    out[h] = r
    print("h", h, {k: r[k] for k in ("ad", "fd", "rel_err", "err_over_grad_norm") if k in r})
json.dump({str(k): {kk: (vv if isinstance(vv, (int, float, str)) else str(vv)) for kk, vv in v.items()} for k, v in out.items()}, open(sys.argv[2] if len(sys.argv) > 2 else "/tmp/gradcheck.json", "w"), indent=1)
