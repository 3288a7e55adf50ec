"""The endoscope camera: sphere tracing of the airway SDF and shading.

Reads the airway layer's SDF (``jaxbroncho.airways.sdf``); knows nothing of
physics, the env or the agents. Entry point: ``render``.
"""

from jaxbroncho.render.camera import CameraConfig, camera_rays, look_at, project
from jaxbroncho.render.field import (
    AnalyticField,
    GridField,
    RenderGrid,
    bake_render_grid,
    render_grid_from_sdf,
)
from jaxbroncho.render.overlay import OverlayConfig, Polyline
from jaxbroncho.render.render import render, render_depth, trace_image
from jaxbroncho.render.shade import ShadingConfig
from jaxbroncho.render.trace import Hit, trace_ray

__all__ = [
    "AnalyticField",
    "CameraConfig",
    "GridField",
    "Hit",
    "OverlayConfig",
    "RenderGrid",
    "Polyline",
    "ShadingConfig",
    "camera_rays",
    "look_at",
    "bake_render_grid",
    "project",
    "render",
    "render_depth",
    "render_grid_from_sdf",
    "trace_image",
    "trace_ray",
]
