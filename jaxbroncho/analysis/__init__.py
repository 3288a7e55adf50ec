"""Analysis: gradient-based studies through the differentiable simulator.

``sensitivity``: Jacobians of the tip pose and the contact forces with respect
to the actuation and the Young's moduli (forward mode through the implicit
quasi-static solve). ``sysid``: identification of the two Young's moduli from
observed backbone shapes under known tip loads (Adam on the log-moduli,
gradients by implicit differentiation), with a check of identifiability.

Reads ``physics`` (and the airway's SDF types) only; knows nothing of
rendering, the env or RL. Every function is for one robot (or one batch of
K actuations of one robot), pure and jittable; units are SI.
"""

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
    "Response",
    "Sensitivity",
    "SysIdConfig",
    "SysIdResult",
    "check_moduli",
    "identifiability",
    "identify_moduli",
    "respond",
    "sensitivity",
    "youngs_moduli",
]
