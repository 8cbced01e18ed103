"""Where the end-of-run summary's compile goes, part by part, on this machine's default device:
each part of `rollout.summarize` (survival outputs) jitted alone over a batch of final states,
persistent cache off, one fresh compile per row.

    python scripts/summary_compile_parts.py [--batch 32768] [--json out.json]

Rows (the plan a constant, the final carry a stand state with noise):
  kinematic pass  mjx kinematics + com_pos + com_vel at (qpos, qvel): the pass an end-of-run
                  summary of the final state would need of its own (the rollout's read step
                  takes it from the step's own stages instead, rollout._simulate)
  + centroidal    ... + dynamics.centroidal's CoM and CoM velocity
  + sole sites    ... + the sole sites' frames and the DCM's hull margin
  summarize       rollout.summarize (survival outputs) of a final carry with its EndState
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
from mujoco import mjx

from hoap2_mjx.controller import wbc
from hoap2_mjx.controller.params import ControllerParams
from hoap2_mjx.jobs import bench
from hoap2_mjx.plant import dynamics
from hoap2_mjx.sim import metrics, rollout, support, touchdown
from hoap2_mjx.sim.engine import Engine, provenance


def cold(f, *args) -> dict:
    jax.clear_caches()
    t0 = time.perf_counter()
    lowered = jax.jit(f).lower(*args)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    return {"trace_lower_s": round(t1 - t0, 2), "xla_compile_s": round(time.perf_counter() - t1, 2),
            "optimized_hlo_lines": compiled.as_text().count("\n")}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    jax.config.update("jax_enable_compilation_cache", False)
    eng = Engine.get("welded")
    mx, idx, tables = eng.mx, eng.idx, eng.tables
    params, scenario = bench.default_batch(a.batch)
    d_nom = rollout.nominal_state(mx, idx)
    plan = jax.jit(lambda: wbc.make_plan(mx, d_nom, idx, ControllerParams(), tables))()
    key = jax.random.PRNGKey(0)
    q = bench.stand_batch(eng, a.batch) + 1e-3 * jax.random.normal(key, (a.batch, mx.nq))
    v = 1e-2 * jax.random.normal(key, (a.batch, mx.nv))

    def state(q, v):
        d = mjx.make_data(mx).replace(qpos=q, qvel=v)
        return mjx.com_vel(mx, mjx.com_pos(mx, mjx.kinematics(mx, d)))

    def kin(q, v):
        d = state(q, v)
        return d.xipos, d.site_xpos, d.cvel

    def cent(q, v):
        d = state(q, v)
        c = dynamics.centroidal(mx, d, idx, tables)
        return c.com, c.com_vel

    def sites(q, v):
        d = state(q, v)
        c = dynamics.centroidal(mx, d, idx, tables)
        pts = support.support_points(d.site_xpos[idx.sole_site], d.site_xmat[idx.sole_site],
                                     idx.sole_half_extent, jnp.ones(2, bool))
        return support.hull_margin((c.com + plan.dcm.T_X * c.com_vel)[:2], pts), jnp.linalg.norm(c.com_vel)

    def end(q, v):
        c = dynamics.centroidal(mx, state(q, v), idx, tables)
        return rollout.EndState(com=c.com, com_vel=c.com_vel, sole_pos=c.com[None].repeat(2, 0),
                                sole_R=jnp.tile(jnp.eye(3, dtype=q.dtype), (2, 1, 1)))

    e = jax.jit(jax.vmap(end))(q, v)  # an EndState, computed outside the rows
    carry = lambda q, v, e: rollout.Carry(qpos=q, qvel=v, qacc_warmstart=v, time=jnp.zeros((), q.dtype),
                                       n=jnp.zeros((), jnp.int32), end=e,
                                       det=touchdown.init_detector(q.dtype), acc=metrics.init_acc(q.dtype),
                                       full=None, diag=None, margin=None, cost=None)

    def whole(q, v, e, p, s):
        return dict(rollout.summarize(mx, idx, carry(q, v, e), metrics.FallCriteria(), plan, p, s, "survival"))

    rows = []
    for name, f, args in (("kinematic pass", kin, (q, v)), ("+ centroidal", cent, (q, v)),
                          ("+ sole sites", sites, (q, v)), ("summarize", whole, (q, v, e, params, scenario))):
        r = {"part": name, **cold(jax.vmap(f), *args)}
        rows.append(r)
        print(f"{name:14s} trace+lower {r['trace_lower_s']:5.1f} s  XLA {r['xla_compile_s']:5.1f} s  "
              f"HLO {r['optimized_hlo_lines']:,} lines", flush=True)
        if a.json:
            with open(a.json, "w") as fh:
                json.dump({"batch": a.batch, "device": jax.devices()[0].device_kind, "rows": rows,
                           "provenance": provenance()}, fh, indent=1, default=str)


if __name__ == "__main__":
    main()
