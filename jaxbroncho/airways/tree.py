"""The airway tree pytree: branches, their centerlines, radii and labels.

World frame (all of jaxbroncho): x towards the patient's left, y anterior,
z superior (cranial); metres. The trachea's entry (the insertion point) is at
the origin and the trachea runs down -z.

Branch order is breadth-first: a parent always precedes its children, and the
trachea is branch 0. Knows nothing of SDFs, robots or rendering.
"""

from __future__ import annotations

import jax
import numpy as np
from flax import struct

from jaxbroncho.airways.config import LOBE_NAMES


@struct.dataclass
class AirwayTree:
    """One anatomical airway tree (immutable; read by every later layer).

    Attributes:
      points: (nb, P, 3) float, metres: centerline samples, proximal to distal.
      radius: (nb, P) float, metres: lumen radius at each sample.
      parent: (nb,) int32: parent branch, -1 for the trachea.
      children: (nb, 2) int32: child branches, -1 where absent.
      generation: (nb,) int32: 0 for the trachea.
      lobe: (nb,) int32: lobe label (see ``config.LOBE_NAMES``).
    """

    points: jax.Array
    radius: jax.Array
    parent: jax.Array
    children: jax.Array
    generation: jax.Array
    lobe: jax.Array

    @property
    def num_branches(self) -> int:
        return int(self.parent.shape[0])

    def lengths(self) -> np.ndarray:
        """(nb,) float, metres: arc length of each branch's centerline."""
        p = np.asarray(self.points)
        return np.linalg.norm(np.diff(p, axis=1), axis=-1).sum(-1)

    def lobes_present(self) -> list[str]:
        labels = sorted(set(np.asarray(self.lobe).tolist()) - {0})
        return [LOBE_NAMES[i] for i in labels]

    def ancestors(self, branch: int) -> list[int]:
        """Branch ids from the trachea down to ``branch`` (inclusive)."""
        parent = np.asarray(self.parent)
        path = [int(branch)]
        while parent[path[-1]] >= 0:
            path.append(int(parent[path[-1]]))
        return path[::-1]
