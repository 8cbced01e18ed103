"""MJX forward stages in the forms the closed loop runs them: `fwd_acceleration` without the
zero Cartesian forces, `solve`, the constraint solve with a loop that reverse mode can
differentiate, `fwd_position` and all three with the SPD solves of a fused kernel where asked
(`fused_solves`), and `inertial_frames`, the part of `mjx.kinematics` a body model changes.

`fused_solves` (options.cholesky_kernel, `fused_solves_fit`): the step's two dense SPD solves,
qacc_smooth = M⁻¹ qfrc_smooth and the Newton direction H⁻¹ grad, by plant.fused_cholesky's
kernel (one Triton program per rollout on a GPU) instead of cuSOLVER / cuBLAS. Then
`fwd_position` is MJX's stage list without `factor_m` (its factor qLD is read only by `solve_m`,
which the step no longer calls; qLD keeps its input value), `fwd_acceleration` solves M itself,
and `solve` runs MJX's Newton iterations with `_update_gradient`'s solve replaced (the same H,
symmetrised as MJX does). Equal to float32 rounding, not bitwise; False (and off a GPU): MJX's
own calls, bitwise as before.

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
from mujoco.mjx._src import collision_driver, constraint, smooth, support  # private: see the module docstring
from mujoco.mjx._src import math as mjx_math  # private: see the module docstring
from mujoco.mjx._src import solver as mjx_solver  # private: see the module docstring
from mujoco.mjx._src.types import ConeType, DisableBit, JacobianType, SolverType
from mujoco.mjx._src.smooth import solve_m  # private: see the module docstring
from mujoco.mjx._src.support import local_to_global  # private: see the module docstring

from hoap2_mjx.plant import fused, fused_cholesky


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


def fused_solves_fit(m: mjx.Model) -> str | None:
    """Why the fused SPD solves cannot run this model's step (None: they can): they replace the
    dense Cholesky solves of MJX's Newton solver on a pyramidal cone."""
    if support.is_sparse(m) or m.opt.jacobian == JacobianType.SPARSE:
        return "the model's jacobian is sparse"
    if m.opt.solver != SolverType.NEWTON:
        return "the solver is not Newton"
    if m.opt.cone != ConeType.PYRAMIDAL:
        return "the friction cone is not pyramidal"
    return fused_cholesky.fits(m.nv)


def fused_solves_on(m: mjx.Model, choice: str) -> bool:
    """Whether the step's SPD solves run the fused kernel (trace time; choice:
    options.cholesky_kernel, plant.fused.chosen): where the model fits it and in float32."""
    return fused.chosen(choice, fused_solves_fit(m) is None and not jax.config.jax_enable_x64)


def _spd_solve(A: jax.Array, b: jax.Array) -> jax.Array:
    """A⁻¹ b by the fused kernel, one program per rollout (the caller has vmapped over the batch)."""
    return fused_cholesky.spd_solve(A, b)


def fwd_position(m: mjx.Model, d: mjx.Data, fused_solves: bool = False) -> mjx.Data:
    """`mjx.fwd_position`; with fused_solves its stages without `factor_m` (module docstring)."""
    if not fused_solves:
        return mjx.fwd_position(m, d)
    with jax.named_scope("fwd_position"):  # MJX's stage list (forward.fwd_position), factor_m left out
        d = smooth.kinematics(m, d)
        d = smooth.com_pos(m, d)
        d = smooth.camlight(m, d)
        d = smooth.tendon(m, d)
        d = smooth.crb(m, d)
        d = smooth.tendon_armature(m, d)
        d = collision_driver.collision(m, d)
        d = constraint.make_constraint(m, d)
        return smooth.transmission(m, d)


def fwd_acceleration(m: mjx.Model, d: mjx.Data, fused_solves: bool = False) -> mjx.Data:
    """`mjx.fwd_acceleration` for a state with no applied Cartesian forces (d.xfrc_applied = 0);
    fused_solves: M⁻¹ by the fused kernel (M itself, no factor of fwd_position)."""
    with jax.named_scope("fwd_acceleration"):
        qfrc_smooth = d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + d.qfrc_applied
        qacc_smooth = _spd_solve(mjx.full_m(m, d), qfrc_smooth) if fused_solves else solve_m(m, d, qfrc_smooth)
        return d.replace(qfrc_smooth=qfrc_smooth, qacc_smooth=qacc_smooth)


def inertial_frames(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """`d` (after `mjx.kinematics` on a model of m's kinematic tree) with the inertial frames
    xipos, ximat of m's body_ipos, body_iquat: `mjx.kinematics(m, d)` without the tree walk."""
    if d.xpos.shape[-2] != m.nbody:
        raise ValueError(f"inertial_frames: the state has {d.xpos.shape[-2]} bodies, the model {m.nbody} "
                         "(a state of another joint structure?)")
    xipos, ximat = jax.vmap(local_to_global)(d.xpos, d.xquat, m.body_ipos, m.body_iquat)
    return d.replace(xipos=xipos, ximat=ximat)


def _newton_gradient(m: mjx.Model, d: mjx.Data, ctx):
    """`solver._update_gradient` (Newton, pyramidal cone) with H⁻¹ grad by the fused kernel:
    grad = Ma − qfrc_smooth − qfrc_constraint, H = M + Jᵀ diag(D·active) J, symmetrised."""
    grad = ctx.Ma - d.qfrc_smooth - ctx.qfrc_constraint
    h = support.full_m(m, d) + (d._impl.efc_J.T * d._impl.efc_D * ctx.active) @ d._impl.efc_J
    return ctx.replace(grad=grad, Mgrad=_spd_solve((h + h.T) * 0.5, grad))


def solve(m: mjx.Model, d: mjx.Data, loop: str = "scan", fused_solves: bool = False) -> mjx.Data:
    """`mjx.solve` with a reverse-differentiable iteration loop (module docstring): qacc,
    qfrc_constraint and efc_force of the constraint solve, at most m.opt.iterations iterations.
    loop = "while": `mjx.solve` itself (SOLVE_LOOPS; forward only). fused_solves: the Newton
    direction by the fused kernel, in either loop (module docstring; `fused_solves_fit`)."""
    if loop not in SOLVE_LOOPS:
        raise ValueError(f"solve loop {loop!r} must be one of {SOLVE_LOOPS}")
    if fused_solves and (why := fused_solves_fit(m)) is not None:
        raise ValueError(f"fused SPD solves: {why}")
    if not fused_solves and (m.opt.iterations == 1 or loop == "while"):
        return mjx.solve(m, d)
    S = mjx_solver
    update_gradient = _newton_gradient if fused_solves else S._update_gradient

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
        ctx = update_gradient(m, d, ctx)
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
    ctx = S.Context.create(m, d, grad=False)
    ctx = update_gradient(m, d, ctx)
    ctx = ctx.replace(search=-ctx.Mgrad)  # start with the preconditioned gradient (Context.create)
    if m.opt.iterations == 1:  # mjx.solve: one step, no stopping test
        ctx = body(ctx)
    elif loop == "while":
        ctx = jax.lax.while_loop(cond, body, ctx)
    else:
        ctx = S._while_loop_scan(cond, body, ctx, m.opt.iterations)
    return d.tree_replace({"qfrc_constraint": ctx.qfrc_constraint, "qacc": ctx.qacc,
                           "_impl.efc_force": ctx.efc_force})
