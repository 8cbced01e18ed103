"""Fidelity study files (`sweeps/fidelity.toml`, run by `hoap2_mjx.jobs.fidelity`): the file's
top level as a dataclass of the one config mechanism (`schema`); its ranges are the "study" rows
of `constraints.CONSTRAINTS`."""

from __future__ import annotations

import dataclasses
from typing import Any

from hoap2_mjx.config import schema
from hoap2_mjx.config.run import DEFAULT_PRESET


@dataclasses.dataclass(frozen=True)
class StudyFile:
    """The top level of a study file, typed through the one config mechanism (`schema`); its
    ranges are the "study" rows of `constraints.CONSTRAINTS`; [descent] is an axis table and each
    [variants] entry a table of run-config dotted keys (static ones included: they group)."""

    name: str | None = None
    description: str = ""
    base: str = DEFAULT_PRESET
    duration: float | None = None
    chunk_size: int = 1024
    row_height: float = 0.02
    descent: dict[str, Any] = dataclasses.field(default_factory=lambda: {"start": 0.06, "stop": 0.16, "num": 20})
    paper_descent: float = 0.09
    variants: dict[str, Any] = dataclasses.field(default_factory=dict)


FILE_SCHEMA = schema.Schema.of(StudyFile)
