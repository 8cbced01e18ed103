"""The fidelity study: each replica decision changed alone, and what it does to the paper's claims.

A study file (TOML, `sweeps/fidelity.toml`) names a base run config (the new default) and a
table of variants, each a set of dotted run-config keys changed from that base:

    name = "fidelity"
    base = "paper_obstacle"
    row_height = 0.02                                  # m: the map row of the paper's obstacle
    descent = { start = 0.06, stop = 0.16, num = 20 }  # s: swing descent times on that row
    paper_descent = 0.09                               # s: the paper's point on the row
    [variants]
    default = {}
    whole_body = { "options.momentum_reference" = "whole_body" }
    torque_9Nm = { "scenario.torque_limit" = 9.0 }

For every variant it runs (with the variant's plant and options, the base's fall criteria):
  claim 1  the flat step (paper_flat schedule, no obstacle) survives;
  claim 2  without the damper (paper_obstacle_nodamping) the robot falls at the paper's point;
  claim 3  with the paper's damper it survives there;
  row      survival over the descent times at `row_height`, no damper vs damper, and the cells
           the damper rescues (undamped falls, damped survives) or breaks (the reverse);
  edge     the slowest impact at which the undamped robot falls after landing on the row (claim
           2's edge; falls before touchdown are counted apart).

Variants that differ only in data (scenario fields, controller parameters) share one compiled
function; a variant with other static options (options.*, sim.iterations, sim.joints) compiles its
own (sim.joints = "welded" runs on the welded engine: `Engine.get(joints)`).
Each static group's results are saved as it finishes; `resume=True` skips the saved ones. The
rollouts are the sweep's (`MAP_OUTPUTS`: survival metrics only), so a group with the sweep's
spec and chunk size shares its compiled function.
Host-side job (impure: files, progress bar).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from hoap2_mjx.sim import batch
from hoap2_mjx import config
from hoap2_mjx.config import constraints, schema
from hoap2_mjx.config import sweep as sweep_config
from hoap2_mjx.config.study import FILE_SCHEMA, StudyFile
from hoap2_mjx.sim.engine import Engine, provenance, stack
from hoap2_mjx.jobs.sweep import MAP_OUTPUTS
from hoap2_mjx.outputs.json_io import write_json

SCHEDULES = ("paper_flat", "paper_obstacle_nodamping", "paper_obstacle")


@dataclasses.dataclass(frozen=True)
class Variant:
    name: str
    changes: dict  # dotted key -> value, as written in the study file
    cfg: config.RunConfig  # the base with the changes (validated)

    def static_key(self) -> str:
        """What forces a compilation: options, the rollout spec (the joint structure included:
        each structure has its own engine), the fall criteria."""
        c = self.cfg
        return json.dumps([schema.plain(c.options), c.horizon(), c.iterations, c.joints, schema.plain(c.fall)],
                          sort_keys=True)


@dataclasses.dataclass(frozen=True)
class Study:
    name: str
    base_name: str
    row_height: float
    descents: tuple[float, ...]
    paper_descent: float
    variants: tuple[Variant, ...]
    chunk_size: int  # rollouts per compiled call (the last chunk of a group is padded)
    text: str

    def digest(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]


def _err(src, msg):
    schema.fail(src, msg)


def _set_dotted(tree: dict, key: str, value, src: str, variant: str) -> None:
    parts = key.split(".")
    node = tree
    for p in parts[:-1]:
        if not isinstance(node.get(p), dict):
            _err(src, f"'variants.{variant}': unknown key '{key}'")
        node = node[p]
    if parts[-1] not in node:
        _err(src, f"'variants.{variant}': unknown key '{key}'")
    node[parts[-1]] = value


def _with_changes(base: config.RunConfig, changes: dict, src: str, variant: str) -> config.RunConfig:
    tree = copy.deepcopy(base.to_dict())
    tree["controller"]["schedule"].pop("preset", None)  # every field is written out
    tree["scenario"].pop("plant", None)
    for k, v in changes.items():
        _set_dotted(tree, k, v, src, variant)
    return schema.within(src, f"variants.{variant}", lambda s: config.parse_config(tree, s))


def parse_study(data: dict, src: str = "<dict>", text: str | None = None) -> Study:
    top = schema.build(StudyFile, FILE_SCHEMA.validate(data, src).model_dump())
    base = config.load_config(top.base)
    if top.duration is not None:
        base = config.parse_config(schema.merge(base.to_dict(), {"sim": {"duration": top.duration}}), src)
    desc = sweep_config.AXIS_SCHEMA.validate(top.descent, src, ("descent",))
    if desc.values is not None:
        descents = tuple(float(x) for x in desc.values)
    elif None in (desc.start, desc.stop, desc.num):
        _err(src, "'descent' needs 'values' or 'start', 'stop' and 'num'")
    else:
        descents = tuple(float(x) for x in np.linspace(desc.start, desc.stop, max(desc.num, 0)))
    flat = {**schema.flatten(top), "descent.num": len(descents), "descent (min)": min(descents, default=None)}
    msgs = schema.check_rules(constraints.rows("study"), flat, constraints.DERIVED, config.DEFAULT_DT)
    if msgs:
        schema.fail(src, msgs)
    variants = []
    for name, changes in (top.variants or {"default": {}}).items():
        if not isinstance(changes, dict):
            _err(src, f"'variants.{name}': expected a table of dotted keys, got {schema.got(changes)}")
        variants.append(Variant(name=name, changes=dict(changes), cfg=_with_changes(base, changes, src, name)))
    return Study(name=top.name if top.name is not None else Path(src).stem, base_name=top.base,
                 row_height=top.row_height, descents=descents, paper_descent=top.paper_descent,
                 variants=tuple(variants), chunk_size=top.chunk_size,
                 text=text if text is not None else json.dumps(data, sort_keys=True))


def load_study(path) -> Study:
    """Load a study file from a path, or a packaged one by bare name ("fidelity")."""
    p = schema.resolve(path, "sweeps", "study")
    text = p.read_text(encoding="utf-8")
    return parse_study(schema.read_toml(p, str(p)), str(p), text)


def cells(study: Study, v: Variant) -> list[tuple[str, float, float]]:
    """(schedule preset, obstacle height, descent) of one variant's rollouts, in a fixed order:
    the flat step, the paper's point without/with damper, then the row without/with damper."""
    out = [("paper_flat", 0.0, v.cfg.params.step.descent),
           ("paper_obstacle_nodamping", study.row_height, study.paper_descent),
           ("paper_obstacle", study.row_height, study.paper_descent)]
    for sched in ("paper_obstacle_nodamping", "paper_obstacle"):
        out += [(sched, study.row_height, t) for t in study.descents]
    return out


def _inputs(study: Study, v: Variant):
    """ControllerParams and Scenario of every cell of a variant (the variant's values, the
    cell's schedule preset with the variant's schedule changes, height and descent)."""
    sched_changes = {k.split(".")[-1]: val for k, val in v.changes.items()
                     if k.startswith("controller.schedule.")}
    ps, ss = [], []
    for preset, h, t in cells(study, v):
        sched = dataclasses.replace(config.PRESETS[preset](), **sched_changes)
        step = dataclasses.replace(v.cfg.params.step, descent=t)
        ps.append(dataclasses.replace(v.cfg.params, schedule=sched, step=step))
        ss.append(dataclasses.replace(v.cfg.scenario, obstacle_height=h))
    return ps, ss


def run_study(study: Study, out_dir, *, resume: bool = False, progress: bool = True, log=print) -> dict:
    """Run every static group of variants (one compiled call each) and write the table."""
    from tqdm import tqdm

    out = Path(out_dir)
    (out / "groups").mkdir(parents=True, exist_ok=True)
    meta = out / "study.json"
    if meta.exists() and json.loads(meta.read_text()).get("digest") != study.digest():
        raise config.ConfigError(f"{out}: holds results of a different study; use another --out")
    if not resume and any((out / "groups").iterdir()):
        raise config.ConfigError(f"{out}: has partial results; pass --resume to continue or use another --out")
    write_json(meta, {"name": study.name, "digest": study.digest()})
    (out / "study.toml").write_text(study.text)
    groups: dict[str, list[Variant]] = {}
    for v in study.variants:
        groups.setdefault(v.static_key(), []).append(v)
    results: dict[str, dict] = {}
    bar = tqdm(total=len(groups), unit="group", disable=not progress, desc=f"fidelity {study.name}")
    for gi, (key, vs) in enumerate(groups.items()):
        path = out / "groups" / f"group_{hashlib.sha256(key.encode()).hexdigest()[:12]}.json"
        if path.exists():
            results.update(json.loads(path.read_text()))
            bar.update(1)
            continue
        ps, ss = [], []
        for v in vs:
            p, s = _inputs(study, v)
            ps += p
            ss += s
        eng = Engine.get(vs[0].cfg.joints)  # one engine per joint structure (static_key has it)
        # the sweep's spec (its compiled function and cache entry): the claims read survival,
        # impact speed and the touchdown flags only
        spec = dataclasses.replace(vs[0].cfg.spec(eng.dt), record_every=0, outputs=MAP_OUTPUTS)
        run = batch.evaluator(spec, vs[0].cfg.fall, eng)  # fixed-size chunks, the last padded
        met = batch.evaluate(run, lambda ids: (stack([ps[j] for j in ids]), stack([ss[j] for j in ids])),
                             len(ps), study.chunk_size)
        n = len(cells(study, vs[0]))
        got = {v.name: {k: np.asarray(a[i * n:(i + 1) * n]).tolist() for k, a in met.items()}
               for i, v in enumerate(vs)}
        write_json(path, got)
        results.update(got)
        bar.update(1)
    bar.close()
    table = summarize(study, results)
    table["compilations"] = len(groups)
    table["provenance"] = provenance()
    write_json(out / "fidelity.json", table)
    (out / "fidelity.md").write_text(markdown_table(table))
    log(markdown_table(table))
    return table


def summarize(study: Study, results: dict[str, dict]) -> dict:
    """Per variant: the three claims, row survival, rescued / broken, the undamped edge."""
    rows = []
    k = len(study.descents)
    for v in study.variants:
        r = results[v.name]
        surv = np.asarray(r["survived"], bool)
        nofall = ~np.asarray(r["fallen"], bool)  # the paper's count: did not fall (settled or not)
        speed = np.asarray(r["impact_speed"], float)
        und, dam = surv[3:3 + k], surv[3 + k:]
        # an undamped fall after a detected landing (a fall before touchdown has no impact speed)
        landed = np.asarray(r["touched"], bool)[3:3 + k] & ~np.asarray(r["timed_switch"], bool)[3:3 + k]
        falls = ~und & landed
        rows.append({
            "variant": v.name, "changes": v.changes,
            "claim1_flat_survives": bool(surv[0]),
            "claim2_undamped_falls": bool(not surv[1]),
            "claim3_damped_survives": bool(surv[2]),
            "paper_point_impact_speed": float(speed[1]),
            "claim2_undamped_falls_nofall": bool(not nofall[1]),
            "claim3_damped_survives_nofall": bool(nofall[2]),
            "row_survival_undamped": float(und.mean()), "row_survival_damped": float(dam.mean()),
            "row_nofall_undamped": float(nofall[3:3 + k].mean()),
            "row_nofall_damped": float(nofall[3 + k:].mean()),
            "rescued": int(np.sum(~und & dam)), "broken": int(np.sum(und & ~dam)),
            "undamped_edge_speed": float(speed[3:3 + k][falls].min()) if falls.any() else None,
            "undamped_falls_before_touchdown": int(np.sum(~und & ~landed)),
            "row_impact_speed": [float(x) for x in speed[3:3 + k]],
            "row_undamped": und.tolist(), "row_damped": dam.tolist(),
        })
    return {"study": study.name, "base": study.base_name, "row_height": study.row_height,
            "descents": list(study.descents), "paper_descent": study.paper_descent, "variants": rows}


def markdown_table(table: dict) -> str:
    yn = lambda b: "yes" if b else "no"
    n = len(table["descents"])
    lines = [f"Fidelity study `{table['study']}` (base `{table['base']}`; row: {table['row_height'] * 1e3:g} mm, "
             f"{n} descent times {min(table['descents']):g}–{max(table['descents']):g} s; paper's point: "
             f"descent {table['paper_descent']:g} s)", "",
             "Survival = no fall and settled at the end (the tool's count); no-fall = did not fall (the "
             "paper's count). Claims use survival; a claim that the no-fall count reads differently is "
             "marked with its no-fall reading in brackets.", "",
             "| variant | change from the default | claim 1: flat survives | claim 2: undamped falls | "
             "claim 3: damped survives | row survival undamped / damped | row no-fall undamped / damped | "
             "rescued / broken | slowest undamped fall (m/s) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in table["variants"]:
        ch = ", ".join(f"{k.split('.', 1)[-1]} = {v}" for k, v in r["changes"].items()) or "—"
        edge = f"{r['undamped_edge_speed']:.2f}" if r["undamped_edge_speed"] is not None else "none"
        if r.get("undamped_falls_before_touchdown"):
            edge += f" ({r['undamped_falls_before_touchdown']} fell before touchdown)"
        c2, c3 = yn(r["claim2_undamped_falls"]), yn(r["claim3_damped_survives"])
        if "claim2_undamped_falls_nofall" in r:
            if r["claim2_undamped_falls_nofall"] != r["claim2_undamped_falls"]:
                c2 += f" (no-fall: {yn(r['claim2_undamped_falls_nofall'])})"
            if r["claim3_damped_survives_nofall"] != r["claim3_damped_survives"]:
                c3 += f" (no-fall: {yn(r['claim3_damped_survives_nofall'])})"
        nofall = (f"{r['row_nofall_undamped']:.2f} / {r['row_nofall_damped']:.2f}"
                  if "row_nofall_undamped" in r else "—")
        lines.append(f"| {r['variant']} | {ch} | {yn(r['claim1_flat_survives'])} | "
                     f"{c2} | {c3} | "
                     f"{r['row_survival_undamped']:.2f} / {r['row_survival_damped']:.2f} | {nofall} | "
                     f"{r['rescued']} / {r['broken']} | {edge} |")
    if "provenance" in table:
        p = table["provenance"]
        lines += ["", f"Device: {p.get('device')}; {table.get('compilations', '?')} compilations; "
                      f"git {p.get('git_revision')}."]
    return "\n".join(lines) + "\n"
