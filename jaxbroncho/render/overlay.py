"""The reference-centreline overlay: a 3D polyline drawn into the frame.

The image-based AEA baseline steers by where the centreline of the path to
the next branch appears in the camera image. The polyline is clipped to the
near plane in the camera frame, projected, and drawn as an anti-aliased line
of fixed pixel width; a segment is hidden where the wall seen in that pixel
is nearer than the line (depth test), so the line disappears round a bend
like the real lumen does.

Polylines have a fixed number of points with a validity mask, so paths of
different lengths batch and jit alike. This module knows nothing about the
airway tree; the caller picks the points (for example
``airway.task("UL5")``'s centreline).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from jaxbroncho.checks import check_number
from jaxbroncho.render.camera import CameraConfig


@struct.dataclass
class Polyline:
    """A padded 3D polyline.

    Attributes:
      points: (n, 3) float, metres, world frame, n >= 2.
      valid: (n,) bool: which points are real; a segment is drawn when both
        of its ends are valid.
    """

    points: jax.Array
    valid: jax.Array

    @classmethod
    def of(cls, points) -> Polyline:
        """All points valid. points: (n, 3) metres."""
        points = jnp.asarray(points, jnp.float32)
        return cls(points=points, valid=jnp.ones(points.shape[:1], bool))


@dataclasses.dataclass(frozen=True)
class OverlayConfig:
    """Look of the overlay line (static).

    Attributes:
      color: RGB in [0, 1] each.
      width_px: line width, pixels, in (0, 64].
      opacity: in [0, 1].
      depth_margin: metres, >= 0: how far behind the seen wall the line may
        still show (the centreline runs mid-lumen; a small margin keeps it
        from flickering where it meets the wall at a branch end).
    """

    color: tuple[float, float, float] = (0.15, 0.95, 0.25)
    width_px: float = 1.5
    opacity: float = 1.0
    depth_margin: float = 1e-3

    def __post_init__(self):
        c = "OverlayConfig"
        if len(self.color) != 3:
            raise ValueError(f"{c}.color must be 3 values in [0, 1], got {self.color!r}")
        for i, v in enumerate(self.color):
            check_number(c, f"color[{i}]", v, 0.0, 1.0)
        check_number(c, "width_px", self.width_px, 0.0, 64.0, lo_open=True)
        check_number(c, "opacity", self.opacity, 0.0, 1.0)
        check_number(c, "depth_margin", self.depth_margin, 0.0, 1.0)


@struct.dataclass
class Segments2D:
    """Projected, near-clipped segments of one polyline for one camera.

    Attributes:
      a, b: (m, 2) float, pixels (row, column): segment ends.
      inv_za, inv_zb: (m,) float, 1/metres: inverse z-depth at the ends.
      valid: (m,) bool.
    """

    a: jax.Array
    b: jax.Array
    inv_za: jax.Array
    inv_zb: jax.Array
    valid: jax.Array


def project_polyline(
    cfg: CameraConfig, position: jax.Array, rotation: jax.Array, line: Polyline
) -> Segments2D:
    """Clip a polyline to the near plane and project it (one camera).

    Args:
      cfg: camera.
      position: (3,) float, metres.
      rotation: (3, 3) float, camera-to-world.
      line: the polyline, n points.
    Returns:
      n - 1 projected segments.
    """
    q = (line.points - position) @ rotation  # (n, 3) camera frame
    q0, q1 = q[:-1], q[1:]
    zn = max(cfg.near, 1e-4)
    z0, z1 = q0[:, 2], q1[:, 2]
    valid = line.valid[:-1] & line.valid[1:] & ((z0 >= zn) | (z1 >= zn))
    dz = z1 - z0
    dz = jnp.where(jnp.abs(dz) > 1e-12, dz, 1e-12)
    s = jnp.clip((zn - z0) / dz, 0.0, 1.0)[:, None]
    q0c = jnp.where((z0 < zn)[:, None], q0 + s * (q1 - q0), q0)
    q1c = jnp.where((z1 < zn)[:, None], q0 + s * (q1 - q0), q1)

    def pix(p):
        z = jnp.maximum(p[:, 2], zn)
        row = p[:, 1] / z * cfg.focal + 0.5 * cfg.height
        col = p[:, 0] / z * cfg.focal + 0.5 * cfg.width
        return jnp.stack([row, col], -1), 1.0 / z

    a, inv_za = pix(q0c)
    b, inv_zb = pix(q1c)
    return Segments2D(a=a, b=b, inv_za=inv_za, inv_zb=inv_zb, valid=valid)


def line_coverage(
    ocfg: OverlayConfig, segs: Segments2D, pixel: jax.Array, depth: jax.Array
) -> jax.Array:
    """Coverage of one pixel by the projected polyline.

    Args:
      ocfg: overlay look.
      segs: projected segments (m of them).
      pixel: (2,) float, pixels: the pixel centre (row + 0.5, column + 0.5).
      depth: () float, metres: z-depth of the wall seen in this pixel.
    Returns:
      () float in [0, 1].
    """
    ab = segs.b - segs.a
    ab2 = jnp.sum(ab * ab, -1) + 1e-9
    s = jnp.clip(jnp.sum((pixel - segs.a) * ab, -1) / ab2, 0.0, 1.0)
    e = pixel - (segs.a + s[:, None] * ab)
    dist = jnp.sqrt(jnp.sum(e * e, -1) + 1e-12)
    inv_z = segs.inv_za + s * (segs.inv_zb - segs.inv_za)  # perspective-correct
    visible = inv_z * (depth + ocfg.depth_margin) >= 1.0
    cov = jnp.clip(0.5 * ocfg.width_px + 0.5 - dist, 0.0, 1.0)
    cov = jnp.where(segs.valid & visible, cov, 0.0)
    return jnp.max(cov, initial=0.0) * ocfg.opacity
