"""Closed-loop rollouts: MJX physics + the whole-body controller inside one `lax.scan`.

One physics pass per step, the controller reusing its kinematics (DESIGN §6.9):
position stage → velocity stage → controller → actuation → acceleration → constraint solve →
Euler. The scan carry is minimal (qpos, qvel, qacc_warmstart, time, detector, metrics; ~100
floats), the `mjx.Data` is rebuilt from a constant template each step, so reverse-mode memory
with `remat=True` is O(horizon × carry), not O(horizon × mjx.Data).

The touchdown detector (DESIGN §6.5) reads the swing sole's normal force from the previous
step's solve (one-step sensor latency), arms after `arm_time` unloaded, latches t_td at the
first crossing of `threshold` (never un-latches; t_td carries no gradient) and falls back to a
timed switch at step end + `fallback`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from mujoco import mjx

from hoap2_mjx import contacts, dynamics, metrics, support
from hoap2_mjx import scenario as scen
from hoap2_mjx.controller import schedule, wbc
from hoap2_mjx.controller.params import ControllerOptions, ControllerParams
from hoap2_mjx.model import RIGHT, ModelIndex

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class RolloutSpec:
    """Static shape of a rollout (changing it recompiles).

    horizon: steps; record_every: keep signals every k steps (0 = none, metrics only);
    remat: jax.checkpoint around each step (reverse mode through long horizons).
    """

    horizon: int = 2500
    record_every: int = 0
    remat: bool = False
    opts: ControllerOptions = ControllerOptions()

    def __post_init__(self):
        if self.horizon <= 0:
            raise ValueError(f"horizon must be a positive number of steps, got {self.horizon}")
        if self.record_every < 0 or (self.record_every and self.horizon % self.record_every):
            raise ValueError(f"record_every={self.record_every} must be 0 or divide horizon={self.horizon}")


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
    impact_on_obstacle: Array  # () bool
    impact_side: Array  # () bool: first contact on a side face of the obstacle (toe trip)
    force_prev: Array  # () swing sole normal force of the previous solve


def _init_detector(dtype) -> Detector:
    z = jnp.zeros((), dtype)
    f = jnp.zeros((), bool)
    return Detector(touched=z, t_td=jnp.asarray(schedule.NO_TOUCHDOWN, dtype), unloaded_time=z,
                    armed=f, timed_switch=f, first_contact=f, impact_vel=jnp.zeros(3, dtype),
                    impact_on_obstacle=f, impact_side=f, force_prev=z)


def _update_detector(det: Detector, p: ControllerParams, t_next: Array, dt: Array,
                     cf: contacts.ContactForces, idx: ModelIndex, v_sole: Array) -> Detector:
    td, st = p.touchdown, p.step
    f = cf.foot_force[RIGHT]
    lifted = t_next > st.t_start
    unloaded = jnp.where(lifted & (f < td.threshold), det.unloaded_time + dt, 0.0)
    armed = det.armed | (unloaded >= td.arm_time)
    obst = jnp.asarray(idx.pair_obstacle)
    on_obst = jnp.any(obst & (cf.normal > 0))
    side = jnp.any(obst & (cf.normal > 0) & (cf.normal_dir[:, 2] < 0.7))
    first = armed & ~det.first_contact & (f > 0)
    hit = armed & (det.touched < 0.5) & (f > td.threshold)
    timeout = (det.touched < 0.5) & (t_next > st.t_start + st.duration + td.fallback)
    latch = hit | timeout
    return Detector(
        touched=jnp.where(latch, 1.0, det.touched),
        t_td=jax.lax.stop_gradient(jnp.where(latch, t_next, det.t_td)),
        unloaded_time=unloaded, armed=armed,
        timed_switch=det.timed_switch | (timeout & ~hit),
        first_contact=det.first_contact | first,
        impact_vel=jnp.where(first, v_sole, det.impact_vel),
        impact_on_obstacle=jnp.where(first, on_obst, det.impact_on_obstacle),
        impact_side=jnp.where(first, side, det.impact_side),
        force_prev=f)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Carry:
    qpos: Array
    qvel: Array
    qacc_warmstart: Array
    time: Array
    det: Detector
    acc: metrics.MetricsAcc
    cost: dict  # smooth surrogate terms, time integrals (metrics.SMOOTH_TERMS)


def _signals(d, cmd: wbc.Command, cf: contacts.ContactForces, det: Detector, cop: Array) -> dict:
    fw = cf.foot_wrench.reshape(2, 6)
    fz = jnp.maximum(fw[:, 2], 1e-3)
    cop_feet = cmd.feet.pos[:, :2] + jnp.stack([-fw[:, 4] / fz, fw[:, 3] / fz], -1)
    cop_feet = jnp.where(fw[:, 2:3] > 1e-3, cop_feet, jnp.nan)
    return dict(time=d.time, qpos=d.qpos, com=cmd.cent.com, com_vel=cmd.cent.com_vel,
                dcm=cmd.r_X, dcm_des=cmd.r_X_des, vrp_ref=cmd.r_vrp, l_C=cmd.cent.l_C,
                delta_omega=cmd.cent.delta_omega, cop=cop, cop_feet=cop_feet,
                foot_force=cf.foot_force, foot_pos=cmd.feet.pos, swing_des=cmd.swing_des,
                tau=cmd.tau, F_ref=cmd.F, share=cmd.share, K_X=cmd.gains.K_X, K_oB=cmd.gains.K_oB,
                K_wB=cmd.gains.K_wB, raa_gate=cmd.gains.raa_gate, touched=det.touched)


def rollout(mx: mjx.Model, idx: ModelIndex, tables: dynamics.BodyTables,
            params: ControllerParams, scenario: scen.Scenario, fall: metrics.FallCriteria,
            spec: RolloutSpec = RolloutSpec()) -> tuple[dict, dict]:
    """Simulate one scenario from the `stand` keyframe. Returns (metrics, signals).

    `mx` is the nominal model (the controller's); the scenario is applied to the plant.
    metrics: dict of scalars (see `summarize`); signals: dict of (horizon/record_every, ...)
    arrays, empty when spec.record_every == 0. Pure: jit / vmap (over params, scenario) / grad.
    """
    dtype = mx.opt.timestep.dtype
    d_nom = mjx.forward(mx, mjx.make_data(mx).replace(qpos=jnp.asarray(idx.stand_qpos, dtype)))
    plan = wbc.make_plan(mx, d_nom, idx, params, tables)
    plant = scen.apply_scenario(mx, scenario, idx, plan.landing_heel_x)
    template = mjx.make_data(plant)
    torso_z0 = d_nom.xpos[idx.torso_body, 2]
    dt = plant.opt.timestep
    half = idx.sole_half_extent
    jr = jnp.asarray(idx.joint_range, dtype)

    def step(carry: Carry, _):
        d = template.replace(qpos=carry.qpos, qvel=carry.qvel,
                             qacc_warmstart=carry.qacc_warmstart, time=carry.time)
        d = mjx.fwd_position(plant, d)
        d = mjx.fwd_velocity(plant, d)
        det = carry.det
        cmd = wbc.control(plant, d, idx, tables, params, plan, det.touched, det.t_td, spec.opts)
        # after a fall the motors go limp (the rollout has ended; no flailing, no blow-up)
        tau = jnp.where(carry.acc.fallen, 0.0, cmd.tau)
        d1 = mjx.fwd_actuation(plant, d.replace(ctrl=tau))
        d1 = mjx.fwd_acceleration(plant, d1)
        d1 = mjx.solve(plant, d1)
        d2 = mjx.euler(plant, d1)
        cf = contacts.contact_forces(plant, d1, idx, cmd.feet.pos)
        det_new = _update_detector(det, params, d2.time, dt, cf, idx, cmd.feet.twist[RIGHT, :3])

        # fall check on the state at the start of this step; divergence on the step's result
        ok = jnp.all(jnp.isfinite(d2.qpos)) & jnp.all(jnp.isfinite(d2.qvel))
        finite = ok & jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
        site = d.site_xpos[idx.fall_site]
        ground = scen.ground_height(scenario, plan.landing_heel_x, site[:, :2])
        clear = site[:, 2] - ground - jnp.asarray(idx.fall_radius, dtype)
        torso_z = d.xpos[idx.torso_body, 2]
        cause = metrics.fall_cause(fall, torso_z, torso_z0, d.xmat[idx.torso_body, 2, 2], clear,
                                   carry.acc.flight_time, finite)
        loaded = cf.foot_force > fall.unloaded_force
        cop = contacts.cop_on_plane(cf.force, cf.pos)
        pts = support.support_points(cmd.feet.pos, cmd.feet.R, half, loaded)
        margin = support.hull_margin(cop, pts)
        theta = d.qpos[idx.joint_qadr]
        acc = metrics.update_acc(
            carry.acc, fall, t=d.time, dt=dt, cause_now=cause, touched=det.touched > 0.5,
            t_td=det.t_td, foot_force=cf.foot_force, l_C_norm=jnp.linalg.norm(cmd.cent.l_C),
            cop_margin=margin,
            sat_frac=jnp.mean(jnp.abs(cmd.tau_raw) > jnp.asarray(idx.torque_limit)),
            joint_speed=jnp.max(jnp.abs(d.qvel[idx.joint_dadr])),
            range_violation=jnp.any((theta < jr[:, 0]) | (theta > jr[:, 1])),
            swing_slip=jnp.where((det.touched > 0.5) & loaded[RIGHT],
                                 jnp.linalg.norm(cmd.feet.twist[RIGHT, :2]), 0.0))

        # a diverged state is frozen (marked DIVERGED above), never propagated
        keep = lambda new, old: jnp.where(ok, new, old)
        terms = metrics.smooth_terms(
            fall, torso_z=torso_z, torso_z0=torso_z0, torso_Rzz=d.xmat[idx.torso_body, 2, 2],
            touched=det.touched, l_C=cmd.cent.l_C, dcm_err=cmd.r_X - cmd.r_X_des,
            cop_margin=margin, loaded=jnp.any(loaded), tau_raw=cmd.tau_raw,
            tau_lim=jnp.asarray(idx.torque_limit, dtype),
            arm_dev=(theta - plan.theta0)[idx.arm_joints])
        cost = {k: carry.cost[k] + dt * jnp.where(finite, v, 0.0) for k, v in terms.items()}
        new = Carry(qpos=keep(d2.qpos, carry.qpos), qvel=keep(d2.qvel, carry.qvel),
                    qacc_warmstart=keep(d2.qacc_warmstart, carry.qacc_warmstart),
                    time=d2.time, det=det_new, acc=acc, cost=cost)
        sig = _signals(d, cmd, cf, det, cop) if spec.record_every else None
        return new, sig

    body = jax.checkpoint(step) if spec.remat else step
    carry0 = Carry(qpos=d_nom.qpos, qvel=d_nom.qvel, qacc_warmstart=d_nom.qacc_warmstart,
                   time=d_nom.time, det=_init_detector(dtype), acc=metrics.init_acc(dtype),
                   cost={k: jnp.zeros((), dtype) for k in metrics.SMOOTH_TERMS})
    if spec.record_every:
        def outer(carry, _):
            carry, sig = jax.lax.scan(body, carry, None, length=spec.record_every)
            return carry, jax.tree.map(lambda x: x[-1], sig)

        final, signals = jax.lax.scan(outer, carry0, None, length=spec.horizon // spec.record_every)
    else:
        final, _ = jax.lax.scan(body, carry0, None, length=spec.horizon)
        signals = {}
    return summarize(mx, idx, tables, final, fall, plan, params, scenario), signals


def summarize(mx, idx, tables, final: Carry, fall: metrics.FallCriteria, plan: wbc.Plan,
              params: ControllerParams, scenario: scen.Scenario) -> dict:
    """Per-rollout metrics from the final carry (all scalars)."""
    d = mjx.forward(mx, mjx.make_data(mx).replace(qpos=final.qpos, qvel=final.qvel))
    c = dynamics.centroidal(mx, d, idx, tables)
    feet = d.site_xpos[idx.sole_site]
    R = d.site_xmat[idx.sole_site]
    dcm = c.com + plan.dcm.T_X * c.com_vel
    pts = support.support_points(feet, R, idx.sole_half_extent, jnp.ones(2, bool))
    dcm_margin = support.hull_margin(dcm[:2], pts)
    speed = jnp.linalg.norm(c.com_vel)
    acc, det = final.acc, final.det
    settled = (speed < fall.final_speed) & (dcm_margin > 0)
    survived = ~acc.fallen & settled
    cause = jnp.where(acc.fallen, acc.cause,
                      jnp.where(settled, metrics.Cause.NONE, metrics.Cause.NOT_SETTLED))
    return dict(
        survived=survived, fallen=acc.fallen, diverged=acc.cause == metrics.Cause.DIVERGED,
        cause=cause, t_fall=acc.t_fall, t_td=det.t_td, touched=det.touched > 0.5,
        timed_switch=det.timed_switch, impact_speed=jnp.linalg.norm(det.impact_vel),
        impact_vz=det.impact_vel[2], impact_on_obstacle=det.impact_on_obstacle,
        impact_side=det.impact_side, peak_lC=acc.peak_lC, peak_lC_pre=acc.peak_lC_pre,
        min_cop_margin=acc.min_cop_margin, final_dcm_margin=dcm_margin, final_com_speed=speed,
        torque_saturation=acc.sat_sum / jnp.maximum(acc.n_steps, 1.0),
        max_joint_speed=acc.max_joint_speed, range_violation_time=acc.range_violation_steps * mx.opt.timestep,
        max_swing_slip=acc.max_swing_slip, peak_impact_force=acc.peak_force,
        **{f"cost_{k}": v for k, v in final.cost.items()},
    )
