"""Does this jaxlib still hang on two batched LAPACK calls at once on a CPU? (the reason
`controller.tasks.check_solver_backend` refuses options.solver = "xla" there)

    python scripts/lapack_deadlock.py            # batch 64 and 128 of 26 × 26, one and two chains

Each case runs in its own process under a time limit: a scan of 100 steps of batched
cho_factor / cho_solve, with one chain of calls (as MJX's Newton solve) or two independent ones
(as the controller's level solves with solver "xla"). Seen with jaxlib 0.10.2 on 2 cores: one
chain runs at every batch; two chains run at 64 and hang from 128. When two chains run at
every batch here, the refusal can be lifted for this jaxlib.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

CASE = r"""
import sys, jax, jax.numpy as jnp
from jax.scipy.linalg import cho_factor, cho_solve
B, m, two = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == "2"
T = lambda x: jnp.swapaxes(x, -1, -2)
solve = lambda G, r: cho_solve(cho_factor(G, lower=True), r)
def body(c, _):
    a, b = c
    ya = jax.vmap(solve)(a @ T(a) + jnp.eye(m), a[..., 0])
    yb = jax.vmap(solve)(b @ T(b) + 2 * jnp.eye(m), b[..., 0]) if two else ya
    return (a + 1e-3 * ya[..., None], b + 1e-3 * yb[..., None]), None
f = jax.jit(lambda a, b: jax.lax.scan(body, (a, b), None, length=100)[0])
a, b = (jax.random.normal(jax.random.key(k), (B, m, m)) for k in (0, 1))
jax.block_until_ready(f(a, b))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, action="append", default=None, help="batch sizes (default 64, 128)")
    ap.add_argument("--size", type=int, default=26, help="matrix size m (default 26, the robot's nv)")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds before a case counts as hung")
    a = ap.parse_args()
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    for B in a.batch or [64, 128]:
        for chains in (1, 2):
            try:
                r = subprocess.run([sys.executable, "-c", CASE, str(B), str(a.size), str(chains)], env=env,
                                   timeout=a.timeout, capture_output=True, text=True)
                verdict = "runs" if r.returncode == 0 else f"fails (exit {r.returncode}): {r.stderr.strip()[-200:]}"
            except subprocess.TimeoutExpired:
                verdict = f"HANGS (no result in {a.timeout:g} s)"
            print(f"batch {B:5d}, {a.size} x {a.size}, {chains} chain{'s' if chains > 1 else ''}: {verdict}", flush=True)


if __name__ == "__main__":
    main()
