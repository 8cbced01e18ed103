"""Throughput benchmark: closed loop (MJX + controller) vs bare mjx.step of the same model.

Both run the same model, contacts and solver settings in the same process, batch-vmapped
inside a `lax.scan`; the bare step applies a joint PD (a few flops) so that it is a standing
robot, not a free fall. Reports steps/s (= batch × steps / wall time, after compilation),
compile times, the ratio closed-loop / bare, and peak device memory when the backend has it.
The controller options (solver, priority, ...) are an argument and are recorded in the result.
`outputs` (RolloutSpec.outputs, repeatable) times each closed loop beside the same bare step: one
row per (batch, outputs), each with its ratio to that bare step.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from hoap2_mjx.controller.params import ControllerOptions, ControllerParams
from hoap2_mjx.config.run import DEFAULT_RUN_JOINTS
from hoap2_mjx.sim.engine import Engine, provenance
from hoap2_mjx.sim.metrics import FallCriteria
from hoap2_mjx.sim.rollout import RolloutSpec
from hoap2_mjx.plant.scenario import Scenario
from hoap2_mjx.config.schema import plain


def _peak_memory():
    try:
        st = jax.devices()[0].memory_stats() or {}
        return st.get("peak_bytes_in_use")
    except Exception:  # noqa: BLE001  (CPU has no memory stats)
        return None


def time_after_compile(f, *args, repeats: int = 2) -> tuple[float, float]:
    """(compile s, best run s) of a jitted f: the first call minus a run, then the best of
    `repeats` calls (host-side timer; every call is blocked on)."""
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return first - best, best


def bare_step_fn(eng: Engine, steps: int):
    idx, mx = eng.idx, eng.mx
    q0 = jnp.asarray(idx.stand_qpos[idx.joint_qadr], jnp.float32)

    def one(qpos):
        d = mjx.make_data(mx).replace(qpos=qpos)

        def body(d, _):
            ctrl = 100.0 * (q0 - d.qpos[idx.joint_qadr]) - 0.5 * d.qvel[idx.joint_dadr]
            return mjx.step(mx, d.replace(ctrl=ctrl)), None

        d, _ = jax.lax.scan(body, d, None, length=steps)
        return d.qpos[2]

    return jax.jit(jax.vmap(one))


def closed_loop_fn(eng: Engine, steps: int, opts: ControllerOptions = ControllerOptions(),
                   outputs: str = "full"):
    spec = RolloutSpec(horizon=steps, opts=opts, outputs=outputs, joints=eng.idx.joints)
    f = eng.batched(spec)
    return lambda p, sc: f(p, sc, FallCriteria())["survived"]


def run_bench(batch_sizes=(64,), steps=200, repeats=2, log=print,
              opts: ControllerOptions = ControllerOptions(), outputs=("full",),
              joints: str = DEFAULT_RUN_JOINTS) -> dict:
    eng = Engine.get(joints)  # the run default's joint structure unless asked otherwise
    rows = []
    for B in batch_sizes:
        qpos = jnp.tile(jnp.asarray(eng.idx.stand_qpos, jnp.float32), (B, 1))
        bare = bare_step_fn(eng, steps)
        c_bare, t_bare = time_after_compile(bare, qpos, repeats=repeats)
        params = jax.tree.map(lambda x: jnp.full((B,), x, jnp.float32), ControllerParams())
        scen = jax.tree.map(lambda x: jnp.full((B,), x, jnp.float32), Scenario())
        for out in outputs:
            closed = closed_loop_fn(eng, steps, opts, out)
            c_cl, t_cl = time_after_compile(closed, params, scen, repeats=repeats)
            row = {"batch": B, "steps": steps, "outputs": out,
                   "bare_steps_per_s": B * steps / t_bare, "closed_loop_steps_per_s": B * steps / t_cl,
                   "ratio_closed_over_bare": t_bare / t_cl,
                   "compile_bare_s": c_bare, "compile_closed_loop_s": c_cl,
                   "peak_device_bytes": _peak_memory()}
            rows.append(row)
            log(f"batch {B:6d} {out:>8}: closed loop {row['closed_loop_steps_per_s']:12,.0f} steps/s   "
                f"bare {row['bare_steps_per_s']:12,.0f} steps/s   ratio {row['ratio_closed_over_bare']:.2f}   "
                f"compile {row['compile_closed_loop_s']:.1f}/{row['compile_bare_s']:.1f} s")
    return {"rows": rows, "options": plain(opts), "outputs": list(outputs), "joints": joints,
            "nv": int(eng.mj_model.nv), "provenance": provenance()}
