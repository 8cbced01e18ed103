"""The tunable fields of the gain schedule: which `GainSchedule` fields tuning may move, within
which default bounds, which it moves by default, and which act before the latched touchdown.

Host-side data only (no JAX). The tune-file parser (`config.tune`) reads [params] against this
table; the tuner (`jobs.tune.params`) maps each field to u through its bounds.
"""

from __future__ import annotations

import dataclasses

# Default bounds of the tunable schedule fields, in each field's unit (docs/config_reference.md;
# a config may give its own, inside the physical constraints of config.CONSTRAINTS).
DEFAULT_BOUNDS: dict[str, tuple[float, float]] = {
    "D_omega": (0.0, 300.0),
    "damper_axis_x": (0.0, 2.0),
    "damper_axis_y": (0.0, 2.0),
    "damper_axis_z": (0.0, 2.0),
    "impact_gating": (0.0, 1.0),
    "impact_speed_center": (0.05, 1.0),
    "impact_speed_width": (0.01, 0.3),
    "damper_delay": (0.0, 0.05),
    "damper_duration": (0.005, 0.2),
    "K_X_impact": (0.5, 100.0),
    "K_oB_impact": (1.0, 300.0),
    "K_wB_impact": (1.0, 300.0),
    "recovery_duration": (0.1, 1.0),
    "impact_duration": (0.0, 0.1),
    "D_theta": (0.0, 300.0),
    "late_descent_speed": (0.0, 0.5),
    "late_descent_depth": (0.0, 0.1),
    "approach_lead": (0.0, 0.9),
    "approach_delay": (0.0, 0.9),
    "approach_descent_gating": (0.0, 1.0),
    "approach_descent_center": (0.06, 0.16),
    "approach_descent_width": (0.001, 0.02),
    "rise_cap": (0.0, 0.25),
    "height_gating": (0.0, 1.0),
    "contact_height_center": (-0.01, 0.03),
    "contact_height_width": (0.001, 0.01),
    "soft_damper_duration": (0.0, 0.06),
    "window_impact_gating": (0.0, 1.0),
    "window_impact_center": (0.3, 1.6),
    "window_impact_width": (0.02, 0.3),
}
NOT_TUNABLE = ("tau",)  # the gate temperature is set by the tune config, not learnt
# tunable, but only when a tune file's [params] names them (ParamSpec.default leaves them out)
NOT_DEFAULT_TUNED = ("impact_duration", "D_theta", "damper_axis_x", "damper_axis_y", "damper_axis_z",
                     "impact_gating", "impact_speed_center", "impact_speed_width", "late_descent_speed",
                     "late_descent_depth", "approach_lead", "approach_delay", "approach_descent_gating",
                     "approach_descent_center", "approach_descent_width", "rise_cap", "height_gating",
                     "contact_height_center", "contact_height_width", "soft_damper_duration",
                     "window_impact_gating", "window_impact_center", "window_impact_width")
# Schedule fields that act before the latched touchdown (schedule.gains_at: the pre-touchdown
# phase; D_theta: the null-space joint damping ξ = −D_θ θ̇ of eq. 30 in every phase). All other
# fields enter through the touchdown gate γ_td or the damper window, both exactly 0 with zero
# gradient before the latch (t_td = NO_TOUCHDOWN): objective.grad_from > 0 refuses these.
PRE_TOUCHDOWN_FIELDS = ("K_X_pre", "K_oB_stiff", "K_wB_stiff", "t_compliant", "K_oB_swing", "K_wB_swing",
                        "D_theta", "late_descent_speed", "late_descent_depth", "approach_lead",
                        "approach_delay", "approach_descent_gating", "approach_descent_center",
                        "approach_descent_width", "rise_cap")


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """Which schedule fields are tuned, with their bounds: ((name, lo, hi), ...), in order."""

    entries: tuple[tuple[str, float, float], ...]

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for n, _, _ in self.entries)

    @property
    def bounds(self) -> dict[str, tuple[float, float]]:
        return {n: (lo, hi) for n, lo, hi in self.entries}

    @classmethod
    def default(cls) -> "ParamSpec":
        """The paper's post-impact fields (no per-axis factors, no impact gate, no
        impact_duration, no D_theta): the tune file's [params] adds the others."""
        return cls(tuple((n, lo, hi) for n, (lo, hi) in DEFAULT_BOUNDS.items()
                         if n not in NOT_DEFAULT_TUNED))
