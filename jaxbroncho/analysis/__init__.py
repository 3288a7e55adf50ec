"""Analysis: gradient-based studies through the differentiable simulator.

``sensitivity``: Jacobians of the tip pose and the contact forces with respect
to the actuation and the Young's moduli (forward mode through the implicit
quasi-static solve). ``sysid``: identification of the two Young's moduli from
observed backbone shapes under known tip loads (Adam on the log-moduli,
gradients by implicit differentiation), with a check of identifiability.
``localise``: the camera (tip) pose from one endoscope frame by minimising
the image difference through the renderer (Levenberg-Marquardt or Adam,
coarse to fine). ``planner``: continuous actuations to an env task's target
by gradient descent through the solves, open-loop or in a receding horizon.

``sensitivity`` and ``sysid`` read ``physics`` (and the airway's SDF types)
only, ``localise`` reads ``render`` only, ``planner`` the env's fixed data
and exit rules (never its step); nothing here knows RL.
Every function is for one robot or one camera (or one batch of K actuations
of one robot), pure and jittable; units are SI.
"""

from jaxbroncho.analysis.localise import (
    LocaliseConfig,
    LocaliseResult,
    localise,
    offset_pose,
    pose_error,
    rotation_from_vector,
)
from jaxbroncho.analysis.planner import (
    PlannerConfig,
    PlanResult,
    open_loop,
    receding_horizon,
)
from jaxbroncho.analysis.sensitivity import (
    Response,
    Sensitivity,
    check_moduli,
    respond,
    sensitivity,
    youngs_moduli,
)
from jaxbroncho.analysis.sysid import (
    SysIdConfig,
    SysIdResult,
    identifiability,
    identify_moduli,
)

__all__ = [
    "LocaliseConfig",
    "LocaliseResult",
    "PlanResult",
    "PlannerConfig",
    "Response",
    "Sensitivity",
    "SysIdConfig",
    "SysIdResult",
    "check_moduli",
    "identifiability",
    "identify_moduli",
    "localise",
    "offset_pose",
    "open_loop",
    "pose_error",
    "receding_horizon",
    "respond",
    "rotation_from_vector",
    "sensitivity",
    "youngs_moduli",
]
