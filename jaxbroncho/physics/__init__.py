"""Physics: the dual-segment robot (sheath + endoscope) as a quasi-static
Kirchhoff rod with penalty contact against the airway SDF.

Pipeline of one step (``step``): ``apply_action`` -> ``solve``. Everything is
pure, for one robot, differentiable (implicitly through the equilibrium).
"""

from jaxbroncho.physics.actuation import (
    Actuation,
    action_moves,
    action_targets,
    check_action,
    check_actions,
    step_units,
)
from jaxbroncho.physics.config import (
    ACTION_NAMES,
    NUM_ACTIONS,
    RobotConfig,
    RobotModel,
    make_model,
    with_youngs_moduli,
)
from jaxbroncho.physics.robot import (
    apply_action,
    apply_actuation,
    backbone,
    contact_force_max,
    contact_force_mean,
    init_state,
    step,
    tip_pose,
)
from jaxbroncho.physics.solver import solve
from jaxbroncho.physics.state import RobotState
from jaxbroncho.physics.wall import ContactField, contact_field, free_space_grid

__all__ = [
    "ACTION_NAMES",
    "NUM_ACTIONS",
    "Actuation",
    "action_moves",
    "action_targets",
    "ContactField",
    "RobotConfig",
    "RobotModel",
    "RobotState",
    "apply_action",
    "apply_actuation",
    "backbone",
    "check_action",
    "check_actions",
    "contact_force_max",
    "contact_field",
    "contact_force_mean",
    "free_space_grid",
    "init_state",
    "make_model",
    "solve",
    "step_units",
    "step",
    "tip_pose",
    "with_youngs_moduli",
]
