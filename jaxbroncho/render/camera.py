"""The endoscope camera: configuration, pixel rays and projection.

A pinhole camera at the robot tip. The pose is given by the caller (the env
reads it off the robot's tip frame); this module knows nothing about robots.

Conventions (used by every function in ``jaxbroncho.render``):

* ``position``: (3,) float, metres, world frame: the optical centre.
* ``rotation``: (3, 3) float, camera-to-world rotation. Its columns are the
  camera axes in world coordinates: column 0 points to the image's right
  (increasing column index ``j``), column 1 points down the image (increasing
  row index ``i``), column 2 is the viewing direction (optical axis). This is
  the OpenCV convention; ``x_world = position + rotation @ x_camera``.
* Images are (H, W[, C]) arrays, row ``i`` from top to bottom, column ``j``
  from left to right; pixel centres sit at half-integer image coordinates.
* ``depth``: z-depth, the distance from the optical centre along the optical
  axis, metres (not the range along the ray).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from jaxbroncho.checks import check_number


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """Camera optics and ray-tracing budget (static: hashable, not traced).

    Attributes:
      width, height: image size in pixels, 1..4096 each (64x64 for training,
        256 or 512 for figures; the paper used 512x512).
      fov_deg: horizontal field of view, degrees, in (0, 170). Bronchoscopes
        are wide-angle; the default is 110.
      near: near plane, metres, in [0, far): rays start at this z-depth (the
        lens sits at the tip; nothing closer than this is seen).
      far: far clip, metres, in (near, 1]: rays that travel this far without
        hitting the wall are misses (dark far lumen); their depth reads
        ``far``. Inverse-square falloff makes walls beyond a few cm black
        anyway.
      steps: sphere-tracing iterations per ray, 1..1024 (fixed: the loop
        never branches on the data).
      relax: over-relaxation factor of the sphere-tracing step, in [1, 2).
        Steps that overshoot the wall are undone (enhanced sphere tracing).
        1 (the default) traces plainly, which on CPU is faster per step than
        the relaxed loop's extra state is worth once the cone pre-pass has
        crossed the open lumen (docs/log/render.md).
      hit_tol: metres, > 0: a ray counts as a hit when its final |SDF| is
        below this. Rays that graze a wall creep along it and may end a
        little short of it; they are hits (shaded where they stopped), not
        misses.
      cone_tile: pixels per side of the tiles traced first as one cone
        (``trace_cone``), which gives each pixel a safe start depth; must
        divide width and height; 1 turns the pre-pass off.
      cone_steps: cone-marching iterations, 1..1024.
    """

    width: int = 64
    height: int = 64
    fov_deg: float = 110.0
    near: float = 0.5e-3
    far: float = 0.06
    steps: int = 4
    relax: float = 1.0
    hit_tol: float = 1e-3
    cone_tile: int = 4
    cone_steps: int = 12

    def __post_init__(self):
        c = "CameraConfig"
        for name in ("width", "height"):
            check_number(c, name, getattr(self, name), 1, 4096, integer=True)
        check_number(c, "fov_deg", self.fov_deg, 0.0, 170.0, lo_open=True, hi_open=True)
        check_number(c, "far", self.far, 0.0, 1.0, lo_open=True)
        check_number(c, "near", self.near, 0.0, self.far, hi_open=True)
        check_number(c, "steps", self.steps, 1, 1024, integer=True)
        check_number(c, "relax", self.relax, 1.0, 2.0, hi_open=True)
        check_number(c, "cone_tile", self.cone_tile, 1, min(self.width, self.height),
                     integer=True)
        if self.width % self.cone_tile or self.height % self.cone_tile:
            raise ValueError(
                f"CameraConfig.cone_tile = {self.cone_tile} must divide width={self.width} "
                f"and height={self.height}"
            )
        check_number(c, "cone_steps", self.cone_steps, 1, 1024, integer=True)
        check_number(c, "hit_tol", self.hit_tol, 0.0, 1.0, lo_open=True)

    @property
    def focal(self) -> float:
        """Focal length in pixels (square pixels)."""
        return 0.5 * self.width / math.tan(math.radians(self.fov_deg) * 0.5)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return (self.height, self.width)


def dot3(a: jax.Array, b: jax.Array) -> jax.Array:
    """a . b of two (3,) vectors -> (), as products and sums.

    Under vmap, ``jnp.sum(a * b)`` or ``jnp.dot`` on 3-vectors lower to
    reductions over a minor axis of 3, which XLA:CPU runs as separate,
    unvectorised kernels; products and sums fuse with their neighbours.
    """
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def pixel_direction_camera(cfg: CameraConfig, i: jax.Array, j: jax.Array) -> jax.Array:
    """Un-normalised ray direction of pixel (i, j) in the camera frame.

    Args:
      cfg: camera.
      i, j: () float or int: row and column index (pixel centres at +0.5).
    Returns:
      (3,) float, camera frame, with z = 1 (so ``t * dir`` has z-depth ``t``).
    """
    x = (jnp.asarray(j, jnp.float32) + 0.5 - 0.5 * cfg.width) / cfg.focal
    y = (jnp.asarray(i, jnp.float32) + 0.5 - 0.5 * cfg.height) / cfg.focal
    return jnp.stack([x, y, jnp.ones_like(x)])


def to_world(rotation: jax.Array, v: jax.Array) -> jax.Array:
    """``rotation @ v`` for a (3, 3) rotation and a (3,) vector, as products and sums.

    (Under vmap a matrix-vector product is a batched dot, which XLA:CPU
    hands to a library call and then transposes; see ``dot3``.)
    """
    return jnp.stack([dot3(rotation[k], v) for k in range(3)])


def pixel_grid(cfg: CameraConfig) -> tuple[jax.Array, jax.Array]:
    """Row and column indices of all pixels: two (H, W) int32 arrays."""
    ii, jj = jnp.meshgrid(
        jnp.arange(cfg.height, dtype=jnp.int32), jnp.arange(cfg.width, dtype=jnp.int32),
        indexing="ij",
    )
    return ii, jj


def camera_rays(cfg: CameraConfig, rotation: jax.Array) -> jax.Array:
    """World-frame ray directions of all pixels, scaled to unit z-depth.

    Args:
      cfg: camera.
      rotation: (3, 3) float, camera-to-world (see module docstring).
    Returns:
      (H, W, 3) float: ``rotation @ [x, y, 1]``; a point at z-depth ``t`` on
      the ray of pixel (i, j) is ``position + t * rays[i, j]``.
    """
    ii, jj = pixel_grid(cfg)
    cam = jax.vmap(jax.vmap(lambda i, j: pixel_direction_camera(cfg, i, j)))(ii, jj)
    return cam @ rotation.T


def project(
    cfg: CameraConfig, position: jax.Array, rotation: jax.Array, point: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Project one world point into the image.

    Args:
      cfg: camera.
      position: (3,) float, metres.
      rotation: (3, 3) float, camera-to-world.
      point: (3,) float, metres, world frame.
    Returns:
      uv: (2,) float, image coordinates (row, column) in pixels, pixel
        centres at +0.5; meaningless when ``z <= 0``.
      z: () float, metres: z-depth of the point (negative behind the camera).
    """
    q = rotation.T @ (point - position)
    z = q[2]
    zs = jnp.where(jnp.abs(z) > 1e-9, z, 1e-9)
    row = q[1] / zs * cfg.focal + 0.5 * cfg.height
    col = q[0] / zs * cfg.focal + 0.5 * cfg.width
    return jnp.stack([row, col]), z


def look_at(position: jax.Array, target: jax.Array, up: jax.Array) -> jax.Array:
    """Camera-to-world rotation looking from ``position`` towards ``target``.

    Args:
      position, target: (3,) float, metres, world frame.
      up: (3,) float: world direction that should appear up in the image
        (must not be parallel to the viewing direction).
    Returns:
      (3, 3) float rotation with columns (right, down, forward).
    """
    fwd = target - position
    fwd = fwd / jnp.sqrt(jnp.sum(fwd * fwd) + 1e-30)
    right = jnp.cross(fwd, up)
    right = right / jnp.sqrt(jnp.sum(right * right) + 1e-30)
    down = jnp.cross(fwd, right)
    return jnp.stack([right, down, fwd], axis=1)
