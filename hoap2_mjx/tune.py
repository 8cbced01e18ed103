"""Gain-schedule tuning by gradient descent through the simulation, with gradient-free baselines.

DESIGN §3 ("differentiable schedule") and §6.12. The tuned quantities are fields of
`GainSchedule` (D_ω, damper delay/duration, post-impact gains, recovery length, ...), each a
sigmoid of an unconstrained float (``lo + (hi − lo)·σ(u)``), so Adam steps in u can never leave
the bounds. The objective is the smooth surrogate of the rollout (``metrics.smooth_terms``, time
integrals, weighted), averaged over a batch of training scenarios drawn from a distribution of
obstacle heights/offsets, swing descent times (hence impact speeds) and friction; the phase
boundaries are smoothed with the gate temperature ``tau`` (≥ 3 dt). The binary survival is never
differentiated: it is reported on the training batch and, at the end, on held-out scenarios
(another seed) at ``tau = 0`` with the binary fall criterion, before (base schedule) and after.

Layout of a tune config (TOML; unknown keys are errors, messages are one line naming the key):

    name = "tune_default"
    description = "..."
    base = "paper_obstacle"       # run config (packaged name or path, relative to this file)
    tau = 0.005                   # gate temperature of the training rollouts [s] (>= 3 dt)
    duration = 1.0                # training horizon [s] (default: the base config's duration)
    [base_override]               # optional tables merged into the base run config
    [scenarios]                   # the distribution, [lo, hi] uniform (lo = hi: fixed)
    obstacle_height = [0.005, 0.04]   # m
    obstacle_offset = [-0.02, -0.005] # m
    descent = [0.07, 0.12]            # s (controller.step.descent, sets the impact speed)
    friction = [0.8, 1.2]
    [train]      n, seed, batch (minibatch per step; 0 = all n)
    [heldout]    n (0 = skip), seed (!= train.seed), duration [s] (default base), chunk
    [weights]    tilt, height, lC_post, dcm_err, cop, torque, arm   (absent = 0)
    [objective]  transform ("none" | "log1p" of each case's cost), mask_nonfinite (true),
                 case_clip_norm (0 = off: per-case gradient clip before the mean)
    [params]     name = [lo, hi]  or  name = true (DEFAULT_BOUNDS)
    [optimizer]  lr, clip_norm, steps, select ("best" training loss or "last" iterate)
    [checkpoint] every (steps; 0 = only at the end)
    [baseline]   popsize, sigma0, seed, grad_rollout_factor, eval_points

Purity: `objective`, `apply`, `init_params`, the scenario sampling and the compiled functions are
pure (jit/vmap/grad-safe). `train`, `compare`, `bench_grad_step` and `gradient_check` are
host-side loops (impure: files, timers, progress bars, NumPy RNG state), labelled as such.

Gradient quality (measured, float32, CPU; tests/test_tune.py): through contact the loss is
piecewise smooth with small jumps (MJX's Newton solve with 1 iteration ends in an early-exit line
search), amplified by the closed loop after impact. In the damper's stable range (D_ω ≤ 30) and
over ~40 ms after impact, central differences (h = 0.03 in u) agree with jax.grad to 0.4–26 %
(random directions) and 4–77 % (coordinates). At the paper's D_ω = 100 the replica's post-impact
loop is chaotic: the loss changes by ~0.5 % between two XLA compilations of the same rollout,
FD at h = 1e-3…1e-1 disagree with each other in sign, per-case gradient norms reach 1e2–1e9.
Hence the defaults: log1p of each case's cost, per-case masking of non-finite gradients, global
norm clipping before Adam (optionally a per-case clip), and the "best" iterate.

Rollout accounting for the budget comparison (gradient vs CMA-ES vs random search): one
*rollout* = one forward simulation of one scenario over the training horizon. A gradient step
over a batch of B scenarios costs ``B × grad_rollout_factor`` rollouts, the factor being the
measured wall-time ratio of one value-and-grad call (forward + remat recompute + backward) to one
forward call on the same batch and device (`bench_grad_step` measures it: 2.6 on 2 CPU cores,
B = 8, 1000 steps; the config carries the value used, default 3). A CMA-ES / random-search
candidate evaluated on the n training scenarios costs n rollouts.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import re
import time
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from hoap2_mjx import config as C
from hoap2_mjx import metrics as Mt
from hoap2_mjx import rollout as R
from hoap2_mjx import scenario as S
from hoap2_mjx.config import ConfigError
from hoap2_mjx.controller.params import ControllerParams
from hoap2_mjx.controller.schedule import GainSchedule

Array = jax.Array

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
# A starting value on (or outside) a bound would sit where σ' = 0: it is moved inside by this
# fraction of the range (the paper's damper_delay = 0 starts at 0.1 % of [0, 0.05] = 50 µs < dt).
INIT_MARGIN = 1e-3
NOT_TUNABLE = ("tau",)  # the gate temperature is set by the tune config, not learnt
MIN_TAU_STEPS = 3  # tuning uses tau >= 3 dt (DESIGN §6.12)

CHECKPOINT = "checkpoint.npz"
TUNED = "tuned_schedule.toml"


# =========================================================================== config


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
    """A validated tune config (see the module docstring for the file layout)."""

    name: str
    description: str
    base: str                       # as written (resolved path in base_path)
    base_path: str
    base_override: Mapping
    run: C.RunConfig                # the base run config with base_override applied
    tau: float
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
         "tau": (float, 0.005), "duration": (float, None), "base_override": (dict, None),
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

    if opt["lr"] <= 0:
        _fail(source, f"'optimizer.lr' must be > 0, got {opt['lr']:g}")
    if opt["clip_norm"] <= 0:
        _fail(source, f"'optimizer.clip_norm' must be > 0, got {opt['clip_norm']:g}")
    if opt["steps"] < 0:
        _fail(source, f"'optimizer.steps' must be >= 0, got {opt['steps']}")
    if opt["select"] not in ("best", "last"):
        _fail(source, f"'optimizer.select' must be \"best\" or \"last\", got {C._got(opt['select'])}")
    if ck["every"] < 0:
        _fail(source, f"'checkpoint.every' must be >= 0 (0 = only at the end), got {ck['every']}")
    if bl["popsize"] < 2:
        _fail(source, f"'baseline.popsize' must be >= 2, got {bl['popsize']}")
    if bl["sigma0"] <= 0:
        _fail(source, f"'baseline.sigma0' must be > 0, got {bl['sigma0']:g}")
    if bl["grad_rollout_factor"] <= 0:
        _fail(source, f"'baseline.grad_rollout_factor' must be > 0, got {bl['grad_rollout_factor']:g}")
    if bl["eval_points"] < 1:
        _fail(source, f"'baseline.eval_points' must be >= 1, got {bl['eval_points']}")

    return TuneConfig(
        name=top["name"] if top["name"] is not None else default_name, description=top["description"],
        base=top["base"], base_path=str(base_path), base_override=override, run=run, tau=tau,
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
        for cand in (Path("configs") / f"{path}.toml", Path(__file__).parent / "configs" / f"{path}.toml"):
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


# =========================================================================== parameters (pure)


def _bounds(spec: ParamSpec | Mapping | None) -> Mapping:
    if spec is None:
        return DEFAULT_BOUNDS
    return spec.bounds if isinstance(spec, ParamSpec) else spec


def init_params(schedule: GainSchedule, spec: ParamSpec | None = None,
                margin: float = INIT_MARGIN) -> dict[str, Array]:
    """Unconstrained u (dict name -> f32 scalar) with apply(u, schedule) ≈ schedule.

    A value on or outside its bounds is first moved `margin`·(hi − lo) inside them.
    """
    out = {}
    for name, (lo, hi) in (_bounds(spec) if spec is not None else ParamSpec.default().bounds).items():
        frac = (float(getattr(schedule, name)) - lo) / (hi - lo)
        frac = min(max(frac, margin), 1.0 - margin)
        out[name] = jnp.asarray(math.log(frac / (1.0 - frac)), jnp.float32)
    return out


def bounded(u: Mapping[str, Array], spec: ParamSpec | Mapping | None = None) -> dict[str, Array]:
    """name -> lo + (hi − lo)·σ(u) (pure)."""
    b = _bounds(spec)
    return {n: b[n][0] + (b[n][1] - b[n][0]) * jax.nn.sigmoid(v) for n, v in u.items()}


def apply(u: Mapping[str, Array], schedule: GainSchedule,
          spec: ParamSpec | Mapping | None = None) -> GainSchedule:
    """The schedule with every field named in u replaced by its bounded value (pure).

    Bounds come from `spec` (a ParamSpec or name -> (lo, hi)), DEFAULT_BOUNDS if None.
    """
    return dataclasses.replace(schedule, **bounded(u, spec))


def to_vector(u: Mapping[str, Array], spec: ParamSpec) -> np.ndarray:
    return np.asarray([float(u[n]) for n in spec.names], np.float64)


def from_vector(x, spec: ParamSpec) -> dict[str, Array]:
    return {n: jnp.asarray(x[i], jnp.float32) for i, n in enumerate(spec.names)}


# =========================================================================== scenarios (pure)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Batch:
    """A batch of training/held-out cases: a Scenario of (N,) arrays and the swing descent (N,)."""

    scenario: S.Scenario
    descent: Array

    def __len__(self) -> int:
        return int(np.shape(self.descent)[0])

    def take(self, ids) -> "Batch":
        return jax.tree.map(lambda x: x[np.asarray(ids)], self)


def sample_scenarios(cfg: TuneConfig, n: int, seed: int) -> Batch:
    """n cases drawn uniformly from the config's ranges (other fields: the base scenario)."""
    rng = np.random.default_rng(seed)
    draw = {k: rng.uniform(*getattr(cfg, k), size=n) for k in _SCEN_KEYS}
    base = cfg.run.scenario
    fields = {f.name: np.full(n, getattr(base, f.name)) for f in dataclasses.fields(S.Scenario)}
    fields.update({k: draw[k] for k in ("obstacle_height", "obstacle_offset", "friction")})
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    return Batch(scenario=S.Scenario(**{k: f32(v) for k, v in fields.items()}), descent=f32(draw["descent"]))


def training_set(cfg: TuneConfig) -> Batch:
    return sample_scenarios(cfg, cfg.n_train, cfg.seed_train)


def heldout_set(cfg: TuneConfig) -> Batch:
    return sample_scenarios(cfg, cfg.n_heldout, cfg.seed_heldout)


def batch_to_dict(b: Batch) -> dict:
    return {"obstacle_height": np.asarray(b.scenario.obstacle_height).tolist(),
            "obstacle_offset": np.asarray(b.scenario.obstacle_offset).tolist(),
            "friction": np.asarray(b.scenario.friction).tolist(),
            "descent": np.asarray(b.descent).tolist()}


# =========================================================================== objective (pure)


@dataclasses.dataclass(frozen=True)
class Context:
    """Everything the objective needs besides u and the batch. A pytree: base params, fall
    criteria, weights and bounds are traced data (changing them does not recompile); the
    rollout spec, the transform and the masking switch are static."""

    base: ControllerParams          # schedule.tau = the training tau
    fall: Mt.FallCriteria
    weights: dict                   # term -> f32 weight (every SMOOTH_TERMS key)
    bounds: dict                    # name -> (lo, hi) f32
    spec: R.RolloutSpec
    transform: str = "none"         # φ of each case's cost: "none" | "log1p"
    mask_nonfinite: bool = True
    case_clip_norm: float = 0.0     # > 0: clip each case's gradient norm before the mean


jax.tree_util.register_dataclass(Context, data_fields=["base", "fall", "weights", "bounds"],
                                 meta_fields=["spec", "transform", "mask_nonfinite", "case_clip_norm"])


def _f32_tree(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), tree)


def make_context(cfg: TuneConfig, spec: R.RolloutSpec | None = None, tau: float | None = None) -> Context:
    base = cfg.run.params
    sched = dataclasses.replace(base.schedule, tau=cfg.tau if tau is None else tau)
    return Context(base=_f32_tree(dataclasses.replace(base, schedule=sched)), fall=_f32_tree(cfg.run.fall),
                   weights={k: jnp.float32(cfg.weights[k]) for k in Mt.SMOOTH_TERMS},
                   bounds={n: (jnp.float32(lo), jnp.float32(hi)) for n, lo, hi in cfg.params.entries},
                   spec=spec if spec is not None else cfg.train_spec(), transform=cfg.transform,
                   mask_nonfinite=cfg.mask_nonfinite, case_clip_norm=cfg.case_clip_norm)


def _engine():
    """The process-wide `Engine` (model, index, mjx.Model, tables). Safe to call first inside a
    trace: the model is built eagerly (no tracer is cached)."""
    from hoap2_mjx.engine import Engine

    with jax.ensure_compile_time_eval():
        return Engine.get()


def scenario_metrics(schedule: GainSchedule, descent: Array, scenario: S.Scenario, ctx: Context) -> dict:
    """One rollout's metrics with the schedule and this case's swing descent (pure)."""
    eng = _engine()
    p = dataclasses.replace(ctx.base, schedule=schedule,
                            step=dataclasses.replace(ctx.base.step, descent=descent))
    return R.rollout(eng.mx, eng.idx, eng.tables, p, scenario, ctx.fall, ctx.spec)[0]


def weighted_cost(m: Mapping, weights: Mapping) -> Array:
    """Σ_k w_k cost_k per rollout (pure)."""
    return sum(weights[k] * m[f"cost_{k}"] for k in Mt.SMOOTH_TERMS)


TRANSFORMS = ("none", "log1p")


def scenario_loss(u: Mapping[str, Array], descent: Array, scenario: S.Scenario, ctx: Context):
    """ℓ_i = φ(Σ_k w_k cost_k,i) of one case, φ = identity ("none") or log1p -> (ℓ_i, metrics)."""
    m = scenario_metrics(apply(u, ctx.base.schedule, ctx.bounds), descent, scenario, ctx)
    c = weighted_cost(m, ctx.weights)
    return (jnp.log1p(c) if ctx.transform == "log1p" else c), m


def _masked_mean(x: Array, ok: Array) -> Array:
    """Mean of x over ok (NaN when nothing is ok, so the host skips the step)."""
    n = jnp.sum(ok)
    return jnp.where(n > 0, jnp.sum(jnp.where(ok, x, 0.0)) / jnp.maximum(n, 1), jnp.nan)


def _aux(per: Array, m: Mapping, ok: Array) -> dict:
    return {"survival": jnp.mean(jax.lax.stop_gradient(m["survived"]).astype(jnp.float32)),
            "terms": {k: _masked_mean(m[f"cost_{k}"], ok) for k in Mt.SMOOTH_TERMS},
            "per_scenario": per,
            "masked": jnp.sum(~ok).astype(jnp.int32),
            "diverged": jnp.sum(m["diverged"].astype(jnp.int32))}


def objective(u: Mapping[str, Array], batch: Batch, ctx: Context) -> tuple[Array, dict]:
    """L(u) = mean over the batch of ℓ_i = φ(Σ_k w_k cost_k,i) -> (L, aux)   (pure).

    The cost terms are the smooth surrogate's time integrals (metrics.smooth_terms); φ is the
    identity by default (``[objective] transform``). With ``mask_nonfinite`` (default) a case
    whose ℓ_i is not finite is left out of the mean and counted in aux["masked"]; if all are,
    L = NaN. aux: survival (training-batch survival rate, binary, reported only — never
    differentiated), terms (means of each cost term), per_scenario ℓ (N,), masked, diverged.
    Use `value_and_grad_fn` for the gradient: it also masks cases whose gradient is not finite
    (a where() in front of a NaN rollout does not stop NaN in its backward pass).
    """
    per, m = jax.vmap(scenario_loss, in_axes=(None, 0, 0, None))(u, batch.descent, batch.scenario, ctx)
    ok = jnp.isfinite(per) if ctx.mask_nonfinite else jnp.ones(per.shape, bool)
    return _masked_mean(per, ok), _aux(per, m, ok)


def objective_value_and_grad(u: Mapping[str, Array], batch: Batch, ctx: Context):
    """((L, aux), ∇_u L) with per-case gradients (vmap of value_and_grad over the batch; the same
    reverse pass as grad of the mean). With mask_nonfinite, a case whose ℓ_i or ∇ℓ_i is not
    finite is left out of both the mean and its gradient (counted in aux["masked"]). With
    case_clip_norm = c > 0, each ∇ℓ_i is scaled to norm ≤ c before the mean (per-case clipping:
    through contact a few chaotic cases carry gradients 10³–10⁶ × the others). aux adds
    case_grad_norm (N,) (pure)."""
    vg1 = jax.value_and_grad(scenario_loss, has_aux=True)
    (per, m), g = jax.vmap(vg1, in_axes=(None, 0, 0, None))(u, batch.descent, batch.scenario, ctx)
    ok = jnp.isfinite(per)
    for leaf in jax.tree.leaves(g):
        ok = ok & jnp.isfinite(leaf)
    if not ctx.mask_nonfinite:
        ok = jnp.ones(per.shape, bool)
    norms = jnp.sqrt(sum(jnp.square(x) for x in jax.tree.leaves(g)))  # (N,) per-case ‖∇ℓ_i‖
    if ctx.case_clip_norm > 0:  # each case's gradient clipped before the mean (one chaotic case
        scale = jnp.minimum(1.0, ctx.case_clip_norm / jnp.maximum(norms, 1e-30))  # cannot dominate)
        g = jax.tree.map(lambda x: jnp.where(ok, x * scale, 0.0), g)
    grads = jax.tree.map(lambda x: _masked_mean(x, ok), g)
    aux = _aux(per, m, ok)
    aux["case_grad_norm"] = norms
    return (_masked_mean(per, ok), aux), grads


# =========================================================================== compiled functions


TRACE_COUNT: dict[str, int] = {}  # name -> times traced (recompilation check; tests read it)


@functools.cache
def value_and_grad_fn(spec: R.RolloutSpec) -> Callable:
    """jit(objective_value_and_grad): (u, batch, ctx) -> ((loss, aux), grads). One per spec."""
    key = f"value_and_grad:{hash(spec)}"

    def f(u, batch, ctx):
        TRACE_COUNT[key] = TRACE_COUNT.get(key, 0) + 1
        return objective_value_and_grad(u, batch, ctx)

    g = jax.jit(f)
    g.trace_key = key  # type: ignore[attr-defined]
    return g


@functools.cache
def population_fn(spec: R.RolloutSpec) -> Callable:
    """jit(vmap over candidates of objective): (U[λ], batch, ctx) -> (loss[λ], aux[λ])."""
    return jax.jit(jax.vmap(objective, in_axes=(0, None, None)))


def _traces(fn) -> int:
    return TRACE_COUNT.get(fn.trace_key, 0)


def _cache_size(fn) -> int | None:
    try:
        return int(fn._cache_size())
    except Exception:  # noqa: BLE001  (private API; absent in some JAX versions)
        return None


@functools.cache
def _update_fn(lr: float, clip_norm: float):
    import optax

    opt = optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(lr))

    @jax.jit
    def update(grads, opt_state, u):
        updates, opt_state = opt.update(grads, opt_state, u)
        return optax.apply_updates(u, updates), opt_state

    return opt, update


def make_optimizer(cfg: TuneConfig):
    """optax.chain(clip_by_global_norm(clip_norm), adam(lr)) and its jitted update."""
    return _update_fn(float(cfg.lr), float(cfg.clip_norm))


# =========================================================================== training (host side, impure)


@dataclasses.dataclass
class TrainState:
    u: dict
    opt_state: Any
    step: int = 0
    nan_skips: int = 0
    rng: np.random.Generator = dataclasses.field(default_factory=np.random.default_rng)
    history: list = dataclasses.field(default_factory=list)


def init_state(cfg: TuneConfig) -> TrainState:
    u = init_params(cfg.run.params.schedule, cfg.params)
    opt, _ = make_optimizer(cfg)
    return TrainState(u=u, opt_state=opt.init(u), rng=np.random.default_rng([cfg.seed_train, 7919]))


def _float(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _global_norm(tree) -> float:
    return float(np.sqrt(sum(float(np.sum(np.square(np.asarray(x, np.float64)))) for x in jax.tree.leaves(tree))))


def train_step(cfg: TuneConfig, state: TrainState, batch: Batch, ctx: Context | None = None) -> dict:
    """One Adam step on `batch` (host side, impure: mutates `state`). Returns the history record.

    A non-finite loss or gradient is detected on the host, the update is skipped (params and
    optimizer state unchanged), `state.nan_skips` is incremented; nothing non-finite is ever
    applied. (`train` checks that the value-and-grad function is not traced again between steps.)
    """
    ctx = ctx if ctx is not None else make_context(cfg)
    vg = value_and_grad_fn(ctx.spec)
    t0 = time.perf_counter()
    (loss, aux), grads = vg(state.u, batch, ctx)
    grads = jax.block_until_ready(grads)
    wall = time.perf_counter() - t0
    gnorm = _global_norm(grads)
    finite = math.isfinite(gnorm) and math.isfinite(float(loss))
    u_before = {n: float(v) for n, v in state.u.items()}
    if finite:
        _, update = make_optimizer(cfg)
        state.u, state.opt_state = update(grads, state.opt_state, state.u)
    else:
        state.nan_skips += 1
    rec = {"step": state.step, "loss": _float(loss), "grad_norm": _float(gnorm),
           "train_survival": float(aux["survival"]), "skipped": not finite,
           "diverged": int(aux["diverged"]), "masked": int(aux["masked"]),
           "case_grad_norm": [_float(x) for x in np.asarray(aux["case_grad_norm"])],
           "terms": {k: _float(v) for k, v in aux["terms"].items()},
           "u": u_before, "params": {n: float(v) for n, v in bounded(u_before, cfg.params).items()},
           "grad": {n: _float(g) for n, g in grads.items()}, "wall_s": wall,
           "rollouts": (state.step + 1) * len(batch) * cfg.grad_rollout_factor}
    state.step += 1
    state.history.append(rec)
    return rec


def save_checkpoint(path: str | Path, state: TrainState, cfg: TuneConfig) -> Path:
    """params + optax state + step + rng + history + nan count, written atomically (tmp + rename)."""
    path = Path(path)
    arrays = {f"u__{n}": np.asarray(state.u[n]) for n in cfg.params.names}
    for i, leaf in enumerate(jax.tree.leaves(state.opt_state)):
        arrays[f"opt__{i}"] = np.asarray(leaf)
    meta = {"step": state.step, "nan_skips": state.nan_skips, "rng": state.rng.bit_generator.state,
            "history": state.history, "digest": cfg.digest(), "names": list(cfg.params.names)}
    arrays["meta"] = np.asarray(json.dumps(meta))
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, cfg: TuneConfig) -> TrainState:
    """Inverse of save_checkpoint (the optax state's structure comes from the config)."""
    with np.load(Path(path), allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        if meta["digest"] != cfg.digest() or meta["names"] != list(cfg.params.names):
            raise ConfigError(f"{path}: checkpoint was written for a different tune config "
                              "(scenarios, weights, params, optimizer or base changed); start afresh "
                              "without --resume")
        template = init_state(cfg)
        u = {n: jnp.asarray(z[f"u__{n}"]) for n in cfg.params.names}
        leaves, treedef = jax.tree.flatten(template.opt_state)
        opt_leaves = [jnp.asarray(z[f"opt__{i}"], dtype=np.asarray(l).dtype) for i, l in enumerate(leaves)]
    rng = np.random.default_rng()
    rng.bit_generator.state = meta["rng"]
    return TrainState(u=u, opt_state=jax.tree.unflatten(treedef, opt_leaves), step=int(meta["step"]),
                      nan_skips=int(meta["nan_skips"]), rng=rng, history=list(meta["history"]))


def _minibatch(cfg: TuneConfig, train: Batch, state: TrainState) -> Batch:
    if cfg.batch >= len(train):
        return train
    return train.take(np.sort(state.rng.choice(len(train), size=cfg.batch, replace=False)))


def select_params(cfg: TuneConfig, state: TrainState) -> tuple[dict, int]:
    """(u, step) of the result: the best training loss seen ("best") or the last iterate.

    "best" compares the loss recorded at each iterate (with minibatches: a noisy estimate); the
    final iterate u_K has no recorded loss and is chosen only by "last".
    """
    if cfg.select == "last" or not state.history:
        return state.u, state.step
    ok = [r for r in state.history if r["loss"] is not None]
    if not ok:
        return state.u, state.step
    best = min(ok, key=lambda r: r["loss"])
    return {n: jnp.float32(v) for n, v in best["u"].items()}, best["step"]


# --------------------------------------------------------------------------- outputs


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"toml: non-finite value {v}")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"toml: cannot write {type(v).__name__}")


def toml_dumps(d: Mapping, _prefix: tuple = ()) -> str:
    """A minimal TOML writer for nested tables of scalars and lists (what RunConfig.to_dict gives)."""
    lines = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in d.items() if not isinstance(v, Mapping)]
    out = "\n".join(lines)
    for k, v in d.items():
        if isinstance(v, Mapping):
            p = _prefix + (k,)
            scalars = any(not isinstance(x, Mapping) for x in v.values())
            body = toml_dumps(v, p)
            head = f"[{'.'.join(_toml_key(x) for x in p)}]\n" if scalars or not v else ""
            out += ("\n\n" if out else "") + head + body
    return out.strip("\n") + "\n" if _prefix == () else out


def tuned_run_config(cfg: TuneConfig, schedule: GainSchedule, note: str = "") -> dict:
    """The base run config (overrides applied) with the tuned schedule, tau = 0 (validation)."""
    run = dataclasses.replace(cfg.run, name=f"{cfg.name}_tuned",
                              description=f"schedule tuned by hoap2_mjx.tune from {cfg.source}" + note,
                              params=dataclasses.replace(cfg.run.params,
                                                         schedule=dataclasses.replace(schedule, tau=0.0)))
    return run.to_dict()


def write_tuned_schedule(path: str | Path, cfg: TuneConfig, u: Mapping, note: str = "") -> Path:
    sched = apply({n: jnp.float32(v) for n, v in u.items()}, cfg.run.params.schedule, cfg.params)
    sched = jax.tree.map(float, sched)
    d = tuned_run_config(cfg, sched, note)
    text = (f"# Tuned gain schedule (hoap2_mjx.tune): a run config for `hoap2-mjx simulate`;\n"
            f"# sweeps read its [controller.schedule] table (file = \"{Path(path).name}\").\n"
            f"# Tuned fields: {', '.join(cfg.params.names)}. tau = 0 (exact phase boundaries).\n"
            + toml_dumps(d))
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    C.parse_config(tomllib.loads(text), str(path))  # never write a file load_config would refuse
    os.replace(tmp, path)
    return path


def plot_learning_curves(history: Sequence[Mapping], path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r["step"] for r in history])
    nan = lambda k: np.array([np.nan if r[k] is None else r[k] for r in history], float)
    fig, ax = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    ax[0].plot(steps, nan("loss"), "o-", ms=3)
    ax[0].set_ylabel("training loss")
    ax[1].semilogy(steps, nan("grad_norm"), "o-", ms=3)
    ax[1].set_ylabel("grad norm (before clip)")
    ax[2].plot(steps, nan("train_survival"), "o-", ms=3)
    ax[2].set_ylabel("train survival")
    ax[2].set_ylim(-0.05, 1.05)
    ax[2].set_xlabel("step")
    for r in history:
        if r["skipped"]:
            for a in ax:
                a.axvline(r["step"], color="r", alpha=0.3, lw=1)
    ax[0].set_title("tuning (red: skipped non-finite gradient)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_heldout_map(heldout: Mapping, path: str | Path, bins: tuple[int, int] = (7, 6)) -> Path:
    """Held-out survival maps before/after tuning (host side): survival rate binned over
    obstacle height x impact speed (an outcome, DESIGN §6.4; the same for both schedules, which
    differ only after touchdown), each case a dot (o survived, x fell), and after − before."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = 1e3 * np.asarray(heldout["scenarios"]["obstacle_height"], float)
    v = np.asarray(heldout["before"]["impact_speed"], float)
    ok = np.isfinite(v)
    he = np.linspace(h.min(), h.max() + 1e-9, bins[0] + 1)
    ve = np.linspace(np.nanmin(v), np.nanmax(v) + 1e-9, bins[1] + 1)

    def rate(surv):
        s = np.asarray(surv, float)[ok]
        n, _, _ = np.histogram2d(h[ok], v[ok], (he, ve))
        k, _, _ = np.histogram2d(h[ok], v[ok], (he, ve), weights=s)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(n > 0, k / n, np.nan).T

    r = {k: rate(heldout[k]["survived"]) for k in ("before", "after")}
    fig, ax = plt.subplots(1, 3, figsize=(14, 4.2), sharey=True)
    ext = (he[0], he[-1], ve[0], ve[-1])
    for a, k in zip(ax[:2], ("before", "after")):
        im = a.imshow(r[k], origin="lower", extent=ext, aspect="auto", vmin=0, vmax=1, cmap="viridis")
        s = np.asarray(heldout[k]["survived"], bool)
        a.scatter(h[ok & s], v[ok & s], s=6, marker="o", facecolors="none", edgecolors="w", lw=0.5)
        a.scatter(h[ok & ~s], v[ok & ~s], s=6, marker="x", c="k", lw=0.5)
        a.set_title(f"{heldout[k]['label']}: survival {heldout[k]['survival']:.3f}", fontsize=9)
        a.set_xlabel("obstacle height [mm]")
    fig.colorbar(im, ax=ax[1], label="survival rate (bin)")
    im = ax[2].imshow(r["after"] - r["before"], origin="lower", extent=ext, aspect="auto", vmin=-1, vmax=1,
                      cmap="RdBu")
    fig.colorbar(im, ax=ax[2], label="after - before")
    ax[2].set_title("change in survival rate", fontsize=9)
    ax[2].set_xlabel("obstacle height [mm]")
    ax[0].set_ylabel("impact speed [m/s] (outcome)")
    fig.suptitle(f"held-out: {heldout['n']} scenarios (seed {heldout['seed']}), {heldout['duration_s']:g} s, "
                 f"tau = 0, binary survival; {int((~ok).sum())} without touchdown not shown", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _write_json(path: Path, obj) -> Path:
    from hoap2_mjx.engine import json_default

    def clean(o):
        if isinstance(o, float) and not math.isfinite(o):
            return None
        if isinstance(o, Mapping):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        return o

    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(clean(json.loads(json.dumps(obj, default=json_default))), indent=2))
    os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------- held-out evaluation


def evaluate(cfg: TuneConfig, schedules: Mapping[str, GainSchedule], batch: Batch,
             spec: R.RolloutSpec | None = None) -> dict:
    """Binary survival of each schedule on `batch` at tau = 0 (host side: chunked, padded).

    Uses the shared `Engine.batched(spec)` (the sweep's compiled forward rollout), spec =
    cfg.heldout_spec() by default. Returns name -> {survival, survived[N], t_fall[N], ...}.
    """
    eng = _engine()
    spec = spec or cfg.heldout_spec(eng.dt)
    f = eng.batched(spec)
    n = len(batch)
    chunk = min(cfg.heldout_chunk, n)
    out = {}
    for name, sched in schedules.items():
        sched = dataclasses.replace(jax.tree.map(float, sched), tau=0.0)
        res = []
        for s in range(0, n, chunk):
            ids = np.arange(s, s + chunk) % n  # pad the last chunk: one shape, one compile
            b = batch.take(ids)
            params = jax.tree.map(lambda x: jnp.full((chunk,), x, jnp.float32),
                                  dataclasses.replace(cfg.run.params, schedule=sched))
            params = dataclasses.replace(params, step=dataclasses.replace(params.step, descent=b.descent))
            m = jax.tree.map(np.asarray, f(params, b.scenario, _f32_tree(cfg.run.fall)))
            res.append({k: v[: min(chunk, n - s)] for k, v in m.items()})
        m = {k: np.concatenate([r[k] for r in res]) for k in res[0]}
        out[name] = {"survival": float(np.mean(m["survived"])), "survived": m["survived"].tolist(),
                     "cause": m["cause"].tolist(), "t_fall": m["t_fall"].tolist(),
                     "peak_lC": m["peak_lC"].tolist(), "impact_speed": m["impact_speed"].tolist(),
                     "schedule": {k: float(v) for k, v in dataclasses.asdict(sched).items()}}
    return out


# --------------------------------------------------------------------------- train


def train(cfg_path: TuneConfig | str | Path, out_dir: str | Path, resume: bool = False, *,
          progress: bool = True, max_new_steps: int | None = None, log: Callable = print) -> dict:
    """Tune the schedule (host-side loop, impure). Returns a summary dict.

    Writes to out_dir: checkpoint.npz (every `checkpoint.every` steps and at the end; atomic),
    history.json, learning_curves.png, tuned_schedule.toml (a run config `load_config` accepts),
    heldout.json + heldout_map.png (survival before/after at tau = 0 on n_heldout scenarios drawn with another
    seed), summary.json. `resume=True` continues from out_dir/checkpoint.npz if it exists.
    `max_new_steps` stops after that many steps of this call without the final outputs (an
    interruption, for tests).
    """
    from tqdm import tqdm

    cfg = _as_config(cfg_path)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ck = out / CHECKPOINT
    eng = _engine()
    ctx = make_context(cfg, cfg.train_spec(eng.dt))
    train_b = training_set(cfg)
    resumed_from = None
    if resume and ck.is_file():
        state = load_checkpoint(ck, cfg)
        resumed_from = state.step
        log(f"tune: resuming from {ck} at step {state.step}")
    else:
        state = init_state(cfg)
    vg = value_and_grad_fn(ctx.spec)
    traces0 = _traces(vg)
    t_start = time.perf_counter()
    compile_s = None
    bar = tqdm(total=cfg.steps, initial=min(state.step, cfg.steps), unit="step", disable=not progress,
               desc=f"tune {cfg.name}")
    new = 0
    try:
        while state.step < cfg.steps and (max_new_steps is None or new < max_new_steps):
            t0 = time.perf_counter()
            rec = train_step(cfg, state, _minibatch(cfg, train_b, state), ctx)
            if compile_s is None:
                compile_s = time.perf_counter() - t0
                traces1, cache1 = _traces(vg), _cache_size(vg)
            elif _traces(vg) != traces1:
                raise RuntimeError("tune: the value-and-grad function was recompiled between steps")
            new += 1
            bar.update(1)
            nan = float("nan")
            bar.set_postfix(loss=f"{rec['loss'] if rec['loss'] is not None else nan:.4g}",
                            surv=f"{rec['train_survival']:.2f}",
                            gnorm=f"{rec['grad_norm'] if rec['grad_norm'] is not None else nan:.3g}",
                            skipped=state.nan_skips, masked=rec["masked"])
            if cfg.checkpoint_every and state.step % cfg.checkpoint_every == 0:
                save_checkpoint(ck, state, cfg)
    finally:
        bar.close()
    if new > 1:  # no recompilation across steps (also checked after every step above)
        assert _traces(vg) == traces1, "value_and_grad recompiled across steps"
        c = _cache_size(vg)
        assert c is None or cache1 is None or c == cache1, "value_and_grad recompiled across steps"
    save_checkpoint(ck, state, cfg)
    summary = {"name": cfg.name, "out_dir": str(out), "steps": state.step, "new_steps": new,
               "resumed_from": resumed_from, "nan_skips": state.nan_skips,
               "first_call_s": compile_s, "wall_s": time.perf_counter() - t_start,
               "traces": _traces(vg) - traces0, "checkpoint": str(ck)}
    if max_new_steps is not None and state.step < cfg.steps:
        summary["interrupted"] = True
        return summary

    u_sel, step_sel = select_params(cfg, state)
    _write_json(out / "history.json", {"config": cfg.raw, "digest": cfg.digest(),
                                       "grad_rollout_factor": cfg.grad_rollout_factor,
                                       "nan_skips": state.nan_skips, "history": state.history,
                                       "final_u": {n: float(v) for n, v in state.u.items()},
                                       "selected": {"step": step_sel, "rule": cfg.select,
                                                    "u": {n: float(v) for n, v in u_sel.items()}}})
    if state.history:
        plot_learning_curves(state.history, out / "learning_curves.png")
    write_tuned_schedule(out / TUNED, cfg, u_sel, note=f" (step {step_sel}, rule {cfg.select})")
    tuned = C.load_config(out / TUNED).params.schedule
    summary.update(tuned_schedule=str(out / TUNED),
                   tuned={n: float(getattr(tuned, n)) for n in cfg.params.names},
                   selected_step=step_sel,
                   final_loss=state.history[-1]["loss"] if state.history else None)
    if cfg.n_heldout > 0:
        t0 = time.perf_counter()
        ho = heldout_set(cfg)
        ev = evaluate(cfg, {"before": cfg.run.params.schedule, "after": tuned}, ho)
        heldout = {
            "n": cfg.n_heldout, "seed": cfg.seed_heldout, "duration_s": cfg.heldout_duration, "tau": 0.0,
            "criterion": "binary survival (metrics.FallCriteria, DESIGN §6.6)",
            "fall": dataclasses.asdict(cfg.run.fall), "scenarios": batch_to_dict(ho),
            "before": {"label": f"base schedule ({cfg.base})", **ev["before"]},
            "after": {"label": f"tuned ({TUNED})", **ev["after"]}}
        _write_json(out / "heldout.json", heldout)
        plot_heldout_map(json.loads((out / "heldout.json").read_text()), out / "heldout_map.png")
        summary.update(heldout_survival_before=ev["before"]["survival"],
                       heldout_survival_after=ev["after"]["survival"], heldout_s=time.perf_counter() - t0)
        log(f"tune: held-out survival {ev['before']['survival']:.3f} (base) -> "
            f"{ev['after']['survival']:.3f} (tuned) on {cfg.n_heldout} scenarios")
    else:
        _write_json(out / "heldout.json", {"n": 0, "skipped": "heldout.n = 0"})
    from hoap2_mjx.engine import provenance

    summary["provenance"] = provenance()
    _write_json(out / "summary.json", summary)
    return summary


# =========================================================================== gradient check


def gradient_check(cfg: TuneConfig | str | Path, points: Sequence[Mapping], batch: Batch | None = None,
                   *, h: float = 1e-2, directions: str | Sequence[Mapping] = "random", seed: int = 0,
                   ctx: Context | None = None) -> list[dict]:
    """Central finite differences vs jax.grad (host side).

    For each point u (a dict like init_params gives) and each direction d (unit norm in u; "random":
    one random direction per point, "coords": every coordinate, or a list of dicts), compares
    D_fd = (L(u + h d) − L(u − h d)) / 2h with D_ad = ∇L(u)·d. L is evaluated by the same compiled
    value-and-grad function (one compile for everything). Returns records with fd, ad,
    rel_err = |fd − ad| / max(|fd|, |ad|, 1e-12), err_over_grad_norm = |fd − ad| / (‖∇L‖‖d‖)
    (robust when d happens to be nearly orthogonal to ∇L) and the loss values.
    """
    cfg = _as_config(cfg)
    ctx = ctx or make_context(cfg)
    batch = batch if batch is not None else training_set(cfg)
    vg = value_and_grad_fn(ctx.spec)
    rng = np.random.default_rng(seed)
    names = list(points[0].keys())
    out = []
    for i, u in enumerate(points):
        u = {n: jnp.float32(u[n]) for n in names}
        (L0, aux), g = vg(u, batch, ctx)
        if directions == "random":
            v = rng.standard_normal(len(names))
            dirs = [dict(zip(names, v / np.linalg.norm(v)))]
        elif directions == "coords":
            dirs = [{n: float(n == m) for n in names} for m in names]
        else:
            dirs = list(directions)
        for d in dirs:
            ad = sum(float(g[n]) * float(d[n]) for n in names)
            up = {n: jnp.float32(float(u[n]) + h * float(d[n])) for n in names}
            dn = {n: jnp.float32(float(u[n]) - h * float(d[n])) for n in names}
            Lp = float(vg(up, batch, ctx)[0][0])
            Lm = float(vg(dn, batch, ctx)[0][0])
            fd = (Lp - Lm) / (2 * h)
            gnorm = math.sqrt(sum(float(g[n]) ** 2 for n in names))
            dnorm = math.sqrt(sum(float(d[n]) ** 2 for n in names))
            out.append({"point": i, "u": {n: float(u[n]) for n in names},
                        "direction": {n: float(d[n]) for n in names},
                        "loss": float(L0), "loss_plus": Lp, "loss_minus": Lm, "fd": fd, "ad": ad,
                        "abs_err": abs(fd - ad), "rel_err": abs(fd - ad) / max(abs(fd), abs(ad), 1e-12),
                        "err_over_grad_norm": abs(fd - ad) / max(gnorm * dnorm, 1e-12), "grad_norm": gnorm,
                        "h": h, "train_survival": float(aux["survival"])})
    return out


# =========================================================================== gradient-free baselines


def _population_losses(cfg, U: np.ndarray, batch: Batch, ctx: Context) -> np.ndarray:
    """Losses of candidates U[λ, d] (u-space) on the batch; non-finite -> +inf (host side)."""
    f = population_fn(ctx.spec)
    Uj = {n: jnp.asarray(U[:, i], jnp.float32) for i, n in enumerate(cfg.params.names)}
    loss, _ = f(Uj, batch, ctx)
    loss = np.asarray(loss, np.float64)
    return np.where(np.isfinite(loss), loss, np.inf)


def _track(best, U, losses, spent):
    k = int(np.argmin(losses))
    if losses[k] < best["loss"]:
        best.update(loss=float(losses[k]), x=np.array(U[k]))
    best["trace"].append({"rollouts": spent, "best_loss": best["loss"], "x": best["x"].tolist()})


def cma_search(cfg: TuneConfig, budget_rollouts: float, batch: Batch | None = None,
               ctx: Context | None = None) -> dict:
    """CMA-ES (pycma) in u-space from the base schedule, candidates scored on the full
    training set; stops when the next generation would exceed the rollout budget (host side)."""
    import cma

    cfg = _as_config(cfg)
    batch = batch if batch is not None else training_set(cfg)
    ctx = ctx or make_context(cfg, cfg.forward_spec(_engine().dt))
    x0 = to_vector(init_params(cfg.run.params.schedule, cfg.params), cfg.params)
    es = cma.CMAEvolutionStrategy(x0, cfg.sigma0, {"popsize": cfg.popsize, "seed": cfg.seed_baseline + 1,
                                                   "verbose": -9})
    n = len(batch)
    spent = 0.0
    best = {"loss": np.inf, "x": x0, "trace": []}
    wall, timed = 0.0, 0.0
    while spent + cfg.popsize * n <= budget_rollouts + 1e-9:
        U = np.asarray(es.ask())
        t0 = time.perf_counter()
        losses = _population_losses(cfg, U, batch, ctx)
        if spent > 0:  # the first generation includes the compile
            wall, timed = wall + time.perf_counter() - t0, timed + cfg.popsize * n
        es.tell(list(U), [float(x) if np.isfinite(x) else 1e30 for x in losses])
        spent += cfg.popsize * n
        _track(best, U, losses, spent)
    return {"method": "cma", "budget": budget_rollouts, "spent": spent, **best, "x": best["x"].tolist(),
            "wall_s": wall, "wall_rollouts": timed}


def random_search(cfg: TuneConfig, budget_rollouts: float, batch: Batch | None = None,
                  ctx: Context | None = None) -> dict:
    """Uniform random search in the bounded box (first candidate: the base schedule), in groups
    of `baseline.popsize` (one compiled function with CMA-ES), within the budget (host side)."""
    cfg = _as_config(cfg)
    batch = batch if batch is not None else training_set(cfg)
    ctx = ctx or make_context(cfg, cfg.forward_spec(_engine().dt))
    rng = np.random.default_rng(cfg.seed_baseline)
    x0 = to_vector(init_params(cfg.run.params.schedule, cfg.params), cfg.params)
    n, lam = len(batch), cfg.popsize
    spent, first = 0.0, True
    best = {"loss": np.inf, "x": x0, "trace": []}
    while spent + lam * n <= budget_rollouts + 1e-9:
        frac = rng.uniform(INIT_MARGIN, 1 - INIT_MARGIN, size=(lam, len(x0)))
        U = np.log(frac / (1 - frac))
        if first:
            U[0], first = x0, False
        losses = _population_losses(cfg, U, batch, ctx)
        spent += lam * n
        _track(best, U, losses, spent)
    return {"method": "random", "budget": budget_rollouts, "spent": spent, **best, "x": best["x"].tolist()}


def _at_budget(trace: Sequence[Mapping], b: float):
    ok = [t for t in trace if t["rollouts"] <= b + 1e-9]
    return ok[-1] if ok else None


def compare(cfg_path: TuneConfig | str | Path, out_dir: str | Path, *, progress: bool = True,
            measured_factor: float | None = None, log: Callable = print) -> dict:
    """Gradient vs CMA-ES vs random search at equal simulation budget (host side, impure).

    Needs out_dir/history.json from `train` (runs it if absent). Budget = the gradient run's
    steps × batch × grad_rollout_factor rollouts. Each method's best-so-far (by training loss)
    is evaluated on the held-out set (tau = 0, binary survival) at `eval_points` budget
    fractions. Writes compare.json, compare.md and compare.png (held-out survival vs rollouts).
    `measured_factor` (from `bench_grad_step` on the device that ran `train`) is recorded next
    to the configured `baseline.grad_rollout_factor`, which sets the budget.
    """
    cfg = _as_config(cfg_path)
    out = Path(out_dir)
    if not (out / "history.json").is_file():
        train(cfg, out, progress=progress, log=log)
    hist = json.loads((out / "history.json").read_text())["history"]
    if cfg.n_heldout < 1:
        raise ConfigError(f"{cfg.source}: 'heldout.n' must be >= 1 for compare")
    budget = len(hist) * cfg.batch * cfg.grad_rollout_factor
    eng = _engine()
    fctx = make_context(cfg, cfg.forward_spec(eng.dt))
    train_b = training_set(cfg)
    log(f"compare: budget {budget:g} rollouts ({len(hist)} steps x {cfg.batch} x factor "
        f"{cfg.grad_rollout_factor:g})")
    t0 = time.perf_counter()
    res = {"cma": cma_search(cfg, budget, train_b, fctx), "random": random_search(cfg, budget, train_b, fctx)}
    search_s = time.perf_counter() - t0
    # gradient trace: best-so-far training loss by the rollouts spent when it was evaluated
    best, gtrace = np.inf, []
    for r in hist:
        spent = (r["step"] + 1) * cfg.batch * cfg.grad_rollout_factor  # scoring u_k = step k's call
        if r["loss"] is not None and r["loss"] < best:
            best, x = r["loss"], [r["u"][n] for n in cfg.params.names]
        if np.isfinite(best):
            gtrace.append({"rollouts": spent, "best_loss": best, "x": x})
    res["gradient"] = {"method": "gradient", "budget": budget, "spent": budget, "trace": gtrace,
                       "loss": best, "x": gtrace[-1]["x"] if gtrace else None}

    fracs = [(k + 1) / cfg.eval_points for k in range(cfg.eval_points)]
    ho = heldout_set(cfg)
    base = cfg.run.params.schedule
    to_sched = lambda x: jax.tree.map(float, apply(from_vector(x, cfg.params), base, cfg.params))
    ev_base = evaluate(cfg, {"base": base}, ho)["base"]["survival"]
    curves: dict[str, list] = {}
    for m in ("gradient", "cma", "random"):
        pts = [{"rollouts": 0.0, "heldout_survival": ev_base, "best_loss": None}]
        for f in fracs:
            t = _at_budget(res[m]["trace"], f * budget)
            if t is None:
                continue
            s = evaluate(cfg, {"x": to_sched(t["x"])}, ho)["x"]["survival"]
            pts.append({"rollouts": f * budget, "heldout_survival": s, "best_loss": t["best_loss"],
                        "params": {n: float(getattr(to_sched(t["x"]), n)) for n in cfg.params.names}})
        curves[m] = pts
    table = [{"method": m, "rollouts": budget, "spent": res[m]["spent"], "best_train_loss": _float(res[m]["loss"]),
              "heldout_survival": curves[m][-1]["heldout_survival"],
              "params": curves[m][-1].get("params")} for m in ("gradient", "cma", "random")]
    result = {"budget_rollouts": budget, "grad_rollout_factor_used": cfg.grad_rollout_factor,
              "grad_rollout_factor_measured": measured_factor, "heldout_n": cfg.n_heldout,
              "heldout_survival_base": ev_base, "table": table, "curves": curves, "search_s": search_s}
    _write_json(out / "compare.json", result)
    md = ["| method | rollouts spent | best training loss | held-out survival |", "|---|---|---|---|",
          f"| base schedule | 0 | - | {ev_base:.3f} |"]
    fmt = lambda x: "-" if x is None else format(x, ".4g")
    md += [f"| {r['method']} | {r['spent']:g} | {fmt(r['best_train_loss'])} | {r['heldout_survival']:.3f} |"
           for r in table]
    md += ["", f"Budget: {budget:g} rollouts (1 rollout = 1 forward simulation of one training scenario "
               f"over {cfg.duration:g} s; a gradient step over B scenarios = B x {cfg.grad_rollout_factor:g}"
               + (f"; measured: {measured_factor:.2f}" if measured_factor else "")
               + f"). Held-out: {cfg.n_heldout} scenarios (seed "
               f"{cfg.seed_heldout}), {cfg.heldout_duration:g} s, tau = 0, binary survival."]
    (out / "compare.md").write_text("\n".join(md) + "\n")
    _plot_compare(curves, ev_base, out / "compare.png")
    return result


def _plot_compare(curves: Mapping, base: float, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for m, style in (("gradient", "o-"), ("cma", "s-"), ("random", "^-")):
        pts = curves.get(m, [])
        ax.plot([p["rollouts"] for p in pts], [p["heldout_survival"] for p in pts], style, label=m)
    ax.axhline(base, color="k", ls=":", label="base schedule")
    ax.set_xlabel("rollouts spent (training horizon)")
    ax.set_ylabel("held-out survival (tau = 0)")
    ax.set_ylim(-0.05, 1.05)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# =========================================================================== benchmark


def bench_grad_step(cfg_path: TuneConfig | str | Path, batch: int | None = None, repeats: int = 2,
                    log: Callable = print) -> dict:
    """Time one gradient step of a B-scenario objective over the training horizon (host side).

    Reports lowering+compile time separately from the step time (best of `repeats`), the same
    for a forward-only call on the same batch, their ratio (the gradient-rollout factor) and the
    peak device memory (jax memory_stats where the backend has it; None on CPU).
    """
    cfg = _as_config(cfg_path)
    eng = _engine()
    B = batch or cfg.batch
    b = sample_scenarios(cfg, B, cfg.seed_train)
    u = init_params(cfg.run.params.schedule, cfg.params)
    ctx = make_context(cfg, cfg.train_spec(eng.dt))
    fctx = make_context(cfg, cfg.forward_spec(eng.dt))

    def timed(fn, *args):
        t0 = time.perf_counter()
        lowered = fn.lower(*args)
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        best = np.inf
        for _ in range(max(repeats, 1)):
            t3 = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            best = min(best, time.perf_counter() - t3)
        return t1 - t0, t2 - t1, best

    lo_g, co_g, t_g = timed(value_and_grad_fn(ctx.spec), u, b, ctx)
    U = jax.tree.map(lambda x: x[None], u)
    lo_f, co_f, t_f = timed(population_fn(fctx.spec), U, b, fctx)
    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # noqa: BLE001
        stats = {}
    dev = jax.devices()[0]
    res = {"batch": B, "horizon": ctx.spec.horizon, "device": f"{dev.platform}:{dev.device_kind}",
           "lower_s": lo_g, "compile_s": co_g, "step_s": t_g,
           "forward_lower_s": lo_f, "forward_compile_s": co_f, "forward_s": t_f,
           "factor": t_g / t_f, "peak_bytes_in_use": stats.get("peak_bytes_in_use"),
           "bytes_limit": stats.get("bytes_limit"),
           "scenario_steps_per_s_grad": B * ctx.spec.horizon / t_g,
           "scenario_steps_per_s_forward": B * ctx.spec.horizon / t_f}
    log(f"bench_grad_step: B={B} horizon={ctx.spec.horizon} on {res['device']}: grad step {t_g:.2f} s "
        f"(lower {lo_g:.1f} s, compile {co_g:.1f} s), forward {t_f:.2f} s, factor {res['factor']:.2f}, "
        f"peak memory {res['peak_bytes_in_use']}")
    return res
