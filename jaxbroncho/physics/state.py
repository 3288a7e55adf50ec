"""The per-step robot state pytree (MJX ``Data`` analogue).

Owns nothing but the container; the stages that fill it live in ``solver``
(equilibrium) and ``robot`` (actuation, queries).
"""

from __future__ import annotations

import jax
from flax import struct

from jaxbroncho.physics.actuation import Actuation


@struct.dataclass
class RobotState:
    """State of one robot after a stage.

    Attributes:
      actuation: commanded actuation (``Actuation``; m and rad).
      solved_actuation: actuation the current shape is in equilibrium for
        (differs from ``actuation`` only between ``apply_*`` and ``solve``, or
        after a non-finite solve, which reverts both to the last finite shape).
      theta: (N, 2) float, rad: joint rotations (warm start of the next solve).
      rest: (N, 2) float, rad: rest rotations of that shape's layout.
      arc: (N+1,) float, m: node arc lengths of that shape's layout.
      nodes: (N+1, 3) float, m, world: node positions, entry to tip.
      tip_frame: (3, 3) float: tip rotation, column 2 = tip direction.
      contact_force: (M,) float, N: normal wall force at each contact sample
        (M = 2N: element midpoints and distal nodes, interleaved base to tip).
      penetration: () float, m: deepest wall penetration (>= 0).
      residual: () float, N m: largest joint-torque imbalance at the solution.
      iterations: () int32: Newton iterations of the last solve.
      converged: () bool: residual below the model's tolerance and finite.
      nonfinite: () bool: the last solve produced a non-finite shape (rejected).
      clipped: () bool: the last actuation command was clipped to the limits.
      stalled: () bool: the last solve reached only part of the command (the
        actuators stalled against the wall, ``solver.stall_search``).
    """

    actuation: Actuation
    solved_actuation: Actuation
    theta: jax.Array
    rest: jax.Array
    arc: jax.Array
    nodes: jax.Array
    tip_frame: jax.Array
    contact_force: jax.Array
    penetration: jax.Array
    residual: jax.Array
    iterations: jax.Array
    converged: jax.Array
    nonfinite: jax.Array
    clipped: jax.Array
    stalled: jax.Array
