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
  everywhere inside the lumen; farther than ``core`` (0.5 mm, or 0.6 of a
  thin tube's radius) from the axis it is the exact distance (unit gradient).
* ``SDFGrid``: the same field baked on a two-level sparse grid of bricks
  (8 cells a side, stored with a one-sample apron so trilinear interpolation
  never straddles bricks): fine bricks (default 0.25 mm) in the lumen and a
  thin shell outside the wall, coarse ones (twice the spacing) in the rest of
  the band, nothing elsewhere. Outside the wall the blend radius widens (see
  ``smooth_union``), so ridges between branches stay smooth enough for the
  coarse level. Lookup (``grid_distance``) is two table gathers plus eight
  pool gathers: jittable, vmappable and differentiable in the query point.
  Imported meshes and generated trees bake to the same structure and cost the
  same to query.

This module knows nothing about robots, cameras or RL.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from tqdm import tqdm

BRICK = 8  # cells per brick edge
APRON = BRICK + 1  # samples per brick edge (cells + 1)


@struct.dataclass
class Capsules:
    """Tapered capsule segments grouped by branch.

    Attributes:
      a, b: (nb, ns, 3) float, metres: segment start and end points.
      ra, rb: (nb, ns) float, metres: radius at ``a`` and ``b``.
      k: (nb,) float, metres: smooth-union blend radius of each branch at the wall.
      core: metres: radius of the quadratic core around each axis (at most 0.6
        of the local radius); the field is the exact distance farther out.
      k_out: metres: blend radius used away from the wall (see ``smooth_union``).
    """

    a: jax.Array
    b: jax.Array
    ra: jax.Array
    rb: jax.Array
    k: jax.Array
    core: float = struct.field(pytree_node=False, default=0.5e-3)
    k_out: float = struct.field(pytree_node=False, default=1.5e-3)


def _segment_distance(p, a, b, ra, rb, core, xp=jnp):
    """Distance from point(s) ``p`` (..., 3) to one tapered capsule (metres)."""
    ab = b - a
    ab2 = xp.sum(ab * ab, axis=-1) + 1e-18
    t = xp.clip(xp.sum((p - a) * ab, axis=-1) / ab2, 0.0, 1.0)
    q = a + t[..., None] * ab
    rho2 = xp.sum((p - q) ** 2, axis=-1)
    r = ra + t * (rb - ra)
    delta = xp.minimum(core, 0.6 * r)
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


def smooth_union(a, b, k, k_out, xp=jnp):
    """Smooth union of two fields whose blend radius widens away from the wall.

    At the wall and inside the lumen the blend radius is ``k`` (it shapes the
    junctions); from 0.5 mm to 1.5 mm outside it grows smoothly to ``k_out``,
    so ridges between unrelated branches in the tissue are rounded too (their
    field has bounded curvature and interpolates well on a coarse grid).
    """
    m = 0.5 * (a + b)
    w = xp.clip((m - 0.5e-3) / 1.0e-3, 0.0, 1.0)
    w = w * w * (3.0 - 2.0 * w)
    kk = xp.maximum(k, k + (k_out - k) * w)
    return smooth_min(a, b, kk, xp)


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
        return smooth_union(acc, d, k, caps.k_out), None

    acc, _ = jax.lax.scan(
        body, jnp.asarray(far, p.dtype), (caps.a, caps.b, caps.ra, caps.rb, caps.k)
    )
    return jnp.minimum(acc, far)


class GridTooLarge(ValueError):
    """The planned grid would exceed the allowed memory (``nbytes`` attribute)."""

    def __init__(self, nbytes: int, limit: int):
        super().__init__(f"SDF grid needs {nbytes / 2**30:.2f} GiB, over {limit / 2**30:.2f} GiB")
        self.nbytes, self.limit = nbytes, limit


@struct.dataclass
class SDFGrid:
    """Two-level sparse brick grid of the SDF.

    The box is tiled by coarse bricks of 8 cells at spacing ``2 h``. A coarse
    brick is empty (reads ``far``), stored at ``2 h``, or refined into 2x2x2
    fine bricks at spacing ``h``; the lumen and a thin shell outside the wall
    are always refined, the rest of the band is coarse. Every brick stores
    9**3 samples (a one-sample apron), so a trilinear cell never straddles
    bricks.

    Attributes:
      origin: (3,) float, metres: world position of coarse sample (0, 0, 0).
      spacing: () float, metres: the fine spacing h (coarse is 2 h).
      table: (nx, ny, nz) int32: per coarse brick, a pool brick id (>= 0),
        -1 if empty, or -2 - j for refined brick j of ``subtable``.
      subtable: (nref, 2, 2, 2) int32: pool brick ids of refined bricks.
      pool: (nbricks * 9**3,) float, metres: samples, C order (brick, i, j, k).
      far: () float, metres: value outside the baked band.
      band: () float, metres: the field is accurate where it is below ``band``.
    """

    origin: jax.Array
    spacing: jax.Array
    table: jax.Array
    subtable: jax.Array
    pool: jax.Array
    far: jax.Array
    band: jax.Array

    @property
    def nbytes(self) -> int:
        return int(
            self.pool.size * self.pool.dtype.itemsize + (self.table.size + self.subtable.size) * 4
        )

    @property
    def num_bricks(self) -> int:
        return int(self.pool.size // APRON**3)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) world-space corners of the grid box, metres."""
        lo = np.asarray(self.origin, np.float64)
        hi = lo + np.asarray(self.table.shape) * BRICK * 2 * float(self.spacing)
        return lo, hi


def _corners(grid: SDFGrid, p: jax.Array):
    """Corner values (2, 2, 2), fractions (3,), local spacing and validity at ``p``."""
    nb = jnp.asarray(grid.table.shape)
    hc = 2.0 * grid.spacing
    u = jnp.clip((p - grid.origin) / hc, 0.0, nb * BRICK - 1e-3)
    c = jnp.clip(jnp.floor(u / BRICK).astype(jnp.int32), 0, nb - 1)
    local = u - c * BRICK  # coarse cells within the brick, [0, 8)
    entry = grid.table[c[0], c[1], c[2]]
    refined = entry <= -2
    half = jnp.clip(jnp.floor(local / (BRICK // 2)).astype(jnp.int32), 0, 1)
    fine_id = grid.subtable[jnp.maximum(-2 - entry, 0), half[0], half[1], half[2]]
    bid = jnp.where(refined, fine_id, entry)
    local = jnp.where(refined, (local - half * (BRICK // 2)) * 2.0, local)
    i = jnp.clip(jnp.floor(local).astype(jnp.int32), 0, BRICK - 1)
    f = local - i
    base = jnp.maximum(bid, 0) * APRON**3 + i[0] * APRON**2 + i[1] * APRON + i[2]
    off = jnp.array(
        [dx * APRON**2 + dy * APRON + dz for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]
    )
    v = grid.pool[base + off].astype(p.dtype).reshape(2, 2, 2)
    h = jnp.where(refined, grid.spacing, hc).astype(p.dtype)
    return v, f.astype(p.dtype), h, bid >= 0


def grid_distance(grid: SDFGrid, p: jax.Array) -> jax.Array:
    """Trilinear SDF lookup at one point.

    Args:
      grid: the baked grid.
      p: (3,) float, metres, world frame.
    Returns:
      () float, metres; negative inside the lumen, ``far`` outside the band.
    """
    v, f, _, valid = _corners(grid, p)
    x = v[0] * (1 - f[0]) + v[1] * f[0]
    y = x[0] * (1 - f[1]) + x[1] * f[1]
    d = y[0] * (1 - f[2]) + y[1] * f[2]
    return jnp.where(valid, d, grid.far.astype(p.dtype))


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
    v, f, h, valid = _corners(grid, p)
    w = jnp.stack([1 - f, f], axis=0)  # (2, 3): weights per axis
    dw = jnp.array([-1.0, 1.0], p.dtype)
    d = jnp.einsum("ijk,i,j,k->", v, w[:, 0], w[:, 1], w[:, 2])
    gx = jnp.einsum("ijk,i,j,k->", v, dw, w[:, 1], w[:, 2])
    gy = jnp.einsum("ijk,i,j,k->", v, w[:, 0], dw, w[:, 2])
    gz = jnp.einsum("ijk,i,j,k->", v, w[:, 0], w[:, 1], dw)
    g = jnp.stack([gx, gy, gz]) / h
    return jnp.where(valid, d, grid.far.astype(p.dtype)), jnp.where(valid, g, 0.0)


def combine_grids(grids, gap: int = 1) -> tuple[SDFGrid, np.ndarray]:
    """Lay several anatomies' grids side by side in one grid (numpy, not traced).

    Domain randomisation over anatomies: grid k goes into its own slot along
    x, ``gap`` empty coarse bricks after the previous one, so every lookup,
    the physics' contact field and the renderer's field work on the batch of
    trees unchanged; an environment only has to move anatomy k's geometry
    (entry, centerlines, targets) by ``shifts[k]``. Each brick keeps its own
    samples, so values are exactly those of the grid it came from.

    Args:
      grids: K >= 1 ``SDFGrid`` with the same spacing, far value, band and
        sample dtype.
      gap: empty coarse bricks between slots (>= 1: a tube near one slot's
        edge reads the far value, not the next anatomy).
    Returns:
      grid: the combined grid (origin = the first grid's origin).
      shifts: (K, 3) float64, metres: world point p of anatomy k is at
        p + shifts[k] in the combined grid (shifts[0] = 0).
    Raises:
      ValueError: no grids, a gap < 1, grids that differ in spacing, far,
        band or dtype (names the field), or more samples than int32 indexes.
    """
    grids = list(grids)
    if not grids:
        raise ValueError("combine_grids needs at least one grid")
    if not isinstance(gap, int) or gap < 1:
        raise ValueError(f"combine_grids gap must be an int >= 1 coarse brick, got {gap!r}")
    first = grids[0]
    for k, g in enumerate(grids[1:], 1):
        for name in ("spacing", "far", "band"):
            a, b = float(getattr(first, name)), float(getattr(g, name))
            if not math.isclose(a, b, rel_tol=1e-6):
                raise ValueError(
                    f"combine_grids: grid {k} has {name} {b!r}, grid 0 has {a!r}; "
                    "anatomies must be baked with the same settings"
                )
        if g.pool.dtype != first.pool.dtype:
            raise ValueError(
                f"combine_grids: grid {k} stores {g.pool.dtype}, grid 0 {first.pool.dtype}"
            )
    if len(grids) == 1:
        return first, np.zeros((1, 3))
    samples = sum(int(g.pool.size) for g in grids)
    if samples >= 2**31:
        raise ValueError(
            f"combine_grids: {len(grids)} grids hold {samples} samples, over the 2**31 an "
            "int32 lookup can address; use fewer anatomies or a coarser grid_spacing"
        )
    shapes = np.array([g.table.shape for g in grids])
    size = 2 * float(first.spacing) * BRICK  # one coarse brick, metres
    starts = np.concatenate([[0], np.cumsum(shapes[:-1, 0] + gap)])
    table = np.full((starts[-1] + shapes[-1, 0], shapes[:, 1].max(), shapes[:, 2].max()), -1,
                    np.int32)
    origin = np.asarray(first.origin, np.float64)
    pools, subtables, shifts = [], [], []
    n_bricks = n_refined = 0
    for g, x0 in zip(grids, starts, strict=True):
        t = np.asarray(g.table)
        # Pool ids move by the bricks before this grid; refined entries
        # (-2 - j) by the refined bricks before it; empty (-1) stays.
        moved = np.where(t >= 0, t + n_bricks, np.where(t == -1, -1, t - n_refined))
        nx, ny, nz = t.shape
        table[x0 : x0 + nx, :ny, :nz] = moved
        sub = np.asarray(g.subtable)
        subtables.append(sub + n_bricks)
        pools.append(np.asarray(g.pool))
        shifts.append(origin + np.array([x0 * size, 0.0, 0.0]) - np.asarray(g.origin, np.float64))
        n_bricks += g.num_bricks
        n_refined += sub.shape[0]
    grid = SDFGrid(
        origin=jnp.asarray(origin, first.origin.dtype),
        spacing=first.spacing,
        table=jnp.asarray(table),
        subtable=jnp.asarray(np.concatenate(subtables).astype(np.int32)),
        pool=jnp.asarray(np.concatenate(pools)),
        far=first.far,
        band=first.band,
    )
    return grid, np.stack(shifts)


def pad_grids(grids) -> list[SDFGrid]:
    """The grids with their arrays padded to common shapes (numpy, not traced).

    A compiled program is specialised to its arguments' shapes, so a jitted
    step compiled for one grid compiles again for another of other shapes.
    Padded, grids of different anatomies share one compiled program: the
    table gets empty coarse bricks past its far corner (the origin stays),
    the subtable and the pool unused rows. The field is unchanged inside each
    grid's box; a point past its far corner reads ``far`` instead of the
    clamped edge brick's value: the same where that brick is empty, as a
    capsule bake's margin leaves it (a volume bake of a segmentation can have
    lumen at its edge, where the trachea leaves the scan).

    Args:
      grids: K >= 1 ``SDFGrid`` with the same sample dtype.
    Returns:
      the K grids, each with the largest table extent per axis, subtable
      rows and pool size of all of them.
    Raises:
      ValueError: no grids, or sample dtypes that differ.
    """
    grids = list(grids)
    if not grids:
        raise ValueError("pad_grids needs at least one grid")
    if len({g.pool.dtype for g in grids}) > 1:
        raise ValueError(f"pad_grids: the grids store {[str(g.pool.dtype) for g in grids]}; "
                         "bake them with one dtype")
    shape = np.max([g.table.shape for g in grids], axis=0)
    n_sub = max(g.subtable.shape[0] for g in grids)
    n_pool = max(g.pool.size for g in grids)
    out = []
    for g in grids:
        t = np.asarray(g.table)
        table = np.full(shape, -1, np.int32)
        table[: t.shape[0], : t.shape[1], : t.shape[2]] = t
        sub = np.zeros((n_sub,) + g.subtable.shape[1:], np.int32)
        sub[: g.subtable.shape[0]] = np.asarray(g.subtable)
        pool = np.full(n_pool, np.asarray(g.far), g.pool.dtype)
        pool[: g.pool.size] = np.asarray(g.pool)
        out.append(g.replace(table=jnp.asarray(table), subtable=jnp.asarray(sub),
                             pool=jnp.asarray(pool)))
    return out


# --------------------------------------------------------------------------
# Baking (numpy, once per airway; not traced)
# --------------------------------------------------------------------------


FINE_SHELL = 1.5e-3  # metres outside the wall that are always refined


def _box_ids(table, lo_idx, hi_idx):
    return table[lo_idx[0] : hi_idx[0], lo_idx[1] : hi_idx[1], lo_idx[2] : hi_idx[2]].ravel()


@functools.partial(jax.jit, static_argnames=("core", "k_out"))
def _fold_kernel(acc, org, h, local, a, b, ra, rb, k, core, k_out):
    pts = org[:, None, :] + local[None] * h[:, None, None]
    d = branch_distance(pts, a, b, ra, rb, core)
    return smooth_union(acc, d, k, k_out)


def _fold_bricks(acc, org, h, local, a, b, ra, rb, k, core, k_out):
    """One branch's smooth-union update of some bricks' samples (jitted, float64-free).

    Rows are padded to a power of two so a bake compiles a handful of shapes.
    """
    n = acc.shape[0]
    m = 1 << max(int(n - 1).bit_length(), 4)
    pad = m - n
    f32 = np.float32
    out = _fold_kernel(
        np.pad(acc, ((0, pad), (0, 0)), constant_values=1.0).astype(f32),
        np.pad(org, ((0, pad), (0, 0))).astype(f32),
        np.pad(h, (0, pad), constant_values=1.0).astype(f32),
        local.astype(f32),
        a.astype(f32),
        b.astype(f32),
        ra.astype(f32),
        rb.astype(f32),
        f32(k),
        core=float(core),
        k_out=float(k_out),
    )
    return np.asarray(out)[:n]


def _brick_layout(shape, coarse_cells: np.ndarray, ref_cells: np.ndarray, dtype, max_bytes):
    """The brick tables of a grid: coarse cells first in the pool, then each refined
    cell's 8 fine bricks (octant order ``octs``).

    Args:
      shape: (3,) coarse cells per axis; coarse_cells (C, 3), ref_cells (R, 3) int.
      dtype: the pool's sample type; max_bytes: the pool's limit (or None).
    Returns:
      table (shape) int32: a coarse cell's pool brick, -2 - r for refined cell r,
      -1 for none; subtable (R, 2, 2, 2) int32: the fine bricks' pool indices;
      octs (8, 3) int: the octant offsets.
    Raises:
      GridTooLarge: the pool would exceed ``max_bytes``.
    """
    n_coarse, n_ref = len(coarse_cells), len(ref_cells)
    nbytes = (n_coarse + 8 * n_ref) * APRON**3 * np.dtype(dtype).itemsize
    if max_bytes is not None and nbytes > max_bytes:
        raise GridTooLarge(int(nbytes), int(max_bytes))
    table = -np.ones(tuple(shape), np.int32)
    table[tuple(coarse_cells.T)] = np.arange(n_coarse, dtype=np.int32)
    table[tuple(ref_cells.T)] = -2 - np.arange(n_ref, dtype=np.int32)
    subtable = (
        (n_coarse + 8 * np.arange(n_ref, dtype=np.int32)[:, None] + np.arange(8))
        .reshape(n_ref, 2, 2, 2)
        .astype(np.int32)
    )
    octs = np.stack(np.meshgrid(*[np.arange(2)] * 3, indexing="ij"), -1).reshape(8, 3)
    return table, subtable, octs


def bake_capsules(
    caps: Capsules,
    spacing: float = 0.25e-3,
    band: float = 5e-3,
    far: float | None = None,
    dtype=np.float32,
    max_bytes: int | None = None,
    progress: bool = True,
) -> SDFGrid:
    """Bake the analytic SDF of ``caps`` to a two-level sparse brick grid.

    Coarse bricks (spacing ``2 * spacing``) are kept where any sample may lie
    within ``band`` outside the wall; those that may reach the lumen or the
    shell ``FINE_SHELL`` outside it are refined to ``spacing``. Each branch
    then updates the samples of the bricks near it, in branch order, with the
    same smooth-union fold as ``analytic_distance``; bricks farther than
    ``band + 3 k`` from a branch cannot change the fold where the result is
    below ``band``, so the grid matches the analytic field there up to
    interpolation error.

    Args:
      caps: capsule set; arrays in metres.
      spacing: fine sample spacing h, metres.
      band: accurate band outside the wall, metres.
      far: clamp value (default ``band + 8 * spacing``), metres.
      dtype: storage dtype of the pool.
      max_bytes: refuse (``GridTooLarge``) before filling a larger grid.
      progress: show a progress bar of branches done on stderr (the default
        airway's 511 branches take minutes).
    Returns:
      the grid.
    """
    a = np.asarray(caps.a, np.float64)
    b = np.asarray(caps.b, np.float64)
    ra = np.asarray(caps.ra, np.float64)
    rb = np.asarray(caps.rb, np.float64)
    k = np.asarray(caps.k, np.float64)
    core, k_out = caps.core, caps.k_out
    far = float(far) if far is not None else band + 8 * spacing
    if far <= band:
        raise ValueError(f"far ({far}) must exceed band ({band})")
    hc = 2.0 * spacing
    bs = BRICK * hc
    rmax = np.maximum(ra, rb)
    seg_lo = (np.minimum(a, b) - rmax[..., None]).min(1)
    seg_hi = (np.maximum(a, b) + rmax[..., None]).max(1)
    lo = seg_lo.min(0) - band - 2 * bs
    hi = seg_hi.max(0) + band + 2 * bs
    origin = np.floor(lo / bs) * bs - bs
    shape = np.ceil((hi - origin) / bs).astype(int) + 1
    half_diag = math.sqrt(3) * 0.5 * bs
    kmax = max(float(k.max()), k_out)

    def box(i, reach):
        blo = np.maximum(np.floor((seg_lo[i] - reach - origin) / bs).astype(int), 0)
        bhi = np.minimum(np.ceil((seg_hi[i] + reach - origin) / bs).astype(int), shape)
        return blo, bhi

    # 1. Classify coarse bricks by the hard-min distance at their centres
    #    (1-Lipschitz, and the smooth union lies within kmax / 4 below it).
    dmin = np.full(shape, np.inf)
    for i in tqdm(range(a.shape[0]), desc="SDF bricks", unit="branch", disable=not progress,
                  leave=False):
        blo, bhi = box(i, band + half_diag + kmax)
        sub = dmin[blo[0] : bhi[0], blo[1] : bhi[1], blo[2] : bhi[2]]
        idx = np.stack(
            np.meshgrid(
                *[np.arange(l0, h0) for l0, h0 in zip(blo, bhi, strict=True)], indexing="ij"
            ),
            -1,
        )
        centres = origin + (idx + 0.5) * bs
        d = branch_distance(centres, a[i], b[i], ra[i], rb[i], core, np)
        np.minimum(sub, d, out=sub)
    active = dmin <= band + half_diag + kmax
    refined = dmin <= FINE_SHELL + half_diag + kmax

    coarse_cells = np.argwhere(active & ~refined)
    ref_cells = np.argwhere(refined)
    n_coarse, n_ref = len(coarse_cells), len(ref_cells)
    table, subtable, octs = _brick_layout(shape, coarse_cells, ref_cells, dtype, max_bytes)
    # World origin and spacing of every pool brick.
    brick_org = np.concatenate(
        [
            origin + coarse_cells * bs,
            (origin + ref_cells[:, None] * bs + octs[None] * (bs / 2)).reshape(-1, 3),
        ]
    )
    brick_h = np.concatenate([np.full(n_coarse, hc), np.full(8 * n_ref, spacing)])
    local = np.stack(np.meshgrid(*[np.arange(APRON)] * 3, indexing="ij"), -1).reshape(-1, 3)
    acc = np.full((len(brick_h), APRON**3), far, np.float32)

    # 2. Fold branches in order over the bricks within reach of each.
    for i in tqdm(range(a.shape[0]), desc="SDF bake", unit="branch", disable=not progress,
                  leave=False):
        reach = band + 3.0 * max(k[i], k_out) + half_diag
        blo, bhi = box(i, reach)
        ent = _box_ids(table, blo, bhi)
        ids = np.concatenate([ent[ent >= 0], subtable[-2 - ent[ent <= -2]].ravel()])
        if ids.size == 0:
            continue
        centres = brick_org[ids] + 0.5 * BRICK * brick_h[ids, None]
        dc = branch_distance(centres, a[i], b[i], ra[i], rb[i], core, np)
        ids = ids[dc <= reach]
        if ids.size == 0:
            continue
        acc[ids] = _fold_bricks(
            acc[ids],
            brick_org[ids],
            brick_h[ids],
            local,
            a[i],
            b[i],
            ra[i],
            rb[i],
            k[i],
            core,
            k_out,
        )

    pool = np.minimum(acc, far).astype(dtype).ravel()
    return SDFGrid(
        origin=jnp.asarray(origin, jnp.float32),
        spacing=jnp.asarray(spacing, jnp.float32),
        table=jnp.asarray(table),
        subtable=jnp.asarray(subtable),
        pool=jnp.asarray(pool),
        far=jnp.asarray(far, jnp.float32),
        band=jnp.asarray(band, jnp.float32),
    )


def bake_dense(
    values: np.ndarray,
    origin,
    spacing: float,
    band: float = 5e-3,
    far: float | None = None,
    dtype=np.float32,
    max_bytes: int | None = None,
) -> SDFGrid:
    """Store a dense SDF volume (an imported airway's) as a two-level brick grid.

    The fine level is the volume's own lattice (no interpolation), the coarse
    level every other sample; bricks are kept and refined by the same rule as
    ``bake_capsules`` (coarse within ``band`` outside the wall, fine in the
    lumen and ``FINE_SHELL`` outside it), judged from the samples themselves.

    Args:
      values: (nx, ny, nz) float, metres: the SDF (negative in the lumen) at
        ``origin + spacing * (i, j, k)``. Samples off the volume read ``far``,
        so the volume must reach at least ``band`` outside the wall.
      origin: (3,) float, metres, world frame: position of ``values[0, 0, 0]``.
      spacing: metres: the lattice spacing, which becomes the fine spacing h.
      band: accurate band outside the wall, metres.
      far: clamp value (default ``band + 8 * spacing``), metres.
      dtype: storage dtype of the pool.
      max_bytes: refuse (``GridTooLarge``) before filling a larger grid.
    Returns:
      the grid.
    """
    values = np.asarray(values)
    if values.ndim != 3 or min(values.shape) < 2:
        raise ValueError(f"bake_dense needs a 3-D volume, got shape {values.shape}")
    far = float(far) if far is not None else band + 8 * spacing
    if far <= band:
        raise ValueError(f"far ({far}) must exceed band ({band})")
    span = 2 * BRICK  # fine samples per coarse brick edge
    m = span  # one empty coarse brick of margin before the volume
    nb = -(-(np.asarray(values.shape) + m) // span) + 1
    padded = np.full(nb * span + 1, far, np.float32)
    sl = tuple(slice(m, m + n) for n in values.shape)
    padded[sl] = np.minimum(values, far)
    # Per coarse brick, the smallest sample of its own cells; its apron lies
    # within one fine cell diagonal of them (the SDF is 1-Lipschitz).
    core = padded[:-1, :-1, :-1].reshape(nb[0], span, nb[1], span, nb[2], span)
    bmin = core.min(axis=(1, 3, 5))
    slack = math.sqrt(3) * spacing
    refined = bmin <= FINE_SHELL + slack
    active = (bmin <= band + slack) & ~refined
    coarse_cells, ref_cells = np.argwhere(active), np.argwhere(refined)
    n_coarse, n_ref = len(coarse_cells), len(ref_cells)
    table, subtable, octs = _brick_layout(nb, coarse_cells, ref_cells, dtype, max_bytes)
    # Lattice index of each pool brick's first sample, and its sample stride.
    first = np.concatenate([coarse_cells * span, (ref_cells[:, None] * span + octs * BRICK)
                            .reshape(-1, 3)]).astype(np.int64)
    stride = np.concatenate([np.full(n_coarse, 2), np.ones(8 * n_ref, int)])
    k = np.arange(APRON)
    pool = np.empty((len(first), APRON, APRON, APRON), dtype)
    for c0 in range(0, len(first), 4096):  # chunks keep the gather's index arrays small
        f, s = first[c0 : c0 + 4096], stride[c0 : c0 + 4096, None]
        ix, iy, iz = (f[:, d, None] + s * k for d in range(3))
        pool[c0 : c0 + 4096] = padded[ix[:, :, None, None], iy[:, None, :, None],
                                      iz[:, None, None, :]]
    lattice_origin = np.asarray(origin, np.float64) - m * spacing
    return SDFGrid(
        origin=jnp.asarray(lattice_origin, jnp.float32),
        spacing=jnp.asarray(spacing, jnp.float32),
        table=jnp.asarray(table),
        subtable=jnp.asarray(subtable),
        pool=jnp.asarray(pool.ravel()),
        far=jnp.asarray(far, jnp.float32),
        band=jnp.asarray(band, jnp.float32),
    )


def dense_from_grid(grid: SDFGrid) -> tuple[np.ndarray, np.ndarray]:
    """The grid's samples on its coarse lattice, as one dense volume (numpy).

    Reads the pool directly (no interpolation): a coarse brick gives its own
    samples, a refined one every other sample of its fine bricks, an empty
    one ``far``. For voxelising a generated airway at twice its fine spacing.

    Returns:
      values: (8 nx, 8 ny, 8 nz) float32, metres, at ``origin + 2 h (i, j, k)``.
      origin: (3,) float64, metres: the grid's origin.
    """
    table = np.asarray(grid.table)
    sub = np.asarray(grid.subtable)
    pool = np.asarray(grid.pool, np.float32).reshape(-1, APRON, APRON, APRON)
    nx, ny, nz = table.shape
    out = np.full((nx, ny, nz, BRICK, BRICK, BRICK), float(grid.far), np.float32)
    cells = np.argwhere(table >= 0)
    out[tuple(cells.T)] = pool[table[tuple(cells.T)], :BRICK, :BRICK, :BRICK]
    ref = np.argwhere(table <= -2)
    half = BRICK // 2
    for ox in range(2):
        for oy in range(2):
            for oz in range(2):
                ids = sub[-2 - table[tuple(ref.T)], ox, oy, oz]
                out[tuple(ref.T) + (slice(ox * half, (ox + 1) * half),
                                    slice(oy * half, (oy + 1) * half),
                                    slice(oz * half, (oz + 1) * half))] = (
                    pool[ids, :BRICK:2, :BRICK:2, :BRICK:2])
    vol = out.transpose(0, 3, 1, 4, 2, 5).reshape(nx * BRICK, ny * BRICK, nz * BRICK)
    return vol, np.asarray(grid.origin, np.float64)
