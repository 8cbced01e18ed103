"""Tune files: TOML validated into a `TuneConfig` through the one config mechanism (`schema`).

Pure host-side parsing (no JAX tracing). The file's tables are the section dataclasses below
(the pydantic models are generated from them); ranges and relationships are rows of
`constraints.CONSTRAINTS` ("tune"); the [scenarios] keys are case keys (`hoap2_mjx.sim.cases`:
any float leaf of the scenario or the controller parameters), checked against the run-config
constraints at both ends of their range. The layout is documented in `hoap2_mjx.jobs.tune`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
import typing
from typing import Any, Literal

from hoap2_mjx.sim import cases, replicas
from hoap2_mjx.config import constraints, schema
from hoap2_mjx.config import run as run_config
from hoap2_mjx.sim import metrics
from hoap2_mjx.config.run import DEFAULT_DT, ConfigError, RunConfig
from hoap2_mjx.controller.schedule import GainSchedule
from hoap2_mjx.config.schema import fail
from hoap2_mjx.config.sweep import parse_perturb
# the table of tunable schedule fields lives beside the schedule (re-exported: config.tune.X)
from hoap2_mjx.controller.tunable import (DEFAULT_BOUNDS, NOT_DEFAULT_TUNED, NOT_TUNABLE,  # noqa: F401
                                          PRE_TOUCHDOWN_FIELDS, ParamSpec)

MIN_TAU_STEPS = 3  # tuning uses tau >= 3 dt (DESIGN §6.12; constraints row "3*dt")
# The option names, written once as the types the tune file is parsed with (tuples derived).
Transform = Literal["none", "log1p"]  # φ of each case's weighted cost ([objective] transform)
Estimator = Literal["first_order", "zeroth_order", "blend"]  # [objective] estimator
Method = Literal["gradient", "blend", "cma", "random", "cma_gradient"]  # [race] methods
TRANSFORMS: tuple[str, ...] = typing.get_args(Transform)
ESTIMATORS: tuple[str, ...] = typing.get_args(Estimator)
METHODS: tuple[str, ...] = typing.get_args(Method)
DEFAULT_WEIGHTS = {"tilt": 1.0, "height": 1.0, "lC_post": 1.0, "dcm_err": 10.0, "cop": 10.0,
                   "torque": 1e-5, "arm": 0.01, "fall": 0.0,
                   "capture": 0.0, "lC_end": 0.0, "tilt_end": 0.0, "tilt_rate_end": 0.0}
# [scenarios] when the table is absent: case key -> [lo, hi] (lo = hi: fixed)
DEFAULT_SCENARIOS: dict[str, tuple[float, float]] = {
    "scenario.obstacle_height": (0.005, 0.04), "scenario.obstacle_offset": (-0.01, -0.01),
    "controller.step.descent": (0.07, 0.12), "scenario.friction": (1.0, 1.0)}


# --------------------------------------------------------------------------- the file's tables


@dataclasses.dataclass(frozen=True)
class TrainSection:
    n: int = 8            # training scenarios
    seed: int = 0
    batch: int = 0        # minibatch per step (0 = all n)


@dataclasses.dataclass(frozen=True)
class ValidationSection:
    n: int = 0                     # validation scenarios (0 = none); tau = 0, binary survival
    seed: int = 3                  # != train.seed, != heldout.seed
    every: int = 2                 # steps between validations (also at the start and the end)
    patience: int = 0              # stop after this many validations without a gain (0 = never)
    duration: float | None = None  # s (default: heldout.duration)


@dataclasses.dataclass(frozen=True)
class HeldoutSection:
    n: int = 16                    # held-out (test) scenarios (0 = skip)
    seed: int = 1                  # != train.seed
    duration: float | None = None  # s (default: the base config's)
    chunk: int = 1024              # rollouts per compiled call


WeightsSection = dataclasses.make_dataclass(  # one weight per cost term (absent = 0)
    "WeightsSection", [(k, float, 0.0) for k in metrics.LOSS_TERMS], frozen=True)


@dataclasses.dataclass(frozen=True)
class ObjectiveSection:
    transform: Transform = "none"  # φ of each case's weighted cost
    mask_nonfinite: bool = True     # leave non-finite cases out of the mean and its gradient
    case_clip_norm: float = 0.0     # > 0: per-case gradient-norm clip before the mean (0 = off)
    grad_from: float = 0.0          # s: forward without a tape up to here (<= earliest touchdown)
    window: float = 0.0             # s: truncated backprop, stop-gradient through the state every window (0 = off)
    cut_after_touchdown: float = 0.0  # s: the loss's horizon H = t_td + this, terminal terms at H (0 = the whole horizon)
    divergence_torque: float = 0.0  # N m: training rollouts freeze once a joint torque exceeds this (0 = fall.blowup_torque)
    estimator: Estimator = "first_order"
    sigma: float = 0.3              # Gaussian-smoothing scale in u (zeroth order)
    n_pairs: int = 2                # antithetic pairs per case (zeroth order)
    directions: Literal["gaussian", "orthogonal"] = "orthogonal"  # per case: iid or orthogonal blocks


@dataclasses.dataclass(frozen=True)
class OptimizerSection:
    lr: float = 0.1
    clip_norm: float = 1.0
    steps: int = 20
    select: Literal["best", "last", "validation"] = "best"


@dataclasses.dataclass(frozen=True)
class CheckpointSection:
    every: int = 5        # steps (0 = only at the end)


@dataclasses.dataclass(frozen=True)
class BaselineSection:
    popsize: int = 8
    sigma0: float = 1.0
    seed: int = 2
    grad_rollout_factor: float = 3.0
    eval_points: int = 4


@dataclasses.dataclass(frozen=True)
class RaceSection:
    """`tune race`: every method gets the same device seconds (compiled calls, compile excluded)."""

    methods: list[Method] = dataclasses.field(
        default_factory=lambda: list(METHODS))
    seeds: int = 3                  # runs per method (seeds 0 .. seeds-1 of the method's RNG)
    budget_s: float = 60.0          # device seconds per run (training calls only)
    eval_points: int = 2            # validations per run, at equal fractions of the budget
    cma_share: float = 0.5          # cma_gradient: fraction of the budget for CMA-ES


@dataclasses.dataclass(frozen=True)
class TuneFile:
    """The top level of a tune file ([scenarios], [params] and [base_override] are maps
    checked per entry: case keys, schedule fields, a run config)."""

    name: str | None = None
    description: str = ""
    base: str = "paper_obstacle"
    tau: float = 0.005                 # s, gate temperature of the training rollouts
    tau_final: float | None = None     # s, anneal geometrically to this (default: tau)
    duration: float | None = None      # s, training horizon (default: the base config's)
    base_override: dict[str, Any] = dataclasses.field(default_factory=dict)
    scenarios: dict[str, Any] | None = None
    train: TrainSection = dataclasses.field(default_factory=TrainSection)
    validation: ValidationSection = dataclasses.field(default_factory=ValidationSection)
    heldout: HeldoutSection = dataclasses.field(default_factory=HeldoutSection)
    weights: WeightsSection | None = None  # absent: DEFAULT_WEIGHTS  # type: ignore[valid-type]
    objective: ObjectiveSection = dataclasses.field(default_factory=ObjectiveSection)
    params: dict[str, Any] | None = None
    optimizer: OptimizerSection = dataclasses.field(default_factory=OptimizerSection)
    checkpoint: CheckpointSection = dataclasses.field(default_factory=CheckpointSection)
    baseline: BaselineSection = dataclasses.field(default_factory=BaselineSection)
    race: RaceSection = dataclasses.field(default_factory=RaceSection)
    perturb: dict[str, Any] | None = None  # replicas of the validation and test splits (sim/replicas.py)


FILE_SCHEMA = schema.Schema.of(TuneFile)
RANGE_SCHEMA = schema.Schema.of(dataclasses.make_dataclass(  # one [lo, hi] entry
    "Range", [("range", tuple, (0.0, 0.0))], frozen=True))


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A validated tune file: its sections, with the defaults resolved (see `TuneFile`)."""

    name: str
    description: str
    base: str                       # as written (resolved path in base_path)
    base_path: str
    run: RunConfig                  # the base run config with base_override applied
    tau: float                      # gate temperature of the first training step [s]
    tau_final: float                # ... of the last step: geometric annealing (= tau: constant)
    duration: float                 # training horizon [s]
    scenarios: Mapping[str, tuple[float, float]]  # case key -> [lo, hi], in file order
    train: TrainSection             # batch resolved (0 -> n)
    validation: ValidationSection   # duration resolved
    heldout: HeldoutSection         # duration resolved (the test split)
    weights: Mapping[str, float]    # every metrics.LOSS_TERMS key
    objective: ObjectiveSection
    params: ParamSpec
    optimizer: OptimizerSection
    checkpoint: CheckpointSection
    baseline: BaselineSection
    race: RaceSection
    perturb: replicas.Perturb = replicas.NONE  # validation / test: R perturbed rollouts per scenario
    source: str = "<dict>"
    raw: Mapping = dataclasses.field(default_factory=dict, compare=False, repr=False)

    def horizon(self, dt: float = DEFAULT_DT) -> int:
        return max(round(self.duration / dt), 1)

    def heldout_horizon(self, dt: float = DEFAULT_DT) -> int:
        return max(round(self.heldout.duration / dt), 1)

    def grad_from_steps(self, dt: float = DEFAULT_DT) -> int:
        return round(self.objective.grad_from / dt)

    def window_steps(self, dt: float = DEFAULT_DT) -> int:
        return round(self.objective.window / dt)

    def tau_at(self, step: int) -> float:
        """Gate temperature of training step k: τ_k = τ (τ_final / τ)^(k / (steps − 1)), geometric
        from `tau` to `tau_final` (constant when they are equal). τ is data in the compiled
        objective, so annealing never recompiles."""
        steps = self.optimizer.steps
        if self.tau_final == self.tau or steps < 2:
            return self.tau
        k = min(max(step, 0), steps - 1)
        return float(self.tau * (self.tau_final / self.tau) ** (k / (steps - 1)))

    def digest(self) -> str:
        """Hash of what a checkpoint depends on (not steps/checkpoint/heldout/baseline/names)."""
        keep = {k: v for k, v in self.raw.items()
                if k not in ("name", "description", "heldout", "baseline", "checkpoint", "race")}
        opt = dict(keep.get("optimizer", {}))
        opt.pop("steps", None)
        opt.pop("select", None)
        keep["optimizer"] = opt
        keep["_base"] = self.run.to_dict()
        keep.pop("base", None)
        keep.pop("base_override", None)
        return hashlib.sha256(json.dumps(keep, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _range(source: str, key: str, v: Any) -> tuple[float, float]:
    """A [lo, hi] entry (types through the schema; lo <= hi)."""
    if not isinstance(v, list) or len(v) != 2:
        fail(source, f"'{key}': expected a list [lo, hi] of 2 finite numbers, got {schema.got(v)}")
    lo, hi = RANGE_SCHEMA.validate({"range": v}, source, (key,)).range
    if lo > hi:
        fail(source, f"'{key}': lo = {lo:g} must be <= hi = {hi:g}")
    return float(lo), float(hi)


def _probe(run: RunConfig, dt: float):
    def probe(key, value):
        params, scen = cases.apply(run.params, run.scenario, {key: value})
        return run_config.check_constraints(dataclasses.replace(run, params=params, scenario=scen), dt)
    return probe


def _scenarios(source: str, table: Mapping | None, run: RunConfig, dt: float) -> dict:
    """[scenarios]: case key -> [lo, hi] (keys resolved by `cases`, ranges inside the run constraints)."""
    if table is None:
        return dict(DEFAULT_SCENARIOS)
    if not table:
        fail(source, "'scenarios': give at least one case key = [lo, hi]")
    out = {}
    for key, v in table.items():
        try:
            full = cases.resolve(key)
        except cases.CaseKeyError as e:
            fail(source, f"scenarios: {e}")
        if full in out:
            fail(source, f"'scenarios.{key}': {full} is given twice")
        out[full] = _range(source, f"scenarios.{key}", v)
        msgs = cases.check_values(_probe(run, dt), full, out[full])
        if msgs:
            fail(source, [f"'scenarios.{key}': {m}" for m in msgs])
    return out


def _params(source: str, table: Mapping | None, run: RunConfig, dt: float) -> ParamSpec:
    """[params]: tuned schedule field -> [lo, hi] or true (DEFAULT_BOUNDS)."""
    if table is None:
        return ParamSpec.default()
    if not table:
        fail(source, "'params': tune at least one schedule field")
    fields = {f.name for f in dataclasses.fields(GainSchedule)} - set(NOT_TUNABLE)
    entries = []
    for name, v in table.items():
        key = f"params.{name}"
        if name not in fields:
            fail(source, f"unknown key '{key}' (allowed: {', '.join(sorted(fields))})")
        if v is True:
            if name not in DEFAULT_BOUNDS:
                fail(source, f"'{key}': no default bounds, give [lo, hi]")
            lo, hi = DEFAULT_BOUNDS[name]
        elif isinstance(v, list):
            lo, hi = _range(source, key, v)
        else:
            fail(source, f"'{key}': expected [lo, hi] or true (default bounds), got {schema.got(v)}")
        if not lo < hi:
            fail(source, f"'{key}': lo = {lo:g} must be < hi = {hi:g}")
        # the bounds must keep every tuned schedule physically valid (config.CONSTRAINTS)
        msgs = cases.check_values(_probe(run, dt), f"controller.schedule.{name}", (lo, hi))
        if msgs:
            fail(source, f"'{key}': bound {msgs[0].removeprefix('value ')}")
        entries.append((name, float(lo), float(hi)))
    return ParamSpec(tuple(entries))


def parse_tune_config(data: Mapping, source: str = "<dict>", *, rel_to: Path | None = None,
                      default_name: str = "tune", dt: float = DEFAULT_DT) -> TuneConfig:
    """Validate a tune-config dict (file layout) into a `TuneConfig` (raises `ConfigError`)."""
    top = schema.build(TuneFile, FILE_SCHEMA.validate(data, source).model_dump())

    # base run config (+ overrides), validated by the run-config parser
    try:
        base_path = run_config.resolve(top.base, rel_to)
    except ConfigError as e:
        fail(source, f"'base': {e}")
    base_data = schema.read_toml(base_path, f"{source} ('base' {base_path})")
    run = schema.within(source, f"base {top.base} + base_override", lambda src: run_config.parse_config(
        schema.merge(base_data, top.base_override), src, dt=dt, default_name=base_path.stem))

    weights = dict(DEFAULT_WEIGHTS) if top.weights is None else schema.plain(top.weights)
    resolved = dataclasses.replace(
        top, tau_final=top.tau if top.tau_final is None else top.tau_final,
        duration=run.duration if top.duration is None else top.duration,
        train=dataclasses.replace(top.train, batch=top.train.batch or top.train.n),
        heldout=dataclasses.replace(top.heldout, duration=run.duration if top.heldout.duration is None
                                    else top.heldout.duration))
    resolved = dataclasses.replace(resolved, validation=dataclasses.replace(
        top.validation, duration=resolved.heldout.duration if top.validation.duration is None
        else top.validation.duration))
    flat = schema.flatten(resolved)
    flat["train.batch"] = top.train.batch  # as written (0 = all): checked in [0, train.n]
    flat.update({f"weights.{k}": w for k, w in weights.items()})
    flat["sum of weights"] = sum(weights.values())
    flat["race.methods (count)"] = len(top.race.methods)
    msgs = schema.check_rules(constraints.rows("tune"), flat, constraints.DERIVED, dt)
    if msgs:
        fail(source, msgs)

    scenarios = _scenarios(source, top.scenarios, run, dt)
    pspec = _params(source, top.params, run, dt)
    tuned_and_sampled = [n for n in pspec.names if f"controller.schedule.{n}" in scenarios]
    if tuned_and_sampled:
        fail(source, f"'scenarios.{tuned_and_sampled[0]}': a tuned field cannot also be a sampled case key")
    early = [n for n in pspec.names if n in PRE_TOUCHDOWN_FIELDS]
    if top.objective.grad_from > 0 and early:
        fail(source, f"'objective.grad_from' must be 0 when tuning {early[0]}: it acts before touchdown")
    if top.objective.grad_from > 0:
        t_td = earliest_touchdown(run, scenarios)
        if top.objective.grad_from > t_td + 1e-9:
            fail(source, f"'objective.grad_from' = {top.objective.grad_from:g} s must be <= {t_td:g} s, the "
                         "earliest possible touchdown (controller.step.t_start + controller.touchdown.arm_time "
                         "at the lowest sampled t_start): the tuned fields act only after it")
    return TuneConfig(
        name=top.name if top.name is not None else default_name, description=top.description,
        base=top.base, base_path=str(base_path), run=run, tau=resolved.tau,
        tau_final=float(resolved.tau_final), duration=float(resolved.duration), scenarios=scenarios,
        train=resolved.train, heldout=resolved.heldout, weights=weights, objective=top.objective,
        params=pspec, optimizer=top.optimizer, checkpoint=top.checkpoint, baseline=top.baseline,
        race=top.race, validation=resolved.validation,
        perturb=replicas.NONE if top.perturb is None else parse_perturb(top.perturb, source),
        source=source, raw=json.loads(json.dumps(dict(data))))


def earliest_touchdown(run: RunConfig, scenarios: Mapping[str, tuple[float, float]]) -> float:
    """Earliest time the detector can latch a touchdown [s]: it arms only after the swing sole has
    been unloaded for arm_time after lift-off at t_start (rollout._update_detector), so no
    touchdown-gated field (every tunable schedule field but t_compliant and the pre/final gains,
    which are not tunable here) acts before t_start + arm_time, at the lowest sampled values."""
    lo = lambda key, base: scenarios.get(key, (base, base))[0]
    return (lo("controller.step.t_start", run.params.step.t_start)
            + lo("controller.touchdown.arm_time", run.params.touchdown.arm_time))


def load_tune_config(path: str | Path, *, dt: float = DEFAULT_DT) -> TuneConfig:
    """Load a tune config from a path, or a packaged one by bare name ("tune_default")."""
    p = schema.resolve(path, "configs", "tune config")
    return parse_tune_config(schema.read_toml(p, str(path)), str(path), rel_to=p.parent,
                             default_name=p.stem, dt=dt)


def as_config(cfg: TuneConfig | str | Path) -> TuneConfig:
    """A TuneConfig as is, or loaded from a path / packaged name."""
    return cfg if isinstance(cfg, TuneConfig) else load_tune_config(cfg)
