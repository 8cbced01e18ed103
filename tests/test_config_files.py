"""Every config file kind (run, sweep, tune) through the one mechanism: the same error format
("<file>: ... '<key>' ...", one line), the same exit code 2 from the command line, one
constraints table, one generated reference. Pure Python (no jit): a few seconds.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest
from click.testing import CliRunner

from hoap2_mjx.sim import cases
from hoap2_mjx import config
from hoap2_mjx.config import reference as config_reference, constraints, schema, sweep as sweep_config
from hoap2_mjx.cli import main
from hoap2_mjx.jobs import fidelity
from hoap2_mjx.config import tune as tune_config

REPO = Path(__file__).resolve().parents[1]
SWEEP = {"base": "paper_obstacle", "axes": {"scenario.obstacle_height": [0.0, 0.02]}}
TUNE = {"base": "paper_obstacle", "train": {"n": 1}, "heldout": {"n": 0}}

STUDY = {"base": "paper_obstacle", "descent": {"values": [0.09]}, "variants": {"default": {}}}

PARSERS = {
    "run": lambda data, src: config.parse_config(data, src),
    "study": lambda data, src: fidelity.parse_study(data, src),
    "sweep": lambda data, src: sweep_config.parse_sweep(data, src),
    "tune": lambda data, src: tune_config.parse_tune_config(data, src),
}


def _with(base: dict, path: str, value) -> dict:
    """base with the dotted path set (tables created as needed)."""
    out = {**base}
    d = out
    parts = path.split(".")
    for p in parts[:-1]:
        d[p] = {**d.get(p, {})}
        d = d[p]
    d[parts[-1]] = value
    return out


# (file kind, data, key the message must name): unknown keys, wrong types, NaN, out of range,
# relationships, refused case keys, for each kind
BAD = [
    ("run", {"scenario": {"frcition": 1.0}}, "scenario.frcition"),
    ("run", {"scenario": {"friction": "high"}}, "scenario.friction"),
    ("run", {"scenario": {"friction": math.nan}}, "scenario.friction"),
    ("run", {"scenario": {"friction": 0.0}}, "scenario.friction"),
    ("run", {"controller": {"step": {"descent": 0.31}}}, "controller.step.descent"),
    ("sweep", {**SWEEP, "chunk": 3}, "chunk"),
    ("sweep", {**SWEEP, "chunk_size": "big"}, "chunk_size"),
    ("sweep", {**SWEEP, "chunk_size": 0}, "chunk_size"),
    ("sweep", {**SWEEP, "duration": math.nan}, "duration"),
    ("sweep", _with(SWEEP, "axes", {"scenario.friction": [1.0, math.nan]}), "axes.scenario.friction"),
    ("sweep", _with(SWEEP, "axes", {"scenario.friction": {"values": [1.0], "step": 2}}), "axes.scenario.friction.step"),
    ("sweep", _with(SWEEP, "axes", {"scenario.friction": [0.0, 1.0]}), "scenario.friction"),
    ("sweep", _with(SWEEP, "axes", {"options.cop_margin": [0.0, 0.01]}), "options.cop_margin"),
    ("sweep", _with(SWEEP, "axes", {"sim.duration": [1.0, 2.0]}), "sim.duration"),
    ("sweep", _with(SWEEP, "axes", {"K_p": [1.0, 2.0]}), "K_p"),
    ("sweep", _with(SWEEP, "schedules", {"x": {"D_omga": 1.0}}), "schedules.x.D_omga"),
    ("sweep", _with(SWEEP, "schedules", {"x": {"D_omega": "big"}}), "schedules.x.D_omega"),
    ("tune", {**TUNE, "optimizer": {"lrr": 0.1}}, "optimizer.lrr"),
    ("tune", {**TUNE, "optimizer": {"lr": 0}}, "optimizer.lr"),
    ("tune", {**TUNE, "optimizer": {"lr": math.inf}}, "optimizer.lr"),
    ("tune", {**TUNE, "optimizer": {"select": "median"}}, "optimizer.select"),
    ("tune", {**TUNE, "train": {"n": 2, "batch": 3}}, "train.batch"),
    ("tune", {**TUNE, "heldout": {"n": 0, "seed": 0}}, "heldout.seed"),
    ("tune", {**TUNE, "weights": {"tilt": 0.0}}, "sum of weights"),
    ("tune", {**TUNE, "tau": 0.001}, "tau"),
    ("tune", {**TUNE, "scenarios": {"fall.max_tilt_deg": [30.0, 45.0]}}, "fall.max_tilt_deg"),
    ("tune", {**TUNE, "scenarios": {"friction": [0.0, 1.0]}}, "scenarios.friction"),
    ("tune", {**TUNE, "scenarios": {"descent": [0.05, 0.4]}}, "scenarios.descent"),
    ("tune", {**TUNE, "scenarios": {"friction": [1.0]}}, "scenarios.friction"),
    ("tune", {**TUNE, "params": {"D_omega": [-1.0, 10.0]}}, "params.D_omega"),
    ("tune", {**TUNE, "base_override": {"scenario": {"friction": -1.0}}}, "scenario.friction"),
    ("study", {**STUDY, "chunk": 3}, "chunk"),
    ("study", {**STUDY, "chunk_size": 0}, "chunk_size"),
    ("study", {**STUDY, "row_height": math.nan}, "row_height"),
    ("study", {**STUDY, "descent": {"values": [0.0, 0.09]}}, "descent (min)"),
    ("study", {**STUDY, "descent": {"values": ["x"]}}, "descent.values"),
    ("study", {**STUDY, "variants": {"v": {"scenario.friction": -1.0}}}, "scenario.friction"),
]


@pytest.mark.parametrize("kind,data,key", BAD, ids=[f"{k}:{key}" for k, _, key in BAD])
def test_bad_files_of_every_kind_give_one_line_naming_the_key(kind, data, key):
    with pytest.raises(schema.ConfigError) as e:
        PARSERS[kind](data, f"files/x_{kind}.toml")
    msg = str(e.value)
    assert msg.startswith(f"files/x_{kind}.toml: ") and "\n" not in msg, msg
    assert f"'{key}" in msg, msg


@pytest.mark.parametrize("kind", PARSERS)
def test_unknown_top_level_key_lists_what_is_allowed(kind):
    base = {"run": {}, "sweep": SWEEP, "tune": TUNE, "study": STUDY}[kind]
    with pytest.raises(schema.ConfigError, match=rf"^x\.toml: unknown key 'nme' \(allowed: .*name.*\)$"):
        PARSERS[kind]({**base, "nme": "x"}, "x.toml")


def test_recompile_keys_are_refused_with_the_reason():
    for key in ("fall.max_tilt_deg", "options.raa_damping", "sim.record_every", "controller.options.x"):
        with pytest.raises(cases.CaseKeyError, match="recompile"):
            cases.resolve(key)
    assert cases.resolve("descent") == "controller.step.descent"
    assert cases.resolve("step.descent") == "controller.step.descent"
    with pytest.raises(cases.CaseKeyError, match="controller.swing.K_p, controller.hold.K_p"):
        cases.resolve("K_p")


def test_every_scenario_field_is_a_case_key():
    """Scenario fields are picked up from the dataclass: a new field is a case key (sweep axis,
    sampled range) with no edit in cases, sweep or tune."""
    import dataclasses

    from hoap2_mjx.plant.scenario import Scenario

    keys = set(cases.data_keys())
    for f in dataclasses.fields(Scenario):
        assert f"scenario.{f.name}" in keys, f.name


@pytest.mark.parametrize("kind", PARSERS)
def test_command_line_exits_2_with_one_line_for_every_kind(kind, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text({"run": "[scenario]\nfriction = -1.0\n",
                    "sweep": 'base = "paper_obstacle"\nchunk_size = 0\n',
                    "tune": 'base = "paper_obstacle"\n[optimizer]\nlr = -1.0\n',
                    "study": 'base = "paper_obstacle"\nchunk_size = 0\n'}[kind])
    args = {"run": ["simulate", str(bad)], "sweep": ["sweep", str(bad)], "tune": ["tune", str(bad)],
            "study": ["fidelity", str(bad)]}[kind]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 2, r.output
    errors = [line for line in r.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and str(bad) in errors[0], r.output


def test_one_constraints_table_for_every_kind_and_defaults_pass():
    kinds = {row[0] for row in constraints.CONSTRAINTS}
    assert kinds == set(constraints.FILE_KINDS)
    for row in constraints.CONSTRAINTS:
        assert len(row) in (5, 6) and row[4], row  # every row says why
    assert config.check_constraints(config.default_config()) == []
    sweep_config.parse_sweep(SWEEP, "ok.toml")
    tune_config.parse_tune_config(TUNE, "ok.toml")


def test_packaged_files_of_every_kind_load_by_name():
    tune_names = tune_config.schema.packaged("configs", with_table="scenarios")
    assert tune_names and not set(tune_names) & set(config.packaged_configs())
    for name in tune_names:
        assert tune_config.load_tune_config(name).name == name
    for name in schema.packaged("sweeps", without_table="variants"):  # (fidelity studies share the folder)
        sweep_config.load_sweep(name)


def test_top_level_configs_and_sweeps_are_the_package_folders():
    """One copy of each packaged TOML: the repository's configs/ and sweeps/ are links to the
    package data, so a path and a bare name load the same file."""
    for top, pkg in (("configs", "configs"), ("sweeps", "sweeps")):
        assert (REPO / top).resolve() == (REPO / "hoap2_mjx" / pkg).resolve(), top
    assert (REPO / "configs" / "tune_default.toml").resolve() == \
        tune_config.schema.resolve("tune_default", "configs", "tune config").resolve()


def test_reference_covers_every_file_kind_and_every_row():
    md = config_reference.config_reference_markdown()
    for title in ("## Sweep files", "## Tune files"):
        assert title in md
    for name, _, _ in schema.field_specs(sweep_config.SweepFile):
        assert f"| `{name}` |" in md, name
    for sec in ("train", "heldout", "objective", "optimizer", "checkpoint", "baseline"):
        cls = schema.field_specs(tune_config.TuneFile)
        sub = next(tp for n, tp, _ in cls if n == sec)
        for name, _, _ in schema.field_specs(sub):
            assert f"| {sec} | `{name}` |" in md, (sec, name)
    for row in constraints.CONSTRAINTS:
        assert re.search(rf"\| {row[0]} \| `{re.escape(row[1])}` \|", md), row
