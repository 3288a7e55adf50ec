"""Discretised rod: element layout, stiffness, rest curvature and kinematics.

The robot is one inextensible Kirchhoff rod (reduced coordinates) clamped at
the entry point along the entry direction. It has N = n_sheath + n_endo
elements: n_sheath equal elements over the sheath's insertion, then n_endo
equal elements over the endoscope's extension, so array shapes never change
when the robot is inserted. Joint j sits at node j (j = 0..N-1; node N is the
tip) and carries a rotation vector ``theta[j] = (tx, ty)`` about the local x
and y axes of the incoming element's frame, with no twist: the material frame
is parallel transported, which is the exact limit of a torsionally rigid tube
driven without twist at its base.

Joint j lumps the curvature of its Voronoi interval V_j = [s_j - h_{j-1}/2,
s_j + h_j / 2] (clamp: [0, h_0/2]). Its stiffness is the series compliance
1 / int_V ds / EI(s) (EI = EI_sheath + EI_endo where both tubes are present,
EI_endo beyond the sheath tip) and its rest angle is int_V kappa0(s) ds with
kappa0 the cable-driven rest curvature, stiffness weighted where both tubes
overlap. Both are piecewise linear in the actuation, so gradients flow from
insertion and bend to shape.

This module knows nothing about airways or contact.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jaxbroncho.physics.actuation import Actuation
from jaxbroncho.physics.config import RobotModel


@struct.dataclass
class Layout:
    """Per-step discretisation derived from the actuation (shapes fixed).

    Attributes:
      arc: (N+1,) float, m: arc length of each node from the entry.
      h: (N,) float, m: element lengths.
      stiffness: (N,) float, N m / rad: joint bending stiffness.
      rest: (N, 2) float, rad: rest rotation of each joint (local x, y).
      radius: (M,) float, m: rod radius at each contact sample (M = 2N).
    """

    arc: jax.Array
    h: jax.Array
    stiffness: jax.Array
    rest: jax.Array
    radius: jax.Array


def _overlap(a, b, c, d):
    """Length of [a, b] intersected with [c, d] (zero if disjoint)."""
    return jnp.maximum(0.0, jnp.minimum(b, d) - jnp.maximum(a, c))


def layout(model: RobotModel, act: Actuation) -> Layout:
    """Element layout, joint stiffness, rest angles and sample radii for ``act``."""
    ns, ne = model.n_sheath, model.n_endo
    dt = model.EI_sheath.dtype
    ls = jnp.asarray(act.insertion, dt)
    e = jnp.asarray(act.extension, dt)
    arc = jnp.concatenate([
        ls * jnp.arange(ns + 1, dtype=dt) / ns,
        ls + e * jnp.arange(1, ne + 1, dtype=dt) / ne,
    ])
    h = arc[1:] - arc[:-1]
    # Voronoi interval of each joint.
    lo = jnp.concatenate([arc[:1], arc[1:-1] - 0.5 * h[:-1]])
    hi = arc[:-1] + 0.5 * h
    total = ls + e
    in_sheath = _overlap(lo, hi, 0.0, ls)
    beyond = _overlap(lo, hi, ls, total)
    ei_both = model.EI_sheath + model.EI_endo
    stiffness = 1.0 / (in_sheath / ei_both + beyond / model.EI_endo)

    lbs, lbe = model.bend_length[0], model.bend_length[1]
    ws, we = model.EI_sheath / ei_both, model.EI_endo / ei_both
    s_bend = _overlap(lo, hi, ls - lbs, ls)  # sheath section lies inside the sheath
    e_lo, e_hi = total - lbe, total
    e_in = _overlap(lo, hi, jnp.maximum(e_lo, 0.0), jnp.minimum(e_hi, ls))
    e_out = _overlap(lo, hi, jnp.maximum(e_lo, ls), e_hi)

    def curvature(bend, length):  # (2,) rad -> (2,) rad/m about local (x, y)
        return jnp.stack([-bend[1], bend[0]]) / length

    ks = curvature(jnp.asarray(act.sheath_bend, dt), lbs)
    ke = curvature(jnp.asarray(act.endo_bend, dt), lbe)
    rest = (ws * s_bend)[:, None] * ks + (we * e_in + e_out)[:, None] * ke

    mid = 0.5 * (arc[:-1] + arc[1:])
    s_samples = jnp.stack([mid, arc[1:]], axis=1).reshape(-1)
    # Node n_sheath (the sheath tip) still belongs to the sheath.
    radius = jnp.where(s_samples <= ls * (1 + 1e-6), model.r_sheath, model.r_endo)
    return Layout(arc=arc, h=h, stiffness=stiffness, rest=rest, radius=radius)


def base_frame(entry_dir: jax.Array) -> jax.Array:
    """(3, 3) rotation whose columns are the local x, y, z at the clamp.

    z is ``entry_dir`` (3,) normalised; x is world x projected off z (world y
    when the entry is nearly along x); y = z cross x. For entry_dir (0,0,-1):
    x = (1,0,0), y = (0,-1,0).
    """
    z = entry_dir / jnp.sqrt(jnp.sum(entry_dir**2))
    ex = jnp.array([1.0, 0.0, 0.0], z.dtype)
    ey = jnp.array([0.0, 1.0, 0.0], z.dtype)
    ref = jnp.where(jnp.abs(z[0]) > 0.9, ey, ex)
    x = ref - jnp.dot(ref, z) * z
    x = x / jnp.sqrt(jnp.sum(x**2))
    y = jnp.cross(z, x)
    return jnp.stack([x, y, z], axis=1)


def _skew(w):
    return jnp.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]], w.dtype)


def _exp_and_jl(t2: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Rotation Exp(w) and left Jacobian J_l(w)[:, :2] for w = (tx, ty, 0).

    Series below 1e-3 rad keep both smooth (and differentiable) at zero.
    """
    w = jnp.concatenate([t2, jnp.zeros((1,), t2.dtype)])
    p2 = jnp.sum(t2 * t2)
    small = p2 < 1e-6
    p2s = jnp.where(small, 1.0, p2)
    p = jnp.sqrt(p2s)
    a = jnp.where(small, 1.0 - p2 / 6.0, jnp.sin(p) / p)  # sin p / p
    b = jnp.where(small, 0.5 - p2 / 24.0, (1.0 - jnp.cos(p)) / p2s)  # (1 - cos p) / p^2
    c = jnp.where(small, 1.0 / 6.0 - p2 / 120.0, (p - jnp.sin(p)) / (p2s * p))
    k = _skew(w)
    k2 = k @ k
    eye = jnp.eye(3, dtype=t2.dtype)
    rot = eye + a * k + b * k2
    jl = eye + b * k + c * k2
    return rot, jl[:, :2]


@struct.dataclass
class Kinematics:
    """Shape of the rod for given joint angles.

    Attributes:
      nodes: (N+1, 3) float, m, world: node positions (node 0 at the entry).
      frames: (N, 3, 3) float: frame of each element (column 2 = tangent).
      axes: (N, 3, 2) float: world rotation axes of each joint's (tx, ty).
      samples: (M, 3) float, m, world: contact samples (element midpoint, then
        its distal node, for each element).
    """

    nodes: jax.Array
    frames: jax.Array
    axes: jax.Array
    samples: jax.Array


def forward(theta: jax.Array, h: jax.Array, entry: jax.Array, base: jax.Array) -> Kinematics:
    """Forward kinematics of one rod.

    Args:
      theta: (N, 2) float, rad: joint rotations.
      h: (N,) float, m: element lengths.
      entry: (3,) float, m, world: clamp position.
      base: (3, 3) float: clamp frame (``base_frame``).
    """

    def body(carry, x):
        rot_prev, pos = carry
        t, hj = x
        er, jl = _exp_and_jl(t)
        rot = rot_prev @ er
        nxt = pos + hj * rot[:, 2]
        return (rot, nxt), (rot, rot_prev @ jl, nxt)

    _, (frames, axes, nodes) = jax.lax.scan(body, (base, entry), (theta, h))
    nodes = jnp.concatenate([entry[None], nodes], axis=0)
    mid = 0.5 * (nodes[:-1] + nodes[1:])
    samples = jnp.stack([mid, nodes[1:]], axis=1).reshape(-1, 3)
    return Kinematics(nodes=nodes, frames=frames, axes=axes, samples=samples)

