"""A strip of endoscope views along a task's reference path, for people.

``python -m jaxbroncho.render.show --case default --out view.png`` renders
``--n`` views (default 6) along the UL5 path at 256x256 with the path's
centreline drawn in, the RGB frames on top and their depth (colour-mapped,
``far`` black) below, and writes one PNG.
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxbroncho.render.camera import CameraConfig
from jaxbroncho.render.overlay import Polyline
from jaxbroncho.render.render import render
from jaxbroncho.render.scene import load_scene
from jaxbroncho.render.shade import ShadingConfig
from jaxbroncho.render.views import path_views


def render_strip(case: str, task: str, n: int, res: int, overlay: bool = True) -> np.ndarray:
    """(2 * res, n * res, 3) uint8 image: RGB views over their depth maps."""
    import matplotlib

    cfg = dataclasses.replace(CameraConfig(), width=res, height=res)
    scene = load_scene(case)
    path = scene.path(task)
    pos, rot = path_views(path, n, start=0.02, stop=0.85)
    line = Polyline.of(path) if overlay else None
    shading = ShadingConfig(smooth_normals=True)
    fn = jax.jit(jax.vmap(lambda p, r: render(cfg, scene.field, p, r, shading, line)))
    rgb, depth = fn(jnp.asarray(pos), jnp.asarray(rot))
    rgb, depth = np.asarray(rgb), np.asarray(depth)
    cmap = matplotlib.colormaps["viridis"]
    dimg = cmap(np.clip(depth / cfg.far, 0, 1))[..., :3] * (depth < cfg.far)[..., None]
    top = np.concatenate(list(rgb), axis=1)
    bottom = np.concatenate(list(dimg), axis=1)
    return (np.concatenate([top, bottom], axis=0) * 255).round().astype(np.uint8)


def main(argv=None) -> None:
    import imageio.v3 as iio

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="default")
    ap.add_argument("--task", default="UL5")
    ap.add_argument("--n", type=int, default=6)
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--no-overlay", action="store_true")
    ap.add_argument("--out", default="view.png")
    args = ap.parse_args(argv)
    img = render_strip(args.case, args.task, args.n, args.res, not args.no_overlay)
    iio.imwrite(args.out, img)
    print(f"wrote {args.out} ({img.shape[1]}x{img.shape[0]})")


if __name__ == "__main__":
    main()
