"""Actuation values of the robot, the 12 discrete actions and their limits.

Owns the mapping from an action index (or continuous values) to actuation,
clipping to the model's limits (inside jit: clip and flag) and the eager range
checks (outside jit: a clear ``ValueError``). Knows nothing of mechanics.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxbroncho.physics.config import ACTION_NAMES, NUM_ACTIONS, RobotModel


@struct.dataclass
class Actuation:
    """Actuation of the two tubes.

    Attributes:
      insertion: () float, m: sheath length deployed past the entry point.
      sheath_bend: (2,) float, rad: sheath bending-section angle in its xOz and
        yOz planes (positive turns the tip towards +x, +y of the local frame).
      extension: () float, m: endoscope length past the sheath tip.
      endo_bend: (2,) float, rad: endoscope bending-section angle, same planes.
    """

    insertion: jax.Array
    sheath_bend: jax.Array
    extension: jax.Array
    endo_bend: jax.Array

    @property
    def vector(self) -> jax.Array:
        """(6,) [insertion m, sheath xOz rad, sheath yOz rad, extension m, endo xOz, endo yOz]."""
        return jnp.concatenate([
            jnp.reshape(self.insertion, (1,)), self.sheath_bend,
            jnp.reshape(self.extension, (1,)), self.endo_bend,
        ])

    @classmethod
    def from_vector(cls, v: jax.Array) -> Actuation:
        """Inverse of ``vector``; v: (6,) float (m, rad, rad, m, rad, rad)."""
        v = jnp.asarray(v)
        return cls(insertion=v[0], sheath_bend=v[1:3], extension=v[3], endo_bend=v[4:6])


def _bend_clip(b: jax.Array, bmax: jax.Array) -> jax.Array:
    """Scale a (2,) bend onto the disc |b| <= bmax (total bend limit)."""
    n = jnp.sqrt(jnp.sum(b * b) + 1e-30)
    return b * jnp.minimum(1.0, bmax / n)


def clip_actuation(model: RobotModel, act: Actuation) -> tuple[Actuation, jax.Array]:
    """Clip to the limits; returns (clipped actuation, () bool: anything was clipped)."""
    v = act.vector
    lo, hi = model.act_lo.astype(v.dtype), model.act_hi.astype(v.dtype)
    c = Actuation.from_vector(jnp.clip(v, lo, hi))
    c = c.replace(
        sheath_bend=_bend_clip(c.sheath_bend, model.bend_max[0]),
        endo_bend=_bend_clip(c.endo_bend, model.bend_max[1]),
    )
    clipped = jnp.any(jnp.abs(c.vector - v) > 1e-6 * (1.0 + jnp.abs(v)))
    return c, clipped


def action_delta(model: RobotModel, action: jax.Array, dtype=jnp.float32) -> jax.Array:
    """(6,) actuation change of one discrete action (index order in ``ACTION_NAMES``).

    action: () int in [0, 12). Out-of-range indices raise outside jit; under jit
    they are clipped into range (``check_action`` is the eager guard).
    """
    check_action(action)
    a = jnp.clip(jnp.asarray(action, jnp.int32), 0, NUM_ACTIONS - 1)
    tube, kind = a // 6, a % 6
    sign = jnp.where(kind % 2 == 0, 1.0, -1.0).astype(dtype)
    # kind 0/1 -> translation slot, 2/3 -> xOz slot, 4/5 -> yOz slot.
    slot = tube * 3 + kind // 2
    size = jnp.where(kind < 2, model.step_translation, model.step_bend).astype(dtype)
    return jnp.zeros(6, dtype).at[slot].set(sign * size)


def action_deltas(model: RobotModel, dtype=jnp.float32) -> jax.Array:
    """(12, 6): ``action_delta`` of every action, row i for action i."""
    return jax.vmap(lambda a: action_delta(model, a, dtype))(jnp.arange(NUM_ACTIONS))


def action_targets(model: RobotModel, act: Actuation) -> jax.Array:
    """(12, 6): the actuation vector (``Actuation.vector`` units) each action
    commands from ``act``, clipped to the limits (``clip_actuation``); what the
    step reaches unless the robot stalls against the wall."""
    v = act.vector
    return jax.vmap(lambda d: clip_actuation(model, Actuation.from_vector(v + d))[0].vector)(
        action_deltas(model, v.dtype))


def step_units(model: RobotModel, dtype=jnp.float32) -> jax.Array:
    """(6,) one action's step per actuation slot (m for the two translations,
    rad for the four bends): the unit in which two actuations are compared.
    Read off ``action_deltas`` (each slot is moved by two actions, +/- its step)."""
    return jnp.max(jnp.abs(action_deltas(model, dtype)), axis=0)


def action_moves(model: RobotModel, act: Actuation, min_fraction: float = 0.25,
                 targets: jax.Array | None = None) -> jax.Array:
    """(12,) bool: which actions still move the actuation from ``act``.

    An action at a limit is clipped to a no-op (``clip_actuation``): the
    insertion at ``insertion_max``, a bend on its total-angle disc pushed
    outwards. An action counts as moving when the clipped change is at least
    ``min_fraction`` of its step (in its own unit, m or rad), so an action that
    would gain a sliver before the limit counts as spent too. Nothing here sees
    contact: an insertion that stalls against the wall still counts as moving.
    ``targets``: ``action_targets(model, act)`` (12, 6) where the caller has it.
    """
    v = act.vector
    if targets is None:
        targets = action_targets(model, act)
    step = jnp.sqrt(jnp.sum(action_deltas(model, v.dtype) ** 2, -1))
    return jnp.sqrt(jnp.sum((targets - v) ** 2, -1)) >= min_fraction * step


def check_action(action) -> None:
    """Raise ``ValueError`` for a concrete action index outside [0, 12)."""
    check_actions(action, "action", scalar=True)


def check_actions(actions, name: str = "actions", scalar: bool = False) -> None:
    """Raise ``ValueError`` unless the concrete ``actions`` (any shape; a scalar
    with ``scalar``) are integers in [0, 12). Tracers pass (under jit the
    action functions clip instead); bools are refused. ``name`` is how the
    message names them. The one action check of every layer."""
    if isinstance(actions, jax.core.Tracer):
        return
    a = np.asarray(actions)
    ok = np.issubdtype(a.dtype, np.integer) and (a.shape == () or not scalar)
    if not ok or (a.size and (a.min() < 0 or a.max() >= NUM_ACTIONS)):
        kind = "a scalar int" if scalar else "ints"
        got = repr(actions) if a.size <= 8 else f"dtype {a.dtype}, range {a.min()}..{a.max()}"
        raise ValueError(
            f"{name}={got} must be {kind} in [0, {NUM_ACTIONS}); order: "
            + ", ".join(f"{i}={n}" for i, n in enumerate(ACTION_NAMES))
        )


def check_actuation(model: RobotModel, act: Actuation) -> None:
    """Raise ``ValueError`` for concrete actuation values outside the model's limits."""
    leaves = jax.tree_util.tree_leaves(act)
    if any(isinstance(x, jax.core.Tracer) for x in leaves):
        return
    v = np.asarray(act.vector, np.float64)
    if np.asarray(model.act_lo).ndim != 1:  # batched model: checked per robot under jit
        return
    lo, hi = np.asarray(model.act_lo, np.float64), np.asarray(model.act_hi, np.float64)
    names = ("insertion", "sheath_bend[0]", "sheath_bend[1]", "extension", "endo_bend[0]",
             "endo_bend[1]")
    tol = 1e-6
    if v.ndim != 1:
        return
    for i, n in enumerate(names):
        if not (lo[i] - tol <= v[i] <= hi[i] + tol) or not np.isfinite(v[i]):
            raise ValueError(f"Actuation.{n}={v[i]!r} must lie in [{lo[i]:.6g}, {hi[i]:.6g}]")
    bmax = np.asarray(model.bend_max, np.float64)
    for k, (name, b) in enumerate((("sheath_bend", v[1:3]), ("endo_bend", v[4:6]))):
        if np.hypot(*b) > bmax[k] + tol:
            raise ValueError(
                f"Actuation.{name} total |bend|={np.hypot(*b):.6g} must be <= {bmax[k]:.6g}"
            )
