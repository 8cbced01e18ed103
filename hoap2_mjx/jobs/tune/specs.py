"""Which rollouts tuning runs: the `RolloutSpec`s of the training, forward, validation and test
(held-out) rollouts, built from a parsed `TuneConfig` (the config layer only parses and
validates; what the tune job simulates with it is decided here). Every spec carries the base
run config's static simulation settings (sim.iterations, sim.joints, [options]): training,
validation and test simulate the same plant and solver."""

from __future__ import annotations

import dataclasses

from hoap2_mjx.config.run import DEFAULT_DT
from hoap2_mjx.config.tune import TuneConfig
from hoap2_mjx.sim.rollout import RolloutSpec


def train_spec(cfg: TuneConfig, dt: float = DEFAULT_DT) -> RolloutSpec:
    """Reverse mode over the training horizon: remat on, no recorded signals, the untaped prefix
    (objective.grad_from) and truncation windows (objective.window)."""
    return RolloutSpec(horizon=cfg.horizon(dt), record_every=0, remat=True, opts=cfg.run.options,
                       iterations=cfg.run.iterations, joints=cfg.run.joints,
                       grad_from=cfg.grad_from_steps(dt), window=cfg.window_steps(dt),
                       loss_cut=cfg.objective.cut_after_touchdown)


def forward_spec(cfg: TuneConfig, dt: float = DEFAULT_DT) -> RolloutSpec:
    """The training horizon and loss (its cut), forward only (baselines, zeroth order, rank)."""
    return dataclasses.replace(_forward(cfg, cfg.horizon(dt)), loss_cut=cfg.objective.cut_after_touchdown)


def heldout_spec(cfg: TuneConfig, dt: float = DEFAULT_DT) -> RolloutSpec:
    """The test split's rollouts (forward, heldout.duration)."""
    return _forward(cfg, cfg.heldout_horizon(dt))


def validation_spec(cfg: TuneConfig, dt: float = DEFAULT_DT) -> RolloutSpec:
    """Validation rollouts (forward, tau = 0); the test spec when the durations agree (one compile)."""
    return _forward(cfg, max(round(cfg.validation.duration / dt), 1))


def _forward(cfg: TuneConfig, horizon: int) -> RolloutSpec:
    """Forward only: the solve's iterations in MJX's while loop (RolloutSpec.solve_loop; the
    values of train_spec's scan)."""
    return RolloutSpec(horizon=horizon, record_every=0, remat=False, opts=cfg.run.options,
                       iterations=cfg.run.iterations, joints=cfg.run.joints, solve_loop="while")
