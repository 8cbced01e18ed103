"""Cases: the one way to say which rollouts to run.

A case is a set of dotted-key values applied to the leaves of (controller parameters, scenario):
``{"scenario.obstacle_height": 0.02, "controller.step.descent": 0.09}``. Sweeps give a grid of
cases, tuning samples them from ranges, replay/render pick single cells; all through here.

Keys. Every float leaf of `ControllerParams` ("controller.<section>.<field>") and of `Scenario`
("scenario.<field>") is data of the compiled rollout (a different value does not recompile), so
it can be an axis or a sampled range; the fields are read from the dataclasses, so a new
Scenario field is a case key with no edit here. `options.*`, `fall.*` and `sim.*` are static
(structure, the fall criteria of the compiled call, the horizon): a key there is refused with
the reason. A key may be written short where that is unambiguous: "step.descent" or "descent"
for "controller.step.descent"; an ambiguous one ("K_p") is refused with the candidates.

Dimension names (`dim_names`): the last key part, or the full key where two keys share it
(controller.swing.K_p and controller.hold.K_p).

A batch of N cases is a `Cases` (a pytree: dotted key -> (N,) array), applied onto base
parameters and scenario by `apply`, which is pure and works on NumPy arrays and on traced ones.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence

import jax
import numpy as np

from hoap2_mjx.controller.params import ControllerParams
from hoap2_mjx.plant.scenario import Scenario

# (root key, dataclass) of the data leaves, in key order
DATA_ROOTS: tuple[tuple[str, type], ...] = (("scenario", Scenario), ("controller", ControllerParams))
# static roots of a run config and why a case cannot vary them
STATIC_ROOTS: dict[str, str] = {
    "options": "controller options are static structure of the compiled controller",
    "fall": "the fall criteria are one block of the compiled call, shared by every case of it",
    "sim": "the horizon and the recording are static shapes of the compiled rollout",
}


class CaseKeyError(ValueError):
    """A key that is not a data leaf; the message names it and says why (no file prefix)."""


def _leaves(prefix: str, cls: type) -> list[str]:
    out = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(default):
            out += _leaves(f"{prefix}.{f.name}", type(default))
        elif isinstance(default, float):
            out.append(f"{prefix}.{f.name}")
    return out


def data_keys() -> tuple[str, ...]:
    """Every dotted key a case may set (float leaves of Scenario and ControllerParams)."""
    return tuple(k for root, cls in DATA_ROOTS for k in _leaves(root, cls))


def resolve(key: str) -> str:
    """The full dotted key of `key` (exact, without "controller.", or a unique last part)."""
    keys = data_keys()
    if key in keys:
        return key
    if f"controller.{key}" in keys:
        return f"controller.{key}"
    parts = key.split(".")
    root = parts[0]
    if root in STATIC_ROOTS or (root == "controller" and len(parts) > 1 and parts[1] == "options"):
        raise CaseKeyError(f"'{key}': {STATIC_ROOTS.get(root, STATIC_ROOTS['options'])}, so a different "
                           "value needs a recompile; it cannot be a sweep axis or a sampled range "
                           "(set it in the base config)")
    if len(parts) == 1:
        hits = [k for k in keys if k.rsplit(".", 1)[1] == key]
        if len(hits) == 1:
            return hits[0]
        if hits:
            raise CaseKeyError(f"'{key}' is ambiguous: write one of {', '.join(hits)}")
        raise CaseKeyError(f"unknown key '{key}' (a case key is scenario.<field> or "
                           "controller.<section>.<field>)")
    sec = ".".join(parts[:-1]) if root in ("scenario", "controller") else "controller." + ".".join(parts[:-1])
    fields = [k.rsplit(".", 1)[1] for k in keys if k.rsplit(".", 1)[0] == sec]
    if not fields:
        sections = sorted({k.rsplit(".", 1)[0] for k in keys})
        raise CaseKeyError(f"'{key}': unknown section '{sec}' (allowed: {', '.join(sections)})")
    raise CaseKeyError(f"'{key}': unknown key '{parts[-1]}' (allowed: {', '.join(fields)})")


def dim_names(keys: Sequence[str]) -> list[str]:
    """One dimension name per key: the last part, the full key where the last part repeats."""
    last = [k.rsplit(".", 1)[-1] for k in keys]
    return [k if last.count(n) > 1 else n for k, n in zip(keys, last)]


def base_value(params: ControllerParams, scenario: Scenario, key: str):
    parts = key.split(".")
    obj = scenario if parts[0] == "scenario" else params
    for p in parts[1:]:
        obj = getattr(obj, p)
    return obj


def _set(obj, parts: Sequence[str], value):
    if len(parts) == 1:
        return dataclasses.replace(obj, **{parts[0]: value})
    return dataclasses.replace(obj, **{parts[0]: _set(getattr(obj, parts[0]), parts[1:], value)})


def apply(params: ControllerParams, scenario: Scenario, values: Mapping) -> tuple[ControllerParams, Scenario]:
    """(params, scenario) with every key of `values` written into its leaf (pure)."""
    for key, v in values.items():
        parts = key.split(".")
        if parts[0] == "scenario":
            scenario = _set(scenario, parts[1:], v)
        else:
            params = _set(params, parts[1:], v)
    return params, scenario


def broadcast(params: ControllerParams, scenario: Scenario, n: int):
    """Every leaf of (params, scenario) as an (n,) float32 array: the base of n cases."""
    full = lambda tree: jax.tree.map(lambda x: np.full(n, x, np.float32), tree)
    return full(params), full(scenario)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Cases:
    """N cases: full dotted key -> (N,) array (a pytree; vmap over axis 0)."""

    values: dict

    def __len__(self) -> int:
        return int(np.shape(next(iter(self.values.values())))[0]) if self.values else 0

    def take(self, ids) -> Cases:
        return Cases({k: v[np.asarray(ids)] for k, v in self.values.items()})

    def inputs(self, params: ControllerParams, scenario: Scenario):
        """(params[N], scenario[N]) of the cases on the given base (NumPy float32)."""
        p, s = broadcast(params, scenario, len(self))
        return apply(p, s, {k: np.asarray(v, np.float32) for k, v in self.values.items()})

    def to_dict(self) -> dict[str, list[float]]:
        """dimension name -> values, JSON-able (what results record)."""
        keys = list(self.values)
        return {n: np.asarray(self.values[k], float).tolist() for k, n in zip(keys, dim_names(keys))}


def sample(ranges: Mapping[str, tuple[float, float]], n: int, seed: int) -> Cases:
    """n cases drawn uniformly from [lo, hi] per key, in the order given (seeded NumPy)."""
    rng = np.random.default_rng(seed)
    return Cases({k: np.asarray(rng.uniform(lo, hi, size=n), np.float32) for k, (lo, hi) in ranges.items()})


def grid_values(axes: Sequence[tuple[str, Sequence[float]]], multi: Sequence[np.ndarray]) -> dict:
    """key -> values of the grid cells whose per-axis indices are `multi` (one array per axis)."""
    return {k: np.asarray(v, np.float32)[np.asarray(i)] for (k, v), i in zip(axes, multi)}


def check_values(probe, key: str, values: Iterable[float]) -> list[str]:
    """Run-config constraint messages for the key at its extreme values: `probe(params,
    scenario) -> messages` is the run config's check of a changed (params, scenario)."""
    vals = list(values)
    msgs = []
    for v in sorted({min(vals), max(vals)}):
        for m in probe(key, v):
            if f"'{key}'" in m:
                msgs.append(f"value {v:g} is invalid: {m}")
    return msgs
