"""The paper's future work: a step down of unknown depth (obstacle_height < 0) and what the
controller knows at contact (the contact-height input and the damper's height gate, the late
descent). Geometry and the pure responses against their definitions; one batched rollout (4
cases, 1 s, survival outputs) against the physics: the landing floor is where the sole stops.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from hoap2_mjx.config import load_config
from hoap2_mjx.controller import schedule, swing
from hoap2_mjx.plant import scenario as scen
from hoap2_mjx.sim import rollout
from hoap2_mjx.sim.cases import Cases
from hoap2_mjx.sim.engine import Engine, to_numpy

DEPTH = -0.02  # m: the step down of the rollout cases
LATE_SPEED = 0.3  # m/s
# the sole site is on the sole plane, 5 mm spheres below it touch first: the sole's height at its
# first contact is the floor's to within the sphere's penetration and the last step's travel
CONTACT_HEIGHT_ATOL = 0.004  # m
# a batch row's last bits depend on its position in a small batch (docs/findings.md, "How far a
# map's cell can be trusted"): seen 1.6e-6 relative in contact_height between two such rows
ROW_RTOL = 1e-4


def test_a_step_down_lowers_the_landing_floor_and_ends_the_upper_level_at_the_edge():
    heel = 0.2
    sc = scen.Scenario(obstacle_height=DEPTH, obstacle_offset=-0.01)
    assert bool(scen.has_step_down(sc)) and not bool(scen.has_obstacle(sc))
    assert float(scen.landing_floor_z(sc)) == pytest.approx(DEPTH)
    centre, half = (np.asarray(x) for x in scen.obstacle_box(sc, heel))
    edge = heel - 0.01
    assert centre[0] + half[0] == pytest.approx(edge, abs=1e-6)  # the upper level ends at the edge
    assert centre[2] + half[2] == pytest.approx(0.0, abs=1e-7)  # its top is the stance floor
    assert centre[0] - half[0] < 0.0  # ... and reaches under the right foot's start
    g = np.asarray(scen.ground_height(sc, heel, jnp.array([[edge - 0.05, -0.05], [edge + 0.05, -0.05]])))
    np.testing.assert_allclose(g, [0.0, DEPTH], atol=1e-7)
    # flat ground and an obstacle leave the landing floor where the floor is
    for h in (0.0, 0.02):
        assert float(scen.landing_floor_z(scen.Scenario(obstacle_height=h))) == 0.0


def test_late_descent_is_off_bitwise_and_descends_at_its_speed_until_its_depth():
    p, v = jnp.array([0.2, -0.04, 0.01]), jnp.array([0.0, 0.0, -0.1])
    p0, v0 = swing.late_descent(p, v, 0.9, 0.8, 0.0, 0.05)
    np.testing.assert_array_equal(p0, p) and np.testing.assert_array_equal(v0, v)
    before = swing.late_descent(p, v, 0.79, 0.8, LATE_SPEED, 0.05)
    np.testing.assert_array_equal(before[0], p)
    p1, v1 = swing.late_descent(p, v, 0.85, 0.8, LATE_SPEED, 0.05)
    assert float(p1[2]) == pytest.approx(0.01 - LATE_SPEED * 0.05, abs=1e-7)
    assert float(v1[2]) == pytest.approx(-0.1 - LATE_SPEED)
    p2, v2 = swing.late_descent(p, v, 1.2, 0.8, LATE_SPEED, 0.05)  # past the depth: it rests there
    assert float(p2[2]) == pytest.approx(0.01 - 0.05, abs=1e-7) and float(v2[2]) == pytest.approx(-0.1)
    np.testing.assert_array_equal(p2[:2], p[:2])


def test_contact_height_gate_is_off_bitwise_and_a_sigmoid_of_the_contact_height():
    """The gate scales the RAA level (the damper removed where it is closed), never D_ω."""
    sc = schedule.GainSchedule()
    t, t_td = 0.77, 0.76  # inside the 30 ms window
    for dz in (0.0, 0.02, -0.02):
        g, g0 = schedule.gains_at(sc, t, t_td, 0.5, dz), schedule.gains_at(sc, t, t_td, 0.5)
        np.testing.assert_array_equal(np.asarray(g.raa_gate), np.asarray(g0.raa_gate))
        np.testing.assert_array_equal(np.asarray(g.D_omega), np.asarray(g0.D_omega))
    on = dataclasses.replace(sc, height_gating=1.0, contact_height_center=0.005, contact_height_width=0.002)
    for dz in (-0.02, 0.0, 0.005, 0.02):
        g = schedule.gains_at(on, t, t_td, 0.5, dz)
        want = float(g0.raa_gate) / (1.0 + np.exp(-(dz - 0.005) / 0.002))
        assert float(g.raa_gate) == pytest.approx(want, rel=1e-5, abs=1e-7)
        np.testing.assert_array_equal(np.asarray(g.D_omega), np.asarray(g0.D_omega))


def test_window_impact_schedule_is_off_bitwise_and_sets_the_window_by_the_impact_speed():
    """Off (α_w = 0, whatever Δ_s): the paper's window after every impact, bitwise. On: Δ(v_td) =
    Δ + α_w (1 − σ((v_td − v_w)/w_w)) (Δ_s − Δ), so the window closes Δ_s after a soft impact and
    Δ after a hard one; D_ω is never touched."""
    sc = schedule.GainSchedule()
    t_td = 0.76
    off = dataclasses.replace(sc, soft_damper_duration=0.01, window_impact_center=1.0)
    for v in (0.2, 1.0, 1.6):
        for t in (0.765, 0.775, 0.789):
            g, g0 = schedule.gains_at(off, t, t_td, v), schedule.gains_at(sc, t, t_td, v)
            np.testing.assert_array_equal(np.asarray(g.raa_gate), np.asarray(g0.raa_gate))
            np.testing.assert_array_equal(np.asarray(g.D_omega), np.asarray(g0.D_omega))
        assert float(schedule.damper_duration_at(off, v)) == float(np.float32(sc.damper_duration))
    on = dataclasses.replace(off, window_impact_gating=1.0, window_impact_width=0.1)
    for v in (0.2, 1.0, 1.6):
        soft = 1.0 - 1.0 / (1.0 + np.exp(-(v - 1.0) / 0.1))
        want = 0.03 + soft * (0.01 - 0.03)
        assert float(schedule.damper_duration_at(on, v)) == pytest.approx(want, rel=1e-6)
    # exact step (w_w = 0): a soft impact closes the window after Δ_s, a hard one after Δ
    step = dataclasses.replace(on, window_impact_width=0.0)
    for v, closes in ((0.5, 0.01), (1.2, 0.03)):
        assert float(schedule.gains_at(step, t_td + closes - 0.002, t_td, v).raa_gate) == 1.0
        assert float(schedule.gains_at(step, t_td + closes + 0.002, t_td, v).raa_gate) == 0.0
        np.testing.assert_array_equal(np.asarray(schedule.gains_at(step, t_td + 0.005, t_td, v).D_omega),
                                      np.asarray(schedule.gains_at(sc, t_td + 0.005, t_td, v).D_omega))


@pytest.fixture(scope="module")
def step_runs():
    cfg = load_config("paper_obstacle")
    eng = Engine.get(cfg.joints)
    spec = rollout.RolloutSpec(horizon=1000, outputs="survival", opts=cfg.options, iterations=cfg.iterations,
                               joints=cfg.joints)
    H = np.array([DEPTH, DEPTH, 0.02, 0.02], np.float32)
    V = np.array([0.0, LATE_SPEED, 0.0, LATE_SPEED], np.float32)
    p, sc = Cases({"scenario.obstacle_height": H, "controller.schedule.late_descent_speed": V}).inputs(cfg.params, cfg.scenario)
    return cfg, to_numpy(eng.batched(spec)(p, sc, cfg.fall))


def test_the_papers_controller_misses_a_step_down_and_the_late_descent_finds_it(step_runs):
    """The paper's swing rests at the planned height: nothing touches the lower floor before the
    timed switch. With the late descent the sole meets the floor |h| below the plan (the contact
    height the controller latches), at about the descent speed, and the detector latches it."""
    cfg, m = step_runs
    t_end = float(cfg.params.step.t_start + cfg.params.step.duration)
    assert bool(m["timed_switch"][0]) and float(m["t_td"][0]) > t_end
    assert not bool(m["timed_switch"][1]) and t_end < float(m["t_td"][1]) < t_end + abs(DEPTH) / LATE_SPEED + 0.05
    assert float(m["contact_height"][1]) == pytest.approx(DEPTH, abs=CONTACT_HEIGHT_ATOL)
    assert float(m["impact_speed"][1]) < 1.5 * LATE_SPEED
    # on an obstacle the contact comes before the planned end: the late descent never acts (two
    # rows of one batch: equal up to the float rounding of their position in it)
    for k in m:
        if m[k].dtype.kind == "f":
            np.testing.assert_allclose(m[k][2], m[k][3], rtol=ROW_RTOL, atol=1e-9, err_msg=k)
        else:
            np.testing.assert_array_equal(m[k][2], m[k][3], err_msg=k)
    assert float(m["contact_height"][2]) == pytest.approx(0.02, abs=CONTACT_HEIGHT_ATOL)
