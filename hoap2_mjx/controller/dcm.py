"""DCM / VRP single-step plan and DCM feedback (seed eqs. 9–16, 24–26; DESIGN §1, §6.1).

Linear inverted pendulum with constant height: T_X = 1/ω_X = √(z̄/g). DCM
r_X = r_C + T_X ṙ_C, VRP r_vrp = r_X − T_X ṙ_X, and r̈_C = (r_C − r_vrp)/T_X².
One step of duration T (t' = t − t_step_start ∈ [0, T]) with a constant VRP r_vrp_init,
ending at the DCM r_X_eos = r_vrp_eos = r_a_des + (0, 0, z̄):

  r_vrp_init = r_C0/(1 − e^(−T/T_X)) + r_X_eos/(1 − e^(T/T_X))                   (eq. 14)
  r_X_des(t') = e^((t'−T)/T_X)(r_X_eos − r_vrp_init) + r_vrp_init                  (eq. 15)
  ṙ_X_des(t') = (r_X_des − r_vrp_init)/T_X                                         (eq. 16)

so that r_X_des(0) = r_C0 (start from rest) and r_X_des(T) = r_X_eos.
All vectors are world frame, (3,), metres.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from hoap2_mjx.controller import smooth

ArrayLike = jax.typing.ArrayLike
Array = jax.Array

G: float = 9.81


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepPlan:
    """Arrays of a single-step DCM plan (all world frame).

    T_X: () time constant √(z̄/g) [s].   T_step: () step duration [s].
    r_C0: (3,) CoM at the step start (after any pre-shift).
    r_vrp_eos, r_X_eos: (3,) end-of-step VRP and DCM (equal).   r_vrp_init: (3,) eq. 14.
    """

    T_X: Array
    T_step: Array
    r_C0: Array
    r_vrp_eos: Array
    r_X_eos: Array
    r_vrp_init: Array


def plan_step(
    r_C0: ArrayLike,
    r_a_des: ArrayLike,
    z_bar: ArrayLike,
    T_step: ArrayLike,
    g: ArrayLike = G,
) -> StepPlan:
    """Single-step plan from rest, eqs. 13–14.

    T_X = √(z̄/g); r_vrp_eos = r_a_des + (0, 0, z̄); r_X_eos = r_vrp_eos;
    r_vrp_init = r_C0/(1 − e^(−T/T_X)) + r_X_eos/(1 − e^(T/T_X)), evaluated in the
    algebraically identical, overflow-free form (r_C0 − a r_X_eos)/(1 − a), a = e^(−T/T_X),
    with 1 − a = −expm1(−T/T_X) (accurate for short steps; floored at 1e-12 so T = 0 stays
    finite).

    Args:
      r_C0: (3,) CoM at the step start.  r_a_des: (3,) point on the nominal floor
      (DESIGN §6.1: midpoint of the soles after the step).  z_bar: () CoM height [m].
      T_step: () [s].  g: gravity [m/s²].
    """
    r_C0 = jnp.asarray(r_C0)
    r_a_des = jnp.asarray(r_a_des)
    z_bar = jnp.asarray(z_bar)
    T_step = jnp.asarray(T_step)
    T_X = jnp.sqrt(z_bar / g)
    r_vrp_eos = r_a_des + jnp.stack([0.0 * z_bar, 0.0 * z_bar, z_bar])
    r_X_eos = r_vrp_eos
    a = jnp.exp(-T_step / T_X)
    one_minus_a = jnp.maximum(-jnp.expm1(-T_step / T_X), 1e-12)
    r_vrp_init = (r_C0 - a * r_X_eos) / one_minus_a
    return StepPlan(T_X=T_X, T_step=T_step, r_C0=r_C0, r_vrp_eos=r_vrp_eos,
                    r_X_eos=r_X_eos, r_vrp_init=r_vrp_init)


def dcm_reference(
    plan: StepPlan,
    t: ArrayLike,
    t_step_start: ArrayLike,
    shift: ArrayLike | None = None,
    t_shift_start: ArrayLike = 0.0,
) -> tuple[Array, Array]:
    """Desired DCM and its rate at absolute time t.

    * t < t_shift_start: r_X_des = r_C_init = r_C0 − shift, at rest.
    * pre-shift, t ∈ [t_shift_start, t_step_start]: quintic CoM path
      r_C(t) = r_C_init + shift·q(s), s = (t − t_shift_start)/(t_step_start − t_shift_start);
      r_X_des = r_C + T_X ṙ_C, ṙ_X_des = ṙ_C + T_X r̈_C (the DCM of that path, so a CoM that
      tracks it exactly ends at r_C0 at rest). With shift = 0 (default) this is r_C0 at rest.
    * step, t' = t − t_step_start ∈ [0, T]: eqs. 15–16, written as
      r_X_des = r_X_eos + expm1((t' − T)/T_X)(r_X_eos − r_vrp_init), which equals eq. 15 and
      gives r_X_des(T) = r_X_eos exactly.
    * t' > T: r_X_eos at rest.

    Args:
      plan: from ``plan_step`` (its r_C0 must already include the shift).
      t, t_step_start, t_shift_start: () [s].  shift: (3,) or None.
    Returns:
      (r_X_des (3,), dr_X_des (3,)).
    """
    t = jnp.asarray(t)
    T_X, T = plan.T_X, plan.T_step
    shift = jnp.zeros_like(plan.r_C0) if shift is None else jnp.asarray(shift)

    # Pre-shift: quintic CoM path and its DCM.
    s, inv = smooth.phase(t, t_shift_start, t_step_start - jnp.asarray(t_shift_start))
    q, dq, ddq = smooth.smoothstep5(s), smooth.smoothstep5_d1(s), smooth.smoothstep5_d2(s)
    r_C = plan.r_C0 - shift + shift * q
    v_C = shift * dq * inv
    a_C = shift * ddq * inv * inv
    x_pre = r_C + T_X * v_C
    dx_pre = v_C + T_X * a_C

    # Step: eqs. 15-16 on t' clipped to [0, T].
    tp = jnp.clip(t - t_step_start, 0.0, T)
    x_step = plan.r_X_eos + jnp.expm1((tp - T) / T_X) * (plan.r_X_eos - plan.r_vrp_init)
    dx_step = (x_step - plan.r_vrp_init) / T_X

    in_pre = t < t_step_start
    in_step = t - t_step_start <= T
    r_X_des = jnp.where(in_pre, x_pre, x_step)
    dr_X_des = jnp.where(in_pre, dx_pre, jnp.where(in_step, dx_step, 0.0))
    return r_X_des, dr_X_des


def dcm_feedback(
    r_X_des: ArrayLike,
    dr_X_des: ArrayLike,
    r_C: ArrayLike,
    v_C: ArrayLike,
    K_X: ArrayLike,
    T_X: ArrayLike,
) -> tuple[Array, Array, Array]:
    """DCM feedback, eqs. 25–26.

    r_X = r_C + T_X v_C;  ṙ_X,ref = ṙ_X,des + K_X (r_X,des − r_X);
    r̈_C,ref = (ṙ_X,ref − v_C)/T_X  (≡ (r_C − r_vrp,ref)/T_X², eq. 24).
    With r̈_C = r̈_C,ref the DCM error obeys ė = −K_X e.

    Args: (3,) vectors, K_X [1/s] and T_X [s] scalars.  Returns (r_X, dr_X_ref, a_C_ref), (3,) each.
    """
    r_C = jnp.asarray(r_C)
    v_C = jnp.asarray(v_C)
    r_X = r_C + T_X * v_C
    dr_X_ref = dr_X_des + K_X * (jnp.asarray(r_X_des) - r_X)
    a_C_ref = (dr_X_ref - v_C) / T_X
    return r_X, dr_X_ref, a_C_ref


def vrp_ref(r_X: ArrayLike, dr_X_ref: ArrayLike, T_X: ArrayLike) -> Array:
    """Reference VRP  r_vrp,ref = r_X − T_X ṙ_X,ref  (eq. 24; (3,), world frame)."""
    return jnp.asarray(r_X) - T_X * jnp.asarray(dr_X_ref)
