"""Separate the train/held-out survival gap of the GPU tuning run: gate temperature vs scenarios.

CPU, the first N training and held-out scenarios of configs/tune_gpu.toml, the paper start (step 0)
and the selected tuned iterate of docs/figures/tune_gpu/history.json, survival at the training
tau and at tau = 0:  python scripts/tune_tau_gap.py 32
"""
import json, sys, numpy as np, jax, jax.numpy as jnp
from hoap2_mjx.jobs import tune as T
from hoap2_mjx.jobs.tune import specs
from hoap2_mjx.jobs.tune.objective import engine, heldout_set, make_context, population_fn, training_set
cfg = T.load_tune_config('configs/tune_gpu.toml')
N = int(sys.argv[1])
h = json.load(open('docs/figures/tune_gpu/history.json'))
u_sel = h['selected']['u']; u0 = h['history'][0]['u']
U = {n: jnp.asarray([u0[n], u_sel[n]], jnp.float32) for n in cfg.params.names}
spec = specs.forward_spec(cfg, engine().dt)
f = population_fn(spec)
sets = {'train': training_set(cfg).take(np.arange(N)), 'heldout': heldout_set(cfg).take(np.arange(N))}
res = {}
for name, b in sets.items():
    for tau in (cfg.tau, 0.0):
        ctx = make_context(cfg, spec, tau=tau)
        loss, aux = f(U, b, ctx)
        res[f'{name} tau={tau}'] = np.asarray(aux['survival']).tolist()
        print(name, 'tau', tau, 'survival [base, tuned] =', res[f'{name} tau={tau}'], flush=True)
json.dump(res, open('docs/figures/tune_gpu/tau_gap_cpu.json', 'w'))
