"""Tune config: the file layout's schema, validation and loading (`TuneConfig`, `ParamSpec`).

Pure host-side parsing (no JAX tracing): TOML/dict -> validated, frozen `TuneConfig`; every
error is a one-line `ConfigError` naming the key. The layout is documented in `hoap2_mjx.tune`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hoap2_mjx import config as C
from hoap2_mjx import metrics as Mt
from hoap2_mjx import rollout as R
from hoap2_mjx.config import ConfigError
from hoap2_mjx.controller.schedule import GainSchedule

# Default bounds of the tunable schedule fields (a config may give its own, inside the
# physical constraints of config.CONSTRAINTS).
DEFAULT_BOUNDS: dict[str, tuple[float, float]] = {
    "D_omega": (0.0, 300.0),            # 1/s
    "damper_delay": (0.0, 0.05),        # s
    "damper_duration": (0.005, 0.2),    # s
    "K_X_impact": (0.5, 100.0),         # 1/s
    "K_oB_impact": (1.0, 300.0),        # 1/s²
    "K_wB_impact": (1.0, 300.0),        # 1/s
    "recovery_duration": (0.1, 1.0),    # s
    "impact_duration": (0.0, 0.1),      # s
    "D_theta": (0.0, 300.0),            # 1/s
}
NOT_TUNABLE = ("tau",)  # the gate temperature is set by the tune config, not learnt
MIN_TAU_STEPS = 3  # tuning uses tau >= 3 dt (DESIGN §6.12)
TRANSFORMS = ("none", "log1p")  # φ of each case's weighted cost ([objective] transform)


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """Which schedule fields are tuned, with their bounds: ((name, lo, hi), ...), in order."""

    entries: tuple[tuple[str, float, float], ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _, _ in self.entries)

    @property
    def bounds(self) -> dict[str, tuple[float, float]]:
        return {n: (lo, hi) for n, lo, hi in self.entries}

    @classmethod
    def default(cls) -> "ParamSpec":
        return cls(tuple((n, lo, hi) for n, (lo, hi) in DEFAULT_BOUNDS.items() if n != "impact_duration"
                         and n != "D_theta"))


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """A validated tune config (see the `hoap2_mjx.tune` docstring for the file layout)."""

    name: str
    description: str
    base: str                       # as written (resolved path in base_path)
    base_path: str
    base_override: Mapping
    run: C.RunConfig                # the base run config with base_override applied
    tau: float                      # gate temperature of the first training step [s]
    tau_final: float                # ... of the last step: geometric annealing (= tau: constant)
    duration: float                 # training horizon [s]
    obstacle_height: tuple[float, float]
    obstacle_offset: tuple[float, float]
    descent: tuple[float, float]
    friction: tuple[float, float]
    n_train: int
    seed_train: int
    batch: int                      # minibatch per step (= n_train: full batch)
    n_heldout: int
    seed_heldout: int
    heldout_duration: float
    heldout_chunk: int
    weights: Mapping[str, float]    # every metrics.SMOOTH_TERMS key
    transform: str                  # φ of each case's weighted cost: "none" | "log1p"
    mask_nonfinite: bool            # leave non-finite cases out of the mean and its gradient
    case_clip_norm: float           # > 0: per-case gradient-norm clip before the mean (0 = off)
    params: ParamSpec
    lr: float
    clip_norm: float
    steps: int
    select: str
    checkpoint_every: int
    popsize: int
    sigma0: float
    seed_baseline: int
    grad_rollout_factor: float
    eval_points: int
    source: str = "<dict>"
    raw: Mapping = dataclasses.field(default_factory=dict, compare=False, repr=False)

    def horizon(self, dt: float = C.DEFAULT_DT) -> int:
        return max(round(self.duration / dt), 1)

    def heldout_horizon(self, dt: float = C.DEFAULT_DT) -> int:
        return max(round(self.heldout_duration / dt), 1)

    def train_spec(self, dt: float = C.DEFAULT_DT) -> R.RolloutSpec:
        """Reverse mode over the training horizon: remat on, no recorded signals."""
        return R.RolloutSpec(horizon=self.horizon(dt), record_every=0, remat=True, opts=self.run.options)

    def forward_spec(self, dt: float = C.DEFAULT_DT) -> R.RolloutSpec:
        """The same horizon, forward only (baselines, the rollout-cost factor)."""
        return R.RolloutSpec(horizon=self.horizon(dt), record_every=0, remat=False, opts=self.run.options)

    def heldout_spec(self, dt: float = C.DEFAULT_DT) -> R.RolloutSpec:
        return R.RolloutSpec(horizon=self.heldout_horizon(dt), record_every=0, remat=False,
                             opts=self.run.options)

    def tau_at(self, step: int) -> float:
        """Gate temperature of training step k: τ_k = τ (τ_final / τ)^(k / (steps − 1)), geometric
        from `tau` to `tau_final` (constant when they are equal). τ is data in the compiled
        objective, so annealing never recompiles."""
        if self.tau_final == self.tau or self.steps < 2:
            return self.tau
        k = min(max(step, 0), self.steps - 1)
        return float(self.tau * (self.tau_final / self.tau) ** (k / (self.steps - 1)))

    def digest(self) -> str:
        """Hash of what a checkpoint depends on (not steps/checkpoint/heldout/baseline/names)."""
        keep = {k: v for k, v in self.raw.items()
                if k not in ("name", "description", "heldout", "baseline", "checkpoint")}
        opt = dict(keep.get("optimizer", {}))
        opt.pop("steps", None)
        opt.pop("select", None)
        keep["optimizer"] = opt
        keep["_base"] = self.run.to_dict()
        keep.pop("base", None)
        keep.pop("base_override", None)
        return hashlib.sha256(json.dumps(keep, sort_keys=True, default=str).encode()).hexdigest()[:16]


_SCEN_KEYS = ("obstacle_height", "obstacle_offset", "descent", "friction")
_SECTIONS: dict[str, dict[str, tuple[type, Any]]] = {
    "": {"name": (str, None), "description": (str, ""), "base": (str, "paper_obstacle"),
         "tau": (float, 0.005), "tau_final": (float, None), "duration": (float, None), "base_override": (dict, None),
         "scenarios": (dict, None), "train": (dict, None), "heldout": (dict, None),
         "objective": (dict, None),
         "weights": (dict, None), "params": (dict, None), "optimizer": (dict, None),
         "checkpoint": (dict, None), "baseline": (dict, None)},
    "scenarios": {"obstacle_height": (list, [0.005, 0.04]), "obstacle_offset": (list, [-0.01, -0.01]),
                  "descent": (list, [0.07, 0.12]), "friction": (list, [1.0, 1.0])},
    "train": {"n": (int, 8), "seed": (int, 0), "batch": (int, 0)},
    "heldout": {"n": (int, 16), "seed": (int, 1), "duration": (float, None), "chunk": (int, 1024)},
    "weights": {k: (float, 0.0) for k in Mt.SMOOTH_TERMS},
    "objective": {"transform": (str, "none"), "mask_nonfinite": (bool, True),
                  "case_clip_norm": (float, 0.0)},
    "optimizer": {"lr": (float, 0.1), "clip_norm": (float, 1.0), "steps": (int, 20),
                  "select": (str, "best")},
    "checkpoint": {"every": (int, 5)},
    "baseline": {"popsize": (int, 8), "sigma0": (float, 1.0), "seed": (int, 2),
                 "grad_rollout_factor": (float, 3.0), "eval_points": (int, 4)},
}
DEFAULT_WEIGHTS = {"tilt": 1.0, "height": 1.0, "lC_post": 1.0, "dcm_err": 10.0, "cop": 10.0,
                   "torque": 1e-5, "arm": 0.01}


def _fail(source: str, msg: str):
    raise ConfigError(f"{source}: {msg}".replace("\n", " "))


def _typed(source: str, key: str, v: Any, tp: type) -> Any:
    """TOML values are typed: an int is accepted for a float, a bool is never a number."""
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            _fail(source, f"'{key}': expected a number, got {C._got(v)}")
        if not math.isfinite(v):
            _fail(source, f"'{key}': expected a finite number, got {C._got(v)}")
        return float(v)
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            _fail(source, f"'{key}': expected an integer, got {C._got(v)}")
        return v
    if tp is bool and not isinstance(v, bool):
        _fail(source, f"'{key}': expected true or false, got {C._got(v)}")
    if tp is str and not isinstance(v, str):
        _fail(source, f"'{key}': expected a string, got {C._got(v)}")
    if tp is dict and not isinstance(v, Mapping):
        _fail(source, f"'{key}': expected a table, got {C._got(v)}")
    if tp is list and not isinstance(v, list):
        _fail(source, f"'{key}': expected a list [lo, hi], got {C._got(v)}")
    return v


def _section(source: str, data: Mapping, sec: str) -> dict:
    schema = _SECTIONS[sec]
    for k in data:
        if k not in schema:
            full = f"{sec}.{k}" if sec else k
            _fail(source, f"unknown key '{full}' (allowed: {', '.join(sorted(schema))})")
    out = {}
    for k, (tp, default) in schema.items():
        full = f"{sec}.{k}" if sec else k
        out[k] = _typed(source, full, data[k], tp) if k in data else default
    return out


def _range(source: str, key: str, v: Any) -> tuple[float, float]:
    if not isinstance(v, list) or len(v) != 2:
        _fail(source, f"'{key}': expected a list [lo, hi] of 2 finite numbers, got {C._got(v)}")
    lo, hi = (_typed(source, key, x, float) for x in v)
    if lo > hi:
        _fail(source, f"'{key}': lo = {lo:g} must be <= hi = {hi:g}")
    return lo, hi


def _merge(a: Mapping, b: Mapping) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def _resolve_base(base: str, rel_to: Path | None) -> Path:
    if rel_to is not None and not Path(base).is_absolute():
        cand = rel_to / base
        if cand.is_file():
            return cand
        if Path(base).suffix == "" and (rel_to / f"{base}.toml").is_file():
            return rel_to / f"{base}.toml"
    return C._resolve(base)


# (section, key, op, bound, note): scalar ranges of the optimizer / checkpoint / baseline tables
_RANGE_CHECKS = (
    ("optimizer", "lr", ">", 0, ""),
    ("optimizer", "clip_norm", ">", 0, ""),
    ("optimizer", "steps", ">=", 0, ""),
    ("checkpoint", "every", ">=", 0, " (0 = only at the end)"),
    ("baseline", "popsize", ">=", 2, ""),
    ("baseline", "sigma0", ">", 0, ""),
    ("baseline", "grad_rollout_factor", ">", 0, ""),
    ("baseline", "eval_points", ">=", 1, ""),
)


def parse_tune_config(data: Mapping, source: str = "<dict>", *, rel_to: Path | None = None,
                      default_name: str = "tune", dt: float = C.DEFAULT_DT) -> TuneConfig:
    """Validate a tune-config dict (file layout) into a `TuneConfig` (raises `ConfigError`)."""
    if not isinstance(data, Mapping):
        _fail(source, f"expected a table at the top level, got {C._got(data)}")
    top = _section(source, data, "")
    sec = {s: _section(source, top[s] or {}, s) for s in _SECTIONS if s}

    # base run config (+ overrides), validated by the run-config parser
    try:
        base_path = _resolve_base(top["base"], rel_to)
    except ConfigError as e:
        _fail(source, f"'base': {e}")
    try:
        base_data = tomllib.loads(base_path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        _fail(source, f"'base': invalid TOML in {base_path}: {e}")
    override = top["base_override"] or {}
    try:
        run = C.parse_config(_merge(base_data, override), f"{source} (base {top['base']} + base_override)",
                             dt=dt, default_name=base_path.stem)
    except ConfigError as e:
        raise ConfigError(str(e)) from None

    tau = top["tau"]
    if tau < MIN_TAU_STEPS * dt - 1e-12:
        _fail(source, f"'tau' must be >= {MIN_TAU_STEPS} dt = {MIN_TAU_STEPS * dt:g} s "
                      f"(smooth phase boundaries for the gradient, DESIGN §6.12), got {tau:g}")
    tau_final = top["tau_final"] if top["tau_final"] is not None else tau
    if tau_final < MIN_TAU_STEPS * dt - 1e-12:
        _fail(source, f"'tau_final' must be >= {MIN_TAU_STEPS} dt = {MIN_TAU_STEPS * dt:g} s "
                      f"(smooth phase boundaries for the gradient, DESIGN §6.12), got {tau_final:g}")
    duration = top["duration"] if top["duration"] is not None else run.duration
    if duration <= 0:
        _fail(source, f"'duration' must be > 0 s, got {duration:g}")

    rng = {k: _range(source, f"scenarios.{k}", sec["scenarios"][k]) for k in _SCEN_KEYS}
    if rng["obstacle_height"][0] < 0:
        _fail(source, "'scenarios.obstacle_height' must be >= 0 (0 = flat ground)")
    if rng["friction"][0] <= 0:
        _fail(source, "'scenarios.friction' must be > 0")
    T = run.params.step.duration
    if rng["descent"][0] <= 0 or rng["descent"][1] > T:
        _fail(source, f"'scenarios.descent' must lie in (0, controller.step.duration = {T:g}] s")

    tr, ho, opt, ck, bl = sec["train"], sec["heldout"], sec["optimizer"], sec["checkpoint"], sec["baseline"]
    if tr["n"] < 1:
        _fail(source, f"'train.n' must be >= 1, got {tr['n']}")
    batch = tr["batch"] or tr["n"]
    if not 1 <= batch <= tr["n"]:
        _fail(source, f"'train.batch' must be in [1, train.n = {tr['n']}] (0 = all), got {tr['batch']}")
    if ho["n"] < 0:
        _fail(source, f"'heldout.n' must be >= 0 (0 = skip), got {ho['n']}")
    if ho["seed"] == tr["seed"]:
        _fail(source, f"'heldout.seed' must differ from train.seed = {tr['seed']} (held-out scenarios "
                      "are drawn with a different seed)")
    ho_dur = ho["duration"] if ho["duration"] is not None else run.duration
    if ho_dur <= 0:
        _fail(source, f"'heldout.duration' must be > 0 s, got {ho_dur:g}")
    if ho["chunk"] < 1:
        _fail(source, f"'heldout.chunk' must be >= 1, got {ho['chunk']}")

    weights = {k: sec["weights"][k] for k in Mt.SMOOTH_TERMS}
    if top["weights"] is None:
        weights = dict(DEFAULT_WEIGHTS)
    for k, w in weights.items():
        if w < 0:
            _fail(source, f"'weights.{k}' must be >= 0, got {w:g}")
    if not any(w > 0 for w in weights.values()):
        _fail(source, "'weights': at least one weight must be > 0")
    ob = sec["objective"]
    if ob["case_clip_norm"] < 0:
        _fail(source, f"'objective.case_clip_norm' must be >= 0 (0 = off), got {ob['case_clip_norm']:g}")
    if ob["transform"] not in TRANSFORMS:
        _fail(source, f"'objective.transform' must be one of {', '.join(TRANSFORMS)}, "
                      f"got {C._got(ob['transform'])}")

    # tuned parameters
    fields = {f.name for f in dataclasses.fields(GainSchedule)} - set(NOT_TUNABLE)
    praw = top["params"]
    if praw is None:
        pspec = ParamSpec.default()
    else:
        if not praw:
            _fail(source, "'params': tune at least one schedule field")
        entries = []
        for name, v in praw.items():
            key = f"params.{name}"
            if name not in fields:
                _fail(source, f"unknown key '{key}' (allowed: {', '.join(sorted(fields))})")
            if v is True:
                if name not in DEFAULT_BOUNDS:
                    _fail(source, f"'{key}': no default bounds, give [lo, hi]")
                lo, hi = DEFAULT_BOUNDS[name]
            elif isinstance(v, list):
                lo, hi = _range(source, key, v)
            else:
                _fail(source, f"'{key}': expected [lo, hi] or true (default bounds), got {C._got(v)}")
            if not lo < hi:
                _fail(source, f"'{key}': lo = {lo:g} must be < hi = {hi:g}")
            entries.append((name, float(lo), float(hi)))
        pspec = ParamSpec(tuple(entries))
    # the bounds must keep every tuned schedule physically valid (config.CONSTRAINTS)
    for name, lo, hi in pspec.entries:
        for v in (lo, hi):
            probe = dataclasses.replace(run, params=dataclasses.replace(
                run.params, schedule=dataclasses.replace(run.params.schedule, **{name: v})))
            msgs = [m for m in C.check_constraints(probe, dt) if f"controller.schedule.{name}'" in m]
            if msgs:
                _fail(source, f"'params.{name}': bound {v:g} is invalid: {msgs[0]}")

    sections = {"optimizer": opt, "checkpoint": ck, "baseline": bl}
    for sec, key, op, bound, note in _RANGE_CHECKS:
        v = sections[sec][key]
        if not C._OPS[op](v, bound):
            _fail(source, f"'{sec}.{key}' must be {op} {bound:g}{note}, got {v:g}")
    if opt["select"] not in ("best", "last"):
        _fail(source, f"'optimizer.select' must be \"best\" or \"last\", got {C._got(opt['select'])}")
    if tau_final != tau and opt["select"] == "best":
        _fail(source, "'optimizer.select' must be \"last\" when 'tau_final' != 'tau' (losses at "
                      "different gate temperatures are not comparable)")

    return TuneConfig(
        name=top["name"] if top["name"] is not None else default_name, description=top["description"],
        base=top["base"], base_path=str(base_path), base_override=override, run=run, tau=tau,
        tau_final=float(tau_final),
        duration=float(duration), n_train=tr["n"], seed_train=tr["seed"], batch=batch,
        n_heldout=ho["n"], seed_heldout=ho["seed"], heldout_duration=float(ho_dur),
        heldout_chunk=ho["chunk"], weights=weights, transform=ob["transform"],
        mask_nonfinite=ob["mask_nonfinite"], case_clip_norm=ob["case_clip_norm"], params=pspec,
        lr=opt["lr"], clip_norm=opt["clip_norm"], steps=opt["steps"], select=opt["select"],
        checkpoint_every=ck["every"], popsize=bl["popsize"], sigma0=bl["sigma0"],
        seed_baseline=bl["seed"], grad_rollout_factor=bl["grad_rollout_factor"],
        eval_points=bl["eval_points"], source=source, raw=json.loads(json.dumps(dict(data))),
        **{k: rng[k] for k in _SCEN_KEYS})


def load_tune_config(path: str | Path, *, dt: float = C.DEFAULT_DT) -> TuneConfig:
    """Load a tune config from a path (or a bare name in ./configs/)."""
    p = Path(path)
    if not p.is_file() and p.suffix == "" and len(p.parts) == 1:
        for cand in (Path("configs") / f"{path}.toml", Path(__file__).parent.parent / "configs" / f"{path}.toml"):
            if cand.is_file():
                p = cand
                break
    if not p.is_file():
        raise ConfigError(f"{path}: no such tune config file")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}".replace("\n", " ")) from None
    return parse_tune_config(data, str(path), rel_to=p.parent, default_name=p.stem, dt=dt)


def _as_config(cfg: TuneConfig | str | Path) -> TuneConfig:
    return cfg if isinstance(cfg, TuneConfig) else load_tune_config(cfg)
