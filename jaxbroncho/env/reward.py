"""Where the tip is on the reference path, the paper's reward and the exits.

Pure functions of one environment's quantities; no robot or camera types.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxbroncho.env.config import (
    EXIT_ANGLE,
    EXIT_DISTANCE,
    EXIT_FORCE,
    EXIT_NONE,
    EXIT_SUCCESS,
    EnvConfig,
)


def safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm over ``axis`` with a finite gradient at zero (units of ``x``)."""
    return jnp.sqrt(jnp.sum(x * x, axis) + 1e-18)


def _segment_projections(p: jax.Array, pts: jax.Array):
    """Projection of ``p`` (3,) on each segment of the polyline ``pts`` (P, 3):
    (t (P-1,) in [0, 1], the fraction along each segment; d2 (P-1,) m^2, the
    squared distance to each projection)."""
    a, ab = pts[:-1], jnp.diff(pts, axis=0)
    t = jnp.clip(jnp.sum((p - a) * ab, -1) / (jnp.sum(ab * ab, -1) + 1e-12), 0.0, 1.0)
    return t, jnp.sum((a + t[:, None] * ab - p) ** 2, -1)


def _point_polyline_distance(p: jax.Array, line: jax.Array) -> jax.Array:
    """Distance from ``p`` (3,) to a polyline (P, 3), metres."""
    return jnp.sqrt(jnp.min(_segment_projections(p, line)[1]) + 1e-18)


def branch_distances(p: jax.Array, lines: jax.Array, num: jax.Array) -> jax.Array:
    """(K,) m: distance from ``p`` (3,) to each path branch (inf past ``num``)."""
    d = jax.vmap(lambda line: _point_polyline_distance(p, line))(lines)
    return jnp.where(jnp.arange(lines.shape[0]) < num, d, jnp.inf)


def locate(tip: jax.Array, lines: jax.Array, num: jax.Array, k_prev: jax.Array):
    """Current path branch and distance from the path.

    Args:
      tip: (3,) float, m.
      lines: (K, P, 3) float, m: the path's branch centerlines (padded).
      num: () int: valid branches.
      k_prev: () int: the previous current branch.
    Returns:
      k: () int32: the current branch. It advances one branch at a time, to
        k + 1 when the tip is at least as near to branch k + 1 as to branch k
        (up to two advances a call), and never goes back (the reward keeps
        pulling towards the deepest branch reached). Comparing neighbours
        only, not all branches, keeps k right where the path doubles back
        near itself (an upper-lobe path runs back up beside its main bronchus).
      dist: () float, m: distance from the tip to the reference path.
    """
    d = branch_distances(tip, lines, num)
    k = jnp.asarray(k_prev, jnp.int32)
    for _ in range(2):
        k = k + (d[jnp.minimum(k + 1, lines.shape[0] - 1)] <= d[k]).astype(jnp.int32) * (
            k + 1 < num
        )
    return k.astype(jnp.int32), jnp.min(d)


def project_on_path(lines: jax.Array, num: jax.Array, tip: jax.Array, k=None):
    """The path as one polyline and the tip's projection on it.

    Args:
      lines: (K, P, 3) float, m: the path's branch centerlines (padded).
      num: () int: valid branches.
      tip: (3,) float, m.
      k: () int or None: the current branch; if given, the projection is
        restricted to branches k and k + 1, so a path that doubles back near
        itself is not short-cut.
    Returns:
      pts: (K P, 3) m, the polyline (padding at the path's end point);
      s: (K P,) m, arc length of each point; s_tip: () m, arc length of the
      projection; off: () m, distance of the tip from it.
    """
    nk, p, _ = lines.shape
    valid = (jnp.arange(nk) < num)[:, None]
    pts = jnp.where(valid[..., None], lines, lines[num - 1, -1]).reshape(nk * p, 3)
    seg = safe_norm(jnp.diff(pts, axis=0))
    s = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])
    t, d2 = _segment_projections(tip, pts)
    if k is not None:
        branch = jnp.arange(nk * p - 1) // p
        d2 = jnp.where((branch >= k) & (branch <= k + 1), d2, jnp.inf)
    j = jnp.argmin(d2)
    return pts, s, s[j] + t[j] * seg[j], jnp.sqrt(d2[j] + 1e-18)


def remaining_path(tip: jax.Array, lines: jax.Array, num: jax.Array, k: jax.Array) -> jax.Array:
    """() float, m: the path length still to go, from the tip's projection
    (``project_on_path`` on branches k and k + 1) to the path's end.

    It falls by the distance the tip moves along the path, not across it,
    and is continuous where ``k`` advances (a branch starts where the one
    before it ends). ``tip`` (3,) m; ``lines`` (K, P, 3) m; ``num``, ``k`` () int.
    """
    _, s, s_tip, _ = project_on_path(lines, num, tip, k)
    return s[-1] - s_tip


def aim_point(lines: jax.Array, num: jax.Array, tip: jax.Array, ahead, k=None) -> jax.Array:
    """The point ``ahead`` metres along the path past the tip's projection (3,), m.

    ``k`` (the current branch), if given, restricts the projection to branches
    k and k + 1, so a path that doubles back near itself is not short-cut.
    """
    pts, s, s_tip, _ = project_on_path(lines, num, tip, k)
    s_aim = jnp.minimum(s_tip + ahead, s[-1])
    return jnp.stack([jnp.interp(s_aim, s, pts[:, i]) for i in range(3)])


def aim_misalignment(lines, num, radius, k, tip, direction, radii, lo, hi) -> jax.Array:
    """() rad: the angle between the tip's ``direction`` (3,) and the point ahead on
    the path it should aim at (``aim_point``, ``clip(radii * radius[k], lo, hi)``
    metres past the tip's projection on branches k and k + 1).

    ``lines`` (K, P, 3) m, ``num`` () int, ``radius`` (K,) m (the path branches'
    lumen radii), ``k`` () int, ``tip`` (3,) m; ``radii`` [-], ``lo``, ``hi`` [m].
    Used by the look-ahead explorer's score and the env's aim term r_m.
    """
    ahead = jnp.clip(radii * radius[k], lo, hi)
    return angle_between(direction, aim_point(lines, num, tip, ahead, k) - tip)


def angle_between(u: jax.Array, v: jax.Array) -> jax.Array:
    """Angle between two vectors, rad, safe at zero length."""
    nu, nv = safe_norm(u), safe_norm(v)
    c = jnp.clip(jnp.sum(u * v) / (nu * nv), -1.0, 1.0)
    # arctan2 form: finite gradient at 0 and pi, unlike arccos.
    s = jnp.sqrt(jnp.maximum(1.0 - c * c, 0.0) + 1e-18)
    return jnp.arctan2(s, c)


def reward_and_exit(
    cfg: EnvConfig, tip, robot_dir, branch_dir, goal_k, target, force_max, path_dist, progress
):
    """The paper's reward (Eq. 1-5), the optional progress term, and the exit
    reason of one step.

    Args:
      tip: (3,) m; robot_dir: (3,) the robot's orientation, from the third-last
        node to the last (the tip; the paper's "third to the first backbone");
      branch_dir: (3,) start-to-end of the current branch; goal_k: (3,) m, g_k;
      target: (3,) m; force_max: () N; path_dist: () m;
      progress: () m: how much shorter the path still to go became this step
        (``remaining_path`` before less after; negative when backing out).
    Returns:
      reward: () float, R = w_distance r_d + w_angle r_a + w_progress r_p +
        r_b + r_g; reason: () int32 (EXIT_NONE, EXIT_SUCCESS or an exit);
      terms: dict of r_d, r_a, r_p (= progress), r_b, r_g and the angle (rad).
    """
    angle = angle_between(robot_dir, branch_dir)
    r_d = -safe_norm(tip - goal_k)
    r_a = -(jnp.exp(angle / jnp.pi) - 1.0)
    success = jnp.sum((tip - target) ** 2) < cfg.success_radius**2
    reason = jnp.where(
        success,
        EXIT_SUCCESS,
        jnp.where(
            force_max > cfg.force_exit,
            EXIT_FORCE,
            jnp.where(
                angle > cfg.angle_exit,
                EXIT_ANGLE,
                jnp.where(path_dist > cfg.path_exit, EXIT_DISTANCE, EXIT_NONE),
            ),
        ),
    )
    broke = (reason != EXIT_NONE) & (reason != EXIT_SUCCESS)
    # Typed like r_d, not weakly typed: reset's zeros are float32, so the
    # state's types stay those of reset and a jitted step does not recompile.
    r_b = jnp.where(broke, cfg.break_penalty, 0.0).astype(r_d.dtype)
    r_g = jnp.where(success, cfg.goal_reward, 0.0).astype(r_d.dtype)
    r_p = jnp.asarray(progress, r_d.dtype)
    reward = cfg.w_distance * r_d + cfg.w_angle * r_a + cfg.w_progress * r_p + r_b + r_g
    return (
        reward,
        reason.astype(jnp.int32),
        {"r_d": r_d, "r_a": r_a, "r_p": r_p, "r_b": r_b, "r_g": r_g, "angle": angle},
    )
