"""Closed-loop rollouts: MJX physics + the whole-body controller inside one `lax.scan`.

One physics pass per step, the controller reusing its kinematics (DESIGN §6.9):
position stage → velocity stage → controller → actuation → acceleration → constraint solve →
Euler. The scan carry is minimal (qpos, qvel, qacc_warmstart, time, detector, metrics; ~100
floats), the `mjx.Data` is rebuilt from a constant template each step, so reverse-mode memory
with `remat=True` is O(horizon × carry), not O(horizon × mjx.Data).

The end-of-run metrics read the final state's CoM, CoM velocity and sole frames (`EndState`).
Every step records them of the state it starts from, and the scan runs one step more than the
horizon: that last step starts from the final state, records its `EndState` and changes
nothing else (state, time, detector and accumulators keep their values). So the final state's
kinematics are the step's own position and velocity stages, not a second tree walk after the
scan, which was a quarter of the survival rollout's XLA compile on a GPU (docs/performance.md).

What a step computes besides the physics and the controller is set by `RolloutSpec.outputs`:
"survival" keeps the touchdown detector (`touchdown`), the fall check and the accumulators of
`metrics.MetricsAcc`; "full" adds the support-hull CoP margin, `metrics.FullAcc`, the damper
diagnostics (`diagnostics`) and the cost integrands of tuning.
"""

from __future__ import annotations

import dataclasses
import math
import functools

import jax
import jax.numpy as jnp
from mujoco import mjx

from hoap2_mjx.plant import contacts, dynamics, physics
from hoap2_mjx.sim import diagnostics, metrics, replicas, support, touchdown
from hoap2_mjx.plant import scenario as scen
from hoap2_mjx.controller import schedule, wbc
from hoap2_mjx.controller.params import ControllerOptions, ControllerParams
from hoap2_mjx.plant.model import DEFAULT_JOINTS, RIGHT, ModelIndex, check_joints
from hoap2_mjx.sim.diagnostics import DOMEGA_GROUPS, MOTOR_GROUPS, DamperDiag  # noqa: F401  (importers)
from hoap2_mjx.sim.touchdown import Detector

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class RolloutSpec:
    """Static shape of a rollout (changing it recompiles).

    horizon: steps; record_every: keep signals every k steps (0 = none, metrics only);
    remat: jax.checkpoint around each step (reverse mode through long horizons);
    iterations: Newton iterations of the constraint solver (mjx.Model.opt is static; default
    physics.SOLVER_ITERATIONS, converged; physics.solve runs them in a loop reverse mode
    differentiates); solve_loop: that loop (physics.SOLVE_LOOPS): "scan" (default; reverse mode)
    or "while" (MJX's lax.while_loop, forward only: no reverse mode, no remat); joints: the joint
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

    outputs (`metrics.OUTPUTS`): what the step computes and `summarize` returns. "full" (the
    default): every metric, the cost integrals of tuning and the damper diagnostics. "survival":
    `metrics.SURVIVAL_METRICS` only (survival, fall, touchdown, impact, |l_C| peaks); the CoP
    margin, `metrics.FullAcc`, the diagnostics and the costs are not computed, and reading one of
    them from the metrics raises `metrics.MetricAbsent`. Its metrics equal the full rollout's
    bitwise (tests/test_rollout_outputs.py). Signals (record_every > 0) need "full".

    cost_cuts: times c_k after the latched touchdown [s] at which the surrogate is also read
    truncated (`tune diagnose`; outputs = "full"): the metric `cost_cut_<term>` is (K,), each
    entry the term's time integral over t < H_k = t_td + c_k, and for the fall term the penalty
    (H_k − t*)/H_k of a fall at t* < H_k: the loss of a rollout whose horizon were H_k, read from
    one rollout (before touchdown t_td is schedule.NO_TOUCHDOWN, so every cut is open).

    loss_cut: > 0: the surrogate is the loss of a horizon cut at H = t_td + loss_cut [s] after the
    latched touchdown (`[objective] cut_after_touchdown`): the cost integrals stop at H, a fall
    adds its penalty (H − t*)/H only when t* < H, and the terminal viability terms
    (`metrics.TERMINAL_TERMS`, metrics cost_<term>) are read from the state at the first step
    with t ≥ H (1 each after a fall before H). 0: the whole horizon, the terminal terms read
    from its last state. outputs = "full".

    safe_after_fall: once a rollout has fallen, the step is fed a safe state (the stand keyframe
    at rest) instead of the held fallen one and its result is discarded (the double-where
    pattern): the held state of a fall can step to NaN or inf, and a discarded NaN still reaches
    the backward pass as 0·NaN, so the case's whole first-order gradient would be non-finite and
    masked. Metrics are unchanged (every accumulator is frozen at the fall). Not with recorded
    signals (they show the held state) or after_fall. False: the held state is stepped (the
    comparison of scripts/masked_cases.py only).
    """

    horizon: int = 2500
    record_every: int = 0
    remat: bool = False
    opts: ControllerOptions = ControllerOptions()
    iterations: int = physics.SOLVER_ITERATIONS
    solve_loop: str = "scan"
    joints: str = DEFAULT_JOINTS
    grad_from: int = 0
    window: int = 0
    after_fall: bool = False
    outputs: str = "full"
    safe_after_fall: bool = True
    cost_cuts: tuple = ()
    loss_cut: float = 0.0

    def __post_init__(self):
        check_joints(self.joints)
        if self.solve_loop not in physics.SOLVE_LOOPS:
            raise ValueError(f"solve_loop={self.solve_loop!r} must be one of {physics.SOLVE_LOOPS}")
        if self.solve_loop == "while" and (self.remat or self.grad_from or self.window):
            raise ValueError("solve_loop='while' is forward only: no remat, grad_from or window")
        if self.outputs not in metrics.OUTPUTS:
            raise ValueError(f"outputs={self.outputs!r} must be one of {metrics.OUTPUTS}")
        if self.record_every and self.outputs != "full":
            raise ValueError(f"recorded signals (record_every={self.record_every}) need outputs='full'")
        if self.horizon <= 0:
            raise ValueError(f"horizon must be a positive number of steps, got {self.horizon}")
        if self.record_every < 0 or (self.record_every and self.horizon % self.record_every):
            raise ValueError(f"record_every={self.record_every} must be 0 or divide horizon={self.horizon}")
        if not 0 <= self.grad_from < self.horizon:
            raise ValueError(f"grad_from={self.grad_from} must be in [0, horizon={self.horizon})")
        if self.window < 0:
            raise ValueError(f"window={self.window} must be >= 0 (0 = no truncation)")
        if self.cost_cuts and (self.outputs != "full" or any(c < 0 for c in self.cost_cuts)):
            raise ValueError(f"cost_cuts={self.cost_cuts} must be times >= 0 after touchdown, with outputs='full'")
        if not (self.loss_cut >= 0.0 and math.isfinite(self.loss_cut)):
            raise ValueError(f"loss_cut={self.loss_cut} must be a time >= 0 after touchdown (0 = the whole horizon)")
        if self.loss_cut > 0 and self.outputs != "full":
            raise ValueError(f"loss_cut={self.loss_cut} reads the surrogate: it needs outputs='full'")
        if self.record_every and (self.grad_from or self.window):
            raise ValueError("grad_from / window apply to metrics-only rollouts (record_every = 0)")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EndState:
    """What the end-of-run metrics read of a state (the plant's, `summarize`): the CoM r_C and
    its velocity ṙ_C (`dynamics.centroidal`), the soles' site positions (2, 3) and frames
    (2, 3, 3), world frame."""
    com: Array
    com_vel: Array
    sole_pos: Array
    sole_R: Array


def _end_state(ctx: "_StepContext", d: mjx.Data, cent: dynamics.Centroidal) -> EndState:
    """EndState of d (through the velocity stage, on the plant). Where the controller's model is
    the plant, its centroidal quantities `cent` are the same function of the same d, so they are
    taken as they are (on a GPU the fused kernel's: XLA would not merge a second, XLA
    computation with it); a nominal controller model's are of another body, and the plant's own
    are computed."""
    c = cent if ctx.ctrl is ctx.plant else dynamics.centroidal(ctx.plant, d, ctx.idx, ctx.tables)
    s = ctx.idx.sole_site
    return EndState(com=c.com, com_vel=c.com_vel, sole_pos=d.site_xpos[s], sole_R=d.site_xmat[s])


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Carry:
    qpos: Array
    qvel: Array
    qacc_warmstart: Array
    time: Array
    n: Array  # () int32: steps taken (the step with n = horizon is the read step, `_simulate`)
    end: EndState  # of the state the last step started from
    det: Detector
    acc: metrics.MetricsAcc
    # outputs = "full" only (None in a survival rollout):
    full: metrics.FullAcc | None
    diag: DamperDiag | None
    margin: Array | None  # (3,) metrics.fall_margins of the last step's state (the fall-time crossing)
    cost: dict | None  # surrogate terms (metrics.COST_TERMS): time integrals held at a fall + fall penalty
    cost_cut: dict | None = None  # the same, (K,) per term, truncated at t_td + spec.cost_cuts
    terminal: dict | None = None  # metrics.TERMINAL_TERMS of the state at t_td + spec.loss_cut
    terminal_read: Array | None = None  # bool: the terminal terms are latched (H reached, or a fall)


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
    metrics: `metrics.Metrics` of scalars (`summarize`; which ones: spec.outputs); signals: dict
    of (horizon/record_every, ...) arrays, empty when spec.record_every == 0. Pure: jit / vmap (over params, scenario) / grad.
    With spec.grad_from > 0 the first grad_from steps run on stop_gradient(params, scenario)
    (forward only) and the rest continues from their final state (see RolloutSpec).
    """
    if spec.joints != idx.joints:
        raise ValueError(f"the rollout spec is for the {spec.joints!r} joint structure, the model "
                         f"index for {idx.joints!r}: use Engine.get({spec.joints!r})")
    if spec.grad_from:
        sg = jax.lax.stop_gradient
        mid, _, _ = _simulate(mx, idx, tables, sg(params), sg(scenario), sg(fall), spec, None,
                              spec.grad_from, read_end=False)
        final, signals, plan = _simulate(mx, idx, tables, params, scenario, fall, spec, sg(mid),
                                         spec.horizon - spec.grad_from, read_end=True)
    else:
        final, signals, plan = _simulate(mx, idx, tables, params, scenario, fall, spec, None, spec.horizon,
                                         read_end=True)
    return summarize(mx, idx, final, fall, plan, params, scenario, spec.outputs), signals


def stand_kinematics(mx: mjx.Model, idx: ModelIndex) -> mjx.Data:
    """`mjx.kinematics` of the `stand` keyframe at rest, t = 0: body frames, joint axes, sites.
    The same on every body model (physics.inertial_frames) and independent of every traced
    input: XLA folds it to a constant; `nominal_state` rebases it on each model."""
    d = mjx.make_data(mx).replace(qpos=jnp.asarray(idx.stand_qpos, mx.opt.timestep.dtype))
    return mjx.kinematics(mx, d)


def nominal_state(m: mjx.Model, idx: ModelIndex, kin: mjx.Data | None = None) -> mjx.Data:
    """The `stand` keyframe at rest, t = 0, on model m, through the stages the plan and the
    start read: kinematics (`kin`, the stand kinematics of any body model of m's joint
    structure; None: m's own), m's inertial frames and CoM stages (com_pos; sites, xquat,
    centroidal). qvel = qacc_warmstart = 0, as `mjx.forward` leaves them, and so cvel =
    cdof_dot = 0: `mjx.com_vel` would compute those zeros, make_data already holds them. Its
    collision, constraint and solve stages are not traced."""
    kin = stand_kinematics(m, idx) if kin is None else kin
    if kin.qpos.shape[-1] != m.nq:
        raise ValueError(f"nominal_state: stand kinematics of nq={kin.qpos.shape[-1]}, model nq={m.nq}: "
                         "use the kinematics of a model with the same joint structure")
    return mjx.com_pos(m, physics.inertial_frames(m, kin))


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


def step_input(fallen: Array, state: tuple, safe: tuple) -> tuple:
    """The state a step is fed: `safe` once fallen, else `state` (leafwise). The first where of
    the double-where pattern: the step's result is then discarded by a second where, and since
    its input is a finite, ordinary state, no 0·NaN of a fallen state's step reaches the
    gradient of the state it replaced (d(output)/d(state) is exactly 0 once fallen)."""
    return jax.tree.map(lambda s, x: jnp.where(fallen, s, x), safe, state)


def _cut(carry: Carry) -> Carry:
    """The carry with its state behind stop_gradient and the cost integrals (also the truncated
    ones) unchanged."""
    return dataclasses.replace(jax.lax.stop_gradient(carry), cost=carry.cost, cost_cut=carry.cost_cut,
                               terminal=carry.terminal)


@dataclasses.dataclass(frozen=True)
class _StepContext:
    """What every step of one rollout reads, built once by `_simulate` (trace time): the plant
    (the scenario applied), the controller's model (the plant, or the nominal body), the plan and
    the constants of the bookkeeping. tau_lim: the plant's motor limits; masks: the damper
    diagnostics' (dω, motor) group masks."""
    plant: mjx.Model
    ctrl: mjx.Model
    idx: ModelIndex
    tables: dynamics.BodyTables
    params: ControllerParams
    scenario: scen.Scenario
    fall: metrics.FallCriteria
    spec: RolloutSpec
    plan: wbc.Plan
    torso_z0: Array
    dt: Array
    joint_range: Array
    tau_lim: Array
    masks: tuple


def _physics_and_control(ctx: _StepContext, d: mjx.Data, det: Detector):
    """One physics pass with the controller inside (module docstring) -> (d, cmd, d1, d2): d the
    state through the velocity stage (what the controller and the fall check read), d1 through
    the constraint solve (the contact forces), d2 the next state (Euler)."""
    plant, spec = ctx.plant, ctx.spec
    fused_solves = physics.fused_solves_on(plant, spec.opts.cholesky_kernel)
    d = physics.fwd_position(plant, d, fused_solves)  # mjx.fwd_position (without factor_m where the solves are fused)
    d = mjx.fwd_velocity(plant, d)
    # the controller, on its model (the plant's body, or the nominal body's inertial stages)
    d_ctrl = d if ctx.ctrl is plant else scen.inertial_state(ctx.ctrl, d)
    cmd = wbc.control(ctx.ctrl, d_ctrl, ctx.idx, ctx.tables, ctx.params, ctx.plan, det.touched, det.t_td, spec.opts,
                      touchdown.impact_speed(det), touchdown.contact_height(det, ctx.plan.swing_goal[2]))
    d1 = mjx.fwd_actuation(plant, d.replace(ctrl=cmd.tau))
    d1 = physics.fwd_acceleration(plant, d1, fused_solves)  # mjx's stage less its xfrc_applied Jacobians (0)
    with jax.named_scope("solve"):  # the name mjx.forward gives it (jobs/gpu_trace stages)
        # mjx.solve, its iterations in a loop reverse mode differentiates
        d1 = physics.solve(plant, d1, spec.solve_loop, fused_solves)
    d2 = mjx.euler(plant, d1)
    return d, cmd, d1, d2


def _survival_bookkeeping(ctx: _StepContext, carry: Carry, d: mjx.Data, cmd: wbc.Command, d1: mjx.Data,
                          d2: mjx.Data):
    """The bookkeeping of every rollout: the touchdown detector (on the contact forces of d1) and
    the fall check (on the state d at the start of the step; divergence on the result d2) ->
    (contact forces, detector, metrics.MetricsAcc, ok: d2 finite, (finite, fall-site clearance,
    torso height) for the full bookkeeping)."""
    idx, fall, plan, scenario, dt = ctx.idx, ctx.fall, ctx.plan, ctx.scenario, ctx.dt
    det = carry.det
    # named scopes "rollout_<stage>": the per-step bookkeeping, apart in jobs/gpu_trace
    with jax.named_scope("rollout_detector"):
        cf = contacts.contact_forces(ctx.plant, d1, idx, cmd.feet.pos)
        det_new = touchdown.update_detector(det, ctx.params, d2.time, dt, cf, idx, cmd.feet.twist[RIGHT, :3],
                                            scenario.touchdown_force_offset, scenario.touchdown_latency,
                                            z_sole=cmd.feet.pos[RIGHT, 2])

    with jax.named_scope("rollout_fall"):
        # fall check on the state at the start of this step; divergence on the step's result
        ok = jnp.all(jnp.isfinite(d2.qpos)) & jnp.all(jnp.isfinite(d2.qvel))
        finite = ok & jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
        site = d.site_xpos[idx.fall_site]
        ground = scen.ground_height(scenario, plan.landing_heel_x, site[:, :2])
        clear = site[:, 2] - ground - jnp.asarray(idx.fall_radius, dt.dtype)
        torso_z = d.xpos[idx.torso_body, 2]
        # a magnitude no physical robot reaches marks the state non-physical (Cause.BLOWUP)
        blowup = metrics.blown_up(fall, joint_speed=d.qvel[idx.joint_dadr], torque=cmd.tau,
                                  torso_z=torso_z)
        cause = metrics.fall_cause(fall, torso_z, ctx.torso_z0, d.xmat[idx.torso_body, 2, 2], clear,
                                   carry.acc.flight_time, finite, blowup)
        swing_xy = d.site_xpos[idx.sole_site[RIGHT], :2]
        acc = metrics.update_acc(
            carry.acc, fall, t=d.time, dt=dt, cause_now=cause, touched=det.touched > 0.5,
            foot_force=cf.foot_force, l_C_norm=jnp.linalg.norm(cmd.cent.l_C),
            contact=det.first_contact,
            off_obstacle=scen.has_obstacle(scenario)
            & (scen.ground_height(scenario, plan.landing_heel_x, swing_xy) <= 0.0))
    return cf, det_new, acc, ok, (finite, clear, torso_z)


def _full_bookkeeping(ctx: _StepContext, carry: Carry, d: mjx.Data, cmd: wbc.Command, cf: contacts.ContactForces,
                      acc: metrics.MetricsAcc, alive: Array, fs: tuple, t_end: Array, cuts: Array | None):
    """outputs = "full": the CoP margin, the effort metrics, the damper diagnostics, the cost
    integrals of tuning and the terminal terms of this step -> (the Carry fields, the CoP).
    fs: (finite, fall-site clearance, torso height) of `_survival_bookkeeping`."""
    idx, fall, plan, spec, dt, det = ctx.idx, ctx.fall, ctx.plan, ctx.spec, ctx.dt, carry.det
    finite, clear, torso_z = fs
    torso_z0, jr, tau_lim = ctx.torso_z0, ctx.joint_range, ctx.tau_lim
    with jax.named_scope("rollout_full"):
        loaded = cf.foot_force > fall.unloaded_force
        cop = contacts.cop_on_plane(cf.force, cf.pos)
        pts = support.support_points(cmd.feet.pos, cmd.feet.R, idx.sole_half_extent, loaded)
        margin = support.hull_margin(cop, pts)
        theta = d.qpos[idx.joint_qadr]
        facc = metrics.update_full_acc(
            carry.full, fall, alive=~carry.acc.fallen, t=d.time, touched=det.touched > 0.5,
            t_td=det.t_td, foot_force=cf.foot_force, cop_margin=margin,
            sat_frac=jnp.mean(jnp.abs(cmd.tau_raw) > tau_lim),
            joint_speed=jnp.max(jnp.abs(d.qvel[idx.joint_dadr])),
            range_violation=jnp.any((theta < jr[:, 0]) | (theta > jr[:, 1])),
            swing_slip=jnp.where((det.touched > 0.5) & loaded[RIGHT],
                                 jnp.linalg.norm(cmd.feet.twist[RIGHT, :2]), 0.0))
        # the schedule's damper window [t_td + δ, t_td + δ + Δ), also when the damper is off, so
        # that a run without the damper is measured over the same interval
        in_window = schedule.damper_window(ctx.params.schedule, d.time, det.t_td, 0.0,
                                           touchdown.impact_speed(det)) > 0.5
        dom_masks, motor_masks = ctx.masks
        diag = diagnostics.update_diag(
            carry.diag, alive=alive, touched=det.touched > 0.5, in_window=in_window, dt=dt, cmd=cmd,
            dtheta=d.qvel[idx.joint_dadr], cf=cf, dom_masks=dom_masks, motor_masks=motor_masks)
        terms = metrics.smooth_terms(
            fall, torso_z=torso_z, torso_z0=torso_z0, torso_Rzz=d.xmat[idx.torso_body, 2, 2],
            touched=det.touched, l_C=cmd.cent.l_C, dcm_err=cmd.r_X - cmd.r_X_des,
            cop_margin=margin, loaded=jnp.any(loaded), tau_raw=cmd.tau_raw,
            tau_lim=tau_lim,
            arm_dev=(theta - plan.theta0)[idx.arm_joints])
        integrate = finite & (~carry.acc.fallen | spec.after_fall)
        # the loss's horizon: T, or H = t_td + loss_cut (open while t < H; t_td is
        # schedule.NO_TOUCHDOWN before the latch, so the cut is open before touchdown)
        h_loss = det.t_td + spec.loss_cut if spec.loss_cut > 0 else t_end
        open_loss = d.time < h_loss
        cost = {k: carry.cost[k] + dt * jnp.where(integrate & open_loss, v, 0.0) for k, v in terms.items()}
        # one terminal penalty at the fall: (H − t*)/H, t* the interpolated crossing time
        fall_m = metrics.fall_margins(fall, torso_z=torso_z, torso_z0=torso_z0,
                                      torso_Rzz=d.xmat[idx.torso_body, 2, 2], site_clear=clear)
        new_fall = acc.fallen & ~carry.acc.fallen & (not spec.after_fall)
        t_star = metrics.fall_time(acc.cause, carry.margin, fall_m, d.time, dt)
        pen = jnp.where(t_star < h_loss, metrics.fall_penalty(t_star, h_loss), 0.0)
        cost["fall"] = carry.cost["fall"] + jnp.where(new_fall, pen, 0.0)
        # terminal viability: the state's terms until latched at H (or at a fall: 1 each)
        dcm_margin = support.hull_margin(cmd.r_X[:2], pts)
        now = metrics.terminal_terms(fall, dcm_margin=dcm_margin, l_C=cmd.cent.l_C,
                                     torso_Rzz=d.xmat[idx.torso_body, 2, 2],
                                     torso_omega_xy=d.cvel[idx.torso_body, :2])
        fell = carry.acc.fallen & (not spec.after_fall)
        now = {k: jnp.where(fell | ~finite | ~jnp.isfinite(v), 1.0, v) for k, v in now.items()}
        terminal = {k: jnp.where(carry.terminal_read, carry.terminal[k], v) for k, v in now.items()}
        terminal_read = carry.terminal_read | fell | (d.time >= h_loss)
        cost_cut = None
        if cuts is not None:  # the same integrals and penalty at the horizons H_k = t_td + c_k
            h_k = det.t_td + cuts
            open_k = d.time < h_k
            cost_cut = {k: carry.cost_cut[k] + dt * jnp.where(integrate & open_k, v, 0.0)
                        for k, v in terms.items()}
            pen_k = jnp.where(t_star < h_k, metrics.fall_penalty(t_star, h_k), 0.0)
            cost_cut["fall"] = carry.cost_cut["fall"] + jnp.where(new_fall, pen_k, 0.0)
    fields = dict(full=facc, diag=diag, margin=fall_m, cost=cost, cost_cut=cost_cut, terminal=terminal,
                  terminal_read=terminal_read)
    return fields, cop


def _simulate(mx, idx, tables, params, scenario, fall, spec: RolloutSpec, start: Carry | None,
              length: int, *, read_end: bool):
    """`length` steps from `start` (None: the stand keyframe at t = 0) -> (final carry, signals,
    plan). Truncation windows (spec.window) cut the gradient through the state every window steps.
    read_end: the scan runs one step more, the read step (the one with carry.n = spec.horizon,
    which must be the last of the `length`): it records the final state's EndState and leaves
    every other field of the carry as it is (the module docstring)."""
    dtype = mx.opt.timestep.dtype
    if spec.iterations != mx.opt.iterations:
        mx = mx.replace(opt=mx.opt.replace(iterations=spec.iterations))
    # the obstacle sits at the nominal landing heel (kinematic: the same for every body model);
    # the plan is the controller's, computed on its model (the plant's body, or the nominal one)
    kin = stand_kinematics(mx, idx)  # one tree walk for the heel and the plan (a constant)
    heel = wbc.landing_heel_x(kin, idx, params.step)
    plant = scen.apply_scenario(mx, scenario, idx, heel)
    ctrl = scen.controller_model(mx, plant, scenario, idx, heel, spec.opts.controller_model)
    d_nom = nominal_state(ctrl, idx, kin)
    plan = wbc.make_plan(ctrl, d_nom, idx, params, tables)
    template = mjx.make_data(plant)
    torso_z0 = d_nom.xpos[idx.torso_body, 2]
    dt = plant.opt.timestep
    ctx = _StepContext(plant=plant, ctrl=ctrl, idx=idx, tables=tables, params=params, scenario=scenario,
                       fall=fall, spec=spec, plan=plan, torso_z0=torso_z0, dt=dt,
                       joint_range=jnp.asarray(idx.joint_range, dtype),
                       tau_lim=plant.actuator_ctrlrange[:, 1],  # the plant's motor limits (scenario)
                       masks=diagnostics.group_masks(idx))
    full = spec.outputs == "full"

    # the state a fallen rollout's (discarded) step is fed: the stand keyframe at rest
    substitute = spec.safe_after_fall and not spec.after_fall and not spec.record_every
    safe_q, safe_v = d_nom.qpos, jnp.zeros_like(d_nom.qvel)

    def step(carry: Carry, _):
        q_in, v_in, w_in = carry.qpos, carry.qvel, carry.qacc_warmstart
        if substitute:  # double where: no NaN of a fallen state reaches the backward pass
            q_in, v_in, w_in = step_input(carry.acc.fallen, (q_in, v_in, w_in), (safe_q, safe_v, safe_v))
        d = template.replace(qpos=q_in, qvel=v_in, qacc_warmstart=w_in, time=carry.time)
        d, cmd, d1, d2 = _physics_and_control(ctx, d, carry.det)
        cf, det_new, acc, ok, fs = _survival_bookkeeping(ctx, carry, d, cmd, d1, d2)
        read = carry.n >= spec.horizon  # the read step: only `end` changes (`_simulate`)
        hold = lambda new, old: jax.tree.map(lambda a, b: jnp.where(read, b, a), new, old)
        acc = hold(acc, carry.acc)

        # The rollout ends at a fall (or divergence): from the step that detected it the state,
        # the detector and every cost integrand are frozen at their values there, so nothing
        # integrates a fallen robot (no limp flailing, no blow-up); the scan keeps its length.
        alive = ~acc.fallen
        live = (alive | spec.after_fall) & ~read  # after_fall: the pre-issue-13 surrogate (comparison only)
        keep = lambda new, old: jnp.where(ok & live, new, old)
        new = Carry(qpos=keep(d2.qpos, carry.qpos), qvel=keep(d2.qvel, carry.qvel),
                    qacc_warmstart=keep(d2.qacc_warmstart, carry.qacc_warmstart),
                    time=hold(d2.time, carry.time), n=carry.n + 1, end=_end_state(ctx, d, cmd.cent),
                    det=jax.tree.map(keep, det_new, carry.det), acc=acc,
                    full=None, diag=None, margin=None, cost=None)
        if not full:
            return new, None
        fields, cop = _full_bookkeeping(ctx, carry, d, cmd, cf, acc, alive, fs, t_end, cuts)
        new = dataclasses.replace(new, **hold(fields, {k: getattr(carry, k) for k in fields}))
        sig = _signals(d, cmd, cf, carry.det, cop) if spec.record_every else None
        return new, sig

    body = jax.checkpoint(step) if spec.remat else step
    t_end = spec.horizon * dt  # the rollout ends at T (it starts at t = 0)
    cuts = jnp.asarray(spec.cost_cuts, dtype) if spec.cost_cuts else None
    # a replica's start: encoder-level noise on the joint angles and speeds (0: the keyframe)
    dq, dv = replicas.initial_noise(scenario, len(idx.joint_qadr), len(idx.joint_dadr), dtype)
    q0 = replicas.add_noise(d_nom.qpos, jnp.asarray(idx.joint_qadr), dq, scenario.init_joint_angle)
    v0 = replicas.add_noise(d_nom.qvel, jnp.asarray(idx.joint_dadr), dv, scenario.init_joint_speed)
    carry0 = start if start is not None else Carry(
        qpos=q0, qvel=v0, qacc_warmstart=d_nom.qacc_warmstart,
        time=d_nom.time, n=jnp.zeros((), jnp.int32),
        end=EndState(com=jnp.zeros(3, dtype), com_vel=jnp.zeros(3, dtype), sole_pos=jnp.zeros((2, 3), dtype),
                     sole_R=jnp.zeros((2, 3, 3), dtype)),
        det=touchdown.init_detector(dtype), acc=metrics.init_acc(dtype),
        full=metrics.init_full_acc(dtype) if full else None,
        diag=diagnostics.init_diag(dtype) if full else None,
        margin=jnp.ones(3, dtype) if full else None,
        cost={k: jnp.zeros((), dtype) for k in metrics.COST_TERMS} if full else None,
        cost_cut={k: jnp.zeros(len(spec.cost_cuts), dtype) for k in metrics.COST_TERMS} if spec.cost_cuts else None,
        terminal={k: jnp.ones((), dtype) for k in metrics.TERMINAL_TERMS} if full else None,
        terminal_read=jnp.zeros((), bool) if full else None)
    carry0 = _batched_like(carry0, (params, scenario))
    steps = length + read_end
    if spec.record_every:
        def outer(carry, _):
            carry, sig = jax.lax.scan(body, carry, None, length=spec.record_every)
            return carry, jax.tree.map(lambda x: x[-1], sig)

        # the read step as one more round of record_every steps: every one of them is a read
        # step (carry.n >= horizon), and its record is dropped
        rounds = length // spec.record_every
        final, signals = jax.lax.scan(outer, carry0, None, length=rounds + read_end)
        return final, jax.tree.map(lambda x: x[:rounds], signals), plan
    if spec.window and length > spec.window:
        # one scan, the cut inside it (the step is traced and compiled once): at steps
        # i = 0, W, 2W, ... the carry is where(cut, _cut(carry), carry): the same values
        # (bitwise), d/dcarry = 0 there and 1 elsewhere, i.e. truncated backpropagation. Not
        # before the read step (its acc would lose the derivatives t_fall carries).
        def taped(carry, i):
            cut = ((i % spec.window) == 0) & (i < length)
            carry = jax.tree.map(lambda a, b: jnp.where(cut, a, b), _cut(carry), carry)
            return body(carry, None)

        final, _ = jax.lax.scan(taped, carry0, jnp.arange(steps, dtype=jnp.int32))
    else:
        final, _ = jax.lax.scan(body, carry0, None, length=steps)
    return final, {}, plan


def summarize(mx, idx, final: Carry, fall: metrics.FallCriteria, plan: wbc.Plan,
              params: ControllerParams, scenario: scen.Scenario, outputs: str = "full") -> metrics.Metrics:
    """Per-rollout metrics from the final carry (all scalars): `metrics.SURVIVAL_METRICS`, and
    with outputs = "full" every other metric too (a survival rollout's carry has none of them)."""
    # the final state's CoM and sole frames, on the plant (the true body), as the read step
    # recorded them (`_simulate`): no kinematics pass of its own
    e = final.end
    dcm = e.com + plan.dcm.T_X * e.com_vel
    pts = support.support_points(e.sole_pos, e.sole_R, idx.sole_half_extent, jnp.ones(2, bool))
    dcm_margin = support.hull_margin(dcm[:2], pts)
    speed = jnp.linalg.norm(e.com_vel)
    acc = final.acc
    settled = (speed < fall.final_speed) & (dcm_margin > 0)
    survived = ~acc.fallen & settled
    # end-of-run state metrics of a fallen rollout are not applicable: NaN, never a number
    end = lambda x: jnp.where(acc.fallen, jnp.nan, x)
    cause = jnp.where(acc.fallen, acc.cause,
                      jnp.where(settled, metrics.Cause.NONE, metrics.Cause.NOT_SETTLED))
    det = touchdown.detector_metrics(final.det)
    mode = metrics.fall_mode(cause=cause, fallen=acc.fallen, contact_at_fall=acc.contact_at_fall,
                             off_obstacle_at_fall=acc.off_obstacle_at_fall,
                             impact_side=det["impact_side"], impact_on_obstacle=det["impact_on_obstacle"],
                             obstacle=scen.has_obstacle(scenario))
    out = dict(
        survived=survived, fallen=acc.fallen, diverged=acc.cause == metrics.Cause.DIVERGED,
        blowup=acc.cause == metrics.Cause.BLOWUP, cause=cause, fall_mode=mode, t_fall=acc.t_fall, **det,
        peak_lC=acc.peak_lC, peak_lC_pre=acc.peak_lC_pre,
        final_dcm_margin=end(dcm_margin), final_com_speed=end(speed),
        # the swing sole's first contact above the planned landing [m] (NaN: none)
        contact_height=jnp.where(final.det.first_contact,
                                 touchdown.contact_height(final.det, plan.swing_goal[2]), jnp.nan))
    if outputs == "full":
        fa = final.full
        out |= dict(
            min_cop_margin=fa.min_cop_margin,
            torque_saturation=fa.sat_sum / jnp.maximum(fa.n_steps, 1.0),
            max_joint_speed=fa.max_joint_speed, range_violation_time=fa.range_violation_steps * mx.opt.timestep,
            max_swing_slip=fa.max_swing_slip, peak_impact_force=fa.peak_force,
            **{f"cost_{k}": v for k, v in (final.cost | final.terminal).items()},
            **diagnostics.diag_metrics(final.diag))
        if final.cost_cut is not None:
            out |= {f"cost_cut_{k}": v for k, v in final.cost_cut.items()}
    return metrics.Metrics(out, outputs)
