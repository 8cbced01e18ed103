"""Fingerprints of the rollout's lowered programs, to show that a refactor changed no op.

    python scripts/program_fingerprint.py > before.txt   # on the old code
    python scripts/program_fingerprint.py > after.txt    # on the new code; then diff them

Each line: a rollout spec, the length of its lowered StableHLO without debug info (no source
lines, no scope names) and its SHA-1. Equal lines mean the same program, op for op, so the same
results bitwise on any backend; the named scopes (`jobs/gpu_trace`'s stages) are counted
separately from the text with debug info. The specs cover every branch of the step: survival and
full outputs, cost cuts with a loss cut, recorded signals, truncation windows after grad_from,
after_fall and the nominal controller model. 20 steps each; a few minutes on a 2-core CPU.
"""

from __future__ import annotations

import collections
import hashlib
import re

from hoap2_mjx.controller.params import ControllerOptions, ControllerParams
from hoap2_mjx.plant import scenario as scen
from hoap2_mjx.sim import metrics
from hoap2_mjx.sim.engine import Engine
from hoap2_mjx.sim.rollout import RolloutSpec

SCOPES = r"(rollout_\w+|wbc_\w+|solve)"


def main() -> None:
    eng = Engine.get()
    base = dict(horizon=20, joints=eng.joints)
    specs = {
        "survival": RolloutSpec(**base, outputs="survival", solve_loop="while"),
        "full": RolloutSpec(**base),
        "full_cuts_loss": RolloutSpec(**base, cost_cuts=(0.01, 0.02), loss_cut=0.05),
        "record": RolloutSpec(**base, record_every=5),
        "window_gradfrom": RolloutSpec(**base, window=4, grad_from=6, remat=True),
        "after_fall": RolloutSpec(**base, after_fall=True),
        "nominal_ctrl": RolloutSpec(**base, opts=ControllerOptions(controller_model="nominal")),
    }
    args = ControllerParams(), scen.Scenario(), metrics.FallCriteria()
    for name, spec in specs.items():
        lowered = eng.single(spec).lower(*args)
        txt = lowered.as_text(debug_info=False)
        scopes = collections.Counter(re.findall(SCOPES, lowered.as_text(debug_info=True)))
        print(f"{name:16s} {len(txt):9d} {hashlib.sha1(txt.encode()).hexdigest()}  "
              + " ".join(f"{k}:{v}" for k, v in sorted(scopes.items())), flush=True)


if __name__ == "__main__":
    main()
