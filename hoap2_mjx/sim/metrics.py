"""Fall criterion, survival and per-rollout metrics (DESIGN §6.6, §6.13).

Thresholds live in one frozen block (`FallCriteria`), are written next to every result and are
never tuned to get an answer. Metrics accumulate in the scan carry (`MetricsAcc` in every
rollout, `FullAcc` in a full one: `OUTPUTS`); `rollout.summarize` turns the accumulators and the
final state into `Metrics`, a flat dict of per-rollout values that names what a read of an
absent metric misses (`MetricAbsent`).
"""

from __future__ import annotations

import dataclasses
import enum

import jax
import jax.numpy as jnp
from hoap2_mjx.fields import documented

Array = jax.Array


class Cause(enum.IntEnum):
    """Failure cause of a rollout (first one wins)."""

    NONE = 0
    TORSO_LOW = 1  # torso below height_ratio × its initial height
    TILT = 2  # torso tilted past max_tilt
    BODY_CONTACT = 3  # knee / hand / head / torso corner within clearance of the ground
    FLIGHT = 4  # both soles unloaded for longer than max_flight after touchdown
    DIVERGED = 5  # NaN/Inf in the state
    NOT_SETTLED = 6  # no fall, but not at rest with the DCM inside the support at the end
    BLOWUP = 7  # a magnitude no physical HOAP-2 reaches (`FallCriteria.blowup_*`): non-physical


class FallMode(enum.IntEnum):
    """What happened to a rollout, from its events (`fall_mode`; the criterion is `Cause`).

    Every rollout gets one: NONE (survived), BLOWUP (numerical: NaN/Inf or a `blowup_*` magnitude,
    the state is non-physical from that step on), TOE_TRIP (the swing sole's first contact was on
    a side face of the obstacle), STEPPED_OFF (an obstacle is there and the swing sole's first
    contact was beside it, or the sole was no longer over its top when the robot fell), SWING_FALL
    (fell before any swing-sole contact), LANDING_FALL (fell after landing on the top face, or on
    the flat floor), NOT_SETTLED (no fall, but not at rest with the DCM inside the support at the
    end)."""

    NONE = 0
    BLOWUP = 1
    TOE_TRIP = 2
    STEPPED_OFF = 3
    SWING_FALL = 4
    LANDING_FALL = 5
    NOT_SETTLED = 6


FALL_MODE_NAMES = tuple(m.name.lower() for m in FallMode)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FallCriteria:
    """height_ratio: torso height fraction of its initial height; max_tilt_deg: torso tilt;
    clearance [m]: fall-site distance to the ground below it; max_flight [s]: both soles
    unloaded after touchdown; unloaded_force [N]: "unloaded" threshold; final_speed [m/s]:
    ‖ṙ_C‖ bound at the end; (the DCM must also be inside the support polygon at the end)."""

    height_ratio: float = documented(0.6, '-',
        'fall if the torso is below this fraction of its initial height')
    max_tilt_deg: float = documented(45.0, 'deg', 'fall if the torso tilts more than this')
    clearance: float = documented(0.01, 'm', 'fall if a non-foot site comes this close to the ground')
    max_flight: float = documented(0.05, 's', 'fall if both soles stay unloaded this long after touchdown')
    unloaded_force: float = documented(2.0, 'N', 'normal force below which a sole counts as unloaded')
    final_speed: float = documented(0.05, 'm/s', 'CoM speed bound at the end (settled)')
    # the numerical blow-up check (Cause.BLOWUP): magnitudes no physical HOAP-2 reaches; a state
    # past one is marked non-physical (like a NaN), never counted as a fall of the robot
    blowup_joint_speed: float = documented(1000.0, 'rad/s',
        'blow-up (non-physical) if a joint turns faster than this: 1 rad per 1 ms step, motion '
        'the integrator no longer resolves (the servos: about 6 rad/s; a chaotic but finite '
        'arm swing of the unlimited plant reaches about 100)')
    blowup_torque: float = documented(1.0e4, 'N m',
        'blow-up (non-physical) if a joint torque exceeds this in magnitude (the robot\'s '
        'weight times its height: about 15 N m; impacts peak below 100 N m)')
    blowup_torso_z: float = documented(0.0, 'm',
        'blow-up (non-physical) if the torso origin is below this height (the floor)')

    @property
    def cos_max_tilt(self):
        """cos max_tilt: the tilt criterion on the torso's R_zz (fallen below it)."""
        return jnp.cos(jnp.deg2rad(self.max_tilt_deg))

    def fall_height(self, torso_z0):
        """Torso height of the height criterion, height_ratio × z₀ (fallen below it)."""
        return self.height_ratio * torso_z0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MetricsAcc:
    """What every rollout accumulates (both `OUTPUTS`): the fall and the |l_C| peaks."""

    fallen: Array  # bool
    t_fall: Array
    cause: Array  # int32 Cause
    flight_time: Array
    peak_lC: Array  # max |l_C| after touchdown
    peak_lC_pre: Array  # max |l_C| before touchdown
    contact_at_fall: Array  # bool: the swing sole had touched something when the fall fired
    off_obstacle_at_fall: Array  # bool: an obstacle is there and the swing sole was not over its top


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FullAcc:
    """What only a full rollout (outputs = "full") accumulates: margins, effort, slip, force."""

    min_cop_margin: Array  # min over loaded steps of the whole-body CoP margin [m]
    sat_sum: Array  # Σ fraction of saturated joints
    n_steps: Array
    max_joint_speed: Array
    range_violation_steps: Array
    max_swing_slip: Array  # horizontal speed of the loaded swing sole after touchdown
    peak_force: Array  # peak swing-sole normal force in the first 10 ms after touchdown


def init_acc(dtype=jnp.float32) -> MetricsAcc:
    z = jnp.zeros((), dtype)
    f = jnp.zeros((), bool)
    return MetricsAcc(fallen=f, t_fall=jnp.full((), jnp.inf, dtype),
                      cause=jnp.zeros((), jnp.int32), flight_time=z, peak_lC=z, peak_lC_pre=z,
                      contact_at_fall=f, off_obstacle_at_fall=f)


def init_full_acc(dtype=jnp.float32) -> FullAcc:
    z = jnp.zeros((), dtype)
    return FullAcc(min_cop_margin=jnp.full((), jnp.inf, dtype), sat_sum=z, n_steps=z,
                   max_joint_speed=z, range_violation_steps=z, max_swing_slip=z, peak_force=z)


def blown_up(fc: FallCriteria, *, joint_speed: Array, torque: Array, torso_z: Array) -> Array:
    """The magnitude check of a numerical blow-up (bool): max_i |θ̇_i| > blowup_joint_speed, or
    max_i |τ_i| > blowup_torque, or torso z < blowup_torso_z. NaN compares False here: a
    NaN is `finite`'s (Cause.DIVERGED)."""
    return ((jnp.max(jnp.abs(joint_speed)) > fc.blowup_joint_speed)
            | (jnp.max(jnp.abs(torque)) > fc.blowup_torque) | (torso_z < fc.blowup_torso_z))


def fall_cause(fc: FallCriteria, torso_z: Array, torso_z0: Array, torso_Rzz: Array,
               site_clear: Array, flight_time: Array, finite: Array,
               blowup: Array | bool = False) -> Array:
    """Cause code of a fall at this step (Cause.NONE if none), first criterion wins (NaN/Inf,
    then the blow-up magnitudes `blown_up`, then the margins); the margin criteria are
    `fall_margins` < 0."""
    margin = fall_margins(fc, torso_z=torso_z, torso_z0=torso_z0, torso_Rzz=torso_Rzz,
                          site_clear=site_clear)
    conds = [~finite, jnp.asarray(blowup), *(margin[i] < 0 for i in range(len(MARGIN_CAUSES))),
             flight_time > fc.max_flight]
    codes = [Cause.DIVERGED, Cause.BLOWUP, *MARGIN_CAUSES, Cause.FLIGHT]
    cause = jnp.int32(Cause.NONE)
    for cond, code in zip(reversed(conds), reversed(codes)):
        cause = jnp.where(cond, jnp.int32(code), cause)
    return cause


def update_acc(acc: MetricsAcc, fc: FallCriteria, *, t, dt, cause_now, touched, foot_force,
               l_C_norm, contact=False, off_obstacle=False) -> MetricsAcc:
    """Accumulate one step (after a fall the accumulator freezes). contact / off_obstacle: the
    swing sole's first contact has happened / an obstacle is there and the swing sole is not over
    its top, at this step (latched at the fall, for `fall_mode`)."""
    alive = ~acc.fallen
    new_fall = alive & (cause_now != Cause.NONE)
    both_unloaded = jnp.all(foot_force < fc.unloaded_force)
    flight = jnp.where(touched & both_unloaded, acc.flight_time + dt, 0.0)
    upd = lambda new, old: jnp.where(alive, new, old)
    return MetricsAcc(
        fallen=acc.fallen | new_fall,
        t_fall=jnp.where(new_fall, t, acc.t_fall),
        cause=jnp.where(new_fall, cause_now, acc.cause),
        flight_time=flight,
        peak_lC=upd(jnp.where(touched, jnp.maximum(acc.peak_lC, l_C_norm), acc.peak_lC), acc.peak_lC),
        peak_lC_pre=upd(jnp.where(touched, acc.peak_lC_pre, jnp.maximum(acc.peak_lC_pre, l_C_norm)),
                        acc.peak_lC_pre),
        contact_at_fall=jnp.where(new_fall, contact, acc.contact_at_fall),
        off_obstacle_at_fall=jnp.where(new_fall, off_obstacle, acc.off_obstacle_at_fall),
    )


def fall_mode(*, cause, fallen, contact_at_fall, off_obstacle_at_fall, impact_side,
              impact_on_obstacle, obstacle) -> Array:
    """`FallMode` code of a rollout from its final cause and impact record (first rule wins):
    NaN/Inf or blow-up → BLOWUP; no fall → NONE or NOT_SETTLED (by `cause`); a fall after a
    first contact on the obstacle's side → TOE_TRIP; with an obstacle, a first contact beside it
    or the sole off its top at the fall → STEPPED_OFF; before any swing-sole contact →
    SWING_FALL; otherwise LANDING_FALL. `obstacle`: an obstacle above the floor (height > 0)."""
    blow = (cause == Cause.DIVERGED) | (cause == Cause.BLOWUP)
    stepped_off = obstacle & contact_at_fall & (~impact_on_obstacle | off_obstacle_at_fall)
    fell = jnp.where(contact_at_fall & impact_side, FallMode.TOE_TRIP,
                     jnp.where(stepped_off, FallMode.STEPPED_OFF,
                               jnp.where(contact_at_fall, FallMode.LANDING_FALL, FallMode.SWING_FALL)))
    alive = jnp.where(cause == Cause.NOT_SETTLED, FallMode.NOT_SETTLED, FallMode.NONE)
    return jnp.where(blow, FallMode.BLOWUP, jnp.where(fallen, fell, alive)).astype(jnp.int32)


def update_full_acc(fa: FullAcc, fc: FallCriteria, *, alive, t, touched, t_td, foot_force, cop_margin,
                    sat_frac, joint_speed, range_violation, swing_slip) -> FullAcc:
    """Accumulate one step while `alive` (not fallen before this step); frozen after a fall,
    the step count included."""
    loaded = jnp.any(foot_force > fc.unloaded_force)
    upd = lambda new, old: jnp.where(alive, new, old)
    early = touched & (t < t_td + 0.01)
    return FullAcc(
        min_cop_margin=upd(jnp.where(loaded, jnp.minimum(fa.min_cop_margin, cop_margin),
                                     fa.min_cop_margin), fa.min_cop_margin),
        sat_sum=fa.sat_sum + jnp.where(alive, sat_frac, 0.0),
        n_steps=fa.n_steps + jnp.where(alive, 1.0, 0.0),
        max_joint_speed=upd(jnp.maximum(fa.max_joint_speed, joint_speed), fa.max_joint_speed),
        range_violation_steps=fa.range_violation_steps + jnp.where(alive & range_violation, 1.0, 0.0),
        max_swing_slip=upd(jnp.maximum(fa.max_swing_slip, swing_slip), fa.max_swing_slip),
        peak_force=upd(jnp.where(early, jnp.maximum(fa.peak_force, foot_force[1]), fa.peak_force),
                       fa.peak_force),
    )


# --------------------------------------------------------------------------- outputs

# RolloutSpec.outputs: what a rollout computes and `rollout.summarize` returns
OUTPUTS = ("full", "survival")
# the metrics of outputs = "survival" (a full rollout returns these and more): survival and its
# end-of-run settle check, the fall, the touchdown detector, the impact, the |l_C| peaks
SURVIVAL_METRICS = ("survived", "fallen", "diverged", "blowup", "cause", "fall_mode", "t_fall", "t_td", "touched",
                    "timed_switch", "impact_speed", "impact_vz", "contact_height", "impact_on_obstacle", "impact_side",
                    "peak_lC", "peak_lC_pre", "final_dcm_margin", "final_com_speed")


class MetricAbsent(KeyError):
    """A metric read from a rollout whose RolloutSpec.outputs does not compute it."""

    def __str__(self):
        return str(self.args[0])


class Metrics(dict):
    """Per-rollout metrics (a dict, and a pytree: jit / vmap return it) that know the
    RolloutSpec.outputs they came from: reading a metric those outputs do not compute raises
    `MetricAbsent` naming the metric and the outputs (`in` and `.get` behave as for a dict)."""

    def __init__(self, values, outputs: str):
        super().__init__(values)
        self.outputs = outputs

    def __missing__(self, key):
        if self.outputs == "full":
            raise MetricAbsent(f"metric {key!r} is not a rollout metric; the metrics are "
                               f"{', '.join(sorted(self))}")
        raise MetricAbsent(f"metric {key!r} is not computed by a rollout with "
                           f"RolloutSpec(outputs={self.outputs!r}), which computes "
                           f"{', '.join(sorted(self))}; RolloutSpec(outputs='full') computes every metric")

    def __reduce__(self):  # pickling keeps the outputs
        return (Metrics, (dict(self), self.outputs))


jax.tree_util.register_pytree_node(
    Metrics, lambda m: (tuple(m[k] for k in sorted(m)), (tuple(sorted(m)), m.outputs)),
    lambda aux, leaves: Metrics(dict(zip(aux[0], leaves)), aux[1]))


# Smooth surrogate terms (time integrals, accumulated in the scan carry; never the binary
# survival). Each is ≥ 0, differentiable, and grows as the robot approaches a fall criterion.
SMOOTH_TERMS = ("tilt", "height", "lC_post", "dcm_err", "cop", "torque", "arm")
COST_TERMS = SMOOTH_TERMS + ("fall",)  # + the terminal fall penalty (`fall_penalty`, once per fall)
# Terminal viability terms of the truncated loss (`terminal_terms`; RolloutSpec.loss_cut > 0): the
# state at H = t_td + cut, read as how far it is from a state the controller recovers from.
TERMINAL_TERMS = ("capture", "lC_end", "tilt_end", "tilt_rate_end")
LOSS_TERMS = COST_TERMS + TERMINAL_TERMS  # every weight of [weights]: metric cost_<term>
# Reference sizes q_ref of the terminal terms (x = (q / q_ref)², term = x / (1 + x) = 1/2 at q_ref):
CAPTURE_REF = 0.01     # m: the DCM 1 cm outside the support polygon of the loaded soles
LC_END_REF = 0.1       # kg m²/s: |l_C| of the order of the impact's peak (0.1-0.2 at the paper's point)
TILT_END_REF = 0.25    # (1 − R_zz)/(1 − cos max_tilt): a tilt of about half the fall criterion's angle
TILT_RATE_END_REF = 1.0  # rad/s: horizontal torso angular speed; at 1 rad/s 22° are lost in 0.4 s
SOFT_COP_SCALE = 0.005  # m: softplus width of the CoP-margin penalty
# fall causes whose criterion is a continuous margin of the state (`fall_margins` order); the
# others (flight time, divergence) have no crossing to interpolate
MARGIN_CAUSES = (Cause.TORSO_LOW, Cause.TILT, Cause.BODY_CONTACT)


def fall_margins(fc: FallCriteria, *, torso_z, torso_z0, torso_Rzz, site_clear) -> Array:
    """(3,) signed distances to the fall criteria of MARGIN_CAUSES (> 0: not fallen by it):
    (z − h z₀)/z₀, R_zz − cos max_tilt, min clearance − clearance [m]."""
    return jnp.stack([(torso_z - fc.fall_height(torso_z0)) / torso_z0, torso_Rzz - fc.cos_max_tilt,
                      jnp.min(site_clear) - fc.clearance])


def fall_time(cause: Array, m_prev: Array, m_now: Array, t: Array, dt) -> Array:
    """Interpolated crossing time t* ∈ (t − dt, t] of the criterion that fired at step t.

    The fall is detected on the state at t; at t − dt every margin was > 0. For a margin cause
    t* = t − dt + dt·m_prev/(m_prev − m_now) (linear crossing of the fired margin); its derivative
    is the event-time sensitivity dt*/dθ = −(∂m/∂θ)/(dm/dt) to first order (implicit function
    theorem), the smooth part of the otherwise latched fall time. Other causes: t* = t (constant).
    """
    k = jnp.clip(cause - Cause.TORSO_LOW, 0, len(MARGIN_CAUSES) - 1)
    mp, mn = m_prev[k], m_now[k]
    margin_cause = (cause >= Cause.TORSO_LOW) & (cause <= Cause.BODY_CONTACT) & (mp > 0) & (mn <= 0)
    den = jnp.where(margin_cause, mp - mn, 1.0)
    frac = jnp.clip(jnp.where(margin_cause, mp / den, 1.0), 0.0, 1.0)
    return t - dt + dt * frac


def fall_penalty(t_star: Array, t_end) -> Array:
    """Terminal fall penalty (T − t*)/T ∈ [0, 1]: 1 for a fall at the start, → 0 at the end."""
    return jnp.clip((t_end - t_star) / t_end, 0.0, 1.0)


def smooth_terms(fc: FallCriteria, *, torso_z, torso_z0, torso_Rzz, touched, l_C, dcm_err,
                 cop_margin, loaded, tau_raw, tau_lim, arm_dev) -> dict:
    """Per-step integrands of the smooth surrogate (see SMOOTH_TERMS).

    tilt:    ((1 − R_zz) / (1 − cos max_tilt))²      (1 at the tilt threshold)
    height:  softplus-hinge of the torso height loss relative to the fall threshold
    lC_post: |l_C|² after touchdown                   [kg² m⁴ s⁻²]
    dcm_err: |r_X − r_X,des|²                         [m²]
    cop:     s·softplus(−margin/s), s = 5 mm, while a foot is loaded   [m]
    torque:  Σ relu(|τ| − τ_max)²                     [N² m²]
    arm:     |θ_arm − θ_arm,0|²                       [rad²]
    """
    z_fall = fc.fall_height(torso_z0)
    s = SOFT_COP_SCALE
    return dict(
        tilt=((1.0 - torso_Rzz) / (1.0 - fc.cos_max_tilt)) ** 2,
        height=jax.nn.softplus((1.0 - (torso_z - z_fall) / (torso_z0 - z_fall)) * 5.0) / 5.0,
        lC_post=touched * jnp.sum(l_C**2),
        dcm_err=jnp.sum(dcm_err**2),
        cop=jnp.where(loaded, s * jax.nn.softplus(-jnp.clip(cop_margin, -0.1, 0.1) / s), 0.0),
        torque=jnp.sum(jax.nn.relu(jnp.abs(tau_raw) - tau_lim) ** 2),
        arm=jnp.sum(arm_dev**2),
    )


def terminal_terms(fc: FallCriteria, *, dcm_margin, l_C, torso_Rzz, torso_omega_xy) -> dict:
    """Terminal viability terms (TERMINAL_TERMS) of a state, each x/(1 + x) ∈ [0, 1) with
    x = (q/q_ref)² (1/2 at the reference size; bounded, so a state far from viable weighs like
    a fall, never like a blow-up's magnitude; a fall before the cut reads 1 for each):

    capture:       q = s·softplus(−m/s), m the DCM's signed margin to the support polygon of the
                   loaded soles (> 0 inside), s = SOFT_COP_SCALE          q_ref = CAPTURE_REF [m]
    lC_end:        q = |l_C|, the centroidal angular momentum             q_ref = LC_END_REF
    tilt_end:      q = (1 − R_zz)/(1 − cos max_tilt)                       q_ref = TILT_END_REF
    tilt_rate_end: q = |ω_torso,xy|, the torso's horizontal angular speed (world) q_ref = TILT_RATE_END_REF
    """
    s = SOFT_COP_SCALE
    sat = lambda q, ref: (q / ref) ** 2 / (1.0 + (q / ref) ** 2)
    return dict(
        capture=sat(s * jax.nn.softplus(-jnp.clip(dcm_margin, -0.2, 0.2) / s), CAPTURE_REF),
        lC_end=sat(jnp.linalg.norm(l_C), LC_END_REF),
        tilt_end=sat((1.0 - torso_Rzz) / (1.0 - fc.cos_max_tilt), TILT_END_REF),
        tilt_rate_end=sat(jnp.linalg.norm(torso_omega_xy), TILT_RATE_END_REF),
    )
