"""Compare an imported tree with the tree it came from, and the round-trip check.

``python -m jaxbroncho.airways.compare --case default --voxel 0.5 --json``
voxelises a generated airway (its baked SDF read on a lattice of ``--voxel``
mm, twice its grid spacing by default), writes the mask as a NIfTI file with
an anisotropic, axis-flipped affine, imports it back (``load.import_airway``)
and compares: centerline distances, branch counts by generation, and the
generation and lobe of each matched branch.

Knows nothing of robots, cameras or RL.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from jaxbroncho.airways.geometry import segment_segment_distance
from jaxbroncho.airways.tree import AirwayTree


def _dense(points: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Samples every ``step`` metres along each branch polyline: (m, 3) and their branch ids."""
    out, ids = [], []
    for b, p in enumerate(points):
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        t = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / step)) + 1))
        out.append(np.stack([np.interp(t, s, p[:, d]) for d in range(3)], 1))
        ids.append(np.full(len(t), b))
    return np.concatenate(out), np.concatenate(ids)


def _point_to_branches(q: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(m, nb) distance from each point ``q`` (m, 3) to each branch polyline (nb, P, 3)."""
    a, b = points[:, :-1], points[:, 1:]  # (nb, P-1, 3)
    d = segment_segment_distance(q[:, None, None], q[:, None, None], a[None], b[None])
    return d.min(-1)


def compare_trees(original: AirwayTree, imported: AirwayTree, upto: int, step: float = 0.25e-3):
    """How well ``imported`` reproduces ``original`` up to generation ``upto``.

    Each imported branch is matched to the original branch nearest to its
    middle half (mean distance). Centerline distances are taken from points
    every ``step`` along the branches of generation <= ``upto`` (both trees'
    points in one world frame) to the other tree's centerlines of any
    generation: over all points (``max_all``, ``p95_all``), and leaving out
    the ends of each branch (``max``, ``p95``): its start junction (the
    parent's radius plus its own, as ``checks.self_intersections`` does) and
    one own radius at its end and at the trachea's closed top, where a
    skeleton's branch points and tips legitimately move off a template's
    (thinning shortens a closed tip, and a junction's medial axis bends).

    Returns a dict: ``counts_original`` and ``counts_imported`` (branches by
    generation 0..upto), ``same_counts``, ``matched_generation_ok`` and
    ``matched_lobe_ok`` (fractions of imported branches of generation <=
    upto whose match has the same generation / lobe), ``one_to_one`` (no
    original branch matched twice), ``dist_mm`` (imported -> original and
    original -> imported, in mm), ``radius_rel_err_mean`` (median radius of
    each imported branch against its match's).
    """
    po, pi = np.asarray(original.points, np.float64), np.asarray(imported.points, np.float64)
    go, gi = np.asarray(original.generation), np.asarray(imported.generation)
    lo, li = np.asarray(original.lobe), np.asarray(imported.lobe)
    ro, ri = np.asarray(original.radius), np.asarray(imported.radius)
    sel_i = np.flatnonzero(gi <= upto)
    match = {}
    for b in sel_i:
        q, _ = _dense(pi[b : b + 1], step)
        n = len(q)
        mid = q[n // 4 : max(n // 4 + 1, 3 * n // 4)]
        match[int(b)] = int(np.argmin(_point_to_branches(mid, po).mean(0)))
    m = np.array([match[int(b)] for b in sel_i])

    def one_way(src, dst):
        pts, gen = np.asarray(src.points, np.float64), np.asarray(src.generation)
        rad, par = np.asarray(src.radius).max(1), np.asarray(src.parent)
        keep = np.flatnonzero(gen <= upto)
        q, ids = _dense(pts[keep], step)
        ids = keep[ids]
        d = np.concatenate([_point_to_branches(c, np.asarray(dst.points, np.float64)).min(1)
                            for c in np.array_split(q, max(1, len(q) // 2000))])
        # Leave out the start junction (parent radius plus own radius, as in
        # checks.self_intersections), and one own radius at the end (a branch
        # point or a closed tip) and at the root's closed start.
        s0 = np.linalg.norm(q - pts[ids, 0], axis=1)
        s1 = np.linalg.norm(q - pts[ids, -1], axis=1)
        r_par = np.where(par[ids] >= 0, rad[np.maximum(par[ids], 0)], 0.0)
        ok = (s0 >= r_par + rad[ids]) & (s1 >= rad[ids])
        mm = lambda v: round(float(v) * 1e3, 3)  # noqa: E731
        return {"max": mm(d[ok].max()), "p95": mm(np.percentile(d[ok], 95)),
                "max_all": mm(d.max()), "p95_all": mm(np.percentile(d, 95))}

    counts_o = np.bincount(go[go <= upto], minlength=upto + 1).tolist()
    counts_i = np.bincount(gi[gi <= upto], minlength=upto + 1).tolist()
    return {
        "upto": upto,
        "counts_original": counts_o,
        "counts_imported": counts_i,
        "same_counts": counts_o == counts_i,
        "matched_generation_ok": round(float(np.mean(go[m] == gi[sel_i])), 4),
        "matched_lobe_ok": round(float(np.mean(lo[m] == li[sel_i])), 4),
        "one_to_one": len(set(m.tolist())) == len(m),
        "dist_mm": {
            "imported_to_original": one_way(imported, original),
            "original_to_imported": one_way(original, imported),
        },
        "radius_rel_err_mean": round(float(np.mean(
            np.abs(np.median(ri[sel_i], 1) / np.median(ro[m], 1) - 1.0))), 4),
    }


def voxelise_airway(airway, spacing_factor: int = 2):
    """A generated airway as a lumen mask: its baked SDF < 0 on the grid's coarse lattice.

    Cropped to the lumen's box and two empty voxels around it.

    Returns (mask (nx, ny, nz) bool, origin (3,) metres of voxel (0, 0, 0),
    voxel edge metres).
    """
    from jaxbroncho.airways.sdf import dense_from_grid

    if spacing_factor != 2:
        raise ValueError("voxelise_airway reads the grid's coarse lattice: spacing_factor 2")
    vol, origin = dense_from_grid(airway.grid)
    h = 2 * float(airway.grid.spacing)
    mask = vol < 0
    del vol
    lo = np.array([np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != d)))[[0, -1]]
                   for d in range(3)])
    lo[:, 0] = np.maximum(lo[:, 0] - 2, 0)
    lo[:, 1] = np.minimum(lo[:, 1] + 3, mask.shape)
    mask = mask[lo[0, 0] : lo[0, 1], lo[1, 0] : lo[1, 1], lo[2, 0] : lo[2, 1]].copy()
    return mask, origin + lo[:, 0] * h, h


def write_nifti(mask: np.ndarray, origin, spacing: float, path: str, stretch: int = 1) -> None:
    """Save a world-axes mask as NIfTI in RAS, with the x axis flipped (voxel i runs to the
    patient's right) and, when ``stretch`` > 1, every ``stretch``-th z plane only (anisotropic
    voxels), to exercise the reader's orientation and spacing handling."""
    import nibabel as nib

    data = mask[::-1, :, ::stretch].astype(np.uint8)
    nx = mask.shape[0]
    aff = np.eye(4)
    # World (LAS, metres) x of voxel i' is origin_x + (nx - 1 - i') h, so RAS x = -that.
    aff[0, 0] = spacing * 1e3
    aff[1, 1] = spacing * 1e3
    aff[2, 2] = spacing * stretch * 1e3
    aff[:3, 3] = [-(origin[0] + (nx - 1) * spacing) * 1e3, origin[1] * 1e3, origin[2] * 1e3]
    img = nib.Nifti1Image(data, aff)
    img.header.set_xyzt_units("mm")
    nib.save(img, path)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="default", help="a generated case")
    ap.add_argument("--max-generation", type=int, default=None, help="override max_generation")
    ap.add_argument("--upto", type=int, default=6, help="compare generations 0..UPTO")
    ap.add_argument("--resolution", type=float, default=0.5, help="import resolution, mm")
    ap.add_argument("--nifti", default="/tmp/jaxbroncho-round-trip.nii",
                    help="where to write the voxelised mask")
    ap.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    args = ap.parse_args(argv)
    from jaxbroncho.airways.airway import build_airway
    from jaxbroncho.airways.config import get_case
    from jaxbroncho.airways.load import ImportConfig, import_airway

    cfg = get_case(args.case)
    if args.max_generation is not None:
        cfg = cfg.replace(name=f"{cfg.name}-g{args.max_generation}",
                          max_generation=args.max_generation)
    t0 = time.perf_counter()
    original = build_airway(cfg)
    mask, origin, h = voxelise_airway(original)
    write_nifti(mask, origin, h, args.nifti)
    t1 = time.perf_counter()
    imported = import_airway(args.nifti, ImportConfig(resolution=args.resolution * 1e-3))
    t2 = time.perf_counter()
    # Back into the original's frame: the import put its entry at the origin.
    shift = np.asarray(imported.stats["entry_world_mm"]) * 1e-3
    moved = imported.tree.replace(points=np.asarray(imported.tree.points) + shift)
    rep = {"case": cfg.name, "voxel_mm": round(h * 1e3, 3), "mask_shape": list(mask.shape),
           "branches_original": original.tree.num_branches,
           "branches_imported": imported.tree.num_branches,
           **compare_trees(original.tree, moved, args.upto),
           "import_seconds": round(t2 - t1, 1), "total_seconds": round(time.perf_counter() - t0, 1),
           "stats": imported.stats}
    if args.json:
        print(json.dumps(rep))
    else:
        for k, v in rep.items():
            print(f"{k:30s} {v}")


if __name__ == "__main__":
    main()
