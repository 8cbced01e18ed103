"""A rollout's result does not depend on the batch it is computed in (CPU): XLA's YNNPACK
fusions are off (hoap2_mjx.xla_flags), and a sweep cell agrees with `simulate` of its config."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
from mujoco.mjx._src import math as mjx_math

from hoap2_mjx import xla_flags
from hoap2_mjx.sim.metrics import FallCriteria


def test_the_package_turns_off_the_batch_size_dependent_fusions():
    assert xla_flags.BATCH_INVARIANT_CPU in os.environ["XLA_FLAGS"]
    assert xla_flags.apply() is False  # already there: never added twice


def test_a_vmapped_body_rotation_is_bitwise_the_same_in_any_batch():
    """`mjx math.rotate` (the body COM frames of mjx.kinematics) over 27 bodies: with YNNPACK's
    fusion it rounded differently from batch 64 on (1.8e-7 at 64, measured); without, one row
    is bitwise the same at every batch size."""
    rng = np.random.default_rng(0)
    q = rng.normal(size=(27, 4)).astype(np.float32)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    v = rng.normal(size=(27, 3)).astype(np.float32)
    f = jax.jit(jax.vmap(jax.vmap(mjx_math.rotate)))
    row = {b: np.asarray(f(jnp.broadcast_to(v, (b, 27, 3)), jnp.broadcast_to(q, (b, 27, 4))))[0]
           for b in (16, 32, 64, 128)}
    for b in (32, 64, 128):
        np.testing.assert_array_equal(row[b], row[16], err_msg=f"batch {b}")


# A cell alone (simulate: the unbatched full rollout with signals) and in a sweep chunk run the
# same equations in programs XLA compiles differently; with the YNNPACK fusions off they agree to
# float32 rounding before the impact and to the first contact's step after it (measured on the
# default sweep's first 4 cells: impact speed 1.3e-6 m/s apart, the same t_td, cause and
# survival; peak |l_C| of a falling cell up to 0.8 kg m²/s apart). Rounding grows after contact;
# a knife-edge cell (see replicas) can still end differently, which is why a map's cells are
# survival probabilities over replicas. The fall and the impact of the paper's cells here are
# far from an edge at 1.0 s; the settle check at the end is not: 0.2 s after the flat cell's
# touchdown its CoM speed is at the 0.05 m/s bound (0.039 in the sweep, 0.051 alone, on a Zen 5
# CPU at XLA -O0; 0.2 s of post-contact rounding growth). Its survival bit is compared only
# where both speeds are clear of the bound by the speeds' measured spread.
SETTLE_SPEED_ATOL = 0.02  # m/s: final CoM speed, sweep cell vs simulate (measured 0.013 apart)
FINAL_SPEED = FallCriteria().final_speed  # m/s: the settle bound (0.05)
CELL_VS_SIMULATE_RTOL = {"impact_speed": 1e-4, "peak_lC_pre": 1e-4, "peak_lC": 1e-2}
CELL = {"name": "cell", "base": "paper_obstacle", "chunk_size": 2, "duration": 1.0,
        "axes": {"scenario.obstacle_height": [0.0, 0.02], "controller.step.descent": [0.09]},
        "schedules": {"paper": {"preset": "paper_obstacle"}}}


def test_sweep_cell_equals_simulate_through_the_impact():
    import dataclasses

    from hoap2_mjx.jobs import simulate, sweep
    from hoap2_mjx.sim import batch

    sw = sweep.parse_sweep(CELL, "cell.toml")
    eng = sweep.Engine.get(sw.base.joints)
    cells = batch.evaluate(sweep.chunk_function(sw, eng), lambda ids: sweep.cell_inputs(sw, ids),
                           sw.n_cells, sw.chunk_size)
    settle_decided = 0
    for i, h in enumerate(sw.axes[0].values):
        cfg = dataclasses.replace(sw.base, scenario=dataclasses.replace(sw.base.scenario, obstacle_height=h))
        met, _ = simulate.run(cfg, eng)
        assert float(met["t_td"]) == float(cells["t_td"][i]) and bool(met["touched"]), h
        for k in ("fallen", "impact_on_obstacle", "impact_side"):
            assert int(met[k]) == int(cells[k][i]), (h, k)
        # the end-of-run settle check (CoM speed < final_speed) decides survived / cause /
        # fall_mode of a cell that did not fall; it is compared where the speed is clear of it
        v, v_cell = float(met["final_com_speed"]), float(cells["final_com_speed"][i])
        assert abs(v - v_cell) < SETTLE_SPEED_ATOL, (h, v, v_cell)
        if min(abs(v - FINAL_SPEED), abs(v_cell - FINAL_SPEED)) > SETTLE_SPEED_ATOL:
            settle_decided += 1
            for k in ("survived", "cause", "fall_mode"):
                assert int(met[k]) == int(cells[k][i]), (h, k)
        for k, rtol in CELL_VS_SIMULATE_RTOL.items():
            np.testing.assert_allclose(float(met[k]), float(cells[k][i]), rtol=rtol, err_msg=f"{h} {k}")
    assert settle_decided >= 1  # at least one cell's survival bit is compared
