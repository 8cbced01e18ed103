"""Units and meanings of every key of the three config file kinds (run, sweep, tune), and the
Markdown reference generated from them.

Documentation only (no validation: that is `hoap2_mjx.config.schema` with `config`, `sweep_config`,
`tune.config`). The keys, types and defaults come from the dataclasses of each file kind; this
module adds the unit and meaning of each (FIELD_DOCS, SWEEP_DOCS, TUNE_DOCS; a test fails when
a field has no entry or an entry has no field) and renders the tables:

    python -m hoap2_mjx.config.reference > docs/config_reference.md
"""

from __future__ import annotations

import math
from typing import Any

from hoap2_mjx.config import constraints, study
from hoap2_mjx.config import sweep as sweep_config
from hoap2_mjx.config.run import DEFAULT_DT, DEFAULT_PRESET, PRESETS, SECTIONS, SIM_FIELDS, TOP_FIELDS, GainSchedule
from hoap2_mjx.config import tune as tune_config
from hoap2_mjx.plant.bodies import DEFAULT_BODY_MODEL
from hoap2_mjx.plant.scenario import DEFAULT_PLANT, PLANTS, Scenario
from hoap2_mjx.config.schema import field_specs

# Units and meanings of the dataclass fields, keyed "section.key". A test fails if a field has
# no entry or an entry has no field, so this table cannot drift from the dataclasses.
FIELD_DOCS: dict[str, tuple[str, str]] = {
    "scenario.obstacle_height": ("m", "top of the obstacle above the floor; 0 = flat ground"),
    "scenario.obstacle_offset": ("m", "rear edge of the obstacle relative to the nominal landing heel (world x; < 0 = behind)"),
    "scenario.obstacle_length": ("m", "obstacle length along x"),
    "scenario.friction": ("-", "sole-floor / sole-obstacle tangential friction coefficient"),
    "scenario.contact_timeconst": ("s", "contact solref time constant"),
    "scenario.contact_dampratio": ("-", "contact solref damping ratio"),
    "scenario.body_model": ("-", '"authors_as_run" (default: the authors\' HOAP-2 as their simulator ran it, 6.24 kg, lumped-trunk inertia about 3.6x physical, a known error in their file), "authors" (the same masses, physically consistent trunk) or "webots" (the MJCF\'s Webots masses, 7.16 kg): every body\'s mass, COM and inertia (plant/bodies.py)'),
    "scenario.torso_mass_scale": ("-", "plant torso mass and inertia multiplier, after the body model (the controller follows it unless options.controller_model = \"nominal\")"),
    "scenario.torque_limit": ("N m", 'motor torque limit of every joint; "none" = no limit (the authors\' Choreonoid plant)'),
    "scenario.torque_limit_legs": ("N m", 'limit of the 12 leg motors (a joint gets min(torque_limit, its group\'s)); "none" = no limit'),
    "scenario.torque_limit_arms": ("N m", 'limit of the shoulder, elbow and wrist motors; "none" = no limit'),
    "scenario.torque_limit_torso": ("N m", 'limit of the waist and neck motors; "none" = no limit'),
    "scenario.armature": ("kg m²", "rotor inertia of every hinge (the MJCF's value; plant and controller model)"),
    "scenario.joint_damping": ("N m s/rad", "viscous damping of every hinge (plant and controller model)"),
    "controller.step.t_start": ("s", "step start"),
    "controller.step.duration": ("s", "step duration T_step"),
    "controller.step.length": ("m", "step length along +x"),
    "controller.step.apex": ("m", "swing apex height above the start"),
    "controller.step.descent": ("s", "duration of the downward swing quintic (rise = duration - descent)"),
    "controller.step.com_shift_x": ("m", "CoM pre-shift along x before the step"),
    "controller.step.com_shift_y": ("m", "CoM pre-shift along y before the step"),
    "controller.step.t_shift_start": ("s", "start of the CoM pre-shift quintic (ends at t_start)"),
    "controller.swing.K_p": ("1/s²", "swing-foot position gain K_pS (eq. 22)"),
    "controller.swing.K_o": ("1/s²", "swing-foot orientation gain K_oS (eq. 22)"),
    "controller.swing.K_v": ("1/s", "swing-foot linear velocity gain K_vS (eq. 22)"),
    "controller.swing.K_w": ("1/s", "swing-foot angular velocity gain K_ωS (eq. 22)"),
    "controller.hold.K_p": ("1/s²", "stiffness of the joint hold on waist, wrists, neck"),
    "controller.hold.K_d": ("1/s", "damping of the joint hold on waist, wrists, neck"),
    "controller.touchdown.threshold": ("N", "swing-sole normal force that detects touchdown"),
    "controller.touchdown.arm_time": ("s", "time the swing sole must stay unloaded before the detector arms"),
    "controller.touchdown.fallback": ("s", "switch contact by time this long after the step end if nothing is detected"),
    "controller.schedule.K_X_pre": ("1/s", "DCM gain K_X before touchdown"),
    "controller.schedule.K_oB_stiff": ("1/s²", "base orientation gain K_oB before t_compliant"),
    "controller.schedule.K_wB_stiff": ("1/s", "base angular velocity gain K_ωB before t_compliant"),
    "controller.schedule.t_compliant": ("s", "absolute time the base turns compliant (swing II)"),
    "controller.schedule.K_oB_swing": ("1/s²", "K_oB from t_compliant to touchdown"),
    "controller.schedule.K_wB_swing": ("1/s", "K_ωB from t_compliant to touchdown"),
    "controller.schedule.impact_duration": ("s", "post-impact I length from the detected touchdown"),
    "controller.schedule.K_X_impact": ("1/s", "K_X in post-impact I (start of the post-impact II ramp)"),
    "controller.schedule.K_oB_impact": ("1/s²", "K_oB in post-impact I (start of the ramp)"),
    "controller.schedule.K_wB_impact": ("1/s", "K_ωB in post-impact I (start of the ramp)"),
    "controller.schedule.damper_delay": ("s", "RAA damper window start after the detected touchdown"),
    "controller.schedule.damper_duration": ("s", "RAA damper window length"),
    "controller.schedule.D_omega": ("1/s", "RAA angular-velocity damping D_ω (eq. 28)"),
    "controller.schedule.damper_gain": ("-", "RAA level gate in the window: 0 = damper off, 1 = on"),
    "controller.schedule.damper_axis_x": ("-", "factor of D_ω about world x (roll): D_ω,x = D_ω·a_x·s(v_td)"),
    "controller.schedule.damper_axis_y": ("-", "factor of D_ω about world y (pitch)"),
    "controller.schedule.damper_axis_z": ("-", "factor of D_ω about world z (yaw); 0 keeps the row undamped (options.raa_axes removes it)"),
    "controller.schedule.impact_gating": ("-", "weight α of the impact gate s(v_td) = 1 − α + α·σ((v_td − v₀)/w); 0 = off (s = 1)"),
    "controller.schedule.impact_speed_center": ("m/s", "v₀: the swing sole's impact speed at which the gate is half open"),
    "controller.schedule.impact_speed_width": ("m/s", "w: the gate's width; 0 = exact step at v₀"),
    "controller.schedule.recovery_duration": ("s", "post-impact II quintic ramp length"),
    "controller.schedule.K_X_final": ("1/s", "K_X after the ramp"),
    "controller.schedule.K_oB_final": ("1/s²", "K_oB after the ramp"),
    "controller.schedule.K_wB_final": ("1/s", "K_ωB after the ramp"),
    "controller.schedule.D_theta": ("1/s", "joint velocity damping D_θ of the null space (eq. 30)"),
    "controller.schedule.tau": ("s", "phase gate temperature; 0 = exact phase boundaries"),
    "options.dcm_gi_index": ("-", '"dcm" (measured DCM) or "vrp" (reference VRP): index point of the DCM-GI support share'),
    "options.momentum_reference": ("-", '"crb" = the authors\' damper: in the RAA window DCM-GI gets the CRB rate of seed eq. 8 and ω̇_B is re-solved (REFERENCE §5.3); "whole_body" = A_M q̈_M,ref + Ȧ_M q̇_M of the commanded motion'),
    "options.solver": ("-", '"gauss_jordan" (in-place inverse by static fused steps, default), "unrolled" (Cholesky as static vector steps) or "xla" (cho_factor / cho_solve): the small SPD solves of the controller'),
    "options.torque": ("-", '"exact" (joint rows of the mixed EoM) or "paper" (eq. 31-32)'),
    "options.hold_extra_joints": ("-", "hold waist, wrists and neck with the top-priority joint PD"),
    "options.priority": ("-", '"hierarchical" (strict priority, eq. 21) or "stacked"'),
    "options.controller_model": ("-", '"plant" (default: the controller knows the simulated body, as in the authors\' setup) or "nominal" (it keeps the default body model with an unscaled torso while the plant varies: a model-error study)'),
    "options.cop_margin": ("m", '"none" = plain DCM-GI; a number = clip each foot\'s CoP into its sole shrunk by this margin'),
    "options.raa_damping": ("-", "relative damped-least-squares damping of the RAA level"),
    "options.raa_axes": ("-", "weights of the RAA rows about world x, y, z (1 = on, 0 = off)"),
    "fall.height_ratio": ("-", "fall if the torso is below this fraction of its initial height"),
    "fall.max_tilt_deg": ("deg", "fall if the torso tilts more than this"),
    "fall.clearance": ("m", "fall if a non-foot site comes this close to the ground"),
    "fall.max_flight": ("s", "fall if both soles stay unloaded this long after touchdown"),
    "fall.unloaded_force": ("N", "normal force below which a sole counts as unloaded"),
    "fall.final_speed": ("m/s", "CoM speed bound at the end (settled)"),
}


# Sweep files (sweep_config.SweepFile, AxisTable; [schedules] entries: preset / file + any
# controller.schedule key).
SWEEP_DOCS: dict[str, tuple[str, str]] = {
    "name": ("-", "name of the sweep (default: the file's stem)"),
    "description": ("-", "free-text description"),
    "base": ("-", "run config the cells start from (packaged name or path)"),
    "chunk_size": ("rollouts", "rollouts per compiled call (a multiple of the local devices)"),
    "duration": ("s", "overrides the base config's sim.duration (absent: the base's)"),
    "axes": ("-", "case key = [values] or { values = [...] } or { start, stop, num } (np.linspace); "
             "any float leaf of scenario.* or controller.*; options.*, fall.*, sim.* are refused (recompile); "
             'a motor limit axis may hold "none"'),
    "schedules": ("-", "name = { preset = ... } or { file = tuned_schedule.toml } plus controller.schedule "
                  "overrides; a \"schedule\" dimension (absent: the base schedule)"),
}
# Fidelity study files (jobs.fidelity.StudyFile).
STUDY_DOCS: dict[str, tuple[str, str]] = {
    "name": ("-", "name of the study (default: the file's stem)"),
    "description": ("-", "free-text description"),
    "base": ("-", "run config every variant starts from"),
    "duration": ("s", "overrides the base config's sim.duration (absent: the base's)"),
    "chunk_size": ("rollouts", "rollouts per compiled call"),
    "row_height": ("m", "obstacle height of the map row"),
    "descent": ("s", "descent times of the row: { values = [...] } or { start, stop, num }"),
    "paper_descent": ("s", "the paper's point on the row"),
    "variants": ("-", "name = { dotted run-config key = value, ... }: each replica decision alone (static keys "
                 "allowed: variants with the same static keys share one compiled call)"),
}
# Tune files (tune.config.TuneFile and its section dataclasses), "section.key".
TUNE_DOCS: dict[str, tuple[str, str]] = {
    "name": ("-", "name of the study (default: the file's stem)"),
    "description": ("-", "free-text description"),
    "base": ("-", "run config the schedule starts from (packaged name or path, relative to this file)"),
    "tau": ("s", "gate temperature of the training rollouts (>= 3 dt; held-out uses 0)"),
    "tau_final": ("s", 'anneal tau geometrically to this over the steps (absent: = tau; needs select = "last")'),
    "duration": ("s", "training horizon (absent: the base config's sim.duration)"),
    "base_override": ("-", "tables merged into the base run config (same keys as a run config)"),
    "scenarios": ("-", "case key = [lo, hi], sampled uniformly (lo = hi: fixed); any float leaf of "
                  "scenario.* or controller.*, or an unambiguous last part (descent); absent: "
                  "config.tune.DEFAULT_SCENARIOS; keys not listed keep the base value"),
    "params": ("-", "tuned controller.schedule field = [lo, hi] (sigmoid bounds) or true (DEFAULT_BOUNDS); "
               "absent: the damper window and post-impact gains"),
    "train.n": ("-", "training scenarios"),
    "train.seed": ("-", "seed of the training scenarios"),
    "train.batch": ("-", "scenarios per Adam step (0 = all train.n)"),
    "validation.n": ("-", "validation scenarios (0 = none): tau = 0, binary survival; select the iterate, stop early"),
    "validation.seed": ("-", "seed of the validation scenarios (!= train.seed, != heldout.seed)"),
    "validation.every": ("steps", "steps between validations (also at the start and the end)"),
    "validation.patience": ("-", "stop after this many validations without a gain (0 = never)"),
    "validation.duration": ("s", "validation horizon (absent: heldout.duration)"),
    "heldout.n": ("-", "held-out (test) scenarios (0 = skip): judged once at the end, never used for a choice"),
    "heldout.seed": ("-", "seed of the held-out scenarios (!= train.seed)"),
    "heldout.duration": ("s", "held-out horizon (absent: the base config's)"),
    "heldout.chunk": ("rollouts", "rollouts per compiled call of the held-out evaluation"),
    "weights.tilt": ("-", "weight of the torso tilt cost ((1 - R_zz)/(1 - cos 45°))²"),
    "weights.height": ("-", "weight of the soft torso-height hinge"),
    "weights.lC_post": ("-", "weight of |l_C|² after touchdown"),
    "weights.dcm_err": ("-", "weight of the DCM error |r_X - r_X,des|²"),
    "weights.cop": ("-", "weight of the soft CoP-margin penalty"),
    "weights.torque": ("-", "weight of the torque excess Σ relu(|τ| - τ_max)²"),
    "weights.arm": ("-", "weight of the arm excursion (regulariser)"),
    "weights.fall": ("-", "weight of the terminal fall penalty (T - t*)/T, t* the interpolated fall time "
                     "(once per fall; the integrals stop at the fall)"),
    "objective.transform": ("-", '"none" or "log1p" of each case\'s weighted cost'),
    "objective.mask_nonfinite": ("-", "leave cases with a non-finite loss or gradient out of the mean"),
    "objective.case_clip_norm": ("-", "clip each case's gradient norm before the mean (0 = off)"),
    "objective.grad_from": ("s", "forward without a tape up to here (<= the earliest touchdown; 0 = tape all)"),
    "objective.window": ("s", "truncated backprop: stop-gradient through the state every window s of the "
                         "taped part (0 = off; biased once a cut follows touchdown)"),
    "objective.estimator": ("-", '"first_order" (reverse mode), "zeroth_order" (antithetic Gaussian '
                            'smoothing) or "blend" (minimum-variance weighting per parameter, cross-fitted)'),
    "objective.sigma": ("-", "Gaussian-smoothing scale in u (zeroth order)"),
    "objective.n_pairs": ("-", "antithetic direction pairs per case (zeroth order)"),
    "objective.directions": ("-", '"gaussian" (iid) or "orthogonal" (blocks of d orthogonal directions, '
                             "Gaussian norms)"),
    "optimizer.lr": ("-", "Adam learning rate (in the unconstrained u)"),
    "optimizer.clip_norm": ("-", "global gradient-norm clip before Adam"),
    "optimizer.steps": ("-", "Adam steps"),
    "optimizer.select": ("-", '"best" training loss, "last" iterate or "validation" (best validation survival)'),
    "checkpoint.every": ("steps", "checkpoint interval (0 = only at the end)"),
    "baseline.popsize": ("-", "CMA-ES / random-search candidates per generation"),
    "baseline.sigma0": ("-", "initial CMA-ES step in u"),
    "baseline.seed": ("-", "seed of the baselines"),
    "baseline.grad_rollout_factor": ("rollouts", "rollouts charged per scenario of a gradient step"),
    "baseline.eval_points": ("-", "budget fractions at which the held-out survival is evaluated "
                             "(compare_rollout_budget)"),
    "race.methods": ("-", 'methods of `tune compare`: "gradient", "blend", "cma", "random", "cma_gradient"'),
    "race.seeds": ("-", "runs per method"),
    "race.budget_s": ("s", "device seconds of compiled training calls per run (compile excluded)"),
    "race.eval_points": ("-", "validations per run, at equal fractions of the budget"),
    "race.cma_share": ("-", "cma_gradient: fraction of the budget given to CMA-ES"),
}


def _fmt(v: Any) -> str:
    if v is None:
        return '"none"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, tuple):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ('"none"' if v > 0 else str(v))
    return str(v)


def config_reference_markdown() -> str:
    """The Markdown reference of every config key, generated from the dataclasses."""
    cell = lambda s: str(s).replace("|", "\\|")
    rows = [("", n, _fmt(d), u, doc) for n, _, d, u, doc in TOP_FIELDS]
    rows += [("sim", n, _fmt(d), u, doc) for n, _, d, u, doc in SIM_FIELDS]
    for sec, cls in SECTIONS.items():
        if cls is GainSchedule:
            rows.append((sec, "preset", _fmt(DEFAULT_PRESET), "-",
                         "base schedule (" + ", ".join(PRESETS) + "); the keys below override it"))
        if cls is Scenario:
            rows.append((sec, "plant", _fmt(DEFAULT_PLANT), "-",
                         "named plant (" + ", ".join(f"{n}: " + (", ".join(
                             f"{k} = {_fmt(v)}" for k, v in f.items() if math.isfinite(v)) or "no motor limit")
                             for n, f in PLANTS.items()) + "); the keys below override it"))
        for name, _, default in field_specs(cls):
            unit, doc = FIELD_DOCS[f"{sec}.{name}"]
            if cls is Scenario and name == "body_model":  # written by name in files
                default = DEFAULT_BODY_MODEL
            rows.append((sec, name, _fmt(default), unit, doc))
    lines = [
        "# Configuration reference",
        "",
        "<!-- generated by `python -m hoap2_mjx.config.reference > docs/config_reference.md`; do not edit -->",
        "",
        "Run configs are TOML files (see `configs/`); every table and key is optional and",
        "unknown keys are errors. Defaults are the obstacle with the RAA damper (Table 2).",
        "Load one with `hoap2_mjx.config.run.load_config(path_or_packaged_name)`.",
        "",
        "| section | key | default | unit | meaning |",
        "|---|---|---|---|---|",
        *[f"| {cell(s) or '(top level)'} | `{cell(k)}` | `{cell(d)}` | {cell(u)} | {cell(m)} |"
          for s, k, d, u, m in rows],
        "",
        "## Schedule presets",
        "",
        "`[controller.schedule] preset` selects the base schedule; listed are the fields that",
        "differ from the defaults above.",
        "",
        "| preset | differs from the defaults |",
        "|---|---|",
    ]
    base = GainSchedule()
    for name, f in PRESETS.items():
        diff = [f"{k} = {_fmt(getattr(f(), k))}" for k, _, _ in field_specs(GainSchedule)
                if getattr(f(), k) != getattr(base, k)]
        doc = " ".join((f.__doc__ or "").split())
        lines.append(f"| `{name}` | {', '.join(diff) or '(none)'} — {cell(doc)} |")
    lines += ["", "## Sweep files", "",
              "A sweep file (`sweeps/*.toml`, packaged: " + ", ".join(sweep_config.schema.packaged("sweeps", without_table="variants"))
              + ") runs a grid of cases; load one with `hoap2_mjx.jobs.sweep.load_sweep`.", "",
              "| key | default | unit | meaning |", "|---|---|---|---|"]
    for name, _, default in field_specs(sweep_config.SweepFile):
        unit, doc = SWEEP_DOCS[name]
        d = "{}" if isinstance(default, dict) else _fmt(default)
        lines.append(f"| `{name}` | `{cell(d)}` "
                     f"| {cell(unit)} | {cell(doc)} |")
    lines += ["", "## Tune files", "",
              "A tune file (`configs/tune_*.toml`, packaged: "
              + ", ".join(sweep_config.schema.packaged("configs", with_table="scenarios"))
              + ") tunes schedule fields through the simulation; load one with "
              "`hoap2_mjx.jobs.tune.load_tune_config`. Absent [weights]: config.tune.DEFAULT_WEIGHTS; a "
              "[weights] table sets the listed terms, the others are 0.", "",
              "| section | key | default | unit | meaning |", "|---|---|---|---|---|"]
    for name, tp, default in field_specs(tune_config.TuneFile):
        sub = tune_config.schema.section_class(tp)
        if sub is None:
            unit, doc = TUNE_DOCS[name]
            d = "{}" if isinstance(default, dict) else _fmt(default)
            lines.append(f"| (top level) | `{name}` | `{cell(d)}` | {cell(unit)} | {cell(doc)} |")
            continue
        for sname, _, sdefault in field_specs(sub):
            unit, doc = TUNE_DOCS[f"{name}.{sname}"]
            lines.append(f"| {name} | `{sname}` | `{cell(_fmt(sdefault))}` | {cell(unit)} | {cell(doc)} |")
    lines += ["", "## Fidelity study files", "",
              "A study file (`sweeps/fidelity.toml`; `hoap2-mjx fidelity`) changes one replica decision per "
              "variant and reports the paper's claims.", "",
              "| key | default | unit | meaning |", "|---|---|---|---|"]
    for name, _, default in field_specs(study.StudyFile):
        unit, doc = STUDY_DOCS[name]
        d = "{}" if isinstance(default, dict) and not default else _fmt(default)
        lines.append(f"| `{name}` | `{cell(d)}` | {cell(unit)} | {cell(doc)} |")
    lines += ["", "## Constraints", "",
              f"Checked after the types, in every file kind (dt = {DEFAULT_DT:g} s unless passed in). NaN",
              "and inf are rejected everywhere (a motor limit may be \"none\" = inf). Sweep axis values",
              "and tune ranges are checked against the run rows at both ends.", "",
              "| file | key | must be | why |", "|---|---|---|---|"]
    for row in constraints.CONSTRAINTS:
        file, pattern, op, bound, why = row[:5]
        when = f" (when {row[5][0]} = {_fmt(row[5][1])})" if len(row) > 5 else ""
        b = f"{bound} ({constraints.DERIVED[bound][0]})" if bound in constraints.DERIVED else str(bound)
        lines.append(f"| {file} | `{cell(pattern)}` | {cell(op)} {cell(b)}{cell(when)} | {cell(why)} |")
    lines += ["", "Horizon: round(sim.duration / dt) steps, rounded up to a multiple of",
              "`sim.record_every`.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    print(config_reference_markdown(), end="")
