"""jaxbroncho: a JAX-accelerated, differentiable simulator of robotic bronchoscopy.

Importing the package turns on JAX's hoisting of closed-over constants
(``jax_use_simplified_jaxpr_constants``, the behaviour JAX is moving to; see
https://docs.jax.dev/en/latest/internals/constants.html). The environment's
jitted functions close over its fixed data (the default anatomy's SDF grid,
contact and render fields: about 645 MB); without hoisting, XLA embeds them
in every compiled program as literals, and the persistent compilation cache
stores them in every entry (tests/env/test_env.py from an empty cache: 611 MB
of cache and 5:11 without hoisting, 4.7 MB and 4:11 with it; docs/env.md,
Limits). Set the environment variable ``JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS``
(True or False) to choose yourself.
"""

import os as _os

import jax as _jax

if "JAX_USE_SIMPLIFIED_JAXPR_CONSTANTS" not in _os.environ:
    try:
        _jax.config.update("jax_use_simplified_jaxpr_constants", True)
    except AttributeError:  # a JAX that no longer has the flag (it became the default)
        pass
