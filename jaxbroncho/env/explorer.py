"""Scripted explorers that steer with privileged information: the reference path.

Used for the Stage I data collection and as evidence that the tasks can be
solved in this simulator. Two of them:

* ``lookahead_action`` (``--policy explorer``): each step it simulates the
  candidate actions of the active tube (the six of the tube the heuristic
  below would drive, plus inserting and retracting the other tube) with the physics, and
  takes the one whose outcome scores best: progress of the tip along the
  reference path, minus its misalignment with the path ahead, contact force
  beyond a soft level, distance off the path and a stall, with a sheath-bend
  cap, a cost for a sheath bent in both planes and one for undoing the last
  bend, and a bonus for reaching the target. Eight solves per step; it
  finds the bend that lets a tight tube slide on, which the
  heuristic cannot see (in a 5th-generation branch an endoscope bent 0.2 rad
  too far stalls at the wall, one bent less slides 10 mm further).
* ``explorer_action`` (``--policy heuristic``): geometry only, one solve per
  step (the environment's). Each step it looks a few branch radii ahead along
the reference centerline (projected onto the current and next branch only),
bends the active tube towards that point when the tip points away from it,
inserts when one step keeps the tip within the tube's clearance, and backs
off the tube that bears the largest contact force when the wall pushes hard
or the tip strays; with probability ``noise`` it takes a random action
instead. It follows the paper's convenience prior (sheath before generation
3, endoscope after), like the baselines, and hands over to the endoscope
early when the wall holds the sheath back; the sheath follows a far-extended
endoscope while its branch has room.

Both act one step at a time; ``rollout.run_trials(..., replan=K)`` adds
planning over whole episodes on top: failed episodes are simulated again
from the hand-over with fresh noise (``--replan`` in the rollout command).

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
from jaxbroncho.checks import check_number
from jaxbroncho.env.bronchoscopy import PRIOR_GENERATION, SHEATH_ACTIONS, BronchoEnv, EnvState
from jaxbroncho.env.reward import (
    aim_misalignment,
    aim_point,
    branch_distances,
    locate,
    project_on_path,
    safe_norm,
)

# Action offsets within a tube's six (physics.ACTION_NAMES).
INSERT, RETRACT, BENDX_POS, BENDX_NEG, BENDY_POS, BENDY_NEG = range(6)


@dataclasses.dataclass(frozen=True)
class ExplorerConfig:
    """Settings of the scripted explorer.

    lookahead: the largest distance along the reference path to aim at [m].
    lookahead_radii: the aim distance in radii of the current path branch; the
      aim is ``clip(lookahead_radii * radius, lookahead_min, lookahead)``, so it
      does not cut the corners of short, narrow branches [-].
    lookahead_min: the smallest aim distance [m].
    align: angle to the aim point below which the explorer inserts [rad]; in
      narrow branches the angle whose drift over one step stays within the
      active tube's clearance, down to ``align_min`` [rad].
    align_min: the smallest such angle [rad].
    back_force: contact force above which it retracts the tube that bears it [N].
    back_distance: distance from the path above which it retracts if the aim
      point lies behind the tip [m].
    noise: probability of a uniformly random action instead [-].
    recover_retract: after a stalled command, probability of retracting (else a
      random bend of the active tube) [-].
    handover: endoscope extension past its initial value beyond which the
      endoscope leads even before generation 3 (after the sheath jammed) [m].
    handover_force: contact force on the sheath above which the endoscope
      takes over before generation 3 [N].
    follow: fraction of the endoscope's extension range past which forward
      moves advance the sheath (with the endoscope) instead [-].
    sheath_clearance: the sheath follows the endoscope only while the path
      branch at its tip is wider than its radius by this much [m].
    follow_force: ... and while its largest contact force is below this [N].

    The look-ahead explorer scores each simulated outcome as
    ``progress / step - w_align * misalignment - w_force * max(f - force_soft, 0)
    - w_off * max(off - clearance, 0) / clearance - w_stall * stalled``
    (progress of the tip's projection on the path [m], misalignment with the
    aim point [rad], largest contact force f [N], distance off the path [m]),
    plus ``follow_bonus`` for advancing the sheath over the endoscope where it
    has room and minus ``switch_cost`` for driving the other tube otherwise,
    plus ``goal_bonus`` if the outcome's tip lies within the environment's
    success radius of the target (the explorer knows the criterion: near
    the target the force and stall terms would otherwise keep it from the
    last partial push that reaches it), minus ``w_sheath_planar`` times the
    sheath's bend in its lesser plane in steps of bend and ``w_reverse`` for
    the bend that undoes the last action, and picks the best with Gumbel
    noise of scale ``temperature``: w_align [1/rad], w_force [1/N],
    force_soft [N], w_off, w_stall, follow_bonus, switch_cost, goal_bonus,
    w_sheath_planar, w_reverse, temperature [-].
    sheath_bend_max: candidates that command a total sheath bend beyond this
      are ruled out [rad] (10 turns it off). The one-step look-ahead cannot
      see how the sheath's bend at the hand-over sets up the endoscope's
      later turns: on UL5 a sheath bent 0.8 rad sends the endoscope into the
      wall two junctions on (docs/log/env.md).
    w_sheath_planar: cost of a sheath bent in both planes, per step of bend
      (``step_bend``) in the lesser one [-]: on UL5, under the cap, a sheath
      bent (0.6, 0.2) rad at the hand-over failed in 10 trials of 10.
    w_reverse: cost of the bend that undoes the last action (the same tube
      and plane, the opposite sign) [-]: without it the look-ahead falls into
      two-step cycles where each of two shapes prefers the other.
    """

    lookahead: float = 20e-3
    lookahead_radii: float = 4.0
    lookahead_min: float = 5e-3
    align: float = 0.25
    align_min: float = 0.08
    back_force: float = 1.5
    back_distance: float = 8e-3
    noise: float = 0.05
    recover_retract: float = 0.5
    handover: float = 5e-3
    handover_force: float = 0.5
    follow: float = 0.5
    sheath_clearance: float = 0.5e-3
    follow_force: float = 0.75
    w_align: float = 1.0
    w_force: float = 2.0
    force_soft: float = 1.0
    w_off: float = 1.0
    w_stall: float = 0.5
    follow_bonus: float = 0.2
    switch_cost: float = 0.5
    temperature: float = 0.1
    sheath_bend_max: float = 0.65
    goal_bonus: float = 5.0
    w_sheath_planar: float = 2.0
    w_reverse: float = 1.0

    def __post_init__(self):
        for name, lo, hi in (
            ("lookahead", 1e-4, 0.1),
            ("lookahead_radii", 0.0, 100.0),
            ("lookahead_min", 1e-4, self.lookahead),
            ("align", 0.0, 3.0),
            ("align_min", 0.0, self.align),
            ("back_force", 0.0, 1e3),
            ("back_distance", 1e-4, 0.2),
            ("noise", 0.0, 1.0),
            ("recover_retract", 0.0, 1.0),
            ("handover", 0.0, 0.1),
            ("handover_force", 0.0, 1e3),
            ("follow", 0.0, 1.0),
            ("sheath_clearance", 0.0, 0.05),
            ("follow_force", 0.0, 1e3),
            ("w_align", 0.0, 1e3),
            ("w_force", 0.0, 1e3),
            ("force_soft", 0.0, 1e3),
            ("w_off", 0.0, 1e3),
            ("w_stall", 0.0, 1e3),
            ("follow_bonus", 0.0, 1e3),
            ("switch_cost", 0.0, 1e3),
            ("temperature", 0.0, 1e3),
            ("sheath_bend_max", 0.0, 10.0),
            ("goal_bonus", 0.0, 1e3),
            ("w_sheath_planar", 0.0, 1e3),
            ("w_reverse", 0.0, 1e3),
        ):
            check_number("ExplorerConfig", name, getattr(self, name), lo, hi)


def _misalignment(model, robot, lines, num, radius, k, cfg) -> jax.Array:
    """() rad: angle between the tip's direction and the aim point."""
    tip, rot = physics.tip_pose(model, robot)
    return aim_misalignment(lines, num, radius, k, tip, rot[:, 2], cfg.lookahead_radii,
                            cfg.lookahead_min, cfg.lookahead)


def _endoscope_leads(env: BronchoEnv, es: EnvState, cfg: ExplorerConfig) -> jax.Array:
    """() bool: the endoscope is the active tube (the prior, or the sheath jammed)."""
    endo_out = es.robot.actuation.extension > env.robot_config.extension_init + cfg.handover
    return (es.k >= PRIOR_GENERATION) | endo_out


def _sheath_branch(model, es: EnvState, lines, num) -> jax.Array:
    """() int: the path branch at the sheath tip, the deepest nearest up to the tip's."""
    d = branch_distances(es.robot.nodes[model.n_sheath], lines, num)
    d = jnp.where(jnp.arange(d.shape[0]) <= es.k, d, jnp.inf)
    return d.shape[0] - 1 - jnp.argmin(d[::-1])


def explorer_action(
    env: BronchoEnv, es: EnvState, key: jax.Array, cfg: ExplorerConfig = ExplorerConfig()
) -> jax.Array:
    """The explorer's action for one environment state; () int32."""
    model = env.robot_model(es.stiffness)
    tip, rot = physics.tip_pose(model, es.robot)
    t = env.tasks
    lines, num, radius = t.lines[es.task], t.num[es.task], t.radius[es.task]
    ahead = jnp.clip(cfg.lookahead_radii * radius[es.k], cfg.lookahead_min, cfg.lookahead)
    aim = aim_point(lines, num, tip, ahead, es.k)
    u = aim - tip
    u = u / safe_norm(u)
    ex, ey, ez = u @ rot[:, 0], u @ rot[:, 1], u @ rot[:, 2]
    err = jnp.arctan2(jnp.sqrt(ex * ex + ey * ey), ez)
    # The sheath leads to generation 3 (the convenience prior), unless it has
    # jammed: once the endoscope has been pushed out past the sheath, it leads.
    endo = _endoscope_leads(env, es, cfg)
    tube = jnp.where(endo, SHEATH_ACTIONS, 0)
    # A bend in xOz turns the tip towards its +-x axis, in yOz towards +-y:
    # correct the larger component of the error.
    bend = jnp.where(
        jnp.abs(ex) >= jnp.abs(ey),
        jnp.where(ex > 0, BENDX_POS, BENDX_NEG),
        jnp.where(ey > 0, BENDY_POS, BENDY_NEG),
    )
    # Insert only if one step keeps the tip within the clearance of the
    # active tube in the current branch; at least ``align_min``.
    r_tube = jnp.where(endo, model.r_endo, model.r_sheath)
    clearance = jnp.maximum(radius[es.k] - r_tube, 0.0)
    align = jnp.clip(jnp.arctan2(clearance, model.step_translation), cfg.align_min, cfg.align)
    move = jnp.where(err > align, bend, INSERT)
    _, path_dist = locate(tip, lines, num, es.k)
    # Off the path and pointing away from it: back off rather than push on.
    lost = (path_dist > cfg.back_distance) & (err > 0.5 * jnp.pi)
    move = jnp.where(lost, RETRACT, move)
    action = tube + move
    # The sheath follows a far-extended endoscope (inserted while aligned, so
    # the endoscope's limited extension is not spent before the target), as
    # long as the path branch at the sheath tip has room for it and the wall
    # does not already hold it back (samples 0 .. 2 n_sheath - 1 lie on the
    # sheath's elements).
    force = es.robot.contact_force
    sheath_force = jnp.max(force[: 2 * model.n_sheath])
    k_sheath = _sheath_branch(model, es, lines, num)
    roomy = (radius[k_sheath] > model.r_sheath + cfg.sheath_clearance) & (
        sheath_force < cfg.follow_force
    )
    far_out = es.robot.actuation.extension > cfg.follow * env.robot_config.extension_max
    action = jnp.where(endo & far_out & roomy & (move == INSERT), INSERT, action)
    # A sheath that the wall holds back hands over to the endoscope.
    action = jnp.where(~endo & (sheath_force > cfg.handover_force) & (move == INSERT),
                       SHEATH_ACTIONS + INSERT, action)
    # Pushed hard: retract the tube that bears the largest contact force.
    on_sheath = jnp.argmax(force) < 2 * model.n_sheath
    pushed = jnp.max(force) > cfg.back_force
    action = jnp.where(pushed, jnp.where(on_sheath, RETRACT, SHEATH_ACTIONS + RETRACT), action)
    k_noise, k_act, k_rec, k_pick = jax.random.split(key, 4)
    random_action = jax.random.randint(k_act, (), 0, SHEATH_ACTIONS) + tube
    # Blocked by the wall (the actuators stalled on the last command): back off
    # or bend, at random, as a person jiggles a stuck scope.
    bend_any = jax.random.randint(k_pick, (), BENDX_POS, BENDY_NEG + 1)
    recovery = tube + jnp.where(jax.random.uniform(k_rec) < cfg.recover_retract, RETRACT, bend_any)
    # A jammed sheath hands over to the endoscope.
    recovery = jnp.where(endo, recovery, SHEATH_ACTIONS + INSERT)
    action = jnp.where(es.robot.stalled & ~pushed, recovery, action)
    explore = jax.random.uniform(k_noise) < cfg.noise
    return jnp.where(explore, random_action, action).astype(jnp.int32)


def _candidates(env: BronchoEnv, es: EnvState, cfg: ExplorerConfig):
    """The look-ahead's candidate actions (8,) int32 and their fixed bonuses (8,).

    The six actions of the active tube, then inserting and retracting the
    other one (which hands over to the endoscope before generation 3 and lets
    the sheath follow after).
    """
    model = env.robot_model(es.stiffness)
    t = env.tasks
    lines, num, radius = t.lines[es.task], t.num[es.task], t.radius[es.task]
    endo = _endoscope_leads(env, es, cfg)
    tube = jnp.where(endo, SHEATH_ACTIONS, 0)
    other = jnp.where(endo, 0, SHEATH_ACTIONS)
    candidates = jnp.concatenate(
        [tube + jnp.arange(SHEATH_ACTIONS), other + jnp.array([INSERT, RETRACT])]
    )
    # The sheath follows where its tip's branch has room for it and the wall
    # does not hold it yet (a loaded sheath spends the force budget of every
    # command); retracting the other tube relieves it.
    k_sheath = _sheath_branch(model, es, lines, num)
    sheath_force = jnp.max(es.robot.contact_force[: 2 * model.n_sheath])
    follow = endo & (radius[k_sheath] > model.r_sheath + cfg.sheath_clearance) & (
        sheath_force < cfg.follow_force
    )
    other_bonus = jnp.where(follow, cfg.follow_bonus, -cfg.switch_cost)
    bonus = jnp.concatenate([jnp.zeros(SHEATH_ACTIONS), jnp.stack([other_bonus, -cfg.switch_cost])])
    # Undoing the last bend (same tube and plane, opposite sign) is what a
    # greedy one-step look-ahead does when two shapes each prefer the other.
    last = es.last_action
    last_bend = (last >= 0) & (last % SHEATH_ACTIONS >= BENDX_POS)
    undo = last + jnp.where(last % 2 == 0, 1, -1)
    bonus = bonus - cfg.w_reverse * (last_bend & (candidates == undo))
    return candidates, bonus


def _outcomes(env: BronchoEnv, es: EnvState, candidates: jax.Array, cfg: ExplorerConfig):
    """Simulate each candidate (``physics.solve``); per-candidate terms of the score.

    Returns a dict of (C,) arrays: ``progress`` [steps] (advance of the tip's
    projection on the path over one insertion step), ``misalign`` [rad],
    ``excess_force`` [N] (largest contact force beyond ``force_soft``),
    ``off`` [-] (distance off the path beyond the clearance, in clearances),
    ``stalled`` [0/1], ``sheath_bend`` [rad] (the commanded total),
    ``sheath_nonplanar`` [steps of bend] (its lesser plane), ``reached`` [0/1].
    """
    model = env.robot_model(es.stiffness)
    t = env.tasks
    lines, num, radius = t.lines[es.task], t.num[es.task], t.radius[es.task]
    endo = _endoscope_leads(env, es, cfg)
    tip0, _ = physics.tip_pose(model, es.robot)
    _, _, s0, _ = project_on_path(lines, num, tip0, es.k)
    r_tube = jnp.where(endo, model.r_endo, model.r_sheath)

    def one(action):
        commanded = physics.apply_action(model, es.robot, action)
        robot = physics.solve(model, env.contact, commanded, *env.insertion(es.task))
        tip, _ = physics.tip_pose(model, robot)
        k, _ = locate(tip, lines, num, es.k)
        _, _, s1, off = project_on_path(lines, num, tip, es.k)
        clearance = jnp.maximum(radius[k] - r_tube, 1e-4)
        return {
            "progress": (s1 - s0) / model.step_translation,
            "misalign": _misalignment(model, robot, lines, num, radius, k, cfg),
            "excess_force": jnp.maximum(jnp.max(robot.contact_force) - cfg.force_soft, 0.0),
            "off": jnp.maximum(off - clearance, 0.0) / clearance,
            "stalled": robot.stalled.astype(jnp.float32),
            "sheath_bend": safe_norm(commanded.actuation.sheath_bend),
            "sheath_nonplanar": jnp.min(jnp.abs(commanded.actuation.sheath_bend)) / model.step_bend,
            "reached": (safe_norm(tip - t.target[es.task])
                        < env.config.success_radius).astype(jnp.float32),
        }

    return jax.vmap(one)(candidates)


def _forward_score(o: dict, cfg: ExplorerConfig) -> jax.Array:
    return (
        o["progress"] - cfg.w_align * o["misalign"] - cfg.w_force * o["excess_force"]
        - cfg.w_off * o["off"] - cfg.w_stall * o["stalled"]
        - 1e3 * (o["sheath_bend"] > cfg.sheath_bend_max + 1e-6)
        - cfg.w_sheath_planar * o["sheath_nonplanar"]
        + cfg.goal_bonus * o["reached"]
    )


def lookahead_scores(
    env: BronchoEnv, es: EnvState, cfg: ExplorerConfig = ExplorerConfig()
) -> tuple[jax.Array, jax.Array]:
    """The look-ahead explorer's candidates (8,) int32 and their scores (8,).

    The candidates are the six actions of the active tube, inserting the other
    one (which hands over to the endoscope before generation 3 and lets the
    sheath follow after) and retracting it; each is simulated
    (``physics.solve``) and scored as ``ExplorerConfig`` describes.
    """
    candidates, bonus = _candidates(env, es, cfg)
    return candidates, _forward_score(_outcomes(env, es, candidates, cfg), cfg) + bonus


def lookahead_action(
    env: BronchoEnv, es: EnvState, key: jax.Array, cfg: ExplorerConfig = ExplorerConfig()
) -> jax.Array:
    """The look-ahead explorer's action for one environment state; () int32.

    The best scored candidate (``lookahead_scores``) under Gumbel noise of
    scale ``cfg.temperature``; with probability ``cfg.noise`` a random action
    of the active tube instead.
    """
    candidates, scores = lookahead_scores(env, es, cfg)
    return _pick(candidates, scores, key, cfg)


def _pick(candidates, scores, key, cfg: ExplorerConfig) -> jax.Array:
    tube = candidates[0]
    k_gumbel, k_noise, k_act = jax.random.split(key, 3)
    noisy = scores + cfg.temperature * jax.random.gumbel(k_gumbel, scores.shape)
    pick = candidates[jnp.argmax(noisy)]
    random_move = tube + jax.random.randint(k_act, (), 0, SHEATH_ACTIONS)
    explore = jax.random.uniform(k_noise) < cfg.noise
    return jnp.where(explore, random_move, pick).astype(jnp.int32)


def random_action(env: BronchoEnv, es: EnvState, key: jax.Array) -> jax.Array:
    """A uniformly random action (the ``--policy random`` baseline); () int32."""
    del env, es
    return jax.random.randint(key, (), 0, physics.NUM_ACTIONS).astype(jnp.int32)
