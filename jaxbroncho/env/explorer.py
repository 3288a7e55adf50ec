"""A scripted explorer that steers with privileged information: the reference path.

Used for the Stage I data collection and as evidence that the tasks can be
solved in this simulator. Each step it looks a few millimetres ahead along
the reference centerline, bends the active tube towards that point when the
tip points away from it, inserts when aligned, and backs off when the wall
pushes hard or the tip strays; with probability ``noise`` it takes a random
action instead. It follows the paper's convenience prior (sheath before
generation 3, endoscope after), like the baselines.

Bending kinematics: a positive bend in a tube's xOz plane turns the tip
direction towards the tip frame's +x axis, one in yOz towards +y (checked in
tests/env/test_explorer.py); the policy bends against the larger component
of its aiming error.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxbroncho import physics
from jaxbroncho.env.bronchoscopy import PRIOR_GENERATION, SHEATH_ACTIONS, BronchoEnv, EnvState
from jaxbroncho.env.reward import locate

# Action offsets within a tube's six (physics.ACTION_NAMES).
INSERT, RETRACT, BENDX_POS, BENDX_NEG, BENDY_POS, BENDY_NEG = range(6)


@dataclasses.dataclass(frozen=True)
class ExplorerConfig:
    """Settings of the scripted explorer.

    lookahead: distance along the reference path to aim at [m].
    align: angle to the aim point below which the explorer inserts [rad].
    back_force: contact force above which it retracts [N].
    back_distance: distance from the path above which it retracts if the aim
      point lies behind the tip [m].
    noise: probability of a uniformly random action instead [-].
    recover_retract: after a stalled command, probability of retracting (else a
      random bend of the active tube) [-].
    handover: endoscope extension past its initial value beyond which the
      endoscope leads even before generation 3 (after the sheath jammed) [m].
    follow: fraction of the endoscope's extension range past which forward
      moves advance the sheath (with the endoscope) instead [-].
    """

    lookahead: float = 20e-3
    align: float = 0.25
    back_force: float = 1.5
    back_distance: float = 8e-3
    noise: float = 0.05
    recover_retract: float = 0.5
    handover: float = 5e-3
    follow: float = 0.5

    def __post_init__(self):
        for name, lo, hi in (
            ("lookahead", 1e-4, 0.1),
            ("align", 0.0, 3.0),
            ("back_force", 0.0, 1e3),
            ("back_distance", 1e-4, 0.2),
            ("noise", 0.0, 1.0),
            ("recover_retract", 0.0, 1.0),
            ("handover", 0.0, 0.1),
            ("follow", 0.0, 1.0),
        ):
            v = getattr(self, name)
            if not lo <= v <= hi:
                raise ValueError(f"ExplorerConfig.{name} = {v!r} out of range [{lo}, {hi}]")


def aim_point(lines: jax.Array, num: jax.Array, tip: jax.Array, ahead: float) -> jax.Array:
    """The point ``ahead`` metres past the tip's projection on the path (3,)."""
    k, p, _ = lines.shape
    valid = (jnp.arange(k) < num)[:, None]
    pts = jnp.where(valid[..., None], lines, lines[num - 1, -1]).reshape(k * p, 3)
    seg = jnp.sqrt(jnp.sum(jnp.diff(pts, axis=0) ** 2, -1) + 1e-18)
    s = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])
    a, b = pts[:-1], pts[1:]
    ab = b - a
    t = jnp.clip(jnp.sum((tip - a) * ab, -1) / (jnp.sum(ab * ab, -1) + 1e-12), 0.0, 1.0)
    d2 = jnp.sum((a + t[:, None] * ab - tip) ** 2, -1)
    j = jnp.argmin(d2)
    s_aim = jnp.minimum(s[j] + t[j] * seg[j] + ahead, s[-1])
    return jnp.stack([jnp.interp(s_aim, s, pts[:, i]) for i in range(3)])


def explorer_action(
    env: BronchoEnv, es: EnvState, key: jax.Array, cfg: ExplorerConfig = ExplorerConfig()
) -> jax.Array:
    """The explorer's action for one environment state; () int32."""
    model = env.robot_model(es.stiffness)
    tip, rot = physics.tip_pose(model, es.robot)
    t = env.tasks
    aim = aim_point(t.lines[es.task], t.num[es.task], tip, cfg.lookahead)
    u = aim - tip
    u = u / jnp.sqrt(jnp.sum(u * u) + 1e-18)
    ex, ey, ez = u @ rot[:, 0], u @ rot[:, 1], u @ rot[:, 2]
    err = jnp.arctan2(jnp.sqrt(ex * ex + ey * ey), ez)
    # A bend in xOz turns the tip towards its +-x axis, in yOz towards +-y:
    # correct the larger component of the error.
    bend = jnp.where(
        jnp.abs(ex) >= jnp.abs(ey),
        jnp.where(ex > 0, BENDX_POS, BENDX_NEG),
        jnp.where(ey > 0, BENDY_POS, BENDY_NEG),
    )
    move = jnp.where(err > cfg.align, bend, INSERT)
    _, path_dist = locate(tip, t.lines[es.task], t.num[es.task], es.k)
    pushed = physics.contact_force_max(es.robot) > cfg.back_force
    # Off the path and pointing away from it: back off rather than push on.
    lost = (path_dist > cfg.back_distance) & (err > 0.5 * jnp.pi)
    move = jnp.where(pushed | lost, RETRACT, move)
    # The sheath leads to generation 3 (the convenience prior), unless it has
    # jammed: once the endoscope has been pushed out past the sheath, it leads.
    endo_out = es.robot.actuation.extension > env.robot_config.extension_init + cfg.handover
    endo = (es.k >= PRIOR_GENERATION) | endo_out
    tube = jnp.where(endo, SHEATH_ACTIONS, 0)
    action = tube + move
    # The sheath follows a far-extended endoscope: insert it while aligned, so
    # the endoscope's limited extension is not spent before the target.
    far_out = es.robot.actuation.extension > cfg.follow * env.robot_config.extension_max
    action = jnp.where(endo & far_out & (move == INSERT), INSERT, action)
    k_noise, k_act, k_rec, k_pick = jax.random.split(key, 4)
    random_action = jax.random.randint(k_act, (), 0, SHEATH_ACTIONS) + tube
    # Blocked by the wall (the actuators stalled on the last command): back off
    # or bend, at random, as a person jiggles a stuck scope.
    bend_any = jax.random.randint(k_pick, (), BENDX_POS, BENDY_NEG + 1)
    recovery = tube + jnp.where(jax.random.uniform(k_rec) < cfg.recover_retract, RETRACT, bend_any)
    # A jammed sheath hands over to the endoscope.
    recovery = jnp.where(endo, recovery, SHEATH_ACTIONS + INSERT)
    action = jnp.where(es.robot.stalled, recovery, action)
    explore = jax.random.uniform(k_noise) < cfg.noise
    return jnp.where(explore, random_action, action).astype(jnp.int32)


def random_action(env: BronchoEnv, es: EnvState, key: jax.Array) -> jax.Array:
    """A uniformly random action (the ``--policy random`` baseline); () int32."""
    del env, es
    return jax.random.randint(key, (), 0, physics.NUM_ACTIONS).astype(jnp.int32)
