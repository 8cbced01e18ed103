"""The per-tick cuts of the closed loop, each timed against the code before it in one process:
the bare `mjx.step` and every variant compiled first, then timed in turn (`jobs.bench`
`interleaved_best`), so the ratios share the machine's state; and the variants' metrics
compared bitwise.

    python scripts/ab_tick_cuts.py --baseline /path/to/checkout/before/the/cuts [--batch 64]
        [--steps 100] [--repeats 5] [--outputs survival] [--json out.json]

Variants (each undoes the later cuts at its trace time, by swapping a module attribute):
  before       MJX's fwd_acceleration (xfrc_applied Jacobians) and the baseline checkout's
               tasks.prioritized_levels (products with N_0 = I, x_0 = 0)
  +xfrc_cut    plant.physics.fwd_acceleration; the baseline's prioritized_levels
  +first_level today's code: also the first level without the identity products
`--baseline` is any checkout whose hoap2_mjx/controller/tasks.py predates the first-level cut
(git worktree add /tmp/before 4f18446).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path

import jax
import jax.numpy as jnp
from mujoco import mjx

from hoap2_mjx.controller import tasks
from hoap2_mjx.jobs import bench
from hoap2_mjx.plant import physics
from hoap2_mjx.sim import rollout
from hoap2_mjx.sim.engine import Engine, provenance
from hoap2_mjx.sim.metrics import FallCriteria


def _module_at(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=Path, required=True)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--outputs", default="survival", choices=["survival", "full"])
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    old_tasks = _module_at(a.baseline / "hoap2_mjx/controller/tasks.py", "baseline_tasks")
    undo = {"xfrc": (physics, "fwd_acceleration", lambda m, d: mjx.fwd_acceleration(m, d)),
            "first_level": (tasks, "prioritized_levels", old_tasks.prioritized_levels)}
    variants = {"before": ["xfrc", "first_level"], "+xfrc_cut": ["first_level"], "+first_level": []}

    eng = Engine.get("welded")
    spec = rollout.RolloutSpec(horizon=a.steps, outputs=a.outputs, joints="welded")
    B = a.batch
    params, scen = bench.default_batch(B)
    qpos = jnp.tile(jnp.asarray(eng.idx.stand_qpos, jnp.float32), (B, 1))
    calls = {"bare": (bench.bare_step_fn(eng, a.steps), (qpos,))}
    first = {"bare": bench.first_call_s(calls["bare"][0], qpos)}
    for name, undone in variants.items():
        saved = [(mod, attr, getattr(mod, attr)) for mod, attr, _ in (undo[k] for k in undone)]
        for mod, attr, new in (undo[k] for k in undone):
            setattr(mod, attr, new)
        # a fresh jit (Engine.batched caches one per spec): it traces with this variant's swaps
        f = jax.jit(jax.vmap(lambda p, sc: rollout.rollout(eng.mx, eng.idx, eng.tables, p, sc,
                                                           FallCriteria(), spec)[0]))
        first[name] = bench.first_call_s(f, params, scen)  # traced now, with the swaps in place
        for mod, attr, old in saved:
            setattr(mod, attr, old)
        calls[name] = (f, (params, scen))
    best = bench.interleaved_best(calls, a.repeats)
    ref = calls["before"][0](*calls["before"][1])
    rows = []
    for name, (f, args) in calls.items():
        row = {"variant": name, "steps_per_s": B * a.steps / best[name],
               "ratio_to_bare": best["bare"] / best[name], "first_call_s": first[name]}
        if name != "bare":
            out = f(*args)
            row["metrics_bitwise_equal_to_before"] = all(
                bool(jnp.array_equal(ref[k], out[k], equal_nan=True)) for k in ref.keys())
        rows.append(row)
        print(f"{name:14s} {row['steps_per_s']:12,.0f} steps/s   ratio to bare {row['ratio_to_bare']:.3f}"
              + (f"   metrics bitwise equal: {row['metrics_bitwise_equal_to_before']}" if name != "bare" else ""))
    res = {"batch": B, "steps": a.steps, "repeats": a.repeats, "outputs": a.outputs, "rows": rows,
           "provenance": provenance()}
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=1))
        print(f"wrote {a.json}")


if __name__ == "__main__":
    main()
