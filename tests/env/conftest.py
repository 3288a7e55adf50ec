import jax
import pytest

from jaxbroncho import physics
from jaxbroncho.env import BronchoEnv, EnvConfig
from jaxbroncho.render import CameraConfig

# A coarse robot and a tiny camera keep compilation short; the physics and the
# renderer are tested at full size in their own suites.
ROBOT = physics.RobotConfig(n_sheath=10, n_endo=4)
CAMERA = CameraConfig(width=16, height=16, cone_tile=4)


@pytest.fixture(scope="session")
def small_airway_env(small_airway):
    return small_airway


@pytest.fixture(scope="session")
def env(small_airway_env):
    """A fixed start (no reset jitter): the explorer and step tests rely on the
    robot starting straight at its initial insertion."""
    cfg = EnvConfig(task="LUL:4", image_size=16, n_backbone=8, max_actions=50,
                    insertion_jitter=0.0, bend_jitter=0.0)
    return BronchoEnv(cfg, airway=small_airway_env, robot=ROBOT, camera=CAMERA)


@pytest.fixture(scope="session")
def short_env(small_airway_env):
    """The default reset jitter, a 20% stiffness jitter and 3-action episodes, so
    that episodes end (truncated) within a few steps."""
    cfg = EnvConfig(task="LUL:4", image_size=16, n_backbone=8, max_actions=3,
                    stiffness_jitter=0.2)
    return BronchoEnv(cfg, airway=small_airway_env, robot=ROBOT, camera=CAMERA)


@pytest.fixture(scope="session")
def jitted(env):
    """``env``'s reset and step, jitted once for the whole session.

    Compiling either takes 20-30 s on 2 cores, and calling them unjitted
    compiles their loops piece by piece (50 s for the first reset), so tests
    share these instead.
    """
    return jax.jit(env.reset), jax.jit(env.step)


@pytest.fixture(scope="session")
def first_state(jitted):
    """``env.reset(PRNGKey(0))``: the robot at its initial insertion in the trachea."""
    return jitted[0](jax.random.PRNGKey(0))
