"""Contact forces read back from the MJX solver: per-foot wrenches, normal forces and CoP.

The scene's only contacts are the 12 explicit sole pairs (model.py), so contact k is pair k,
with a static efc address. Pyramidal cone, condim 3: rows f_1..f_4 ≥ 0 with normal force
Σ f_i and tangential (f_1 − f_2) μ, (f_3 − f_4) μ (MuJoCo's pyramid decoding). Returned forces
act on the robot: the contact normal points from the contact's geom1 to geom2, and MJX orders
sphere-box pairs as (sphere, box), so those frames are flipped.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from hoap2_mjx.plant.model import ModelIndex

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ContactForces:
    """World-frame contact forces on the robot.

    force (ncon, 3), pos (ncon, 3), normal (ncon,) (contact-frame normal component, ≥ 0),
    normal_dir (ncon, 3), foot_force (2,) normal force per foot, foot_wrench (2, 6) force and
    moment about each sole site, obstacle_normal (ncon,) normal force of obstacle pairs only.
    """

    force: Array
    pos: Array
    normal: Array
    normal_dir: Array
    foot_force: Array
    foot_wrench: Array


def contact_forces(m: mjx.Model, d: mjx.Data, idx: ModelIndex, sole_pos: Array) -> ContactForces:
    c = d._impl.contact
    adr = np.asarray(c.efc_address)
    dim = np.asarray(c.dim)
    assert np.all(dim == 3) and np.all(adr >= 0), "model must have condim-3 pairs only"
    rows = d._impl.efc_force[adr[:, None] + np.arange(4)[None]]  # (ncon, 4)
    mu = c.friction[:, :2]
    local = jnp.stack([rows.sum(-1), (rows[:, 0] - rows[:, 1]) * mu[:, 0],
                       (rows[:, 2] - rows[:, 3]) * mu[:, 1]], -1)
    # rows = normal, tangent1, tangent2 (world); the normal points from the contact's geom1 to
    # geom2 and MJX may order a pair (sphere, box): flip so that it points into the robot
    sole = jnp.asarray(idx.sole_geoms.ravel())
    on_robot = jnp.where(jnp.any(c.geom[:, 1:2] == sole[None], -1), 1.0, -1.0)
    frame = c.frame * on_robot[:, None, None]
    force = jnp.einsum("ki,kij->kj", local, frame)
    onehot = jnp.asarray(np.eye(2)[idx.pair_foot])  # (ncon, 2)
    foot_force = onehot.T @ local[:, 0]
    arm = c.pos[:, None, :] - sole_pos[None]  # (ncon, 2, 3)
    moment = jnp.cross(arm, force[:, None, :]) * onehot[..., None]
    foot_wrench = jnp.concatenate([onehot.T @ force, moment.sum(0)], -1)
    return ContactForces(force=force, pos=c.pos, normal=local[:, 0], normal_dir=frame[:, 0],
                         foot_force=foot_force, foot_wrench=foot_wrench)


def cop_on_plane(force: Array, pos: Array, z: float = 0.0, eps: float = 1e-3) -> Array:
    """CoP of a set of point forces on the plane z = const (xy, world), NaN-free.

    With the net wrench about (0, 0, z): f = Σ f_i, n = Σ (p_i − z e_z) × f_i, the point where
    the horizontal moment vanishes is (−n_y / f_z, n_x / f_z). Returns 0 when f_z < eps.
    """
    p = pos - jnp.array([0.0, 0.0, z])
    f = force.sum(0)
    n = jnp.cross(p, force).sum(0)
    fz = jnp.where(f[2] > eps, f[2], 1.0)
    return jnp.where(f[2] > eps, jnp.stack([-n[1] / fz, n[0] / fz]), jnp.zeros(2))
