"""Depth accuracy of the camera against an independent reference.

Renders depth images of views along the three task paths with the fast
render field, and ray-casts the same pixel rays against the airway's
marching-cubes mesh with trimesh (triangles, no SDF involved). Reports, over
pixels where both hit, the median and 95th percentile of the depth error,
and the fraction of pixels where both agree on hit or miss (a mesh hit
beyond the far plane is a miss, as for the camera).

``python -m jaxbroncho.render.validate --json`` prints one JSON object on its
last line: ``depth_median_err_mm`` (target <= 0.2), ``depth_p95_err_mm``
(<= 1), ``hit_agreement`` (>= 0.98), and the set-up.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxbroncho.render.camera import CameraConfig, camera_rays
from jaxbroncho.render.render import render_depth
from jaxbroncho.render.scene import load_scene
from jaxbroncho.render.views import path_views

TASKS = ("UL5", "UR5", "LL5")


def marching_cubes_mesh(grid, spacing: float = 0.5e-3):
    """Lumen mesh by marching cubes of ``grid_distance`` on a dense lattice.

    A fallback for airway layers without a mesh helper. grid: ``SDFGrid``;
    spacing: metres. Returns a ``trimesh.Trimesh`` in metres, world frame.
    """
    import trimesh
    from skimage import measure

    from jaxbroncho.airways.sdf import grid_distance

    lo, hi = grid.bounds
    shape = tuple(int(n) for n in np.ceil((hi - lo) / spacing) + 1)
    axes = [lo[k] + spacing * np.arange(shape[k]) for k in range(3)]
    fn = jax.vmap(lambda p: grid_distance(grid, p))
    vol = np.empty(shape, np.float32)
    yz = np.stack(np.meshgrid(axes[1], axes[2], indexing="ij"), -1).reshape(-1, 2)
    for i, x in enumerate(axes[0]):
        pts = np.concatenate([np.full((len(yz), 1), x), yz], 1).astype(np.float32)
        vol[i] = np.asarray(fn(jnp.asarray(pts))).reshape(shape[1], shape[2])
    vol = np.pad(vol, 1, constant_values=float(grid.far))
    verts, faces, _, _ = measure.marching_cubes(vol, 0.0, spacing=(spacing,) * 3)
    return trimesh.Trimesh(vertices=verts + lo - spacing, faces=faces, process=False)


def first_hits(origin: np.ndarray, dirs: np.ndarray, tris: np.ndarray, block: int = 1 << 22):
    """Range to the first triangle along each ray (Moller-Trumbore), inf if none.

    origin: (3,) metres; dirs: (n, 3) unit; tris: (m, 3, 3) metres. Returns
    (n,) metres. Vectorised over rays x triangles in blocks of ``block``.
    """
    out = np.full(len(dirs), np.inf)
    if len(tris) == 0:
        return out
    a = tris[:, 0]
    e1, e2 = tris[:, 1] - a, tris[:, 2] - a
    s = origin - a  # (m, 3)
    rows = max(1, block // len(tris))
    for k in range(0, len(dirs), rows):
        d = dirs[k:k + rows, None, :]  # (r, 1, 3)
        p = np.cross(d, e2[None])
        det = np.sum(e1[None] * p, -1)
        ok = np.abs(det) > 1e-18
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        u = np.sum(s[None] * p, -1) * inv
        q = np.cross(s, e1)[None]
        v = np.sum(d * q, -1) * inv
        t = np.sum(e2[None] * q, -1) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        out[k:k + rows] = np.where(hit, t, np.inf).min(axis=1)
    return out


def mesh_depth(
    mesh, cfg: CameraConfig, position: np.ndarray, rotation: np.ndarray,
    radii=(8e-3, 20e-3, 40e-3, None),
) -> np.ndarray:
    """z-depth (H, W) of the first mesh hit of every pixel ray (``far`` if none).

    The ray-triangle test is ``first_hits`` on the trimesh mesh's triangles
    (trimesh's own ray intersector tests each ray against every triangle
    whose box meets the ray's box; down a whole airway that took a minute a
    view). Rays are cast against the mesh cropped to a ball around the
    camera and to the view cone, growing: a hit closer than the ball's radius is the true first
    hit (any nearer triangle lies in the ball too); the other rays go on to
    the next ball (the last reaches the far plane).
    """
    d = np.asarray(camera_rays(cfg, jnp.asarray(rotation)), np.float64).reshape(-1, 3)
    scale = np.linalg.norm(d, axis=1)
    unit = d / scale[:, None]
    o = np.asarray(position, np.float64)
    verts = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces)
    rel = verts - o
    vdist = np.linalg.norm(rel, axis=1)
    # Triangles wholly outside the view cone (with a margin) cannot be hit.
    cos_edge = float(np.min(unit @ np.asarray(rotation, np.float64)[:, 2]))
    in_cone = rel @ np.asarray(rotation, np.float64)[:, 2] > (cos_edge - 0.15) * vdist - 2e-3
    depth = np.full(len(d), cfg.far)
    todo = np.arange(len(d))
    for radius in radii:
        r = cfg.far * scale.max() if radius is None else radius
        keep = ((vdist[faces] < r) & in_cone[faces]).any(axis=1)
        tris = verts[faces[keep]]
        rng = first_hits(o, unit[todo], tris)
        ok = rng < r
        idx = todo[ok]
        depth[idx] = np.minimum(rng[ok] / scale[idx], cfg.far)
        todo = todo[~ok]
        if len(todo) == 0:
            break
    return depth.reshape(cfg.shape)


def validation_views(scene, per_task: int, seed: int = 7):
    """(n, 3) positions and (n, 3, 3) rotations along the task paths."""
    pos, rot = [], []
    for k, name in enumerate(TASKS):
        p, r = path_views(scene.path(name), per_task, start=0.03, stop=0.9, jitter=0.5e-3,
                          tilt_deg=20.0, seed=seed + k, max_offset=0.5e-3)
        pos.append(p)
        rot.append(r)
    return np.concatenate(pos), np.concatenate(rot)


def validate(case: str = "default", per_task: int = 4, res: int = 64) -> dict:
    """Run the comparison; returns the report dict (see module docstring)."""
    cfg = dataclasses.replace(CameraConfig(), width=res, height=res)
    scene = load_scene(case)
    pos, rot = validation_views(scene, per_task)
    fn = jax.jit(jax.vmap(lambda p, r: render_depth(cfg, scene.field, p, r)))
    ours = np.asarray(fn(jnp.asarray(pos), jnp.asarray(rot)), np.float64)
    fine = np.asarray(
        jax.jit(jax.vmap(lambda p, r: render_depth(cfg, scene.grid, p, r)))(
            jnp.asarray(pos), jnp.asarray(rot)
        ),
        np.float64,
    )
    t0 = time.perf_counter()
    mesh = scene.mesh()
    ref = np.stack([mesh_depth(mesh, cfg, p, r) for p, r in zip(pos, rot, strict=True)])
    cast_s = time.perf_counter() - t0
    hit_ours, hit_ref = ours < cfg.far, ref < cfg.far
    both = hit_ours & hit_ref
    err = np.abs(ours - ref)[both] * 1e3
    fine_both = (fine < cfg.far) & hit_ours
    fine_err = np.abs(ours - fine)[fine_both] * 1e3
    return {
        "what": "render-validate",
        "case": case,
        "views": len(pos),
        "resolution": [res, res],
        "pixels": int(ours.size),
        "depth_median_err_mm": float(np.median(err)),
        "depth_p95_err_mm": float(np.percentile(err, 95)),
        "hit_agreement": float(np.mean(hit_ours == hit_ref)),
        "hit_fraction": float(hit_ours.mean()),
        "vs_airway_grid_median_err_mm": float(np.median(fine_err)),
        "vs_airway_grid_p95_err_mm": float(np.percentile(fine_err, 95)),
        "mesh_faces": int(len(mesh.faces)),
        "mesh_cast_s": cast_s,
        "steps": cfg.steps,
        "cone_tile": cfg.cone_tile,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="default")
    ap.add_argument("--views", type=int, default=4, help="views per task path")
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out = validate(args.case, args.views, args.res)
    if not args.json:
        for k, v in out.items():
            print(f"{k:32s} {v}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
