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
import functools

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from hoap2_mjx.plant import contacts, dynamics
from hoap2_mjx.sim import metrics, support
from hoap2_mjx.plant import scenario as scen
from hoap2_mjx.controller import schedule, wbc
from hoap2_mjx.controller.params import ControllerOptions, ControllerParams
from hoap2_mjx.plant.model import DEFAULT_JOINTS, LEFT, RIGHT, ModelIndex, check_joints

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class RolloutSpec:
    """Static shape of a rollout (changing it recompiles).

    horizon: steps; record_every: keep signals every k steps (0 = none, metrics only);
    remat: jax.checkpoint around each step (reverse mode through long horizons);
    iterations: Newton iterations of the constraint solver (mjx.Model.opt is static; the MJCF
    has 1, the setting reverse mode through mjx.step needs in MJX 3.17); joints: the joint
    structure of the model it runs on (model.JOINT_STRUCTURES: "held" 25 hinges, "welded" 20;
    static: nv changes), checked against the ModelIndex.

    Reverse mode (tuning, issue 13): grad_from: the first grad_from steps run with the
    parameters behind stop_gradient (no tape, no residuals: forward cost only), the state at that
    step enters the rest as a constant; exact when nothing differentiated acts before that step
    (the tuned schedule fields act only after the latched touchdown). window: truncated
    backpropagation (SHAC): every `window` steps of the taped part the state (not the cost
    integrals) passes through stop_gradient (0 = off). after_fall: the pre-issue-13 surrogate,
    for the rank comparison only: the fallen robot keeps being simulated and its costs keep
    integrating (no fall penalty).
    """

    horizon: int = 2500
    record_every: int = 0
    remat: bool = False
    opts: ControllerOptions = ControllerOptions()
    iterations: int = 1
    joints: str = DEFAULT_JOINTS
    grad_from: int = 0
    window: int = 0
    after_fall: bool = False

    def __post_init__(self):
        check_joints(self.joints)
        if self.horizon <= 0:
            raise ValueError(f"horizon must be a positive number of steps, got {self.horizon}")
        if self.record_every < 0 or (self.record_every and self.horizon % self.record_every):
            raise ValueError(f"record_every={self.record_every} must be 0 or divide horizon={self.horizon}")
        if not 0 <= self.grad_from < self.horizon:
            raise ValueError(f"grad_from={self.grad_from} must be in [0, horizon={self.horizon})")
        if self.window < 0:
            raise ValueError(f"window={self.window} must be >= 0 (0 = no truncation)")
        if self.record_every and (self.grad_from or self.window):
            raise ValueError("grad_from / window apply to metrics-only rollouts (record_every = 0)")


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


def _init_diag(dtype) -> DamperDiag:
    z = jnp.zeros((), dtype)
    return DamperDiag(captured=jnp.zeros((), bool), domega_td=jnp.zeros((4, 3), dtype),
                      domega_total_td=jnp.zeros(3, dtype),
                      window_time=z, moment_cmd=jnp.zeros(3, dtype), moment_real=jnp.zeros(3, dtype),
                      peak_cmd=z, peak_real=z, tau_peak_window=jnp.zeros(3, dtype),
                      tau_peak=jnp.zeros(3, dtype))


def _group_masks(idx: ModelIndex) -> tuple[jax.Array, jax.Array]:
    """(4, n) Δω groups (swing leg, stance leg, torso, arms) and (3, n) motor groups (n hinges;
    the "welded" structure has no torso joints: that group is empty, its entries 0)."""
    grp = np.asarray(idx.joint_group)
    legs = np.zeros((2, grp.size), bool)
    for side in (0, 1):
        legs[side, idx.leg_joints[side]] = True
    dom = np.stack([legs[RIGHT], legs[LEFT], grp == 2, grp == 1])
    return jnp.asarray(dom, jnp.float32), jnp.asarray(np.stack([grp == k for k in range(3)]), jnp.float32)


def _update_diag(dg: DamperDiag, *, alive, touched, in_window, dt, cmd: wbc.Command, dtheta,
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


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Carry:
    qpos: Array
    qvel: Array
    qacc_warmstart: Array
    time: Array
    det: Detector
    acc: metrics.MetricsAcc
    diag: DamperDiag
    margin: Array  # (3,) metrics.fall_margins of the last step's state (the fall-time crossing)
    cost: dict  # surrogate terms (metrics.COST_TERMS): time integrals held at a fall + fall penalty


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
                K_wB=cmd.gains.K_wB, raa_gate=cmd.gains.raa_gate, touched=det.touched, t_td=det.t_td)


def rollout(mx: mjx.Model, idx: ModelIndex, tables: dynamics.BodyTables,
            params: ControllerParams, scenario: scen.Scenario, fall: metrics.FallCriteria,
            spec: RolloutSpec = RolloutSpec()) -> tuple[dict, dict]:
    """Simulate one scenario from the `stand` keyframe. Returns (metrics, signals).

    `mx` is the nominal model (the controller's); the scenario is applied to the plant.
    metrics: dict of scalars (see `summarize`); signals: dict of (horizon/record_every, ...)
    arrays, empty when spec.record_every == 0. Pure: jit / vmap (over params, scenario) / grad.
    With spec.grad_from > 0 the first grad_from steps run on stop_gradient(params, scenario)
    (forward only) and the rest continues from their final state (see RolloutSpec).
    """
    if spec.joints != idx.joints:
        raise ValueError(f"the rollout spec is for the {spec.joints!r} joint structure, the model "
                         f"index for {idx.joints!r}: use Engine.get({spec.joints!r})")
    if spec.grad_from:
        sg = jax.lax.stop_gradient
        mid, _, _ = _simulate(mx, idx, tables, sg(params), sg(scenario), sg(fall), spec, None,
                              spec.grad_from)
        final, signals, plan = _simulate(mx, idx, tables, params, scenario, fall, spec, sg(mid),
                                         spec.horizon - spec.grad_from)
    else:
        final, signals, plan = _simulate(mx, idx, tables, params, scenario, fall, spec, None, spec.horizon)
    return summarize(mx, idx, tables, final, fall, plan, params, scenario), signals


def nominal_state(mx: mjx.Model, idx: ModelIndex) -> mjx.Data:
    """The `stand` keyframe at rest, t = 0, through the stages the plan and the start read:
    kinematics, CoM positions and velocities (sites, xquat, centroidal; `summarize` does the
    same). qvel = qacc_warmstart = 0, as `mjx.forward` leaves them; its collision, constraint
    and solve stages are not traced."""
    return kinematic_state(mx, jnp.asarray(idx.stand_qpos, mx.opt.timestep.dtype), None)


def kinematic_state(mx: mjx.Model, qpos: Array, qvel: Array | None) -> mjx.Data:
    """mjx.Data at (qpos, qvel) (qvel None: zero) through kinematics, com_pos and com_vel only:
    everything `centroidal`, the sole sites and the plan read, no collision/constraint/solve."""
    d = mjx.make_data(mx).replace(qpos=qpos)
    d = d if qvel is None else d.replace(qvel=qvel)
    return mjx.com_vel(mx, mjx.com_pos(mx, mjx.kinematics(mx, d)))


def _batched_like(tree, ref):
    """`tree` with the batch axis of `ref` under vmap (values unchanged; a no-op outside vmap).

    vmap's rule for lax.scan batches the body again whenever a leaf of the initial carry is
    unbatched but the body's output leaf is batched (its fixpoint over the carry). The start
    state and the zero accumulators are constants, and one step makes every leaf depend on the
    batched params or scenario: selecting each leaf by a predicate computed from `ref` gives
    it the batch axis up front and saves that second pass over the step. With `nominal_state`:
    trace of the 2,500-step batched rollout 15-18 s -> 12.6-15.7 s (CPU, docs/performance.md)."""
    leaves = jax.tree.leaves(ref)
    pred = functools.reduce(jnp.logical_and, [jnp.all(x == x) for x in leaves], True)
    return jax.tree.map(lambda x: jnp.where(pred, x, x), tree)


def _cut(carry: Carry) -> Carry:
    """The carry with its state behind stop_gradient and the cost integrals unchanged."""
    return dataclasses.replace(jax.lax.stop_gradient(carry), cost=carry.cost)


def _simulate(mx, idx, tables, params, scenario, fall, spec: RolloutSpec, start: Carry | None,
              length: int):
    """`length` steps from `start` (None: the stand keyframe at t = 0) -> (final carry, signals,
    plan). Truncation windows (spec.window) cut the gradient through the state every window steps."""
    dtype = mx.opt.timestep.dtype
    if spec.iterations != mx.opt.iterations:
        mx = mx.replace(opt=mx.opt.replace(iterations=spec.iterations))
    # the obstacle sits at the nominal landing heel (kinematic: the same for every body model);
    # the plan is the controller's, computed on its model (the plant's body, or the nominal one)
    heel = wbc.landing_heel_x(nominal_state(mx, idx), idx, params.step)
    plant = scen.apply_scenario(mx, scenario, idx, heel)
    ctrl = scen.controller_model(mx, plant, scenario, idx, heel, spec.opts.controller_model)
    d_nom = nominal_state(ctrl, idx)
    plan = wbc.make_plan(ctrl, d_nom, idx, params, tables)
    template = mjx.make_data(plant)
    torso_z0 = d_nom.xpos[idx.torso_body, 2]
    dt = plant.opt.timestep
    half = idx.sole_half_extent
    jr = jnp.asarray(idx.joint_range, dtype)
    tau_lim = plant.actuator_ctrlrange[:, 1]  # the plant's motor limits (scenario)
    dom_masks, motor_masks = _group_masks(idx)

    def step(carry: Carry, _):
        d = template.replace(qpos=carry.qpos, qvel=carry.qvel,
                             qacc_warmstart=carry.qacc_warmstart, time=carry.time)
        d = mjx.fwd_position(plant, d)
        d = mjx.fwd_velocity(plant, d)
        det = carry.det
        d_ctrl = d if ctrl is plant else scen.inertial_state(ctrl, d)
        cmd = wbc.control(ctrl, d_ctrl, idx, tables, params, plan, det.touched, det.t_td, spec.opts)
        d1 = mjx.fwd_actuation(plant, d.replace(ctrl=cmd.tau))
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
        fall_m = metrics.fall_margins(fall, torso_z=torso_z, torso_z0=torso_z0,
                                      torso_Rzz=d.xmat[idx.torso_body, 2, 2], site_clear=clear)
        loaded = cf.foot_force > fall.unloaded_force
        cop = contacts.cop_on_plane(cf.force, cf.pos)
        pts = support.support_points(cmd.feet.pos, cmd.feet.R, half, loaded)
        margin = support.hull_margin(cop, pts)
        theta = d.qpos[idx.joint_qadr]
        acc = metrics.update_acc(
            carry.acc, fall, t=d.time, dt=dt, cause_now=cause, touched=det.touched > 0.5,
            t_td=det.t_td, foot_force=cf.foot_force, l_C_norm=jnp.linalg.norm(cmd.cent.l_C),
            cop_margin=margin,
            sat_frac=jnp.mean(jnp.abs(cmd.tau_raw) > tau_lim),
            joint_speed=jnp.max(jnp.abs(d.qvel[idx.joint_dadr])),
            range_violation=jnp.any((theta < jr[:, 0]) | (theta > jr[:, 1])),
            swing_slip=jnp.where((det.touched > 0.5) & loaded[RIGHT],
                                 jnp.linalg.norm(cmd.feet.twist[RIGHT, :2]), 0.0))

        # The rollout ends at a fall (or divergence): from the step that detected it the state,
        # the detector and every cost integrand are frozen at their values there, so nothing
        # integrates a fallen robot (no limp flailing, no blow-up); the scan keeps its length.
        alive = ~acc.fallen
        live = alive | spec.after_fall  # after_fall: the pre-issue-13 surrogate (comparison only)
        keep = lambda new, old: jnp.where(ok & live, new, old)
        # the schedule's damper window [t_td + δ, t_td + δ + Δ), also when the damper is off, so
        # that a run without the damper is measured over the same interval
        sc = params.schedule
        t_w = det.t_td + sc.damper_delay
        in_window = (det.touched > 0.5) & (d.time >= t_w) & (d.time < t_w + sc.damper_duration)
        diag = _update_diag(carry.diag, alive=alive, touched=det.touched > 0.5, in_window=in_window,
                            dt=dt, cmd=cmd, dtheta=d.qvel[idx.joint_dadr], cf=cf,
                            dom_masks=dom_masks, motor_masks=motor_masks)
        terms = metrics.smooth_terms(
            fall, torso_z=torso_z, torso_z0=torso_z0, torso_Rzz=d.xmat[idx.torso_body, 2, 2],
            touched=det.touched, l_C=cmd.cent.l_C, dcm_err=cmd.r_X - cmd.r_X_des,
            cop_margin=margin, loaded=jnp.any(loaded), tau_raw=cmd.tau_raw,
            tau_lim=tau_lim,
            arm_dev=(theta - plan.theta0)[idx.arm_joints])
        integrate = finite & (~carry.acc.fallen | spec.after_fall)
        cost = {k: carry.cost[k] + dt * jnp.where(integrate, v, 0.0) for k, v in terms.items()}
        # one terminal penalty at the fall: (T − t*)/T, t* the interpolated crossing time
        new_fall = acc.fallen & ~carry.acc.fallen & (not spec.after_fall)
        t_star = metrics.fall_time(acc.cause, carry.margin, fall_m, d.time, dt)
        cost["fall"] = carry.cost["fall"] + jnp.where(new_fall, metrics.fall_penalty(t_star, t_end), 0.0)
        new = Carry(qpos=keep(d2.qpos, carry.qpos), qvel=keep(d2.qvel, carry.qvel),
                    qacc_warmstart=keep(d2.qacc_warmstart, carry.qacc_warmstart),
                    time=d2.time, det=jax.tree.map(keep, det_new, det), acc=acc, diag=diag,
                    margin=fall_m, cost=cost)
        sig = _signals(d, cmd, cf, det, cop) if spec.record_every else None
        return new, sig

    body = jax.checkpoint(step) if spec.remat else step
    t_end = spec.horizon * dt  # the rollout ends at T (it starts at t = 0)
    carry0 = start if start is not None else Carry(
        qpos=d_nom.qpos, qvel=d_nom.qvel, qacc_warmstart=d_nom.qacc_warmstart,
        time=d_nom.time, det=_init_detector(dtype), acc=metrics.init_acc(dtype),
        diag=_init_diag(dtype), margin=jnp.ones(3, dtype),
        cost={k: jnp.zeros((), dtype) for k in metrics.COST_TERMS})
    carry0 = _batched_like(carry0, (params, scenario))
    if spec.record_every:
        def outer(carry, _):
            carry, sig = jax.lax.scan(body, carry, None, length=spec.record_every)
            return carry, jax.tree.map(lambda x: x[-1], sig)

        final, signals = jax.lax.scan(outer, carry0, None, length=length // spec.record_every)
        return final, signals, plan
    if spec.window and length > spec.window:
        # one scan, the cut inside it (the step is traced and compiled once): at steps
        # i = 0, W, 2W, ... the carry is where(cut, _cut(carry), carry): the same values
        # (bitwise), d/dcarry = 0 there and 1 elsewhere, i.e. truncated backpropagation.
        def taped(carry, i):
            cut = (i % spec.window) == 0
            carry = jax.tree.map(lambda a, b: jnp.where(cut, a, b), _cut(carry), carry)
            return body(carry, None)

        final, _ = jax.lax.scan(taped, carry0, jnp.arange(length, dtype=jnp.int32))
    else:
        final, _ = jax.lax.scan(body, carry0, None, length=length)
    return final, {}, plan


def summarize(mx, idx, tables, final: Carry, fall: metrics.FallCriteria, plan: wbc.Plan,
              params: ControllerParams, scenario: scen.Scenario) -> dict:
    """Per-rollout metrics from the final carry (all scalars)."""
    # kinematics and CoM velocities only (all `centroidal` and the sole sites read): no
    # collision, constraint or solve stages to trace and compile for the end-of-run metrics
    plant = scen.apply_scenario(mx, scenario, idx, plan.landing_heel_x)  # the true body's CoM
    d = kinematic_state(plant, final.qpos, final.qvel)
    c = dynamics.centroidal(plant, d, idx, tables)
    feet = d.site_xpos[idx.sole_site]
    R = d.site_xmat[idx.sole_site]
    dcm = c.com + plan.dcm.T_X * c.com_vel
    pts = support.support_points(feet, R, idx.sole_half_extent, jnp.ones(2, bool))
    dcm_margin = support.hull_margin(dcm[:2], pts)
    speed = jnp.linalg.norm(c.com_vel)
    acc, det = final.acc, final.det
    settled = (speed < fall.final_speed) & (dcm_margin > 0)
    survived = ~acc.fallen & settled
    # end-of-run state metrics of a fallen rollout are not applicable: NaN, never a number
    end = lambda x: jnp.where(acc.fallen, jnp.nan, x)
    dg = final.diag
    diag = {f"domega_td_{g}_{ax}": dg.domega_td[i, k]
            for i, g in enumerate(DOMEGA_GROUPS) for k, ax in enumerate("xyz")}
    diag |= {f"domega_td_total_{ax}": dg.domega_total_td[k] for k, ax in enumerate("xyz")}
    diag |= {f"window_moment_{w}_{ax}": v[k] for w, v in (("cmd", dg.moment_cmd), ("real", dg.moment_real))
             for k, ax in enumerate("xyz")}
    diag |= {f"tau_peak_window_{g}": dg.tau_peak_window[i] for i, g in enumerate(MOTOR_GROUPS)}
    diag |= {f"tau_peak_{g}": dg.tau_peak[i] for i, g in enumerate(MOTOR_GROUPS)}
    diag |= {"window_time": dg.window_time, "window_peak_moment_cmd": dg.peak_cmd,
             "window_peak_moment_real": dg.peak_real}
    cause = jnp.where(acc.fallen, acc.cause,
                      jnp.where(settled, metrics.Cause.NONE, metrics.Cause.NOT_SETTLED))
    return dict(
        survived=survived, fallen=acc.fallen, diverged=acc.cause == metrics.Cause.DIVERGED,
        cause=cause, t_fall=acc.t_fall, t_td=det.t_td, touched=det.touched > 0.5,
        timed_switch=det.timed_switch, impact_speed=jnp.linalg.norm(det.impact_vel),
        impact_vz=det.impact_vel[2], impact_on_obstacle=det.impact_on_obstacle,
        impact_side=det.impact_side, peak_lC=acc.peak_lC, peak_lC_pre=acc.peak_lC_pre,
        min_cop_margin=acc.min_cop_margin, final_dcm_margin=end(dcm_margin), final_com_speed=end(speed),
        torque_saturation=acc.sat_sum / jnp.maximum(acc.n_steps, 1.0),
        max_joint_speed=acc.max_joint_speed, range_violation_time=acc.range_violation_steps * mx.opt.timestep,
        max_swing_slip=acc.max_swing_slip, peak_impact_force=acc.peak_force,
        **{f"cost_{k}": v for k, v in final.cost.items()}, **diag,
    )
