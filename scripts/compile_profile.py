"""Where the cold compile of a sweep's chunk function goes: tracing + lowering to StableHLO
(JAX) against XLA's compilation, the size of the program at each stage, for each `outputs`
choice, on this machine's default device.

    python scripts/compile_profile.py cpu_map_bodies [--chunk 84] [--json out.json]

The function is the sweep's own (`jobs.sweep.chunk_spec`: the base config's spec, metrics only)
at its chunk size, built from fresh jit objects with the persistent cache off, so every figure
is a cold compile. jaxpr equations count the traced program (scan bodies once); the StableHLO
and optimised-HLO line counts are what XLA receives and what it emits.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import numpy as np

from hoap2_mjx.jobs import sweep
from hoap2_mjx.sim import rollout
from hoap2_mjx.sim.engine import Engine


def profile(sw, eng: Engine, outputs: str, chunk: int) -> dict:
    spec = dataclasses.replace(sweep.chunk_spec(sw, eng), outputs=outputs)
    params, scen = sweep.cell_inputs(sw, np.arange(chunk) % sw.n_cells)

    def one(p, sc, fall):
        return rollout.rollout(eng.mx, eng.idx, eng.tables, p, sc, fall, spec)[0]

    f = jax.jit(jax.vmap(one, in_axes=(0, 0, None)))
    t0 = time.perf_counter()
    jaxpr = jax.make_jaxpr(jax.vmap(one, in_axes=(0, 0, None)))(params, scen, sw.base.fall)
    t1 = time.perf_counter()
    lowered = f.lower(params, scen, sw.base.fall)
    t2 = time.perf_counter()
    compiled = lowered.compile()
    t3 = time.perf_counter()
    return {"outputs": outputs, "chunk": chunk, "device": jax.devices()[0].device_kind,
            "trace_s": round(t1 - t0, 2), "trace_and_lower_s": round(t2 - t1, 2),
            "xla_compile_s": round(t3 - t2, 2),
            "jaxpr_eqns": len(jaxpr.jaxpr.eqns),
            "stablehlo_lines": lowered.as_text().count("\n"),
            "optimized_hlo_lines": compiled.as_text().count("\n")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweep")
    ap.add_argument("--chunk", type=int, default=None, help="batch size (default: the sweep's)")
    ap.add_argument("--outputs", action="append", default=None, help="survival and/or full (repeatable)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    jax.config.update("jax_enable_compilation_cache", False)
    sw = sweep.load_sweep(a.sweep)
    eng = Engine.get(sw.base.joints)
    rows = []
    for outputs in a.outputs or ["survival", "full"]:
        row = profile(sw, eng, outputs, a.chunk or sw.chunk_size)
        rows.append(row)
        print(json.dumps(row), flush=True)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
