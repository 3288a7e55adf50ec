"""One endoscope frame: trace every pixel's ray, shade it, draw the overlay.

``render`` is the function the env calls (under its own vmap over
environments): one camera pose in, an RGB frame and a depth image out.
Pixels are the edge here, so this is the one place that maps over rays;
everything it maps is written for one pixel. Pure and jittable; the camera,
shading and overlay configs are static (close over them or mark them
static), the pose and the field are traced, and the frame is differentiable
in the pose.

This module must not import physics: the pose is the caller's business.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from jaxbroncho.airways.sdf import SDFGrid
from jaxbroncho.render.camera import (
    CameraConfig,
    dot3,
    pixel_direction_camera,
    pixel_grid,
    to_world,
)
from jaxbroncho.render.field import GridField, central_gradient
from jaxbroncho.render.overlay import (
    OverlayConfig,
    Polyline,
    Segments2D,
    line_coverage,
    project_polyline,
)
from jaxbroncho.render.shade import ShadingConfig, shade_channels
from jaxbroncho.render.trace import Hit, trace_cone, trace_ray

DEFAULT_SHADING = ShadingConfig()
DEFAULT_OVERLAY = OverlayConfig()


def as_field(field):
    """An ``SDFGrid`` becomes a ``GridField``; render fields pass through."""
    return GridField(field) if isinstance(field, SDFGrid) else field


def start_depths(cfg: CameraConfig, field, position: jax.Array, rotation: jax.Array) -> jax.Array:
    """Safe start depth of every pixel, from one cone per ``cone_tile`` tile.

    Args: as ``trace_image``.
    Returns:
      (H, W) float, metres: z-depth from which each pixel's ray may start
      (``near`` everywhere when ``cfg.cone_tile == 1``).
    """
    k = cfg.cone_tile
    if k == 1:
        return jnp.full(cfg.shape, cfg.near, jnp.float32)
    spread = (0.5 * k * 2**0.5) / cfg.focal
    ti, tj = jnp.meshgrid(
        jnp.arange(cfg.height // k), jnp.arange(cfg.width // k), indexing="ij"
    )

    def cone(a, b):
        centre = pixel_direction_camera(cfg, a * k + 0.5 * k - 0.5, b * k + 0.5 * k - 0.5)
        return trace_cone(cfg, field, position, to_world(rotation, centre), spread)

    t = jax.vmap(cone)(ti.ravel(), tj.ravel()).reshape(cfg.height // k, cfg.width // k)
    return jnp.repeat(jnp.repeat(t, k, axis=0), k, axis=1)


def _pixel_hit(cfg, field, position, rotation, i, j, t_start):
    direction = to_world(rotation, pixel_direction_camera(cfg, i, j))
    return trace_ray(cfg, field, position, direction, t_start), direction


def trace_image(cfg: CameraConfig, field, position: jax.Array, rotation: jax.Array) -> Hit:
    """Trace all pixels of one camera.

    Args:
      cfg: camera.
      field: ``SDFGrid`` or a render field (``jaxbroncho.render.field``).
      position: (3,) float, metres, world frame.
      rotation: (3, 3) float, camera-to-world (column 2 = viewing direction).
    Returns:
      a ``Hit`` whose leaves have a leading (H, W) shape.
    """
    field = as_field(field)
    ii, jj = pixel_grid(cfg)
    t0 = start_depths(cfg, field, position, rotation)
    hits, _ = jax.vmap(lambda i, j, t: _pixel_hit(cfg, field, position, rotation, i, j, t))(
        ii.ravel(), jj.ravel(), t0.ravel()
    )
    return jax.tree.map(lambda x: x.reshape(cfg.shape + x.shape[1:]), hits)


def render_depth(
    cfg: CameraConfig, field, position: jax.Array, rotation: jax.Array
) -> jax.Array:
    """Depth image of one camera (no shading).

    Args: as ``trace_image``.
    Returns:
      (H, W) float, metres: z-depth of the wall seen in each pixel; ``far``
      where the ray leaves through the far plane (the far lumen).
    """
    return trace_image(cfg, field, position, rotation).t


def render(
    cfg: CameraConfig,
    field,
    position: jax.Array,
    rotation: jax.Array,
    shading: ShadingConfig = DEFAULT_SHADING,
    centerline: Polyline | None = None,
    overlay: OverlayConfig = DEFAULT_OVERLAY,
) -> tuple[jax.Array, jax.Array]:
    """Render one endoscope frame.

    Args:
      cfg: camera (static).
      field: ``SDFGrid`` or a ``RenderGrid``; ``render_grid_from_sdf(grid)``
        is the fast one.
      position: (3,) float, metres, world frame: the camera (robot tip).
      rotation: (3, 3) float, camera-to-world; columns are the image's right,
        the image's down and the viewing direction (see ``camera``).
      shading: look of the frame (static).
      centerline: optional polyline (``Polyline``, n points, metres, world
        frame) drawn over the frame with a depth test; None draws nothing.
      overlay: look of the centreline (static).
    Returns:
      rgb: (H, W, 3) float in [0, 1]; row 0 is the top of the image.
      depth: (H, W) float, metres: z-depth; ``cfg.far`` where nothing is hit.
    """
    chex.assert_shape(position, (3,))
    chex.assert_shape(rotation, (3, 3))
    field = as_field(field)
    segs: Segments2D | None = None
    if centerline is not None:
        segs = project_polyline(cfg, position, rotation, centerline)

    def pixel(i, j, t0):
        h, direction = _pixel_hit(cfg, field, position, rotation, i, j, t0)
        scale = jnp.sqrt(dot3(direction, direction))
        view = jnp.stack([direction[k] / scale for k in range(3)])
        normal = h.normal
        if shading.smooth_normals:
            g = central_gradient(field, h.point, getattr(field, "spacing", 0.25e-3))
            normal = -g / jnp.sqrt(dot3(g, g) + 1e-30)
        # Wall length under one pixel: range over focal, stretched by obliquity.
        cos_in = jnp.maximum(-dot3(normal, view), 0.2)
        footprint = h.t * scale / (cfg.focal * cos_in)
        rgb = shade_channels(
            shading, h.point, normal, view, h.t * scale, 1.0 / scale, h.hit, footprint
        )
        if segs is not None:
            centre = jnp.stack([i, j]).astype(jnp.float32) + 0.5
            cov = line_coverage(overlay, segs, centre, h.t)
            rgb = tuple(c + (oc - c) * cov for c, oc in zip(rgb, overlay.color, strict=True))
        return rgb, h.t

    ii, jj = pixel_grid(cfg)
    t0 = start_depths(cfg, field, position, rotation)
    channels, depth = jax.vmap(pixel)(ii.ravel(), jj.ravel(), t0.ravel())
    return _interleave(channels, depth).reshape(cfg.shape + (3,)), depth.reshape(cfg.shape)


def _interleave(channels: tuple[jax.Array, ...], filler: jax.Array) -> jax.Array:
    """Three (N,) channel planes -> (N, 3), channel last.

    ``filler``: (N,) float, any values (overwritten): an array that is
    computed anyway (the depth image), broadcast as the buffer the channels
    are written into. ``jnp.stack`` here would make XLA:CPU fuse all of
    shading into the stack and evaluate it per output element, unvectorised;
    slice updates keep each channel a vectorised loop over pixels. A zero
    buffer would not do: XLA turns an update of zeros into a pad, which has
    the stack's problem.
    """
    out = jnp.broadcast_to(filler[:, None], filler.shape + (len(channels),))
    for c, plane in enumerate(channels):
        out = out.at[:, c].set(plane)
    return out
