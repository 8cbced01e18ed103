"""Run configs: TOML files validated into the typed frozen dataclasses, before any jit.

Layout of a run config (every table and key optional; defaults = the obstacle with damping):

    name = "paper_obstacle"            # free text
    description = "..."                # free text
    [sim]                    duration [s], record_every [steps], iterations, joints (static)
    [scenario]               plant = one of scenario.PLANTS, plus any `scenario.Scenario` field
                             (an override; motor limits: a number or "none" = no limit)
    [controller.step]        any `controller.params.StepParams` field
    [controller.swing]       any `SwingGains` field
    [controller.hold]        any `HoldGains` field
    [controller.touchdown]   any `TouchdownParams` field
    [controller.schedule]    preset = one of PRESETS, plus any `GainSchedule` field (an override)
    [options]                any `ControllerOptions` field (cop_margin: a number or "none")
    [fall]                   any `metrics.FallCriteria` field

The dataclasses are the single source of truth for field names, types and defaults: the
pydantic models below are generated from `dataclasses.fields`. Validation happens in three
stages, each failing with a one-line `ConfigError` that names the key path:
  1. types and unknown keys (pydantic, extra="forbid"; NaN / inf rejected everywhere),
  2. the dataclasses' own checks (ControllerOptions' allowed strings),
  3. the physical constraints in CONSTRAINTS (one table, right below).

Horizon: ``RunConfig.spec(dt)`` uses round(duration / dt) steps, rounded UP to a multiple of
record_every (RolloutSpec needs record_every to divide the horizon), so a run may last up to
record_every − 1 steps longer than `duration`.

The units, meanings and reference table: `hoap2_mjx.config.reference`
(`python -m hoap2_mjx.config.reference > docs/config_reference.md`).
"""

from __future__ import annotations

import dataclasses
import fnmatch
import re
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from hoap2_mjx.config import constraints, schema
from hoap2_mjx.controller import schedule
from hoap2_mjx.controller.params import ControllerOptions, ControllerParams
from hoap2_mjx.controller.schedule import GainSchedule
from hoap2_mjx.sim.metrics import FallCriteria
from hoap2_mjx.plant import bodies
from hoap2_mjx.plant.physics import SOLVER_ITERATIONS
from hoap2_mjx.plant.model import DEFAULT_JOINTS, JOINT_STRUCTURES
from hoap2_mjx.plant.scenario import DEFAULT_PLANT, PLANTS, Scenario, plant
from hoap2_mjx.sim.rollout import RolloutSpec
from hoap2_mjx.config.schema import ConfigError, fail, field_specs

DEFAULT_DT = 0.001  # s; the MJCF's <option timestep> (tests/test_config.py checks they agree)

# Physical constraints, checked after types: the "run" rows of the one table
# (`constraints.CONSTRAINTS`: key glob, op, bound, why; see there).
CONSTRAINTS = constraints.rows("run")
DERIVED = constraints.DERIVED

PRESETS: dict[str, typing.Callable[[], GainSchedule]] = {
    "paper_obstacle": schedule.paper_obstacle,
    "paper_obstacle_nodamping": schedule.paper_obstacle_nodamping,
    "paper_flat": schedule.paper_flat,
}
DEFAULT_PRESET = "paper_obstacle"

# The run default replicates the paper's robot: the authors' 20 joints (the MJCF's waist, wrists
# and neck welded): model.DEFAULT_JOINTS, the one default (this name is the same object). The
# MJCF itself, `model.load()` and the test fixtures keep all 25 hinges (model.MJCF_JOINTS).
DEFAULT_RUN_JOINTS = DEFAULT_JOINTS

# Sections other than the dataclasses': (key, type, default, unit, meaning).
SIM_FIELDS = (
    ("duration", float, 2.5, "s", "simulated time (the horizon is rounded up to a multiple of record_every)"),
    ("record_every", int, 10, "steps", "keep the recorded signals every k steps"),
    ("iterations", int, SOLVER_ITERATIONS, "-", "Newton iterations of MuJoCo's constraint solver per step "
     f"(default {SOLVER_ITERATIONS}: converged, docs/solver_iterations.md; 1 was the only count MJX's own "
     "solve could be reverse-differentiated at; static: another value recompiles)"),
    ("joints", Literal[JOINT_STRUCTURES], DEFAULT_RUN_JOINTS, "-",
     '"welded" (default: the authors\' 20 joints, the MJCF\'s waist, wrists and neck welded at the '
     'stand pose, nv 26) or "held" (the MJCF\'s 25 hinges, those five PD-held by the controller, '
     "options.hold_extra_joints, nv 31); static: its own engine and compilation"),
)
TOP_FIELDS = (
    ("name", str, "", "-", "free-text name of the run (default: the file's stem)"),
    ("description", str, "", "-", "free-text description"),
)

# --------------------------------------------------------------------------- sections


def _controller_sections() -> dict[str, type]:
    hints = typing.get_type_hints(ControllerParams)
    return {f"controller.{f.name}": hints[f.name] for f in dataclasses.fields(ControllerParams)}


# "section" -> dataclass, in the order of the file layout
SECTIONS: dict[str, type] = {"scenario": Scenario, **_controller_sections(),
                             "options": ControllerOptions, "fall": FallCriteria}


def _build_schema() -> schema.Schema:
    """The run file's pydantic models, generated from the dataclasses (schema.Schema)."""
    s = schema.Schema()
    section_models = {}
    for sec, cls in SECTIONS.items():
        path = tuple(sec.split("."))
        if cls is GainSchedule:  # overrides on top of a preset: absent = the preset's value
            fields = s.dataclass_fields(path, cls, overrides=True)
            fields["preset"] = (Literal[tuple(PRESETS)], DEFAULT_PRESET)
        elif cls is Scenario:  # overrides on top of a named plant: absent = the plant's value
            fields = s.dataclass_fields(path, cls, overrides=True)
            fields["plant"] = (Literal[tuple(PLANTS)], DEFAULT_PLANT)
            # a body model by name in files (the Scenario holds its code: data, batchable)
            fields["body_model"] = (typing.Optional[Literal[bodies.BODY_MODELS]], None)
        else:
            fields = s.dataclass_fields(path, cls)
        section_models[sec] = s.model(path, fields)
    for n, tp, d, _, _ in SIM_FIELDS:
        s.leaves[("sim", n)] = (tp, d)
    sim = s.model(("sim",), {n: (schema.annotation(tp, d), d) for n, tp, d, _, _ in SIM_FIELDS})
    ctrl = s.model(("controller",), {sec.split(".")[1]: (m, Field(default_factory=m))
                                     for sec, m in section_models.items() if sec.startswith("controller.")})
    top = {n: (typing.Optional[schema.annotation(tp, d)], None) for n, tp, d, _, _ in TOP_FIELDS}
    top["sim"] = (sim, Field(default_factory=sim))
    top["controller"] = (ctrl, Field(default_factory=ctrl))
    for sec, m in section_models.items():
        if not sec.startswith("controller."):
            top[sec] = (m, Field(default_factory=m))
    s.root = s.model((), top)
    return s


SCHEMA = _build_schema()


# --------------------------------------------------------------------------- RunConfig


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One validated run: everything a rollout needs besides the model."""

    name: str = DEFAULT_PRESET
    description: str = ""
    duration: float = 2.5  # s
    record_every: int = 10  # steps
    iterations: int = SOLVER_ITERATIONS  # Newton iterations per step (static)
    joints: str = DEFAULT_RUN_JOINTS  # joint structure, model.JOINT_STRUCTURES (static)
    scenario: Scenario = dataclasses.field(default_factory=Scenario)
    params: ControllerParams = dataclasses.field(default_factory=ControllerParams)
    options: ControllerOptions = dataclasses.field(default_factory=ControllerOptions)
    fall: FallCriteria = dataclasses.field(default_factory=FallCriteria)

    def horizon(self, dt: float = DEFAULT_DT) -> int:
        """round(duration / dt) rounded UP to a multiple of record_every (RolloutSpec needs it
        to divide the horizon): the run may be up to record_every − 1 steps longer."""
        n = max(round(self.duration / dt), 1)
        return -(-n // self.record_every) * self.record_every

    def spec(self, dt: float = DEFAULT_DT, *, remat: bool = False):
        """The static `rollout.RolloutSpec` of this run. A run is forward only, so its solver
        iterations run in MJX's while loop (RolloutSpec.solve_loop; the same values as the
        scan that reverse mode needs, fewer passes where a batch converges early); remat (a
        spec to differentiate) takes the scan."""

        return RolloutSpec(horizon=self.horizon(dt), record_every=self.record_every, remat=remat,
                           opts=self.options, iterations=self.iterations, joints=self.joints,
                           solve_loop="scan" if remat else "while")

    def to_dict(self) -> dict:
        """Plain JSON- (and TOML-) able dict in the file layout; `from_dict` inverts it."""
        ctrl = {s.split(".")[1]: schema.plain(getattr(self.params, s.split(".")[1]))
                for s in SECTIONS if s.startswith("controller.")}
        preset = next((n for n, f in PRESETS.items() if f() == self.params.schedule), None)
        if preset is not None:  # informative only: every schedule field is written anyway
            ctrl["schedule"] = {"preset": preset, **ctrl["schedule"]}
        scen = schema.plain(self.scenario)
        plant_name = next((n for n, fields in PLANTS.items()
                           if all(getattr(self.scenario, k) == v for k, v in fields.items())), None)
        if plant_name is not None:  # informative only, as the schedule preset
            scen = {"plant": plant_name, **scen}
        scen["body_model"] = bodies.BODY_MODELS[int(round(self.scenario.body_model))]
        return {"name": self.name, "description": self.description,
                "sim": {"duration": float(self.duration), "record_every": int(self.record_every),
                        "iterations": int(self.iterations), "joints": self.joints},
                "scenario": scen, "controller": ctrl,
                "options": schema.plain(self.options), "fall": schema.plain(self.fall)}

    @classmethod
    def from_dict(cls, data: Mapping, *, source: str = "<dict>", dt: float = DEFAULT_DT) -> RunConfig:
        return parse_config(data, source, dt=dt)


def _flat(cfg: RunConfig) -> dict[str, Any]:
    """"section.key" -> value of every constrained field."""
    flat = {"sim.duration": cfg.duration, "sim.record_every": cfg.record_every,
            "sim.iterations": cfg.iterations, "sim.joints": cfg.joints}
    for sec in SECTIONS:
        parts = sec.split(".")
        obj = getattr(cfg.params, parts[1]) if parts[0] == "controller" else getattr(cfg, sec)
        for f in dataclasses.fields(obj):
            flat[f"{sec}.{f.name}"] = getattr(obj, f.name)
    return flat


def check_constraints(cfg: RunConfig, dt: float = DEFAULT_DT) -> list[str]:
    """Messages of every violated CONSTRAINTS row (empty: physically valid)."""
    flat = _flat(cfg)
    for pattern, *_ in CONSTRAINTS:  # a stale row (a renamed field) is a bug, not a pass
        if not any(fnmatch.fnmatchcase(k, pattern) for k in flat):
            raise KeyError(f"CONSTRAINTS row {pattern!r} matches no config key")
    return schema.check_rules(CONSTRAINTS, flat, DERIVED, dt)


# --------------------------------------------------------------------------- parsing


def parse_config(data: Mapping, source: str = "<dict>", *, dt: float = DEFAULT_DT,
                 default_name: str = "") -> RunConfig:
    """Validate a dict in the file layout into a `RunConfig` (raises `ConfigError`)."""
    m = SCHEMA.validate(data, source)

    ctrl = {}
    for sec, cls in SECTIONS.items():
        if not sec.startswith("controller."):
            continue
        name = sec.split(".")[1]
        values = getattr(m.controller, name).model_dump()
        if cls is GainSchedule:
            base = PRESETS[values.pop("preset")]()
            ctrl[name] = dataclasses.replace(base, **{k: v for k, v in values.items() if v is not None})
        else:
            ctrl[name] = cls(**values)
    opt_values = m.options.model_dump()
    try:
        options = ControllerOptions(**opt_values)
    except ValueError as e:  # its __post_init__ names the option: "controller option torque=..."
        hit = re.search(r"option (\w+)=", str(e))
        fail(source, [f"'options.{hit.group(1)}': {e}" if hit else f"'options': {e}"])
    cfg = RunConfig(
        name=m.name if m.name is not None else default_name,
        description=m.description or "",
        duration=float(m.sim.duration), record_every=m.sim.record_every, iterations=m.sim.iterations,
        joints=m.sim.joints,
        scenario=_scenario_of(m.scenario.model_dump()), params=ControllerParams(**ctrl),
        options=options, fall=FallCriteria(**m.fall.model_dump()))
    msgs = check_constraints(cfg, dt)
    if msgs:
        fail(source, msgs)
    return cfg


def _scenario_of(values: dict) -> Scenario:
    """The named plant with the given (non-None) field overrides."""
    name = values.pop("plant")
    if isinstance(values.get("body_model"), str):
        values["body_model"] = float(bodies.code(values["body_model"]))
    return plant(name, **{k: v for k, v in values.items() if v is not None})


def packaged_configs() -> list[str]:
    """Names of the run configs shipped with the package (load_config(name) loads them; the tune
    files beside them have a [scenarios] table)."""
    return schema.packaged("configs", without_table="scenarios")


def resolve(path: str | Path, rel_to: Path | None = None) -> Path:
    """A run-config path, or a packaged config's by bare name (ConfigError if neither)."""
    return schema.resolve(path, "configs", "config", rel_to)


def load_config(path: str | Path, *, dt: float = DEFAULT_DT) -> RunConfig:
    """Load a TOML run config from a path, or a packaged one by bare name ("paper_obstacle")."""
    p = resolve(path)
    return parse_config(schema.read_toml(p, str(path)), str(path), dt=dt, default_name=p.stem)


def default_config() -> RunConfig:
    """The obstacle with the RAA damper (Table 2): every default."""
    return parse_config({"name": DEFAULT_PRESET})
