"""Sweep files: TOML validated into a `SweepSpec` through the one config mechanism (`schema`).

    name = "default"
    base = "paper_obstacle"        # run config (name or path) the cells start from
    chunk_size = 64                # rollouts per compiled call (a multiple of the devices;
                                   # absent: the device's, 64 on a CPU, 32,768 on a GPU)
    duration = 2.5                 # optional: overrides the base config's sim.duration [s]
    [axes]                         # case keys (`hoap2_mjx.sim.cases`): values or a range
    "scenario.obstacle_height" = { start = 0.0, stop = 0.04, num = 9 }
    "controller.step.descent"  = { values = [0.07, 0.09, 0.11] }    # or just [0.07, 0.09, 0.11]
    [schedules]                    # compared side by side (a "schedule" axis)
    no_damping = { preset = "paper_obstacle_nodamping" }
    paper      = { preset = "paper_obstacle" }
    tuned      = { file = "runs/tune/tuned_schedule.toml", D_omega = 50.0 }   # + overrides
                 # (a relative file is looked up next to the sweep file, then in the working folder)
    [perturb]                      # optional: R rollouts per cell (sim/replicas.py), e.g.
    replicas = 8                   # every size has a default (`replicas.Perturb`); 0 = not perturbed
    joint_angle = 0.001            # no [perturb]: one unperturbed rollout per cell

Axis keys are case keys: any float leaf of the controller parameters or the scenario (a key
that would need a recompile, options.* / fall.* / sim.*, is refused with the reason). Axis
values are checked against the run-config constraints at both ends. Dimension names are the
last key part, or the full key where two axes share it (`cases.dim_names`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any, Literal, Optional

import numpy as np
from pydantic import StrictStr

from hoap2_mjx.plant import bodies
from hoap2_mjx.sim import cases, replicas
from hoap2_mjx.config import constraints, schema
from hoap2_mjx.config.run import DEFAULT_DT, DEFAULT_PRESET, PRESETS, RunConfig, check_constraints, load_config, parse_config
from hoap2_mjx.controller.params import ControllerParams
from hoap2_mjx.controller.schedule import GainSchedule
from hoap2_mjx.plant.scenario import Scenario
from hoap2_mjx.config.schema import ConfigError, fail


@dataclasses.dataclass(frozen=True)
class SweepFile:
    """The top level of a sweep file ([axes] and [schedules] are checked per entry below)."""

    name: str | None = None
    description: str = ""
    base: str = DEFAULT_PRESET
    chunk_size: int | None = None  # None: the device's (`default_chunk_size`)
    duration: float | None = None
    axes: dict[str, Any] = dataclasses.field(default_factory=dict)
    schedules: dict[str, Any] = dataclasses.field(default_factory=dict)
    perturb: dict[str, Any] | None = None


@dataclasses.dataclass(frozen=True)
class AxisTable:
    """One [axes] entry: `values`, or `start`, `stop` and `num` (np.linspace)."""

    values: list[float] | None = None
    start: float | None = None
    stop: float | None = None
    num: int | None = None


def _schedule_schema() -> schema.Schema:
    """A [schedules] entry: preset or file, plus any GainSchedule field as an override."""
    s = schema.Schema()
    fields = s.dataclass_fields((), GainSchedule, overrides=True)
    fields["preset"] = (Optional[Literal[tuple(PRESETS)]], None)
    fields["file"] = (Optional[StrictStr], None)
    s.root = s.model((), fields)
    return s


FILE_SCHEMA = schema.Schema.of(SweepFile)
PERTURB_SCHEMA = schema.Schema.of(replicas.Perturb)
AXIS_SCHEMA = schema.Schema.of(AxisTable)
@dataclasses.dataclass(frozen=True)
class LimitAxisTable(AxisTable):
    """An [axes] entry of a limit (a field whose default is inf): "none" = no limit."""

    values: list[schema.Limit] | None = None


LIMIT_AXIS_SCHEMA = schema.Schema.of(LimitAxisTable)
SCHEDULE_SCHEMA = _schedule_schema()


@dataclasses.dataclass(frozen=True)
class Axis:
    key: str  # full dotted case key, e.g. "scenario.obstacle_height"
    values: tuple
    name: str = ""  # dimension name (SweepSpec sets it: unique over the axes)


@dataclasses.dataclass(frozen=True)
class SweepSpec:
    name: str
    base: RunConfig
    axes: tuple[Axis, ...]
    schedules: tuple[tuple[str, GainSchedule], ...]
    chunk_size: int
    text: str  # the sweep file, kept with the results
    perturb: replicas.Perturb = replicas.NONE  # R rollouts per cell and their perturbations

    def __post_init__(self):
        names = cases.dim_names([a.key for a in self.axes])
        object.__setattr__(self, "axes", tuple(dataclasses.replace(a, name=n) for a, n in zip(self.axes, names)))

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self.schedules),) + tuple(len(a.values) for a in self.axes)

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.shape))

    @property
    def replicas(self) -> int:
        return self.perturb.replicas

    @property
    def n_rollouts(self) -> int:
        """cells × replicas: the rollouts the chunks run (rollout i·R + r = replica r of cell i)."""
        return self.n_cells * self.replicas

    @property
    def n_chunks(self) -> int:
        return -(-self.n_rollouts // self.chunk_size)

    def digest(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()[:16]


# Rollouts per compiled call when the sweep file sets none, by the platform that runs it: on
# the CPU the batch that the tests and the 2-core maps use; on a GPU the batch at which the
# closed loop's throughput saturates one card (`hoap2-mjx bench` on an H200: 3.21 M steps/s at
# 32,768, 3.33 M at 65,536, 2.61 M at 8,192). Never more than the sweep's rollouts rounded up to
# CHUNK_QUANTUM, so a small sweep on a GPU is not padded to 32 k.
DEFAULT_CHUNK = {"cpu": 64, "gpu": 32768}
CHUNK_QUANTUM = 64


def default_chunk_size(n_rollouts: int, platform: str | None = None, devices: int | None = None) -> int:
    """The chunk size of a sweep file without one: the fewest chunks of at most
    DEFAULT_CHUNK[platform] (the default JAX backend; an unknown one is taken as a GPU), each
    then as small as holds them (rounded up to CHUNK_QUANTUM and to a multiple of the local
    devices), so the last chunk pads little: 81,600 rollouts on a GPU run as 3 chunks of
    27,200, not as 3 of 32,768 (17 % padding)."""
    import jax

    platform = platform or jax.default_backend()
    devices = devices or jax.local_device_count()
    most = DEFAULT_CHUNK.get(platform, DEFAULT_CHUNK["gpu"])
    chunks = max(-(-n_rollouts // most), 1)
    want = -(-(-(-n_rollouts // chunks)) // CHUNK_QUANTUM) * CHUNK_QUANTUM
    return max(-(-want // devices) * devices, devices)


def _probe(base: RunConfig, dt: float):
    """probe(key, value) -> run-constraint messages of the base config with one case value."""
    def probe(key, value):
        params, scen = cases.apply(base.params, base.scenario, {key: value})
        return check_constraints(dataclasses.replace(base, params=params, scenario=scen), dt)
    return probe


def _body_model_codes(raw: Any, src: str, key: str) -> Any:
    """An axis over body models written by name: ["authors_as_run", "webots"] -> their codes."""
    vals = raw.get("values") if isinstance(raw, dict) else raw
    if not isinstance(vals, list) or not all(isinstance(v, str) for v in vals):
        fail(src, f"'axes.{key}': expected a list of body model names ({', '.join(bodies.BODY_MODELS)}), "
                  f"got {schema.got(vals)}")
    try:
        return [float(bodies.code(v)) for v in vals]
    except ValueError as e:
        fail(src, f"'axes.{key}': {e}")


def _axis(key: str, raw: Any, base: RunConfig, src: str, dt: float) -> tuple[Axis, int]:
    try:
        full = cases.resolve(key)
    except cases.CaseKeyError as e:
        fail(src, f"axis {e}")
    if full == "scenario.body_model":  # body models by name (codes are the data)
        raw = _body_model_codes(raw, src, key)
    unbounded = np.isinf(cases.base_value(base.params, base.scenario, full)) or \
        np.isinf(cases.base_value(ControllerParams(), Scenario(), full))
    table = (LIMIT_AXIS_SCHEMA if unbounded else AXIS_SCHEMA).validate(
        raw if isinstance(raw, dict) else {"values": raw}, src, ("axes", key))
    if table.values is not None and any(np.isnan(v) for v in table.values):
        fail(src, f"'axes.{key}.values': expected a list of finite numbers, got {schema.got(table.values)}")
    if table.values is not None:
        vals = list(table.values)
    elif None in (table.start, table.stop, table.num):
        fail(src, f"'axes.{key}' needs 'values' or 'start', 'stop' and 'num'")
    else:
        vals = np.linspace(table.start, table.stop, max(table.num, 0)).tolist()
    msgs = cases.check_values(_probe(base, dt), full, vals) if vals else []
    if msgs:
        fail(src, [f"'axes.{key}': {m}" for m in msgs])
    return Axis(key=full, values=tuple(float(v) for v in vals)), len(vals)


def _schedule(name: str, raw: Any, base: RunConfig, src: str, dt: float) -> GainSchedule:
    table = SCHEDULE_SCHEMA.validate(raw, src, ("schedules", name)).model_dump()
    file, preset = table.pop("file"), table.pop("preset")
    if file is not None:  # relative paths: next to the sweep file first, then the working folder
        f = Path(file)
        if not f.is_absolute() and (Path(src).parent / f).is_file():
            f = Path(src).parent / f
        sched = load_config(f, dt=dt).params.schedule
    elif preset is not None:
        sched = PRESETS[preset]()
    else:
        sched = base.params.schedule
    sched = dataclasses.replace(sched, **{k: v for k, v in table.items() if v is not None})
    # validated through the run-config checks (negative durations etc.)
    schema.within(src, f"schedules.{name}", lambda s: parse_config(schema.merge(
        base.to_dict(), {"controller": {"schedule": schema.plain(sched)}}), s, dt=dt))
    return sched


def parse_perturb(raw: Any, src: str) -> replicas.Perturb:
    """The [perturb] table (of a sweep or a tune file): types and unknown keys, then the sizes'
    own checks (one line each)."""
    values = PERTURB_SCHEMA.validate(raw, src, ("perturb",)).model_dump()
    try:
        return schema.build(replicas.Perturb, values)
    except ValueError as e:  # "<field>=<value> must ..."
        fail(src, f"'perturb.{str(e).split('=', 1)[0]}': {e}")


def parse_sweep(data: dict, src: str = "<dict>", text: str | None = None, *, dt: float = DEFAULT_DT) -> SweepSpec:
    """Validate a sweep-file dict into a `SweepSpec` (raises a one-line `ConfigError`)."""
    top = schema.build(SweepFile, FILE_SCHEMA.validate(data, src).model_dump())
    base = load_config(top.base, dt=dt)
    if top.duration is not None:
        base = parse_config(schema.merge(base.to_dict(), {"sim": {"duration": top.duration}}), src, dt=dt)
    axes, flat = [], schema.flatten(top)
    for key, raw in top.axes.items():
        ax, num = _axis(key, raw, base, src, dt)
        axes.append(ax)
        flat[f"axes.{key}.num"] = num
    msgs = schema.check_rules(constraints.rows("sweep"), flat, constraints.DERIVED, dt)
    if msgs:
        fail(src, msgs)
    seen = {}
    for ax, key in zip(axes, top.axes):
        if ax.key in seen:
            fail(src, f"'axes.{key}': the same key as 'axes.{seen[ax.key]}'")
        seen[ax.key] = key
    scheds = top.schedules or {"base": {}}
    schedules = tuple((n, _schedule(n, s, base, src, dt)) for n, s in scheds.items())
    perturb = replicas.NONE if top.perturb is None else parse_perturb(top.perturb, src)
    chunk = top.chunk_size
    if chunk is None:
        n = int(np.prod([len(schedules)] + [len(a.values) for a in axes])) * perturb.replicas
        chunk = default_chunk_size(n)
    return SweepSpec(name=top.name if top.name is not None else Path(src).stem, base=base, axes=tuple(axes),
                     schedules=schedules, chunk_size=chunk,
                     text=text if text is not None else json.dumps(data, sort_keys=True), perturb=perturb)


def load_sweep(path, *, dt: float = DEFAULT_DT) -> SweepSpec:
    """Load a sweep file from a path, or a packaged one by bare name ("default")."""
    p = schema.resolve(path, "sweeps", "sweep")
    text = p.read_text(encoding="utf-8")
    return parse_sweep(schema.read_toml(p, str(p)), str(p), text, dt=dt)


__all__ = ["Axis", "ConfigError", "SweepSpec", "load_sweep", "parse_sweep"]
