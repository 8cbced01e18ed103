"""Config files, typed by one mechanism (`schema`: dataclasses -> pydantic models, one-line
errors naming file and key, one constraints table `constraints.CONSTRAINTS`):

  run        run configs (configs/*.toml) -> `RunConfig` (re-exported here)
  sweep      sweep files (sweeps/*.toml) -> `SweepSpec`
  tune       tune files (configs/tune_*.toml) -> `TuneConfig`
  reference  the generated reference of all three (docs/config_reference.md)

`from hoap2_mjx.config import load_config` is the run-config API; the other file kinds are
`hoap2_mjx.config.sweep.load_sweep` and `hoap2_mjx.config.tune.load_tune_config`.
"""

from hoap2_mjx.config.run import (CONSTRAINTS, DEFAULT_DT, DEFAULT_PRESET, DERIVED, PRESETS, SECTIONS,
                                  ConfigError, RunConfig, check_constraints, default_config, load_config,
                                  packaged_configs, parse_config, resolve)

__all__ = ["CONSTRAINTS", "DEFAULT_DT", "DEFAULT_PRESET", "DERIVED", "PRESETS", "SECTIONS", "ConfigError",
           "RunConfig", "check_constraints", "default_config", "load_config", "packaged_configs",
           "parse_config", "resolve"]
