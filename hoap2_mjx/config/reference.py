"""Units and meanings of every key of the three config file kinds (run, sweep, tune), and the
Markdown reference generated from them.

Documentation only (no validation: that is `hoap2_mjx.config.schema` with `config`, `sweep_config`,
`tune.config`). The keys, types and defaults come from the dataclasses of each file kind; this
module reads the unit and meaning of each run-config field from its metadata (FIELD_DOCS, from
`hoap2_mjx.fields.documented`), adds those of the sweep, study and tune file keys (SWEEP_DOCS,
STUDY_DOCS, TUNE_DOCS; a test fails when a field has no entry or an entry has no field) and
renders the tables:

    python -m hoap2_mjx.config.reference > docs/config_reference.md
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from hoap2_mjx.config import constraints, study
from hoap2_mjx.config import sweep as sweep_config
from hoap2_mjx.config.run import DEFAULT_DT, DEFAULT_PRESET, PRESETS, SECTIONS, SIM_FIELDS, TOP_FIELDS, GainSchedule
from hoap2_mjx.config import tune as tune_config
from hoap2_mjx.plant.bodies import DEFAULT_BODY_MODEL
from hoap2_mjx.plant.scenario import DEFAULT_PLANT, PLANTS, Scenario
from hoap2_mjx.config.schema import field_specs
from hoap2_mjx.fields import unit_and_doc
from hoap2_mjx.sim import replicas

def _field_docs() -> dict[str, tuple[str, str]]:
    """(unit, meaning) of every run-config section field, keyed "section.key", read from the
    dataclass fields' metadata (`hoap2_mjx.fields.documented`: the one place of each). A test
    fails if a field has none."""
    out = {}
    for sec, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            ud = unit_and_doc(f)
            if ud is not None:
                out[f"{sec}.{f.name}"] = ud
    return out


FIELD_DOCS: dict[str, tuple[str, str]] = _field_docs()


# Sweep files (sweep_config.SweepFile, AxisTable; [schedules] entries: preset / file + any
# controller.schedule key).
SWEEP_DOCS: dict[str, tuple[str, str]] = {
    "name": ("-", "name of the sweep (default: the file's stem)"),
    "description": ("-", "free-text description"),
    "base": ("-", "run config the cells start from (packaged name or path)"),
    "chunk_size": ("rollouts", "rollouts per compiled call (a multiple of the local devices); absent: the "
                   "device's, 64 on a CPU and 32,768 on a GPU, at most the sweep's rollouts rounded up to 64"),
    "duration": ("s", "overrides the base config's sim.duration (absent: the base's)"),
    "axes": ("-", "case key = [values] or { values = [...] } or { start, stop, num } (np.linspace); "
             "any float leaf of scenario.* or controller.*; options.*, fall.*, sim.* are refused (recompile); "
             'a motor limit axis may hold "none"'),
    "schedules": ("-", "name = { preset = ... } or { file = tuned_schedule.toml } plus controller.schedule "
                  "overrides; a \"schedule\" dimension (absent: the base schedule)"),
    "perturb": ("-", "replicas: R rollouts per cell under the perturbations below (sim/replicas.py; each "
                "key has the default listed; 0 = not perturbed); absent: one unperturbed rollout per cell"),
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
    "perturb": ("-", "replicas of the validation and test splits (and of `tune rank`'s survival): R "
                "rollouts per scenario under the perturbations of a sweep's [perturb] (same keys and "
                "defaults); a split's rate is the mean of its scenarios' probabilities, its interval "
                "over scenarios; absent: one unperturbed rollout per scenario"),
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
    "weights.capture": ("-", "terminal viability: the DCM outside the loaded soles' support polygon at the "
                        "loss's horizon, x/(1+x) with x = (distance / 1 cm)²; 1 after a fall"),
    "weights.lC_end": ("-", "terminal viability: x/(1+x), x = (|l_C| / 0.1 kg m²/s)² at the loss's horizon"),
    "weights.tilt_end": ("-", "terminal viability: x/(1+x), x = ((1 - R_zz)/(1 - cos max_tilt) / 0.25)² at "
                         "the loss's horizon"),
    "weights.tilt_rate_end": ("-", "terminal viability: x/(1+x), x = (|ω_torso,xy| / 1 rad/s)² at the "
                              "loss's horizon"),
    "objective.transform": ("-", '"none" or "log1p" of each case\'s weighted cost'),
    "objective.mask_nonfinite": ("-", "leave cases with a non-finite loss or gradient out of the mean"),
    "objective.case_clip_norm": ("-", "clip each case's gradient norm before the mean (0 = off)"),
    "objective.grad_from": ("s", "forward without a tape up to here (<= the earliest touchdown; 0 = tape all)"),
    "objective.window": ("s", "truncated backprop: stop-gradient through the state every window s of the "
                         "taped part (0 = off; biased once a cut follows touchdown)"),
    "objective.cut_after_touchdown": ("s", "the loss's horizon H = t_td + this: integrals stop and a fall "
                                      "is penalised (H - t*)/H only before H, the terminal terms read the "
                                      "state at H (0 = the whole horizon, terminal terms at its end)"),
    "objective.divergence_torque": ("N m", "the training loss's rollouts (every estimator, diagnose, rank) "
                                    "freeze at the first joint torque above this, as at a blow-up: the "
                                    "diverging closed loop's derivative is cut before it amplifies "
                                    "(0 = fall.blowup_torque; validation and test keep the base config's)"),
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
    for f in dataclasses.fields(replicas.Perturb):
        unit, doc = unit_and_doc(f)
        lines.append(f"| `perturb.{f.name}` | `{cell(_fmt(f.default))}` | {cell(unit)} | {cell(doc)} |")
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
