"""Surface mesh of the lumen: marching cubes of the baked SDF.

Owns the conversion SDF grid -> watertight ``trimesh.Trimesh`` (STL, OBJ or
PLY export). The grid reads positive (tissue) everywhere outside its band, so
the zero level set is closed and the mesh is watertight by construction; we
check it anyway.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from jaxbroncho.airways.sdf import SDFGrid, grid_distance

MESH_FORMATS = (".stl", ".obj", ".ply")


def sample_dense(
    grid: SDFGrid,
    lo: np.ndarray,
    spacing: float,
    shape: tuple[int, int, int],
    chunk: int = 1 << 20,
    progress: bool = True,
) -> np.ndarray:
    """The grid's SDF on a dense lattice ``lo + spacing * (i, j, k)`` (metres).

    ``progress`` shows a progress bar of x-planes done on stderr.
    """
    lookup = jax.jit(jax.vmap(lambda p: grid_distance(grid, p)))
    ii = [np.arange(n, dtype=np.float32) * spacing + lo[d] for d, n in enumerate(shape)]
    out = np.empty(shape, np.float32)
    plane = shape[1] * shape[2]
    rows = max(1, chunk // plane)
    yz = np.stack(np.meshgrid(ii[1], ii[2], indexing="ij"), -1).reshape(-1, 2)
    bar = tqdm(total=shape[0], desc="mesh SDF samples", unit="plane", disable=not progress,
               leave=False)
    for x0 in range(0, shape[0], rows):
        xs = ii[0][x0 : x0 + rows]
        pts = np.concatenate([np.repeat(xs, len(yz))[:, None], np.tile(yz, (len(xs), 1))], 1)
        n = len(pts)
        pad = rows * plane - n
        vals = lookup(jnp.asarray(np.pad(pts, ((0, pad), (0, 0)), mode="edge")))
        out[x0 : x0 + len(xs)] = np.asarray(vals)[:n].reshape(len(xs), shape[1], shape[2])
        bar.update(len(xs))
    bar.close()
    return out


def lumen_box(grid: SDFGrid, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """World box (lo, hi) of the grid's refined bricks, which contain the lumen."""
    table = np.asarray(grid.table)
    cells = np.argwhere(table <= -2)
    bs = 16 * float(grid.spacing)  # coarse brick edge (8 cells at 2 h)
    org = np.asarray(grid.origin, np.float64)
    return org + cells.min(0) * bs - margin, org + (cells.max(0) + 1) * bs + margin


def grid_mesh(grid: SDFGrid, factor: int = 2, progress: bool = True):
    """Watertight triangle mesh of the lumen wall (the SDF's zero level set).

    Args:
      grid: baked SDF.
      factor: marching-cubes spacing as a multiple of the grid's fine spacing.
      progress: show the SDF sampling's progress bar on stderr.
    Returns:
      ``trimesh.Trimesh`` in metres, world frame, normals pointing into the
      tissue (outward from the lumen).
    """
    import trimesh
    from skimage import measure

    if factor not in (1, 2, 4):
        raise ValueError(f"mesh factor must be 1, 2 or 4, got {factor!r}")
    h = float(grid.spacing) * factor
    lo, hi = lumen_box(grid, 2 * h)
    shape = tuple(int(n) for n in np.ceil((hi - lo) / h).astype(int) + 1)
    vol = sample_dense(grid, lo, h, shape, progress=progress)
    # Close the volume so the surface cannot run off its edge.
    vol = np.pad(vol, 1, constant_values=float(grid.far))
    verts, faces, _, _ = measure.marching_cubes(vol, level=0.0, spacing=(h, h, h))
    # marching_cubes already shares vertices between faces; merging by distance
    # (trimesh's process) would fuse near-coincident vertices and tear the surface.
    mesh = trimesh.Trimesh(vertices=verts + lo - h, faces=faces, process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def export_mesh(mesh, path: str) -> None:
    """Write ``mesh`` as STL, OBJ or PLY (chosen by the file suffix)."""
    suffix = path[path.rfind(".") :].lower() if "." in path else ""
    if suffix not in MESH_FORMATS:
        raise ValueError(f"mesh file {path!r}: use one of {', '.join(MESH_FORMATS)}")
    mesh.export(path)


def voxelise(vertices: np.ndarray, faces: np.ndarray, pitch: float, margin: float):
    """Inside/outside of a closed triangle mesh at the centres of a voxel lattice.

    Casts one ray along +z per (x, y) column of the lattice, finds where it
    crosses each triangle (edge functions on the xy projection) and counts
    crossings: a voxel centre is inside when an odd number lie below it. The
    columns sit a small irrational fraction of a voxel off the lattice's
    exact positions (under 2% of a voxel), so a ray never runs exactly
    through a mesh vertex or edge of a mesh made on the same lattice (a
    marching-cubes surface). Triangles are split to at most 4 voxels a side
    first, so each covers few columns.

    Args:
      vertices: (V, 3) float, metres, world frame.
      faces: (F, 3) int: triangles (orientation is not used).
      pitch: metres: voxel edge.
      margin: metres of empty lattice kept around the mesh's bounds.
    Returns:
      mask: (nx, ny, nz) bool, inside the mesh.
      origin: (3,) float64, metres: world position of voxel (0, 0, 0).
      odd: number of columns with an odd number of crossings (an open
        mesh), left empty.
    """
    import trimesh

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    v, f = trimesh.remesh.subdivide_to_size(v, f, max_edge=4 * pitch)
    lo = v.min(0) - margin
    shape = np.ceil((v.max(0) + margin - lo) / pitch).astype(int) + 1
    tri = (v[f] - lo) / pitch  # lattice units
    shift = np.array([0.0137, 0.0071])  # the columns' offset, voxels
    xy = tri[:, :, :2] - shift
    i0 = np.ceil(xy[:, :, 0].min(1)).astype(int)
    i1 = np.floor(xy[:, :, 0].max(1)).astype(int)
    j0 = np.ceil(xy[:, :, 1].min(1)).astype(int)
    j1 = np.floor(xy[:, :, 1].max(1)).astype(int)
    cols, zs = [], []
    for di in range(int((i1 - i0).max(initial=-1)) + 1):
        for dj in range(int((j1 - j0).max(initial=-1)) + 1):
            sel = np.flatnonzero((i0 + di <= i1) & (j0 + dj <= j1))
            if sel.size == 0:
                continue
            px, py = (i0[sel] + di).astype(np.float64), (j0[sel] + dj).astype(np.float64)
            a, b, c = (xy[sel, k] for k in range(3))
            w = []
            for p0, p1 in ((b, c), (c, a), (a, b)):
                w.append((p1[:, 0] - p0[:, 0]) * (py - p0[:, 1])
                         - (p1[:, 1] - p0[:, 1]) * (px - p0[:, 0]))
            w = np.stack(w, 1)
            area = w.sum(1)
            inside = (np.all(w > 0, 1) | np.all(w < 0, 1)) & (np.abs(area) > 1e-12)
            if not inside.any():
                continue
            bary = w[inside] / area[inside, None]
            z = (bary * tri[sel[inside], :, 2]).sum(1)
            cols.append(np.stack([px[inside], py[inside]], 1).astype(np.int64))
            zs.append(z)
    mask = np.zeros(shape, bool)
    if not cols:
        return mask, lo, 0
    col = np.concatenate(cols)
    z = np.concatenate(zs)
    key = col[:, 0] * shape[1] + col[:, 1]
    order = np.lexsort((z, key))
    key, z = key[order], z[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    counts = np.diff(np.r_[starts, len(key)])
    odd = int((counts % 2 == 1).sum())
    zk = np.arange(shape[2], dtype=np.float64)
    for s, n in zip(starts, counts, strict=True):
        if n % 2:
            continue
        i, j = divmod(int(key[s]), int(shape[1]))
        below = np.searchsorted(z[s : s + n], zk)  # crossings below each voxel centre
        mask[i, j] = below % 2 == 1
    return mask, lo, odd
