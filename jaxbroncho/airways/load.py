"""Import a user's airway: a CT label map or a surface mesh -> an ``Airway`` case file.

``python -m jaxbroncho.airways.load PATH --out case.npz`` reads a binary
airway label map (NIfTI ``.nii``/``.nii.gz`` through nibabel, honouring the
affine's spacing and orientation, or ``.npy`` with ``--spacing``) or a
surface mesh (STL, OBJ or PLY through trimesh, voxelised), and writes the
same airway model the generator produces: the SDF grid from the mask's
signed Euclidean distance transform, the centerline tree by 3-D
skeletonisation (``centerline.py``), radii, generations and lobe labels.
Every ``--case`` option then takes the file (``--case case.npz``).

Owns the file formats, orientation and units, the checks of bad input, and
the pipeline mask -> distance -> skeleton -> tree + grid. Knows nothing of
robots, cameras or RL.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import warnings
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from jaxbroncho.airways import centerline
from jaxbroncho.airways import sdf as sdf_lib
from jaxbroncho.airways.airway import Airway, save_case, tree_capsules
from jaxbroncho.airways.centerline import AirwayImportWarning
from jaxbroncho.airways.config import LOBE_NAMES, AirwayConfig
from jaxbroncho.checks import check_number

MASK_SUFFIXES = (".nii", ".nii.gz", ".npy")
MESH_SUFFIXES = (".stl", ".obj", ".ply")
WORLD_AXES = "LAS"  # jaxbroncho's frame: x to the patient's left, y anterior, z cranial
# Working memory per voxel of the isotropic box: the float32 distance and its
# smoothed copy, scipy's float64 distance and int32 feature transform, the
# masks, and the input itself. Measured: 4.05 GB peak importing the default
# tree's 0.5 mm mask (a 447 x 278 x 531 box, 61 B per voxel).
BYTES_PER_VOXEL = 64
TRACHEA_DIAMETER = (8e-3, 35e-3)  # metres: plausible adult lumen, for the unit checks


@dataclasses.dataclass(frozen=True)
class ImportConfig:
    """How a label map or a mesh becomes an airway (units in brackets).

    Attributes:
      resolution: isotropic voxel edge of the skeleton and of the SDF grid's
        fine level; the input is resampled to it [m, 0.1-0.5 mm].
      smooth: Gaussian sigma applied to the signed distance within a voxel
        or two of the wall (``smooth_wall``), which rounds the staircase of a
        voxel mask [voxels of ``resolution``, 0-3].
      band: accurate SDF band outside the wall [m, 1-20 mm].
      points_per_branch: centerline samples per branch [2-16].
      spur_ratio: a terminal skeleton chain shorter than ``spur_ratio`` lumen
        radii (at its branch point) plus ``spur_min`` is a spur [0-5].
      spur_min: [m, 0-10 mm; default two voxels].
      max_bytes: refuse inputs whose working volumes would need more memory,
        before allocating them [bytes].
      label: the label value of the airway (default: every non-zero voxel).
    """

    resolution: float = 0.5e-3
    smooth: float = 1.0
    band: float = 5e-3
    points_per_branch: int = 8
    spur_ratio: float = 1.0
    spur_min: float | None = None
    max_bytes: int = 8 * 2**30
    label: int | None = None

    def __post_init__(self):
        def chk(name, value, lo, hi, integer=False):
            check_number("ImportConfig", name, value, lo, hi, integer=integer)

        chk("resolution", self.resolution, 0.1e-3, 0.5e-3)
        chk("smooth", self.smooth, 0.0, 3.0)
        chk("band", self.band, 1e-3, 2e-2)
        chk("points_per_branch", self.points_per_branch, 2, 16, integer=True)
        chk("spur_ratio", self.spur_ratio, 0.0, 5.0)
        if self.spur_min is not None:
            chk("spur_min", self.spur_min, 0.0, 1e-2)
        chk("max_bytes", self.max_bytes, 2**20, 2**40, integer=True)
        if self.label is not None:
            chk("label", self.label, 1, 2**31 - 1, integer=True)


@dataclasses.dataclass(frozen=True)
class Volume:
    """A label map read into the world frame's axes.

    Attributes:
      mask: (nx, ny, nz) bool: airway voxels, axes along world x, y, z.
      spacing: (3,) float, metres: voxel edges along x, y, z.
      origin: (3,) float, metres, world frame: centre of voxel (0, 0, 0).
      to_world: (4, 4) float: the input file's own voxel index (i, j, k, 1)
        to world metres, for ``--root``.
    """

    mask: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray
    to_world: np.ndarray


def _suffix(path: str) -> str:
    p = path.lower()
    return ".nii.gz" if p.endswith(".nii.gz") else os.path.splitext(p)[1]


def _axes_affine(axes: str, spacing) -> np.ndarray:
    """(4, 4) RAS affine of an array whose axes point along ``axes`` (e.g. 'LAS', 'SPL')."""
    import nibabel as nib

    codes = tuple(str(axes).upper())
    try:
        ornt = nib.orientations.axcodes2ornt(codes)
    except Exception:
        ornt = None
    if ornt is None or len(codes) != 3 or np.isnan(ornt).any():
        raise ValueError(f"axes {axes!r}: give three letters, one of L/R, A/P, S/I each, "
                         "e.g. LAS (jaxbroncho's frame) or RAS")
    aff = np.eye(4)
    aff[:3, :3] = 0.0
    for i, (axis, sign) in enumerate(ornt):
        aff[int(axis), i] = sign * spacing[i]
    return aff


def _reorient(data: np.ndarray, affine: np.ndarray, unit: float) -> Volume:
    """Permute and flip ``data`` so its axes run along world x, y, z (``WORLD_AXES``)."""
    import nibabel as nib

    ornt = nib.orientations.io_orientation(affine)
    xf = nib.orientations.ornt_transform(ornt, nib.orientations.axcodes2ornt(tuple(WORLD_AXES)))
    out = nib.orientations.apply_orientation(data, xf)
    aff = affine @ nib.orientations.inv_ornt_aff(xf, data.shape)
    las = np.diag([-1.0, 1.0, 1.0, 1.0]) @ aff  # RAS -> jaxbroncho's LAS frame
    cols = las[:3, :3]
    spacing = np.linalg.norm(cols, axis=0)
    if np.any(spacing <= 0):
        raise ValueError("the label map's affine has a zero voxel size")
    cos = np.abs(np.diag(cols)) / spacing
    if np.degrees(np.arccos(np.clip(cos.min(), -1, 1))) > 1.0:
        warnings.warn("the label map's affine is oblique; it is read along its nearest "
                      "axis-aligned orientation", AirwayImportWarning, stacklevel=3)
    to_world = np.diag([-1.0, 1.0, 1.0, 1.0]) @ affine
    to_world[:3] *= unit
    return Volume(np.asarray(out), spacing * unit, las[:3, 3] * unit, to_world)


def read_label_map(path: str, spacing=None, axes: str | None = None, label=None) -> Volume:
    """Read a NIfTI or ``.npy`` airway label map into the world frame.

    Args:
      path: ``.nii``, ``.nii.gz`` (spacing, orientation and units from the
        header) or ``.npy`` (with ``spacing``).
      spacing: for ``.npy``: voxel edge(s) in millimetres, one or three
        numbers (along the array's axes).
      axes: for ``.npy``: where the array's axes point, three letters (default
        'LAS': x to the patient's left, y anterior, z cranial, jaxbroncho's
        frame; a NIfTI-style array is 'RAS').
      label: the airway's label value (default: every non-zero voxel).
    Raises:
      ValueError: an unknown suffix, a missing file, a .npy without spacing,
        an array that is not 3-D.
    """
    import nibabel as nib

    if not os.path.isfile(path):
        raise ValueError(f"label map {path!r} does not exist")
    suffix = _suffix(path)
    if suffix == ".npy":
        if spacing is None:
            raise ValueError(f"{path}: a .npy label map needs its voxel spacing (--spacing, mm)")
        data = np.load(path, mmap_mode="r", allow_pickle=False)
        sp = np.broadcast_to(np.asarray(spacing, np.float64), (3,))
        if np.any(sp <= 0):
            raise ValueError(f"spacing {spacing!r} mm must be positive")
        affine, unit = _axes_affine(axes or WORLD_AXES, sp), 1e-3
    elif suffix in (".nii", ".nii.gz"):
        if spacing is not None or axes is not None:
            raise ValueError(f"{path}: a NIfTI file has its own spacing and orientation; "
                             "--spacing and --axes are for .npy")
        img = nib.load(path)
        data = np.asanyarray(img.dataobj)
        affine = np.asarray(img.affine, np.float64)
        units = img.header.get_xyzt_units()[0]
        unit = {"meter": 1.0, "micron": 1e-6}.get(units, 1e-3)  # mm or unknown -> mm
    else:
        raise ValueError(f"{path}: unknown label-map type; use one of {', '.join(MASK_SUFFIXES)}")
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise ValueError(f"{path}: the label map must be 3-D, got shape {data.shape}")
    mask = np.asarray(data == label) if label is not None else np.asarray(data != 0)
    return _reorient(mask, affine, unit)


def _open_edges(mesh) -> int:
    """Number of mesh edges used by an odd number of triangles (a hole's rim)."""
    _, counts = np.unique(mesh.edges_sorted, axis=0, return_counts=True)
    return int((counts % 2 == 1).sum())


def read_mesh(path: str, units: str | None = None, axes: str = "LPS"):
    """Read a closed surface mesh into world metres; repair it or fail clearly.

    Args:
      path: STL, OBJ or PLY.
      units: 'mm' or 'm'; default: detected from its size (an airway tree
        spans 30-400 mm, and its trachea is 8-35 mm wide: a mesh spanning
        less than 1 unit is in metres, 20-2000 units in millimetres, and
        anything between must be told).
      axes: where the mesh's x, y, z point (default 'LPS', DICOM's and 3D
        Slicer's model export; jaxbroncho's own meshes are 'LAS').
    Returns:
      vertices: (V, 3) float64, metres, world frame.
      faces: (F, 3) int.
      to_world: (4, 4) float: mesh coordinates -> world metres (for ``--root``).
    Raises:
      ValueError: unreadable, empty, not watertight after trimesh's repairs,
        or of undecidable units.
    """
    import trimesh

    if not os.path.isfile(path):
        raise ValueError(f"mesh {path!r} does not exist")
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as err:  # trimesh raises many types for a bad file
        raise ValueError(f"mesh {path!r} cannot be read: {err}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"mesh {path!r} has no triangles")
    # Voxelising counts ray crossings, so the surface must be closed (every
    # edge in an even number of triangles); edges shared by four triangles
    # (where two tubes touch, or merged duplicate vertices) do no harm.
    if _open_edges(mesh):
        mesh.merge_vertices()
        trimesh.repair.fill_holes(mesh)
        if n_open := _open_edges(mesh):
            raise ValueError(
                f"mesh {path!r} is not watertight ({n_open} open edges after trimesh's "
                "hole filling): close it (e.g. in 3D Slicer or MeshLab) or import the label map")
        warnings.warn(f"mesh {path!r} was not watertight; holes filled by trimesh",
                      AirwayImportWarning, stacklevel=2)
    extent = float(np.ptp(mesh.vertices, axis=0).max())
    if units is None:
        if extent < 1.0:
            units = "m"
            warnings.warn(f"mesh {path!r} spans {extent:.3g} units: read as metres (pass "
                          "--units mm if it is not)", AirwayImportWarning, stacklevel=2)
        elif 20.0 <= extent <= 2000.0:
            units = "mm"
        else:
            raise ValueError(f"mesh {path!r} spans {extent:.3g} units, too large for metres and "
                             "too small for millimetres: pass --units mm or --units m")
    if units not in ("mm", "m"):
        raise ValueError(f"units {units!r}: use 'mm' or 'm'")
    scale = 1e-3 if units == "mm" else 1.0
    to_world = _axes_affine(axes, np.ones(3))
    to_world = np.diag([-1.0, 1.0, 1.0, 1.0]) @ to_world  # RAS -> LAS
    v = np.asarray(mesh.vertices, np.float64) @ to_world[:3, :3].T * scale
    return v, np.asarray(mesh.faces), to_world * np.array([scale] * 3 + [1.0])[:, None]


def _largest_component(mask: np.ndarray, what: str) -> np.ndarray:
    labels, n = ndimage.label(mask, structure=np.ones((3, 3, 3), bool))
    if n <= 1:
        return mask
    sizes = np.bincount(labels.ravel())[1:]
    keep = int(np.argmax(sizes))
    warnings.warn(
        f"the {what} has {n} disconnected components; kept the largest ({sizes[keep]} voxels, "
        f"{100 * sizes[keep] / sizes.sum():.1f}% of the airway), dropped {n - 1} "
        f"({sizes.sum() - sizes[keep]} voxels)", AirwayImportWarning, stacklevel=3)
    return labels == keep + 1


def _check_memory(shape_iso, cfg: ImportConfig) -> None:
    n = int(np.prod(shape_iso))
    need = n * BYTES_PER_VOXEL
    if need > cfg.max_bytes:
        size = "x".join(str(int(s)) for s in shape_iso)
        raise ValueError(
            f"the airway's box is {size} voxels at {cfg.resolution * 1e3:.2f} mm ({n / 1e6:.0f}M "
            f"voxels), which needs about {need / 2**30:.1f} GiB, over the limit of "
            f"{cfg.max_bytes / 2**30:.1f} GiB: use a coarser resolution, crop the label map to "
            "the airway, or raise the limit (--max-gb)")


def signed_distance(mask: np.ndarray, spacing: float) -> np.ndarray:
    """(nx, ny, nz) float32, metres: signed distance of an isotropic mask (negative inside).

    Voxel centres inside read minus the distance to the nearest outside
    centre, plus half a voxel (the wall lies halfway between), and the
    outside likewise.
    """
    d = ndimage.distance_transform_edt(mask).astype(np.float32)
    d = np.where(mask, 0.5 - d, ndimage.distance_transform_edt(~mask).astype(np.float32) - 0.5)
    d *= np.float32(spacing)
    return d


def smooth_wall(raw: np.ndarray, sigma: float, res: float) -> np.ndarray:
    """The signed distance ``raw`` (metres, on a grid of edge ``res``) with the voxel
    staircase of its wall rounded by a Gaussian of ``sigma`` voxels (0: ``raw``
    itself).

    The smoothed field is used within one voxel of the wall, the raw distance
    from two voxels on, blended linearly between. A Gaussian of the whole field
    would also round off the distance's ridge on a tube's medial axis, where it
    reads about 1.25 sigma too shallow (0.63 mm at 0.5 mm voxels): a gen-4
    branch of 2.1 mm radius then read 1.25 mm deep at its centreline instead
    of 1.88, and the 1.3 mm endoscope touched the wall on the axis, so the
    explorer could not enter it.
    """
    if not sigma:
        return raw
    out = ndimage.gaussian_filter(raw, sigma, mode="nearest")
    for x0 in range(0, raw.shape[0], 32):  # slabs: small temporaries
        r, s = raw[x0 : x0 + 32], out[x0 : x0 + 32]
        w = np.clip(np.abs(r) / np.float32(res) - 1.0, 0.0, 1.0)
        s += w * (r - s)
    return out


def _isotropic(mask: np.ndarray, spacing: np.ndarray, res: float) -> np.ndarray:
    """Resample a mask with voxel edges ``spacing`` (3,) m to cubes of ``res`` m.

    Trilinear interpolation of the mask, thresholded at one half, so the wall
    stays halfway between inside and outside voxels along every axis. Voxel
    (0, 0, 0) stays where it was.
    """
    if np.allclose(spacing, res, rtol=1e-6):
        return mask
    extent = (np.asarray(mask.shape) - 1) * spacing
    shape = np.floor(extent / res + 1e-9).astype(int) + 1
    out = np.empty(shape, bool)
    src = mask.astype(np.float32)
    axes = [np.arange(n) * res / spacing[d] for d, n in enumerate(shape)]
    for x0 in range(0, shape[0], 16):  # slabs keep the coordinate arrays small
        xs = axes[0][x0 : x0 + 16]
        grid = np.meshgrid(xs, axes[1], axes[2], indexing="ij")
        out[x0 : x0 + len(xs)] = ndimage.map_coordinates(src, grid, order=1) > 0.5
    return out


def airway_from_mask(
    mask: np.ndarray,
    spacing,
    origin,
    config: ImportConfig = ImportConfig(),
    root=None,
    name: str = "imported",
    source: str = "",
) -> Airway:
    """Build an airway from a binary lumen mask.

    Args:
      mask: (nx, ny, nz) bool: airway voxels, axes along world x, y, z.
      spacing: (3,) float (or one), metres: voxel edges (may differ per axis).
      origin: (3,) float, metres, world frame: centre of voxel (0, 0, 0).
      config: the import settings.
      root: (3,) float, metres, world frame: a point near the top of the
        trachea (default: detected, see ``centerline.find_root``).
      name: the case name; source: the file it came from.
    Returns:
      the airway, moved so its entry (top of the trachea's centerline) is
      the origin, like a generated one.
    Raises:
      ValueError: an empty mask, a box too large for ``config.max_bytes``.
    Warns:
      AirwayImportWarning: components dropped, a trachea of implausible size.
    """
    mask = np.asarray(mask, bool)
    spacing = np.broadcast_to(np.asarray(spacing, np.float64), (3,))
    origin = np.asarray(origin, np.float64)
    if mask.ndim != 3:
        raise ValueError(f"the airway mask must be 3-D, got shape {mask.shape}")
    if not mask.any():
        raise ValueError("the airway mask is empty (no airway voxels)")
    res = config.resolution
    # Crop to the airway's box plus the SDF band and the smoothing's reach.
    lo = np.array([np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != d)))[[0, -1]]
                   for d in range(3)])
    margin = config.band + (3 + 3 * config.smooth) * res + spacing.max()
    pad = np.ceil(margin / spacing).astype(int)
    extent = (lo[:, 1] - lo[:, 0] + 1 + 2 * pad) * spacing
    _check_memory(np.ceil(extent / res).astype(int) + 1, config)
    box = mask[lo[0, 0] : lo[0, 1] + 1, lo[1, 0] : lo[1, 1] + 1, lo[2, 0] : lo[2, 1] + 1]
    box = np.pad(box, [(p, p) for p in pad])
    box_origin = origin + (lo[:, 0] - pad) * spacing
    box = _largest_component(box, "mask")
    box = ndimage.binary_fill_holes(box)  # cavities inside the lumen
    iso = _isotropic(box, spacing, res)
    del box
    raw = signed_distance(iso, res)
    del iso
    # The Gaussian rounds the voxel staircase of the wall (for contact normals
    # and shading), near the wall only; the radii come from the raw distance.
    sdf = smooth_wall(raw, config.smooth, res)
    # (Should smoothing cut off a thread-thin part, the skeleton keeps its
    # largest component.)
    tree, stats = centerline.tree_from_mask(
        sdf < 0, raw, box_origin, res, config.points_per_branch, root, config.spur_ratio,
        config.spur_min)
    del raw
    grid = sdf_lib.bake_dense(sdf, box_origin, res, band=config.band)
    del sdf
    # Move the entry (the root end of the trachea) to the origin.
    pts = np.asarray(tree.points, np.float64)
    entry = pts[0, 0].copy()
    tree = tree.replace(points=jnp.asarray(pts - entry, jnp.float32))
    grid = grid.replace(origin=jnp.asarray(np.asarray(grid.origin, np.float64) - entry,
                                           jnp.float32))
    axis = pts[0, -1] - pts[0, 0]
    trachea_d = 2 * float(np.median(np.asarray(tree.radius)[0]))
    if not TRACHEA_DIAMETER[0] <= trachea_d <= TRACHEA_DIAMETER[1]:
        warnings.warn(
            f"the trachea (the root branch) is {trachea_d * 1e3:.1f} mm wide, outside the adult "
            f"{TRACHEA_DIAMETER[0] * 1e3:.0f}-{TRACHEA_DIAMETER[1] * 1e3:.0f} mm: check the "
            "spacing and units, or the root (--root)", AirwayImportWarning, stacklevel=2)
    gen = np.asarray(tree.generation)
    cfg = AirwayConfig(
        name=name,
        max_generation=int(np.clip(gen.max(), 3, 10)),
        points_per_branch=config.points_per_branch,
        grid_spacing=res,
        grid_band=config.band,
        source=source,
    )
    stats = {
        "imported": True,
        "source": source,
        "resolution_mm": round(res * 1e3, 4),
        "entry_world_mm": [round(float(v) * 1e3, 3) for v in entry],
        "trachea_diameter_mm": round(trachea_d * 1e3, 2),
        **stats,
    }
    return Airway(
        tree=tree,
        caps=tree_capsules(tree, cfg.blend),
        grid=grid,
        entry=jnp.zeros(3, jnp.float32),
        entry_dir=jnp.asarray(axis / np.linalg.norm(axis), jnp.float32),
        config=cfg,
        stats=stats,
    )


def import_airway(
    path: str,
    config: ImportConfig = ImportConfig(),
    spacing=None,
    axes: str | None = None,
    units: str | None = None,
    root=None,
    name: str | None = None,
) -> Airway:
    """Read a label map or a mesh and build its airway (see the module docstring).

    Args:
      path: ``.nii``, ``.nii.gz``, ``.npy``, ``.stl``, ``.obj`` or ``.ply``.
      config: the import settings.
      spacing: .npy only: voxel edge(s), millimetres.
      axes: .npy (default 'LAS') or mesh (default 'LPS'): where the input's
        axes point, three letters.
      units: mesh only: 'mm' or 'm' (default: detected from its size).
      root: (3,) a point near the top of the trachea, in the input's own
        coordinates: voxel indices (i, j, k) of a label map, mesh units for
        a mesh (default: detected).
      name: the case name (default: the file name without its suffix).
    """
    suffix = _suffix(path)
    name = name or (Path(path).name[: -len(suffix)] if suffix else Path(path).name)
    source = os.path.abspath(path)
    if suffix in MESH_SUFFIXES:
        if spacing is not None:
            raise ValueError("--spacing is for .npy label maps; a mesh is voxelised at "
                             "--resolution")
        from jaxbroncho.airways.mesh import voxelise

        v, f, to_world = read_mesh(path, units, axes or "LPS")
        _check_memory(np.ceil((np.ptp(v, axis=0) + 2 * config.band) / config.resolution), config)
        mask, origin, odd = voxelise(v, f, config.resolution, margin=2 * config.resolution)
        if odd:
            warnings.warn(f"{odd} voxel columns crossed the mesh an odd number of times and "
                          "were left empty", AirwayImportWarning, stacklevel=2)
        spacing_m = config.resolution
    elif suffix in MASK_SUFFIXES:
        vol = read_label_map(path, spacing, axes, config.label)
        mask, origin, spacing_m, to_world = vol.mask, vol.origin, vol.spacing, vol.to_world
    else:
        raise ValueError(f"{path}: unknown input type; use a label map "
                         f"({', '.join(MASK_SUFFIXES)}) or a mesh ({', '.join(MESH_SUFFIXES)})")
    root_world = None
    if root is not None:
        r = np.asarray(root, np.float64)
        if r.shape != (3,):
            raise ValueError(f"root {root!r}: give three numbers")
        root_world = to_world[:3, :3] @ r + to_world[:3, 3]
    return airway_from_mask(mask, spacing_m, origin, config, root_world, name, source)


def summary(airway: Airway) -> dict:
    """The import's headline numbers (branches, generations, lobes, sizes)."""
    tree = airway.tree
    gen, lobe = np.asarray(tree.generation), np.asarray(tree.lobe)
    return {
        "case": airway.config.name,
        "branches": tree.num_branches,
        "max_generation": int(gen.max()),
        "branches_by_generation": np.bincount(gen).tolist(),
        "lobes": tree.lobes_present(),
        "branches_by_lobe": {LOBE_NAMES[i]: int((lobe == i).sum()) for i in range(len(LOBE_NAMES))
                             if (lobe == i).any()},
        "grid_mb": round(airway.grid.nbytes / 1e6, 1),
        **{k: v for k, v in airway.stats.items() if k != "imported"},
    }


def _triple(text: str, what: str) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) not in ((1, 3) if what == "spacing" else (3,)) or not all(map(math.isfinite,
                                                                                vals)):
        raise ValueError(f"--{what} {text!r}: give " +
                         ("one number or three, comma-separated (mm)" if what == "spacing"
                          else "three comma-separated numbers"))
    return vals


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("path", help="label map (.nii, .nii.gz, .npy) or mesh (.stl, .obj, .ply)")
    ap.add_argument("--out", required=True, help="case file to write (.npz), for --case")
    ap.add_argument("--spacing", default=None, help=".npy: voxel size in mm, 'S' or 'SX,SY,SZ'")
    ap.add_argument("--axes", default=None,
                    help="where the input's axes point: .npy default LAS (jaxbroncho's frame), "
                         "mesh default LPS (3D Slicer / DICOM)")
    ap.add_argument("--units", default=None, choices=("mm", "m"), help="mesh units "
                    "(default: detected from its size)")
    ap.add_argument("--root", default=None, help="'I,J,K' voxel (label map) or 'X,Y,Z' (mesh "
                    "units) near the top of the trachea (default: detected)")
    ap.add_argument("--label", type=int, default=None, help="airway label value "
                    "(default: every non-zero voxel)")
    ap.add_argument("--resolution", type=float, default=0.5,
                    help="isotropic voxel of the skeleton and the SDF grid, mm (0.1-0.5)")
    ap.add_argument("--name", default=None, help="case name (default: the file's name)")
    ap.add_argument("--max-gb", type=float, default=8.0, help="working-memory limit, GiB")
    ap.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    args = ap.parse_args(argv)
    caught = []
    try:
        if not args.out.lower().endswith(".npz"):
            raise ValueError(f"--out {args.out!r}: the case file's name must end in .npz")
        cfg = ImportConfig(resolution=args.resolution * 1e-3, label=args.label,
                           max_bytes=int(args.max_gb * 2**30))
        spacing = _triple(args.spacing, "spacing") if args.spacing else None
        root = _triple(args.root, "root") if args.root else None
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", AirwayImportWarning)
            airway = import_airway(args.path, cfg, spacing, args.axes, args.units, root,
                                   args.name)
        save_case(airway, args.out)
    except ValueError as err:
        for w in caught:
            print(f"warning: {w.message}", file=sys.stderr)
        raise SystemExit(f"airways.load: {err}") from None
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    rep = {"out": args.out, **summary(airway),
           "warnings": [str(w.message) for w in caught if issubclass(w.category,
                                                                    AirwayImportWarning)]}
    if args.json:
        print(json.dumps(rep))
    else:
        for k, v in rep.items():
            print(f"{k:24s} {v}")


if __name__ == "__main__":
    main()
