"""Closed-loop throughput of controller variants at one batch size (GPU profiling helper).

Run as: HOAP2_SOLVER=unrolled python3 scripts/gpu_profile.py 8192 hierarchical
"""
import os
import sys
import time

import jax
import jax.numpy as jnp

from hoap2_mjx import metrics as Mt
from hoap2_mjx import rollout as R
from hoap2_mjx import scenario as S
from hoap2_mjx.controller import params as P
from hoap2_mjx.engine import Engine

B, prio = int(sys.argv[1]), sys.argv[2]
eng = Engine.get()
spec = R.RolloutSpec(horizon=200, opts=P.ControllerOptions(priority=prio))
f = eng.batched(spec)
p = jax.tree.map(lambda x: jnp.full((B,), x, jnp.float32), P.ControllerParams())
sc = jax.tree.map(lambda x: jnp.full((B,), x, jnp.float32), S.Scenario())
t0 = time.perf_counter()
jax.block_until_ready(f(p, sc, Mt.FallCriteria()))
c = time.perf_counter() - t0
best = 1e9
for _ in range(2):
    t0 = time.perf_counter()
    jax.block_until_ready(f(p, sc, Mt.FallCriteria()))
    best = min(best, time.perf_counter() - t0)
print(f"B={B} priority={prio} solver={os.environ.get('HOAP2_SOLVER', 'unrolled')} "
      f"xla_flags={os.environ.get('XLA_FLAGS', '')!r}: {B * 200 / best:,.0f} steps/s (compile+1st {c:.1f} s)")
