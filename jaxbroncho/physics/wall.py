"""The airway wall as the robot's contact sees it: depth and a continuous normal.

The baked ``SDFGrid`` is trilinear, so its own gradient is piecewise constant
and jumps at every cell face (by about spacing / radius). A contact force
along that gradient would jump too, and Newton could not drive the residual
below the jump. The contact therefore reads the SDF through a four-point
tetrahedral stencil of public ``grid_distance`` lookups: the mean is the
depth and the first moment the normal, both continuous in the query point
(central differences of a continuous field), both O(h^2) accurate. Only the
public SDF interface is used, so any grid layout the airways layer bakes works.

That costs four full lookups per sample. ``ContactField`` is the fast
alternative, baked once per airway by ``contact_field`` from the same public
lookup: a single-level brick grid at twice the SDF's fine spacing that stores,
at every lattice point, the distance and its gradient (central differences).
One read of a cell's eight corners gives the trilinear distance and the
trilinear interpolant of the gradient, whose derivative is exact: the normal
is continuous, as with the stencil, for a quarter of the lookups. Only the
band where a rod sample can touch is stored.

Sign convention as in ``jaxbroncho.airways.sdf``: negative in the lumen.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from tqdm import tqdm

from jaxbroncho.airways.sdf import (
    APRON,
    BRICK,
    SDFGrid,
    grid_distance,
    grid_distance_and_gradient,
)


@struct.dataclass
class ContactField:
    """The wall as contact reads it: distance and gradient on a brick lattice.

    Attributes:
      origin: (3,) float, m, world: lattice point (0, 0, 0).
      inv_spacing: () float, 1/m: inverse lattice spacing h.
      table: (nx, ny, nz) int32: brick of each brick cell of the box; brick 0
        is the deep lumen (distance -reach, zero gradient), brick 1 the
        tissue beyond the SDF's band (its ``far``, zero gradient).
      data: (nbricks * 9**3, 4) float32: (distance m, gradient (3,)) at each
        lattice point, C order (brick, i, j, k), with a one-point apron so a
        cell never straddles bricks.
    """

    origin: jax.Array
    inv_spacing: jax.Array
    table: jax.Array
    data: jax.Array


def contact_field(grid: SDFGrid, reach: float = 3e-3, chunk: int = 256,
                  progress: bool = True) -> ContactField:
    """Bake the ``ContactField`` of an SDF grid (once per airway, not traced).

    The lattice spacing is twice the grid's fine spacing (its coarse brick
    size, so the brick cells coincide). Gradients are central differences of
    the lattice distances. Bricks where every point lies deeper than
    ``reach`` in the lumen, or beyond the grid's band in the tissue, are not
    stored; the field is exact for rod samples of radius below ``reach``
    (the sheath's is 2.37 mm).

    Args:
      grid: the airway SDF.
      reach: m, the lumen depth below which nothing can touch.
      chunk: bricks per compiled lookup batch (memory only).
      progress: show a progress bar of bricks done on stderr.
    """
    table = np.asarray(grid.table)
    h = 2.0 * float(grid.spacing)
    origin = np.asarray(grid.origin, np.float64)
    band = float(grid.band)
    ids = np.argwhere(table != -1)
    ax = np.arange(-1, APRON + 1)
    local = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)  # (11**3, 3)

    def lookup(g, corner):  # (3,) lattice index of a brick's point (0, 0, 0) -> (11, 11, 11)
        pts = origin + (corner[None, :] + local) * h
        d = jax.vmap(lambda q: grid_distance(g, q))(pts.astype(jnp.float32))
        return d.reshape((APRON + 2,) * 3)

    # One compiled lookup kernel, called per chunk of bricks from Python so
    # the bar counts bricks done; the grid is an argument, not a constant
    # compiled into the program.
    lookup_chunk = jax.jit(jax.vmap(lookup, in_axes=(None, 0)))
    pad = (-len(ids)) % chunk
    corners = np.concatenate([ids * BRICK, np.zeros((pad, 3), ids.dtype)]).astype(np.float32)
    d = np.empty((len(corners),) + (APRON + 2,) * 3, np.float32)
    with tqdm(total=len(ids), desc="contact field", unit="brick", disable=not progress,
              leave=False) as bar:
        for s in range(0, len(corners), chunk):
            d[s:s + chunk] = np.asarray(lookup_chunk(grid, jnp.asarray(corners[s:s + chunk])))
            bar.update(min(chunk, len(ids) - s))
    d = d[: len(ids)]
    val = d[:, 1:-1, 1:-1, 1:-1]
    grad = np.stack([d[:, 2:, 1:-1, 1:-1] - d[:, :-2, 1:-1, 1:-1],
                     d[:, 1:-1, 2:, 1:-1] - d[:, 1:-1, :-2, 1:-1],
                     d[:, 1:-1, 1:-1, 2:] - d[:, 1:-1, 1:-1, :-2]], -1) / (2.0 * h)
    lumen = np.all(val < -reach, axis=(1, 2, 3))
    tissue = np.all(val >= band, axis=(1, 2, 3))
    keep = ~lumen & ~tissue
    out = np.ones(table.shape, np.int32)  # empty SDF bricks read ``far``: tissue
    out[tuple(ids[lumen].T)] = 0
    out[tuple(ids[keep].T)] = 2 + np.arange(int(keep.sum()), dtype=np.int32)
    const = np.zeros((2, APRON, APRON, APRON, 4), np.float32)
    const[0, ..., 0] = -reach
    const[1, ..., 0] = float(grid.far)
    stored = np.concatenate([val[keep][..., None], grad[keep]], -1).astype(np.float32)
    data = np.concatenate([const, stored]).reshape(-1, 4)
    return ContactField(origin=jnp.asarray(origin, jnp.float32),
                        inv_spacing=jnp.asarray(1.0 / h, jnp.float32),
                        table=jnp.asarray(out), data=jnp.asarray(data))


def field_depth_and_normal(field: ContactField, p: jax.Array):
    """``wall_depth_and_normal`` from one read of a ``ContactField`` at p (3,).

    Returns d () m (trilinear distance), n (3,) (trilinear gradient field),
    dn (3, 3) 1/m and dd (3,), both exact derivatives of the interpolants.
    """
    dt = p.dtype
    hi = jnp.asarray([s * BRICK for s in field.table.shape], dt) - 1e-3
    u = jnp.clip((p - field.origin.astype(dt)) * field.inv_spacing.astype(dt), 0.0, hi)
    iu = jnp.floor(u).astype(jnp.int32)
    f = u - iu
    c = iu // BRICK
    i = iu - c * BRICK
    bid = field.table[c[0], c[1], c[2]]
    # The cell's 2 x 2 x 2 corners as one window of the (brick, i, j, k, 4)
    # view: one gather of 32 floats (four runs of 8) per sample instead of
    # eight of 4, the same values in the same (dx, dy, dz) order.
    lattice = field.data.reshape(-1, APRON, APRON, APRON, 4)
    v = jax.lax.dynamic_slice(lattice, (bid, i[0], i[1], i[2], 0),
                              (1, 2, 2, 2, 4)).reshape(8, 4).astype(dt)
    # The interpolants as sums over the eight corners written out term by
    # term: under vmap a (8,) contraction lowers to a batched dot run matrix
    # by matrix, the written-out sums to one fused loop (about 2x faster).
    inv = field.inv_spacing.astype(dt)
    wx, wy, wz = (1 - f[0], f[0]), (1 - f[1], f[1]), (1 - f[2], f[2])
    sg = (-inv, inv)
    dist, n, dd = 0.0, [0.0] * 3, [0.0] * 3
    dn = [[0.0] * 3 for _ in range(3)]
    for corner in range(8):
        a, b, e = corner >> 2, (corner >> 1) & 1, corner & 1
        w = wx[a] * wy[b] * wz[e]
        dw = (sg[a] * wy[b] * wz[e], wx[a] * sg[b] * wz[e], wx[a] * wy[b] * sg[e])
        vc = v[corner]
        dist = dist + w * vc[0]
        for k in range(3):
            n[k] = n[k] + w * vc[1 + k]
            dd[k] = dd[k] + dw[k] * vc[0]
            for j in range(3):
                dn[k][j] = dn[k][j] + vc[1 + k] * dw[j]
    return dist, jnp.stack(n), jnp.stack([jnp.stack(row) for row in dn]), jnp.stack(dd)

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


def gaps(grid: SDFGrid | ContactField, samples: jax.Array, radius: jax.Array):
    """Penetration, normal and normal derivative at each contact sample.

    Args:
      grid: the airway SDF (four-point stencil) or its ``ContactField`` (one read).
      samples: (M, 3) float, m, world; radius: (M,) float, m.
    Returns:
      phi (M,) m (positive inside the wall), normal (M, 3), dn (M, 3, 3) 1/m
      (d normal / dp), dphi (M, 3) (d phi / dp).
    """
    lookup = field_depth_and_normal if isinstance(grid, ContactField) else wall_depth_and_normal
    d, n, dn, dd = jax.vmap(lookup, in_axes=(None, 0))(grid, samples)
    return d + radius, n, dn, dd


def contact_forces(phi: jax.Array, stiffness: jax.Array) -> jax.Array:
    """(M,) float, N: penalty normal force k * max(phi, 0) at each sample."""
    return stiffness * jnp.maximum(phi, 0.0)


def force_summary(force: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(max, mean over samples in contact) of a (M,) force array, N; zeros if none."""
    n = jnp.sum(force > 0)
    return jnp.max(force), jnp.sum(force) / jnp.maximum(n, 1)


def free_space_grid(dtype=jnp.float32, like: SDFGrid | None = None) -> SDFGrid:
    """An SDF grid with no lumen bricks: every point reads ``far`` = -1 m (all lumen).

    For validation without walls. Built from a one-brick empty capsule bake so
    it follows whatever layout ``bake_capsules`` produces; or, given ``like``,
    with that grid's array shapes (its table emptied), so that a program
    compiled for ``like`` runs in free space without compiling again.
    """
    from jaxbroncho.airways.sdf import Capsules, bake_capsules

    with jax.ensure_compile_time_eval():
        if like is None:
            caps = Capsules(a=np.zeros((1, 1, 3)), b=np.asarray([[[0.0, 0.0, -1e-3]]]),
                            ra=np.full((1, 1), 1e-3), rb=np.full((1, 1), 1e-3),
                            k=np.full((1,), 1e-4))
            like = bake_capsules(caps, spacing=1e-3, band=2e-3, progress=False)  # one brick
        table = -np.ones(np.asarray(like.table).shape, np.int32)
        return like.replace(table=jnp.asarray(table), far=jnp.asarray(-1.0, dtype))
