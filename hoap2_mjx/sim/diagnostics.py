"""Damper diagnostics of the closed loop (DESIGN §6.2): the Δω split at touchdown by joint group
and the commanded / realised ground moments and motor peaks over the damper window.

They accumulate in the scan carry (`DamperDiag`) of a full rollout (RolloutSpec.outputs =
"full") only; `diag_metrics` flattens the final state into per-rollout metrics.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from hoap2_mjx.controller import wbc
from hoap2_mjx.plant import contacts
from hoap2_mjx.plant import scenario as scen
from hoap2_mjx.plant.model import LEFT, RIGHT, ModelIndex

Array = jax.Array

# Δω = J_ω θ̇ split by joint group (DESIGN §1): columns of J_ω summed over each group's joints
DOMEGA_GROUPS = ("swing_leg", "stance_leg", "torso", "arms")
MOTOR_GROUPS = scen.MOTOR_GROUPS  # scenario.torque_limit_{group}; model.joint_group codes


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DamperDiag:
    """Damper diagnostics (DESIGN §6.2; world frame, moments about the CoM).

    captured: Δω split recorded; domega_td (4, 3): J_ω[:, G] θ̇[G] per DOMEGA_GROUPS at the first
    control tick after the latched touchdown (they sum to Δω = ω_C − ω_B = I_C⁻¹ l_C − ω_B, kept as
    domega_total_td, tested). In the schedule's damper window
    [t_td + δ, t_td + δ + Δ) (measured with the damper off too):
    window_time [s]; moment_cmd / moment_real (3,): ∫ n dt of the commanded DCM-GI wrench and of
    the realised contact forces [N·m·s]; peak_cmd / peak_real: max |n| [N·m]; tau_peak_window
    (3,): max |τ_raw| per MOTOR_GROUPS in the window, tau_peak (3,): over the run while upright.
    """

    captured: Array
    domega_td: Array
    domega_total_td: Array
    window_time: Array
    moment_cmd: Array
    moment_real: Array
    peak_cmd: Array
    peak_real: Array
    tau_peak_window: Array
    tau_peak: Array


def init_diag(dtype) -> DamperDiag:
    z = jnp.zeros((), dtype)
    return DamperDiag(captured=jnp.zeros((), bool), domega_td=jnp.zeros((4, 3), dtype),
                      domega_total_td=jnp.zeros(3, dtype),
                      window_time=z, moment_cmd=jnp.zeros(3, dtype), moment_real=jnp.zeros(3, dtype),
                      peak_cmd=z, peak_real=z, tau_peak_window=jnp.zeros(3, dtype),
                      tau_peak=jnp.zeros(3, dtype))


def group_masks(idx: ModelIndex) -> tuple[jax.Array, jax.Array]:
    """(4, n) Δω groups (swing leg, stance leg, torso, arms) and (3, n) motor groups (n hinges;
    the "welded" structure has no torso joints: that group is empty, its entries 0)."""
    grp = np.asarray(idx.joint_group)
    legs = np.zeros((2, grp.size), bool)
    for side in (0, 1):
        legs[side, idx.leg_joints[side]] = True
    dom = np.stack([legs[RIGHT], legs[LEFT], grp == 2, grp == 1])
    return jnp.asarray(dom, jnp.float32), jnp.asarray(np.stack([grp == k for k in range(3)]), jnp.float32)


def update_diag(dg: DamperDiag, *, alive, touched, in_window, dt, cmd: wbc.Command, dtheta,
                cf: contacts.ContactForces, dom_masks, motor_masks) -> DamperDiag:
    c = cmd.cent
    first = touched & ~dg.captured
    split = jnp.einsum("ij,gj->gi", c.J_omega, dom_masks * dtheta[None])
    F = cmd.F.reshape(2, 6)
    n_cmd = jnp.sum(jnp.cross(cmd.feet.pos - c.com, F[:, :3]) + F[:, 3:], axis=0)
    n_real = jnp.sum(jnp.cross(cf.pos - c.com, cf.force), axis=0)
    win = alive & in_window
    tau_g = jnp.max(motor_masks * jnp.abs(cmd.tau_raw)[None], axis=1)
    return DamperDiag(
        captured=dg.captured | first,
        domega_td=jnp.where(first, split, dg.domega_td),
        domega_total_td=jnp.where(first, c.delta_omega, dg.domega_total_td),  # ω_C − ω_B
        window_time=dg.window_time + jnp.where(win, dt, 0.0),
        moment_cmd=dg.moment_cmd + jnp.where(win, dt * n_cmd, 0.0),
        moment_real=dg.moment_real + jnp.where(win, dt * n_real, 0.0),
        peak_cmd=jnp.where(win, jnp.maximum(dg.peak_cmd, jnp.linalg.norm(n_cmd)), dg.peak_cmd),
        peak_real=jnp.where(win, jnp.maximum(dg.peak_real, jnp.linalg.norm(n_real)), dg.peak_real),
        tau_peak_window=jnp.where(win, jnp.maximum(dg.tau_peak_window, tau_g), dg.tau_peak_window),
        tau_peak=jnp.where(alive, jnp.maximum(dg.tau_peak, tau_g), dg.tau_peak))


def diag_metrics(dg: DamperDiag) -> dict:
    """The final diagnostics as flat per-rollout metrics (domega_td_<group>_<axis>, ...)."""
    out = {f"domega_td_{g}_{ax}": dg.domega_td[i, k]
           for i, g in enumerate(DOMEGA_GROUPS) for k, ax in enumerate("xyz")}
    out |= {f"domega_td_total_{ax}": dg.domega_total_td[k] for k, ax in enumerate("xyz")}
    out |= {f"window_moment_{w}_{ax}": v[k] for w, v in (("cmd", dg.moment_cmd), ("real", dg.moment_real))
            for k, ax in enumerate("xyz")}
    out |= {f"tau_peak_window_{g}": dg.tau_peak_window[i] for i, g in enumerate(MOTOR_GROUPS)}
    out |= {f"tau_peak_{g}": dg.tau_peak[i] for i, g in enumerate(MOTOR_GROUPS)}
    out |= {"window_time": dg.window_time, "window_peak_moment_cmd": dg.peak_cmd,
            "window_peak_moment_real": dg.peak_real}
    return out
