"""The BronchoCopilot agent: staged multimodal encoder, PPO, evaluation.

airways -> physics -> render -> env -> agents: this layer trains and runs
policies in the env and is the only one that knows of networks.

* ``config``: typed presets (small, rl, bc, paper, tiny) of every stage.
* ``networks``: CNN + LSTM visual model, proprio autoencoder, fusion, actor-critic.
* ``data``: the stage I dataset collected by noisy scripted explorers.
* ``pretrain``: stages I and II (reconstruction losses).
* ``ppo``: stage III (rollout, GAE, clipped PPO) as one pure update function.
* ``evaluation``: the paper's metrics over N randomised trials.
* ``pipeline``: the stages end to end under a run folder; ``checkpoint``: orbax.
"""

from jaxbroncho.agents.config import (
    EncoderConfig,
    PPOConfig,
    PretrainConfig,
    TrainConfig,
    preset,
)
from jaxbroncho.agents.networks import Agent

__all__ = ["Agent", "EncoderConfig", "PPOConfig", "PretrainConfig", "TrainConfig", "preset"]
