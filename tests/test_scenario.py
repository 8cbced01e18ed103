"""Scenarios as batched mjx.Model arrays: one compiled function, per-world obstacle heights."""

from __future__ import annotations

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
        return S.Scenario(obstacle_height=jnp.asarray(heights),
                          obstacle_offset=jnp.full(4, -0.1), obstacle_length=jnp.full(4, 0.3),
                          friction=jnp.ones(4), contact_timeconst=jnp.full(4, 0.005),
                          contact_dampratio=jnp.ones(4), torso_mass_scale=jnp.ones(4))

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
