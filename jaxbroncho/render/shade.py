"""Shading of one pixel: what the bronchoscope's sensor sees of a wall hit.

The light source is a point at the optical centre (the light guides sit next
to the lens), so the light and view directions coincide: irradiance falls
off with the inverse square of the range, diffuse is Lambert on the wall's
cosine, and the wet mucosa adds a Blinn-Phong highlight where the wall faces
the lens. The albedo is a solid (world-space) procedural texture, so it
sticks to the wall as the camera moves: pink mucosa with low-frequency
blotches and thin dark-red vessel streaks (ridges of value noise). Then
optical vignetting and a smooth tone curve to [0, 1]. Rays that miss the
wall (the far lumen) are black.

Everything here is per pixel and differentiable in the hit point, normal and
range. This module knows nothing about the tracer or the airway layer.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxbroncho.checks import check_number
from jaxbroncho.render.camera import dot3


@dataclasses.dataclass(frozen=True)
class ShadingConfig:
    """Look of the rendered bronchoscopy image (static: hashable).

    Attributes:
      exposure_distance: metres, > 0: a wall facing the lens at this range
        renders at the tone curve's knee (radiance 1 before tone mapping);
        radiance scales as (exposure_distance / range)**2.
      diffuse: Lambert weight, >= 0.
      specular: Blinn-Phong weight of the wet highlight, >= 0.
      shininess: Blinn-Phong exponent, >= 1.
      mucosa: RGB albedo of the mucosa, each in [0, 1].
      mucosa_light: RGB albedo of the paler blotches, each in [0, 1].
      vessel: RGB albedo of the vessels, each in [0, 1].
      texture_scale: metres, > 0: size of the blotches (the vessel network is
        three times finer).
      vessel_width: in [0, 1): width of the vessel ridges (fraction of the
        noise range; 0 turns vessels off).
      vignetting: >= 0: exponent on the cosine of the off-axis angle (0 off).
      gamma: display gamma, > 0 (1 keeps linear output).
      smooth_normals: shade with ``central_gradient`` normals (four extra
        field reads a pixel; no cell facets in close-ups) instead of the
        trilinear gradient the tracer already has.
    """

    exposure_distance: float = 8e-3
    diffuse: float = 0.9
    specular: float = 0.35
    shininess: float = 32.0
    mucosa: tuple[float, float, float] = (0.86, 0.34, 0.26)
    mucosa_light: tuple[float, float, float] = (0.96, 0.58, 0.46)
    vessel: tuple[float, float, float] = (0.55, 0.06, 0.05)
    texture_scale: float = 4e-3
    vessel_width: float = 0.08
    vignetting: float = 2.0
    gamma: float = 2.0
    smooth_normals: bool = False

    def __post_init__(self):
        c = "ShadingConfig"
        check_number(c, "exposure_distance", self.exposure_distance, 0.0, 1.0, lo_open=True)
        check_number(c, "diffuse", self.diffuse, 0.0, 100.0)
        check_number(c, "specular", self.specular, 0.0, 100.0)
        check_number(c, "shininess", self.shininess, 1.0, 1e4)
        for name in ("mucosa", "mucosa_light", "vessel"):
            rgb = getattr(self, name)
            if len(rgb) != 3:
                raise ValueError(f"{c}.{name} must be 3 values in [0, 1], got {rgb!r}")
            for i, v in enumerate(rgb):
                check_number(c, f"{name}[{i}]", v, 0.0, 1.0)
        check_number(c, "texture_scale", self.texture_scale, 0.0, 1.0, lo_open=True)
        check_number(c, "vessel_width", self.vessel_width, 0.0, 1.0, hi_open=True)
        check_number(c, "vignetting", self.vignetting, 0.0, 100.0)
        check_number(c, "gamma", self.gamma, 0.0, 10.0, lo_open=True)


# --------------------------------------------------------------------------
# Procedural solid texture
# --------------------------------------------------------------------------


# Odd multipliers of the lattice hash, one per axis.
_HASH_MUL = (0x8DA6B343, 0xD8163841, 0xCB1AB31F)


def _mix(h: jax.Array) -> jax.Array:
    """uint32 () -> () float in [0, 1): a 32-bit finaliser (xorshift-multiply)."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x7FEB352D)
    h = h ^ (h >> 15)
    h = h * jnp.uint32(0x846CA68B)
    h = h ^ (h >> 16)
    return (h >> 8).astype(jnp.float32) * (1.0 / (1 << 24))


def _fade(f: jax.Array) -> jax.Array:
    """Quintic fade 6f^5 - 15f^4 + 10f^3 (C2 at the lattice)."""
    return f * f * f * (f * (f * 6.0 - 15.0) + 10.0)


def value_noise(x: jax.Array) -> jax.Array:
    """Smooth value noise at one point.

    Args:
      x: (3,) float, in lattice units (one random value per unit cell corner).
    Returns:
      () float in [0, 1]; C2 in ``x`` (quintic fade), so its gradient is
      finite everywhere.

    The corner hash is ``mix(a_x ^ a_y ^ a_z)`` with ``a = lattice index *
    multiplier`` per axis, so the next corner's term is one addition. Written
    on scalars, not (3,) or (8,) vectors: under vmap those become arrays
    with a short strided minor axis, and XLA:CPU then runs the noise as many
    small unfused loops (about 20x slower, docs/log/render.md).
    """
    a, w = [], []
    for k in range(3):
        i = jnp.floor(x[k])
        w.append(_fade(x[k] - i))
        ak = i.astype(jnp.int32).astype(jnp.uint32) * jnp.uint32(_HASH_MUL[k])
        a.append((ak, ak + jnp.uint32(_HASH_MUL[k])))

    def along_x(dy, dz):
        h = a[1][dy] ^ a[2][dz]
        v0 = _mix(a[0][0] ^ h)
        return v0 + (_mix(a[0][1] ^ h) - v0) * w[0]

    y0 = along_x(0, 0) + (along_x(1, 0) - along_x(0, 0)) * w[1]
    y1 = along_x(0, 1) + (along_x(1, 1) - along_x(0, 1)) * w[1]
    return y0 + (y1 - y0) * w[2]


def mucosa_albedo(cfg: ShadingConfig, point: jax.Array, footprint: jax.Array = 0.0) -> jax.Array:
    """Albedo of the airway wall at one world point.

    Args:
      cfg: shading.
      point: (3,) float, metres, world frame (a point on the wall).
      footprint: () float, metres: wall length one pixel covers; vessels
        thinner than a pixel fade out instead of aliasing into speckle.
    Returns:
      (3,) float RGB albedo in [0, 1].
    """
    return jnp.stack(albedo_channels(cfg, point, footprint))


def albedo_channels(
    cfg: ShadingConfig, point: jax.Array, footprint: jax.Array = 0.0
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``mucosa_albedo`` as three () channels (R, G, B), each in [0, 1].

    The renderer keeps colours as separate scalars until the frame is
    assembled: a stacked (3,) colour under vmap is an (N, 3) array, and
    XLA:CPU evaluates everything fused into it once per channel, unvectorised.
    """
    x = [point[k] * (1.0 / cfg.texture_scale) for k in range(3)]
    blotch = value_noise(jnp.stack(x))
    pale = jnp.clip(1.6 * blotch - 0.3, 0.0, 1.0)
    base = [m + (ml - m) * pale for m, ml in zip(cfg.mucosa, cfg.mucosa_light, strict=True)]
    if cfg.vessel_width == 0.0:
        return tuple(base)
    # Ridges of noise (where it crosses 1/2) cut the wall along thin curves:
    # a branching network that reads as submucosal vessels.
    n = value_noise(jnp.stack([3.0 * c + 5.0 for c in x])) + 0.5 * (
        value_noise(jnp.stack([6.1 * c + 11.0 for c in x])) - 0.5
    )
    ridge = jnp.abs(2.0 * n - 1.0)
    s = jnp.clip(1.0 - ridge / cfg.vessel_width, 0.0, 1.0)
    # Fewer vessels where the blotch noise is pale (they come and go).
    period = cfg.texture_scale / 3.0
    lod = jnp.clip((0.4 * period - footprint) / (0.25 * period), 0.0, 1.0)
    strength = (s * s) * jnp.clip(1.4 - 1.2 * blotch, 0.0, 1.0) * lod
    return tuple(b + (v - b) * strength for b, v in zip(base, cfg.vessel, strict=True))


# --------------------------------------------------------------------------
# Lighting
# --------------------------------------------------------------------------


def radiance(
    cfg: ShadingConfig,
    point: jax.Array,
    normal: jax.Array,
    view: jax.Array,
    range_: jax.Array,
    footprint: jax.Array = 0.0,
) -> jax.Array:
    """Linear radiance reaching the lens from one wall point (before tone mapping).

    Args:
      cfg: shading.
      point: (3,) float, metres, world frame: the wall point seen.
      normal: (3,) float, unit, facing the lumen.
      view: (3,) float, unit: direction from the camera to the point.
      range_: () float, metres: distance from the camera (and the light).
      footprint: () float, metres: wall length one pixel covers.
    Returns:
      (3,) float RGB, >= 0; 1 is the tone curve's knee. Scales as
      ``range_**-2`` (point light at the lens).
    """
    return jnp.stack(radiance_channels(cfg, point, normal, view, range_, footprint))


def radiance_channels(cfg, point, normal, view, range_, footprint=0.0):
    """``radiance`` as three () channels (see ``albedo_channels`` for why)."""
    albedo = albedo_channels(cfg, point, footprint)
    cos_l = jnp.clip(-dot3(normal, view), 0.0, 1.0)  # light = view direction
    spec = _power(cos_l, cfg.shininess)  # half vector = light = view
    irradiance = jnp.square(cfg.exposure_distance / jnp.maximum(range_, 1e-4))
    diffuse = irradiance * cfg.diffuse * cos_l
    highlight = irradiance * cfg.specular * spec
    return tuple(diffuse * a + highlight for a in albedo)


def shade(
    cfg: ShadingConfig,
    point: jax.Array,
    normal: jax.Array,
    view: jax.Array,
    range_: jax.Array,
    cos_axis: jax.Array,
    hit: jax.Array,
    footprint: jax.Array = 0.0,
) -> jax.Array:
    """Colour of one pixel.

    Args:
      cfg, point, normal, view, range_, footprint: as ``radiance``.
      cos_axis: () float: cosine of the pixel ray's angle to the optical
        axis (for vignetting).
      hit: () bool: false for the far lumen (black).
    Returns:
      (3,) float RGB in [0, 1].
    """
    return jnp.stack(shade_channels(cfg, point, normal, view, range_, cos_axis, hit, footprint))


def shade_channels(cfg, point, normal, view, range_, cos_axis, hit, footprint=0.0):
    """``shade`` as three () channels (see ``albedo_channels`` for why)."""
    vignette = _power(cos_axis, cfg.vignetting)
    out = []
    for rad in radiance_channels(cfg, point, normal, view, range_, footprint):
        # Soft-knee tone curve: linear for dim walls, saturating smoothly (and
        # differentiably) for walls touching the lens.
        tone = 1.0 - jnp.exp(-rad * vignette)
        # The floor keeps the gamma curve's slope finite at black.
        rgb = _power(jnp.maximum(tone, 1e-6), 1.0 / cfg.gamma)
        out.append(jnp.where(hit, rgb, 0.0))
    return tuple(out)


def _power(x: jax.Array, e: float) -> jax.Array:
    """x ** e for a static exponent, by multiplications or sqrt where it can.

    A general pow is an exp and a log per element; the usual exponents here
    (integers, 1/2) cost a few multiplications.
    """
    if float(e).is_integer():
        return jax.lax.integer_pow(x, int(e))
    if float(2 * e).is_integer():
        return jax.lax.integer_pow(jnp.sqrt(x), int(2 * e))
    return x**e
