"""Throughput benchmark: closed loop (MJX + controller) vs bare mjx.step of the same model.

Both run the same model, contacts and solver settings in the same process, batch-vmapped
inside a `lax.scan`; the bare step applies a joint PD (a few flops) so that it is a standing
robot, not a free fall. Reports steps/s (= batch × steps / wall time, after compilation; the
bare and closed-loop calls timed in turn, best of `repeats` rounds each), compile times, the
ratio closed-loop / bare, and peak device memory when the backend has it.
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

from hoap2_mjx.controller import tasks
from hoap2_mjx.controller.params import ControllerOptions, ControllerParams
from hoap2_mjx.config.run import DEFAULT_RUN_JOINTS
from hoap2_mjx.plant import physics
from hoap2_mjx.plant.physics import SOLVER_ITERATIONS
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


def default_batch(batch: int) -> tuple[ControllerParams, Scenario]:
    """The default controller parameters and scenario, each leaf repeated `batch` times (float32):
    the inputs of a batched rollout whose every row is the paper's obstacle step."""
    rows = lambda tree: jax.tree.map(lambda x: jnp.full((batch,), x, jnp.float32), tree)
    return rows(ControllerParams()), rows(Scenario())


def stand_batch(eng: Engine, batch: int) -> jax.Array:
    """(batch, nq) float32: the stand keyframe's qpos, the bare step's start state in every row."""
    return jnp.tile(jnp.asarray(eng.idx.stand_qpos, jnp.float32), (batch, 1))


def bare_step(mx: mjx.Model, d: mjx.Data, solve_loop: str = "while", fused_solves: bool = False) -> mjx.Data:
    """mjx.step (solve_loop "while", MJX's own) or the same stages with the constraint solve's
    iterations in the closed loop's scan ("scan": physics.solve). fused_solves: the closed loop's
    physics with its SPD solves fused (physics module docstring), in either loop: the step the
    closed loop runs, without the controller."""
    if solve_loop == "while" and not fused_solves:
        return mjx.step(mx, d)
    d = mjx.fwd_velocity(mx, physics.fwd_position(mx, d, fused_solves))
    d = physics.fwd_acceleration(mx, mjx.fwd_actuation(mx, d), fused_solves) if fused_solves else \
        mjx.fwd_acceleration(mx, mjx.fwd_actuation(mx, d))
    return mjx.euler(mx, physics.solve(mx, d, solve_loop, fused_solves))


def bare_step_fn(eng: Engine, steps: int, iterations: int = SOLVER_ITERATIONS, solve_loop: str = "while",
                 cholesky_kernel: str = "xla"):
    """Bare step under a joint PD hold, `iterations` Newton iterations (the closed loop's), the
    solve's iterations in `solve_loop` (physics.SOLVE_LOOPS; "while" is mjx.step itself), its SPD
    solves as `cholesky_kernel` chooses (options.cholesky_kernel; "xla": MJX's own step)."""
    idx, mx = eng.idx, eng.mx
    fused_solves = physics.fused_solves_on(mx, cholesky_kernel)
    mx = mx.replace(opt=mx.opt.replace(iterations=iterations))
    q0 = jnp.asarray(idx.stand_qpos[idx.joint_qadr], jnp.float32)

    def one(qpos):
        d = mjx.make_data(mx).replace(qpos=qpos)

        def body(d, _):
            ctrl = 100.0 * (q0 - d.qpos[idx.joint_qadr]) - 0.5 * d.qvel[idx.joint_dadr]
            return bare_step(mx, d.replace(ctrl=ctrl), solve_loop, fused_solves), None

        d, _ = jax.lax.scan(body, d, None, length=steps)
        return d.qpos[2]

    return jax.jit(jax.vmap(one))


def closed_loop_fn(eng: Engine, steps: int, opts: ControllerOptions = ControllerOptions(),
                   outputs: str = "full", iterations: int = SOLVER_ITERATIONS, solve_loop: str = "while"):
    spec = RolloutSpec(horizon=steps, opts=opts, outputs=outputs, joints=eng.idx.joints, iterations=iterations,
                       solve_loop=solve_loop)
    f = eng.batched(spec)
    return lambda p, sc: f(p, sc, FallCriteria())["survived"]


def first_call_s(f, *args) -> float:
    """Wall time of the first (compiling) call of a jitted f, blocked on."""
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    return time.perf_counter() - t0


def interleaved_best(calls: dict, repeats: int) -> dict:
    """Best wall time of each compiled call over `repeats` rounds, the calls taken in turn in
    every round (bare, closed, bare, closed, ...): a machine whose speed drifts (a shared CPU,
    a GPU's clocks) slows every candidate of a round alike, so their ratio holds."""
    best = dict.fromkeys(calls, np.inf)
    for _ in range(repeats):
        for name, (f, args) in calls.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(*args))
            best[name] = min(best[name], time.perf_counter() - t0)
    return best


def time_after_compile(f, *args, repeats: int = 2) -> tuple[float, float]:
    """(compile s, best run s) of a jitted f: the first call minus the best of `repeats` calls."""
    first = first_call_s(f, *args)
    best = interleaved_best({"f": (f, args)}, repeats)["f"]
    return first - best, best


def run_bench(batch_sizes=(64,), steps=200, repeats=3, log=print,
              opts: ControllerOptions = ControllerOptions(), outputs=("full",),
              joints: str = DEFAULT_RUN_JOINTS, iterations: int = SOLVER_ITERATIONS,
              solve_loop: str = "while", bare_loop: str = "while", bare_cholesky_kernel: str = "xla") -> dict:
    """One row per (batch, outputs). Every call is compiled first; then the bare step and the
    closed loops are timed in turn, `repeats` rounds, best of each (`interleaved_best`). Both
    run `iterations` Newton iterations of the constraint solve (default: the rollouts'); the
    closed loop's solve in `solve_loop`, the bare step's in `bare_loop` (physics.SOLVE_LOOPS;
    the defaults: a forward rollout's while loop, as sweeps run it, against mjx.step itself); the
    bare step's SPD solves as `bare_cholesky_kernel` chooses ("xla": mjx.step's; "auto" / "fused":
    the closed loop's physics without the controller)."""
    tasks.check_solver_backend(opts.solver)  # before the bare step's compile, not after it
    eng = Engine.get(joints)  # the run default's joint structure unless asked otherwise
    rows = []
    for B in batch_sizes:
        qpos = stand_batch(eng, B)
        params, scen = default_batch(B)
        calls = {"bare": (bare_step_fn(eng, steps, iterations, bare_loop, bare_cholesky_kernel), (qpos,))}
        calls |= {out: (closed_loop_fn(eng, steps, opts, out, iterations, solve_loop), (params, scen))
                  for out in outputs}
        first = {name: first_call_s(f, *args) for name, (f, args) in calls.items()}
        best = interleaved_best(calls, repeats)
        compile_s = {name: first[name] - best[name] for name in calls}
        for out in outputs:
            row = {"batch": B, "steps": steps, "outputs": out, "repeats": repeats, "iterations": iterations,
                   "solve_loop": solve_loop, "bare_loop": bare_loop, "bare_cholesky_kernel": bare_cholesky_kernel,
                   "bare_steps_per_s": B * steps / best["bare"],
                   "closed_loop_steps_per_s": B * steps / best[out],
                   "ratio_closed_over_bare": best["bare"] / best[out],
                   "compile_bare_s": compile_s["bare"], "compile_closed_loop_s": compile_s[out],
                   "peak_device_bytes": _peak_memory()}
            rows.append(row)
            log(f"batch {B:6d} {out:>8}: closed loop {row['closed_loop_steps_per_s']:12,.0f} steps/s   "
                f"bare {row['bare_steps_per_s']:12,.0f} steps/s   ratio {row['ratio_closed_over_bare']:.2f}   "
                f"compile {row['compile_closed_loop_s']:.1f}/{row['compile_bare_s']:.1f} s")
    return {"rows": rows, "options": plain(opts), "outputs": list(outputs), "joints": joints,
            "iterations": iterations, "solve_loop": solve_loop, "bare_loop": bare_loop,
            "bare_cholesky_kernel": bare_cholesky_kernel, "repeats": repeats, "nv": int(eng.mj_model.nv), "provenance": provenance()}
