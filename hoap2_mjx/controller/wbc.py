"""The whole-body torque controller, one control tick (seed eq. 21-31).

Per tick, from the measured state (mjx.Data after the position and velocity stages):
  1. centroidal and mixed-coordinate quantities (dynamics, mixed);
  2. gains from the schedule at (t, t_td) (schedule.gains_at);
  3. commands: DCM feedback → v̇_C,ref (eq. 25-26); base PD → ω̇_B,ref (eq. 23); swing PD
     → V̇_S,ref (eq. 22); RAA damper Δω̇_ref = −D_ω Δω (eq. 28);
  4. joint accelerations by priority (eq. 21): [hold joints: options.hold_extra_joints, and only
     where the model has them: the "welded" structure has none, so the level is absent] → contact (stance feet do not
     accelerate) → swing foot → RAA (gated, active only in post-impact I) → joint damper
     ξ = −D_θ θ̇ (eq. 30) in the remaining null space;
  5. momentum reference L̇_C,ref and DCM-GI (eq. 12). Outside the damper window (and always
     with options.momentum_reference = "whole_body") L̇_C,ref = A_M q̈_M,ref + Ȧ_M q̇_M of the
     commanded motion (DESIGN §6.2). Inside the window the default "crb" reading is the
     authors' (RAA_RNS + vrp_CRB, REFERENCE §5.3): DCM-GI gets the CRB rate of seed eq. 8,
     l̇_C,ref = I_C ω̇_B,ref + İ_C ω_B, and ω̇_B is re-solved before the damper rows;
  6. torque from the joint rows of the mixed EoM (eq. 31, exact), clipped at the plant's motor
     limit (the model's actuator_ctrlrange, written by the scenario).

Δω̇ reading (DESIGN §1, REFERENCE §12.2): the lab's, Δω̇ ≡ d/dt(J_ω θ̇), so the RAA row is
J_ω θ̈ = Δω̇_ref − J̇_ω θ̇ and the damper gives a pure exponential decay dΔω/dt = −D_ω Δω
(tested). The momentum reference is consistent by construction (step 5 evaluates l̇_C of the
commanded q̈_M exactly), which equals I_C(ω̇_B,ref + Δω̇_ref) + İ_C ω_C whenever the RAA row holds.

"crb" reading, what follows (tested): the feet's wrench sums to the CRB rate, not to the rate of
the commanded motion, so the base rows of the EoM are not met by q̈_M,ref: the unactuated base
absorbs the damper's reaction E = l̇_C,ref − l̇_C(q̈_M,ref). Without contact constraints the
realised acceleration is q̈_M,ref + M_M⁻¹(0, E, 0): the momentum rate is the commanded CRB one,
and Δω decays at −D_ω Δω + J_ω δθ̈ rather than exactly at −D_ω Δω.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from mujoco import mjx

from hoap2_mjx.plant import dynamics, fused, fused_centroidal, fused_mixed, mixed, precision
from hoap2_mjx.controller import dcm, fused_levels, schedule, swing, tasks, wrench
from hoap2_mjx.controller.dcm import G
from hoap2_mjx.controller.params import ControllerOptions, ControllerParams
from hoap2_mjx.plant.model import LEFT, RIGHT, ModelIndex

Array = jax.Array


def quat_error(q_des: Array, q: Array) -> Array:
    """Vector part of q_des ⊗ q⁻¹ (world frame): w v_d − w_d v − v_d × v (REFERENCE §2).

    ≈ half the rotation angle (sin(θ/2) axis): the gains act on it as the lab's do.
    """
    w, v = q[0], q[1:]
    wd, vd = q_des[0], q_des[1:]
    e = w * vd - wd * v - jnp.cross(vd, v)
    return jnp.where(wd * w + vd @ v < 0, -e, e)  # shortest way round


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Plan:
    """Per-rollout constants derived from the initial state and the step parameters."""

    dcm: dcm.StepPlan
    shift: Array  # (3,) CoM pre-shift
    swing_start: Array  # (3,) right sole at t = 0
    swing_goal: Array  # (3,) right sole target on the nominal floor
    quat_base: Array  # (4,) desired torso attitude = initial
    quat_swing: Array  # (4,) desired swing-foot attitude = initial
    theta0: Array  # (n,) initial joint angles (held joints' targets)
    landing_heel_x: Array  # () nominal landing heel x (obstacle placement)


def swing_goal(d: mjx.Data, idx: ModelIndex, st) -> Array:
    """(3,) right sole target: the start sole moved `st.length` forward, on the nominal floor.
    Kinematic: the same for every body model."""
    goal = d.site_xpos[idx.sole_site][RIGHT] + jnp.array([1.0, 0.0, 0.0]) * st.length
    return goal.at[2].set(0.0)


def landing_heel_x(d: mjx.Data, idx: ModelIndex, st) -> Array:
    """() world x of the nominal landing heel (where the obstacle is placed)."""
    return swing_goal(d, idx, st)[0] - idx.sole_half_extent[0]


def make_plan(m: mjx.Model, d: mjx.Data, idx: ModelIndex, params: ControllerParams,
              tables: dynamics.BodyTables) -> Plan:
    """DCM plan of eq. 13-16 on t' = t − t_start (DESIGN §6.1), from the state at t = 0."""
    st = params.step
    c = dynamics.centroidal(m, d, idx, tables)
    sole = d.site_xpos[idx.sole_site]
    goal = swing_goal(d, idx, st)
    r_a = 0.5 * (sole[LEFT] + goal)
    r_a = r_a.at[2].set(0.0)
    shift = jnp.stack([st.com_shift_x, st.com_shift_y, 0.0 * st.com_shift_y])
    z_bar = c.com[2]
    plan = dcm.plan_step(c.com + shift, r_a, z_bar, st.duration, G)
    heel = landing_heel_x(d, idx, st)
    return Plan(dcm=plan, shift=shift, swing_start=sole[RIGHT], swing_goal=goal,
                quat_base=d.xquat[idx.torso_body], quat_swing=d.xquat[idx.foot_body[RIGHT]],
                theta0=d.qpos[idx.joint_qadr], landing_heel_x=heel)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Command:
    """What one tick computed (all world frame)."""

    tau: Array  # (n,) clipped torque (n hinges: ModelIndex)
    tau_raw: Array  # (n,) before clipping
    qacc_M: Array  # (6 + n,) q̈_M,ref = (v̇_C, ω̇_B, θ̈)
    F: Array  # (12,) DCM-GI foot wrenches (f, n about the sole point) L, R
    Ldot: Array  # (6,) L̇_C,ref
    share: Array  # () left-foot share s
    r_X: Array  # (3,) measured DCM
    r_X_des: Array  # (3,)
    r_vrp: Array  # (3,) reference VRP
    swing_des: Array  # (3,) desired swing sole position
    gains: schedule.Gains
    cent: dynamics.Centroidal
    feet: mixed.Feet
    mixed: mixed.Mixed  # the mixed-coordinate EoM of this tick (tests; unused outputs are DCE'd)
    right_contact: Array  # () controller's contact state of the swing foot (0/1)
    cop_clipped: Array  # (2,) the CoP limiter changed this foot's wrench


def control(m: mjx.Model, d: mjx.Data, idx: ModelIndex, tables: dynamics.BodyTables,
            params: ControllerParams, plan: Plan, touched: Array, t_td: Array,
            opts: ControllerOptions = ControllerOptions(), v_td: Array | float = 0.0,
            dz_td: Array | float = 0.0) -> Command:
    """One tick of the whole-body controller (module docstring). Pure; jit/vmap/grad-safe.

    touched, t_td: the detector's latched touchdown flag and time; v_td: its latched impact
    speed [m/s] (the damper's impact gate, schedule.impact_scale, and its window's impact
    schedule, schedule.damper_duration_at; only read when schedule.impact_gating > 0 or
    schedule.window_impact_gating > 0); dz_td: its latched contact height above the plan [m]
    (touchdown.contact_height: the contact-height gate, read only with height_gating > 0)."""
    tasks.check_solver_backend(opts.solver)  # trace time: "xla" would hang a CPU run
    st, sw, hp = params.step, params.swing, params.hold
    t = d.time
    # the stages' kernels (trace time, plant.fused.chosen: "auto" is the fused kernels with one GPU)
    fused_centroidal_on = fused.chosen(opts.centroidal_kernel)
    fused_mixed_on = fused.chosen(opts.mixed_kernel)
    fused_levels_on = fused.chosen(opts.priority_kernel,
                                   (opts.priority, opts.solver) == ("hierarchical", "gauss_jordan"))
    # named scopes "wbc_<stage>" label every op of the tick in the compiled HLO (jobs/gpu_trace)
    with jax.named_scope("wbc_centroidal"):
        if fused_centroidal_on:  # one fused kernel per rollout on a GPU
            c = fused_centroidal.centroidal(m, d, idx, tables)
        else:
            c = dynamics.centroidal(m, d, idx, tables)
    with jax.named_scope("wbc_feet_mixed"):
        if fused_mixed_on:  # one fused kernel per rollout on a GPU
            ft, mm = fused_mixed.feet_and_mixed(m, d, idx, tables, c)
        else:
            ft = mixed.feet(m, d, idx, tables)
            mm = mixed.mixed(m, d, idx, c, ft)
    with jax.named_scope("wbc_commands"):
        gn = schedule.gains_at(params.schedule, t, jax.lax.stop_gradient(t_td), jax.lax.stop_gradient(v_td),
                               jax.lax.stop_gradient(dz_td))
        theta, dtheta = d.qpos[idx.joint_qadr], d.qvel[idx.joint_dadr]
        n = theta.shape[0]

        # --- commands (eq. 22-26, 28)
        r_X_des, dr_X_des = dcm.dcm_reference(plan.dcm, t, st.t_start, plan.shift, st.t_shift_start)
        r_X, dr_X_ref, a_C = dcm.dcm_feedback(r_X_des, dr_X_des, c.com, c.com_vel, gn.K_X, plan.dcm.T_X)
        r_vrp = dcm.vrp_ref(r_X, dr_X_ref, plan.dcm.T_X)
        dw_B = gn.K_oB * quat_error(plan.quat_base, d.xquat[idx.torso_body]) - gn.K_wB * c.omega_B
        Vdot_M = jnp.concatenate([a_C, dw_B])
        p_des, v_des, a_des = swing.swing_reference(t, st.t_start, st.duration, st.duration - st.descent,
                                                    plan.swing_start, plan.swing_goal, st.apex,
                                                    params.schedule.approach_lead,
                                                    schedule.approach_delay_at(params.schedule, st.descent),
                                                    params.schedule.rise_cap)
        p_des, v_des = swing.late_descent(p_des, v_des, t, st.t_start + st.duration,
                                          params.schedule.late_descent_speed, params.schedule.late_descent_depth)
        twist_R = ft.twist[RIGHT]
        acc_S = jnp.concatenate([
            a_des + sw.K_v * (v_des - twist_R[:3]) + sw.K_p * (p_des - ft.pos[RIGHT]),
            sw.K_o * quat_error(plan.quat_swing, d.xquat[idx.foot_body[RIGHT]]) - sw.K_w * twist_R[3:],
        ])
        d_omega = c.J_omega @ dtheta  # Δω = J_ω θ̇
        ddomega_ref = -gn.D_omega * d_omega  # eq. 28, D_ω per world axis (3,)

    with jax.named_scope("wbc_priority_solve"):
        # --- joint accelerations by priority (eq. 21); right foot: contact before the step and
        # after the latched touchdown, swing task in between (rows blended by the contact flag)
        rc = jnp.where(t < st.t_start, 1.0, touched)
        J_c = jnp.concatenate([mm.J_cM[LEFT], rc * mm.J_cM[RIGHT]])
        raa_axes = jnp.asarray(opts.raa_axes, dtype=theta.dtype)
        J_raa = c.J_omega * raa_axes[:, None]
        # the hold level (static): asked for and the model has joints to hold (none when welded)
        hold = bool(opts.hold_extra_joints) and len(idx.held_joints) > 0
        hj = idx.held_joints
        S_h = jnp.eye(n)[hj] if hold else None
        b_h = hp.K_p * (plan.theta0 - theta)[hj] - hp.K_d * dtheta[hj] if hold else None
        xi = -gn.D_theta * dtheta  # eq. 30
        # materialise the task matrices before the solves: without the barrier XLA (CPU) fuses
        # their producers into the Cholesky loops and recomputes them there (measured 33 ms vs
        # 0.7 ms per batch-8 control tick)
        J_c, J_R, J_raa, S_h, b_h, xi = jax.lax.optimization_barrier(
            (J_c, mm.J_cM[RIGHT], J_raa, S_h, b_h, xi))
        kw = {"solver": opts.solver}  # the stacked solves
        if opts.priority == "hierarchical":
            kw["gate_mode"] = "blend"
        # the hierarchical levels: XLA ops, or one fused kernel per call (opts.priority_kernel)
        if fused_levels_on:
            solve_levels = functools.partial(fused_levels.prioritized_levels, gate_mode="blend")
        else:
            solve_levels = functools.partial(tasks.prioritized_levels, **kw)

        def solve_last_levels(levels: list, x0=None, N0=None) -> Array:
            """x_K + N_K ξ of the last levels (eq. 30's null-space motion ξ below them all); the
            fused kernel computes it without the last level's N (controller.fused_levels)."""
            if fused_levels_on:
                return fused_levels.prioritized_levels(levels, x0, N0, gate_mode="blend", xi=xi)
            x, N = solve_levels(levels, x0, N0)
            return x + precision.mm(N, xi)

        def motion_levels(base_acc: Array, acc_S: Array, b_h: Array) -> list:
            """[hold] → contact → swing levels; base_acc (2, 6[, r]) is the feet's acceleration
            from V̇_M and q̇ (C_T V̇_M + h), acc_S (6[, r]) the swing command, b_h the hold PD: one
            column per right-hand side (b is affine in V̇_M)."""
            b_c = jnp.concatenate([-base_acc[LEFT], -rc * base_acc[RIGHT]])
            levels = [(S_h, b_h, 1.0)] if hold else []
            return levels + [(J_c, b_c, 1.0), (J_R, acc_S - base_acc[RIGHT], 1.0 - rc)]

        bias_w = dynamics.omega_dot_bias(c)  # J̇_ω θ̇
        raa_level = (J_raa, (ddomega_ref - bias_w) * raa_axes, gn.raa_gate,
                     opts.raa_damping)
        g = gn.raa_gate
        base_acc = jnp.einsum("kij,j->ki", mm.C_T, Vdot_M) + mm.h
        if opts.momentum_reference == "crb":
            # The authors' damper (RAA_RNS + vrp_CRB, REFERENCE §5.3): in the window DCM-GI gets
            # the CRB momentum rate of seed eq. 8, l̇_C,ref = I_C ω̇_B,ref + İ_C ω_B, and the CRB
            # acceleration is re-solved ("fullBase") so that the contact + swing solution alone
            # realises ω̇_C,ref = I_C⁻¹(l̇_C,ref − İ_C ω_C):  ω̇_B + J_ω θ̈_cm(ω̇_B) + J̇_ω θ̇ = ω̇_C,ref.
            # θ̈_cm(ω̇_B) is affine: the levels are solved once for four right-hand sides, b(V̇_M)
            # and its derivative along each ω̇_B axis (∂b/∂ω̇_B = −C_T[:, :, 3:]), giving θ̈_cm and
            # ∂θ̈_cm/∂ω̇_B with one set of factorisations; one exact Newton step then solves for ω̇_B
            # (v̇_C is unchanged: J_θM's linear rows are 0). The damper rows then act on top of the
            # same levels; the feet are not asked for their reaction.
            dl_crb = c.I_C @ dw_B + c.I_C_dot @ c.omega_B
            dw_C_ref = c.I_C_inv @ (dl_crb - c.I_C_dot @ c.omega_C)
            with_cols = lambda v, dv: jnp.concatenate([v[..., None], dv], axis=-1)
            levels = motion_levels(with_cols(base_acc, mm.C_T[:, :, 3:]),
                                   with_cols(acc_S, jnp.zeros((6, 3), acc_S.dtype)),
                                   with_cols(b_h, jnp.zeros((b_h.shape[0], 3), b_h.dtype)) if hold else None)
            if opts.priority == "hierarchical":
                X, N_m = solve_levels(levels)
                th0, dth_dw = X[:, 0] + precision.mm(N_m, xi), X[:, 1:]
            else:
                xi_cols = with_cols(xi, jnp.zeros((n, 3), xi.dtype))
                X = tasks.stacked_solve(levels, xi_cols, **kw)
                th0, dth_dw = X[:, 0], X[:, 1:]
            f0 = dw_B + precision.mm(c.J_omega, th0) + bias_w
            Jf = jnp.eye(3, dtype=f0.dtype) + precision.mm(c.J_omega, dth_dw)
            step = g * (dynamics.inv3(Jf) @ (dw_C_ref - f0))  # outside the window (g = 0) nothing changes
            dw_B = dw_B + step
            Vdot_M = jnp.concatenate([a_C, dw_B])
            if opts.priority == "hierarchical":
                x_m = X[:, 0] + precision.mm(dth_dw, step)  # the levels' solution at the re-solved ω̇_B
                ddtheta = solve_last_levels([raa_level], x_m, N_m)
            else:
                base_acc = jnp.einsum("kij,j->ki", mm.C_T, Vdot_M) + mm.h
                ddtheta = tasks.stacked_solve(motion_levels(base_acc, acc_S, b_h) + [raa_level], xi, **kw)
        elif opts.priority == "hierarchical":
            # = tasks.prioritized_solve(..., xi)
            ddtheta = solve_last_levels(motion_levels(base_acc, acc_S, b_h) + [raa_level])
        else:
            ddtheta = tasks.stacked_solve(motion_levels(base_acc, acc_S, b_h) + [raa_level], xi, **kw)
    qacc_M = jnp.concatenate([Vdot_M, ddtheta])

    with jax.named_scope("wbc_dcm_gi"):
        # --- momentum reference and DCM-GI (eq. 3, 12; DESIGN §6.2, §6.7)
        # whole-body reading: l̇_C of the commanded motion, A_M q̈_M,ref + Ȧ_M q̇_M; in the damper
        # window of the "crb" reading the CRB term of eq. 8 instead (blended by the RAA gate)
        dl_C = c.I_C @ dw_B + c.H_C @ ddtheta + c.c_m
        if opts.momentum_reference == "crb":
            dl_C = dl_C + g * (dl_crb - dl_C)
        Ldot = jnp.concatenate([c.mass * a_C, dl_C])
        r_I = r_X if opts.dcm_gi_index == "dcm" else r_vrp
        s = wrench.support_share(r_I[:2], ft.pos[LEFT, :2], ft.pos[RIGHT, :2])
        a = jnp.stack([1.0 - rc + rc * s, rc * (1.0 - s)])
        C_c = wrench.contact_map(ft.pos, c.com)
        F = wrench.distribute(C_c, a, Ldot + wrench.gravity_wrench(c.mass, G), solver=opts.solver)
        if opts.cop_margin is not None:  # optional CoP limiter (stated, tested; see ControllerOptions)
            F, cop_clipped = wrench.limit_cop(F, ft.R, idx.sole_half_extent, opts.cop_margin)
        else:
            cop_clipped = jnp.zeros(2, bool)

    with jax.named_scope("wbc_torque"):
        # --- torque, eq. 31: τ = H_Cᵀ ω̇_B + M_θC θ̈ + c_θC − J_cMᵀ F (joint rows, exact)
        tau = mm.M_M[6:, :] @ qacc_M + mm.c_thetaC - jnp.einsum("kij,ki->j", mm.J_cM, F.reshape(2, 6))
        if opts.torque == "paper":
            tau = tau - c.J_com[:, idx.joint_dadr].T @ (c.mass * a_C)  # eq. 32 drops J_B2Cᵀ ṗ_ref
        lim = m.actuator_ctrlrange[:, 1]  # the plant's motor limit (scenario.apply_scenario)
    return Command(tau=jnp.clip(tau, -lim, lim), tau_raw=tau, qacc_M=qacc_M, F=F, Ldot=Ldot,
                   share=s, r_X=r_X, r_X_des=r_X_des, r_vrp=r_vrp, swing_des=p_des, gains=gn,
                   cent=c, feet=ft, mixed=mm, right_contact=rc, cop_clipped=cop_clipped)
