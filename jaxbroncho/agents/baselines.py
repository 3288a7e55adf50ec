"""The paper's image-based baseline, AEA: follow the centreline drawn in the camera image.

The paper (section IV-A) gives AEA the camera image with the reference
centreline drawn in it and decides "insertion or bending ... based on the
observed centerline position", with the convenience prior (sheath actions
before generation 3, endoscope actions after). Our rules, one step:

1. The centreline ahead: ``samples`` points of the reference path from the
   tip's projection on it to ``ahead`` metres further along.
2. What the image shows of it: a point is drawn where it lies in front of
   the camera, inside the field of view, and nothing stands between it and
   the lens (the wall distance is negative, lumen, at ``sight_samples``
   points of the sight line; read from the env's contact field, the walls
   the physics sees). This is the centreline overlay's own visibility test
   (``render.overlay`` draws the projected path with a depth test), done on
   the geometry instead of segmenting the drawn pixels, which would find
   the same points.
3. The aim is the farthest visible point, at image coordinates (u, v) in
   [-1, 1] from the centre (right and down).
4. Inside the centre disc (radius ``centre``): insert (the sheath before
   generation 3, the endoscope's extension from 3 on). Outside: bend the
   same tube towards the aim along the image axis with the larger offset
   (bend x+ turns the view right, y+ down: the camera's right and down are
   the tip frame's x and y, the bending axes). Nothing visible: retract.

It reads the true tip pose and path (the overlay's inputs) and no forces or
backbone: it is blind to wall contact, like an image-only method.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxbroncho import physics
from jaxbroncho.checks import check_number
from jaxbroncho.env.bronchoscopy import PRIOR_GENERATION, SHEATH_ACTIONS, BronchoEnv, EnvState
from jaxbroncho.env.reward import project_on_path
from jaxbroncho.physics.wall import field_depth_and_normal

# Action offsets within a tube's six (physics.ACTION_NAMES).
INSERT, RETRACT, BEND_X_POS, BEND_X_NEG, BEND_Y_POS, BEND_Y_NEG = range(6)


@dataclasses.dataclass(frozen=True)
class AEAConfig:
    """AEA's rules (units in brackets).

    ahead: how far along the path the centreline is considered [m].
    samples: centreline points in that stretch [-].
    sight_samples: SDF checks on each point's sight line [-].
    centre: radius of the image's centre disc, as a fraction of the half
      width, inside which the aim counts as centred and the robot inserts [-].
    """

    ahead: float = 40e-3
    samples: int = 24
    sight_samples: int = 8
    centre: float = 0.25

    def __post_init__(self):
        c = "AEAConfig"
        check_number(c, "ahead", self.ahead, 1e-3, 0.3)
        check_number(c, "samples", self.samples, 1, 256, integer=True)
        check_number(c, "sight_samples", self.sight_samples, 1, 64, integer=True)
        check_number(c, "centre", self.centre, 0.0, 1.0, lo_open=True)


def aea_decision(u: jax.Array, v: jax.Array, visible: jax.Array, k: jax.Array,
                 cfg: AEAConfig) -> jax.Array:
    """The action of rule 4 for the aim's image offset.

    Args:
      u, v: () float: the aim's image coordinates, [-1, 1] from the centre
        (right, down).
      visible: () bool: some centreline point is visible.
      k: () int: the current path branch (the prior's tube).
    Returns:
      () int32 action in [0, 12).
    """
    centred = u * u + v * v < cfg.centre**2
    bend = jnp.where(jnp.abs(u) >= jnp.abs(v), jnp.where(u > 0, BEND_X_POS, BEND_X_NEG),
                     jnp.where(v > 0, BEND_Y_POS, BEND_Y_NEG))
    a = jnp.where(visible, jnp.where(centred, INSERT, bend), RETRACT)
    tube = jnp.where(k >= PRIOR_GENERATION, SHEATH_ACTIONS, 0)
    return (tube + a).astype(jnp.int32)


def centreline_in_view(env: BronchoEnv, es: EnvState, cfg: AEAConfig):
    """Rules 1-3: the visible centreline ahead, in image coordinates.

    Returns:
      u, v: (S,) float: image coordinates of each point, [-1, 1] inside the
        image (right, down from the centre).
      visible: (S,) bool: drawn in the image (rule 2).
    """
    model = env.robot_model(es.stiffness)
    pos, rot = physics.tip_pose(model, es.robot)
    lines, num = env.tasks.lines[es.task], env.tasks.num[es.task]
    pts, s, s_tip, _ = project_on_path(lines, num, pos, es.k)
    along = jnp.minimum(s_tip + cfg.ahead * jnp.arange(1, cfg.samples + 1) / cfg.samples, s[-1])
    q = jnp.stack([jnp.interp(along, s, pts[:, i]) for i in range(3)], axis=1)  # (S, 3) m
    cam = (q - pos) @ rot  # (S, 3): right, down, forward, m
    depth = cam[:, 2]
    front = depth > env.camera.near
    scale = env.camera.focal / (0.5 * env.camera.width)
    z = jnp.where(front, depth, 1.0)
    u, v = cam[:, 0] / z * scale, cam[:, 1] / z * scale
    inside = front & (jnp.abs(u) <= 1.0) & (jnp.abs(v) <= 1.0)
    frac = jnp.arange(1, cfg.sight_samples + 1) / (cfg.sight_samples + 1)
    sight = pos + frac[:, None, None] * (q - pos)[None]  # (M, S, 3)
    # The contact field rather than env.grid: the step's program holds it already
    # (the grid would add a 0.4 GB constant and its compile time).
    dist = jax.vmap(jax.vmap(lambda p: field_depth_and_normal(env.contact, p)[0]))(sight)
    return u, v, inside & jnp.all(dist < 0.0, axis=0)


def aea_action(env: BronchoEnv, es: EnvState, key: jax.Array,
               cfg: AEAConfig = AEAConfig()) -> jax.Array:
    """AEA's action for one environment (a ``run_trials`` policy; ``key`` unused:
    AEA is deterministic)."""
    del key
    u, v, visible = centreline_in_view(env, es, cfg)
    j = jnp.max(jnp.where(visible, jnp.arange(u.shape[0]), -1))
    jj = jnp.maximum(j, 0)
    return aea_decision(u[jj], v[jj], j >= 0, es.k, cfg)
