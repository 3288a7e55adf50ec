"""System identification: the two Young's moduli from observed backbone shapes.

Owns the identification of (E_sheath, E_endo), Pa, from the node positions
of the robot at K known actuations under known tip loads, by gradient
descent through the quasi-static solver, and the check that the data
identify both moduli. Reads ``physics`` only.

Model. For each actuation a_k (``Actuation.vector``, (6,)) and dead tip load
F_k ((3,), N) the solver gives the equilibrium nodes X_k(E) ((N+1, 3), m).
The loss is the mean squared node error in units of ``length_scale`` l:

    L(E) = 1 / (K (N+1)) sum_k sum_i |X_k,i(E) - Y_k,i|^2 / l^2

with Y the observed nodes. It is minimised over u = ln(E / E_guess) by Adam
(optax): log-moduli keep E positive and make a step a relative change of
either modulus, whatever their ratio (510 vs 307 MPa here, but EI differs
17x). dL/du comes from reverse mode through ``physics.solve``, whose root is
differentiated implicitly (one adjoint chain solve per actuation), never by
unrolling Newton iterations.

Identifiability. The stiffness only shows against a load. Where no load
acts (free space, no tip force), the equilibrium is theta = rest, and the
rest angle depends on the moduli only through the sheath's share
EI_s / (EI_s + EI_e) of the curvature where both tubes overlap a bending
section (``rod.layout``): such shapes fix at most the ratio E_s / E_e and
never the scale. A known tip load F bends the rod by about
F L^3 / (3 EI): by EI_s + EI_e along the sheath and by EI_e alone beyond
it, so a few actuations with different extensions and loads identify both.
Wall contact alone is weak: with a stiff penalty the wall prescribes the
touching points, the shape follows from geometry and the stiffness ratio,
and the scale shows only through the penetration F / k_c.
``identifiability`` measures this: the singular values of G = dX/du
((3 K (N+1), 2), m per unit log-modulus, stacked from ``sensitivity``'s
``wrt_moduli.nodes`` times the moduli); a small second singular value means
one combination of the moduli is not seen.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from jaxbroncho.airways.sdf import SDFGrid
from jaxbroncho.analysis.sensitivity import check_moduli, check_shape, respond
from jaxbroncho.checks import check_number
from jaxbroncho.physics import (
    Actuation,
    ContactField,
    RobotConfig,
    RobotModel,
    RobotState,
    init_state,
    with_youngs_moduli,
)
from jaxbroncho.physics.actuation import check_actuation

# The Adam step decays on a cosine to this fraction of ``learning_rate``, so
# the last iterations settle instead of hopping around the minimum.
_FINAL_LR_FRACTION = 0.02


@dataclasses.dataclass(frozen=True)
class SysIdConfig:
    """Settings of ``identify_moduli`` (static under jit).

    Attributes:
      steps: Adam iterations (30).
      learning_rate: Adam's first step on the log-moduli, about the relative
        change of a modulus per iteration (0.1); it decays on a cosine to 2%
        of this by the last step.
      b1: Adam's first-moment decay (0.5). With the optax default 0.9 the
        momentum carries the estimate past the minimum and around it: from
        30% off, 30 steps at learning rates 0.05-0.1 ended 0.1-7% from the
        truth (tiny robot, four loaded shapes); with 0.5 and this schedule
        within 0.01% (docs/analysis.md).
      length_scale: node error that counts as one unit of loss, m (1e-3).
    """

    steps: int = 30
    learning_rate: float = 0.1
    b1: float = 0.5
    length_scale: float = 1e-3

    def __post_init__(self):
        check_number("SysIdConfig", "steps", self.steps, 1, 100_000, integer=True)
        check_number("SysIdConfig", "learning_rate", self.learning_rate, 0.0, 10.0,
                     lo_open=True)
        check_number("SysIdConfig", "b1", self.b1, 0.0, 1.0, hi_open=True)
        check_number("SysIdConfig", "length_scale", self.length_scale, 0.0, 1.0, lo_open=True)


@struct.dataclass
class SysIdResult:
    """Outcome of ``identify_moduli`` (S = ``SysIdConfig.steps``).

    Attributes:
      moduli: (2,) float, Pa: the estimate (E_sheath, E_endo) after the last step.
      moduli_history: (S, 2) float, Pa: the estimate each step started from
        (row 0 is the guess).
      loss: (S,) float, dimensionless: the loss (module docstring) at each
        row of ``moduli_history``.
      rms_error: (S,) float, m: the root mean square node error there.
      converged: (S,) bool: every solve of that step met the tolerance.
      grad: (S, 2) float: the loss's gradient with respect to u = ln(E / guess)
        there (reverse mode through the implicit solves), what Adam stepped on.
    """

    moduli: jax.Array
    moduli_history: jax.Array
    loss: jax.Array
    rms_error: jax.Array
    converged: jax.Array
    grad: jax.Array


def _check_batch(model: RobotModel, entry, entry_dir, actuations, tip_forces) -> int:
    """Shape (always) and range (when concrete) checks; returns K."""
    check_shape("entry", entry, (3,))
    check_shape("entry_dir", entry_dir, (3,))
    shape = np.shape(actuations)
    if len(shape) != 2 or shape[1] != 6 or shape[0] < 1:
        raise ValueError(f"actuations must have shape (K, 6) with K >= 1, got {shape}")
    k = shape[0]
    check_shape("tip_forces", tip_forces, (k, 3))
    if not isinstance(actuations, jax.core.Tracer):
        for row in np.asarray(actuations, np.float64):
            check_actuation(model, Actuation.from_vector(row))
    if not isinstance(tip_forces, jax.core.Tracer) and not np.all(
            np.isfinite(np.asarray(tip_forces, np.float64))):
        raise ValueError("tip_forces must be finite (N)")
    return k


def _solve_all(model, config, grid, entry, entry_dir, moduli, actuations, tip_forces, starts):
    """(K,) ``RobotState``: each actuation under its tip load, warm started from ``starts``."""
    def one(start, act, force):  # the solve that ``sensitivity`` differentiates
        return respond(model, config, grid, start, entry, entry_dir, act, moduli, force)[1]

    return jax.vmap(one)(starts, actuations, tip_forces)


def _unloaded(model, config, grid, entry, entry_dir, moduli, actuations):
    """(K,) ``RobotState``: each actuation solved without a load (the warm starts)."""
    solid = with_youngs_moduli(model, moduli[0], moduli[1], config)
    return jax.vmap(lambda a: init_state(solid, grid, entry, entry_dir,
                                         Actuation.from_vector(a)))(actuations)


def _prepare(model, entry, entry_dir, moduli, actuations, tip_forces):
    check_moduli("guess", moduli)
    _check_batch(model, entry, entry_dir, actuations, tip_forces)
    dt = model.EI_sheath.dtype
    return tuple(jnp.asarray(x, dt) for x in (entry, entry_dir, moduli, actuations, tip_forces))


def identifiability(jacobian: jax.Array) -> jax.Array:
    """(2,) float, m per unit ln E: singular values of the shape Jacobian, largest first.

    Args:
      jacobian: (..., 2) float, m per unit ln E: d nodes / d ln E of the
        observed shapes, e.g. ``sens.wrt_moduli.nodes * sens.moduli`` of
        ``sensitivity`` at each actuation, stacked; the leading axes are
        flattened into the rows of G.
    Returns:
      the singular values s_1 >= s_2 of G. s_1 comes from the 2x2
      Gauss-Newton matrix G^T G in closed form, s_2 from the area
      s_1 s_2 = |g_1| |g_2 - proj_{g_1} g_2| (one Gram-Schmidt step, which
      keeps a small s_2 accurate where the eigenvalue formula would lose it
      to cancellation). s_2 / s_1 near 0 means one combination of the two
      moduli leaves the shapes unchanged (not identifiable); s_2 itself is
      the node motion (m, over all rows) of the least visible unit
      log-change.
    """
    if np.shape(jacobian)[-1:] != (2,):
        raise ValueError(f"jacobian must have a trailing axis of 2, got {np.shape(jacobian)}")
    g = jnp.reshape(jacobian, (-1, 2))
    a, b, c = jnp.sum(g[:, 0] ** 2), jnp.sum(g[:, 0] * g[:, 1]), jnp.sum(g[:, 1] ** 2)
    s1 = jnp.sqrt(0.5 * (a + c) + jnp.sqrt(0.25 * (a - c) ** 2 + b**2))
    perp = g[:, 1] - b / jnp.where(a > 0.0, a, 1.0) * g[:, 0]
    area = jnp.sqrt(a) * jnp.sqrt(jnp.sum(perp**2))
    return jnp.stack([s1, jnp.where(s1 > 0.0, area / jnp.where(s1 > 0.0, s1, 1.0), 0.0)])


def identify_moduli(model: RobotModel, config: RobotConfig, grid: SDFGrid | ContactField,
                    entry: jax.Array, entry_dir: jax.Array, actuations: jax.Array,
                    tip_forces: jax.Array, observed: jax.Array, guess: jax.Array,
                    settings: SysIdConfig = SysIdConfig(),
                    starts: RobotState | None = None) -> SysIdResult:
    """Estimate (E_sheath, E_endo) from observed nodes by Adam on the log-moduli.

    Each step solves the K actuations at the current estimate (warm started
    from the previous step's shapes), takes the gradient of the loss
    (module docstring) by implicit differentiation through ``physics.solve``
    and makes one Adam step on u = ln(E / guess) (``SysIdConfig``: a
    cosine-decayed step and a light momentum). Pure and jittable (``config``
    and ``settings`` static); shapes are checked always, values (positive
    guess, actuations in range, finite data) when concrete, before tracing.
    Check the data first with ``identifiability``: shapes without a load
    cannot fix the moduli's scale.

    Args:
      model: robot model (``make_model(config, dtype)``).
      config: the config of ``model``.
      grid: the walls (``SDFGrid``, ``ContactField`` or ``free_space_grid()``).
      entry: (3,) float, m, world: the clamp. entry_dir: (3,) float, unit.
      actuations: (K, 6) float, ``Actuation.vector`` rows (m, rad, rad, m,
        rad, rad), within the model's limits.
      tip_forces: (K, 3) float, N, world: known dead tip load of each.
      observed: (K, N+1, 3) float, m, world: observed node positions.
      guess: (2,) float, Pa: start (E_sheath, E_endo), > 0.
      settings: ``SysIdConfig`` (steps, learning rate, length scale).
      starts: optional (K,) batched ``RobotState`` (N joints): warm starts of
        the first step's solves, e.g. each actuation solved without a load at
        the guess (``init_state``). They change the Newton iterations only,
        not the equilibria; by default they are solved here.
    Returns:
      ``SysIdResult``: the estimate and the per-step history.
    """
    n = model.n_elements
    k = _check_batch(model, entry, entry_dir, actuations, tip_forces)
    if np.shape(observed) != (k, n + 1, 3):
        raise ValueError(f"observed must have shape ({k}, {n + 1}, 3) (K actuations, N+1 "
                         f"nodes), got {np.shape(observed)}")
    if not isinstance(observed, jax.core.Tracer) and not np.all(
            np.isfinite(np.asarray(observed, np.float64))):
        raise ValueError("observed must be finite (m)")
    if starts is not None and np.shape(starts.theta) != (k, n, 2):
        raise ValueError(f"starts must be a ({k},) batch of states with theta ({k}, {n}, 2), "
                         f"got theta {np.shape(starts.theta)}")
    entry, entry_dir, guess, actuations, tip_forces = _prepare(
        model, entry, entry_dir, guess, actuations, tip_forces)
    dt = guess.dtype
    observed = jnp.asarray(observed, dt)
    scale2 = jnp.asarray(settings.length_scale, dt) ** 2
    schedule = optax.cosine_decay_schedule(settings.learning_rate, settings.steps,
                                           _FINAL_LR_FRACTION)
    opt = optax.adam(schedule, b1=settings.b1)

    def loss(u, starts):  # u (2,): ln(E / guess); starts (K,) RobotState
        states = _solve_all(model, config, grid, entry, entry_dir, guess * jnp.exp(u),
                            actuations, tip_forces, starts)
        mse = jnp.mean(jnp.sum((states.nodes - observed) ** 2, axis=-1))
        return mse / scale2, (states, mse)

    def step(carry, _):
        u, opt_state, starts = carry
        (value, (states, mse)), grad = jax.value_and_grad(loss, has_aux=True)(u, starts)
        updates, opt_state = opt.update(grad, opt_state, u)
        row = (guess * jnp.exp(u), value, jnp.sqrt(mse), jnp.all(states.converged), grad)
        return (optax.apply_updates(u, updates), opt_state, states), row

    u0 = jnp.zeros(2, dt)
    if starts is None:
        starts = _unloaded(model, config, grid, entry, entry_dir, guess, actuations)
    (u, _, _), (history, losses, rms, converged, grads) = jax.lax.scan(
        step, (u0, opt.init(u0), starts), None, length=settings.steps)
    return SysIdResult(moduli=guess * jnp.exp(u), moduli_history=history, loss=losses,
                       rms_error=rms, converged=converged, grad=grads)
