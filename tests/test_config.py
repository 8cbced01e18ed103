"""Run configs: TOML -> typed dataclasses, one-line errors naming the key, round trip, reference.

Pure Python (no jit): the whole file runs in well under 5 s.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest

from hoap2_mjx import config
from hoap2_mjx.config import reference as config_reference
from hoap2_mjx.config import ConfigError, RunConfig, load_config, parse_config
from hoap2_mjx.controller.params import ControllerOptions
from hoap2_mjx.sim.rollout import RolloutSpec

REPO = Path(__file__).resolve().parents[1]
PAPER_CONFIGS = ("paper_flat", "paper_obstacle_nodamping", "paper_obstacle")
# packaged run configs: the paper's three, and paper_obstacle with the fused GPU kernels / XLA's ops
PACKAGED_CONFIGS = PAPER_CONFIGS + ("paper_obstacle_fused", "paper_obstacle_xla")


def _nested(path: str, value):
    """{"a": {"b": value}} from "a.b"."""
    out = value
    for part in reversed(path.split(".")):
        out = {part: out}
    return out


# (data, key path the message must name)
BAD = [
    # unknown keys, anywhere
    (_nested("controller.step.lenght", 0.1), "controller.step.lenght"),
    ({"foo": 1}, "foo"),
    (_nested("sim.seed", 1), "sim.seed"),
    (_nested("controller.gains", {}), "controller.gains"),
    (_nested("controller.schedule.K_X", 1.0), "controller.schedule.K_X"),
    (_nested("fall.height", 0.5), "fall.height"),
    # wrong types
    (_nested("scenario.friction", "high"), "scenario.friction"),
    (_nested("scenario.friction", True), "scenario.friction"),
    (_nested("scenario.friction", "1.0"), "scenario.friction"),
    (_nested("sim.record_every", 2.5), "sim.record_every"),
    (_nested("sim.record_every", True), "sim.record_every"),
    (_nested("options.hold_extra_joints", 1), "options.hold_extra_joints"),
    (_nested("options.torque", 3), "options.torque"),
    (_nested("options.cop_margin", "off"), "options.cop_margin"),
    (_nested("options.raa_axes", [1.0, 1.0]), "options.raa_axes"),
    (_nested("options.raa_axes", [1.0, 1.0, 1.0, 1.0]), "options.raa_axes"),
    (_nested("options.raa_axes", [1.0, "x", 1.0]), "options.raa_axes"),
    ({"scenario": 3}, "scenario"),
    ({"name": 3}, "name"),
    # values the dataclasses refuse
    (_nested("options.torque", "fast"), "options.torque"),
    (_nested("options.priority", "flat"), "options.priority"),
    (_nested("options.dcm_gi_index", "com"), "options.dcm_gi_index"),
    (_nested("controller.schedule.preset", "paper_stairs"), "controller.schedule.preset"),
    # NaN / inf anywhere
    (_nested("sim.duration", math.nan), "sim.duration"),
    (_nested("scenario.friction", math.inf), "scenario.friction"),
    (_nested("controller.schedule.D_omega", -math.inf), "controller.schedule.D_omega"),
    (_nested("options.raa_axes", [1.0, math.nan, 1.0]), "options.raa_axes"),
    (_nested("options.cop_margin", math.nan), "options.cop_margin"),
    # impossible values
    (_nested("sim.duration", -1.0), "sim.duration"),
    (_nested("sim.duration", 0.0), "sim.duration"),
    (_nested("sim.record_every", 0), "sim.record_every"),
    (_nested("sim.record_every", -10), "sim.record_every"),
    (_nested("sim.record_every", 2501), "sim.record_every"),
    (_nested("controller.step.duration", 0.0), "controller.step.duration"),
    (_nested("controller.step.descent", 0.0), "controller.step.descent"),
    (_nested("controller.step.descent", 0.31), "controller.step.descent"),
    (_nested("controller.step.t_shift_start", 0.6), "controller.step.t_shift_start"),
    (_nested("controller.step.apex", -0.01), "controller.step.apex"),
    (_nested("controller.swing.K_p", -1.0), "controller.swing.K_p"),
    (_nested("controller.swing.K_w", -1.0), "controller.swing.K_w"),
    (_nested("controller.hold.K_d", -1.0), "controller.hold.K_d"),
    (_nested("controller.touchdown.threshold", 0.0), "controller.touchdown.threshold"),
    (_nested("controller.schedule.K_X_impact", -1.0), "controller.schedule.K_X_impact"),
    (_nested("controller.schedule.D_omega", -1.0), "controller.schedule.D_omega"),
    (_nested("controller.schedule.recovery_duration", -0.1), "controller.schedule.recovery_duration"),
    (_nested("controller.schedule.impact_duration", -0.01), "controller.schedule.impact_duration"),
    (_nested("controller.schedule.damper_duration", -0.01), "controller.schedule.damper_duration"),
    (_nested("controller.schedule.damper_delay", -0.01), "controller.schedule.damper_delay"),
    (_nested("controller.schedule.damper_gain", 1.5), "controller.schedule.damper_gain"),
    (_nested("controller.schedule.tau", -0.001), "controller.schedule.tau"),
    # a phase that ends before it starts: compliance after the step has ended
    (_nested("controller.schedule.t_compliant", 0.81), "controller.schedule.t_compliant"),
    (_nested("scenario.friction", 0.0), "scenario.friction"),
    (_nested("scenario.friction", -0.5), "scenario.friction"),
    (_nested("scenario.contact_timeconst", 0.0015), "scenario.contact_timeconst"),
    (_nested("scenario.obstacle_height", -0.2), "scenario.obstacle_height"),  # a step down deeper than 10 cm
    (_nested("scenario.obstacle_length", 0.0), "scenario.obstacle_length"),
    (_nested("options.cop_margin", -0.001), "options.cop_margin"),
    (_nested("options.raa_axes", [1.0, -1.0, 1.0]), "options.raa_axes"),
    (_nested("fall.height_ratio", 1.5), "fall.height_ratio"),
    (_nested("fall.max_flight", 0.0), "fall.max_flight"),
]


@pytest.mark.parametrize("data,key", BAD, ids=[k for _, k in BAD])
def test_bad_input_is_one_line_error_naming_the_key(data, key):
    with pytest.raises(ConfigError) as e:
        parse_config(data, "configs/x.toml")
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith("configs/x.toml: ")
    assert f"'{key}'" in msg, msg


def test_error_message_shapes():
    with pytest.raises(ConfigError, match=r"^configs/x\.toml: unknown key 'controller\.step\.lenght' "
                                          r"\(allowed: apex, com_shift_x, com_shift_y, descent, duration, "):
        parse_config(_nested("controller.step.lenght", 0.1), "configs/x.toml")
    with pytest.raises(ConfigError, match=r"'scenario\.friction': expected a number, got 'high'$"):
        parse_config(_nested("scenario.friction", "high"), "configs/x.toml")
    with pytest.raises(ConfigError, match=r"must be <= controller\.step\.duration = 0\.3, got 0\.31"):
        parse_config(_nested("controller.step.descent", 0.31))
    # several errors: the first, and how many more, on one line
    with pytest.raises(ConfigError, match=r"\(and 1 more error\)$"):
        parse_config({"scenario": {"friction": 0.0, "obstacle_height": -1.0}})


def test_contact_timeconst_bound_uses_the_given_dt():
    data = _nested("scenario.contact_timeconst", 0.003)
    assert parse_config(data).scenario.contact_timeconst == 0.003  # dt = 1 ms
    with pytest.raises(ConfigError, match=r"'scenario\.contact_timeconst' must be >= 2\*dt = 0\.004"):
        parse_config(data, dt=0.002)


def test_top_level_must_be_a_table():
    with pytest.raises(ConfigError, match="expected a table"):
        parse_config([1, 2])  # type: ignore[arg-type]


def test_file_errors_are_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario]\nfriction = \n")
    with pytest.raises(ConfigError, match="invalid TOML") as e:
        load_config(bad)
    assert "\n" not in str(e.value)
    typo = tmp_path / "typo.toml"
    typo.write_text("[controller.step]\nlenght = 0.1\n")
    with pytest.raises(ConfigError, match=r"typo\.toml: unknown key 'controller\.step\.lenght'"):
        load_config(typo)
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match=r"packaged: paper_flat, paper_obstacle, paper_obstacle_fused, "
                                          r"paper_obstacle_nodamping, paper_obstacle_xla"):
        load_config("paper_stairs")


def test_paper_configs_give_the_tables_schedules():
    flat = load_config(REPO / "configs" / "paper_flat.toml")
    s = flat.params.schedule
    assert (s.impact_duration, s.damper_gain, s.K_X_impact, s.K_X_pre, s.K_X_final) == (0.0, 0.0, 100.0, 100.0, 100.0)
    assert (s.K_oB_stiff, s.K_wB_stiff, s.K_oB_swing, s.K_wB_swing, s.t_compliant) == (300.0, 50.0, 4.0, 4.0, 0.65)
    assert s.recovery_duration == 0.5
    assert flat.scenario.obstacle_height == 0.0
    assert flat.name == "paper_flat"

    obst = load_config(REPO / "configs" / "paper_obstacle.toml")
    s = obst.params.schedule
    assert (s.D_omega, s.damper_duration, s.damper_delay, s.damper_gain) == (100.0, 0.03, 0.0, 1.0)
    assert (s.impact_duration, s.K_X_impact, s.K_oB_impact, s.K_wB_impact) == (0.03, 1.0, 4.0, 4.0)
    assert obst.scenario.obstacle_height == 0.02

    nodamp = load_config(REPO / "configs" / "paper_obstacle_nodamping.toml")
    assert nodamp.params.schedule == dataclasses.replace(obst.params.schedule, damper_gain=0.0)
    assert nodamp.scenario == obst.scenario
    for cfg in (flat, obst, nodamp):
        assert (cfg.duration, cfg.record_every) == (2.5, 10)
        assert cfg.params.step.t_start == 0.5 and cfg.params.step.duration == 0.3
        assert cfg.params.step.descent == 0.09 and cfg.params.swing.K_p == 1000.0


def test_schedule_overrides_apply_on_top_of_the_preset():
    cfg = parse_config({"controller": {"schedule": {"preset": "paper_flat", "D_omega": 50}}})
    s = cfg.params.schedule
    assert (s.D_omega, s.impact_duration, s.damper_gain) == (50.0, 0.0, 0.0)
    assert isinstance(s.D_omega, float)  # an int in TOML becomes a float


def test_cop_margin_none_and_raa_axes():
    cfg = parse_config({"options": {"cop_margin": "none", "raa_axes": [1, 1, 0]}})
    assert cfg.options.cop_margin is None and cfg.options.raa_axes == (1.0, 1.0, 0.0)
    assert parse_config({"options": {"cop_margin": 0}}).options.cop_margin == 0.0


def test_load_by_name_equals_load_by_path():
    assert config.packaged_configs() == sorted(PACKAGED_CONFIGS)
    for name in PACKAGED_CONFIGS:
        assert load_config(name) == load_config(REPO / "configs" / f"{name}.toml")
    assert config.default_config().params == load_config("paper_obstacle").params
    assert config.default_config().scenario == load_config("paper_obstacle").scenario


@pytest.mark.parametrize("kernel", ["fused", "xla"])
def test_the_kernel_configs_are_paper_obstacle_with_their_kernels(kernel):
    import dataclasses
    other, paper = load_config(f"paper_obstacle_{kernel}"), load_config("paper_obstacle")
    assert paper.options.priority_kernel == "auto"
    kernels = {"priority_kernel": kernel, "centroidal_kernel": kernel, "mixed_kernel": kernel,
               "cholesky_kernel": kernel}
    assert other.options == dataclasses.replace(paper.options, **kernels)
    assert dataclasses.replace(other, name=paper.name, description=paper.description, options=paper.options) == paper


@pytest.mark.parametrize("name", PAPER_CONFIGS)
def test_round_trip(name):
    cfg = load_config(name)
    d = cfg.to_dict()
    assert RunConfig.from_dict(d) == cfg
    assert RunConfig.from_dict(json.loads(json.dumps(d))) == cfg  # plain JSON


def test_round_trip_of_a_modified_config():
    cfg = parse_config({
        "name": "x", "description": "y", "sim": {"duration": 1.234, "record_every": 7},
        "scenario": {"obstacle_height": 0.031, "friction": 0.6},
        "controller": {"schedule": {"D_omega": 42.5, "tau": 0.002}, "step": {"descent": 0.12}},
        "options": {"cop_margin": "none", "raa_axes": [1, 0, 1], "torque": "paper"},
        "fall": {"max_tilt_deg": 30}})
    d = json.loads(json.dumps(cfg.to_dict()))
    assert "preset" not in d["controller"]["schedule"]  # matches no preset: every field is written
    assert d["options"]["cop_margin"] == "none"
    assert RunConfig.from_dict(d) == cfg


def test_spec_rounds_the_horizon_up_to_record_every():
    cfg = config.default_config()
    spec = cfg.spec(0.001)
    assert isinstance(spec, RolloutSpec)
    assert (spec.horizon, spec.record_every, spec.remat, spec.opts) == (2500, 10, False, cfg.options)
    odd = parse_config({"sim": {"duration": 2.503, "record_every": 10}})
    assert odd.spec(0.001).horizon == 2510
    assert parse_config({"sim": {"duration": 0.1, "record_every": 100}}).horizon() == 100
    assert cfg.spec(remat=True).remat


def test_default_dt_is_the_model_timestep(mj_model):
    assert mj_model.opt.timestep == config.DEFAULT_DT


def _dataclass_keys() -> set[str]:
    return {f"{sec}.{f.name}" for sec, cls in config.SECTIONS.items() for f in dataclasses.fields(cls)}


def test_every_field_is_documented():
    keys = _dataclass_keys()
    missing = sorted(keys - set(config_reference.FIELD_DOCS))
    stale = sorted(set(config_reference.FIELD_DOCS) - keys)
    assert not missing, f"add units/meanings to config_reference.FIELD_DOCS for: {missing}"
    assert not stale, f"config_reference.FIELD_DOCS entries with no dataclass field: {stale}"
    for key, (unit, doc) in config_reference.FIELD_DOCS.items():
        assert unit and doc, key


def test_reference_table_covers_every_field(monkeypatch):
    md = config_reference.config_reference_markdown()
    for key in _dataclass_keys():
        sec, name = key.rsplit(".", 1)
        assert f"| {sec} | `{name}` |" in md, key
    for name in PAPER_CONFIGS:
        assert f"| `{name}` |" in md
    # a field without a doc entry breaks the generator (so the table cannot silently drift)
    monkeypatch.delitem(config_reference.FIELD_DOCS, "scenario.friction")
    with pytest.raises(KeyError):
        config_reference.config_reference_markdown()


def test_constraint_rows_match_keys_and_the_defaults_pass():
    assert config.check_constraints(config.default_config()) == []  # KeyError on a stale row
    assert ControllerOptions() == config.default_config().options


def test_cli_rejects_bad_config_and_missing_sweep_with_exit_2(tmp_path):
    """simulate / sweep load their file before anything is compiled: a bad key or a missing
    file is a one-line message naming it, exit code 2."""
    from click.testing import CliRunner

    from hoap2_mjx.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[sim]\nduration = -1.0\n')
    r = CliRunner().invoke(main, ["simulate", str(bad)])
    assert r.exit_code == 2 and "'sim.duration'" in r.output and r.output.count("error:") == 1, r.output
    r = CliRunner().invoke(main, ["sweep", str(tmp_path / "nope.toml")])
    assert r.exit_code == 2 and "nope.toml" in r.output, r.output
