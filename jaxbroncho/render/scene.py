"""An airway as the camera commands see it: grid, fast field, paths, mesh.

Glue for ``show``, ``validate`` and ``bench`` (and for users who want the
fast field of a case in one call): builds the airway through the airway
layer and derives the renderer's own lookup structures from its grid.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from jaxbroncho.airways import build_airway, get_case
from jaxbroncho.airways.sdf import SDFGrid
from jaxbroncho.render.field import render_grid_from_sdf

# Render grid spacing: a pixel of a 64x64 frame of a 10 mm lumen covers
# about 0.3 mm of wall; see docs/render.md for the depth error it costs.
RENDER_SPACING = 0.5e-3


@dataclasses.dataclass(frozen=True, eq=False)
class Scene:
    """One airway prepared for rendering.

    Attributes:
      airway: the ``jaxbroncho.airways.Airway``.
      grid: its baked SDF grid (float32, fine).
      field: the fast render field (``render_grid_from_sdf(grid)``, cell
        layout: one contiguous read a lookup).
    """

    airway: object
    grid: SDFGrid
    field: object

    def path(self, task: str) -> np.ndarray:
        """(M, 3) float64 centreline of a task's reference path, metres."""
        return np.asarray(self.airway.task(task).centerline, np.float64)

    def mesh(self):
        """The lumen surface (trimesh.Trimesh) from the airway layer, or our own."""
        try:
            return self.airway.mesh()
        except ImportError:
            from jaxbroncho.render.validate import marching_cubes_mesh

            return marching_cubes_mesh(self.grid)


@functools.lru_cache(maxsize=2)
def load_scene(case: str = "default", spacing: float = RENDER_SPACING, **overrides) -> Scene:
    """Build (and memoise) the scene of a named airway case.

    case: ``get_case`` name; spacing: render grid spacing, metres;
    overrides: ``AirwayConfig`` fields to change (e.g. ``max_generation``).
    """
    cfg = get_case(case)
    if overrides:
        tag = "-".join(f"{k}={v}" for k, v in sorted(overrides.items()))
        cfg = cfg.replace(name=f"{case}-{tag}", **overrides)
    airway = build_airway(cfg)
    field = render_grid_from_sdf(airway.grid, spacing=spacing, layout="cells")
    return Scene(airway=airway, grid=airway.grid, field=field)
