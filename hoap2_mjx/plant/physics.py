"""MJX forward stages in the forms the closed loop runs them: `fwd_acceleration` without the
zero Cartesian forces, `solve`, the constraint solve with a loop that reverse mode can
differentiate, and `inertial_frames`, the part of `mjx.kinematics` a body model changes.

`fwd_acceleration`: MJX's stage of the same name adds the Cartesian forces `d.xfrc_applied` to
`qfrc_applied` through one point Jacobian per body (`mjx.xfrc_accumulate`: nbody Jacobians, a
vmap of `mjx.apply_ft`) on every step, whether or not any is applied. The rollout applies none
(its `mjx.Data` is rebuilt from the zero template of `mjx.make_data` each step and nothing
writes `xfrc_applied`), so it calls this stage instead:

    qfrc_smooth = qfrc_passive − qfrc_bias + qfrc_actuator + qfrc_applied
    qacc_smooth = M⁻¹ qfrc_smooth          (the factor of `mjx.factor_m`)

the same sum in the same order without the zero term: the same values as `mjx.fwd_acceleration`
where xfrc_applied = 0 (tests/test_dynamics.py). On a 2-core CPU (batch 64) the skipped
Jacobians were 16 % of a closed-loop tick's busy time, and the closed loop runs 1.04–1.08×
faster without them (docs/performance.md).

`inertial_frames`: a body model (plant.bodies) and the torso scale change the inertials only
(body_ipos, body_iquat, masses, inertias; not body_pos, body_quat or the joints), so the body
frames, joint axes and sites of `mjx.kinematics` are the same on every body model of one joint
structure, and only the inertial frames xipos, ximat follow the model:

    xipos_b = xpos_b + R(xquat_b) body_ipos_b,   ximat_b = R(xquat_b ⊗ body_iquat_b)

(MJX's own `local_to_global`, the line of `mjx.kinematics` that computes them). The rollout
traces the tree walk of `mjx.kinematics` once for the stand state and rebases its inertial
frames on each model (sim.rollout.nominal_state, plant.scenario.inertial_state).

`solve`: MJX's `mjx.solve` (Newton or CG on the convex constraint cost of MuJoCo, Todorov 2014)

    qacc* = argmin_a  ½ (a − qacc_smooth)ᵀ M (a − qacc_smooth) + s(J a − aref)

from the warm start, with the same line search, the same updates and the same stopping rule
(at most `opt.iterations` iterations; stop when the rescaled cost improvement or gradient falls
under `opt.tolerance`), but for `opt.iterations > 1` the iterations run in MJX's own scan-based
loop (`_while_loop_scan`: a fixed-length `lax.scan` whose finished iterations are no-ops under
`lax.cond`) instead of `lax.while_loop`, which reverse mode cannot differentiate
(google-deepmind/mujoco#2259). Forward values are those of `mjx.solve` (tests/test_dynamics.py);
reverse mode then differentiates the converged iterates, whose derivative converges to the
implicit derivative of qacc* as the iterates converge. With `opt.iterations == 1` it is
`mjx.solve` itself (one Newton step, no stopping test). Cost: the scan always makes
`opt.iterations` passes; under vmap so does `lax.while_loop` (it runs until the slowest element
of the batch is done, and float32 rarely meets the 1e-8 tolerance early), so a batched forward
rollout pays the same.

`solve_m` and `local_to_global` are MJX's private helpers (`solve_m`: dense Cholesky solve or
sparse back-substitution, as the model's `opt.jacobian` decides); mujoco-mjx is pinned, and
tests/test_dynamics.py and tests/test_bodies.py fail if they move. `solve` imports the private
pieces of `mujoco.mjx._src.solver` (its `Context`, `_linesearch`, `_update_constraint`,
`_update_gradient`, `_rescale`, `_while_loop_scan`) and repeats the ~30 lines of `solver.solve`
that join them; tests/test_dynamics.py compares it with `mjx.solve` at several iteration counts
and fails if MJX's solve changes under the pin.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx
from mujoco.mjx._src import math as mjx_math  # private: see the module docstring
from mujoco.mjx._src import solver as mjx_solver  # private: see the module docstring
from mujoco.mjx._src.types import DisableBit, SolverType
from mujoco.mjx._src.smooth import solve_m  # private: see the module docstring
from mujoco.mjx._src.support import local_to_global  # private: see the module docstring


# Newton iterations of the constraint solve in every rollout by default (the MJCF's, the run
# config's sim.iterations and RolloutSpec.iterations; tests/test_model.py checks they agree).
# Measured (docs/solver_iterations.md, scripts/solver_iterations.py): the paper's three runs
# have the same touchdown, impact speed and first-10 ms peak impact force (211 / 530 / 514 N) at
# 3, 4, 6 and 10 iterations, against 584 / 7,236 / 1,170 N at 1; the default map differs from
# 10 iterations in 1 of 64 cells at 4 (3 at 1 and at 3, 0 at 6), a boundary cell, fewer than the
# 2-4 a change of chunk size flips. The derivative through the loop is that of a converged solve.
SOLVER_ITERATIONS = 4

# The loop that runs the Newton iterations (RolloutSpec.solve_loop): "scan", MJX's fixed-length
# `_while_loop_scan` (reverse mode differentiates it; always opt.iterations passes, the finished
# ones no-ops), or "while", MJX's own `lax.while_loop` in `mjx.solve` (forward only: no reverse
# mode; under vmap it stops when the slowest element of the batch has met the tolerance). Both
# run the same operations on the same values (tests/test_dynamics.py).
SOLVE_LOOPS = ("scan", "while")


def fwd_acceleration(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """`mjx.fwd_acceleration` for a state with no applied Cartesian forces (d.xfrc_applied = 0)."""
    with jax.named_scope("fwd_acceleration"):
        qfrc_smooth = d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + d.qfrc_applied
        return d.replace(qfrc_smooth=qfrc_smooth, qacc_smooth=solve_m(m, d, qfrc_smooth))


def inertial_frames(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """`d` (after `mjx.kinematics` on a model of m's kinematic tree) with the inertial frames
    xipos, ximat of m's body_ipos, body_iquat: `mjx.kinematics(m, d)` without the tree walk."""
    if d.xpos.shape[-2] != m.nbody:
        raise ValueError(f"inertial_frames: the state has {d.xpos.shape[-2]} bodies, the model {m.nbody} "
                         "(a state of another joint structure?)")
    xipos, ximat = jax.vmap(local_to_global)(d.xpos, d.xquat, m.body_ipos, m.body_iquat)
    return d.replace(xipos=xipos, ximat=ximat)


def solve(m: mjx.Model, d: mjx.Data, loop: str = "scan") -> mjx.Data:
    """`mjx.solve` with a reverse-differentiable iteration loop (module docstring): qacc,
    qfrc_constraint and efc_force of the constraint solve, at most m.opt.iterations iterations.
    loop = "while": `mjx.solve` itself (SOLVE_LOOPS; forward only)."""
    if loop not in SOLVE_LOOPS:
        raise ValueError(f"solve loop {loop!r} must be one of {SOLVE_LOOPS}")
    if m.opt.iterations == 1 or loop == "while":
        return mjx.solve(m, d)
    S = mjx_solver

    def cond(ctx: S.Context) -> jax.Array:
        improvement = S._rescale(m, d, ctx.prev_cost - ctx.cost)
        gradient = S._rescale(m, d, mjx_math.norm(ctx.grad))
        done = ctx.solver_niter >= m.opt.iterations
        done |= improvement < m.opt.tolerance
        done |= gradient < m.opt.tolerance
        return ~done

    def body(ctx: S.Context) -> S.Context:
        ctx = S._linesearch(m, d, ctx)
        prev_grad, prev_Mgrad = ctx.grad, ctx.Mgrad
        ctx = S._update_constraint(m, d, ctx)
        ctx = S._update_gradient(m, d, ctx)
        if m.opt.solver == SolverType.NEWTON:
            search = -ctx.Mgrad
        else:  # conjugate gradient, Polak-Ribiere
            beta = jnp.dot(ctx.grad, ctx.Mgrad - prev_Mgrad)
            beta = jnp.maximum(0, beta / jnp.maximum(mujoco.mjMINVAL, jnp.dot(prev_grad, prev_Mgrad)))
            search = -ctx.Mgrad + beta * ctx.search
        return ctx.replace(search=search, solver_niter=ctx.solver_niter + 1)

    qacc = d.qacc_smooth  # warm start: the better of qacc_warmstart and qacc_smooth
    if not m.opt.disableflags & DisableBit.WARMSTART:
        warm = S.Context.create(m, d.replace(qacc=d.qacc_warmstart), grad=False)
        smth = S.Context.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
        qacc = jnp.where(warm.cost < smth.cost, d.qacc_warmstart, d.qacc_smooth)
    d = d.replace(qacc=qacc)
    ctx = S._while_loop_scan(cond, body, S.Context.create(m, d), m.opt.iterations)
    return d.tree_replace({"qfrc_constraint": ctx.qfrc_constraint, "qacc": ctx.qacc,
                           "_impl.efc_force": ctx.efc_force})
