"""The viewer's tests share one small env, one jitted session and one viser server
(compiling the reset and the step is most of their time: about 50 s on two cores)."""

import pytest

from jaxbroncho import physics
from jaxbroncho.env import BronchoEnv, EnvConfig
from jaxbroncho.render import CameraConfig

ROBOT = physics.RobotConfig(n_sheath=10, n_endo=4)
CAMERA = CameraConfig(width=16, height=16, cone_tile=4)
TASK = "LUL:4"


@pytest.fixture(scope="session")
def viewer_env(small_airway):
    cfg = EnvConfig(task=TASK, image_size=16, n_backbone=8, max_actions=40)
    return BronchoEnv(cfg, airway=small_airway, robot=ROBOT, camera=CAMERA, progress=False)


@pytest.fixture(scope="session")
def shared_session(viewer_env):
    from jaxbroncho.viewer import Session

    s = Session(viewer_env, seed=0)
    s.warm()
    return s


@pytest.fixture
def session(shared_session):
    """The shared session, back at task LUL:4 and a fresh episode of seed 0."""
    if shared_session.task != TASK:
        shared_session.set_task(TASK)
    shared_session.reset(0)
    return shared_session


@pytest.fixture(scope="session")
def server():
    import viser

    srv = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield srv
    srv.stop()


@pytest.fixture(scope="session")
def shared_app(server, shared_session, small_airway):
    from jaxbroncho.viewer.app import ViewerApp, surface_mesh

    return ViewerApp(server, shared_session, surface_mesh(small_airway, 4, progress=False))


@pytest.fixture
def app(shared_app, session):
    shared_app._draw_task()
    shared_app.refresh()
    return shared_app
