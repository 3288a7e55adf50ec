"""The bronchoscopy environment (Brax Env), its reward, tasks and explorer.

airways -> physics -> render -> env -> agents: this layer composes the first
three into an RL environment and knows nothing of the agents.
"""

# First: Brax is imported once, without its optional-backend notice on stdout.
from jaxbroncho.env import _quiet_brax  # noqa: F401
from jaxbroncho.env.bronchoscopy import NUM_ACTIONS, BronchoEnv, EnvData, EnvState
from jaxbroncho.env.config import EXIT_NAMES, RANDOM, EnvConfig
from jaxbroncho.env.tasks import TaskTable

__all__ = [
    "EXIT_NAMES",
    "NUM_ACTIONS",
    "RANDOM",
    "BronchoEnv",
    "EnvConfig",
    "EnvData",
    "EnvState",
    "TaskTable",
]
