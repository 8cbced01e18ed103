"""Run configs: TOML files validated into the typed frozen dataclasses, before any jit.

Layout of a run config (every table and key optional; defaults = the obstacle with damping):

    name = "paper_obstacle"            # free text
    description = "..."                # free text
    [sim]                    duration [s], record_every [steps]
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

The units, meanings and reference table: `hoap2_mjx.config_reference`
(`python -m hoap2_mjx.config_reference > docs/config_reference.md`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import fnmatch
import math
import operator
import re
import sys
import tomllib
import types
import typing
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Optional

import pydantic
from pydantic import BeforeValidator, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, StrictStr

# mujoco.mjx print()s "Failed to import warp" to stdout when warp is absent; keep stdout clean
# for `python -m hoap2_mjx.config_reference > docs/config_reference.md`.
with contextlib.redirect_stdout(sys.stderr):
    from hoap2_mjx.controller import schedule as _schedule
    from hoap2_mjx.controller.params import ControllerOptions, ControllerParams
    from hoap2_mjx.controller.schedule import GainSchedule
    from hoap2_mjx.metrics import FallCriteria
    from hoap2_mjx import scenario as _scenario
    from hoap2_mjx.scenario import Scenario

DEFAULT_DT = 0.001  # s; the MJCF's <option timestep> (tests/test_config.py checks they agree)

# Physical constraints, checked after types. (key, op, bound, why): `key` may be a glob over
# "section.key" paths (every match is checked; a tuple value is checked element-wise); `bound`
# is a number, another key, or one of DERIVED. A None value (cop_margin = "none") is skipped.
CONSTRAINTS: tuple[tuple[str, str, float | str, str], ...] = (
    ("sim.duration", ">", 0.0, "a run lasts a positive time"),
    ("sim.record_every", ">", 0, "record every k >= 1 steps"),
    ("sim.record_every", "<=", "horizon", "at least one recorded sample"),
    ("sim.iterations", ">=", 1, "the constraint solver runs at least one iteration"),
    ("scenario.obstacle_height", ">=", 0.0, "0 = flat ground; holes are not modelled"),
    ("scenario.obstacle_length", ">", 0.0, "a box has a positive length"),
    ("scenario.friction", ">", 0.0, "a friction coefficient is positive"),
    ("scenario.contact_timeconst", ">=", "2*dt", "MuJoCo's solref is unstable below 2 dt"),
    ("scenario.contact_dampratio", ">", 0.0, "a damping ratio is positive"),
    ("scenario.torso_mass_scale", ">", 0.0, "a mass is positive"),
    ("scenario.torque_limit*", ">", 0.0, "a motor limit is positive (\"none\" = no limit)"),
    ("scenario.armature", ">=", 0.0, "a rotor inertia is non-negative"),
    ("scenario.joint_damping", ">=", 0.0, "a damping coefficient is non-negative"),
    ("controller.step.t_start", ">=", 0.0, "the step starts after t = 0"),
    ("controller.step.t_shift_start", ">=", 0.0, "the CoM pre-shift starts after t = 0"),
    ("controller.step.t_shift_start", "<=", "controller.step.t_start",
     "the pre-shift ends at the step start, so it cannot start after it"),
    ("controller.step.duration", ">", 0.0, "a step lasts a positive time"),
    ("controller.step.descent", ">", 0.0, "the swing descent lasts a positive time"),
    ("controller.step.descent", "<=", "controller.step.duration", "the descent is part of the step"),
    ("controller.step.apex", ">=", 0.0, "the swing foot rises above its start"),
    ("controller.swing.*", ">=", 0.0, "gains are non-negative"),
    ("controller.hold.*", ">=", 0.0, "gains are non-negative"),
    ("controller.touchdown.threshold", ">", 0.0, "a contact force threshold is positive"),
    ("controller.touchdown.arm_time", ">=", 0.0, "a time span is non-negative"),
    ("controller.touchdown.fallback", ">=", 0.0, "a time span is non-negative"),
    ("controller.schedule.K_*", ">=", 0.0, "gains are non-negative"),
    ("controller.schedule.D_*", ">=", 0.0, "gains are non-negative"),
    ("controller.schedule.t_compliant", ">=", 0.0, "the compliant phase starts after t = 0"),
    ("controller.schedule.t_compliant", "<=", "step_end",
     "the compliant swing phase ends at touchdown, so it must start before the step ends"),
    ("controller.schedule.impact_duration", ">=", 0.0, "a phase length is non-negative"),
    ("controller.schedule.recovery_duration", ">=", 0.0, "a phase length is non-negative"),
    ("controller.schedule.damper_delay", ">=", 0.0, "the damper window opens at or after touchdown"),
    ("controller.schedule.damper_duration", ">=", 0.0, "a window length is non-negative"),
    ("controller.schedule.damper_gain", ">=", 0.0, "the RAA gate is in [0, 1]"),
    ("controller.schedule.damper_gain", "<=", 1.0, "the RAA gate is in [0, 1]"),
    ("controller.schedule.tau", ">=", 0.0, "a gate temperature is non-negative (0 = exact)"),
    ("options.cop_margin", ">=", 0.0, "a margin inside the sole is non-negative"),
    ("options.raa_damping", ">=", 0.0, "a damping factor is non-negative"),
    ("options.raa_axes", ">=", 0.0, "axis weights are non-negative"),
    ("fall.height_ratio", ">", 0.0, "a fraction of the initial height, in (0, 1]"),
    ("fall.height_ratio", "<=", 1.0, "a fraction of the initial height, in (0, 1]"),
    ("fall.max_tilt_deg", ">", 0.0, "a tilt angle in (0, 180] deg"),
    ("fall.max_tilt_deg", "<=", 180.0, "a tilt angle in (0, 180] deg"),
    ("fall.clearance", ">=", 0.0, "a distance is non-negative"),
    ("fall.max_flight", ">", 0.0, "a time span is positive"),
    ("fall.unloaded_force", ">=", 0.0, "a force threshold is non-negative"),
    ("fall.final_speed", ">", 0.0, "a speed bound is positive"),
)

# Bounds computed from the config: name -> (meaning, f(flat values, dt)).
DERIVED: dict[str, tuple[str, typing.Callable[[dict, float], float]]] = {
    "2*dt": ("twice the time step", lambda v, dt: 2.0 * dt),
    "horizon": ("round(sim.duration / dt) steps", lambda v, dt: round(v["sim.duration"] / dt)),
    "step_end": ("controller.step.t_start + controller.step.duration",
                 lambda v, dt: v["controller.step.t_start"] + v["controller.step.duration"]),
}

_OPS = {">": operator.gt, ">=": operator.ge, "<": operator.lt, "<=": operator.le}

PRESETS: dict[str, typing.Callable[[], GainSchedule]] = {
    "paper_obstacle": _schedule.paper_obstacle,
    "paper_obstacle_nodamping": _schedule.paper_obstacle_nodamping,
    "paper_flat": _schedule.paper_flat,
}
DEFAULT_PRESET = "paper_obstacle"

# Sections other than the dataclasses': (key, type, default, unit, meaning).
_SIM_FIELDS = (
    ("duration", float, 2.5, "s", "simulated time (the horizon is rounded up to a multiple of record_every)"),
    ("record_every", int, 10, "steps", "keep the recorded signals every k steps"),
    ("iterations", int, 1, "-", "Newton iterations of MuJoCo's constraint solver per step (the MJCF's 1; "
     "static: another value recompiles)"),
)
_TOP_FIELDS = (
    ("name", str, "", "-", "free-text name of the run (default: the file's stem)"),
    ("description", str, "", "-", "free-text description"),
)

class ConfigError(ValueError):
    """An invalid run config; the message is one line and names the key path."""


# --------------------------------------------------------------------------- sections


def _controller_sections() -> dict[str, type]:
    hints = typing.get_type_hints(ControllerParams)
    return {f"controller.{f.name}": hints[f.name] for f in dataclasses.fields(ControllerParams)}


# "section" -> dataclass, in the order of the file layout
SECTIONS: dict[str, type] = {"scenario": Scenario, **_controller_sections(),
                             "options": ControllerOptions, "fall": FallCriteria}


def _none_string(v: Any) -> Any:
    return None if isinstance(v, str) and v.strip().lower() == "none" else v


def _is_optional_float(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType) and \
        set(typing.get_args(tp)) == {float, type(None)}


def _none_inf(v: Any) -> Any:
    return math.inf if isinstance(v, str) and v.strip().lower() == "none" else v


def _is_unbounded(tp: Any, default: Any) -> bool:
    """A float field whose default is inf (a limit that may be absent): "none" = inf."""
    return tp is float and isinstance(default, float) and math.isinf(default)


def _annotation(tp: Any, default: Any) -> Any:
    """Pydantic annotation of a dataclass field: numbers/bools/strings strict (TOML is typed:
    "1.0" or true is not a number), an int is accepted for a float, a list for a tuple."""
    if _is_unbounded(tp, default):  # "none" (or inf) = no limit; NaN is caught by CONSTRAINTS
        return typing.Annotated[StrictFloat, pydantic.types.AllowInfNan(True), BeforeValidator(_none_inf)]
    if tp is float:
        return StrictFloat
    if tp is bool:
        return StrictBool
    if tp is int:
        return StrictInt
    if tp is str:
        return StrictStr
    if _is_optional_float(tp):
        return typing.Annotated[Optional[StrictFloat], BeforeValidator(_none_string)]
    if tp is tuple and isinstance(default, tuple) and all(isinstance(x, float) for x in default):
        return tuple[(StrictFloat,) * len(default)]  # length from the default
    raise TypeError(f"config: no validator for field type {tp!r}")  # a new field type: add it here


_PYDANTIC = ConfigDict(extra="forbid", strict=False, allow_inf_nan=False)


def _field_specs(cls: type) -> list[tuple[str, Any, Any]]:
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        out.append((f.name, hints[f.name], default))
    return out


def _build_models() -> tuple[type[pydantic.BaseModel], dict[tuple[str, ...], type[pydantic.BaseModel]]]:
    """Pydantic models generated from the dataclasses; also path -> model (for error text)."""
    by_path: dict[tuple[str, ...], type[pydantic.BaseModel]] = {}

    def model(path: str, fields: dict[str, Any]) -> type[pydantic.BaseModel]:
        m = pydantic.create_model("cfg_" + path.replace(".", "_"), __config__=_PYDANTIC, **fields)
        by_path[tuple(path.split(".")) if path else ()] = m
        return m

    section_models = {}
    for sec, cls in SECTIONS.items():
        if cls is GainSchedule:  # overrides on top of a preset: absent = the preset's value
            fields = {n: (Optional[_annotation(tp, d)], None) for n, tp, d in _field_specs(cls)}
            fields["preset"] = (Literal[tuple(PRESETS)], DEFAULT_PRESET)
        elif cls is Scenario:  # overrides on top of a named plant: absent = the plant's value
            fields = {n: (Optional[_annotation(tp, d)], None) for n, tp, d in _field_specs(cls)}
            fields["plant"] = (Literal[tuple(_scenario.PLANTS)], _scenario.DEFAULT_PLANT)
        else:
            fields = {n: (_annotation(tp, d), d) for n, tp, d in _field_specs(cls)}
        section_models[sec] = model(sec, fields)
    sim = model("sim", {n: (_annotation(tp, d), d) for n, tp, d, _, _ in _SIM_FIELDS})
    ctrl = model("controller", {s.split(".")[1]: (m, Field(default_factory=m))
                                for s, m in section_models.items() if s.startswith("controller.")})
    top = {n: (Optional[_annotation(tp, d)], None) for n, tp, d, _, _ in _TOP_FIELDS}
    top["sim"] = (sim, Field(default_factory=sim))
    top["controller"] = (ctrl, Field(default_factory=ctrl))
    for sec, m in section_models.items():
        if not sec.startswith("controller."):
            top[sec] = (m, Field(default_factory=m))
    return model("", top), by_path


_ROOT, _MODEL_AT = _build_models()


# --------------------------------------------------------------------------- errors


def _got(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, Mapping):
        return "a table"
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def _key(loc: tuple) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (("." if out else "") + str(part))
    return out


_EXPECTED = {
    "float_type": "a number", "float_parsing": "a number", "finite_number": "a finite number",
    "int_type": "an integer", "int_parsing": "an integer", "int_from_float": "an integer",
    "bool_type": "true or false", "bool_parsing": "true or false", "string_type": "a string",
    "model_type": "a table", "dict_type": "a table",
}


def _pydantic_message(err: dict, raw: Any) -> str:
    loc, typ, inp = tuple(err["loc"]), err["type"], err.get("input")
    if typ == "extra_forbidden":
        allowed = ", ".join(sorted(_MODEL_AT[loc[:-1]].model_fields))
        return f"unknown key '{_key(loc)}' (allowed: {allowed})"
    if typ == "literal_error" and loc[-1] == "preset":
        return f"'{_key(loc)}': unknown preset {_got(inp)} (allowed: {', '.join(PRESETS)})"
    if typ == "literal_error" and loc[-1] == "plant":
        return f"'{_key(loc)}': unknown plant {_got(inp)} (allowed: {', '.join(_scenario.PLANTS)})"
    field = _field_at(loc)
    if field is not None:
        field_loc, tp, default = field
        if isinstance(default, tuple):  # report the whole list against its length
            return (f"'{_key(field_loc)}': expected a list of {len(default)} finite numbers, "
                    f"got {_got(_lookup(raw, field_loc))}")
        if (_is_optional_float(tp) or _is_unbounded(tp, default)) and typ in ("float_type", "float_parsing"):
            return f"'{_key(loc)}': expected a number or \"none\", got {_got(inp)}"
    if typ in _EXPECTED:
        return f"'{_key(loc)}': expected {_EXPECTED[typ]}, got {_got(inp)}"
    return f"'{_key(loc)}': {err['msg']}, got {_got(inp)}"


def _field_at(loc: tuple) -> tuple[tuple, Any, Any] | None:
    """(loc of the dataclass field, its type, its default) that `loc` points into, or None."""
    for n in range(1, len(loc)):
        cls = SECTIONS.get(".".join(map(str, loc[:n])))
        if cls is not None:
            for name, tp, default in _field_specs(cls):
                if name == loc[n]:
                    return loc[:n + 1], tp, default
    return None


def _lookup(d: Any, loc: tuple) -> Any:
    for part in loc:
        if isinstance(d, Mapping) and part in d:
            d = d[part]
        else:
            return None
    return d


def _fail(source: str, msgs: list[str]) -> typing.NoReturn:
    more = f" (and {len(msgs) - 1} more error{'s' if len(msgs) > 2 else ''})" if len(msgs) > 1 else ""
    raise ConfigError(f"{source}: {msgs[0]}{more}".replace("\n", " "))


# --------------------------------------------------------------------------- RunConfig


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One validated run: everything a rollout needs besides the model."""

    name: str = DEFAULT_PRESET
    description: str = ""
    duration: float = 2.5  # s
    record_every: int = 10  # steps
    iterations: int = 1  # Newton iterations per step (static)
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
        """The static `rollout.RolloutSpec` of this run."""
        from hoap2_mjx.rollout import RolloutSpec  # lazy: no import cycle if rollout uses config

        return RolloutSpec(horizon=self.horizon(dt), record_every=self.record_every, remat=remat,
                           opts=self.options, iterations=self.iterations)

    def to_dict(self) -> dict:
        """Plain JSON- (and TOML-) able dict in the file layout; `from_dict` inverts it."""
        ctrl = {s.split(".")[1]: _plain(getattr(self.params, s.split(".")[1]))
                for s in SECTIONS if s.startswith("controller.")}
        preset = next((n for n, f in PRESETS.items() if f() == self.params.schedule), None)
        if preset is not None:  # informative only: every schedule field is written anyway
            ctrl["schedule"] = {"preset": preset, **ctrl["schedule"]}
        scen = _plain(self.scenario)
        plant = next((n for n, fields in _scenario.PLANTS.items()
                      if all(getattr(self.scenario, k) == v for k, v in fields.items())), None)
        if plant is not None:  # informative only, as the schedule preset
            scen = {"plant": plant, **scen}
        return {"name": self.name, "description": self.description,
                "sim": {"duration": float(self.duration), "record_every": int(self.record_every),
                        "iterations": int(self.iterations)},
                "scenario": scen, "controller": ctrl,
                "options": _plain(self.options), "fall": _plain(self.fall)}

    @classmethod
    def from_dict(cls, data: Mapping, *, source: str = "<dict>", dt: float = DEFAULT_DT) -> RunConfig:
        return parse_config(data, source, dt=dt)


def _plain(obj: Any) -> dict:
    out = {}
    for name, tp, _ in _field_specs(type(obj)):
        v = getattr(obj, name)
        if v is None or (tp is float and math.isinf(v)):
            out[name] = "none"
        elif isinstance(v, tuple):
            out[name] = [float(x) for x in v]
        elif tp is float:
            out[name] = float(v)
        else:
            out[name] = v
    return out


def _flat(cfg: RunConfig) -> dict[str, Any]:
    """"section.key" -> value of every constrained field."""
    flat = {"sim.duration": cfg.duration, "sim.record_every": cfg.record_every,
            "sim.iterations": cfg.iterations}
    for sec in SECTIONS:
        parts = sec.split(".")
        obj = getattr(cfg.params, parts[1]) if parts[0] == "controller" else getattr(cfg, sec)
        for f in dataclasses.fields(obj):
            flat[f"{sec}.{f.name}"] = getattr(obj, f.name)
    return flat


def check_constraints(cfg: RunConfig, dt: float = DEFAULT_DT) -> list[str]:
    """Messages of every violated CONSTRAINTS row (empty: physically valid)."""
    flat = _flat(cfg)
    msgs = []
    for pattern, op, bound, why in CONSTRAINTS:
        keys = [k for k in flat if fnmatch.fnmatchcase(k, pattern)]
        if not keys:
            raise KeyError(f"CONSTRAINTS row {pattern!r} matches no config key")
        if isinstance(bound, str):
            if bound in DERIVED:
                meaning, f = DERIVED[bound]
                b = f(flat, dt)
                label = f"{bound} = {b:g} ({meaning})"
            else:
                b, label = flat[bound], f"{bound} = {flat[bound]:g}"
        else:
            b, label = bound, f"{bound:g}"
        for k in keys:
            v = flat[k]
            vals = v if isinstance(v, tuple) else (v,)
            if any(x is not None and not _OPS[op](x, b) for x in vals):
                msgs.append(f"'{k}' must be {op} {label}, got {_got(v)}: {why}")
    return msgs


# --------------------------------------------------------------------------- parsing


def parse_config(data: Mapping, source: str = "<dict>", *, dt: float = DEFAULT_DT,
                 default_name: str = "") -> RunConfig:
    """Validate a dict in the file layout into a `RunConfig` (raises `ConfigError`)."""
    if not isinstance(data, Mapping):
        _fail(source, [f"expected a table at the top level, got {_got(data)}"])
    try:
        m = _ROOT.model_validate(dict(data))
    except pydantic.ValidationError as e:
        _fail(source, [_pydantic_message(err, data) for err in e.errors()])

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
        _fail(source, [f"'options.{hit.group(1)}': {e}" if hit else f"'options': {e}"])
    cfg = RunConfig(
        name=m.name if m.name is not None else default_name,
        description=m.description or "",
        duration=float(m.sim.duration), record_every=m.sim.record_every, iterations=m.sim.iterations,
        scenario=_scenario_of(m.scenario.model_dump()), params=ControllerParams(**ctrl),
        options=options, fall=FallCriteria(**m.fall.model_dump()))
    msgs = check_constraints(cfg, dt)
    if msgs:
        _fail(source, msgs)
    return cfg


def _scenario_of(values: dict) -> Scenario:
    """The named plant with the given (non-None) field overrides."""
    name = values.pop("plant")
    return _scenario.plant(name, **{k: v for k, v in values.items() if v is not None})


def packaged_configs() -> list[str]:
    """Names of the configs shipped with the package (load_config(name) loads them)."""
    d = resources.files("hoap2_mjx") / "configs"
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".toml"))


def _resolve(path: str | Path) -> Path:
    p = Path(path)
    if p.is_file():
        return p
    if isinstance(path, str) and p.suffix == "" and len(p.parts) == 1:  # a bare name
        packaged = resources.files("hoap2_mjx") / "configs" / f"{path}.toml"
        if packaged.is_file():
            return Path(str(packaged))
        raise ConfigError(f"{path}: no such config file or packaged config "
                          f"(packaged: {', '.join(packaged_configs())})")
    raise ConfigError(f"{path}: no such config file")


def load_config(path: str | Path, *, dt: float = DEFAULT_DT) -> RunConfig:
    """Load a TOML run config from a path, or a packaged one by bare name ("paper_obstacle")."""
    p = _resolve(path)
    source = str(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: invalid TOML: {e}".replace("\n", " ")) from None
    return parse_config(data, source, dt=dt, default_name=p.stem)


def default_config() -> RunConfig:
    """The obstacle with the RAA damper (Table 2): every default."""
    return parse_config({"name": DEFAULT_PRESET})
