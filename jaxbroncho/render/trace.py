"""Sphere tracing of one ray through the airway lumen.

The camera lives in the lumen, where the SDF is negative, so the free radius
around a point is ``-d`` and the ray advances by it until the wall (d = 0).
The loop has a fixed number of iterations (``CameraConfig.steps``) and
freezes converged rays with a mask; nothing branches on traced values.

Over-relaxation (Keinert et al. 2014, "Enhanced sphere tracing"): the ray
steps ``relax * r`` instead of ``r``; when the new free sphere does not
overlap the old one the step may have jumped the wall, so it is undone and
the ray continues with plain steps. Because the field is signed on both sides
of the wall, a small overshoot into tissue also walks back by itself.

Converged rays are not frozen: the wall is the fixed point of the plain
step, so they stay on it (a relaxed step that overshoots is reverted as
above). Rays that reach ``far`` are clamped there.

A last Newton step along the ray, ``t -= d / (grad d . dir)``, lands on the
zero level set of the trilinear field rather than within the tolerance, and
makes the depth's derivative with respect to the pose the implicit one (the
unrolled loop's derivative then only has to be roughly right).

This module knows nothing about images or shading: one ray in, one hit out.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jaxbroncho.render.camera import CameraConfig, dot3


@struct.dataclass
class Hit:
    """Result of tracing one ray.

    Attributes:
      t: () float, metres: z-depth of the hit (``far`` for a miss); the point
        is ``origin + t * direction``.
      hit: () bool: the ray reached the wall before ``far``.
      point: (3,) float, metres, world frame.
      normal: (3,) float, unit: wall normal facing the lumen (towards the
        camera side).
      distance: () float, metres: SDF at the final point before the Newton
        step (a convergence diagnostic).
      converged: () bool: the ray ended on the wall or at the far plane
        (false: it ran out of steps, and reads as a miss).
    """

    t: jax.Array
    hit: jax.Array
    point: jax.Array
    normal: jax.Array
    distance: jax.Array
    converged: jax.Array


def _safe_norm(v: jax.Array) -> jax.Array:
    return jnp.sqrt(dot3(v, v) + 1e-30)


def _ray_point(origin: jax.Array, direction: jax.Array):
    """t -> origin + t * direction, (3,), from the six components.

    The loops close over the components, not the (3,) vectors: under vmap a
    vector is an (N, 3) loop operand, which XLA:CPU copies into its own
    layout before the loop; three (N,) operands are read as they are.
    """
    o = [origin[k] for k in range(3)]
    d = [direction[k] for k in range(3)]
    return lambda t: jnp.stack([o[k] + t * d[k] for k in range(3)])


def trace_cone(
    cfg: CameraConfig, field, origin: jax.Array, direction: jax.Array, spread: jax.Array
) -> jax.Array:
    """Conservative start depth for all rays of a pixel tile (cone marching).

    A tile's rays lie, at z-depth t, within ``spread * t`` of the central
    ray's point (in the plane z = t). While the free radius r there exceeds
    that, a step ``(r - spread t) / (|dir| + spread)`` keeps every ray of the
    tile inside the free sphere, so no ray of the tile can meet the wall
    before the returned depth. The lumen's open middle is crossed once per
    tile instead of once per pixel.

    Args:
      cfg: camera (near, far, cone_steps).
      field: distance field (``distance(p)``).
      origin: (3,) float, metres: the optical centre.
      direction: (3,) float: the tile's central ray, unit z-depth scaling.
      spread: () float: tile half-diagonal over the focal length (the cone's
        radius per metre of z-depth).
    Returns:
      () float, metres: a z-depth in [near, far] safe for every ray of the
      tile.
    """
    scale = _safe_norm(direction)
    t0 = jnp.asarray(cfg.near, origin.dtype)

    # 0.9: margin for the trilinear field's slope slightly above one.
    gain = 0.9 / (scale + spread)

    point = _ray_point(origin, direction)

    def step(_, t):
        r = -field.distance(point(t))
        return t + gain * jnp.maximum(r - spread * t, 0.0)

    t = jax.lax.fori_loop(0, cfg.cone_steps, step, t0)
    return jnp.minimum(t, cfg.far)


def trace_ray(
    cfg: CameraConfig, field, origin: jax.Array, direction: jax.Array,
    t_start: jax.Array | None = None,
) -> Hit:
    """Sphere-trace one ray from the near plane (or ``t_start``) to the first wall.

    Args:
      cfg: camera (near, far, steps, relax, hit_tol).
      field: a distance field with ``distance(p)`` and
        ``distance_and_gradient(p)`` (see ``jaxbroncho.render.field``).
      origin: (3,) float, metres, world frame: the optical centre.
      direction: (3,) float, world frame, scaled so its component along the
        optical axis is 1 (``camera_rays``); ``t`` is then z-depth.
      t_start: () float, metres, or None: z-depth to start from, known to
        be in free space (``trace_cone``); None starts at the near plane.
    Returns:
      the ``Hit``.
    """
    scale = _safe_norm(direction)  # metres of range per metre of z-depth
    inv_scale = 1.0 / scale
    t0 = jnp.asarray(cfg.near if t_start is None else t_start, origin.dtype)
    far = jnp.asarray(cfg.far, origin.dtype)
    point = _ray_point(origin, direction)

    def radius(t):
        return -field.distance(point(t)) * inv_scale  # z-depth units

    if cfg.relax == 1.0:
        # Plain sphere tracing: the surface is its fixed point, so converged
        # rays need no freezing and the loop carries t alone (one fused
        # kernel per iteration on CPU).
        def plain(_, t):
            return jnp.minimum(t + radius(t), far)

        t = jax.lax.fori_loop(0, cfg.steps, plain, t0)
    else:
        # Carry (t, r_prev, s_prev): s_prev >= 0 is the last relaxed step,
        # s_prev < 0 means relaxation is off (after a revert).
        def relaxed(_, carry):
            t, r_prev, s_prev = carry
            r = radius(t)
            on = s_prev >= 0.0
            # Enhanced sphere tracing: free spheres that do not overlap mean
            # the relaxed step may have skipped the wall; go back to the old
            # point (whose radius we know) and continue with plain steps.
            failed = on & (r_prev + r < s_prev)
            step = jnp.where(on, cfg.relax * r, r)
            t_new = jnp.where(failed, t - s_prev, jnp.minimum(t + step, far))
            r_new = jnp.where(failed, r_prev, r)
            s_new = jnp.where(failed | ~on, -1.0, step)
            return t_new, r_new, s_new

        init = (t0, jnp.asarray(1.0, origin.dtype), jnp.zeros_like(t0))
        t, _, _ = jax.lax.fori_loop(0, cfg.steps, relaxed, init)

    p = point(t)
    d, g = field.distance_and_gradient(p)
    hit = (jnp.abs(d) < cfg.hit_tol) & (t < far)
    # Newton step on d(origin + t dir) = 0; the wall is entered from the
    # lumen, so grad d . dir > 0; bound the slope so grazing rays stay put.
    # Component by component: consumers that slice the stacked point and
    # normal then read the scalars (see ``dot3``).
    g_norm = _safe_norm(g)
    slope = jnp.maximum(dot3(g, direction), 0.2 * scale * g_norm)
    bound = 2.0 * jnp.abs(d) * inv_scale
    dt = jnp.clip(-d / slope, -bound, bound)
    t_hit = jnp.where(hit, t + dt, far)
    inv_g = 1.0 / g_norm
    return Hit(
        t=t_hit, hit=hit,
        point=jnp.stack([origin[k] + t_hit * direction[k] for k in range(3)]),
        normal=jnp.stack([-g[k] * inv_g for k in range(3)]),
        distance=d, converged=hit | (t >= far),
    )
