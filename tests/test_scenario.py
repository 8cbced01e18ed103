"""Scenarios as batched mjx.Model arrays: one compiled function, per-world obstacle heights."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from hoap2_mjx.plant import scenario as S

HEIGHTS = np.array([0.0, 0.01, 0.02, 0.04], np.float32)
DIST_TOL = 1e-5  # m, float32 sphere-box distance


def test_batch_of_heights_gives_each_world_its_own_contact_height(mx, idx):
    landing_heel = 0.0
    qpos0 = jnp.array(idx.stand_qpos)
    top = np.where(HEIGHTS > S.FLAT_THRESHOLD, HEIGHTS, -S.FLAT_SINK).astype(np.float32)
    PEN = 0.002  # each world's robot is placed so its right sole spheres sink 2 mm into the top
    n_calls = {"trace": 0}

    @jax.jit
    def obstacle_contact(scen, lift):
        n_calls["trace"] += 1

        def one(sc, dz):
            m = S.apply_scenario(mx, sc, idx, landing_heel)
            d = mjx.make_data(m).replace(qpos=qpos0.at[2].add(dz))
            d = mjx.forward(m, d)
            c = d._impl.contact
            return c.dist[idx.pair_obstacle], c.pos[idx.pair_obstacle, 2]

        return jax.vmap(one)(scen, lift)

    def batch(heights):
        base = S.Scenario(obstacle_offset=-0.1, obstacle_length=0.3)
        sc = jax.tree.map(lambda x: jnp.full(4, x, jnp.float32), base)
        return dataclasses.replace(sc, obstacle_height=jnp.asarray(heights))

    # obstacle under the right foot (rear edge 10 cm behind the heel), robot lowered/raised
    dist, z = obstacle_contact(batch(HEIGHTS), jnp.asarray(top - PEN))
    np.testing.assert_allclose(np.asarray(dist), -PEN, atol=DIST_TOL)
    # contact point midway in the penetration: each world's own obstacle top
    np.testing.assert_allclose(np.asarray(z), np.broadcast_to((top - PEN / 2)[:, None], z.shape), atol=DIST_TOL)
    # second call with other values: no retrace, no recompilation
    _, z2 = obstacle_contact(batch(HEIGHTS[::-1].copy()), jnp.asarray(top[::-1] - PEN))
    assert n_calls["trace"] == 1
    assert obstacle_contact._cache_size() == 1
    np.testing.assert_allclose(np.asarray(z2), np.broadcast_to((top[::-1] - PEN / 2)[:, None], z2.shape), atol=DIST_TOL)


def test_ground_height_and_flat_sink(idx):
    sc = S.Scenario(obstacle_height=0.02)
    assert float(S.ground_height(sc, 0.1, jnp.array([0.15, -0.05]))) == np.float32(0.02)
    assert float(S.ground_height(sc, 0.1, jnp.array([0.0, 0.039]))) == 0.0
    assert float(S.obstacle_top(S.Scenario(obstacle_height=0.0))) == np.float32(-S.FLAT_SINK)


def test_motor_limits_armature_and_damping_are_plant_data(mj_model, mx, idx):
    """Per-group limits reach each joint's actuator_ctrlrange (min with the global one), in MJX
    and in the MuJoCo C copy; armature and damping reach every hinge dof."""
    sc = S.Scenario(torque_limit=9.0, torque_limit_arms=4.0, torque_limit_torso=12.0,
                    armature=1e-3, joint_damping=0.02)
    lim = np.asarray(S.joint_torque_limits(sc, idx))
    grp = idx.joint_group
    assert (grp == 0).sum() == 12 and (grp == 1).sum() == 10 and (grp == 2).sum() == 3
    np.testing.assert_array_equal(lim, np.select([grp == 0, grp == 1, grp == 2], [9.0, 4.0, 9.0]))
    m = S.apply_scenario(mx, sc, idx, 0.0)
    m_c = S.apply_scenario_mj(mj_model, sc, idx, 0.0)
    for got in (np.asarray(m.actuator_ctrlrange), m_c.actuator_ctrlrange):
        np.testing.assert_allclose(got, np.stack([-lim, lim], -1), rtol=1e-6)
    for arm, damp in ((np.asarray(m.dof_armature), np.asarray(m.dof_damping)), (m_c.dof_armature, m_c.dof_damping)):
        np.testing.assert_allclose(arm[idx.joint_dadr], 1e-3, rtol=1e-6)
        np.testing.assert_allclose(damp[idx.joint_dadr], 0.02, rtol=1e-6)
        assert np.all(arm[:6] == 0)  # the free joint has no rotor
    # the default plant has no limit: the clip never acts
    assert np.all(np.isinf(np.asarray(S.apply_scenario(mx, S.Scenario(), idx, 0.0).actuator_ctrlrange[:, 1])))
    assert S.plant("webots_9Nm").torque_limit == 9.0 and np.isinf(S.plant("choreonoid").torque_limit)
