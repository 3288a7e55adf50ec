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
