"""Swing-foot reference: quintic interpolation (DESIGN §2, §6.4; REFERENCE §8).

x and y follow ONE quintic over the whole step [t_start, t_start + T_step] (the paper; with an
approach delay κ > 0 they start κ·T_rise later, once the sole has climbed, and with an approach
lead λ > 0 they arrive λ·T_d earlier and the foot comes the rest of the way straight down); z
follows two
quintics, start → start + apex over the rise time T_rise, then → goal over the descent time
T_d = T_step − T_rise (seed: 0.21 s / 0.09 s; the lab code splits at T/2). Every segment
has zero velocity and acceleration at both ends and is clamped: before t_start the
reference is p_start at rest, after t_start + T_step it is p_goal at rest.
All vectors are world-frame positions of the swing sole point (m, m/s, m/s²).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from hoap2_mjx.controller import smooth

ArrayLike = jax.typing.ArrayLike
Array = jax.Array


def quintic(s: ArrayLike) -> tuple[Array, Array, Array]:
    """Clamped quintic  q(s) = 10s³ − 15s⁴ + 6s⁵  and its s-derivatives.

    Returns ``(q, dq/ds, d²q/ds²)``, s clipped to [0, 1]: q = 0 / 1 and both derivatives
    0 outside the interval (zero end velocity and acceleration).
    """
    return smooth.smoothstep5(s), smooth.smoothstep5_d1(s), smooth.smoothstep5_d2(s)


def _segment(
    t: Array, t0: ArrayLike, duration: ArrayLike, x0: ArrayLike, x1: ArrayLike
) -> tuple[Array, Array, Array]:
    """x(t) = x0 + (x1 − x0) q((t − t0)/D); ẋ = Δ q'/D; ẍ = Δ q''/D² (0 where D = 0)."""
    s, inv = smooth.phase(t, t0, duration)
    q, dq, ddq = quintic(s)
    delta = jnp.asarray(x1) - x0
    return x0 + delta * q, delta * dq * inv, delta * ddq * inv * inv


def swing_reference(
    t: ArrayLike,
    t_start: ArrayLike,
    T_step: ArrayLike,
    T_rise: ArrayLike,
    p_start: ArrayLike,
    p_goal: ArrayLike,
    apex: ArrayLike,
    approach_lead: ArrayLike = 0.0,
    approach_delay: ArrayLike = 0.0,
    rise_cap: ArrayLike = 0.0,
) -> tuple[Array, Array, Array]:
    """Desired swing-sole position, velocity, acceleration at time t.

    p_xy(t) = p0_xy + (pg_xy − p0_xy) q((t − t_s − κ·T_rise)/T_xy),  T_xy = T_step − κ·T_rise − λ·T_d;
    p_z(t)  = p0_z + apex · q((t − t_s)/T_climb)                     for t < t_s + T_rise,
              p0_z + apex + (pg_z − p0_z − apex) q((t − t_s − T_rise)/(T_step − T_rise)) after,
    T_climb = min(T_rise, T_c) for a rise cap T_c > 0, else T_rise (q clamps: z rests at the apex
    over [t_s + T_climb, t_s + T_rise]).

    Args:
      t, t_start, T_step, T_rise, apex: scalars (s, s, s, s, m); apex is relative to p_start.z.
      p_start, p_goal: (3,) world-frame sole positions.
      approach_lead: λ ∈ [0, 1], the fraction of the descent T_d = T_step − T_rise for which x, y
        already rest at the goal (0: the paper's one quintic, bitwise; 1: x, y arrive at the apex).
      approach_delay: κ ∈ [0, 1], the fraction of the rise T_rise for which x, y still rest at the
        start (0: the paper, bitwise; towards 1: x, y move only during the descent; the config
        keeps κ < 1, so x, y always have time to move).
      rise_cap: T_c [s], the longest the climb to the apex takes (0: the paper, bitwise; the
        descent and x, y are unchanged, so only the rise is faster).
    Returns:
      (p, v, a), each (3,). Segments of zero length give an exact step with zero v, a.
    """
    t = jnp.asarray(t)
    p_start = jnp.asarray(p_start)
    p_goal = jnp.asarray(p_goal)
    T_rise = jnp.asarray(T_rise)
    t0_xy = t_start + approach_delay * T_rise
    T_xy = T_step - approach_delay * T_rise - approach_lead * (T_step - T_rise)
    pxy, vxy, axy = _segment(t, t0_xy, T_xy, p_start[:2], p_goal[:2])
    z_apex = p_start[2] + apex
    T_climb = jnp.where(jnp.asarray(rise_cap) > 0, jnp.minimum(T_rise, rise_cap), T_rise)
    z1, vz1, az1 = _segment(t, t_start, T_climb, p_start[2], z_apex)
    z2, vz2, az2 = _segment(t, t_start + T_rise, T_step - jnp.asarray(T_rise), z_apex, p_goal[2])
    rising = t < t_start + T_rise
    pz = jnp.where(rising, z1, z2)
    vz = jnp.where(rising, vz1, vz2)
    az = jnp.where(rising, az1, az2)
    p = jnp.concatenate([pxy, pz[None]])
    v = jnp.concatenate([vxy, vz[None]])
    a = jnp.concatenate([axy, az[None]])
    return p, v, a


def late_descent_duration(speed: ArrayLike, depth: ArrayLike) -> Array:
    """How long the late descent lasts past the planned touchdown: depth / speed [s], 0 when it
    is off (speed = 0). The touchdown detector's timed switch waits this long more."""
    return jnp.where(jnp.asarray(speed) > 0, jnp.asarray(depth) / jnp.maximum(speed, 1e-9), 0.0)


def late_descent(p: Array, v: Array, t: ArrayLike, t_end: ArrayLike, speed: ArrayLike,
                 depth: ArrayLike) -> tuple[Array, Array]:
    """The swing reference past the planned touchdown t_end when contact is late (a step down):
    z keeps descending at `speed` [m/s] until it is `depth` [m] below the goal,

      z(t) = z_goal − min(speed·(t − t_end), depth),  ż = −speed while descending (else 0),

    and x, y rest at the goal. speed = 0 (the paper) returns (p, v) unchanged (bitwise). The
    controller reads the swing rows only until the latched touchdown, so the descent ends at
    contact."""
    late = jnp.maximum(jnp.asarray(t) - t_end, 0.0)
    travel = jnp.asarray(speed) * late
    descending = (late > 0) & (travel < depth)
    dz = jnp.minimum(travel, depth)
    on = jnp.asarray(speed) > 0
    p = jnp.where(on, p.at[2].add(-dz), p)
    v = jnp.where(on, v.at[2].add(jnp.where(descending, -jnp.asarray(speed), 0.0)), v)
    return p, v
