"""Bounded reparameterisation of the tuned schedule fields (pure, jit/vmap/grad-safe).

Each tuned field is ``lo + (hi − lo)·σ(u)`` of an unconstrained float u, so optimizer steps in
u never leave the bounds; `init_params` inverts it at a starting schedule. Vector helpers
(`to_vector`, `from_vector`) are for the host-side gradient-free baselines.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from hoap2_mjx.controller.schedule import GainSchedule
from hoap2_mjx.config.tune import DEFAULT_BOUNDS, ParamSpec

Array = jax.Array

# A starting value on (or outside) a bound would sit where σ' = 0: it is moved inside by this
# fraction of the range (the paper's damper_delay = 0 starts at 0.1 % of [0, 0.05] = 50 µs < dt).
INIT_MARGIN = 1e-3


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
