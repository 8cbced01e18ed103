"""Smooth (and exactly-steppable) transitions for the gain schedule and trajectories.

DESIGN.md §6.12: gains move between values by a clamped quintic smoothstep; phase
boundaries are logistic gates σ((t − t_b)/τ) with τ = 0 meaning the exact step.

Every function here is pure, jit-/vmap-able and NaN-free under ``jax.grad`` also in the
degenerate cases (τ = 0, duration = 0): a zero denominator is replaced by a safe one inside
``jnp.where``, so the unused branch is finite and its cotangent is zero.
All times are in seconds; inputs may be Python floats or (traced) scalar arrays and
broadcast elementwise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

ArrayLike = jax.typing.ArrayLike
Array = jax.Array


def smoothstep5(s: ArrayLike) -> Array:
    """Clamped quintic smoothstep  q(s) = 10s³ − 15s⁴ + 6s⁵,  s clipped to [0, 1].

    q(0) = 0, q(1) = 1, q'(0) = q'(1) = q''(0) = q''(1) = 0 (REFERENCE §8 ``spline5``,
    but clamped: the lab's version is not).
    """
    s = jnp.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def smoothstep5_d1(s: ArrayLike) -> Array:
    """dq/ds = 30 s² (1 − s)² on [0, 1], 0 outside (derivative of the *clamped* q)."""
    s = jnp.clip(s, 0.0, 1.0)
    u = s * (1.0 - s)
    return 30.0 * u * u


def smoothstep5_d2(s: ArrayLike) -> Array:
    """d²q/ds² = 60 s (1 − s)(1 − 2s) on [0, 1], 0 outside."""
    s = jnp.clip(s, 0.0, 1.0)
    return 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s)


def phase(t: ArrayLike, t0: ArrayLike, duration: ArrayLike) -> tuple[Array, Array]:
    """Normalised phase of an interval, NaN-free for a zero duration.

    Returns ``(s, inv_duration)`` with s = (t − t0)/duration (unclamped) for duration > 0,
    and for duration ≤ 0 the exact step s = 1[t ≥ t0] with inv_duration = 0 (so chain-rule
    velocities s'·inv_duration vanish instead of becoming inf·0).
    """
    t, t0, duration = jnp.asarray(t), jnp.asarray(t0), jnp.asarray(duration)
    pos = duration > 0.0
    safe = jnp.where(pos, duration, 1.0)
    step = (t >= t0).astype(jnp.result_type(t, t0, duration, float))
    s = jnp.where(pos, (t - t0) / safe, step)
    inv = jnp.where(pos, 1.0 / safe, 0.0)
    return s, inv


def gate(t: ArrayLike, t_b: ArrayLike, tau: ArrayLike) -> Array:
    """Phase gate  g = σ((t − t_b)/τ)  (logistic σ);  τ ≤ 0 gives the exact step 1[t ≥ t_b].

    τ is a temperature in seconds (may be traced). The smooth branch is evaluated with a
    safe τ = 1 where τ ≤ 0, so value and gradient are finite for every input (also for a
    far-away sentinel t_b = 1e3: σ saturates to 0 with zero gradient).
    """
    t, t_b, tau = jnp.asarray(t), jnp.asarray(t_b), jnp.asarray(tau)
    pos = tau > 0.0
    safe = jnp.where(pos, tau, 1.0)
    smooth = jax.nn.sigmoid((t - t_b) / safe)
    step = (t >= t_b).astype(smooth.dtype)
    return jnp.where(pos, smooth, step)


def window(t: ArrayLike, t0: ArrayLike, t1: ArrayLike, tau: ArrayLike) -> Array:
    """Window  w = gate(t, t0, τ) · (1 − gate(t, t1, τ));  exact indicator of [t0, t1) at τ = 0."""
    return gate(t, t0, tau) * (1.0 - gate(t, t1, tau))


def ramp(
    t: ArrayLike, t0: ArrayLike, duration: ArrayLike, v0: ArrayLike, v1: ArrayLike
) -> Array:
    """Quintic ramp  v(t) = v0 + (v1 − v0) · smoothstep5((t − t0)/duration).

    v0 before t0, v1 after t0 + duration; duration = 0 gives the exact step at t0 (v1 for
    t ≥ t0), NaN-free in value and gradient.
    """
    s, _ = phase(t, t0, duration)
    return v0 + (jnp.asarray(v1) - v0) * smoothstep5(s)
