"""Robot stages and queries: init, actuation commands, step, tip pose, backbone.

Stages are pure functions ``(model, state[, action]) -> state``; ``step``
composes them line by line. Functions are written for one robot; vmap them
at the edges (env, bench, tests). Library code never jits.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxbroncho.airways.sdf import SDFGrid
from jaxbroncho.physics import rod
from jaxbroncho.physics.actuation import (
    Actuation,
    action_delta,
    check_actuation,
    clip_actuation,
)
from jaxbroncho.physics.config import RobotModel
from jaxbroncho.physics.solver import solve
from jaxbroncho.physics.state import RobotState
from jaxbroncho.physics.wall import force_summary


def init_state(model: RobotModel, grid: SDFGrid, entry: jax.Array, entry_dir: jax.Array,
               actuation: Actuation | None = None) -> RobotState:
    """Robot at its initial (small) insertion, solved.

    Args:
      model: robot model.
      grid: airway SDF (``airway.grid``).
      entry: (3,) float, m, world: insertion point at the top of the trachea.
      entry_dir: (3,) float, world: insertion direction (unit), down the trachea.
      actuation: optional start actuation (default ``model.act_init``: sheath
        inserted ``insertion_init``, endoscope out ``extension_init``, straight).
    Returns:
      the solved state.
    """
    dt = model.EI_sheath.dtype
    act = Actuation.from_vector(model.act_init) if actuation is None else actuation
    check_actuation(model, act)
    act, clipped = clip_actuation(model, act)
    lay = rod.layout(model, act)
    n, m = model.n_elements, model.n_contacts
    entry = jnp.asarray(entry, dt)
    state = RobotState(
        actuation=act,
        solved_actuation=act,
        theta=lay.rest,
        rest=lay.rest,
        arc=lay.arc,
        nodes=jnp.zeros((n + 1, 3), dt) + entry,
        tip_frame=rod.base_frame(jnp.asarray(entry_dir, dt)),
        contact_force=jnp.zeros(m, dt),
        penetration=jnp.zeros((), dt),
        residual=jnp.zeros((), dt),
        iterations=jnp.zeros((), jnp.int32),
        converged=jnp.array(False),
        nonfinite=jnp.array(False),
        clipped=clipped,
        stalled=jnp.array(False),
    )
    return solve(model, grid, state, entry, jnp.asarray(entry_dir, dt))


def apply_actuation(model: RobotModel, state: RobotState, actuation: Actuation) -> RobotState:
    """Stage: command continuous actuation values (gradients flow through).

    Concrete values outside the limits raise ``ValueError``; traced values are
    clipped and ``state.clipped`` is set.

    Args:
      actuation: ``Actuation`` (insertion m, sheath bend (2,) rad, extension m,
        endoscope bend (2,) rad).
    """
    check_actuation(model, actuation)
    act, clipped = clip_actuation(model, actuation)
    return state.replace(actuation=act, clipped=clipped)


def apply_action(model: RobotModel, state: RobotState, action: jax.Array) -> RobotState:
    """Stage: one of the 12 discrete actions (``config.ACTION_NAMES``).

    0 sheath insert +3 mm, 1 sheath retract -3 mm, 2/3 sheath bend +-0.2 rad
    in xOz, 4/5 sheath bend +-0.2 rad in yOz, 6..11 the same for the
    endoscope (extension instead of insertion). The result is clipped to the
    limits and ``state.clipped`` says so (an action at a limit is a no-op).

    Args:
      action: () int in [0, 12); a concrete index out of range raises.
    """
    dt = state.theta.dtype
    v = state.actuation.vector + action_delta(model, action, dt)
    act, clipped = clip_actuation(model, Actuation.from_vector(v))
    return state.replace(actuation=act, clipped=clipped)


def step(model: RobotModel, grid: SDFGrid, state: RobotState, action: jax.Array,
         entry: jax.Array, entry_dir: jax.Array) -> RobotState:
    """One env step: apply a discrete action, then solve the equilibrium."""
    state = apply_action(model, state, action)
    state = solve(model, grid, state, entry, entry_dir)
    return state


def tip_pose(model: RobotModel, state: RobotState) -> tuple[jax.Array, jax.Array]:
    """Camera pose at the tip.

    Returns:
      position: (3,) float, m, world.
      rotation: (3, 3) float, columns = tip frame x, y, z; z is the tip
        direction (the last element's tangent), x/y are the endoscope's xOz/yOz
        bending axes transported along the rod.
    """
    del model
    return state.nodes[-1], state.tip_frame


def backbone(model: RobotModel, state: RobotState, n: int) -> jax.Array:
    """(n, 3) float, m, world: points evenly spaced in arc length, base to tip."""
    del model
    s = jnp.linspace(0.0, 1.0, n, dtype=state.arc.dtype) * state.arc[-1]
    return jnp.stack([jnp.interp(s, state.arc, state.nodes[:, i]) for i in range(3)], axis=1)


def contact_force_max(state: RobotState) -> jax.Array:
    """() float, N: largest contact force over the samples."""
    return force_summary(state.contact_force)[0]


def contact_force_mean(state: RobotState) -> jax.Array:
    """() float, N: mean contact force over the samples in contact (0 if none)."""
    return force_summary(state.contact_force)[1]
