import pytest

from jaxbroncho.agents import preset
from jaxbroncho.airways import build_airway, get_case

# The same small airway as tests/env (cached on disk once per machine).
SMALL = dict(max_generation=4, grid_band=2e-3, cloud_points=3000)


@pytest.fixture(scope="session")
def tiny_cfg():
    """The tiny preset on a generation-2 target, 4 PPO updates."""
    cfg = preset("tiny", task="LUL:2")
    return cfg.replace(ppo=cfg.ppo.__class__(**{**cfg.ppo.__dict__, "total_env_steps": 128}))


@pytest.fixture(scope="session")
def tiny_run(tiny_cfg, tmp_path_factory):
    """One tiny ``Run`` for the session: its env and compiled update are shared."""
    from jaxbroncho.agents.pipeline import Run

    airway = build_airway(get_case("default").replace(name="test-small", **SMALL))
    return Run(tiny_cfg, tmp_path_factory.mktemp("run"), progress=False, airway=airway)


@pytest.fixture(scope="session")
def pretrained(tiny_run):
    """(params, normaliser, losses) after stages I and II of the tiny run."""
    return tiny_run.pretrain()
