"""jaxbroncho: a JAX-accelerated, differentiable simulator of robotic bronchoscopy.

Importing the package before JAX turns on JAX's hoisting of closed-over
constants (``JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS=True``, the behaviour JAX is
moving to; see https://docs.jax.dev/en/latest/internals/constants.html). The
environment's jitted functions close over its fixed data (the default
anatomy's contact and render fields: about 510 MB); without hoisting, XLA
embeds them in every compiled program as literals, twice each, and compiling
one program then takes several GB: the evaluation's reset and step of 80
envs peaked at 7.0 GB resident with the fields embedded and at 2.9 GB with
them hoisted to arguments, and compiled in 52 s + 66 s against 45 s + 40 s
(docs/agents.md). JAX reads the switch for lowering when it is first
imported, so it is set here as an environment variable, and only when JAX is
not imported yet and the variable is not set: ``import jaxbroncho`` before
``import jax`` (the package's commands, the tests and the notebooks do), or
set ``JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS`` yourself.
"""

import os as _os
import sys as _sys

if "JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS" not in _os.environ and "jax" not in _sys.modules:
    _os.environ["JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS"] = "True"
