import dataclasses

import pytest

from jaxbroncho.agents import preset


@pytest.fixture(scope="session")
def small_case(small_airway, tmp_path_factory):
    """tests/conftest.py's small airway written as a case file (``--case PATH``), so that
    the session's training runs go through an imported case's loading path."""
    from jaxbroncho.airways.airway import save_case

    path = str(tmp_path_factory.mktemp("case") / "test-small.npz")
    save_case(small_airway, path)
    return path


@pytest.fixture(scope="session")
def tiny_cfg(small_case):
    """The tiny preset on a generation-2 target of the small case file, 4 PPO updates,
    the encoder frozen in stage III as the default (small) preset's is. (The
    fine-tuned update is tested on the corridor, test_ppo_learns.py: its unrolled
    SGD steps with the CNN's gradient compile for minutes in the real env.)"""
    cfg = preset("tiny", task="LUL:2", case=small_case)
    return cfg.replace(ppo=dataclasses.replace(cfg.ppo, total_env_steps=128,
                                               freeze_encoder=True))


@pytest.fixture(scope="session")
def tiny_run(tiny_cfg, tmp_path_factory):
    """One tiny ``Run`` for the session on the small case file: its env and compiled
    update are shared."""
    from jaxbroncho.agents.pipeline import Run

    run = Run(tiny_cfg, tmp_path_factory.mktemp("run"), progress=False)
    assert run.env.airway.config.source == tiny_cfg.case  # loaded from the case file
    return run


@pytest.fixture(scope="session")
def pretrained(tiny_run):
    """(params, normaliser, losses) after stages I and II of the tiny run."""
    return tiny_run.pretrain()
