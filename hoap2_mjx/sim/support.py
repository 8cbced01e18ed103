"""Support geometry: sole rectangles, the support polygon and signed margins (world xy).

Margins are signed distances, positive inside. Sole rectangles are the sphere-grid rectangles
centred on the sole sites (model.ModelIndex.sole_half_extent), oriented by the sole frame.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

_CORNERS = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float32)


def sole_corners(pos: Array, R: Array, half: np.ndarray) -> Array:
    """(4, 2) world xy corners of one sole rectangle (sole frame pos (3,), R (3, 3))."""
    local = jnp.concatenate([_CORNERS * half, jnp.zeros((4, 1))], -1)
    return (pos + local @ R.T)[:, :2]


def rect_margin(p: Array, pos: Array, R: Array, half: np.ndarray) -> Array:
    """Signed distance of world xy point p to the edge of a sole rectangle (in its frame)."""
    local = (R.T @ jnp.concatenate([p - pos[:2], -pos[2:3]]))[:2]
    return jnp.min(half - jnp.abs(local))


def hull_margin(p: Array, pts: Array, eps: float = 1e-9) -> Array:
    """Signed distance of p (2,) to the boundary of conv(pts) (k, 2), positive inside.

    Every pair (i, j) whose line leaves all points on one side is a hull edge; the margin is the
    smallest signed distance of p to those edges (inside side positive). O(k³), k ≤ 8 here.
    """
    k = pts.shape[0]
    i, j = np.triu_indices(k, 1)
    a, b = pts[i], pts[j]
    e = b - a
    L = jnp.sqrt(jnp.sum(e**2, -1) + eps)
    nrm = jnp.stack([-e[:, 1], e[:, 0]], -1) / L[:, None]  # unit normal of each line
    side = (pts[None] - a[:, None]) @ nrm[..., None]  # (pairs, k, 1)
    side = side[..., 0]
    tol = 1e-6
    pos_edge = jnp.all(side >= -tol, -1)  # all points on the + side
    neg_edge = jnp.all(side <= tol, -1)
    dp = jnp.einsum("pk,pk->p", p[None] - a, nrm)
    d = jnp.where(pos_edge, dp, jnp.where(neg_edge, -dp, jnp.inf))
    return jnp.min(d)


def support_points(feet_pos: Array, feet_R: Array, half: np.ndarray, loaded: Array) -> Array:
    """(8, 2) corners of both soles; an unloaded sole's corners collapse onto the other's."""
    c0 = sole_corners(feet_pos[0], feet_R[0], half)
    c1 = sole_corners(feet_pos[1], feet_R[1], half)
    c0 = jnp.where(loaded[0] | ~loaded[1], c0, c1)
    c1 = jnp.where(loaded[1] | ~loaded[0], c1, c0)
    return jnp.concatenate([c0, c1], 0)
