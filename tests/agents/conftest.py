import dataclasses

import pytest

from jaxbroncho.agents import preset


@pytest.fixture(scope="session")
def tiny_cfg():
    """The tiny preset on a generation-2 target, 4 PPO updates."""
    cfg = preset("tiny", task="LUL:2")
    return cfg.replace(ppo=dataclasses.replace(cfg.ppo, total_env_steps=128))


@pytest.fixture(scope="session")
def tiny_run(tiny_cfg, tmp_path_factory, small_airway):
    """One tiny ``Run`` for the session on tests/conftest.py's small airway: its env and
    compiled update are shared."""
    from jaxbroncho.agents.pipeline import Run

    return Run(tiny_cfg, tmp_path_factory.mktemp("run"), progress=False, airway=small_airway)


@pytest.fixture(scope="session")
def pretrained(tiny_run):
    """(params, normaliser, losses) after stages I and II of the tiny run."""
    return tiny_run.pretrain()
