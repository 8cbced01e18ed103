"""The one typed-config mechanism of run, sweep and tune files (host side, no JAX).

A file kind is described by frozen dataclasses (a section per table, nested dataclasses for
nested tables); its pydantic model is generated from `dataclasses.fields`, so the dataclass is
the single source of truth for names, types and defaults. Validation has three stages, each
failing with one `ConfigError` line that starts with the file and names the key:

  1. types and unknown keys (`Schema.validate`: pydantic, extra="forbid", NaN / inf rejected),
  2. the dataclasses' own checks (their __post_init__),
  3. the range and relationship rows of `constraints.CONSTRAINTS` (`check_rules`).

Dynamic tables (a sweep's [axes], a tune file's [scenarios] and [params]) are typed here as
maps; their keys are resolved by `hoap2_mjx.sim.cases` with the same message format.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import math
import operator
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Optional

import pydantic
from pydantic import BeforeValidator, ConfigDict, Field, StrictBool, StrictFloat, StrictInt, StrictStr


class ConfigError(ValueError):
    """An invalid config file; the message is one line: "<file>: <what is wrong with which key>"."""


PYDANTIC = ConfigDict(extra="forbid", strict=False, allow_inf_nan=False)
OPS = {">": operator.gt, ">=": operator.ge, "<": operator.lt, "<=": operator.le,
       "==": operator.eq, "!=": operator.ne}


# --------------------------------------------------------------------------- annotations


def none_string(v: Any) -> Any:
    return None if isinstance(v, str) and v.strip().lower() == "none" else v


def none_inf(v: Any) -> Any:
    return math.inf if isinstance(v, str) and v.strip().lower() == "none" else v


def is_unbounded(tp: Any, default: Any) -> bool:
    """A float field whose default is inf (a limit that may be absent): "none" = inf."""
    return tp is float and isinstance(default, float) and math.isinf(default)


# a float that may be inf, written "none" (a limit that is absent); NaN is caught by the rows
UNBOUNDED = typing.Annotated[StrictFloat, pydantic.types.AllowInfNan(True), BeforeValidator(none_inf)]
Limit = typing.NewType("Limit", float)  # a field type: such a float ("none" = inf), e.g. in lists


def is_optional(tp: Any, inner: Any = float) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType) and \
        set(typing.get_args(tp)) == {inner, type(None)}


def annotation(tp: Any, default: Any) -> Any:
    """Pydantic annotation of a dataclass field: numbers/bools/strings strict (TOML is typed:
    "1.0" or true is not a number), an int is accepted for a float, a list for a tuple, "none"
    for an optional float; `X | None` optional; Literal, Mapping and Any pass through."""
    if is_unbounded(tp, default):
        return UNBOUNDED
    if tp is float:
        return StrictFloat
    if tp is bool:
        return StrictBool
    if tp is int:
        return StrictInt
    if tp is str:
        return StrictStr
    if is_optional(tp, float):
        return typing.Annotated[Optional[StrictFloat], BeforeValidator(none_string)]
    if typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in typing.get_args(tp):
        inner = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(inner) == 1:
            return Optional[annotation(inner[0], None)]
    if tp is Limit:
        return UNBOUNDED
    if typing.get_origin(tp) is list and typing.get_args(tp) in ((float,), (Limit,)):
        return list[annotation(typing.get_args(tp)[0], None)]
    if tp is tuple and isinstance(default, tuple) and all(isinstance(x, float) for x in default):
        return tuple[(StrictFloat,) * len(default)]  # length from the default
    if typing.get_origin(tp) is typing.Literal or tp is Any or typing.get_origin(tp) in (dict, Mapping):
        return tp
    if typing.get_origin(tp) is list and typing.get_origin(typing.get_args(tp)[0]) is typing.Literal:
        return tp  # a list of names from a fixed set
    raise TypeError(f"schema: no validator for field type {tp!r}")  # a new field type: add it here


def field_specs(cls: type) -> list[tuple[str, Any, Any]]:
    """(name, type, default) of every field of a dataclass, in order."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        out.append((f.name, hints[f.name], default))
    return out


def section_class(tp: Any) -> type | None:
    """The dataclass of a nested section field (`Section` or `Section | None`), else None."""
    if dataclasses.is_dataclass(tp):
        return tp
    args = typing.get_args(tp) if typing.get_origin(tp) in (typing.Union, types.UnionType) else ()
    dcs = [a for a in args if dataclasses.is_dataclass(a)]
    return dcs[0] if len(dcs) == 1 and type(None) in args else None


# --------------------------------------------------------------------------- schema


@dataclasses.dataclass
class Schema:
    """A file kind's generated pydantic models: the root, every table's model by path (for the
    allowed keys of an error) and every leaf's (type, default) by path (for list lengths)."""

    root: type[pydantic.BaseModel] | None = None
    models: dict[tuple[str, ...], type[pydantic.BaseModel]] = dataclasses.field(default_factory=dict)
    leaves: dict[tuple[str, ...], tuple[Any, Any]] = dataclasses.field(default_factory=dict)

    def model(self, path: tuple[str, ...], fields: dict[str, Any]) -> type[pydantic.BaseModel]:
        m = pydantic.create_model("cfg_" + "_".join(path), __config__=PYDANTIC, **fields)
        self.models[path] = m
        return m

    def dataclass_fields(self, path: tuple[str, ...], cls: type, *, overrides: bool = False) -> dict:
        """Pydantic fields of a dataclass; nested dataclass fields become nested tables
        (`X | None` = None when the table is absent). `overrides`: every key optional (None)."""
        out = {}
        for name, tp, default in field_specs(cls):
            sub = section_class(tp)
            if sub is not None:
                m = self.model(path + (name,), self.dataclass_fields(path + (name,), sub))
                out[name] = (Optional[m], None) if default is None else (m, Field(default_factory=m))
                continue
            self.leaves[path + (name,)] = (tp, default)
            ann = annotation(tp, default)
            out[name] = (Optional[ann], None) if overrides else (ann, default)
        return out

    @classmethod
    def of(cls, file_cls: type) -> Schema:
        """The schema of a file described by one (nested) dataclass."""
        s = cls()
        s.root = s.model((), s.dataclass_fields((), file_cls))
        return s

    def validate(self, data: Any, source: str, prefix: tuple[str, ...] = ()) -> pydantic.BaseModel:
        """Types and unknown keys; raises a one-line ConfigError naming the first bad key
        (`prefix`: where this table sits in the file, for the key in the message)."""
        if not isinstance(data, Mapping):
            where = f"'{key_text(prefix)}': expected" if prefix else "expected"
            fail(source, [f"{where} a table{'' if prefix else ' at the top level'}, got {got(data)}"])
        try:
            return self.root.model_validate(dict(data))
        except pydantic.ValidationError as e:
            fail(source, [self.message(err, data, prefix) for err in e.errors()])

    def message(self, err: dict, raw: Any, prefix: tuple[str, ...] = ()) -> str:
        loc, typ, inp = tuple(err["loc"]), err["type"], err.get("input")
        key = lambda loc: key_text(prefix + tuple(loc))
        if typ == "extra_forbidden":
            allowed = ", ".join(sorted(self.models[tuple(map(str, loc[:-1]))].model_fields))
            return f"unknown key '{key(loc)}' (allowed: {allowed})"
        if typ == "literal_error":
            return f"'{key(loc)}': unknown {loc[-1]} {got(inp)} (allowed: {err['ctx']['expected']})"
        for n in range(len(loc), 0, -1):  # the dataclass leaf this error points into
            leaf = self.leaves.get(tuple(map(str, loc[:n])))
            if leaf is None:
                continue
            tp, default = leaf
            if isinstance(default, tuple):  # report the whole list against its length
                return (f"'{key(loc[:n])}': expected a list of {len(default)} finite numbers, "
                        f"got {got(lookup(raw, loc[:n]))}")
            if "list[" in str(tp):
                return f"'{key(loc[:n])}': expected a list of finite numbers, got {got(lookup(raw, loc[:n]))}"
            if (is_optional(tp) or is_unbounded(tp, default)) and typ in ("float_type", "float_parsing"):
                return f"'{key(loc)}': expected a number or \"none\", got {got(inp)}"
            break
        if typ in EXPECTED:
            return f"'{key(loc)}': expected {EXPECTED[typ]}, got {got(inp)}"
        return f"'{key(loc)}': {err['msg']}, got {got(inp)}"


def build(section_cls: type, values: Mapping) -> Any:
    """The dataclass instance of validated values (nested tables recursively)."""
    kw = {}
    for name, tp, _ in field_specs(section_cls):
        v = values.get(name)
        sub = section_class(tp)
        kw[name] = build(sub, v) if sub is not None and v is not None else v
    return section_cls(**kw)


# --------------------------------------------------------------------------- errors


EXPECTED = {
    "float_type": "a number", "float_parsing": "a number", "finite_number": "a finite number",
    "int_type": "an integer", "int_parsing": "an integer", "int_from_float": "an integer",
    "bool_type": "true or false", "bool_parsing": "true or false", "string_type": "a string",
    "model_type": "a table", "dict_type": "a table", "list_type": "a list", "tuple_type": "a list",
}


def got(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, Mapping):
        return "a table"
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def key_text(loc: tuple) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (("." if out else "") + str(part))
    return out


def lookup(d: Any, loc: tuple) -> Any:
    for part in loc:
        if isinstance(d, Mapping) and part in d:
            d = d[part]
        else:
            return None
    return d


def fail(source: str, msgs: list[str] | str) -> typing.NoReturn:
    """Raise the one-line ConfigError: the first message and how many more."""
    msgs = [msgs] if isinstance(msgs, str) else msgs
    more = f" (and {len(msgs) - 1} more error{'s' if len(msgs) > 2 else ''})" if len(msgs) > 1 else ""
    raise ConfigError(f"{source}: {msgs[0]}{more}".replace("\n", " "))


# --------------------------------------------------------------------------- constraints


def flatten(obj: Any, prefix: str = "") -> dict[str, Any]:
    """"a.b.c" -> value of every leaf of a (nested) dataclass."""
    out = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        k = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(v):
            out.update(flatten(v, k + "."))
        else:
            out[k] = v
    return out


def check_rules(rules, flat: Mapping[str, Any], derived: Mapping, dt: float) -> list[str]:
    """Messages of every violated row (key glob, op, bound, why[, when]) over `flat`.

    `key` may be a glob over the flat keys (a tuple value is checked element-wise); `bound` is a
    number, another key, or a name in `derived` (meaning, f(flat, dt)); `when` = (key, value):
    the row applies only when that key has that value. A None value (optional, absent) passes.
    """
    msgs = []
    for row in rules:
        pattern, op, bound, why = row[:4]
        when = row[4] if len(row) > 4 else None
        if when is not None and flat.get(when[0]) != when[1]:
            continue
        keys = [k for k in flat if fnmatch.fnmatchcase(k, pattern)]
        if isinstance(bound, str):
            if bound in derived:
                meaning, f = derived[bound]
                b = f(flat, dt)
                label = f"{bound} = {b:g} ({meaning})"
            else:
                b = flat[bound]
                label = f"{bound} = {b:g}" if isinstance(b, (int, float)) else f"{bound} = {got(b)}"
        else:
            b, label = bound, (f"{bound:g}" if isinstance(bound, (int, float)) else got(bound))
        for k in keys:
            v = flat[k]
            vals = v if isinstance(v, tuple) else (v,)
            if b is None:
                continue
            if any(x is not None and not OPS[op](x, b) for x in vals):
                msgs.append(f"'{k}' must be {op} {label}, got {got(v)}: {why}")
    return msgs


def finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


# --------------------------------------------------------------------------- files


def read_toml(path: Path, source: str) -> dict:
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: invalid TOML: {e}".replace("\n", " ")) from None


def packaged(folder: str, without_table: str | None = None, with_table: str | None = None) -> list[str]:
    """Names of the TOML files shipped in hoap2_mjx/<folder>; two file kinds share a folder, so
    `without_table` / `with_table` keep the files without / with this top-level table."""
    from importlib import resources

    def keep(tables: dict) -> bool:
        return (without_table is None or without_table not in tables) and (with_table is None or with_table in tables)

    d = resources.files("hoap2_mjx") / folder
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".toml")
                  and keep(tomllib.loads(p.read_text(encoding="utf-8"))))


def resolve(path: str | Path, folder: str, kind: str, rel_to: Path | None = None) -> Path:
    """A file path; a relative one next to `rel_to` first; a bare name: hoap2_mjx/<folder>/NAME.toml."""
    from importlib import resources

    p = Path(path)
    if rel_to is not None and not p.is_absolute():
        for cand in (rel_to / p, rel_to / f"{p}.toml"):
            if cand.is_file():
                return cand
    if p.is_file():
        return p
    if isinstance(path, str) and p.suffix == "" and len(p.parts) == 1:  # a bare name
        f = resources.files("hoap2_mjx") / folder / f"{path}.toml"
        if f.is_file():
            return Path(str(f))
        raise ConfigError(f"{path}: no such {kind} file or packaged {kind} "
                          f"(packaged: {', '.join(packaged(folder))})")
    raise ConfigError(f"{path}: no such {kind} file")


def within(source: str, context: str, parse: typing.Callable[[str], Any]) -> Any:
    """parse(source), its ConfigError told as "<source>: <context>: ..." (a table of this file
    checked by another kind's parser, e.g. a tune file's base_override by the run parser)."""
    try:
        return parse(source)
    except ConfigError as e:
        raise ConfigError(f"{source}: {context}: {str(e).removeprefix(source + ': ')}") from None


def merge(a: Mapping, b: Mapping) -> dict:
    """b's tables merged key by key into a's (b wins)."""
    out = dict(a)
    for k, v in b.items():
        out[k] = merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def plain(obj: Any) -> dict:
    """A dataclass as a JSON-/TOML-able dict (None -> "none", tuples -> lists)."""
    out = {}
    for name, tp, _ in field_specs(type(obj)):
        v = getattr(obj, name)
        if dataclasses.is_dataclass(v):
            out[name] = plain(v)
        elif v is None or (tp is float and math.isinf(v)):
            out[name] = "none"
        elif isinstance(v, tuple):
            out[name] = [float(x) for x in v]
        elif tp is float:
            out[name] = float(v)
        else:
            out[name] = v
    return out
