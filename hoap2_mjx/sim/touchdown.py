"""The touchdown detector of the closed loop (DESIGN §6.5), one update per rollout step.

It reads the swing sole's normal force from the previous step's solve (one-step sensor
latency), arms after `arm_time` unloaded, latches t_td at the first crossing of `threshold`
(never un-latches; t_td carries no gradient) and falls back to a timed switch at step end +
`fallback`. It also records the impact: the swing sole's velocity at the last step before the
first contact and whether that contact was on the obstacle (top or side face).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from hoap2_mjx.controller import schedule, swing
from hoap2_mjx.controller.params import ControllerParams
from hoap2_mjx.plant import contacts
from hoap2_mjx.plant.model import RIGHT, ModelIndex

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Detector:
    touched: Array  # () float 0/1, latched
    t_td: Array  # () latched touchdown time (schedule.NO_TOUCHDOWN before)
    unloaded_time: Array  # () consecutive time the swing sole was unloaded after lift-off
    armed: Array  # () bool
    timed_switch: Array  # () bool: switched by time, nothing detected
    first_contact: Array  # () bool: any swing-sole force seen after arming
    impact_vel: Array  # (3,) swing sole velocity at the last step before first contact
    impact_height: Array  # () swing sole height (controller's kinematics) at that step [m]
    impact_on_obstacle: Array  # () bool
    impact_side: Array  # () bool: first contact on a side face of the obstacle (toe trip)
    force_prev: Array  # () swing sole normal force of the previous solve


def init_detector(dtype) -> Detector:
    z = jnp.zeros((), dtype)
    f = jnp.zeros((), bool)
    return Detector(touched=z, t_td=jnp.asarray(schedule.NO_TOUCHDOWN, dtype), unloaded_time=z,
                    armed=f, timed_switch=f, first_contact=f, impact_vel=jnp.zeros(3, dtype),
                    impact_height=z,
                    impact_on_obstacle=f, impact_side=f, force_prev=z)


def sensed_force(f: Array, f_prev: Array, offset=0.0, latency=0.0) -> Array:
    """The touchdown sensor's reading of the swing sole's normal force f: the solve before the
    last (f_prev) when latency > 0.5 (one more step), plus `offset` [N]. offset = latency = 0:
    f itself, bitwise."""
    return jnp.where(jnp.asarray(latency) > 0.5, f_prev, f) + offset


def update_detector(det: Detector, p: ControllerParams, t_next: Array, dt: Array,
                    cf: contacts.ContactForces, idx: ModelIndex, v_sole: Array,
                    force_offset=0.0, latency=0.0, z_sole: Array | float = 0.0) -> Detector:
    """One detector step. The arming and the latch read the sensor (`sensed_force`: the
    scenario's offset and latency); the impact record (first contact, its speed and face) reads
    the true contact, as a measurement of the run."""
    td, st = p.touchdown, p.step
    f_true = cf.foot_force[RIGHT]
    f = sensed_force(f_true, det.force_prev, force_offset, latency)
    lifted = t_next > st.t_start
    unloaded = jnp.where(lifted & (f < td.threshold), det.unloaded_time + dt, 0.0)
    armed = det.armed | (unloaded >= td.arm_time)
    obst = jnp.asarray(idx.pair_obstacle)
    on_obst = jnp.any(obst & (cf.normal > 0))
    side = jnp.any(obst & (cf.normal > 0) & (cf.normal_dir[:, 2] < 0.7))
    first = armed & ~det.first_contact & (f_true > 0)
    hit = armed & (det.touched < 0.5) & (f > td.threshold)
    # the timed switch: fallback after the step end, or after the late descent's end (a step down)
    sc = p.schedule
    late = swing.late_descent_duration(sc.late_descent_speed, sc.late_descent_depth)
    timeout = (det.touched < 0.5) & (t_next > st.t_start + st.duration + late + td.fallback)
    latch = hit | timeout
    return Detector(
        touched=jnp.where(latch, 1.0, det.touched),
        t_td=jax.lax.stop_gradient(jnp.where(latch, t_next, det.t_td)),
        unloaded_time=unloaded, armed=armed,
        timed_switch=det.timed_switch | (timeout & ~hit),
        first_contact=det.first_contact | first,
        impact_vel=jnp.where(first, v_sole, det.impact_vel),
        impact_height=jnp.where(first, z_sole, det.impact_height),
        impact_on_obstacle=jnp.where(first, on_obst, det.impact_on_obstacle),
        impact_side=jnp.where(first, side, det.impact_side),
        force_prev=f_true)


def impact_speed(det: Detector) -> Array:
    """v_td = max(−v_z, 0) [m/s]: the swing sole's downward speed at the last step before its
    first contact (the latched `impact_vel`; 0 before it and after a timed switch without
    contact). Latched like t_td, it carries no gradient (DESIGN §6.5). The damper's impact gate
    reads it (schedule.impact_scale): the first contact comes at or before the force latch, so
    it is known whenever the damper window is open."""
    return jax.lax.stop_gradient(jnp.maximum(-det.impact_vel[2], 0.0))


def contact_height(det: Detector, planned_z: Array) -> Array:
    """Δz_td = z_sole − z_plan [m]: how far above the planned landing height (the swing goal, the
    controller's kinematics) the swing sole met something (+h on an obstacle of height h, ≈ 0 on
    the planned floor, < 0 on a step down); 0 before the first contact. Latched, no gradient
    (like t_td); the damper's contact-height gate reads it (schedule.height_scale)."""
    return jax.lax.stop_gradient(jnp.where(det.first_contact, det.impact_height - planned_z, 0.0))


def detector_metrics(det: Detector) -> dict:
    """The touchdown and impact metrics of the final detector state."""
    return dict(t_td=det.t_td, touched=det.touched > 0.5, timed_switch=det.timed_switch,
                impact_speed=jnp.linalg.norm(det.impact_vel), impact_vz=det.impact_vel[2],
                impact_on_obstacle=det.impact_on_obstacle, impact_side=det.impact_side)
