"""Model facts, standing in MuJoCo C, MJX vs MuJoCo C, and contact pruning."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from hoap2_mjx.config.run import RunConfig
from hoap2_mjx.plant import physics
from hoap2_mjx.sim.rollout import RolloutSpec

MASS_KG = 7.16  # shared/hoap2: sum of the 28 Webots masses = 7.1599 kg
MASS_TOL = 0.05
MAX_PENETRATION = 1e-3  # m, after settling (issue 2)
# MJX (float32) vs MuJoCo C (float64) over 100 steps of the same PD hold, same solver settings:
# float32 rounding of ~1e-7 per step accumulates to a few 1e-7 m / rad (seen 4.5e-7).
QPOS_MJX_VS_C_TOL = 1e-5


def _pd(idx, qpos, qvel, kp=100.0, kd=0.5):
    """Simple joint PD hold about the stand pose (torques, N m)."""
    q0 = idx.stand_qpos[idx.joint_qadr]
    return kp * (q0 - qpos[idx.joint_qadr]) - kd * qvel[idx.joint_dadr]


def test_model_facts(mj_model, idx):
    hinges = [j for j in range(mj_model.njnt) if mj_model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    assert len(hinges) == 25 and mj_model.nu == 25
    assert mj_model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE and mj_model.nv == 31
    assert abs(mj_model.body_mass.sum() - MASS_KG) < MASS_TOL
    # each actuator drives one hinge, torque-limited
    assert set(mj_model.actuator_trnid[:, 0]) == set(hinges)
    assert np.all(mj_model.actuator_ctrllimited) and np.all(idx.torque_limit > 0)
    # one solver default: the MJCF's iterations are the rollout's and the run config's
    assert mj_model.opt.iterations == physics.SOLVER_ITERATIONS == RolloutSpec().iterations == RunConfig().iterations
    assert mj_model.opt.timestep <= 0.002
    assert mj_model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP


def test_stand_keyframe_feet_flat_and_com_height(mj_model, idx):
    d = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, d, mj_model.key("stand").id)
    mujoco.mj_forward(mj_model, d)
    assert 0.24 <= d.subtree_com[idx.torso_body][2] <= 0.26
    sole_z = d.geom_xpos[idx.sole_geoms.ravel(), 2] - mj_model.geom_size[idx.sole_geoms.ravel(), 0]
    np.testing.assert_allclose(sole_z, 0.0, atol=1e-6)  # all 8 sphere bottoms on the floor
    np.testing.assert_allclose(d.site_xmat[idx.sole_site].reshape(2, 3, 3)[:, 2, 2], 1.0, atol=1e-9)


def test_stands_for_2s_under_pd_hold(mj_model, idx):
    d = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, d, mj_model.key("stand").id)
    z0 = d.qpos[2]
    for _ in range(int(2.0 / mj_model.opt.timestep)):
        d.ctrl[:] = _pd(idx, d.qpos, d.qvel)
        mujoco.mj_step(mj_model, d)
    tilt = 2 * np.degrees(np.arccos(np.clip(abs(d.qpos[3]), 0, 1)))
    assert d.qpos[2] > z0 - 0.005, "torso sank"
    assert tilt < 5.0, "torso tilted"
    assert d.ncon == 8  # all sole spheres on the floor
    assert min(d.contact[k].dist for k in range(d.ncon)) > -MAX_PENETRATION
    # the light PD (no gravity compensation) leaves a slow, decaying sway: seen 0.065 at 2 s
    assert np.linalg.norm(d.qvel) < 0.1


def test_only_sole_contacts_possible(mj_model, idx):
    """Torso, arms and head pushed into the floor (robot lying on its back) produce no contact."""
    d = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, d, mj_model.key("stand").id)
    d.qpos[2] = 0.02  # waist 2 cm above the floor ...
    d.qpos[3:7] = [np.cos(np.pi / 4), 0, -np.sin(np.pi / 4), 0]  # ... pitched 90 deg backwards
    mujoco.mj_forward(mj_model, d)
    body_geoms = [g for g in range(mj_model.ngeom) if mj_model.geom_bodyid[g] > 0
                  and g not in idx.sole_geoms.ravel()]
    # these geoms do penetrate the floor plane ...
    assert any(d.geom_xpos[g, 2] < 0 for g in body_geoms)
    # ... and still no contact involves anything but a sole sphere
    sole = set(idx.sole_geoms.ravel())
    for k in range(d.ncon):
        assert d.contact[k].geom1 in sole or d.contact[k].geom2 in sole
    assert all(mj_model.geom_contype[g] == 0 and mj_model.geom_conaffinity[g] == 0
               for g in range(mj_model.ngeom))


def test_mjx_matches_mujoco_c_first_100_steps(mj_model, mx, idx):
    d = mujoco.MjData(mj_model)
    mujoco.mj_resetDataKeyframe(mj_model, d, mj_model.key("stand").id)
    dx = mjx.put_data(mj_model, d)

    def body(dx, _):
        dx = mjx.step(mx, dx.replace(ctrl=_pd(idx, dx.qpos, dx.qvel)))
        return dx, dx.qpos

    _, qpos_x = jax.jit(lambda dx: jax.lax.scan(body, dx, None, length=100))(dx)
    qpos_c = []
    for _ in range(100):
        d.ctrl[:] = _pd(idx, d.qpos, d.qvel)
        mujoco.mj_step(mj_model, d)
        qpos_c.append(d.qpos.copy())
    np.testing.assert_allclose(np.asarray(qpos_x), np.array(qpos_c), atol=QPOS_MJX_VS_C_TOL)
    assert jnp.all(jnp.isfinite(qpos_x))
