"""Distance fields as the renderer reads them.

The tracer asks a field for two things at one point: the signed distance
(negative in the lumen, metres) and, once per ray at the hit, the distance
with its gradient (the wall normal). Three fields answer:

* ``GridField``: the airway's baked ``SDFGrid`` read through the airway
  layer's own lookup (float32, sparse bricks). The reference.
* ``RenderGrid``: the renderer's own copy of the field, sampled from any
  of the others by ``bake_render_grid``: coarser (0.5 mm), half precision,
  only the lumen and a thin band of tissue, so that it stays in cache; and
  with a choice of memory layout. Built here, in render code, from values
  only (the airway layer's storage format is not read).
* ``AnalyticField``: the analytic capsule union (slow, exact; for tests).

All are pytrees; all lookups take one point (3,) and are jittable,
vmappable and differentiable in the point. This module knows nothing of
cameras or shading.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from tqdm import tqdm

from jaxbroncho.airways.sdf import (
    APRON,
    BRICK,
    Capsules,
    SDFGrid,
    analytic_distance,
    grid_distance,
    grid_distance_and_gradient,
)
from jaxbroncho.checks import check_number


@struct.dataclass
class GridField:
    """The baked grid, read with the airway layer's trilinear lookup."""

    grid: SDFGrid

    def distance(self, p: jax.Array) -> jax.Array:
        """p: (3,) metres -> () metres, negative in the lumen."""
        return grid_distance(self.grid, p)

    def distance_and_gradient(self, p: jax.Array) -> tuple[jax.Array, jax.Array]:
        """p: (3,) metres -> (() metres, (3,) unitless gradient)."""
        return grid_distance_and_gradient(self.grid, p)


@struct.dataclass
class AnalyticField:
    """The analytic smooth union of tapered capsules.

    Attributes:
      caps: the capsule set.
      far: () float, metres: clamp value away from the airways.
    """

    caps: Capsules
    far: jax.Array

    def distance(self, p: jax.Array) -> jax.Array:
        """p: (3,) metres -> () metres, negative in the lumen."""
        return analytic_distance(self.caps, p, self.far)

    def distance_and_gradient(self, p: jax.Array) -> tuple[jax.Array, jax.Array]:
        """p: (3,) metres -> (() metres, (3,) unitless gradient)."""
        return jax.value_and_grad(self.distance)(p)


@struct.dataclass
class RenderGrid:
    """The renderer's own sparse brick grid of the SDF (see ``bake_render_grid``).

    Bricks of ``BRICK``**3 cells; a brick table maps each brick cell of the
    box to its data, and empty bricks map to one extra brick that reads
    ``far`` everywhere, so a lookup never branches.

    Attributes:
      origin: (3,) float32, metres: world position of sample (0, 0, 0).
      spacing: () float32, metres: sample spacing h.
      inv_spacing: () float32, 1/metres.
      table: (nx, ny, nz) int32: data brick of each brick cell (the last
        brick is the empty one).
      data: float16 or float32, metres. ``layout == "pool"``:
        (nbricks * 9**3,) samples with a one-sample apron, C order (brick, i,
        j, k). ``layout == "cells"``: (nbricks * 8**3, 8), the eight corners
        of every cell in (dx, dy, dz) C order, so a lookup is one contiguous
        read.
      far: () float32, metres: the value of empty space (tissue beyond the
        band; the lumen is always stored).
      layout: "pool" or "cells" (static).
    """

    origin: jax.Array
    spacing: jax.Array
    inv_spacing: jax.Array
    table: jax.Array
    data: jax.Array
    far: jax.Array
    layout: str = struct.field(pytree_node=False, default="pool")

    @property
    def nbytes(self) -> int:
        return int(self.data.size * self.data.dtype.itemsize + self.table.size * 4)

    def _corners(self, p: jax.Array, one_read: bool = False) -> tuple[list, list]:
        """Corner samples and cell fractions at p (3,) metres.

        Returns eight () corner values, metres, in (dx, dy, dz) C order, and
        the three () fractions. Written on the point's components, with shifts
        and masks for the brick arithmetic and one scalar read a corner:
        under vmap, (3,)- and (8,)-vectors become (N, 3) and (N, 8) arrays
        whose strided minor axis keeps XLA:CPU from fusing the lookup into
        one vectorised loop (docs/log/render.md measures the difference).
        ``one_read`` (cells layout) reads the eight corners as one (8,) row
        instead: outside a loop, where the corners feed several kernels,
        XLA:CPU would otherwise run eight gathers, each missing the cache.
        """
        ncell = [n * BRICK for n in self.table.shape]
        iu, f = [], []
        for k in range(3):
            u = (p[k] - self.origin[k]) * self.inv_spacing
            # Clamp in integers: also maps a NaN point into the box.
            i = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, ncell[k] - 1)
            iu.append(i)
            f.append(jnp.clip(u - i.astype(p.dtype), 0.0, 1.0))
        nx, ny, nz = self.table.shape
        brick = ((iu[0] >> 3) * ny + (iu[1] >> 3)) * nz + (iu[2] >> 3)
        bid = self.table.reshape(-1).at[brick].get(mode="promise_in_bounds")
        local = [i & (BRICK - 1) for i in iu]
        flat = self.data.reshape(-1)
        if self.layout == "cells":
            cell = bid * BRICK**3 + (local[0] * BRICK + local[1]) * BRICK + local[2]
            if one_read:
                row = self.data.at[cell].get(mode="promise_in_bounds").astype(p.dtype)
                return [row[k] for k in range(8)], f
            idx = [cell * 8 + k for k in range(8)]
        else:
            base = bid * APRON**3 + (local[0] * APRON + local[1]) * APRON + local[2]
            idx = [base + int(o) for o in _POOL_OFFSETS]
        v = [flat.at[i].get(mode="promise_in_bounds").astype(p.dtype) for i in idx]
        return v, f

    def distance(self, p: jax.Array) -> jax.Array:
        """p: (3,) metres -> () metres, negative in the lumen (trilinear)."""
        v, f = self._corners(p)
        return _trilinear_with_gradient(v, f, self.inv_spacing)[0]

    def distance_and_gradient(self, p: jax.Array) -> tuple[jax.Array, jax.Array]:
        """p: (3,) metres -> (() metres, (3,) unitless gradient).

        The trilinear interpolant's own gradient, from the same eight
        corners (one read). It jumps slightly across cell faces; shading
        that wants smooth normals takes ``central_gradient`` instead.
        """
        v, f = self._corners(p, one_read=True)
        return _trilinear_with_gradient(v, f, self.inv_spacing)


def _trilinear_with_gradient(v, f, inv_h):
    """Trilinear value and gradient from eight corners and three fractions.

    v: eight () corner values in (dx, dy, dz) C order; f: three () cell
    fractions in [0, 1]; inv_h: () 1/metres. Returns (() value, (3,)
    gradient * inv_h). Scalars throughout (see ``RenderGrid._corners``);
    XLA drops the gradient where only the value is used.
    """
    fx, fy, fz = f
    # Along x (corner k and k + 4), then y, then z, keeping the differences.
    x = [v[k] + (v[k + 4] - v[k]) * fx for k in range(4)]  # (y, z) = 00, 01, 10, 11
    dx = [v[k + 4] - v[k] for k in range(4)]
    y0 = x[0] + (x[2] - x[0]) * fy
    y1 = x[1] + (x[3] - x[1]) * fy
    dxy0 = dx[0] + (dx[2] - dx[0]) * fy
    dxy1 = dx[1] + (dx[3] - dx[1]) * fy
    d = y0 + (y1 - y0) * fz
    gx = dxy0 + (dxy1 - dxy0) * fz
    gy = (x[2] - x[0]) + ((x[3] - x[1]) - (x[2] - x[0])) * fz
    gz = y1 - y0
    return d, jnp.stack([gx * inv_h, gy * inv_h, gz * inv_h])


def central_gradient(field, p: jax.Array, h: float) -> jax.Array:
    """Gradient of ``field.distance`` at p (3,) metres by a tetrahedral difference.

    Four lookups at p + h k for the corners k of a tetrahedron; continuous
    in p for any trilinear field (unlike its own gradient), so it shades
    without cell facets. h: metres, about the field's spacing.
    Returns (3,), unitless.
    """
    k = jnp.array(
        [[1.0, -1.0, -1.0], [-1.0, -1.0, 1.0], [-1.0, 1.0, -1.0], [1.0, 1.0, 1.0]], p.dtype
    )
    v = jnp.stack([field.distance(p + h * k[i]) for i in range(4)])
    return jnp.sum(k * v[:, None], axis=0) / (4.0 * h)


_POOL_OFFSETS = np.array(
    [dx * APRON**2 + dy * APRON + dz for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)], np.int32
)


def _distances(field, chunk: int):
    """A function (n, 3) float32 points -> (n,) float32 distances of ``field``.

    One jitted ``vmap`` of ``field.distance`` over fixed-size chunks (one
    trace; the last chunk is padded), with the field as an argument rather
    than a baked constant, so a large grid is not compiled into the program.
    """
    fn = jax.jit(jax.vmap(lambda f, p: f.distance(p), in_axes=(None, 0)))

    def evaluate(pts: np.ndarray) -> np.ndarray:
        out = np.empty(len(pts), np.float32)
        for s in range(0, len(pts), chunk):
            block = pts[s:s + chunk]
            pad = np.zeros((chunk, 3), np.float32)
            pad[: len(block)] = block
            out[s:s + len(block)] = np.asarray(fn(field, jnp.asarray(pad)))[: len(block)]
        return out

    return evaluate


def bake_render_grid(
    field,
    lo,
    hi,
    spacing: float = 0.5e-3,
    band: float = 1.5e-3,
    dtype=jnp.float16,
    layout: str = "pool",
    chunk: int = 1 << 18,
    progress: bool = True,
) -> RenderGrid:
    """Sample any distance field into the renderer's brick grid.

    Only the field's values are read (``field.distance``), never its storage,
    so this works for the airway grid of any format and for analytic fields.
    The camera needs the lumen and a thin band of tissue (for the wall's
    normal and to catch steps that overshoot): bricks whose centre lies more
    than ``band`` + half a brick diagonal outside the wall are dropped, which
    keeps the grid small enough to stay in cache. Half precision stores
    |d| < 16 mm to within 8 um (2**-11 relative), finer near the wall.

    Args:
      field: a pytree field (``GridField``, ``AnalyticField``) with
        ``distance(p)``, p (3,) metres -> () metres. Where it is clamped below
        ``band`` + half a brick diagonal the first pass cannot drop bricks,
        and every brick's samples are read (same result, slower).
      lo, hi: (3,) float, metres: box to cover.
      spacing: sample spacing h, metres, > 0.
      band: metres, >= 2 h: tissue kept outside the wall.
      dtype: float16 or float32 storage.
      layout: "pool" (9**3 samples a brick) or "cells" (8 corners a cell).
      chunk: points per evaluation call.
      progress: show a progress bar of bricks sampled on stderr.
    Returns:
      the grid.
    """
    check_number("bake_render_grid", "spacing", spacing, 0.0, math.inf, lo_open=True,
                 hi_open=True)
    check_number("bake_render_grid", "band", band, 2 * spacing, math.inf, hi_open=True)
    if layout not in ("pool", "cells"):
        raise ValueError(f"bake_render_grid layout must be 'pool' or 'cells', got {layout!r}")
    lo = np.asarray(lo, np.float64)
    hi = np.asarray(hi, np.float64)
    bs = BRICK * spacing
    origin = lo - 0.5 * bs
    shape = np.ceil((hi - origin) / bs).astype(int) + 1
    evaluate = _distances(field, chunk)
    # 1. Bricks that may hold the lumen or the band (the SDF is 1-Lipschitz).
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    centres = (origin + (idx + 0.5) * bs).astype(np.float32)
    reach = band + 0.5 * np.sqrt(3.0) * bs
    active = idx[evaluate(centres) <= reach]
    # 2. Their samples (with the apron), a chunk of bricks at a time: a field
    # clamped below ``reach`` makes every brick active (50M samples for the
    # test airway), and holding all their points at once took gigabytes.
    local = np.stack(np.meshgrid(*[np.arange(APRON)] * 3, indexing="ij"), -1).reshape(-1, 3)
    far = float(max(2.0 * band, 4.0 * spacing))
    per = max(1, chunk // APRON**3)  # bricks per pass
    kept_coords, kept_vals = [], []
    bar = tqdm(total=len(active), desc="render field", unit="brick", disable=not progress,
               leave=False)
    for s in range(0, len(active), per):
        part = active[s:s + per]
        pts = (origin + (part[:, None, :] * BRICK + local[None]) * spacing).reshape(-1, 3)
        vals = evaluate(pts.astype(np.float32)).reshape(-1, APRON, APRON, APRON)
        vals = np.minimum(vals, far)
        keep = vals.min(axis=(1, 2, 3)) <= band
        kept_coords.append(part[keep])
        kept_vals.append(vals[keep])
        bar.update(len(part))
    bar.close()
    coords = np.concatenate(kept_coords + [np.zeros((0, 3), int)])
    vals = np.concatenate(kept_vals + [np.zeros((0, APRON, APRON, APRON), np.float32)])
    n = len(coords)
    table = np.full(shape, n, np.int32)  # brick n: the empty brick
    table[tuple(coords.T)] = np.arange(n, dtype=np.int32)
    vals = np.concatenate([vals, np.full((1, APRON, APRON, APRON), far, np.float32)])
    if layout == "cells":
        corners = [
            vals[:, dx:dx + BRICK, dy:dy + BRICK, dz:dz + BRICK]
            for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)
        ]
        data = np.stack(corners, axis=-1).reshape(-1, 8)
    else:
        data = vals.reshape(-1)
    return RenderGrid(
        origin=jnp.asarray(origin, jnp.float32),
        spacing=jnp.asarray(spacing, jnp.float32),
        inv_spacing=jnp.asarray(1.0 / spacing, jnp.float32),
        table=jnp.asarray(table),
        data=jnp.asarray(data, dtype),
        far=jnp.asarray(far, jnp.float32),
        layout=layout,
    )


def render_grid_from_sdf(grid: SDFGrid, **kwargs) -> RenderGrid:
    """``bake_render_grid`` of an airway ``SDFGrid`` over its whole box."""
    lo, hi = grid.bounds
    return bake_render_grid(GridField(grid), lo, hi, **kwargs)
