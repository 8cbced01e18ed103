"""Tests of the MuJoCo-independent controller maths (float32, the JAX default).

smooth (gates/ramps), swing (quintic swing reference, DESIGN §6.4 check), dcm (eqs. 9–16,
24–26), wrench (DCM-GI, eq. 12), tasks (prioritised DLS, eq. 21), schedule (Tables 1–2).
References that need exact linear algebra are computed with NumPy in float64.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hoap2_mjx.controller import dcm, schedule, smooth, swing, tasks, wrench

# ---------------------------------------------------------------------------------------
# Named tolerances (float32: eps ≈ 1.2e-7).
# Values of O(1) computed in a few float32 flops: a few ulps.
F32_TIGHT = 1e-6
# Positions of O(0.1–1 m) after O(10) float32 ops (exp, divisions): ~10 ulps of 1 m.
POS_ATOL = 1e-5
# Central difference of float32 positions with h = 1e-4 s: rounding ≈ eps·|p|/h ≈ 2e-4 m/s,
# truncation h²|p'''|/6 ≈ 1e-5 m/s (|p'''| ≲ 4e3 m/s³ for the 0.09 s descent).
FD_VEL_ATOL = 1e-3
# Central difference of float32 velocities (|v| ≲ 1.2 m/s) with h = 1e-4 s: rounding ≈
# eps·|v|/h ≈ 1.5e-3 m/s², truncation h²|p''''|/6 ≈ 5e-4 m/s² (|p''''| ≲ 3e5 m/s⁴).
FD_ACC_ATOL = 1e-2
# DESIGN §6.4 numbers are given to 1 ms / 0.01 m/s.
CROSS_T_TOL = 1e-3
CROSS_V_TOL = 1e-2
# Damped least squares (tasks.LAM_REL = 1e-3 with one refinement): the damping bias is
# (λ²/σ²)² ≈ 1e-8; what is left is float32 rounding amplified by cond(JJᵀ) ~ 10–50
# (measured ≤ 6e-6 relative on the Gaussian stacks used here).
TASK_RTOL = 5e-5
# x itself in the conflicting case: the conflicting directions of J_2 N_1 have rounding-level
# singular values σ ~ 1e-6, which DLS still serves with gain σ/λ² (λ² ≈ 7e-5 here), moving x
# by ~2e-3 relative inside the null space of both tasks (objectives unaffected, checked
# separately at TASK_RTOL); the float64 reference drops those directions (rcond cut).
CONFLICT_X_RTOL = 1e-2
# g = 0 makes the level's A exactly 0: the result must match dropping it to rounding.
GATE_DROP_ATOL = 1e-6
# DCM-GI: REL_REG = 1e-6 of the mean diagonal plus float32 rounding of a 6×6 Cholesky
# solve with cond ≈ 2: relative error of C_c F ~ 1e-6; use 1e-5 of the wrench norm.
WRENCH_RTOL = 1e-5
# LIP closed loop, RK4 at 1 ms: the DCM reaches r_X_eos within float32 rounding of 0.1 m
# positions accumulated over 2500 steps; the CoM lags it by e^(−1.7 s/T_X) ≈ 2e-5 of 0.08 m.
LIP_ATOL = 2e-5
# Finite-difference check of schedule gradients (τ = 5 ms, h = 1e-4 s): float32 rounding of
# O(1) gates ≈ eps/h ≈ 1e-3 /s against derivatives of O(50 /s); truncation h²σ'''/τ³ ≈ 1e-3.
SCHED_FD_RTOL = 1e-2

def _finite(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(tree))


# ======================================================================================
# smooth
# ======================================================================================

def test_smoothstep5_values_and_derivatives():
    s = jnp.linspace(-0.5, 1.5, 201)
    q = smooth.smoothstep5(s)
    assert float(q[0]) == 0.0 and float(q[-1]) == 1.0
    assert float(smooth.smoothstep5(0.5)) == pytest.approx(0.5, abs=F32_TIGHT)
    assert bool(jnp.all(jnp.diff(q) >= 0.0))
    d1 = jax.vmap(jax.grad(smooth.smoothstep5))(s)
    d2 = jax.vmap(jax.grad(jax.grad(smooth.smoothstep5)))(s)
    np.testing.assert_allclose(smooth.smoothstep5_d1(s), d1, atol=1e-5)
    np.testing.assert_allclose(smooth.smoothstep5_d2(s), d2, atol=1e-4)
    for end in (0.0, 1.0):
        assert float(smooth.smoothstep5_d1(end)) == 0.0
        assert float(smooth.smoothstep5_d2(end)) == 0.0


def test_gate_window_ramp_exact_at_zero_temperature():
    t = jnp.array([0.0, 0.49, 0.5, 0.51, 1.0])
    np.testing.assert_array_equal(smooth.gate(t, 0.5, 0.0), [0, 0, 1, 1, 1])
    np.testing.assert_array_equal(smooth.window(t, 0.49, 0.51, 0.0), [0, 1, 1, 0, 0])
    np.testing.assert_array_equal(smooth.ramp(t, 0.5, 0.0, 4.0, 300.0), [4, 4, 300, 300, 300])
    # Far sentinel boundary with τ > 0 saturates exactly.
    assert float(smooth.gate(2.5, schedule.NO_TOUCHDOWN, 0.005)) == 0.0


def test_gate_and_ramp_gradients_nan_free():
    def f(params):
        t, tb, tau, d = params
        return (smooth.gate(t, tb, tau) + smooth.window(t, tb, tb + d, tau)
                + smooth.ramp(t, tb, d, 1.0, 2.0))

    for p in ([0.5, 0.5, 0.0, 0.0], [0.5, 0.5, 0.0, 0.1], [0.3, 0.5, 0.0, 0.0],
              [0.5, 0.5, 0.01, 0.0], [2.5, 1e3, 0.005, 0.03]):
        g = jax.grad(f)(jnp.array(p))
        assert _finite(g), (p, g)
    # τ > 0 at the boundary: σ = 1/2 and dσ/dt_b = −1/(4τ).
    tau = 0.01
    assert float(smooth.gate(0.5, 0.5, tau)) == pytest.approx(0.5, abs=F32_TIGHT)
    assert float(jax.grad(smooth.gate, argnums=1)(0.5, 0.5, tau)) == pytest.approx(-25.0, rel=1e-5)


# ======================================================================================
# swing
# ======================================================================================

T0, TSTEP, TRISE, APEX = 0.5, 0.3, 0.21, 0.05
P0 = jnp.zeros(3)
PG = jnp.array([0.15, 0.0, 0.0])


def _swing(t):
    return swing.swing_reference(t, T0, TSTEP, TRISE, P0, PG, APEX)


_swing_batch = jax.jit(jax.vmap(_swing))


def test_quintic_ends():
    q, dq, ddq = swing.quintic(jnp.array([-1.0, 0.0, 1.0, 2.0]))
    np.testing.assert_array_equal(q, [0, 0, 1, 1])
    np.testing.assert_array_equal(dq, [0, 0, 0, 0])
    np.testing.assert_array_equal(ddq, [0, 0, 0, 0])


def test_swing_obstacle_crossing_matches_design():
    """DESIGN §6.4: the desired sole meets z = 0.02 m on the way down at 0.760 s, 1.038 m/s."""
    ts = jnp.linspace(T0 + TRISE, T0 + TSTEP, 90_001)  # 1 µs grid over the descent
    p, v, _ = _swing_batch(ts)
    i = int(np.argmax(np.asarray(p[:, 2]) < 0.02))
    assert i > 0
    assert float(ts[i]) == pytest.approx(0.760, abs=CROSS_T_TOL)
    assert float(jnp.linalg.norm(v[i])) == pytest.approx(1.038, abs=CROSS_V_TOL)
    assert float(v[i, 2]) < 0.0


def test_swing_rest_before_and_after_and_apex():
    p, v, a = _swing_batch(jnp.array([0.0, 0.5, 0.8, 2.0]))
    np.testing.assert_allclose(p[:2], np.stack([P0, P0]), atol=F32_TIGHT)
    np.testing.assert_allclose(p[2:], np.stack([PG, PG]), atol=F32_TIGHT)
    np.testing.assert_allclose(v, 0.0, atol=F32_TIGHT)
    np.testing.assert_allclose(a, 0.0, atol=F32_TIGHT)
    p_apex, v_apex, _ = _swing(T0 + TRISE)
    assert float(p_apex[2]) == pytest.approx(APEX, abs=F32_TIGHT)
    assert float(v_apex[2]) == pytest.approx(0.0, abs=F32_TIGHT)


def test_swing_velocity_acceleration_match_finite_differences():
    # Grid offset so that no ±h stencil straddles a segment joint (0.5, 0.71, 0.8 s).
    ts = jnp.asarray(0.4 + 1e-3 * np.arange(501) + 3.3e-4, dtype=jnp.float32)
    h = 1e-4
    p, v, a = _swing_batch(ts)
    pp, vp, _ = _swing_batch(ts + h)
    pm, vm, _ = _swing_batch(ts - h)
    hh = np.asarray(ts + h, np.float64) - np.asarray(ts - h, np.float64)  # actual float32 step
    np.testing.assert_allclose((pp - pm) / hh[:, None], v, atol=FD_VEL_ATOL)
    np.testing.assert_allclose((vp - vm) / hh[:, None], a, atol=FD_ACC_ATOL)
    # Autodiff agrees with the analytic velocity.
    v_ad = jax.vmap(jax.jacfwd(lambda t: _swing(t)[0]))(ts)
    np.testing.assert_allclose(v_ad, v, atol=1e-4)


def test_swing_approach_lead_arrives_early_and_descends_straight_down():
    """λ = 0 is the paper's reference bitwise; with λ = 0.5 x, y rest at the goal from
    t_s + T_step − λ·T_d on (zero velocity), where z is still the paper's z, unchanged."""
    lead = 0.5
    t_xy = T0 + TSTEP - lead * (TSTEP - TRISE)
    ts = jnp.asarray(np.linspace(T0 - 0.05, T0 + TSTEP + 0.05, 401), jnp.float32)
    ref = _swing_batch(ts)
    zero = jax.jit(jax.vmap(lambda t: swing.swing_reference(t, T0, TSTEP, TRISE, P0, PG, APEX, 0.0)))(ts)
    for r, z in zip(ref, zero):
        np.testing.assert_array_equal(np.asarray(r), np.asarray(z))
    p, v, a = jax.jit(jax.vmap(lambda t: swing.swing_reference(t, T0, TSTEP, TRISE, P0, PG, APEX, lead)))(ts)
    after = np.asarray(ts) >= t_xy + 1e-6
    np.testing.assert_allclose(p[after, :2], np.broadcast_to(PG[:2], (after.sum(), 2)), atol=F32_TIGHT)
    np.testing.assert_allclose(v[after, :2], 0.0, atol=F32_TIGHT)
    np.testing.assert_array_equal(np.asarray(p[:, 2]), np.asarray(ref[0][:, 2]))  # z is the paper's
    # halfway through the shortened x-y quintic the foot is halfway there
    mid = swing.swing_reference(T0 + 0.5 * (t_xy - T0), T0, TSTEP, TRISE, P0, PG, APEX, lead)[0]
    np.testing.assert_allclose(mid[:2], 0.5 * PG[:2], atol=F32_TIGHT)


def test_swing_approach_delay_waits_for_the_climb():
    """κ = 0.5: x, y rest at the start until t_s + κ·T_rise, then reach the goal at the step's
    end with zero velocity; z is the paper's z."""
    kappa = 0.5
    t0 = T0 + kappa * TRISE
    ts = jnp.asarray(np.linspace(T0, T0 + TSTEP + 0.02, 321), jnp.float32)
    ref = _swing_batch(ts)
    p, v, _ = jax.jit(jax.vmap(lambda t: swing.swing_reference(t, T0, TSTEP, TRISE, P0, PG, APEX, 0.0, kappa)))(ts)
    before = np.asarray(ts) <= t0 - 1e-6
    np.testing.assert_allclose(p[before, :2], 0.0, atol=F32_TIGHT)
    np.testing.assert_allclose(v[before, :2], 0.0, atol=F32_TIGHT)
    np.testing.assert_array_equal(np.asarray(p[:, 2]), np.asarray(ref[0][:, 2]))
    mid = swing.swing_reference(0.5 * (t0 + T0 + TSTEP), T0, TSTEP, TRISE, P0, PG, APEX, 0.0, kappa)[0]
    np.testing.assert_allclose(mid[:2], 0.5 * PG[:2], atol=F32_TIGHT)
    end_p, end_v, _ = swing.swing_reference(T0 + TSTEP, T0, TSTEP, TRISE, P0, PG, APEX, 0.0, kappa)
    np.testing.assert_allclose(end_p, PG, atol=F32_TIGHT)
    np.testing.assert_allclose(end_v, 0.0, atol=F32_TIGHT)


def test_swing_rise_cap_climbs_first_and_keeps_the_landing():
    """Rise cap T_c: z reaches the apex at t_s + T_c with zero velocity, holds it until the
    descent starts, and from then on (the descent, the landing) and in x, y for the whole step
    is the paper's swing bitwise; T_c = 0 (off) and T_c ≥ T_rise are the paper's bitwise."""
    cap = 0.5 * TRISE
    ts = jnp.asarray(np.linspace(T0 - 0.01, T0 + TSTEP + 0.02, 341), jnp.float32)
    ref = _swing_batch(ts)
    ours = jax.jit(jax.vmap(lambda t: swing.swing_reference(t, T0, TSTEP, TRISE, P0, PG, APEX, 0.0, 0.0, cap)))(ts)
    t = np.asarray(ts)
    for k in range(3):  # position, velocity, acceleration
        np.testing.assert_array_equal(np.asarray(ours[k][:, :2]), np.asarray(ref[k][:, :2]))
        after = t >= T0 + TRISE
        np.testing.assert_array_equal(np.asarray(ours[k][after, 2]), np.asarray(ref[k][after, 2]))
    hold = (t >= T0 + cap + 1e-4) & (t < T0 + TRISE)
    np.testing.assert_allclose(ours[0][hold, 2], P0[2] + APEX, atol=F32_TIGHT)
    np.testing.assert_allclose(ours[1][hold, 2], 0.0, atol=F32_TIGHT)
    # half-way through the capped climb z is half-way up (q(1/2) = 1/2), ahead of the paper's
    mid = swing.swing_reference(T0 + 0.5 * cap, T0, TSTEP, TRISE, P0, PG, APEX, 0.0, 0.0, cap)[0]
    np.testing.assert_allclose(mid[2], P0[2] + 0.5 * APEX, atol=F32_TIGHT)
    assert float(mid[2]) > float(swing.swing_reference(T0 + 0.5 * cap, T0, TSTEP, TRISE, P0, PG, APEX)[0][2])
    for off in (0.0, TRISE, TRISE + 0.05):
        same = jax.jit(jax.vmap(lambda t: swing.swing_reference(t, T0, TSTEP, TRISE, P0, PG, APEX, 0.0, 0.0, off)))(ts)
        for a, b in zip(same, ref):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# ======================================================================================
# dcm
# ======================================================================================

Z_BAR = 0.24
T_STEP_START = 0.5
R_C0 = jnp.array([0.0, 0.015, Z_BAR])     # after a 15 mm pre-shift toward the stance foot
R_A_DES = jnp.array([0.075, 0.0, 0.0])    # midpoint of the soles after the step (§6.1)
SHIFT = jnp.array([0.0, 0.015, 0.0])



def test_approach_delay_scheduled_on_the_descent():
    """κ_eff = κ·(1 − α_d + α_d·σ((T_d − T₀)/w_d)): α_d = 0 is κ exactly for every descent; α_d = 1
    is that sigmoid of the planned descent; an exact step (w_d = 0) below T₀ gives the paper's
    swing bitwise."""
    kappa = 0.6
    sc = dataclasses.replace(schedule.GainSchedule(), approach_delay=kappa)
    for td in (0.06, 0.07, 0.1, 0.16):
        assert float(schedule.approach_delay_at(sc, td)) == np.float32(kappa)
    on = dataclasses.replace(sc, approach_descent_gating=1.0, approach_descent_center=0.07,
                             approach_descent_width=0.005)
    for td in (0.06, 0.07, 0.08, 0.12):
        want = kappa / (1.0 + math.exp(-(td - 0.07) / 0.005))
        assert float(schedule.approach_delay_at(on, td)) == pytest.approx(want, rel=1e-5, abs=1e-7)
    hard = dataclasses.replace(on, approach_descent_width=0.0)
    assert float(schedule.approach_delay_at(hard, 0.06)) == 0.0
    assert float(schedule.approach_delay_at(hard, 0.09)) == pytest.approx(kappa, rel=1e-7)
    descent = 0.06  # below T₀: the gated swing is the paper's
    rise = TSTEP - descent
    ts = jnp.asarray(np.linspace(T0, T0 + TSTEP, 61), jnp.float32)
    gated = jax.vmap(lambda t: swing.swing_reference(t, T0, TSTEP, rise, P0, PG, APEX, 0.0,
                                                     schedule.approach_delay_at(hard, descent)))(ts)
    paper = jax.vmap(lambda t: swing.swing_reference(t, T0, TSTEP, rise, P0, PG, APEX))(ts)
    for a, b in zip(gated, paper):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

def _plan():
    return dcm.plan_step(R_C0, R_A_DES, Z_BAR, TSTEP)


def test_plan_matches_eq14_and_dcm_continuity():
    plan = _plan()
    T_X = np.sqrt(Z_BAR / 9.81)
    assert float(plan.T_X) == pytest.approx(T_X, rel=F32_TIGHT)
    r_eos = np.asarray(R_A_DES, np.float64) + [0, 0, Z_BAR]
    np.testing.assert_allclose(plan.r_X_eos, r_eos, atol=F32_TIGHT)
    np.testing.assert_array_equal(plan.r_X_eos, plan.r_vrp_eos)
    # eq. 14 as printed, in float64.
    vrp0 = (np.asarray(R_C0, np.float64) / (1 - np.exp(-TSTEP / T_X))
            + r_eos / (1 - np.exp(TSTEP / T_X)))
    np.testing.assert_allclose(plan.r_vrp_init, vrp0, atol=POS_ATOL)

    ref = jax.jit(lambda t: dcm.dcm_reference(plan, t, T_STEP_START))
    # At t' = 0 the DCM equals r_C0 (eq. 14 identity), continuous with the pre-step hold.
    x0, _ = ref(T_STEP_START)
    np.testing.assert_allclose(x0, R_C0, atol=POS_ATOL)
    x_before, dx_before = ref(T_STEP_START - 1e-3)
    np.testing.assert_allclose(x_before, R_C0, atol=F32_TIGHT)
    np.testing.assert_allclose(dx_before, 0.0, atol=F32_TIGHT)
    # At t' = T exactly r_X_eos, and at rest afterwards.
    xT, _ = ref(jnp.float32(T_STEP_START) + jnp.float32(TSTEP))
    np.testing.assert_array_equal(xT, plan.r_X_eos)
    x_after, dx_after = ref(1.5)
    np.testing.assert_array_equal(x_after, plan.r_X_eos)
    np.testing.assert_array_equal(dx_after, 0.0)
    # eq. 16 inside the step: ṙ_X = (r_X − r_vrp)/T_X equals d/dt r_X_des (autodiff).
    t_mid = 0.63
    dx_ad = jax.jacfwd(lambda t: ref(t)[0])(t_mid)
    np.testing.assert_allclose(ref(t_mid)[1], dx_ad, rtol=1e-4, atol=1e-5)


def test_pre_shift_dcm_is_consistent():
    plan = _plan()
    ref = jax.jit(lambda t: dcm.dcm_reference(plan, t, T_STEP_START, shift=SHIFT, t_shift_start=0.1))
    x_init, dx_init = ref(0.05)
    np.testing.assert_allclose(x_init, R_C0 - SHIFT, atol=F32_TIGHT)
    np.testing.assert_allclose(dx_init, 0.0, atol=F32_TIGHT)
    x_end, dx_end = ref(T_STEP_START - 1e-6)
    np.testing.assert_allclose(x_end, R_C0, atol=POS_ATOL)
    np.testing.assert_allclose(dx_end, 0.0, atol=1e-4)
    ts = jnp.linspace(0.12, 0.48, 7)
    dx = jax.vmap(lambda t: ref(t)[1])(ts)
    dx_ad = jax.vmap(jax.jacfwd(lambda t: ref(t)[0]))(ts)
    np.testing.assert_allclose(dx, dx_ad, rtol=1e-4, atol=1e-6)


def test_eq24_equals_eq26():
    plan = _plan()
    rng = np.random.default_rng(0)
    r_C = R_C0 + jnp.asarray(0.01 * rng.standard_normal(3), jnp.float32)
    v_C = jnp.asarray(0.1 * rng.standard_normal(3), jnp.float32)
    x_des, dx_des = dcm.dcm_reference(plan, 0.6, T_STEP_START)
    M, K_X = 7.0, 10.0
    r_X, dx_ref, a_ref = dcm.dcm_feedback(x_des, dx_des, r_C, v_C, K_X, plan.T_X)
    np.testing.assert_allclose(r_X, r_C + plan.T_X * v_C, atol=F32_TIGHT)
    vrp = dcm.vrp_ref(r_X, dx_ref, plan.T_X)
    np.testing.assert_allclose(M * a_ref, M / plan.T_X**2 * (r_C - vrp),
                               rtol=1e-5, atol=1e-4)


def _simulate_lip(plan, r0, v0, K_X, shift=None, t_end=2.5, dt=1e-3):
    """RK4 of r̈ = (r − r_vrp,ref)/T_X² with the DCM feedback law (point mass)."""

    def accel(t, r, v):
        x_des, dx_des = dcm.dcm_reference(plan, t, T_STEP_START, shift=shift, t_shift_start=0.1)
        r_X, dx_ref, _ = dcm.dcm_feedback(x_des, dx_des, r, v, K_X, plan.T_X)
        return (r - dcm.vrp_ref(r_X, dx_ref, plan.T_X)) / plan.T_X**2

    def step(carry, i):
        r, v = carry
        t = i * dt
        k1r, k1v = v, accel(t, r, v)
        k2r, k2v = v + 0.5 * dt * k1v, accel(t + 0.5 * dt, r + 0.5 * dt * k1r, v + 0.5 * dt * k1v)
        k3r, k3v = v + 0.5 * dt * k2v, accel(t + 0.5 * dt, r + 0.5 * dt * k2r, v + 0.5 * dt * k2v)
        k4r, k4v = v + dt * k3v, accel(t + dt, r + dt * k3r, v + dt * k3v)
        r = r + dt / 6 * (k1r + 2 * k2r + 2 * k3r + k4r)
        v = v + dt / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        return (r, v), r

    n = int(round(t_end / dt))
    (r, v), traj = jax.lax.scan(step, (r0, v0), jnp.arange(n, dtype=jnp.float32))
    return r, v, traj


@pytest.mark.parametrize("use_shift", [False, True])
def test_lip_point_mass_converges_to_end_of_step_dcm(use_shift):
    plan = _plan()
    shift = SHIFT if use_shift else None
    r0 = (R_C0 - SHIFT) if use_shift else R_C0
    r0 = r0 + jnp.array([0.005, -0.003, 0.0])  # initial error: K_X must remove it
    r, v, traj = jax.jit(_simulate_lip, static_argnames=())(plan, r0, jnp.zeros(3), 100.0, shift)
    r_X = r + plan.T_X * v
    np.testing.assert_allclose(r_X, plan.r_X_eos, atol=LIP_ATOL)
    np.testing.assert_allclose(r, plan.r_X_eos, atol=LIP_ATOL)
    assert _finite(traj)


def test_dcm_gradients_finite():
    def f(z_bar, T, t):
        plan = dcm.plan_step(R_C0, R_A_DES, z_bar, T)
        x, dx = dcm.dcm_reference(plan, t, T_STEP_START, shift=SHIFT, t_shift_start=0.1)
        return jnp.sum(x) + jnp.sum(dx)

    df = jax.jit(jax.grad(f, argnums=(0, 1, 2)))
    for t in (0.0, 0.1, 0.3, 0.5, 0.65, 0.8, 1.2):
        assert _finite(df(Z_BAR, TSTEP, t))


# ======================================================================================
# wrench (DCM-GI)
# ======================================================================================

R_FEET = jnp.array([[0.0, 0.039, 0.0], [0.15, -0.039, 0.0]])
R_COM = jnp.array([0.06, 0.01, 0.24])
WRENCH = jnp.array([3.0, -1.0, 7.0 * 9.81 + 2.0, 0.4, -0.2, 0.1])


def _foot_wrench_single(r_k, r_C, w):
    """Independent single-support answer: f = w_f, n_k = w_n − (r_k − r_C) × f."""
    f = np.asarray(w[:3], np.float64)
    n = np.asarray(w[3:], np.float64) - np.cross(np.asarray(r_k - r_C, np.float64), f)
    return np.concatenate([f, n])


def test_contact_map_moment_arm():
    C = wrench.contact_map(R_FEET, R_COM)
    assert C.shape == (6, 12)
    F = jnp.arange(12.0)
    w = np.zeros(6)
    for k in range(2):
        f, n = np.asarray(F[6 * k:6 * k + 3]), np.asarray(F[6 * k + 3:6 * k + 6])
        w[:3] += f
        w[3:] += n + np.cross(np.asarray(R_FEET[k] - R_COM), f)
    np.testing.assert_allclose(C @ F, w, rtol=1e-5)


def test_distribute_double_and_single_support():
    C = wrench.contact_map(R_FEET, R_COM)
    tol = WRENCH_RTOL * float(jnp.linalg.norm(WRENCH))
    # Double support, s ∈ (0, 1): C_c F reproduces the wrench, both feet carry load.
    F = wrench.distribute(C, wrench.double_support_weights(0.3), WRENCH)
    np.testing.assert_allclose(C @ F, WRENCH, atol=tol)
    assert 0.0 < float(F[2]) < float(F[8])  # foot 2 (share 0.7) carries more vertical load
    # Single support on foot 1: foot 2 exactly zero, foot 1 the unique answer.
    F = wrench.distribute(C, jnp.array([1.0, 0.0]), WRENCH)
    np.testing.assert_array_equal(F[6:], 0.0)
    np.testing.assert_allclose(F[:6], _foot_wrench_single(R_FEET[0], R_COM, WRENCH), atol=tol)
    # Single support on foot 2 (a_1 = 0): foot 1 exactly zero.
    F = wrench.distribute(C, jnp.array([0.0, 1.0]), WRENCH)
    np.testing.assert_array_equal(F[:6], 0.0)
    np.testing.assert_allclose(F[6:], _foot_wrench_single(R_FEET[1], R_COM, WRENCH), atol=tol)
    # No foot loaded: finite zero.
    F = wrench.distribute(C, jnp.zeros(2), WRENCH)
    np.testing.assert_array_equal(F, 0.0)


def test_distribute_jit_vmap_over_shares():
    C = wrench.contact_map(R_FEET, R_COM)
    ss = jnp.linspace(0.0, 1.0, 5)
    F = jax.jit(jax.vmap(lambda s: wrench.distribute(C, wrench.double_support_weights(s), WRENCH)))(ss)
    np.testing.assert_allclose(F @ C.T, jnp.broadcast_to(WRENCH, (5, 6)),
                               atol=WRENCH_RTOL * float(jnp.linalg.norm(WRENCH)))
    np.testing.assert_array_equal(F[0, :6], 0.0)
    np.testing.assert_array_equal(F[-1, 6:], 0.0)


def test_gravity_wrench_sign():
    G = wrench.gravity_wrench(7.0)
    np.testing.assert_allclose(G, [0, 0, 7.0 * 9.81, 0, 0, 0], rtol=F32_TIGHT)
    C = wrench.contact_map(R_FEET, R_COM)
    F = wrench.distribute(C, wrench.double_support_weights(0.5), G)
    assert float(F[2] + F[8]) == pytest.approx(7.0 * 9.81, rel=WRENCH_RTOL)


def test_support_share():
    r1, r2 = R_FEET[0, :2], R_FEET[1, :2]
    assert float(wrench.support_share(r1, r1, r2)) == pytest.approx(1.0, abs=F32_TIGHT)
    assert float(wrench.support_share(r2, r1, r2)) == pytest.approx(0.0, abs=F32_TIGHT)
    assert float(wrench.support_share(0.5 * (r1 + r2), r1, r2)) == pytest.approx(0.5, abs=F32_TIGHT)
    # Offsets perpendicular to d do not change the share; beyond the feet it is clipped.
    perp = jnp.array([0.078, 0.15])  # ⟂ d = (−0.15, 0.078)
    assert float(wrench.support_share(0.5 * (r1 + r2) + 0.1 * perp, r1, r2)) == pytest.approx(0.5, abs=1e-5)
    assert float(wrench.support_share(r1 + (r1 - r2), r1, r2)) == 1.0
    assert float(wrench.support_share(r2 - (r1 - r2), r1, r2)) == 0.0
    # Smooth clip: close to the exact one, error ≤ log(2)/β at the ends.
    beta = 50.0
    for r in (r1, r2, 0.3 * r1 + 0.7 * r2):
        exact = float(wrench.support_share(r, r1, r2))
        smooth_s = float(wrench.support_share(r, r1, r2, sharpness=beta))
        assert abs(smooth_s - exact) <= np.log(2.0) / beta + F32_TIGHT
    # Coincident feet: finite.
    assert float(wrench.support_share(r1, r1, r1)) == 0.5


@pytest.mark.parametrize("sharpness", [None, 50.0])
def test_distribution_gradient_wrt_index_point_at_share_boundaries(sharpness):
    C = wrench.contact_map(R_FEET, R_COM)
    r1, r2 = R_FEET[0, :2], R_FEET[1, :2]

    def F_of(r_I):
        s = wrench.support_share(r_I, r1, r2, sharpness=sharpness)
        return wrench.distribute(C, wrench.double_support_weights(s), WRENCH)

    jac_fn = jax.jit(jax.jacrev(F_of))
    for r_I in (r1, r2, 0.5 * (r1 + r2)):
        jac = jac_fn(r_I)
        assert _finite(jac)
        if sharpness is not None:  # the smooth clip keeps a non-zero gradient at the ends
            assert float(jnp.max(jnp.abs(jac))) > 0.0
    # Gradient w.r.t. the feet and the CoM too (single support).
    g = jax.jit(jax.grad(lambda rf, rc: jnp.sum(wrench.distribute(
        wrench.contact_map(rf, rc), jnp.array([1.0, 0.0]), WRENCH) ** 2), argnums=(0, 1)))
    assert _finite(g(R_FEET, R_COM))


# ======================================================================================
# tasks (prioritised DLS)
# ======================================================================================

N_DOF = 25
ROWS = (12, 6, 3)


def _random_stack(seed, n=N_DOF, rows=ROWS, batch=()):
    """Gaussian task stack (NumPy RNG: eager jax.random would dominate the test time)."""
    rng = np.random.default_rng(seed)
    f32 = lambda *shape: jnp.asarray(rng.standard_normal(batch + shape), jnp.float32)
    Js = [f32(m, n) for m in rows]
    bs = [f32(m) for m in rows]
    return Js, bs, f32(n)


_solve = jax.jit(tasks.prioritized_solve, static_argnames=("gate_mode", "refine"))
_stacked = jax.jit(tasks.stacked_solve, static_argnames=("refine",))


def _stack_loss(Js, bs, xi):
    x = tasks.prioritized_solve([(J, b, 1.0) for J, b in zip(Js, bs)], xi)
    return jnp.sum(x ** 2), x


_stack_value_and_grad = jax.jit(jax.value_and_grad(_stack_loss, argnums=(0, 1), has_aux=True))
_stacked_grad = jax.jit(jax.grad(lambda Js, bs, xi: jnp.sum(tasks.stacked_solve(
    [(J, b, 1.0) for J, b in zip(Js, bs)], xi) ** 2)))
_pinv_grad = jax.jit(jax.grad(
    lambda J: jnp.sum(tasks.damped_pinv(J, jnp.sqrt(tasks.task_damping_sq(J))))))


def _np_pinv(A):
    return np.linalg.pinv(np.asarray(A, np.float64), rcond=1e-10)


def test_feasible_stack_equals_stacked_min_norm():
    Js, bs, xi = _random_stack(0)
    x = _solve([(J, b, 1.0) for J, b in zip(Js, bs)], xi)
    for J, b in zip(Js, bs):
        np.testing.assert_allclose(J @ x, b, atol=TASK_RTOL * float(jnp.linalg.norm(b)))
    S = np.concatenate([np.asarray(J, np.float64) for J in Js])
    b = np.concatenate([np.asarray(bk, np.float64) for bk in bs])
    Sp = _np_pinv(S)
    x_ref = Sp @ b + (np.eye(N_DOF) - Sp @ S) @ np.asarray(xi, np.float64)
    np.testing.assert_allclose(x, x_ref, atol=TASK_RTOL * np.linalg.norm(x_ref))
    x_st = _stacked([(J, b_, 1.0) for J, b_ in zip(Js, bs)], xi)
    np.testing.assert_allclose(x_st, x_ref, atol=TASK_RTOL * np.linalg.norm(x_ref))


def test_conflicting_lower_task_keeps_priority():
    Js, bs, xi = _random_stack(1, rows=(12, 6))
    J1, b1 = Js[0], bs[0]
    # Level 2 repeats 3 rows of level 1 with different targets (infeasible together).
    J2 = jnp.concatenate([J1[:3], Js[1][:3]])
    b2 = jnp.concatenate([b1[:3] + 1.0, bs[1][:3]])
    x = _solve([(J1, b1, 1.0), (J2, b2, 1.0)], xi)
    np.testing.assert_allclose(J1 @ x, b1, atol=TASK_RTOL * float(jnp.linalg.norm(b1)))
    # Level 2 in least squares over the solution set of level 1 (float64 reference).
    A1, A2 = np.asarray(J1, np.float64), np.asarray(J2, np.float64)
    P1 = _np_pinv(A1)
    N1 = np.eye(N_DOF) - P1 @ A1
    x1 = P1 @ np.asarray(b1, np.float64)
    A2N = A2 @ N1
    P2 = np.linalg.pinv(A2N, rcond=1e-6)  # the 3 repeated rows vanish after projection
    x2 = x1 + P2 @ (np.asarray(b2, np.float64) - A2 @ x1)
    x_ref = x2 + (N1 - P2 @ A2N) @ np.asarray(xi, np.float64)
    res2 = A2 @ np.asarray(x, np.float64) - np.asarray(b2, np.float64)
    res2_ref = A2 @ x_ref - np.asarray(b2, np.float64)
    # The least-squares objective of level 2 is attained ...
    assert np.linalg.norm(res2) == pytest.approx(np.linalg.norm(res2_ref), rel=TASK_RTOL)
    # ... and its residual is orthogonal to the freedom left by level 1 (optimality).
    assert np.linalg.norm(N1 @ A2.T @ res2) <= TASK_RTOL * np.linalg.norm(A2) * np.linalg.norm(res2)
    assert np.linalg.norm(res2[:3]) > 0.1  # the conflict is real
    np.testing.assert_allclose(x, x_ref, atol=CONFLICT_X_RTOL * np.linalg.norm(x_ref))


@pytest.mark.parametrize("mode", ["rows", "blend"])
def test_zero_gate_equals_dropping_the_level(mode):
    Js, bs, xi = _random_stack(2)
    full = [(J, b, 1.0) for J, b in zip(Js, bs)]
    x_gated = _solve(full[:2] + [(Js[2], bs[2], 0.0)], xi, gate_mode=mode)
    x_drop = _solve(full[:2], xi, gate_mode=mode)
    np.testing.assert_allclose(x_gated, x_drop, atol=GATE_DROP_ATOL)
    # g = 1 in both modes is the same solve.
    x_on = _solve(full, xi, gate_mode=mode)
    x_rows = _solve(full, xi, gate_mode="rows")
    np.testing.assert_allclose(x_on, x_rows, atol=GATE_DROP_ATOL)
    assert float(jnp.linalg.norm(x_on - x_drop)) > 1e-2  # the level does something


def test_gate_modes_for_intermediate_gates():
    """"blend" is affine in the gate of the last level; "rows" is already ~fully on at small g
    (the switch sits near g ≈ λ/σ, i.e. ~6τ before a logistic gate's nominal boundary)."""
    Js, bs, xi = _random_stack(5)
    sol = lambda g, mode: _solve([(Js[0], bs[0], 1.0), (Js[1], bs[1], 1.0), (Js[2], bs[2], g)],
                                 xi, gate_mode=mode)
    x0, x1 = sol(0.0, "blend"), sol(1.0, "blend")
    np.testing.assert_allclose(sol(0.3, "blend"), x0 + 0.3 * (x1 - x0), atol=GATE_DROP_ATOL * 10)
    frac = float(jnp.linalg.norm(sol(0.02, "rows") - x0) / jnp.linalg.norm(x1 - x0))
    assert frac > 0.9


@pytest.mark.parametrize("case", ["duplicate_rows", "zero_row", "zero_matrix"])
def test_rank_deficient_finite_value_and_gradient(case):
    Js, bs, xi = _random_stack(3)
    J1 = Js[0]
    if case == "duplicate_rows":
        J1 = jnp.concatenate([J1[:6], J1[:6]])
    elif case == "zero_row":
        J1 = J1.at[4].set(0.0)
    else:
        J1 = jnp.zeros_like(J1)
    Js = [J1] + Js[1:]
    Js[2] = Js[2].at[1].set(Js[2][0])  # another duplicate at the last level

    (val, x), grads = _stack_value_and_grad(Js, bs, xi)
    assert _finite(x) and _finite(val) and _finite(grads)
    assert _finite(_stacked_grad(Js, bs, xi))
    assert _finite(_pinv_grad(J1))


def test_jit_vmap_batch():
    Js, bs, xi = _random_stack(4, batch=(8,))
    gates = jnp.stack([jnp.ones(8), jnp.ones(8), jnp.linspace(0.0, 1.0, 8)], axis=1)

    @jax.jit
    def solve(Js, bs, xi, g):
        return tasks.prioritized_solve([(J, b, g[i]) for i, (J, b) in enumerate(zip(Js, bs))], xi)

    xb = jax.vmap(solve)(Js, bs, xi, gates)
    assert xb.shape == (8, N_DOF) and _finite(xb)
    for i in (0, 7):
        xi_one = solve([J[i] for J in Js], [b[i] for b in bs], xi[i], gates[i])
        np.testing.assert_allclose(xb[i], xi_one, atol=GATE_DROP_ATOL)


# ======================================================================================
# schedule
# ======================================================================================

T_TD_OBST = 0.761
T_TD_FLAT = 0.8


def _g(sched, t, t_td):
    return schedule.gains_at(sched, jnp.float32(t), jnp.float32(t_td))


def _check(gains, **expected):
    for name, val in expected.items():  # D_omega is (3,): every axis checked against val
        np.testing.assert_allclose(np.asarray(getattr(gains, name)), val, atol=1e-3, err_msg=name)


def test_obstacle_schedule_paper_numbers():
    s = schedule.paper_obstacle()
    _check(_g(s, 0.3, schedule.NO_TOUCHDOWN), K_X=100, K_oB=300, K_wB=50, raa_gate=0)
    _check(_g(s, 0.7, schedule.NO_TOUCHDOWN), K_X=100, K_oB=4, K_wB=4, raa_gate=0)
    _check(_g(s, 0.7, T_TD_OBST), K_X=100, K_oB=4, K_wB=4, raa_gate=0)
    _check(_g(s, 0.77, T_TD_OBST), K_X=1, K_oB=4, K_wB=4, raa_gate=1, D_omega=100, D_theta=100)
    _check(_g(s, 0.80, T_TD_OBST), raa_gate=0)
    # Halfway through post-impact II (0.791 + 0.25 s): smoothstep5(1/2) = 1/2.
    _check(_g(s, 1.041, T_TD_OBST), K_X=50.5, K_oB=152, K_wB=27, raa_gate=0)
    _check(_g(s, 1.4, T_TD_OBST), K_X=100, K_oB=300, K_wB=50, raa_gate=0)
    # Before touchdown the sentinel keeps the pre-impact gains, whatever t.
    _check(_g(s, 0.77, schedule.NO_TOUCHDOWN), K_X=100, K_oB=4, raa_gate=0)


def test_nodamping_and_flat_schedules():
    s = schedule.paper_obstacle_nodamping()
    _check(_g(s, 0.77, T_TD_OBST), K_X=1, K_oB=4, raa_gate=0)
    f = schedule.paper_flat()
    _check(_g(f, 0.3, schedule.NO_TOUCHDOWN), K_X=100, K_oB=300, K_wB=50)
    _check(_g(f, 0.7, schedule.NO_TOUCHDOWN), K_X=100, K_oB=4, K_wB=4)
    _check(_g(f, 0.81, T_TD_FLAT), K_X=100, raa_gate=0)
    _check(_g(f, 1.05, T_TD_FLAT), K_X=100, K_oB=152, K_wB=27, raa_gate=0)
    _check(_g(f, 1.4, T_TD_FLAT), K_X=100, K_oB=300, K_wB=50)


def _gain_sum(sched, t, t_td):
    g = schedule.gains_at(sched, t, t_td)
    return g.K_X + g.K_oB + g.K_wB + 100.0 * g.raa_gate + jnp.sum(g.D_omega) + g.D_theta


def test_schedule_gradient_matches_finite_difference():
    tau = 0.005
    base = dataclasses.replace(schedule.paper_obstacle(), tau=tau)
    t_td = jnp.float32(T_TD_OBST)
    f = jax.jit(lambda dd, t: schedule.gains_at(
        dataclasses.replace(base, damper_duration=dd), t, t_td).raa_gate)
    df = jax.jit(jax.grad(f))
    h = 1e-4
    for t in (0.788, 0.791, 0.794):  # around the window end t_td + 0.03
        fd = (float(f(0.03 + h, t)) - float(f(0.03 - h, t))) / (2 * h)
        ad = float(df(jnp.float32(0.03), jnp.float32(t)))
        assert ad > 1.0
        assert ad == pytest.approx(fd, rel=SCHED_FD_RTOL)
    # And through the whole Gains pytree w.r.t. every field at once.
    g = jax.grad(_gain_sum)(base, jnp.float32(0.792), t_td)
    fd = (float(_gain_sum(dataclasses.replace(base, damper_duration=0.03 + h), 0.792, t_td))
          - float(_gain_sum(dataclasses.replace(base, damper_duration=0.03 - h), 0.792, t_td))) / (2 * h)
    assert float(g.damper_duration) == pytest.approx(fd, rel=SCHED_FD_RTOL)


def test_per_axis_damper_gains_and_the_impact_gate():
    """D_ω,i = D_omega · a_i · s(v_td), s = 1 − α + α σ((v_td − v₀)/w): off (α = 0) it is the
    paper's D_ω on every axis whatever the impact speed; a zero axis factor is a zero gain on
    that axis only; α = 1 gives σ exactly (1/2 at v₀, the exact step at w = 0)."""
    s = schedule.paper_obstacle()
    for v in (0.0, 0.2, 1.0):
        np.testing.assert_array_equal(np.asarray(schedule.gains_at(s, 0.77, T_TD_OBST, v).D_omega), 100.0)
    s = dataclasses.replace(s, damper_axis_x=0.5, damper_axis_z=0.0)
    np.testing.assert_allclose(np.asarray(_g(s, 0.77, T_TD_OBST).D_omega), [50.0, 100.0, 0.0], rtol=1e-6)
    g = dataclasses.replace(s, impact_gating=1.0, impact_speed_center=0.3, impact_speed_width=0.05)
    np.testing.assert_allclose(float(schedule.impact_scale(g, 0.3)), 0.5, rtol=1e-6)
    np.testing.assert_allclose(float(schedule.impact_scale(g, 0.4)), 1.0 / (1.0 + math.exp(-2.0)), rtol=1e-6)
    half = dataclasses.replace(g, impact_gating=0.25)
    np.testing.assert_allclose(float(schedule.impact_scale(half, 0.3)), 0.75 + 0.25 * 0.5, rtol=1e-6)
    step = dataclasses.replace(g, impact_speed_width=0.0)
    assert float(schedule.impact_scale(step, 0.29)) == 0.0 and float(schedule.impact_scale(step, 0.3)) == 1.0
    np.testing.assert_allclose(np.asarray(schedule.gains_at(g, 0.77, T_TD_OBST, 0.3).D_omega),
                               [25.0, 50.0, 0.0], rtol=1e-6)


def test_impact_gate_gradient_matches_finite_differences():
    """∂D_ω,y/∂(v₀, w, α, a_y) by jax.grad against central differences (smooth: w > 0)."""
    base = dataclasses.replace(schedule.paper_obstacle(), impact_gating=0.7, impact_speed_center=0.3,
                               impact_speed_width=0.05, damper_axis_y=0.8)
    fields = ("impact_speed_center", "impact_speed_width", "impact_gating", "damper_axis_y")
    v_td = jnp.float32(0.33)

    def f(x):
        sc = dataclasses.replace(base, **dict(zip(fields, x)))
        return schedule.gains_at(sc, jnp.float32(0.77), jnp.float32(T_TD_OBST), v_td).D_omega[1]

    x0 = jnp.asarray([getattr(base, k) for k in fields], jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    ad = np.asarray(jax.grad(f)(x0))
    h = 1e-3
    for j in range(len(fields)):
        e = np.zeros(len(fields), np.float32)
        e[j] = h
        fd = (float(f(x0 + e)) - float(f(x0 - e))) / (2 * h)
        assert ad[j] == pytest.approx(fd, rel=SCHED_FD_RTOL, abs=1e-3), fields[j]
    assert np.all(np.abs(ad) > 1.0)  # every field moves the gain here


def test_schedule_gradients_nonzero_near_boundaries_when_smooth():
    s = dataclasses.replace(schedule.paper_obstacle(), tau=0.005)
    t_td = jnp.float32(T_TD_OBST)
    grad = jax.grad(_gain_sum)
    near = {  # field: a time near the boundary it moves
        "t_compliant": 0.652,
        "damper_delay": 0.762,
        "damper_duration": 0.790,
        "impact_duration": 0.85,
        "recovery_duration": 1.1,
        "tau": 0.652,
        "K_X_impact": 0.775,
        "D_omega": 0.3,
    }
    for field, t in near.items():
        g = grad(s, jnp.float32(t), t_td)
        assert _finite(g)
        assert abs(float(getattr(g, field))) > 1e-3, (field, g)


@pytest.mark.parametrize("tau", [0.0, 0.005])
def test_schedule_gradients_nan_free(tau):
    grad = jax.jit(jax.grad(_gain_sum))
    scheds = [schedule.paper_obstacle(), schedule.paper_flat(), schedule.paper_obstacle_nodamping()]
    for s in scheds:
        s = dataclasses.replace(s, tau=tau)
        for t_td in (T_TD_OBST, schedule.NO_TOUCHDOWN):
            # include exact boundaries: t_compliant, t_td, window end, ramp start/end
            for t in (0.0, 0.65, 0.761, 0.791, 1.041, 1.291, 2.5):
                g = grad(s, jnp.float32(t), jnp.float32(t_td))
                assert _finite(g), (s, t, t_td, g)
    # Degenerate lengths (zero durations) are NaN-free too.
    z = dataclasses.replace(schedule.paper_obstacle(), impact_duration=0.0, damper_duration=0.0,
                            recovery_duration=0.0, tau=tau)
    for t in (0.761, 0.8):
        assert _finite(grad(z, jnp.float32(t), jnp.float32(T_TD_OBST)))


def test_schedule_vmaps_over_fields():
    ds = jnp.linspace(0.01, 0.05, 5)
    scheds = jax.vmap(lambda d: dataclasses.replace(schedule.paper_obstacle(), damper_duration=d))(ds)
    gate = jax.vmap(lambda s: schedule.gains_at(s, jnp.float32(0.79), jnp.float32(T_TD_OBST)).raa_gate)(scheds)
    np.testing.assert_array_equal(gate, [0, 0, 1, 1, 1])


# Gauss-Jordan inverse of a damped, exactly rank-deficient G = AAᵀ + λ²I (duplicate row, λ² =
# 1e-6‖A‖_F², condition ~1e6, as a conflicting level gives) vs float64: measured 4e-6 relative
# (the unrolled Cholesky: 3e-3–7e-3 on the same matrices)
GJ_SINGULAR_RTOL = 1e-4


@pytest.mark.parametrize("m", [3, 6, 12])
def test_gauss_jordan_solve_of_a_damped_singular_system_matches_float64(m):
    from hoap2_mjx.controller import tasks as ctrl_tasks

    rng = np.random.default_rng(1)
    A = rng.normal(size=(m, 25)).astype(np.float32)
    A[-1] = A[0]
    G = A @ A.T + 1e-6 * np.sum(A * A) * np.eye(m, dtype=np.float32)
    R = rng.normal(size=(m, 4)).astype(np.float32)
    ref = np.linalg.solve(G.astype(np.float64), R.astype(np.float64))
    y = np.asarray(ctrl_tasks.chol_solve(jnp.asarray(G), jnp.asarray(R), "gauss_jordan"))
    assert np.abs(y - ref).max() <= GJ_SINGULAR_RTOL * np.abs(ref).max()


def test_solver_is_a_static_option_and_both_solvers_agree():
    """The Cholesky variant is `ControllerOptions.solver` (recorded with every result), not an
    environment variable read at import; "unrolled" and "xla" give the same solution (float32:
    both are Cholesky of the same SPD matrix, agreement to ~1e-5 relative at condition ~1e2)."""
    import inspect

    from hoap2_mjx import config
    from hoap2_mjx.controller import params as ctrl_params
    from hoap2_mjx.controller import tasks as ctrl_tasks

    assert "environ" not in inspect.getsource(ctrl_tasks)
    rng = np.random.default_rng(0)
    A = rng.standard_normal((6, 9)).astype(np.float32)
    G = jnp.asarray(A @ A.T + 0.1 * np.eye(6, dtype=np.float32))
    R = jnp.asarray(rng.standard_normal((6, 3)).astype(np.float32))
    y_u = ctrl_tasks.chol_solve(G, R, "unrolled")
    y_x = ctrl_tasks.chol_solve(G, R, "xla")
    y_g = ctrl_tasks.chol_solve(G, R, "gauss_jordan")
    np.testing.assert_allclose(np.asarray(y_u), np.asarray(y_x), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(y_g), np.asarray(y_x), rtol=1e-4, atol=1e-5)
    assert ctrl_params.ControllerOptions().solver == ctrl_tasks.DEFAULT_SOLVER
    with pytest.raises(ValueError, match="solver"):
        ctrl_params.ControllerOptions(solver="lapack")
    cfg = config.parse_config({"options": {"solver": "xla"}})
    assert cfg.options.solver == "xla" and cfg.spec().opts.solver == "xla"
    assert cfg.to_dict()["options"]["solver"] == "xla"


def test_solver_xla_is_refused_on_a_cpu_when_the_controller_is_traced(tmp_path, monkeypatch):
    """Two batched LAPACK calls at once hang XLA's CPU thread pool (jaxlib 0.10.2; measured: the
    bench at batch 64 with solver "xla", and two independent 26 × 26 Cholesky chains from a batch
    of 128): `tasks.check_solver_backend` refuses "xla" on a CPU, the controller calls it when it
    is traced, and the CLI ends with that one line and exit 2 before anything runs. The other
    solvers run anywhere, "xla" on a GPU."""
    from click.testing import CliRunner

    from hoap2_mjx import cli
    from hoap2_mjx.controller import tasks as ctrl_tasks

    for solver in ctrl_tasks.SOLVERS:
        ctrl_tasks.check_solver_backend(solver, "gpu")
        if solver != "xla":
            ctrl_tasks.check_solver_backend(solver, "cpu")
    with pytest.raises(ctrl_tasks.SolverUnavailable, match='options.solver = "xla"'):
        ctrl_tasks.check_solver_backend("xla", "cpu")
    assert issubclass(ctrl_tasks.SolverUnavailable, ValueError)

    cfg = tmp_path / "xla_solver.toml"
    cfg.write_text('[options]\nsolver = "xla"\n[sim]\nduration = 0.01\n')
    out = tmp_path / "out"
    res = CliRunner().invoke(cli.main, ["simulate", str(cfg), "--no-compare", "--no-snapshots", "--out", str(out)])
    if jax.default_backend() == "cpu":
        assert res.exit_code == 2, res.output
        assert 'options.solver = "xla" does not run on a CPU' in res.output
        assert "Traceback" not in res.output
        assert not (out / "summary.json").exists()
        # the bench refuses it before compiling anything (its bare step first)
        from hoap2_mjx.jobs import bench

        def no_compile(*_, **__):
            raise AssertionError("the bench compiled before refusing the solver")
        monkeypatch.setattr(bench, "bare_step_fn", no_compile)
        res = CliRunner().invoke(cli.main, ["bench", "--solver", "xla", "--steps", "2", "--repeats", "1",
                                            "--out", str(tmp_path / "bench")])
        assert res.exit_code == 2, res.output
        assert 'options.solver = "xla" does not run on a CPU' in res.output
