"""Anatomical airway trees, their SDF, surface mesh, tasks and reference paths.

The first layer: airways -> physics -> render -> env -> agents. Everything
here is built once per anatomy (numpy) into immutable pytrees that later
layers read under jit.
"""

from jaxbroncho.airways.airway import Airway, build_airway, tree_capsules
from jaxbroncho.airways.config import CASES, LOBE_NAMES, LOBES, AirwayConfig, get_case
from jaxbroncho.airways.sdf import (
    Capsules,
    SDFGrid,
    analytic_distance,
    bake_capsules,
    combine_grids,
    grid_distance,
    grid_distance_and_gradient,
    pad_grids,
)
from jaxbroncho.airways.tasks import NAMED_TASKS, ReferencePath, TaskSpec, task_spec
from jaxbroncho.airways.tree import AirwayTree

__all__ = [
    "Airway",
    "AirwayConfig",
    "AirwayTree",
    "CASES",
    "Capsules",
    "LOBES",
    "LOBE_NAMES",
    "NAMED_TASKS",
    "ReferencePath",
    "SDFGrid",
    "TaskSpec",
    "analytic_distance",
    "bake_capsules",
    "combine_grids",
    "build_airway",
    "get_case",
    "grid_distance",
    "grid_distance_and_gradient",
    "pad_grids",
    "task_spec",
    "tree_capsules",
]
