"""Signed distance field of the airway lumen: analytic and baked.

Sign convention (used everywhere in jaxbroncho): the SDF is **negative inside
the lumen** (the air the robot and the camera live in), zero on the airway
wall, and positive in the tissue outside. Units are metres, world frame.
Distances are clamped to ``+far`` away from the airways.

Two forms share one definition:

* ``analytic_distance``: a smooth union of tapered capsules. Each branch is a
  polyline of tapered capsule segments joined by a hard min (the segments of
  one branch are nearly collinear, so the crease is negligible); branches are
  then folded, in index order, with a polynomial smooth minimum whose blend
  radius ``k`` belongs to the branch being added, which rounds every junction
  and carina without seams or gaps. Near the axis of a tube the radial
  distance is replaced by a quadratic (C1) so the field has bounded curvature
  everywhere inside the lumen; within half a radius of the wall it is the
  exact distance (unit gradient).
* ``SDFGrid``: the same field baked on a sparse grid of bricks (8 cells a side,
  stored with a one-sample apron so trilinear interpolation never straddles
  bricks) covering the lumen and a band outside the wall. Lookup
  (``grid_distance``) is a table gather plus eight pool gathers: jittable,
  vmappable and differentiable in the query point. Imported meshes and
  generated trees bake to the same structure and cost the same to query.

This module knows nothing about robots, cameras or RL.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

BRICK = 8  # cells per brick edge
APRON = BRICK + 1  # samples per brick edge (cells + 1)


@struct.dataclass
class Capsules:
    """Tapered capsule segments grouped by branch.

    Attributes:
      a, b: (nb, ns, 3) float, metres: segment start and end points.
      ra, rb: (nb, ns) float, metres: radius at ``a`` and ``b``.
      k: (nb,) float, metres: smooth-union blend radius of each branch.
      core: float, fraction of the local radius inside which the radial
        distance is smoothed (0 < core < 1).
    """

    a: jax.Array
    b: jax.Array
    ra: jax.Array
    rb: jax.Array
    k: jax.Array
    core: float = struct.field(pytree_node=False, default=0.5)


def _segment_distance(p, a, b, ra, rb, core, xp=jnp):
    """Distance from point(s) ``p`` (..., 3) to one tapered capsule (metres)."""
    ab = b - a
    ab2 = xp.sum(ab * ab, axis=-1) + 1e-18
    t = xp.clip(xp.sum((p - a) * ab, axis=-1) / ab2, 0.0, 1.0)
    q = a + t[..., None] * ab
    rho2 = xp.sum((p - q) ** 2, axis=-1)
    r = ra + t * (rb - ra)
    delta = core * r
    # Quadratic core: C1 at rho = delta, finite curvature on the axis, and no
    # sqrt of zero (safe gradients).
    inner = (rho2 + delta * delta) / (2.0 * delta)
    outer = xp.sqrt(xp.maximum(rho2, delta * delta))
    s = xp.where(rho2 < delta * delta, inner, outer)
    return s - r


def smooth_min(a, b, k, xp=jnp):
    """Polynomial smooth minimum; exactly ``min(a, b)`` when ``|a-b| >= k``."""
    h = xp.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def branch_distance(p, a, b, ra, rb, core, xp=jnp):
    """Distance from ``p`` (..., 3) to one branch (hard min over its segments).

    a, b: (ns, 3); ra, rb: (ns,). Returns (...,) metres.
    """
    d = _segment_distance(p, a[0], b[0], ra[0], rb[0], core, xp)
    for s in range(1, a.shape[0]):
        d = xp.minimum(d, _segment_distance(p, a[s], b[s], ra[s], rb[s], core, xp))
    return d


def analytic_distance(caps: Capsules, p: jax.Array, far: float = 0.02) -> jax.Array:
    """Analytic smooth-union SDF at one point.

    Args:
      caps: the capsule set (nb branches).
      p: (3,) float, metres, world frame.
      far: clamp value, metres.
    Returns:
      () float, metres; negative inside the lumen.
    """

    def body(acc, x):
        a, b, ra, rb, k = x
        d = branch_distance(p, a, b, ra, rb, caps.core)
        return smooth_min(acc, d, k), None

    acc, _ = jax.lax.scan(body, jnp.asarray(far, p.dtype), (caps.a, caps.b, caps.ra, caps.rb, caps.k))
    return jnp.minimum(acc, far)


@struct.dataclass
class SDFGrid:
    """Sparse brick grid of the SDF (see module docstring).

    Attributes:
      origin: (3,) float, metres: world position of grid sample (0, 0, 0).
      spacing: () float, metres: sample spacing h.
      table: (nx, ny, nz) int32: brick id of each brick cell, -1 where empty
        (empty bricks read as ``far``).
      pool: (nbricks * 9**3,) float, metres: brick samples, C order
        (brick, i, j, k).
      far: () float, metres: value outside the baked band.
      band: () float, metres: the field is accurate where it is below ``band``.
    """

    origin: jax.Array
    spacing: jax.Array
    table: jax.Array
    pool: jax.Array
    far: jax.Array
    band: jax.Array

    @property
    def nbytes(self) -> int:
        return int(self.pool.size * self.pool.dtype.itemsize + self.table.size * 4)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) world-space corners of the grid box, metres."""
        lo = np.asarray(self.origin, np.float64)
        hi = lo + np.asarray(self.table.shape) * BRICK * float(self.spacing)
        return lo, hi


def _corners(grid: SDFGrid, p: jax.Array):
    """Corner values (2, 2, 2), fractional offsets (3,) and brick id at ``p``."""
    nb = jnp.asarray(grid.table.shape)
    u = (p - grid.origin) / grid.spacing
    u = jnp.clip(u, 0.0, nb * BRICK - 1e-3)
    c = jnp.clip(jnp.floor(u / BRICK).astype(jnp.int32), 0, nb - 1)
    local = u - c * BRICK
    i = jnp.clip(jnp.floor(local).astype(jnp.int32), 0, BRICK - 1)
    f = local - i
    bid = grid.table[c[0], c[1], c[2]]
    base = jnp.maximum(bid, 0) * APRON**3 + i[0] * APRON**2 + i[1] * APRON + i[2]
    off = jnp.array([dx * APRON**2 + dy * APRON + dz for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)])
    v = grid.pool[base + off].astype(p.dtype).reshape(2, 2, 2)
    return v, f.astype(p.dtype), bid


def grid_distance(grid: SDFGrid, p: jax.Array) -> jax.Array:
    """Trilinear SDF lookup at one point.

    Args:
      grid: the baked grid.
      p: (3,) float, metres, world frame.
    Returns:
      () float, metres; negative inside the lumen, ``far`` outside the band.
    """
    v, f, bid = _corners(grid, p)
    x = v[0] * (1 - f[0]) + v[1] * f[0]
    y = x[0] * (1 - f[1]) + x[1] * f[1]
    d = y[0] * (1 - f[2]) + y[1] * f[2]
    return jnp.where(bid >= 0, d, grid.far.astype(p.dtype))


def grid_distance_and_gradient(grid: SDFGrid, p: jax.Array) -> tuple[jax.Array, jax.Array]:
    """SDF value and its spatial gradient at one point (analytic trilinear).

    Args:
      grid: the baked grid.
      p: (3,) float, metres.
    Returns:
      d: () float, metres.
      g: (3,) float, dimensionless (about unit length near the wall; zero
        outside the band).
    """
    v, f, bid = _corners(grid, p)
    w0 = jnp.stack([1 - f, f], axis=0)  # (2, 3): weights per axis
    dw = jnp.array([-1.0, 1.0], p.dtype)
    d = jnp.einsum("ijk,i,j,k->", v, w0[:, 0], w0[:, 1], w0[:, 2])
    gx = jnp.einsum("ijk,i,j,k->", v, dw, w0[:, 1], w0[:, 2])
    gy = jnp.einsum("ijk,i,j,k->", v, w0[:, 0], dw, w0[:, 2])
    gz = jnp.einsum("ijk,i,j,k->", v, w0[:, 0], w0[:, 1], dw)
    g = jnp.stack([gx, gy, gz]) / grid.spacing.astype(p.dtype)
    inside = bid >= 0
    return jnp.where(inside, d, grid.far.astype(p.dtype)), jnp.where(inside, g, 0.0)


# --------------------------------------------------------------------------
# Baking (numpy, once per airway; not traced)
# --------------------------------------------------------------------------


def grid_layout(lo: np.ndarray, hi: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Origin (3,) and brick-table shape (3,) for a box, with one empty brick margin."""
    bs = BRICK * spacing
    origin = np.floor(lo / bs) * bs - bs
    shape = np.ceil((hi - origin) / bs).astype(int) + 1
    return origin, shape


def estimate_grid_bytes(caps: Capsules, spacing: float, band: float) -> int:
    """Upper bound of the grid's memory, from capsule bounding boxes (bytes)."""
    bs = BRICK * spacing
    a, b = np.asarray(caps.a), np.asarray(caps.b)
    r = np.maximum(np.asarray(caps.ra), np.asarray(caps.rb))
    lo = np.minimum(a, b) - (r + band)[..., None]
    hi = np.maximum(a, b) + (r + band)[..., None]
    n = np.prod(np.ceil((hi - lo) / bs) + 1, axis=-1).sum()
    return int(n * APRON**3 * 4)


def bake_capsules(
    caps: Capsules, spacing: float = 0.25e-3, band: float = 5e-3, far: float | None = None,
    dtype=np.float32,
) -> SDFGrid:
    """Bake the analytic SDF of ``caps`` to a sparse brick grid.

    Bricks are kept where any of their samples may lie within ``band`` outside
    the wall (all of the lumen is kept). Each branch then updates the samples
    of the bricks near it, in branch order, with the same smooth-min fold as
    ``analytic_distance``; bricks farther than ``band + 3 k`` from a branch
    cannot change the fold where the result is below ``band``, so the grid
    matches the analytic field there up to interpolation error.

    Args:
      caps: capsule set; arrays in metres.
      spacing: sample spacing h, metres.
      band: accurate band outside the wall, metres.
      far: clamp value (default ``band + 4 * spacing`` rounded up), metres.
      dtype: storage dtype of the pool.
    Returns:
      the grid.
    """
    a = np.asarray(caps.a, np.float64)
    b = np.asarray(caps.b, np.float64)
    ra = np.asarray(caps.ra, np.float64)
    rb = np.asarray(caps.rb, np.float64)
    k = np.asarray(caps.k, np.float64)
    core = caps.core
    far = float(far) if far is not None else band + 4 * spacing
    if far <= band:
        raise ValueError(f"far ({far}) must exceed band ({band})")
    bs = BRICK * spacing
    rmax = np.maximum(ra, rb)
    seg_lo = np.minimum(a, b) - rmax[..., None]
    seg_hi = np.maximum(a, b) + rmax[..., None]
    lo = seg_lo.reshape(-1, 3).min(0) - band - 2 * bs
    hi = seg_hi.reshape(-1, 3).max(0) + band + 2 * bs
    origin, shape = grid_layout(lo, hi, spacing)
    half_diag = math.sqrt(3) * 0.5 * bs
    kmax = float(k.max())

    # 1. Active bricks: hard-min distance at the brick centre small enough.
    active = np.zeros(shape, bool)
    for i in range(a.shape[0]):
        reach = band + half_diag + kmax
        blo = np.maximum(np.floor((seg_lo[i].min(0) - reach - origin) / bs).astype(int), 0)
        bhi = np.minimum(np.ceil((seg_hi[i].max(0) + reach - origin) / bs).astype(int), shape)
        idx = np.stack(
            np.meshgrid(*[np.arange(l0, h0) for l0, h0 in zip(blo, bhi, strict=True)], indexing="ij"), -1
        ).reshape(-1, 3)
        centres = origin + (idx + 0.5) * bs
        d = branch_distance(centres, a[i], b[i], ra[i], rb[i], core, np)
        hit = idx[d <= reach]
        active[hit[:, 0], hit[:, 1], hit[:, 2]] = True

    table = -np.ones(shape, np.int32)
    coords = np.argwhere(active)
    table[active] = np.arange(len(coords), dtype=np.int32)
    local = np.stack(np.meshgrid(*[np.arange(APRON)] * 3, indexing="ij"), -1).reshape(-1, 3)
    acc = np.full((len(coords), APRON**3), far, np.float64)

    # 2. Fold branches in order over the bricks within reach of each.
    for i in range(a.shape[0]):
        reach = band + 3.0 * k[i] + half_diag
        blo = np.maximum(np.floor((seg_lo[i].min(0) - reach - origin) / bs).astype(int), 0)
        bhi = np.minimum(np.ceil((seg_hi[i].max(0) + reach - origin) / bs).astype(int), shape)
        ids = table[blo[0]:bhi[0], blo[1]:bhi[1], blo[2]:bhi[2]].ravel()
        ids = ids[ids >= 0]
        if ids.size == 0:
            continue
        centres = origin + (coords[ids] + 0.5) * bs
        dc = branch_distance(centres, a[i], b[i], ra[i], rb[i], core, np)
        ids = ids[dc <= reach]
        if ids.size == 0:
            continue
        pts = origin + (coords[ids][:, None, :] * BRICK + local[None]) * spacing
        d = branch_distance(pts, a[i], b[i], ra[i], rb[i], core, np)
        acc[ids] = smooth_min(acc[ids], d, k[i], np)

    pool = np.minimum(acc, far).astype(dtype).ravel()
    return SDFGrid(
        origin=jnp.asarray(origin, jnp.float32),
        spacing=jnp.asarray(spacing, jnp.float32),
        table=jnp.asarray(table),
        pool=jnp.asarray(pool),
        far=jnp.asarray(far, jnp.float32),
        band=jnp.asarray(band, jnp.float32),
    )
