"""Gain schedule as data (seed Tables 1–2; DESIGN §2, §6.5, §6.12).

Phases (t absolute, t_td the latched, *detected* touchdown time):

  pre-touchdown      K_X = K_X_pre;  (K_oB, K_ωB) = stiff, → swing at t_compliant
  post-impact I      [t_td, t_td + impact_duration): K_X_impact, K_oB/K_ωB_impact
  post-impact II     quintic ramp over recovery_duration from the post-impact-I values to
                     the final values, then final
  RAA damper window  [t_td + damper_delay, t_td + damper_delay + Δ(v_td)),
                     raa_gate = damper_gain · window (separate from the gain phases;
                     `damper_window`, also the window the diagnostics measure over); Δ =
                     damper_duration, or scheduled on the latched impact speed between a
                     soft-impact length and it (`damper_duration_at`; off by default)
  RAA damper gain    D_ω,i = D_omega · a_i · s(v_td), i ∈ {x, y, z} (world axes, eq. 28):
                     a = (damper_axis_x, damper_axis_y, damper_axis_z) the per-axis factors (a
                     zero factor keeps the row, asking Δω̇_i = 0: no damping, not no task;
                     removing a row is the static ``options.raa_axes``), and the impact gate
                     s(v_td) = 1 − α + α·σ((v_td − v₀)/w), α = impact_gating, v₀ =
                     impact_speed_center, w = impact_speed_width, v_td the swing sole's
                     downward speed latched at its first contact (`impact_scale`). α = 0 (the
                     default) is s ≡ 1: the paper's schedule.

  K(t) = (1 − γ_td) K_pre(t) + γ_td · ramp(t, t_td + impact_duration, recovery_duration,
                                           K_impact, K_final),
  K_pre(t) = K_stiff + (K_swing − K_stiff) γ_c,   γ_td = gate(t, t_td, τ),
  γ_c = gate(t, t_compliant, τ).

All boundaries go through ``smooth.gate`` / ``smooth.ramp``: τ = 0 is exact (and the
default); with τ > 0 every field, phase lengths included, has a non-zero gradient near its
boundary. Before touchdown pass t_td = NO_TOUCHDOWN (a finite far-future sentinel, so the
gates are 0 with zero gradient; never inf, which would give inf·0 = NaN in gradients).
Each field's unit and meaning are its metadata (`hoap2_mjx.fields.documented`).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from hoap2_mjx.fields import documented
from hoap2_mjx.controller import smooth

ArrayLike = jax.typing.ArrayLike
Array = jax.Array

NO_TOUCHDOWN: float = 1e3  # sentinel t_td before touchdown [s]: far beyond any horizon


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GainSchedule:
    """Float-only schedule (a pytree: grad / vmap / optax apply). Defaults: Table 2 with damping."""

    K_X_pre: float = documented(100.0, '1/s', 'DCM gain K_X before touchdown')
    K_oB_stiff: float = documented(300.0, '1/s²', 'base orientation gain K_oB before t_compliant')
    K_wB_stiff: float = documented(50.0, '1/s', 'base angular velocity gain K_ωB before t_compliant')
    t_compliant: float = documented(0.65, 's',
        'absolute time the base turns compliant (swing II; T_step/2 after the step start)')
    K_oB_swing: float = documented(4.0, '1/s²', 'K_oB from t_compliant to touchdown')
    K_wB_swing: float = documented(4.0, '1/s', 'K_ωB from t_compliant to touchdown')
    impact_duration: float = documented(0.03, 's',
        'post-impact I length from the detected touchdown')
    K_X_impact: float = documented(1.0, '1/s', 'K_X in post-impact I (start of the post-impact II ramp)')
    K_oB_impact: float = documented(4.0, '1/s²', 'K_oB in post-impact I (start of the ramp)')
    K_wB_impact: float = documented(4.0, '1/s', 'K_ωB in post-impact I (start of the ramp)')
    damper_delay: float = documented(0.0, 's',
        'RAA damper window start after the detected touchdown')
    damper_duration: float = documented(0.03, 's', 'RAA damper window length')
    D_omega: float = documented(100.0, '1/s', 'RAA angular-velocity damping D_ω (eq. 28)')
    damper_gain: float = documented(1.0, '-',
        'RAA level gate in the window: 0 = damper off, 1 = on')
    damper_axis_x: float = documented(1.0, '-',
        'factor of D_ω about world x (roll): D_ω,x = D_ω·a_x·s(v_td)')
    damper_axis_y: float = documented(1.0, '-',
        'factor of D_ω about world y (pitch)')
    damper_axis_z: float = documented(1.0, '-',
        'factor of D_ω about world z (yaw); 0 keeps the row undamped (options.raa_axes '
        'removes it)')
    impact_gating: float = documented(0.0, '-',
        'weight α of the impact gate s(v_td) = 1 − α + α·σ((v_td − v₀)/w); 0 = off (s = 1)')
    impact_speed_center: float = documented(0.3, 'm/s',
        "v₀: the swing sole's impact speed at which the gate is half open")
    impact_speed_width: float = documented(0.05, 'm/s',
        "w: the gate's width; 0 = exact step at v₀")
    height_gating: float = documented(0.0, '-',
        'weight α_h of the contact-height gate s_h(Δz) = 1 − α_h + α_h·σ((Δz − h₀)/w_h) on the RAA level (the damper removed where closed); 0 = off')
    contact_height_center: float = documented(0.005, 'm',
        "h₀: the swing sole's contact height above the planned landing at which the gate is half open")
    contact_height_width: float = documented(0.002, 'm', "w_h: the height gate's width; 0 = exact step at h₀")
    # The damper window scheduled on the impact (damper_duration_at): the latched impact speed
    # v_td sets how long the damper acts. Measured on the future-work map: the short windows that
    # tuning over the distribution chose (7-12 ms) rescue the softer landings and break the
    # hardest impacts (~1.5 m/s, the fastest descent), where the paper's 30 ms holds them.
    soft_damper_duration: float = documented(0.03, 's',
        "Δ_s: the damper window's length after a soft impact (v_td well below v_w)")
    window_impact_gating: float = documented(0.0, '-',
        'weight α_w of the impact schedule of the window: Δ(v_td) = Δ + α_w·(1 − σ((v_td − v_w)/w_w))·(Δ_s − Δ); 0 = off (Δ after every impact)')
    window_impact_center: float = documented(1.0, 'm/s',
        'v_w: the impact speed half way between the soft window Δ_s and damper_duration Δ')
    window_impact_width: float = documented(0.1, 'm/s', "w_w: the window schedule's width; 0 = exact step at v_w")
    # Late contact (a step down: the floor is lower than planned). Off (0) is the paper's
    # controller: past the planned touchdown the swing reference rests at the goal. On: it keeps
    # descending at this speed, at most late_descent_depth below the goal, until the detector
    # latches a touchdown (the timed switch waits for it: touchdown.fallback is counted from the
    # end of the late descent). It acts before the latch (controller.tunable.PRE_TOUCHDOWN_FIELDS).
    late_descent_speed: float = documented(0.0, 'm/s',
        'past the planned touchdown, the swing keeps descending at this speed until contact (0 = off: the paper)')
    late_descent_depth: float = documented(0.05, 'm',
        'the deepest the late descent goes below the planned landing height')
    # The swing's approach (controller.swing.swing_reference). The paper: x, y move over the
    # whole step while z rises over T_rise = T_step − T_d, so with a fast descent (a long, slow
    # rise) the sole reaches an obstacle's rear face before it has climbed above it: the map's
    # "toe trips" are such contacts during the rise (measured: the sole tracks its reference to
    # < 0.3 mm there). κ > 0 holds x, y at the start for κ·T_rise while the sole climbs; λ > 0
    # brings x, y to the goal λ·T_d early (the last part of the descent vertical). Both act
    # before the latch (PRE_TOUCHDOWN_FIELDS); 0 is the paper's swing, bitwise.
    approach_lead: float = documented(0.0, '-',
        'λ: the fraction of the descent for which the swing sole comes straight down (x, y already at the goal; 0 = the paper)')
    approach_delay: float = documented(0.0, '-',
        'κ: the fraction of the rise for which x, y wait at the start while the sole climbs (0 = the paper)')
    # κ scheduled on the planned descent T_d, which the controller knows before the step starts
    # (approach_delay_at): measured on the future-work map, a delay costs every region at the
    # fastest descents (the compressed x, y land hard) and rescues obstacles at 0.08-0.12 s.
    approach_descent_gating: float = documented(0.0, '-',
        'weight α_d of the descent gate on κ: κ·(1 − α_d + α_d·σ((T_d − T₀)/w_d)); 0 = off (κ for every descent)')
    approach_descent_center: float = documented(0.07, 's',
        'T₀: the planned descent time at which the descent gate on κ is half open')
    approach_descent_width: float = documented(0.005, 's', "w_d: the descent gate's width; 0 = exact step at T₀")
    # Clearance first (swing.swing_reference's rise cap T_c): the climb to the apex takes at most
    # T_c and the sole then holds the apex until the planned descent, so with a fast descent (a
    # long rise) the sole is high before it reaches an obstacle's rear face, while x, y and the
    # descent, hence the landing, stay the paper's. Acts before the latch (PRE_TOUCHDOWN_FIELDS).
    rise_cap: float = documented(0.0, 's',
        'T_c: the longest the swing sole takes to climb to the apex (0 = off: over the whole rise, the paper)')
    recovery_duration: float = documented(0.5, 's',
        'post-impact II quintic ramp length')
    K_X_final: float = documented(100.0, '1/s', 'K_X after the ramp')
    K_oB_final: float = documented(300.0, '1/s²', 'K_oB after the ramp')
    K_wB_final: float = documented(50.0, '1/s', 'K_ωB after the ramp')
    D_theta: float = documented(100.0, '1/s', 'joint velocity damping D_θ of the null space (eq. 30)')
    tau: float = documented(0.0, 's',
        'phase gate temperature; 0 = exact phase boundaries')


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Gains:
    """Gains at one instant: scalars, D_omega (3,) per world axis. raa_gate ∈ [0, 1] is the
    gate of the RAA task level."""

    K_X: Array
    K_oB: Array
    K_wB: Array
    raa_gate: Array
    D_omega: Array  # (3,) D_ω,i = D_omega · a_i · s(v_td) [1/s]
    D_theta: Array


def paper_obstacle() -> GainSchedule:
    """Table 2 (obstacle, RAA damper on for 30 ms after touchdown)."""
    return GainSchedule()


def paper_obstacle_nodamping() -> GainSchedule:
    """Table 2 gains with the damper off (damper_gain = 0)."""
    return dataclasses.replace(GainSchedule(), damper_gain=0.0)


def paper_flat() -> GainSchedule:
    """Table 1 (flat floor): K_X = 100 throughout, no post-impact I, no damper,
    K_oB/K_ωB ramp 4→300 / 4→50 over 0.5 s from touchdown."""
    return dataclasses.replace(
        GainSchedule(), impact_duration=0.0, K_X_impact=100.0, damper_gain=0.0)


def damper_window(schedule: GainSchedule, t: ArrayLike, t_td: ArrayLike, tau: ArrayLike,
                  v_td: ArrayLike = 0.0) -> Array:
    """The RAA window w(t) = gate(t, t₀, τ)·(1 − gate(t, t₀ + Δ, τ)), t₀ = t_td + damper_delay,
    Δ = damper_duration_at(v_td): the exact indicator of [t₀, t₀ + Δ) at τ = 0; 0 before
    touchdown (t_td = NO_TOUCHDOWN). Not scaled by damper_gain (the diagnostics measure a run
    without the damper over the same interval)."""
    t0 = t_td + schedule.damper_delay
    return smooth.window(t, t0, t0 + damper_duration_at(schedule, v_td), tau)


def damper_duration_at(schedule: GainSchedule, v_td: ArrayLike) -> Array:
    """Δ(v_td) = Δ + α_w·(1 − σ((v_td − v_w)/w_w))·(Δ_s − Δ): the damper window's length after an
    impact at the latched downward sole speed v_td [m/s]; Δ_s after a soft impact, Δ =
    damper_duration after a hard one. α_w = 0 is Δ exactly (the paper's window)."""
    soft = 1.0 - smooth.gate(v_td, schedule.window_impact_center, schedule.window_impact_width)
    return schedule.damper_duration + schedule.window_impact_gating * soft * (
        schedule.soft_damper_duration - schedule.damper_duration)


def weighted_gate(weight: ArrayLike, x: ArrayLike, center: ArrayLike, width: ArrayLike) -> Array:
    """1 − α + α·σ((x − x₀)/w) ∈ [1 − α, 1]: a gate of weight α on a latched reading x; w ≤ 0 is
    the exact step 1[x ≥ x₀] (smooth.gate); α = 0 gives 1 exactly. Differentiable in α, x₀, w > 0."""
    return 1.0 - weight + weight * smooth.gate(x, center, width)


def impact_scale(schedule: GainSchedule, v_td: ArrayLike) -> Array:
    """s(v_td) = 1 − α + α·σ((v_td − v₀)/w) ∈ [1 − α, 1]: the damper gain's impact gate
    (module docstring). v_td [m/s] ≥ 0 the latched downward speed of the swing sole."""
    return weighted_gate(schedule.impact_gating, v_td, schedule.impact_speed_center, schedule.impact_speed_width)


def height_scale(schedule: GainSchedule, dz_td: ArrayLike) -> Array:
    """s_h(Δz) = 1 − α_h + α_h·σ((Δz − h₀)/w_h) ∈ [1 − α_h, 1]: the damper gain's contact-height
    gate. Δz [m] the latched height of the swing sole's first contact above the planned landing
    (touchdown.contact_height): the damper fires where the foot met something above the plan
    (an obstacle), not on the planned floor or below it. It scales the RAA level's gate, not D_ω:
    a closed gate removes the damper (as damper_gain = 0: DESIGN §6.2), where D_ω = 0 would hold
    Δω̇ = 0 and lock the arms (measured on the step-down map: 0 % survival of step downs with
    the gate on D_ω, against 56 % with the damper removed). α_h = 0 (default): s_h = 1 exactly."""
    return weighted_gate(schedule.height_gating, dz_td, schedule.contact_height_center,
                         schedule.contact_height_width)


def approach_delay_at(schedule: GainSchedule, descent: ArrayLike) -> Array:
    """κ_eff = κ·(1 − α_d + α_d·σ((T_d − T₀)/w_d)): the swing's approach delay scheduled on the
    planned descent time T_d [s] (controller.step.descent), known before the step starts. A fast
    descent (a long rise) is where the paper's swing trips on an obstacle's face, but also where
    compressing x, y lands hardest; α_d = 1 with T₀ between them keeps κ off below T₀.
    α_d = 0 (default): κ exactly (weighted_gate gives 1)."""
    return schedule.approach_delay * weighted_gate(schedule.approach_descent_gating, descent,
                                                   schedule.approach_descent_center,
                                                   schedule.approach_descent_width)


def damper_gains(schedule: GainSchedule, v_td: ArrayLike) -> Array:
    """(3,) D_ω,i = D_omega · a_i · s(v_td) [1/s] about world x, y, z."""
    axes = jnp.stack(jnp.broadcast_arrays(
        schedule.damper_axis_x, schedule.damper_axis_y, schedule.damper_axis_z))
    return schedule.D_omega * axes * impact_scale(schedule, v_td)


def gains_at(schedule: GainSchedule, t: ArrayLike, t_td: ArrayLike, v_td: ArrayLike = 0.0,
             dz_td: ArrayLike = 0.0) -> Gains:
    """Evaluate the schedule at absolute time t given the latched touchdown time t_td.

    Args:
      schedule: a ``GainSchedule``.  t: () [s].  t_td: () detected touchdown [s], or
      ``NO_TOUCHDOWN`` before touchdown (apply ``jax.lax.stop_gradient`` to a detected t_td,
      DESIGN §6.5).  v_td: () the latched impact speed [m/s] (``impact_scale``, ``damper_duration_at``;
      it matters only with impact_gating > 0 or window_impact_gating > 0; 0 before the first
      contact). dz_td: () the latched contact height
      above the plan [m] (``height_scale``; it matters only with height_gating > 0).
    Returns:
      ``Gains`` of scalars, D_omega (3,).
    """
    sc = schedule
    tau = sc.tau
    g_td = smooth.gate(t, t_td, tau)
    g_c = smooth.gate(t, sc.t_compliant, tau)
    t_rec = t_td + sc.impact_duration

    def phase_value(stiff, swing, impact, final):
        pre = stiff + (swing - stiff) * g_c
        post = smooth.ramp(t, t_rec, sc.recovery_duration, impact, final)
        return pre + (post - pre) * g_td

    K_X = phase_value(sc.K_X_pre, sc.K_X_pre, sc.K_X_impact, sc.K_X_final)
    K_oB = phase_value(sc.K_oB_stiff, sc.K_oB_swing, sc.K_oB_impact, sc.K_oB_final)
    K_wB = phase_value(sc.K_wB_stiff, sc.K_wB_swing, sc.K_wB_impact, sc.K_wB_final)
    raa_gate = sc.damper_gain * damper_window(sc, t, t_td, tau, v_td) * height_scale(sc, dz_td)
    one = jnp.ones_like(jnp.asarray(raa_gate))
    return Gains(K_X=K_X * one, K_oB=K_oB * one, K_wB=K_wB * one, raa_gate=raa_gate,
                 D_omega=damper_gains(sc, v_td) * one, D_theta=sc.D_theta * one)
