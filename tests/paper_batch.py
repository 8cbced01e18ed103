"""The closed-loop batch shared by test_rollout and test_rollout_outputs.

Five scenarios x 2.5 s through one compiled batched rollout per RolloutSpec (conftest's
`paper_batch` fixture; conftest.SHARED_UNITS keeps both modules in one worker). Each compile
costs ~36 s on 2 cores (trace + lower ~10 s, XLA at -O0 ~26 s) and each call ~12 s (measured
alone, batch 4), so both modules read their rows from the same call instead of compiling
their own.
"""

from __future__ import annotations

from hoap2_mjx.controller import params as P
from hoap2_mjx.controller import schedule as Sch
from hoap2_mjx.plant import bodies as B
from hoap2_mjx.plant import scenario as S
from hoap2_mjx.sim.engine import stack

FLAT, NO_DAMPING, PAPER, WEAK, POISONED = range(5)  # the rows of `inputs`
HORIZON = 2500  # steps of 1 ms: touchdown at ~0.76-0.79 s, the survivors settled by 2.5 s


def inputs():
    """(params, scenarios) of the shared batch, stacked: the paper's flat step, the obstacle
    without and with the damper, a torque-limited Webots robot that falls after the impact (the
    default authors' body, lighter, already falls before touchdown at 2 N m), and the obstacle
    with a NaN friction that poisons the solver (diverges)."""
    rows = ((Sch.paper_flat, S.Scenario(obstacle_height=0.0)),
            (Sch.paper_obstacle_nodamping, S.Scenario(obstacle_height=0.02)),
            (Sch.paper_obstacle, S.Scenario(obstacle_height=0.02)),
            (Sch.paper_obstacle, S.Scenario(obstacle_height=0.02, torque_limit=2.0,
                                             body_model=float(B.code("webots")))),
            (Sch.paper_obstacle, S.Scenario(obstacle_height=0.02, friction=float("nan"))))
    return stack([P.ControllerParams(schedule=s()) for s, _ in rows]), stack([sc for _, sc in rows])


