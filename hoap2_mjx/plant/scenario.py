"""Scenario = the plant's variation: obstacle, contact, mass. One function applies it.

`apply_scenario(mx, scenario, landing_heel_x)` is the single place where a scenario changes
the `mjx.Model`; it only writes `jax.Array` fields, so it vmaps over a batch of scenarios
without recompiling (NumPy fields of mjx.Model are structural and are never touched here).

Varied fields:
  body_mass, body_ipos, body_iquat, body_inertia and every field MuJoCo derives from them
                        the body model `body_model` (plant/bodies.py: a code into the stacked
                        table of compiled inertial sets)
  geom_pos[obstacle]    top face at `obstacle_height` (0 = flat: sunk 1 cm below the floor)
  geom_size[obstacle]   half length along x (`obstacle_length` / 2); also geom_rbound
  geom_pos[landing_floor]  the right sole's floor: z = 0, or a step down's depth
                        (`obstacle_height` < 0: the obstacle box is then the upper level,
                        `step_down_box`)
  pair_friction         tangential friction of every sole pair
  pair_solref           contact time constant and damping ratio of every sole pair
  body_mass, body_inertia  the torso scaled by `torso_mass_scale` after the body model. The
                        compiler-derived fields (body_invweight0, dof_invweight0, dof_M0,
                        body_subtreemass, actuator_acc0, stat.*) stay the body model's, by
                        decision: MuJoCo derives them in C (mj_setConst at qpos0), not
                        traceable, and the step reads only the constraint regularisation
                        from them. Measured with mj_setConst (authors_as_run, welded): at
                        scale 0.8 / 1.2 the soles' body_invweight0 (the only bodies in
                        contact pairs) moves by 0.24 % / 0.22 %, the torso's by 10 % / 8 %
                        (no contact pair), stat.meaninertia by 0 (to float32).
  actuator_ctrlrange    ±(motor torque limit) per joint: min(torque_limit, its group's limit)
  dof_armature          every hinge's rotor inertia `armature`
  dof_damping           every hinge's viscous damping `joint_damping`

Motor limits (REFERENCE §6, SOURCES item 12): the authors' Choreonoid model has no torque limit
and their torque goes straight to the simulator, so the default plant has none (inf, written
"none" in TOML). The ±9 N·m of the MJCF is a Webots placeholder, not a measured HOAP-2 value:
it stays available as the named plant "webots_9Nm" (PLANTS). The controller clips its torque
at the plant's limit (it reads `actuator_ctrlrange` of the model it is given), so the recorded
torque is the applied one. Everything here is data: a sweep over any field, limits included,
compiles once.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from mujoco import mjx

from hoap2_mjx.fields import documented
from hoap2_mjx.plant import bodies, physics
from hoap2_mjx.plant.model import ModelIndex

OBSTACLE_HALF_HEIGHT = 0.05  # m; the box is 0.1 m tall, only its top face matters
OBSTACLE_HALF_WIDTH = 0.05  # m; centred 11 mm outside the landing foot's line (y = -0.05)
OBSTACLE_CENTER_Y = -0.05  # m; inner edge at y = 0, 8 mm clear of the stance sole
FLAT_SINK = 0.01  # m; height 0 puts the top 1 cm below the floor (no doubled constraints)
FLAT_THRESHOLD = 1e-4  # m; heights of at most this size are "flat ground"
STEP_LEVEL_LENGTH = 1.0  # m; a step down's upper level: from 1 m behind the edge (the right foot starts on it)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scenario:
    """Plant variation (all floats, so a batch is a Scenario of arrays).

    obstacle_height:   top of the obstacle above the floor (m); 0 = flat ground.
    obstacle_offset:   rear edge of the obstacle relative to the nominal landing heel (m,
                       world x; negative = behind the heel, so the sole lands on the top face).
    obstacle_length:   length along x (m).
    friction:          sole-floor / sole-obstacle tangential friction coefficient.
    contact_timeconst: solref time constant (s); >= 2 dt for stability.
    contact_dampratio: solref damping ratio.
    body_model:        code of the body model (bodies.BODY_MODELS; the config names it): the
                       inertials of every body. Default: the authors' model as their simulator
                       ran it.
    torso_mass_scale:  plant torso mass (and inertia) multiplier, after the body model.
    torque_limit:      motor torque limit of every joint (N·m); inf = none (the authors' plant).
    torque_limit_legs, torque_limit_arms, torque_limit_torso: per-group limits (N·m; legs =
                       12 leg joints, arms = shoulders, elbows, wrists, torso = waist and neck);
                       a joint's limit is min(torque_limit, its group's limit).
    armature:          rotor inertia of every hinge (kg·m²; the MJCF's 5e-4, see its comment).
    joint_damping:     viscous damping of every hinge (N·m·s/rad; the MJCF has none).
    init_seed, init_joint_angle, init_joint_speed, touchdown_force_offset, touchdown_latency:
                       a replica's perturbations (sim/replicas.py): start-state noise (seeded,
                       σ per joint), the touchdown sensor's force offset and extra step of
                       latency. All 0: the unperturbed rollout, bitwise.
    """

    obstacle_height: float = documented(0.02, 'm',
        'top of the obstacle above the floor; 0 = flat ground; < 0 = a step down of that depth '
        '(the landing floor below the level the robot stands on, its edge at obstacle_offset)')
    obstacle_offset: float = documented(-0.01, 'm',
        'rear edge of the obstacle relative to the nominal landing heel (world x; < 0 = '
        'behind)')
    obstacle_length: float = documented(0.2, 'm', 'obstacle length along x')
    friction: float = documented(1.0, '-', 'sole-floor / sole-obstacle tangential friction coefficient')
    contact_timeconst: float = documented(0.005, 's', 'contact solref time constant')
    contact_dampratio: float = documented(1.0, '-', 'contact solref damping ratio')
    body_model: float = documented(float(bodies.code(bodies.DEFAULT_BODY_MODEL)), '-',
        '"authors_as_run" (default: the authors\' HOAP-2 as their simulator ran it, 6.24 '
        'kg, lumped-trunk inertia about 3.6x physical, a known error in their file), '
        '"authors" (the same masses, physically consistent trunk) or "webots" (the MJCF\'s'
        " Webots masses, 7.16 kg): every body's mass, COM and inertia (plant/bodies.py)")
    torso_mass_scale: float = documented(1.0, '-',
        'plant torso mass and inertia multiplier, after the body model (the controller '
        'follows it unless options.controller_model = "nominal"). The fields MuJoCo\'s '
        'compiler derives (body_invweight0, dof_invweight0, ...) stay the body model\'s: '
        'they set only the contact regularisation, and the soles\' (the bodies in contact) '
        'move by < 0.25 % at scale 0.8-1.2 (mj_setConst)')
    torque_limit: float = documented(math.inf, 'N m',
        'motor torque limit of every joint; "none" = no limit (the authors\' Choreonoid '
        'plant)')
    torque_limit_legs: float = documented(math.inf, 'N m',
        'limit of the 12 leg motors (a joint gets min(torque_limit, its group\'s)); "none"'
        ' = no limit')
    torque_limit_arms: float = documented(math.inf, 'N m',
        'limit of the shoulder, elbow and wrist motors; "none" = no limit')
    torque_limit_torso: float = documented(math.inf, 'N m',
        'limit of the waist and neck motors; "none" = no limit')
    armature: float = documented(5e-4, 'kg m²',
        "rotor inertia of every hinge (the MJCF's value; plant and controller model)")
    joint_damping: float = documented(0.0, 'N m s/rad',
        'viscous damping of every hinge (plant and controller model)')
    # replica perturbations (sim/replicas.py writes them; 0 = none, the unperturbed rollout)
    init_seed: float = documented(0.0, '-',
        'seed (an integer) of the start-state noise of init_joint_angle / init_joint_speed')
    init_joint_angle: float = documented(0.0, 'rad',
        'σ of the noise on every joint angle of the start state (encoder level)')
    init_joint_speed: float = documented(0.0, 'rad/s',
        'σ of the noise on every joint speed of the start state')
    touchdown_force_offset: float = documented(0.0, 'N',
        'offset of the touchdown sensor\'s swing-sole force reading')
    touchdown_latency: float = documented(0.0, 'steps',
        'extra latency of the touchdown sensor: 0 or 1 step (reads the solve before the last)')


# Named plants: the scenario fields a preset sets ([scenario] plant = "..."; other keys override).
_NO_LIMITS = {"torque_limit": math.inf, "torque_limit_legs": math.inf,
              "torque_limit_arms": math.inf, "torque_limit_torso": math.inf}
PLANTS: dict[str, dict[str, float]] = {
    "choreonoid": _NO_LIMITS,  # the authors' simulator: no motor limit (default)
    "webots_9Nm": {**_NO_LIMITS, "torque_limit": 9.0},  # the Webots model's uniform placeholder
}
DEFAULT_PLANT = "choreonoid"


def plant(name: str, **overrides) -> Scenario:
    """The Scenario of a named plant (PLANTS), with field overrides."""
    return Scenario(**{**PLANTS[name], **overrides})


MOTOR_GROUPS = ("legs", "arms", "torso")  # torque_limit_{group}; codes of model.joint_group


def group_torque_limits(scenario: Scenario) -> jax.Array:
    """(3,) motor limit of each MOTOR_GROUPS group: min(torque_limit, the group's) [N·m]."""
    groups = jnp.stack([jnp.asarray(getattr(scenario, f"torque_limit_{g}"), jnp.float32)
                        for g in MOTOR_GROUPS])
    return jnp.minimum(jnp.asarray(scenario.torque_limit, jnp.float32), groups)


def joint_torque_limits(scenario: Scenario, idx: ModelIndex) -> jax.Array:
    """(n,) motor limit of each joint: its group's limit (group_torque_limits) [N·m]."""
    return group_torque_limits(scenario)[jnp.asarray(idx.joint_group)]


def obstacle_top(scenario: Scenario) -> jax.Array:
    """World z of the obstacle box's top face: h; 0 for a step down (the box is the upper
    level); -FLAT_SINK for flat ground."""
    h = jnp.asarray(scenario.obstacle_height)
    return jnp.where(has_obstacle(scenario), h, jnp.where(has_step_down(scenario), 0.0, -FLAT_SINK))


def has_obstacle(scenario: Scenario) -> jax.Array:
    """An obstacle above the floor (bool): height > FLAT_THRESHOLD (else flat ground or a step down)."""
    return jnp.asarray(scenario.obstacle_height) > FLAT_THRESHOLD


def has_step_down(scenario: Scenario) -> jax.Array:
    """A step down (bool): height < −FLAT_THRESHOLD, the landing floor |h| below the stance level."""
    return jnp.asarray(scenario.obstacle_height) < -FLAT_THRESHOLD


def landing_floor_z(scenario: Scenario) -> jax.Array:
    """World z of the right sole's floor: the step's depth h < 0, else 0 (the floor)."""
    return jnp.where(has_step_down(scenario), jnp.asarray(scenario.obstacle_height), 0.0)


def obstacle_box(scenario: Scenario, landing_heel_x: float) -> tuple[jax.Array, jax.Array]:
    """(centre (3,), half-size (3,)) of the obstacle box in the world frame.

    An obstacle (h > 0) or flat ground: obstacle_length long from its rear edge at the landing
    heel + obstacle_offset. A step down (h < 0): the upper level the right foot starts on, its
    top at z = 0, STEP_LEVEL_LENGTH long and ending at that edge (the drop: the floor beyond it,
    `landing_floor_z`, is |h| lower); the stance sole stays on the floor at z = 0."""
    length = jnp.where(has_step_down(scenario), STEP_LEVEL_LENGTH, jnp.asarray(scenario.obstacle_length))
    half_x = 0.5 * length
    edge = landing_heel_x + jnp.asarray(scenario.obstacle_offset)
    cx = jnp.where(has_step_down(scenario), edge - half_x, edge + half_x)
    center = jnp.stack([cx, jnp.asarray(OBSTACLE_CENTER_Y), obstacle_top(scenario) - OBSTACLE_HALF_HEIGHT])
    half = jnp.stack([half_x, jnp.asarray(OBSTACLE_HALF_WIDTH), jnp.asarray(OBSTACLE_HALF_HEIGHT)])
    return center, half


def ground_height(scenario: Scenario, landing_heel_x: float, xy: jax.Array) -> jax.Array:
    """Height of the ground below world points xy (..., 2): the obstacle's top where it is, the
    floor (0) elsewhere; for a step down, the landing floor's depth beyond the edge."""
    center, half = obstacle_box(scenario, landing_heel_x)
    inside = jnp.all(jnp.abs(xy - center[:2]) <= half[:2], axis=-1)
    edge = landing_heel_x + jnp.asarray(scenario.obstacle_offset)
    beyond = has_step_down(scenario) & (xy[..., 0] >= edge)
    floor = jnp.where(beyond, landing_floor_z(scenario), 0.0)
    return jnp.where(inside & has_obstacle(scenario), jnp.maximum(obstacle_top(scenario), 0.0), floor)


def apply_scenario(mx: mjx.Model, scenario: Scenario, idx: ModelIndex,
                   landing_heel_x: float) -> mjx.Model:
    """Return `mx` with the scenario written into its (batchable) array fields."""
    g = idx.obstacle_geom
    center, half = obstacle_box(scenario, landing_heel_x)
    geom_pos = mx.geom_pos.at[g].set(center)
    geom_size = mx.geom_size.at[g].set(half)
    geom_rbound = mx.geom_rbound.at[g].set(jnp.linalg.norm(half))
    geom_pos = geom_pos.at[idx.landing_floor_geom, 2].set(landing_floor_z(scenario))
    mu = jnp.asarray(scenario.friction)
    pair_friction = mx.pair_friction.at[:, 0].set(mu).at[:, 1].set(mu)
    pair_solref = (mx.pair_solref.at[:, 0].set(scenario.contact_timeconst)
                   .at[:, 1].set(scenario.contact_dampratio))
    mx = bodies.apply(mx, idx.body_models, scenario.body_model)
    b = idx.torso_body
    s = jnp.asarray(scenario.torso_mass_scale)
    body_mass = mx.body_mass.at[b].multiply(s)
    body_inertia = mx.body_inertia.at[b].multiply(s)
    lim = joint_torque_limits(scenario, idx).astype(mx.actuator_ctrlrange.dtype)
    ctrlrange = jnp.stack([-lim, lim], axis=-1)  # actuator k drives joint k (model.index checks)
    jd = jnp.asarray(idx.joint_dadr)
    dof_armature = mx.dof_armature.at[jd].set(scenario.armature)
    dof_damping = mx.dof_damping.at[jd].set(scenario.joint_damping)
    return mx.replace(geom_pos=geom_pos, geom_size=geom_size, geom_rbound=geom_rbound,
                      pair_friction=pair_friction, pair_solref=pair_solref,
                      body_mass=body_mass, body_inertia=body_inertia,
                      actuator_ctrlrange=ctrlrange, dof_armature=dof_armature,
                      dof_damping=dof_damping)


def controller_model(mx: mjx.Model, plant: mjx.Model, scenario: Scenario, idx: ModelIndex,
                     landing_heel_x, which: str) -> mjx.Model:
    """The model the controller computes with (ControllerOptions.controller_model): "plant" =
    the simulated body; "nominal" = the plant with the default body model and an unscaled torso
    (motor limits, armature, damping stay the plant's: the controller knows its motors)."""
    if which == "plant":
        return plant
    nominal = dataclasses.replace(scenario, body_model=float(bodies.code(bodies.DEFAULT_BODY_MODEL)),
                                  torso_mass_scale=1.0)
    return apply_scenario(mx, nominal, idx, landing_heel_x)


def inertial_state(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """`d` (a state of a model with m's kinematic tree: another body model) with the stages that
    depend on the inertials redone on model `m`: the body COM frames xipos / ximat
    (physics.inertial_frames: the body frames are the same), subtree COMs and c-frame inertias
    (com_pos), the joint-space inertia qM (crb, armature included), c-frame velocities
    (com_vel), bias forces (rne): everything the controller reads."""
    return mjx.rne(m, mjx.com_vel(m, mjx.crb(m, mjx.com_pos(m, physics.inertial_frames(m, d)))))


def apply_scenario_mj(m, scenario: Scenario, idx: ModelIndex, landing_heel_x: float):
    """The same edit on a copy of a CPU `mujoco.MjModel` (rendering, MuJoCo C checks)."""

    import numpy as np

    out = bodies.apply_mj(m, idx.body_models, int(round(float(scenario.body_model))))
    center, half = obstacle_box(scenario, landing_heel_x)
    g = idx.obstacle_geom
    out.geom_pos[g] = np.asarray(center)
    out.geom_size[g] = np.asarray(half)
    out.geom_rbound[g] = float(np.linalg.norm(np.asarray(half)))
    out.geom_pos[idx.landing_floor_geom, 2] = float(landing_floor_z(scenario))
    out.pair_friction[:, :2] = float(scenario.friction)
    out.pair_solref[:, 0] = float(scenario.contact_timeconst)
    out.pair_solref[:, 1] = float(scenario.contact_dampratio)
    out.body_mass[idx.torso_body] *= float(scenario.torso_mass_scale)
    out.body_inertia[idx.torso_body] *= float(scenario.torso_mass_scale)
    lim = np.asarray(joint_torque_limits(scenario, idx), dtype=float)
    out.actuator_ctrlrange[:] = np.stack([-lim, lim], axis=-1)
    out.dof_armature[idx.joint_dadr] = float(scenario.armature)
    out.dof_damping[idx.joint_dadr] = float(scenario.joint_damping)
    return out
