"""The airway wall as the robot's contact sees it: depth and a continuous normal.

The baked ``SDFGrid`` is trilinear, so its own gradient is piecewise constant
and jumps at every cell face (by about spacing / radius). A contact force
along that gradient would jump too, and Newton could not drive the residual
below the jump. The contact therefore reads the SDF through a four-point
tetrahedral stencil of public ``grid_distance`` lookups: the mean is the
depth and the first moment the normal, both continuous in the query point
(central differences of a continuous field), both O(h^2) accurate. Only the
public SDF interface is used, so any grid layout the airways layer bakes works.

Sign convention as in ``jaxbroncho.airways.sdf``: negative in the lumen.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxbroncho.airways.sdf import SDFGrid, grid_distance_and_gradient

# Tetrahedral stencil: sum_k v_k v_k^T = 4 I and sum_k v_k = 0, so
# sum_k v_k d(p + delta v_k) / (4 delta) is the gradient to O(delta^2) and the
# mean of the four samples is the value to O(delta^2).
_TETRA = ((1.0, -1.0, -1.0), (-1.0, -1.0, 1.0), (-1.0, 1.0, -1.0), (1.0, 1.0, 1.0))


def wall_depth_and_normal(grid: SDFGrid, p: jax.Array):
    """Smoothed SDF, continuous normal and its derivative at p (3,), world frame.

    Four trilinear lookups at p + delta v_k (delta = the grid's fine spacing,
    v_k a regular tetrahedron).

    Returns:
      d: () float, m: mean of the four samples.
      n: (3,) float: sum_k v_k d_k / (4 delta); points into the tissue, about
        unit length near the wall.
      dn: (3, 3) float, 1/m: dn/dp, exact for the stencil (not symmetric).
      dd: (3,) float: dd/dp, exact for the stencil (the mean trilinear
        gradient; close to n but not equal, and the Newton Jacobian needs the
        exact one to converge quadratically).
    """
    v = jnp.asarray(_TETRA, p.dtype)
    delta = grid.spacing.astype(p.dtype)
    d, g = jax.vmap(lambda q: grid_distance_and_gradient(grid, q))(p[None, :] + delta * v)
    return jnp.mean(d), (v.T @ d) / (4.0 * delta), (v.T @ g) / (4.0 * delta), jnp.mean(g, 0)


def gaps(grid: SDFGrid, samples: jax.Array, radius: jax.Array):
    """Penetration, normal and normal derivative at each contact sample.

    Args:
      samples: (M, 3) float, m, world; radius: (M,) float, m.
    Returns:
      phi (M,) m (positive inside the wall), normal (M, 3), dn (M, 3, 3) 1/m
      (d normal / dp), dphi (M, 3) (d phi / dp).
    """
    d, n, dn, dd = jax.vmap(wall_depth_and_normal, in_axes=(None, 0))(grid, samples)
    return d + radius, n, dn, dd


def contact_forces(phi: jax.Array, stiffness: jax.Array) -> jax.Array:
    """(M,) float, N: penalty normal force k * max(phi, 0) at each sample."""
    return stiffness * jnp.maximum(phi, 0.0)


def force_summary(force: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(max, mean over samples in contact) of a (M,) force array, N; zeros if none."""
    n = jnp.sum(force > 0)
    return jnp.max(force), jnp.sum(force) / jnp.maximum(n, 1)


def free_space_grid(dtype=jnp.float32) -> SDFGrid:
    """An SDF grid with no lumen bricks: every point reads ``far`` = -1 m (all lumen).

    For validation without walls. Built from a one-brick empty capsule bake so
    it follows whatever layout ``bake_capsules`` produces.
    """
    import numpy as np

    from jaxbroncho.airways.sdf import Capsules, bake_capsules

    caps = Capsules(a=np.zeros((1, 1, 3)), b=np.asarray([[[0.0, 0.0, -1e-3]]]),
                    ra=np.full((1, 1), 1e-3), rb=np.full((1, 1), 1e-3), k=np.full((1,), 1e-4))
    with jax.ensure_compile_time_eval():
        grid = bake_capsules(caps, spacing=1e-3, band=2e-3)
        table = -np.ones(np.asarray(grid.table).shape, np.int32)
        return grid.replace(table=jnp.asarray(table), far=jnp.asarray(-1.0, dtype))
