"""The tuner's output files (host side, impure: writes files): the tuned schedule as a run
config TOML that `load_config` accepts (`write_tuned_schedule`, `toml_dumps`), written
atomically (tmp + rename). JSON files: `hoap2_mjx.outputs.json_io.write_json`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from hoap2_mjx.config import parse_config
from hoap2_mjx.controller.schedule import GainSchedule
from hoap2_mjx.config.tune import TuneConfig
from hoap2_mjx.jobs.tune.params import apply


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
                              description=f"schedule tuned by hoap2_mjx.jobs.tune from {cfg.source}" + note,
                              params=dataclasses.replace(cfg.run.params,
                                                         schedule=dataclasses.replace(schedule, tau=0.0)))
    return run.to_dict()


def write_tuned_schedule(path: str | Path, cfg: TuneConfig, u: Mapping, note: str = "") -> Path:
    sched = apply({n: jnp.float32(v) for n, v in u.items()}, cfg.run.params.schedule, cfg.params)
    sched = jax.tree.map(float, sched)
    d = tuned_run_config(cfg, sched, note)
    text = (f"# Tuned gain schedule (hoap2_mjx.jobs.tune): a run config for `hoap2-mjx simulate`;\n"
            f"# sweeps read its [controller.schedule] table (file = \"{Path(path).name}\").\n"
            f"# Tuned fields: {', '.join(cfg.params.names)}. tau = 0 (exact phase boundaries).\n"
            + toml_dumps(d))
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    parse_config(tomllib.loads(text), str(path))  # never write a file load_config would refuse
    os.replace(tmp, path)
    return path
