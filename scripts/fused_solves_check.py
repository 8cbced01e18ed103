"""The physics step's SPD solve on a GPU: the fused kernel (plant.fused_cholesky) against XLA's
cho_factor / cho_solve (cuSOLVER potrf, cuBLAS trsm) on the same batch of n × n systems, for
accuracy against float64 and for time per solve.

Systems: random SPD matrices of condition ~1e2-1e4 (the model's M is ~1e3, its contact Hessian
~1e5), n = the default robot's nv (26). `--reps` solves in one compiled loop (each solve's right
side depends on the previous solution, so nothing is hoisted), best of `--repeats`; prints and
writes ms per solve at each batch, the ratio, and the worst relative error of each against float64.

    python scripts/fused_solves_check.py --batch 8192 --batch 32768 --out out/fused_solves.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hoap2_mjx.plant import fused_cholesky


def systems(B: int, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(B, n, n)) * np.logspace(0, 1, n)[None, None, :]
    A = np.einsum("bij,bkj->bik", X, X) / n + np.eye(n)
    return A, rng.normal(size=(B, n))


def looped(solve, reps: int):
    f = jax.vmap(solve)

    @jax.jit
    def run(A, b):
        return jax.lax.fori_loop(0, reps, lambda _, x: f(A, b + 1e-7 * x), jnp.zeros_like(b))
    return run


def timed(run, A, b, repeats: int) -> float:
    jax.block_until_ready(run(A, b))
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(run(A, b))
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, action="append", default=None)
    ap.add_argument("--n", type=int, default=26)
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("out/fused_solves.json"))
    a = ap.parse_args()
    interpret = jax.default_backend() != "gpu"  # a CPU checks the program through Pallas's interpreter
    kernel = lambda A, b: fused_cholesky.spd_solve(A, b, interpret=interpret)
    rows = []
    for B in a.batch or [8192]:
        A64, b64 = systems(B, a.n)
        A, b = jnp.asarray(A64, jnp.float32), jnp.asarray(b64, jnp.float32)
        x64 = np.linalg.solve(A64, b64[..., None])[..., 0]
        row = {"batch": B, "n": a.n, "device": str(jax.devices()[0])}
        for name, solve in (("fused", kernel), ("xla", fused_cholesky.reference_solve)):
            x = np.asarray(jax.jit(jax.vmap(solve))(A, b))
            row[f"{name}_rel_err"] = float((np.abs(x - x64).max(1) / np.abs(x64).max(1)).max())
            row[f"{name}_ms"] = 1e3 * timed(looped(solve, a.reps), A, b, a.repeats) / a.reps
        row["fused_over_xla"] = row["fused_ms"] / row["xla_ms"]
        print(json.dumps(row), flush=True)
        rows.append(row)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(rows, indent=1))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
