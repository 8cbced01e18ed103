"""The "welded" joint structure (issue 20 item 2): the authors' 20 joints, waist, wrists and
neck welded at the stand pose instead of PD-held, against the "held" MJCF and MuJoCo C.

Ground truth: MuJoCo C (float64) on both compiled models. Welding a hinge at its zero angle
(the `stand` keyframe's, 0 for all five) moves nothing, so at the stand pose every body frame,
mass and inertia is the held model's, and the welded mass matrix is the held one restricted to
the kept dofs (the kinetic energy of motions with the held dofs still): equal to float64
rounding. The authors' total mass: shared/hoap2/authors_model.yaml (as tests/test_bodies.py).
The controller tick and the rollout run float32 (MJX).
"""

from __future__ import annotations

import dataclasses
import functools
import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from hoap2_mjx import config
from hoap2_mjx.controller import params as P
from hoap2_mjx.controller import schedule, wbc
from hoap2_mjx.jobs import fidelity
from hoap2_mjx.plant import bodies, dynamics, model
from hoap2_mjx.plant import scenario as S
from hoap2_mjx.sim import rollout
from hoap2_mjx.sim.engine import Engine, stack

EXACT_TOL = 1e-9  # float64 MuJoCo C quantities that welding must leave unchanged
AUTHORS_TOTAL_MASS = 6.2431648  # kg, authors_model.yaml summary.total_mass_kg
MASS_TOL = 1e-6  # kg: the YAML's digits
HANDS_MIN = 2 * bodies.MOVING_MIN_MASS  # the held model's two hands at MuJoCo's minimum mass
F32_MASS_RTOL = 1e-6  # the float32 table against MuJoCo C's float64 masses
# one control tick at rest at the stand pose: the held model's hold level asks θ̈ = 0 of the
# five held joints (their PD error is 0), so its joint accelerations and torques on the other 20
# are the welded model's up to float32 rounding and the damped solves' λ (the levels' ‖J‖_F
# differ by the held joints' columns): relative to the largest entry
TICK_REL_TOL = 1e-4


@pytest.fixture(scope="module")
def held():
    return model.load()


@pytest.fixture(scope="module")
def welded():
    return model.load(joints="welded")


def _at_stand(m):
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("stand").id)
    mujoco.mj_forward(m, d)
    return d


def _hinges(m):
    return [m.joint(j).name for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]


def test_welded_model_has_20_joints_and_motors(held, welded):
    assert (held.nv, held.nu) == (31, 25)
    assert welded.nv == 31 - 5 and welded.nq == 32 - 5 and welded.nu == 20
    assert _hinges(welded) == [n for n in _hinges(held) if n not in model.HELD_JOINTS]
    assert [welded.actuator(k).name for k in range(welded.nu)] == _hinges(welded)
    assert welded.nbody == held.nbody  # the welded joints' bodies stay
    # the keyframe lost exactly the five entries (all 0 in the held keyframe)
    key_h, key_w = held.key("stand").qpos, welded.key("stand").qpos
    drop = [held.joint(n).qposadr[0] for n in model.HELD_JOINTS]
    np.testing.assert_array_equal(key_h[drop], 0.0)
    np.testing.assert_array_equal(np.delete(key_h, drop), key_w)
    assert model.joints_of(held) == "held" and model.joints_of(welded) == "welded"


def test_welding_moves_no_mass(held, welded):
    """Total mass, the stand CoM and every body's frame, COM and inertia: the held model's."""
    dh, dw = _at_stand(held), _at_stand(welded)
    assert abs(welded.body_mass.sum() - held.body_mass.sum()) < EXACT_TOL
    np.testing.assert_allclose(dw.subtree_com[1], dh.subtree_com[1], atol=EXACT_TOL)
    np.testing.assert_allclose(welded.body_mass, held.body_mass, atol=EXACT_TOL)
    np.testing.assert_allclose(welded.body_inertia, held.body_inertia, atol=EXACT_TOL)
    np.testing.assert_allclose(dw.xipos, dh.xipos, atol=EXACT_TOL)
    np.testing.assert_allclose(dw.ximat, dh.ximat, atol=EXACT_TOL)
    np.testing.assert_allclose(dw.site_xpos, dh.site_xpos, atol=EXACT_TOL)


def test_welded_mass_matrix_is_the_held_one_on_the_kept_dofs(held, welded):
    dh, dw = _at_stand(held), _at_stand(welded)
    Mh, Mw = np.zeros((held.nv, held.nv)), np.zeros((welded.nv, welded.nv))
    mujoco.mj_fullM(held, dh, Mh)
    mujoco.mj_fullM(welded, dw, Mw)
    keep = np.setdiff1d(np.arange(held.nv), [held.joint(n).dofadr[0] for n in model.HELD_JOINTS])
    np.testing.assert_allclose(Mw, Mh[np.ix_(keep, keep)], atol=EXACT_TOL)
    np.testing.assert_allclose(dw.qfrc_bias, dh.qfrc_bias[keep], atol=EXACT_TOL)  # gravity at rest


def test_welded_index_has_no_held_joints_and_the_same_limb_joints(held, welded):
    ih, iw = model.index(held), model.index(welded)
    assert (ih.joints, iw.joints) == ("held", "welded")
    assert iw.held_joints.shape == (0,) and len(ih.held_joints) == 5
    assert (iw.nq, iw.nv, iw.nu) == (27, 26, 20) and iw.joint_qadr.shape == (20,)
    nh, nw = np.array(_hinges(held)), np.array(_hinges(welded))
    np.testing.assert_array_equal(nw[iw.leg_joints], nh[ih.leg_joints])
    np.testing.assert_array_equal(nw[iw.arm_joints], nh[ih.arm_joints])
    # the index arrays address the same joints in qpos / qvel
    for k, name in enumerate(nw):
        assert iw.joint_qadr[k] == welded.joint(name).qposadr[0]
        assert iw.joint_dadr[k] == welded.joint(name).dofadr[0]
    assert set(iw.joint_group.tolist()) == {0, 1}  # no torso joints (waist, neck) left
    np.testing.assert_array_equal(iw.stand_qpos, welded.key("stand").qpos)
    # a body-model table of the other tree is refused, naming the mismatch
    with pytest.raises(ValueError, match="another tree"):
        model.index(welded, model.spec)


def test_body_models_table_builds_for_the_welded_tree(welded):
    tab = model.index(welded).body_models
    assert tab.fields["dof_invweight0"].shape == (len(bodies.BODY_MODELS), welded.nv)
    assert tab.fields["actuator_acc0"].shape == (len(bodies.BODY_MODELS), welded.nu)
    factory = functools.partial(model.spec, joints="welded")
    k = bodies.code("authors_as_run")
    as_run = bodies.compile_set(factory, "authors_as_run")  # MuJoCo C, float64
    assert as_run.nv == welded.nv
    assert abs(as_run.body_mass.sum() - AUTHORS_TOTAL_MASS) < MASS_TOL + HANDS_MIN
    hands = [as_run.body(f"{s}_hand").id for s in "lr"]
    np.testing.assert_array_equal(as_run.body_mass[hands], 0.0)  # welded: no minimum needed
    np.testing.assert_allclose(tab.fields["body_mass"][k], as_run.body_mass, rtol=F32_MASS_RTOL)
    assert abs(float(np.sum(tab.fields["body_mass"][k], dtype=np.float64)) - AUTHORS_TOTAL_MASS) \
        < MASS_TOL + HANDS_MIN


def _tick(m: mujoco.MjModel):
    """One jitted control tick at rest at the stand pose (t = 0.3 s, double support), default
    scenario: the command's joint accelerations and torques."""
    idx, mx, tables = model.index(m), model.put(m), dynamics.body_tables(m)
    prm, sc = P.ControllerParams(), S.Scenario()

    @jax.jit
    def f():
        heel = wbc.landing_heel_x(rollout.nominal_state(mx, idx), idx, prm.step)
        plant = S.apply_scenario(mx, sc, idx, heel)
        plan = wbc.make_plan(plant, rollout.nominal_state(plant, idx), idx, prm, tables)
        d = mjx.make_data(plant).replace(qpos=jnp.asarray(idx.stand_qpos, jnp.float32), time=0.3)
        d = mjx.fwd_velocity(plant, mjx.fwd_position(plant, d))
        cmd = wbc.control(plant, d, idx, tables, prm, plan, jnp.float32(0.0),
                          jnp.float32(schedule.NO_TOUCHDOWN), P.ControllerOptions())
        return cmd.qacc_M, cmd.tau_raw

    return idx, jax.tree.map(np.asarray, f())


def test_controller_tick_on_welded_is_the_held_tick_with_the_hold_met(held, welded):
    """At rest at the stand pose the held model's hold level asks θ̈ = 0 of the five joints: the
    welded controller (no hold level) commands the same accelerations and torques on the other
    20 joints, and a finite, full-size command."""
    ih, (qh, tau_h) = _tick(held)
    iw, (qw, tau_w) = _tick(welded)
    assert qw.shape == (26,) and tau_w.shape == (20,)
    assert np.all(np.isfinite(qw)) and np.all(np.isfinite(tau_w))
    np.testing.assert_allclose(qh[6:][ih.held_joints], 0.0, atol=TICK_REL_TOL * np.abs(qh).max())
    kept = np.setdiff1d(np.arange(25), ih.held_joints)
    np.testing.assert_allclose(qw[:6], qh[:6], atol=TICK_REL_TOL * np.abs(qh).max())
    np.testing.assert_allclose(qw[6:], qh[6:][kept], atol=TICK_REL_TOL * np.abs(qh).max())
    np.testing.assert_allclose(tau_w, tau_h[kept], atol=TICK_REL_TOL * np.abs(tau_h).max())


def test_closed_loop_rollout_on_the_welded_engine():
    """paper_obstacle with sim.joints = "welded", 300 steps (the CoM pre-shift), through the
    engine (Engine.get(cfg.joints)) and the chunk evaluator, batch 2: finite, upright. The spec,
    chunk size and fall criteria are test_sweep's full-output tiny sweep's, whose compiled
    function this reuses (conftest.SHARED_UNITS: the same worker, after test_sweep)."""
    from hoap2_mjx.sim import batch

    base = config.load_config("paper_obstacle").to_dict()
    cfg = config.parse_config({**base, "sim": {**base["sim"], "joints": "welded", "duration": 0.3,
                                               "record_every": 1}})
    eng = Engine.get(cfg.joints)
    assert eng is Engine.get("welded") and eng is not Engine.get("held") and eng.idx.nv == 26
    spec = dataclasses.replace(cfg.spec(eng.dt), record_every=0)
    assert spec.horizon == 300 and spec.joints == "welded" and spec.outputs == "full"
    met = batch.evaluator(spec, cfg.fall, eng)(stack([cfg.params] * 2), stack([cfg.scenario] * 2))
    assert not met["fallen"].any() and not met["diverged"].any()
    for k, v in met.items():
        if k not in ("t_fall", "contact_height") and v.dtype.kind == "f":  # NaN while upright / before contact
            assert np.all(np.isfinite(v)), k
    assert (met["min_cop_margin"] > 0).all()  # the CoP stayed inside the support polygon
    assert (met["final_dcm_margin"] > 0).all()
    # a held spec on the welded engine is refused before anything is traced
    with pytest.raises(ValueError, match="Engine.get"):
        eng.batched(dataclasses.replace(spec, joints="held"))


def test_sim_joints_is_a_validated_static_option():
    assert config.default_config().joints == "welded"  # the run default: the authors' 20 joints
    cfg = config.parse_config({"sim": {"joints": "welded"}})
    assert cfg.joints == "welded" and cfg.spec().joints == "welded"
    assert cfg.to_dict()["sim"]["joints"] == "welded"
    assert config.RunConfig.from_dict(cfg.to_dict()).joints == "welded"
    with pytest.raises(config.ConfigError, match=r"'sim\.joints'.*'held' or 'welded'"):
        config.parse_config({"sim": {"joints": "bogus"}}, "bogus.toml")
    with pytest.raises(ValueError, match="unknown joint structure 'bogus'"):
        model.load(joints="bogus")


def test_one_default_joint_structure():
    """One default (model.DEFAULT_JOINTS) read by the run config, the rollout spec, the engine
    and the commands; only the MJCF file as written (load() with no structure) has 25 hinges."""
    import inspect

    from hoap2_mjx import cli
    from hoap2_mjx.sim.engine import Engine
    from hoap2_mjx.sim.rollout import RolloutSpec

    d = model.DEFAULT_JOINTS
    assert d == "welded" == config.default_config().joints == RolloutSpec().joints
    assert inspect.signature(Engine.get).parameters["joints"].default == d
    assert next(p.default for p in cli.model_cmd.params if p.name == "joints") == d
    assert model.joints_of(model.load()) == model.MJCF_JOINTS == "held"


def test_fidelity_joints_held_variant_groups_apart():
    study = fidelity.load_study("fidelity")
    v = {x.name: x for x in study.variants}
    assert v["joints_held"].cfg.joints == "held" and v["default"].cfg.joints == "welded"
    assert v["joints_held"].static_key() != v["default"].static_key()
    assert v["joints_held"].cfg.spec().joints == "held"


def test_model_command_summarises_the_welded_structure(tmp_path):
    """`hoap2-mjx model --joints welded`: 26 dofs, 20 motors, the held model's mass and stand CoM
    height (summary.json is written before the snapshot, which may be unavailable here)."""
    from click.testing import CliRunner

    from hoap2_mjx import cli

    r = CliRunner().invoke(cli.main, ["model", "--joints", "welded", "--out", str(tmp_path),
                                      "--width", "16", "--height", "16"])
    assert r.exit_code in (0, cli.EXIT_RENDER_UNAVAILABLE), r.output
    s = json.loads((tmp_path / "summary.json").read_text())
    held = model.summary(model.load())
    assert (s["joints"], s["dof_total"], s["actuated_hinges"]) == ("welded", 26, 20)
    assert held["joints"] == "held"
    assert abs(s["total_mass_kg"] - held["total_mass_kg"]) < EXACT_TOL
    assert abs(s["com_height_stand_m"] - held["com_height_stand_m"]) < EXACT_TOL
    r = CliRunner().invoke(cli.main, ["model", "--joints", "bogus", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "'bogus' is not one of 'held', 'welded'" in r.output
