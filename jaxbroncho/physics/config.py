"""Robot configuration (frozen, validated) and the fixed robot model pytree.

Owns the physical parameters of the dual-segment robot (outer sheath, inner
endoscope) and its actuation limits. Knows nothing about airways, rendering or
RL. Everything is SI: metres, pascals, newtons, radians.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from jaxbroncho.checks import check_number

# Index order of the paper's 12 discrete actions (one per step).
ACTION_NAMES = (
    "sheath_insert",  # 0: sheath insertion +step
    "sheath_retract",  # 1: sheath insertion -step
    "sheath_bend_x_pos",  # 2: sheath bend +0.2 rad in its xOz plane
    "sheath_bend_x_neg",  # 3: sheath bend -0.2 rad in its xOz plane
    "sheath_bend_y_pos",  # 4: sheath bend +0.2 rad in its yOz plane
    "sheath_bend_y_neg",  # 5: sheath bend -0.2 rad in its yOz plane
    "endo_extend",  # 6: endoscope extension +step
    "endo_retract",  # 7: endoscope extension -step
    "endo_bend_x_pos",  # 8
    "endo_bend_x_neg",  # 9
    "endo_bend_y_pos",  # 10
    "endo_bend_y_neg",  # 11
)
NUM_ACTIONS = len(ACTION_NAMES)


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """Dual-segment robot: outer sheath and inner endoscope on one centreline.

    Material and section values are the paper's (Zhao et al., BronchoCopilot,
    section III-A); the diameters are those of the annular sections that its
    areas and second moments imply. The deployed rod is split into
    ``n_sheath`` equal elements over the sheath's insertion and ``n_endo`` equal
    elements over the endoscope's extension beyond the sheath tip.

    Attributes:
      sheath_E, endo_E: Young's modulus, Pa (510 MPa, 307 MPa).
      sheath_A, endo_A: cross-section area, m^2 (9.30e-6, 2.83e-6).
      sheath_I, endo_I: second moment of area, m^4 (19.233e-12, 1.817e-12).
      sheath_length, endo_length: total tube length, m (0.7 each); bounds the
        insertion and extension.
      sheath_diameter, endo_diameter: outer diameter for contact, m
        (4.74e-3, 2.63e-3).
      sheath_bend_length, endo_bend_length: cable-driven distal section, m
        (0.03, 0.02).
      sheath_bend_max, endo_bend_max: limit on the total bend angle
        |(bend_xOz, bend_yOz)| of the section, rad (pi/2, 2.6).
      insertion_min, insertion_max: sheath length deployed past the entry, m
        (0.01, 0.35).
      extension_min, extension_max: endoscope length past the sheath tip, m
        (0.002, 0.12); the minimum is positive so endoscope elements keep a
        length.
      insertion_init, extension_init: state made by ``init_state``, m
        (0.02, 0.005).
      step_translation: insertion/extension change of one action, m (3e-3).
      step_bend: bend change of one action, rad (0.2).
      n_sheath, n_endo: element counts (20, 12).
      contact_stiffness: penalty stiffness per contact sample, N/m (2e4); a
        1 N contact sinks 0.05 mm into the wall.
      force_limit: largest contact force an actuation change may build up
        at one sample, N (2.0): the feeder and the tendons stall beyond it
        (``solver.stall_search``); the paper measures below about 1.2 N.
      max_iters: cap on Newton iterations per solve, all stall trials
        together (32).
      trial_iters: Newton iterations after which a stall trial whose
        iterate still loads the wall far (4x) beyond ``force_limit`` gives
        way to a smaller part of the actuation change (6).
      tol: absolute residual tolerance, the largest joint-torque imbalance,
        N m (1e-5).
      rtol: relative tolerance (1e-4), times the load moment scale
        L * sum |F_m| (float32 rounds the residual at about 1e-6 of it).
      max_rotation: largest change of one joint angle in one Newton step, rad
        (0.3).
    """

    sheath_E: float = 510e6
    sheath_A: float = 9.30e-6
    sheath_I: float = 19.233e-12
    endo_E: float = 307e6
    endo_A: float = 2.83e-6
    endo_I: float = 1.817e-12
    sheath_length: float = 0.7
    endo_length: float = 0.7
    sheath_diameter: float = 4.74e-3
    endo_diameter: float = 2.63e-3
    sheath_bend_length: float = 0.03
    endo_bend_length: float = 0.02
    sheath_bend_max: float = math.pi / 2
    endo_bend_max: float = 2.6
    insertion_min: float = 0.01
    insertion_max: float = 0.35
    extension_min: float = 0.002
    extension_max: float = 0.12
    insertion_init: float = 0.02
    extension_init: float = 0.005
    step_translation: float = 3e-3
    step_bend: float = 0.2
    n_sheath: int = 20
    n_endo: int = 12
    contact_stiffness: float = 2e4
    force_limit: float = 2.0
    max_iters: int = 32
    trial_iters: int = 6
    tol: float = 1e-5
    rtol: float = 1e-4
    max_rotation: float = 0.3

    def __post_init__(self):
        c = "RobotConfig"
        for name in ("sheath_E", "endo_E"):
            check_number(c, name, getattr(self, name), 0.0, 1e12, lo_open=True)
        for name in ("sheath_A", "endo_A"):
            check_number(c, name, getattr(self, name), 0.0, 1e-2, lo_open=True)
        for name in ("sheath_I", "endo_I"):
            check_number(c, name, getattr(self, name), 0.0, 1e-6, lo_open=True)
        for name in ("sheath_length", "endo_length"):
            check_number(c, name, getattr(self, name), 0.0, 5.0, lo_open=True)
        for name in ("sheath_diameter", "endo_diameter"):
            check_number(c, name, getattr(self, name), 0.0, 0.05, lo_open=True)
        if self.endo_diameter >= self.sheath_diameter:
            raise ValueError(
                f"RobotConfig.endo_diameter={self.endo_diameter} must be below "
                f"sheath_diameter={self.sheath_diameter} (the endoscope runs inside)"
            )
        check_number(c, "sheath_bend_length", self.sheath_bend_length, 0.0, self.sheath_length,
                     lo_open=True)
        check_number(c, "endo_bend_length", self.endo_bend_length, 0.0, self.endo_length,
                     lo_open=True)
        check_number(c, "sheath_bend_max", self.sheath_bend_max, 0.0, 2 * math.pi)
        check_number(c, "endo_bend_max", self.endo_bend_max, 0.0, 2 * math.pi)
        check_number(c, "insertion_min", self.insertion_min, 0.0, self.sheath_length, lo_open=True)
        check_number(c, "insertion_max", self.insertion_max, self.insertion_min,
                     self.sheath_length, lo_open=True)
        check_number(c, "extension_min", self.extension_min, 0.0, self.endo_length, lo_open=True)
        check_number(c, "extension_max", self.extension_max, self.extension_min, self.endo_length,
                     lo_open=True)
        check_number(c, "insertion_init", self.insertion_init, self.insertion_min,
                     self.insertion_max)
        check_number(c, "extension_init", self.extension_init, self.extension_min,
                     self.extension_max)
        check_number(c, "step_translation", self.step_translation, 0.0, 0.05, lo_open=True)
        check_number(c, "step_bend", self.step_bend, 0.0, math.pi, lo_open=True)
        for name in ("n_sheath", "n_endo"):
            check_number(c, name, getattr(self, name), 1, 512, integer=True)
        check_number(c, "contact_stiffness", self.contact_stiffness, 0.0, 1e8)
        check_number(c, "max_iters", self.max_iters, 1, 1000, integer=True)
        check_number(c, "force_limit", self.force_limit, 0.0, 1e4, lo_open=True)
        check_number(c, "trial_iters", self.trial_iters, 1, self.max_iters, integer=True)
        check_number(c, "tol", self.tol, 0.0, 1.0, lo_open=True)
        check_number(c, "rtol", self.rtol, 0.0, 1.0)
        check_number(c, "max_rotation", self.max_rotation, 0.0, math.pi, lo_open=True)


@struct.dataclass
class RobotModel:
    """Fixed robot data (MJX ``Model`` analogue). Arrays are differentiable.

    Attributes:
      EI_sheath, EI_endo: () bending stiffness, N m^2.
      EA_sheath, EA_endo: () axial stiffness, N (reported; the rod is
        inextensible, EA / EI makes stretch negligible at these lengths).
      r_sheath, r_endo: () outer radius, m.
      bend_length: (2,) bending-section length of sheath, endoscope, m.
      bend_max: (2,) total bend limit of sheath, endoscope, rad.
      act_init: (6,) actuation of ``init_state``, same layout.
      act_lo, act_hi: (6,) actuation limits, layout of ``Actuation.vector``
        (m, rad, rad, m, rad, rad); the bend rows bound each component.
      step_translation, step_bend: () action increments, m and rad.
      contact_stiffness: () N/m; force_limit: () N (stall threshold).
      tol: () absolute residual tolerance, N m; rtol: () relative.
      max_rotation: () rad.
      trial_iters: () float, a count (``RobotConfig.trial_iters``): an array
        rather than a static int, so that models differing only in it share
        their compiled programs.
      n_sheath, n_endo, max_iters: static ints.
    """

    EI_sheath: jax.Array
    EI_endo: jax.Array
    EA_sheath: jax.Array
    EA_endo: jax.Array
    r_sheath: jax.Array
    r_endo: jax.Array
    bend_length: jax.Array
    bend_max: jax.Array
    act_init: jax.Array
    act_lo: jax.Array
    act_hi: jax.Array
    step_translation: jax.Array
    step_bend: jax.Array
    contact_stiffness: jax.Array
    force_limit: jax.Array
    tol: jax.Array
    rtol: jax.Array
    max_rotation: jax.Array
    trial_iters: jax.Array
    # No defaults: ``make_model`` sets them from the ``RobotConfig``, the one
    # place that owns them.
    n_sheath: int = struct.field(pytree_node=False)
    n_endo: int = struct.field(pytree_node=False)
    max_iters: int = struct.field(pytree_node=False)

    @property
    def n_elements(self) -> int:
        """Number of rod elements N (joints at nodes 0..N-1, tip at node N)."""
        return self.n_sheath + self.n_endo

    @property
    def n_contacts(self) -> int:
        """Number of contact samples M = 2N (every node past the base and every midpoint)."""
        return 2 * self.n_elements


def make_model(config: RobotConfig, dtype=jnp.float32) -> RobotModel:
    """Build the model pytree from a validated config (arrays of ``dtype``)."""

    def a(x):
        return jnp.asarray(x, dtype)

    c = config
    return RobotModel(
        EI_sheath=a(c.sheath_E * c.sheath_I),
        EI_endo=a(c.endo_E * c.endo_I),
        EA_sheath=a(c.sheath_E * c.sheath_A),
        EA_endo=a(c.endo_E * c.endo_A),
        r_sheath=a(c.sheath_diameter / 2),
        r_endo=a(c.endo_diameter / 2),
        bend_length=a([c.sheath_bend_length, c.endo_bend_length]),
        bend_max=a([c.sheath_bend_max, c.endo_bend_max]),
        act_init=a([c.insertion_init, 0.0, 0.0, c.extension_init, 0.0, 0.0]),
        act_lo=a([c.insertion_min, -c.sheath_bend_max, -c.sheath_bend_max,
                  c.extension_min, -c.endo_bend_max, -c.endo_bend_max]),
        act_hi=a([c.insertion_max, c.sheath_bend_max, c.sheath_bend_max,
                  c.extension_max, c.endo_bend_max, c.endo_bend_max]),
        step_translation=a(c.step_translation),
        step_bend=a(c.step_bend),
        contact_stiffness=a(c.contact_stiffness),
        force_limit=a(c.force_limit),
        tol=a(c.tol),
        rtol=a(c.rtol),
        max_rotation=a(c.max_rotation),
        trial_iters=a(c.trial_iters),
        n_sheath=c.n_sheath,
        n_endo=c.n_endo,
        max_iters=c.max_iters,
    )


def with_youngs_moduli(model: RobotModel, E_sheath, E_endo, config: RobotConfig) -> RobotModel:
    """Replace the Young's moduli (Pa, traced or not) keeping sections; for gradients."""
    return model.replace(
        EI_sheath=E_sheath * config.sheath_I,
        EI_endo=E_endo * config.endo_I,
        EA_sheath=E_sheath * config.sheath_A,
        EA_endo=E_endo * config.endo_A,
    )
