"""The one constraints table of every config file kind (run, sweep, tune, fidelity study).

Each row is (file, key, op, bound, why[, when]), checked after the types by
`schema.check_rules`: `key` is a glob over the dotted keys of that file kind (a tuple value is
checked element-wise); `bound` is a number, another key of the same file, or a name in DERIVED;
`when` = (key, value) restricts a row to files where that key has that value. Every row says
why, and the generated reference (`docs/config_reference.md`) lists them all.

Sampled ranges (tune `[scenarios]`, `[params]`) and sweep axis values are checked against the
"run" rows at both ends of their range, through `cases.check_values`.
"""

from __future__ import annotations

import typing

from hoap2_mjx.plant.bodies import BODY_MODELS

CONSTRAINTS: tuple[tuple, ...] = (
    ("run", "sim.duration", ">", 0.0, "a run lasts a positive time"),
    ("run", "sim.record_every", ">", 0, "record every k >= 1 steps"),
    ("run", "sim.record_every", "<=", "horizon", "at least one recorded sample"),
    ("run", "sim.iterations", ">=", 1, "the constraint solver runs at least one iteration"),
    ("run", "scenario.obstacle_height", ">=", -0.1, "a step down (< 0) of at most 10 cm (the box is 10 cm deep)"),
    ("run", "scenario.obstacle_length", ">", 0.0, "a box has a positive length"),
    ("run", "scenario.friction", ">", 0.0, "a friction coefficient is positive"),
    ("run", "scenario.contact_timeconst", ">=", "2*dt", "MuJoCo's solref is unstable below 2 dt"),
    ("run", "scenario.contact_dampratio", ">", 0.0, "a damping ratio is positive"),
    ("run", "scenario.torso_mass_scale", ">", 0.0, "a mass is positive"),
    ("run", "scenario.body_model", ">=", 0.0, "a body model code (plant/bodies.BODY_MODELS)"),
    ("run", "scenario.body_model", "<=", float(len(BODY_MODELS) - 1), "a body model code (plant/bodies.BODY_MODELS)"),
    ("run", "scenario.torque_limit*", ">", 0.0, "a motor limit is positive (\"none\" = no limit)"),
    ("run", "scenario.armature", ">=", 0.0, "a rotor inertia is non-negative"),
    ("run", "scenario.joint_damping", ">=", 0.0, "a damping coefficient is non-negative"),
    ("run", "controller.step.t_start", ">=", 0.0, "the step starts after t = 0"),
    ("run", "controller.step.t_shift_start", ">=", 0.0, "the CoM pre-shift starts after t = 0"),
    ("run", "controller.step.t_shift_start", "<=", "controller.step.t_start", "the pre-shift ends at the step start, so it cannot start after it"),
    ("run", "controller.step.duration", ">", 0.0, "a step lasts a positive time"),
    ("run", "controller.step.descent", ">", 0.0, "the swing descent lasts a positive time"),
    ("run", "controller.step.descent", "<=", "controller.step.duration", "the descent is part of the step"),
    ("run", "controller.step.apex", ">=", 0.0, "the swing foot rises above its start"),
    ("run", "controller.schedule.late_descent_speed", ">=", 0.0, "a descent speed (0 = no late descent)"),
    ("run", "controller.schedule.late_descent_depth", ">=", 0.0, "a depth below the planned landing"),
    ("run", "controller.schedule.late_descent_depth", "<=", 0.1, "at most the deepest step down (10 cm)"),
    ("run", "controller.schedule.approach_lead", ">=", 0.0, "a fraction of the descent"),
    ("run", "controller.schedule.approach_lead", "<=", 1.0, "a fraction of the descent (1: x, y arrive at the apex)"),
    ("run", "controller.schedule.approach_delay", ">=", 0.0, "a fraction of the rise"),
    ("run", "controller.schedule.approach_delay", "<", 1.0, "a fraction of the rise (< 1: x, y need time to move)"),
    ("run", "controller.schedule.rise_cap", ">=", 0.0, "a duration (0 = off)"),
    ("run", "controller.schedule.approach_descent_gating", ">=", 0.0, "a gate weight in [0, 1]"),
    ("run", "controller.schedule.approach_descent_gating", "<=", 1.0, "a gate weight in [0, 1]"),
    ("run", "controller.schedule.approach_descent_width", ">=", 0.0, "a width (0 = exact step)"),
    ("run", "controller.schedule.height_gating", ">=", 0.0, "a gate weight in [0, 1]"),
    ("run", "controller.schedule.height_gating", "<=", 1.0, "a gate weight in [0, 1]"),
    ("run", "controller.schedule.contact_height_width", ">=", 0.0, "a width (0 = exact step)"),
    ("run", "controller.schedule.soft_damper_duration", ">=", 0.0, "a window length is non-negative"),
    ("run", "controller.schedule.window_impact_gating", ">=", 0.0, "a gate weight in [0, 1]"),
    ("run", "controller.schedule.window_impact_gating", "<=", 1.0, "a gate weight in [0, 1]"),
    ("run", "controller.schedule.window_impact_width", ">=", 0.0, "a width (0 = exact step)"),
    ("run", "controller.swing.*", ">=", 0.0, "gains are non-negative"),
    ("run", "controller.hold.*", ">=", 0.0, "gains are non-negative"),
    ("run", "controller.touchdown.threshold", ">", 0.0, "a contact force threshold is positive"),
    ("run", "controller.touchdown.arm_time", ">=", 0.0, "a time span is non-negative"),
    ("run", "controller.touchdown.fallback", ">=", 0.0, "a time span is non-negative"),
    ("run", "controller.schedule.K_*", ">=", 0.0, "gains are non-negative"),
    ("run", "controller.schedule.D_*", ">=", 0.0, "gains are non-negative"),
    ("run", "controller.schedule.t_compliant", ">=", 0.0, "the compliant phase starts after t = 0"),
    ("run", "controller.schedule.t_compliant", "<=", "step_end", "the compliant swing phase ends at touchdown, so it must start before the step ends"),
    ("run", "controller.schedule.impact_duration", ">=", 0.0, "a phase length is non-negative"),
    ("run", "controller.schedule.recovery_duration", ">=", 0.0, "a phase length is non-negative"),
    ("run", "controller.schedule.damper_delay", ">=", 0.0, "the damper window opens at or after touchdown"),
    ("run", "controller.schedule.damper_duration", ">=", 0.0, "a window length is non-negative"),
    ("run", "controller.schedule.damper_gain", ">=", 0.0, "the RAA gate is in [0, 1]"),
    ("run", "controller.schedule.damper_gain", "<=", 1.0, "the RAA gate is in [0, 1]"),
    ("run", "controller.schedule.damper_axis_*", ">=", 0.0, "a per-axis damper factor is non-negative"),
    ("run", "controller.schedule.impact_gating", ">=", 0.0, "the impact gate's weight is in [0, 1]"),
    ("run", "controller.schedule.impact_gating", "<=", 1.0, "the impact gate's weight is in [0, 1]"),
    ("run", "controller.schedule.impact_speed_center", ">=", 0.0, "an impact speed is non-negative"),
    ("run", "controller.schedule.impact_speed_width", ">=", 0.0, "a speed width is non-negative (0 = exact step)"),
    ("run", "controller.schedule.tau", ">=", 0.0, "a gate temperature is non-negative (0 = exact)"),
    ("run", "options.cop_margin", ">=", 0.0, "a margin inside the sole is non-negative"),
    ("run", "options.raa_damping", ">=", 0.0, "a damping factor is non-negative"),
    ("run", "options.raa_axes", ">=", 0.0, "axis weights are non-negative"),
    ("run", "fall.height_ratio", ">", 0.0, "a fraction of the initial height, in (0, 1]"),
    ("run", "fall.height_ratio", "<=", 1.0, "a fraction of the initial height, in (0, 1]"),
    ("run", "fall.max_tilt_deg", ">", 0.0, "a tilt angle in (0, 180] deg"),
    ("run", "fall.max_tilt_deg", "<=", 180.0, "a tilt angle in (0, 180] deg"),
    ("run", "fall.clearance", ">=", 0.0, "a distance is non-negative"),
    ("run", "fall.max_flight", ">", 0.0, "a time span is positive"),
    ("run", "fall.unloaded_force", ">=", 0.0, "a force threshold is non-negative"),
    ("run", "fall.final_speed", ">", 0.0, "a speed bound is positive"),
    # sweep files
    ("sweep", "chunk_size", ">=", 1, "a chunk holds at least one rollout"),
    ("sweep", "duration", ">", 0.0, "a run lasts a positive time"),
    ("sweep", "axes.*.num", ">=", 1, "a range axis has at least one value"),
    # fidelity study files (jobs.fidelity)
    ("study", "chunk_size", ">=", 1, "a chunk holds at least one rollout"),
    ("study", "duration", ">", 0.0, "a run lasts a positive time"),
    ("study", "row_height", ">=", 0.0, "0 = flat ground; holes are not modelled"),
    ("study", "paper_descent", ">", 0.0, "the swing descent lasts a positive time"),
    ("study", "descent.num", ">=", 1, "the row has at least one descent time"),
    ("study", "descent (min)", ">", 0.0, "the swing descent lasts a positive time"),
    # tune files
    ("tune", "tau", ">=", "3*dt", "smooth phase boundaries for the gradient need tau >= 3 dt (DESIGN §6.12)"),
    ("tune", "tau_final", ">=", "3*dt", "smooth phase boundaries for the gradient need tau >= 3 dt (DESIGN §6.12)"),
    ("tune", "tau_final", "==", "tau", "losses at different gate temperatures are not comparable: "
     "an annealed tau needs optimizer.select = \"last\"", ("optimizer.select", "best")),
    ("tune", "duration", ">", 0.0, "a training rollout lasts a positive time"),
    ("tune", "train.n", ">=", 1, "at least one training scenario"),
    ("tune", "train.batch", ">=", 0, "a minibatch size (0 = all train.n)"),
    ("tune", "train.batch", "<=", "train.n", "a minibatch is drawn from the training scenarios"),
    ("tune", "heldout.n", ">=", 0, "a number of held-out scenarios (0 = skip)"),
    ("tune", "heldout.seed", "!=", "train.seed", "held-out scenarios are drawn with another seed than the training ones"),
    ("tune", "heldout.duration", ">", 0.0, "a held-out rollout lasts a positive time"),
    ("tune", "heldout.chunk", ">=", 1, "a chunk holds at least one rollout"),
    ("tune", "weights.*", ">=", 0.0, "a loss weight is non-negative"),
    ("tune", "sum of weights", ">", 0.0, "at least one loss term must count"),
    ("tune", "objective.case_clip_norm", ">=", 0.0, "a gradient-norm bound (0 = off)"),
    ("tune", "objective.grad_from", ">=", 0.0, "a time from the start (0 = tape the whole rollout)"),
    ("tune", "objective.grad_from", "<", "duration", "the taped part of the training rollout must not be empty"),
    ("tune", "objective.window", ">=", 0.0, "a truncation window length (0 = off)"),
    ("tune", "objective.window", "<=", "duration", "a truncation window fits in the training horizon"),
    ("tune", "objective.cut_after_touchdown", ">=", 0.0, "the loss's horizon is a time after touchdown (0 = the whole horizon)"),
    ("tune", "objective.cut_after_touchdown", "<=", "duration", "the loss's horizon fits in the training horizon"),
    ("tune", "objective.divergence_torque", ">=", 0.0, "a torque bound [N m] (0 = the base config's fall.blowup_torque)"),
    ("tune", "objective.sigma", ">", 0.0, "a Gaussian-smoothing scale in u is positive"),
    ("tune", "objective.n_pairs", ">=", 1, "the zeroth-order estimate needs at least one antithetic pair"),
    ("tune", "validation.n", ">=", 0, "a number of validation scenarios (0 = none)"),
    ("tune", "validation.n", ">=", 1, "selection by validation needs validation scenarios",
     ("optimizer.select", "validation")),
    ("tune", "validation.seed", "!=", "train.seed", "the validation split is disjoint from the training one"),
    ("tune", "validation.seed", "!=", "heldout.seed", "the validation split is disjoint from the test one"),
    ("tune", "validation.every", ">=", 1, "a step interval between validations"),
    ("tune", "validation.patience", ">=", 0, "a number of validations without a gain (0 = never stop early)"),
    ("tune", "validation.duration", ">", 0.0, "a validation rollout lasts a positive time"),
    ("tune", "race.seeds", ">=", 1, "at least one run per method"),
    ("tune", "race.budget_s", ">", 0.0, "a device-seconds budget is positive"),
    ("tune", "race.eval_points", ">=", 1, "at least one validation per run"),
    ("tune", "race.cma_share", ">", 0.0, "cma_gradient gives CMA-ES part of the budget"),
    ("tune", "race.cma_share", "<", 1.0, "cma_gradient leaves part of the budget to the gradient"),
    ("tune", "race.methods (count)", ">=", 1, "at least one method races"),
    ("tune", "optimizer.lr", ">", 0.0, "a learning rate is positive"),
    ("tune", "optimizer.clip_norm", ">", 0.0, "a gradient-norm bound is positive"),
    ("tune", "optimizer.steps", ">=", 0, "a number of Adam steps"),
    ("tune", "checkpoint.every", ">=", 0, "a step interval (0 = only at the end)"),
    ("tune", "baseline.popsize", ">=", 2, "CMA-ES needs at least two candidates per generation"),
    ("tune", "baseline.sigma0", ">", 0.0, "an initial CMA-ES step is positive"),
    ("tune", "baseline.grad_rollout_factor", ">", 0.0, "a gradient step costs a positive number of rollouts"),
    ("tune", "baseline.eval_points", ">=", 1, "at least one budget point is evaluated"),
)

FILE_KINDS = ("run", "sweep", "tune", "study")

# Bounds computed from the file: name -> (meaning, f(flat values, dt)).
DERIVED: dict[str, tuple[str, typing.Callable[[dict, float], float]]] = {
    "2*dt": ("twice the time step", lambda v, dt: 2.0 * dt),
    "3*dt": ("three time steps", lambda v, dt: 3.0 * dt - 1e-12),
    "horizon": ("round(sim.duration / dt) steps", lambda v, dt: round(v["sim.duration"] / dt)),
    "step_end": ("controller.step.t_start + controller.step.duration",
                 lambda v, dt: v["controller.step.t_start"] + v["controller.step.duration"]),
}


def rows(file: str) -> tuple[tuple, ...]:
    """The rows of one file kind, without the file column."""
    return tuple(r[1:] for r in CONSTRAINTS if r[0] == file)
