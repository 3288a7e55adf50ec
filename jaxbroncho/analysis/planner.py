"""A gradient-based planner: continuous actuations by descent through the simulator.

Owns the planning of a sequence of continuous actuation changes (insertion
and both bends of both tubes at once) that brings the tip to an env task's
target while keeping the wall forces low, by gradient descent (optax Adam)
through the quasi-static solves, open-loop or in a receding horizon. Reads
the env for its fixed data (walls, reference paths, targets, insertion) and
its exit rules (``reward_and_exit``), so that its success, path length and
forces mean what the env's do; it never calls ``env.step`` (no discrete
action, no frame).

Model. From the robot state s_0, a plan is H increments d_h = D tanh(z_h)
((6,) each, ``Actuation.vector`` units; D = ``step_scale`` times the env's
per-action steps: 3 mm of insertion or extension, 0.2 rad of bend), so no
step exceeds what one discrete action per actuator could do. Rolling the
plan out solves s_h = solve(clip(a_{h-1} + d_h)) in turn (``physics.solve``,
each warm started from the last, its root differentiated implicitly). The
cost sums, over the H states,

    c_h = rem_h / r + w_lat (e_h / r)^2 + w_force max(F_h - F_soft, 0)^2
          + w_angle (1 - cos angle_h) + w_stall |(c_h - a_h) / D|^2

with rem_h the reference path still to go from the tip (``remaining_path``
in the path branch the tip is located in), e_h the tip's distance from the
path, r = ``lateral_scale`` (so a step of r along the path is worth as much
as the first r off it), F_h the largest
contact force (N) and angle_h that between the robot's tip direction and
its branch (as in the env's reward). The path branch is located at each
state (an integer, no gradient). dc/dz comes from reverse mode through the
H solves. Where the robot stalls against the wall (the command is cut to
the force limit, a piecewise-constant fraction), no gradient passes through
the cut part (the whole command is cut by one fraction, so none passes at
all): the force term steers away before that, and the last term, the part
of the command c_h that the stall left unreached (a_h the reached
actuation), gives a stalled plan the gradient that pulls its command back
within reach.

- ``plan``: ``iterations`` Adam steps on z ((H, 6)) from a start (the
  previous plan shifted by one step in the receding horizon).
- ``receding_horizon``: at every executed step, plan H ahead, execute the
  first increment, and repeat (``lax.scan`` over ``max_steps``) until the
  env's exit rules end the episode (success, force, angle, distance) or the
  step limit; a finished episode is frozen.
- ``open_loop``: one plan of ``max_steps`` increments from the start
  (``iterations`` Adam steps through the whole rollout), then executed as
  the receding horizon executes its steps.

Limits: a local method. The cost is smooth but not convex: at a junction
the tip can be pulled against the carina, and a stalled actuator passes no
gradient. The comparison with the scripted explorer and the RL agent is
notebooks/02_gradient_planner.ipynb. Its steps move all six actuators at
once, so its step count is not comparable with the env's action count NA.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jaxbroncho import physics
from jaxbroncho.checks import check_number
from jaxbroncho.env.bronchoscopy import BronchoEnv, EnvState
from jaxbroncho.env.config import EXIT_NONE, EXIT_NUMERICAL, EXIT_SUCCESS, EXIT_TIME
from jaxbroncho.env.reward import (
    angle_between,
    locate,
    remaining_path,
    reward_and_exit,
    safe_norm,
)
from jaxbroncho.physics.actuation import clip_actuation


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Settings of the planner (static under jit).

    Attributes:
      horizon: H, increments planned ahead in the receding horizon (4).
      iterations: Adam steps per plan (15).
      learning_rate: Adam's step on z (0.3; z is the tanh pre-image, so about
        a third of a full step per iteration).
      max_steps: executed steps of an episode (300); also the open-loop
        plan's length.
      step_scale: the largest increment per actuator and step, in the env's
        per-action steps (1).
      w_lateral: weight of the squared distance from the path (1).
      lateral_scale: r, m: the distance from the path that costs w_lateral
        (2 mm).
      w_force: weight of the squared contact force above ``force_soft``,
        per N^2 (1).
      force_soft: F_soft, N: forces below it cost nothing (0.5).
      w_angle: weight of 1 - cos of the tip's angle to its branch (0.1).
      w_stall: weight of the squared part of the command that a stall left
        unreached, per step D (1).
    """

    horizon: int = 4
    iterations: int = 15
    learning_rate: float = 0.3
    max_steps: int = 300
    step_scale: float = 1.0
    w_lateral: float = 1.0
    lateral_scale: float = 2e-3
    w_force: float = 1.0
    force_soft: float = 0.5
    w_angle: float = 0.1
    w_stall: float = 1.0

    def __post_init__(self):
        c = "PlannerConfig"
        check_number(c, "horizon", self.horizon, 1, 1000, integer=True)
        check_number(c, "iterations", self.iterations, 1, 100_000, integer=True)
        check_number(c, "learning_rate", self.learning_rate, 0.0, 100.0, lo_open=True)
        check_number(c, "max_steps", self.max_steps, 1, 100_000, integer=True)
        check_number(c, "step_scale", self.step_scale, 0.0, 10.0, lo_open=True)
        check_number(c, "w_lateral", self.w_lateral, 0.0, 1e6)
        check_number(c, "lateral_scale", self.lateral_scale, 0.0, 1.0, lo_open=True)
        check_number(c, "w_force", self.w_force, 0.0, 1e6)
        check_number(c, "force_soft", self.force_soft, 0.0, 100.0)
        check_number(c, "w_angle", self.w_angle, 0.0, 1e6)
        check_number(c, "w_stall", self.w_stall, 0.0, 1e6)


@struct.dataclass
class PlanResult:
    """One planned episode (T = ``max_steps``; batch axes lead under vmap).

    Attributes:
      success: () bool: the env's success exit.
      reason: () int32: the exit (``env.config`` EXIT_*; EXIT_TIME at the limit,
        EXIT_NUMERICAL where a solve went non-finite, as in the env).
      steps: () int32: executed steps until the exit.
      tl: () float: tip path length over the reference path's length (the
        env's ``episode/tl``).
      f_max, f_mean: () float, N: largest and mean largest contact force
        over the executed steps.
      generation: () int32: the path branch reached (the generation on a
        task's path).
      tips: (T + 1, 3) float, m: the tip after each step (row 0 the start;
        frozen after the exit).
      cost: (T,) float: the plan's first cost at each executed step (its
        last Adam iteration; open loop: the plan's cost history).
    """

    success: jax.Array
    reason: jax.Array
    steps: jax.Array
    tl: jax.Array
    f_max: jax.Array
    f_mean: jax.Array
    generation: jax.Array
    tips: jax.Array
    cost: jax.Array


def step_sizes(env: BronchoEnv, settings: PlannerConfig) -> jax.Array:
    """(6,) float: D, the largest increment per actuator and step (m, rad)."""
    m = env.model
    t, b = m.step_translation, m.step_bend
    return settings.step_scale * jnp.stack([t, b, b, t, b, b]).astype(jnp.float32)


def _advance(env, model, task, robot, k, delta):
    """Command a_prev + delta (clipped), solve; returns (robot, k, tip, path_dist, F,
    the commanded actuation (6,))."""
    act, _ = clip_actuation(model, physics.Actuation.from_vector(robot.actuation.vector + delta))
    robot = physics.solve(model, env.contact, robot.replace(actuation=act), *env.insertion(task))
    tip = physics.tip_pose(model, robot)[0]
    lines, num = env.tasks.lines[task], env.tasks.num[task]
    k, dist = locate(tip, lines, num, k)
    return robot, k, tip, dist, physics.contact_force_max(robot), act.vector


def _cost(env, model, task, robot, k, z, sizes, settings):
    """() the plan's cost (module docstring) of increments D tanh(z), z (H, 6)."""
    t = env.tasks
    lines, num = t.lines[task], t.num[task]

    def one(carry, zh):
        robot, k = carry
        robot, k, tip, dist, force, cmd = _advance(env, model, task, robot, k,
                                                   sizes * jnp.tanh(zh))
        rem = remaining_path(tip, lines, num, k)
        r = settings.lateral_scale
        cos = jnp.cos(angle_between(*env.directions(robot, task, k)))
        unreached = (cmd - robot.actuation.vector) / sizes
        c = (rem / r + settings.w_lateral * (dist / r) ** 2
             + settings.w_force * jnp.maximum(force - settings.force_soft, 0.0) ** 2
             + settings.w_angle * (1.0 - cos) + settings.w_stall * jnp.sum(unreached**2))
        return (robot, k), c

    _, costs = jax.lax.scan(one, (robot, k), z)
    return jnp.sum(costs)


def plan(env: BronchoEnv, model: physics.RobotModel, task: jax.Array, robot: physics.RobotState,
         k: jax.Array, z0: jax.Array, settings: PlannerConfig = PlannerConfig()):
    """Optimise one plan by Adam through its rollout.

    Args:
      env: the env (walls, paths, insertion, exit rules).
      model: the robot model of the episode (``env.robot_model(stiffness)``).
      task: () int: the env's task row.
      robot: the solved start state. k: () int: its path branch.
      z0: (H, 6) float: the start of z (increments D tanh(z)).
      settings: ``PlannerConfig``.
    Returns:
      (z (H, 6), costs (iterations,)): the optimised plan and the cost at
      each iteration's start.
    """
    sizes = step_sizes(env, settings)
    opt = optax.adam(settings.learning_rate)

    def it(carry, _):
        z, state = carry
        c, g = jax.value_and_grad(
            lambda z: _cost(env, model, task, robot, k, z, sizes, settings))(z)
        g = jnp.where(jnp.isfinite(g), g, 0.0)  # a non-finite solve gives no direction
        updates, state = opt.update(g, state, z)
        return (optax.apply_updates(z, updates), state), c

    (z, _), costs = jax.lax.scan(it, (z0, opt.init(z0)), None, length=settings.iterations)
    return z, costs


def _execute(env, model, task, ep: EnvState, delta) -> EnvState:
    """One executed step (frozen once ``ep.reason`` is set), with the env's exits.
    Of the env state only the robot, the path branch and the episode counters
    (steps, travel, force statistics, exit) are kept up to date; the frames
    stay the reset's."""
    t = env.tasks
    tip_before = physics.tip_pose(model, ep.robot)[0]
    robot, k, tip, dist, force, _ = _advance(env, model, task, ep.robot, ep.k, delta)
    robot_dir, branch_dir = env.directions(robot, task, k)
    _, reason, _ = reward_and_exit(env.config, tip, robot_dir, branch_dir, t.ends[task, k],
                                   t.target[task], force, dist, jnp.zeros((), tip.dtype))
    steps = ep.steps + 1
    reason = jnp.where(robot.nonfinite, EXIT_NUMERICAL, reason)  # as the env: ends the trial
    reason = jnp.where((steps >= env.config.max_actions) & (reason == EXIT_NONE), EXIT_TIME,
                       reason)
    new = ep.replace(robot=robot, k=k, steps=steps, travel=ep.travel + safe_norm(tip - tip_before),
                     force_max=jnp.maximum(ep.force_max, force), force_sum=ep.force_sum + force,
                     reason=reason)
    running = ep.reason == EXIT_NONE
    return jax.tree.map(lambda a, b: jnp.where(running, a, b), new, ep)


def _start(env, state) -> tuple[physics.RobotModel, jax.Array, EnvState]:
    es: EnvState = state.pipeline_state  # a reset's: counters at zero, no exit
    return env.robot_model(es.stiffness), es.task, es


def _result(env, task, ep: EnvState, tips, cost) -> PlanResult:
    reason = jnp.where(ep.reason == EXIT_NONE, EXIT_TIME, ep.reason)
    n = jnp.maximum(ep.steps, 1).astype(jnp.float32)
    return PlanResult(success=reason == EXIT_SUCCESS, reason=reason.astype(jnp.int32),
                      steps=ep.steps, tl=ep.travel / env.tasks.length[task],
                      f_max=ep.force_max, f_mean=ep.force_sum / n,
                      generation=ep.k.astype(jnp.int32), tips=tips, cost=cost)


def _check(env: BronchoEnv, settings: PlannerConfig):
    if not isinstance(env, BronchoEnv):
        raise TypeError(f"env must be a BronchoEnv, got {type(env).__name__}")
    if not isinstance(settings, PlannerConfig):
        raise TypeError(f"settings must be a PlannerConfig, got {type(settings).__name__}")


def receding_horizon(env: BronchoEnv, state, settings: PlannerConfig = PlannerConfig()
                     ) -> PlanResult:
    """One episode from ``state`` (an ``env.reset`` state), planned H ahead at every step.

    Pure and jittable (``env`` and ``settings`` static, closed over);
    ``jax.vmap`` over reset states runs trials side by side.
    """
    _check(env, settings)
    model, task, ep = _start(env, state)
    sizes = step_sizes(env, settings)
    h = settings.horizon

    def one(carry, _):
        ep, z = carry
        z, costs = plan(env, model, task, ep.robot, ep.k, z, settings)
        ep = _execute(env, model, task, ep, sizes * jnp.tanh(z[0]))
        z_next = jnp.concatenate([z[1:], jnp.zeros((1, 6), z.dtype)])
        return (ep, z_next), (physics.tip_pose(model, ep.robot)[0], costs[-1])

    tip0 = physics.tip_pose(model, ep.robot)[0]
    (ep, _), (tips, cost) = jax.lax.scan(one, (ep, jnp.zeros((h, 6), jnp.float32)), None,
                                         length=settings.max_steps)
    return _result(env, task, ep, jnp.concatenate([tip0[None], tips]), cost)


def open_loop(env: BronchoEnv, state, settings: PlannerConfig = PlannerConfig()) -> PlanResult:
    """One episode from ``state``: a single plan of ``max_steps`` increments, optimised
    through the whole rollout (``iterations`` Adam steps), then executed with the
    env's exits. ``cost`` is the plan's cost at each Adam iteration (padded with its
    last value to ``max_steps`` rows, or cut)."""
    _check(env, settings)
    model, task, ep = _start(env, state)
    sizes = step_sizes(env, settings)
    t = settings.max_steps
    z, costs = plan(env, model, task, ep.robot, ep.k, jnp.zeros((t, 6), jnp.float32), settings)

    def one(ep, zh):
        ep = _execute(env, model, task, ep, sizes * jnp.tanh(zh))
        return ep, physics.tip_pose(model, ep.robot)[0]

    tip0 = physics.tip_pose(model, ep.robot)[0]
    ep, tips = jax.lax.scan(one, ep, z)
    cost = jnp.concatenate([costs, jnp.full((max(t - costs.shape[0], 0),), costs[-1])])[:t]
    return _result(env, task, ep, jnp.concatenate([tip0[None], tips]), cost)
