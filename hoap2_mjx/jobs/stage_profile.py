"""Per-stage cost of one closed-loop tick, by ablation (host-side benchmark, impure: timers).

Each stage is jitted alone over the same batch of perturbed standing states and timed after
compilation (best of `repeats`); the stages are cumulative prefixes of the tick, so the
difference between consecutive rows is what a stage adds:

  physics_step    bare mjx.step (the floor)
  kinematics      fwd_position + fwd_velocity (what the controller reuses)
  + centroidal    dynamics.centroidal (I_C, H_C, J_ω, l_C, İ_C, c_m)
  + feet_mixed    mixed.feet + mixed.mixed (sole Jacobians, T, M_M = TᵀMT)
  control_<mode>  wbc.control as a whole, for each momentum reference / priority / solver option
  tick_<mode>     the full rollout step: kinematics → control → actuation → solve → Euler

Stage times are per call of `batch` ticks; steps/s = batch / time.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from hoap2_mjx.config.run import DEFAULT_RUN_JOINTS
from hoap2_mjx.plant import dynamics, mixed, physics
from hoap2_mjx.controller.params import ControllerOptions, ControllerParams
from hoap2_mjx.controller import wbc
from hoap2_mjx.jobs.bench import time_after_compile
from hoap2_mjx.sim.engine import Engine, provenance


def run_profile(batch: int = 8192, repeats: int = 5, variants=None, log=print) -> dict:
    eng = Engine.get(DEFAULT_RUN_JOINTS)  # the run default's joint structure, as bench and trace
    mx, idx, tables = eng.mx, eng.idx, eng.tables
    rng = np.random.default_rng(0)
    qpos = np.tile(idx.stand_qpos, (batch, 1)).astype(np.float32)
    qpos[:, 7:] += rng.normal(0, 0.02, (batch, len(idx.joint_qadr))).astype(np.float32)
    qvel = rng.normal(0, 0.2, (batch, mx.nv)).astype(np.float32)
    qpos, qvel = jnp.asarray(qpos), jnp.asarray(qvel)
    prm = ControllerParams()
    d_nom = mjx.forward(mx, mjx.make_data(mx).replace(qpos=jnp.asarray(idx.stand_qpos, jnp.float32)))
    plan = wbc.make_plan(mx, d_nom, idx, prm, tables)
    template = mjx.make_data(mx)
    t_now, touched, t_td = jnp.float32(0.77), jnp.float32(1.0), jnp.float32(0.765)  # in the window

    def kin(q, v):
        d = template.replace(qpos=q, qvel=v, time=t_now)
        return mjx.fwd_velocity(mx, mjx.fwd_position(mx, d))

    def leaves(x):
        return sum(jnp.sum(a) for a in jax.tree.leaves(x) if jnp.issubdtype(a.dtype, jnp.floating))

    stages = {
        "physics_step": lambda q, v: mjx.step(mx, template.replace(qpos=q, qvel=v)).qpos[2],
        "kinematics": lambda q, v: leaves(kin(q, v).cdof),
        "+ centroidal": lambda q, v: leaves(dynamics.centroidal(mx, kin(q, v), idx, tables)),
        "+ feet_mixed": lambda q, v: leaves(_feet_mixed(mx, kin(q, v), idx, tables)),
    }
    variants = variants or {
        "crb_hierarchical": ControllerOptions(),
        "whole_body_hierarchical": ControllerOptions(momentum_reference="whole_body"),
        "whole_body_stacked": ControllerOptions(momentum_reference="whole_body", priority="stacked"),
    }
    for name, opts in variants.items():
        stages[f"control_{name}"] = (lambda o: lambda q, v: wbc.control(
            mx, kin(q, v), idx, tables, prm, plan, touched, t_td, o).tau[0])(opts)
        stages[f"tick_{name}"] = (lambda o: lambda q, v: _tick(mx, kin(q, v), idx, tables, prm, plan,
                                                               touched, t_td, o))(opts)
    rows = []
    for name, f in stages.items():
        compile_s, t = time_after_compile(jax.jit(jax.vmap(f)), qpos, qvel, repeats=repeats)
        rows.append({"stage": name, "batch": batch, "time_s": t, "steps_per_s": batch / t, "compile_s": compile_s})
        log(f"{name:28s} {t * 1e3:9.3f} ms  {batch / t:14,.0f} ticks/s  (compile {compile_s:.1f} s)")
    return {"rows": rows, "provenance": provenance()}


def _feet_mixed(mx, d, idx, tables):
    c = dynamics.centroidal(mx, d, idx, tables)
    f = mixed.feet(mx, d, idx, tables)
    return mixed.mixed(mx, d, idx, c, f)


def _tick(mx, d, idx, tables, prm, plan, touched, t_td, opts):
    cmd = wbc.control(mx, d, idx, tables, prm, plan, touched, t_td, opts)
    d1 = physics.fwd_acceleration(mx, mjx.fwd_actuation(mx, d.replace(ctrl=cmd.tau)))  # as the rollout
    return mjx.euler(mx, physics.solve(mx, d1)).qpos[2]


if __name__ == "__main__":  # python -m hoap2_mjx.jobs.stage_profile [batch]  (or: hoap2-mjx profile)
    import sys

    from hoap2_mjx.outputs.json_io import write_json

    out = run_profile(int(sys.argv[1]) if len(sys.argv) > 1 else 8192)
    write_json(sys.argv[2] if len(sys.argv) > 2 else "stage_profile.json", out)
