"""Sensitivity of the robot's equilibrium to its actuation and material.

Owns the Jacobians of what a step's equilibrium exposes (the backbone nodes,
the tip pose and the wall's contact forces) with respect to the six actuation values
(``Actuation.vector``) and the two Young's moduli (sheath, endoscope). Reads
``physics`` only; knows nothing of rendering, the env or RL.

Method. Let x = (a, E) with a the (6,) actuation (insertion m, sheath bend
xOz/yOz rad, extension m, endoscope bend xOz/yOz rad) and E the (2,) moduli
(Pa). ``physics.solve`` finds the joint angles theta(x) with
r(theta, x) = 0 (the joint-torque residual, N m) and differentiates the root
implicitly: dtheta/dx = -J^{-1} dr/dx, J = dr/dtheta (``lax.custom_root``).
Every output y here (the nodes x_i, the tip position x_N, the tip direction
= the last element's tangent, the contact forces f_m = k_c max(phi_m, 0))
is a function of theta and x, smooth away from contact onset, so
dy/dx = dy/dtheta dtheta/dx + dy/dx|_theta. With 8 inputs and
3 (N+1) + 3 + 3 + M + 2 outputs, forward mode is the cheaper one:
``jax.jvp`` along the 8 unit tangents (the ``jax.jacfwd`` construction), one
linearisation and 8 chain solves. The moduli enter through
``physics.with_youngs_moduli`` (EI = E I, EA = E A); internally the tangent
is along E / E_0 (dimensionless, well scaled) and divided by E_0 on return,
so the moduli Jacobians are per pascal.

Limits: the Jacobian is that of the unstalled equilibrium (the stall search's
accepted fraction is piecewise constant and carries no tangent), so a
command that would load the wall past ``force_limit`` has a Jacobian that
stops at the stall; contact forces and their max have kinks where a sample
touches or leaves the wall, and ``contact_force_max`` where the largest
sample changes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxbroncho.airways.sdf import SDFGrid
from jaxbroncho.physics import (
    Actuation,
    ContactField,
    RobotConfig,
    RobotModel,
    RobotState,
    solve,
    with_youngs_moduli,
)
from jaxbroncho.physics.actuation import check_actuation


@struct.dataclass
class Response:
    """What the sensitivity differentiates, for one solved robot.

    Attributes:
      nodes: (N+1, 3) float, m, world: the backbone's node positions, entry
        to tip (what ``sysid`` observes).
      tip_position: (3,) float, m, world (= nodes[-1]).
      tip_direction: (3,) float, unit, world (the tip frame's column 2).
      contact_force: (M,) float, N: normal wall force per contact sample
        (M = 2N, ``RobotState.contact_force``).
      contact_force_max: () float, N: the largest of them.
      contact_force_sum: () float, N: their sum.

    In a Jacobian (``Sensitivity``) each field gains a trailing axis: (6,)
    along ``Actuation.vector`` (per m for insertion and extension, per rad
    for the bends) or (2,) along (E_sheath, E_endo) (per Pa).
    """

    nodes: jax.Array
    tip_position: jax.Array
    tip_direction: jax.Array
    contact_force: jax.Array
    contact_force_max: jax.Array
    contact_force_sum: jax.Array


@struct.dataclass
class Sensitivity:
    """Jacobians of the equilibrium at one actuation and material.

    Attributes:
      value: ``Response`` at the linearisation point.
      wrt_actuation: ``Response`` of Jacobians along ``Actuation.vector``
        (columns: per m for insertion and extension, per rad for the bends):
        nodes (N+1, 3, 6) m/m or m/rad, tip_position (3, 6) m/m or m/rad,
        tip_direction (3, 6) 1/m or 1/rad, contact_force (M, 6) N/m or N/rad,
        contact_force_max and contact_force_sum (6,) N/m or N/rad.
      wrt_moduli: ``Response`` of Jacobians along (E_sheath, E_endo): nodes
        (N+1, 3, 2) m/Pa, tip_position (3, 2) m/Pa, tip_direction (3, 2)
        1/Pa, contact_force (M, 2) N/Pa, max and sum (2,) N/Pa. (The
        log-sensitivity, per unit relative change of a modulus, is this
        times ``moduli``.)
      actuation: (6,) float, the linearisation point (m, rad, rad, m, rad, rad).
      moduli: (2,) float, Pa, the linearisation point (E_sheath, E_endo).
      state: the solved ``RobotState``: ``converged`` says the equilibrium met
        the tolerance, ``stalled`` that only part of the actuation was reached
        (the Jacobian is then that of the stalled shape, module docstring);
        also a warm start for the next call.
    """

    value: Response
    wrt_actuation: Response
    wrt_moduli: Response
    actuation: jax.Array
    moduli: jax.Array
    state: RobotState


def is_concrete(*xs) -> bool:
    """No leaf of ``xs`` is a tracer (values can be checked before tracing)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(xs))


def check_shape(name: str, x, shape: tuple[int, ...]) -> None:
    if np.shape(x) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {np.shape(x)}")


def check_moduli(name: str, moduli) -> None:
    """Raise ``ValueError`` unless ``moduli`` is (2,) and, if concrete, finite and positive (Pa)."""
    check_shape(name, moduli, (2,))
    if is_concrete(moduli):
        m = np.asarray(moduli, np.float64)
        if not (np.all(np.isfinite(m)) and np.all(m > 0.0)):
            raise ValueError(f"{name} (E_sheath, E_endo) must be finite and > 0 Pa, got {m}")


def youngs_moduli(model: RobotModel, config: RobotConfig) -> jax.Array:
    """(2,) float, Pa: (E_sheath, E_endo) of ``model`` (EI / I with the config's sections)."""
    return jnp.stack([model.EI_sheath / config.sheath_I, model.EI_endo / config.endo_I])


def _check_robot(model: RobotModel, state: RobotState, entry, entry_dir, tip_force) -> None:
    n = model.n_elements
    check_shape("state.theta", state.theta, (n, 2))
    check_shape("state.nodes", state.nodes, (n + 1, 3))
    check_shape("entry", entry, (3,))
    check_shape("entry_dir", entry_dir, (3,))
    if tip_force is not None:
        check_shape("tip_force", tip_force, (3,))


def respond(model: RobotModel, config: RobotConfig, grid: SDFGrid | ContactField,
            state: RobotState, entry: jax.Array, entry_dir: jax.Array, actuation: jax.Array,
            moduli: jax.Array, tip_force: jax.Array | None = None
            ) -> tuple[Response, RobotState]:
    """The equilibrium at ``actuation`` and ``moduli``, warm started from ``state``.

    The function that ``sensitivity`` differentiates (and that a finite
    difference check evaluates).

    Args:
      model: robot model (``make_model(config, dtype)``); its moduli are
        replaced by ``moduli``.
      config: the config of ``model`` (its sections I and A).
      grid: the walls: an ``SDFGrid``, a ``ContactField`` or
        ``free_space_grid()``.
      state: the warm start: the solve moves from its shape at
        ``state.solved_actuation`` to ``actuation`` (``physics.solve``).
      entry: (3,) float, m, world: the clamp. entry_dir: (3,) float, unit.
      actuation: (6,) float, ``Actuation.vector`` layout (m, rad, rad, m,
        rad, rad); not clipped to the limits.
      moduli: (2,) float, Pa: (E_sheath, E_endo).
      tip_force: optional (3,) float, N, world: dead load at the tip.
    Returns:
      (``Response``, the solved ``RobotState``).
    """
    dt = state.theta.dtype
    moduli = jnp.asarray(moduli, dt)
    solid = with_youngs_moduli(model, moduli[0], moduli[1], config)
    cmd = state.replace(actuation=Actuation.from_vector(jnp.asarray(actuation, dt)))
    s = solve(solid, grid, cmd, entry, entry_dir, tip_force)
    f = s.contact_force
    return Response(nodes=s.nodes, tip_position=s.nodes[-1], tip_direction=s.tip_frame[:, 2],
                    contact_force=f, contact_force_max=jnp.max(f),
                    contact_force_sum=jnp.sum(f)), s


def sensitivity(model: RobotModel, config: RobotConfig, grid: SDFGrid | ContactField,
                state: RobotState, entry: jax.Array, entry_dir: jax.Array,
                tip_force: jax.Array | None = None) -> Sensitivity:
    """Jacobians of the nodes, tip pose and contact forces at ``state.actuation``.

    Forward mode through the quasi-static solve (see the module docstring):
    one solve at the linearisation point, then 8 implicit tangent solves.
    Pure and jittable (``config`` static); shapes are checked always, the
    moduli's sign and the actuation's range when concrete, before tracing.

    Args:
      model: robot model (``make_model(config, dtype)``, possibly through
        ``with_youngs_moduli``); its moduli are the linearisation point.
      config: the config of ``model``.
      grid: the walls: an ``SDFGrid``, a ``ContactField`` or
        ``free_space_grid()``.
      state: the robot (N joints): the linearisation point is its
        ``actuation`` (6 values: m, rad, rad, m, rad, rad), its shape the
        warm start (a state solved there needs no Newton iteration; the
        rest shape of ``init_state`` before its solve works too).
      entry: (3,) float, m, world: the clamp. entry_dir: (3,) float, unit.
      tip_force: optional (3,) float, N, world: dead load at the tip, held
        fixed.
    Returns:
      ``Sensitivity``: the ``Response`` and its Jacobians (units there).
    """
    _check_robot(model, state, entry, entry_dir, tip_force)
    moduli = youngs_moduli(model, config)
    check_moduli("model's Young's moduli", moduli)
    check_actuation(model, state.actuation)
    dt = state.theta.dtype
    act = state.actuation.vector
    x0 = jnp.concatenate([act, jnp.ones(2, dt)])

    def f(x):  # (8,) = (actuation, E / E_0) -> (Response, RobotState)
        return respond(model, config, grid, state, entry, entry_dir, x[:6], x[6:] * moduli,
                       tip_force)

    def push(t):
        return jax.jvp(f, (x0,), (t,), has_aux=True)

    value, jac, solved = jax.vmap(push, out_axes=(None, -1, None))(
        jnp.eye(8, dtype=dt))
    return Sensitivity(
        value=value,
        wrt_actuation=jax.tree_util.tree_map(lambda j: j[..., :6], jac),
        wrt_moduli=jax.tree_util.tree_map(lambda j: j[..., 6:] / moduli, jac),
        actuation=act,
        moduli=moduli,
        state=solved,
    )
