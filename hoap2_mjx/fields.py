"""A dataclass field that carries its unit and meaning (the one place of both).

    K_X_pre: float = documented(100.0, "1/s", "DCM gain K_X before touchdown")

`dataclasses.field(default=..., metadata={"unit": ..., "doc": ...})`: the config reference
(`config.reference`), the sweep's NetCDF attributes and the map axis labels read them back
with `unit_and_doc`. No dependencies: every layer may use it.
"""

from __future__ import annotations

import dataclasses
from typing import Any


def documented(default: Any, unit: str, doc: str) -> Any:
    """A dataclass field with `default` and its unit ("-" for none) and meaning as metadata."""
    return dataclasses.field(default=default, metadata={"unit": unit, "doc": doc})


def unit_and_doc(field: dataclasses.Field) -> tuple[str, str] | None:
    """(unit, meaning) of a documented field, None for one without them."""
    md = field.metadata
    return (md["unit"], md["doc"]) if "unit" in md and "doc" in md else None
