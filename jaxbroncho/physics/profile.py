"""Where a batched physics step spends its time: wall time per solver stage.

``stage_times`` runs the stages of ``robot.step`` on their own, each as one
jitted ``vmap`` over the same batch of states and actions, and reports the
median wall time of each per robot (microseconds, after compilation). The
stages are cumulative programs, so each figure is a difference of two
timings:

- ``search_start``: the actuation applied and the linearised warm start
  (``solver._search_start``: one forward-mode evaluation, two linear solves
  for the predicted move, one evaluation of the guess);
- ``newton_iteration``: one Newton iteration of the stall search with every
  lane iterating (Jacobian, LU solve, three line-search evaluations), from
  the start plus 1 and plus 4 iterations;
- ``tail``: the stall search under its batch rule minus the start and four
  iterations for all lanes, i.e. what the robots that need more than four
  iterations cost in the compacted buffers;
- ``finish``: the full step minus the stall search (the implicit-derivative
  wrapper, the final evaluation and the new state);
- ``lu_solve``: one batched dense solve of the (2N, 2N) damped Jacobians of
  these states alone (``jnp.linalg.solve``, LAPACK ``getrf`` per matrix),
  part of each linear solve above.

Wall times on a shared machine are noisy (10% between runs is common); the
medians of ``repeats`` calls damp it but do not remove it. The differences
mean something at bench batches (hundreds of robots or more): for a few
robots fixed per-call costs dominate and they can come out negative.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxbroncho.physics import rod, solver
from jaxbroncho.physics.robot import apply_action, step


def _median_seconds(fn, args, repeats):
    jax.block_until_ready(fn(*args))  # compile and warm
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def stage_times(model, grid, states, actions, entry, entry_dir, repeats: int = 5) -> dict:
    """Median wall time per robot (us) of each stage of one batched step.

    Args:
      model: ``RobotModel``; grid: the wall (``ContactField`` or SDF grid).
      states: ``RobotState`` batched on axis 0 (B robots).
      actions: (B,) int32 actions, applied to ``states`` by every stage.
      entry: (3,) m, entry_dir: (3,) unit, world.
      repeats: timed calls per stage (>= 1).
    Returns:
      dict of floats, us per robot: ``step``, ``search_start``,
      ``newton_iteration``, ``tail``, ``finish``, ``lu_solve`` (see the
      module docstring), and ``batch``.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    batch = int(states.theta.shape[0])
    if tuple(actions.shape) != (batch,):
        raise ValueError(f"actions must be ({batch},), one per robot, got {tuple(actions.shape)}")
    entry = jnp.asarray(entry, states.theta.dtype)
    entry_dir = jnp.asarray(entry_dir, states.theta.dtype)
    base = rod.base_frame(entry_dir)
    tip_force = jnp.zeros(3, states.theta.dtype)

    def start(st, a):
        return solver._search_start(model, grid, apply_action(model, st, a), entry, base,
                                    tip_force)

    def iterate(st, a, n):
        s, c = start(st, a)
        return solver._search_iterate(model, grid, s, c.replace(done=jnp.zeros((), bool)), n)

    def search(st, a):
        return solver.stall_search(model, grid, apply_action(model, st, a), entry, base,
                                   tip_force)

    def full(st, a):
        return step(model, grid, st, a, entry, entry_dir)

    def matrix(st, a):
        st = apply_action(model, st, a)
        lay = rod.layout(model, st.solved_actuation)
        prob = solver._Problem(model, grid, entry, base, tip_force)
        ev = prob.eval(st.theta, lay)
        ch = solver._jacobian(lay, ev.kin, ev.phi > 0.0, ev.phi, ev.normal, (ev.dn, ev.dphi),
                              ev.w, model.contact_stiffness)
        return ch.damped(solver._MU_START), -ev.r.reshape(-1)

    def timed(f, *args):
        return _median_seconds(jax.jit(jax.vmap(f)), args, repeats) / batch * 1e6

    t_step = timed(full, states, actions)
    t_start = timed(start, states, actions)
    t_one = timed(lambda st, a: iterate(st, a, 1), states, actions)
    t_four = timed(lambda st, a: iterate(st, a, 4), states, actions)
    t_search = timed(search, states, actions)
    mats, rhs = jax.jit(jax.vmap(matrix))(states, actions)
    t_lu = timed(jnp.linalg.solve, mats, rhs)
    return {
        "batch": batch,
        "step": t_step,
        "search_start": t_start,
        "newton_iteration": (t_four - t_one) / 3.0,
        "tail": t_search - t_four,
        "finish": t_step - t_search,
        "lu_solve": t_lu,
    }
