"""PPO learns: the real agent (encoder + actor-critic) and update on a toy corridor env.

The corridor has the bronchoscopy env's interface (frames + proprio
observations, 12 actions, ``episode/success`` metrics, truncation), so
``make_update`` and ``CachedAutoReset`` run unchanged, but a step costs
nothing to compile: the test checks that the learning machinery learns,
in seconds. (The real env's learning is measured by ``jaxbroncho.train``,
docs/agents.md.)
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from corridor import N_BACKBONE, SIZE, Corridor

from jaxbroncho.agents import preset
from jaxbroncho.agents.data import Normaliser
from jaxbroncho.agents.networks import Agent
from jaxbroncho.agents.pipeline import init_params
from jaxbroncho.agents.ppo import TrainState, make_optimizer, make_update
from jaxbroncho.env.wrappers import CachedAutoReset


@pytest.mark.parametrize("freeze", [False, True], ids=["fine-tuned", "frozen"])
def test_ppo_learns_the_corridor(freeze):
    """Both SGD paths learn: through the encoder, and (frozen) on the rollout's stored
    states, the latter with the action mask and the deep-restart curriculum on: a
    quarter of the environments restart each update from the farthest along, and
    their episodes are counted apart from those from resets."""
    cfg = preset("tiny")
    # Fine-tuned, each of the epochs x minibatches SGD steps is compiled apart (ppo.py
    # unrolls them for the CNN's gradient): 2 x 2 there, 4 x 4 in the rolled loops.
    epochs = 4 if freeze else 2
    ppo = dataclasses.replace(cfg.ppo, num_envs=16, rollout_steps=16, epochs=epochs,
                              minibatches=epochs, lr=1e-3, encoder_lr=1e-3, hidden=64, layers=2,
                              freeze_encoder=freeze, mask_actions=freeze,
                              restart_share=0.25 if freeze else 0.0)
    agent = Agent(cfg.encoder, SIZE, 3 * N_BACKBONE, ppo.hidden, ppo.layers,
                  mask_actions=ppo.mask_actions)
    params = init_params(agent, cfg, jax.random.PRNGKey(0))
    wrapper = CachedAutoReset(Corridor())
    tx = make_optimizer(ppo, params)
    norm = Normaliser(jnp.zeros(3 * N_BACKBONE), jnp.ones(3 * N_BACKBONE))
    ts = TrainState(params=params, opt_state=tx.init(params),
                    env_state=wrapper.reset(jax.random.split(jax.random.PRNGKey(1), 16)),
                    norm=norm, key=jax.random.PRNGKey(2), update=jnp.zeros((), jnp.int32),
                    env_steps=jnp.zeros((), jnp.int32), ep_return=jnp.zeros(16))
    update = jax.jit(make_update(agent, wrapper, ppo, tx))
    rates, restarted = [], 0.0
    while len(rates) < 60 and not (len(rates) >= 5 and np.mean(rates[-5:]) > 0.9):
        ts, m = update(ts)
        rates.append(float(m["success"]) / max(float(m["episodes"]), 1.0))
        restarted += float(m["restart_episodes"])
        assert float(m["restart_success"]) <= float(m["restart_episodes"])
    assert int(ts.env_steps) == len(rates) * 16 * 16
    assert (restarted > 0) == freeze
    # A uniform policy reaches the goal in 16 steps about 1% of the time.
    assert np.mean(rates[:2]) < 0.3, rates
    assert np.mean(rates[-5:]) > 0.9, rates
    # The greedy policy walks straight to the goal.
    obs = Corridor().reset(None).obs
    logits, _ = agent.apply(ts.params, obs["pixels/frames"][None], obs["proprio"][None])
    assert int(jnp.argmax(logits[0])) == 0
    same = jax.tree.map(np.array_equal, params["params"]["encoder"],
                        ts.params["params"]["encoder"])
    assert all(jax.tree.leaves(same)) == freeze


def test_the_demonstration_term_pulls_the_policy_to_the_demonstrations():
    """``bc_weight``: every SGD step adds the cross-entropy on the demonstrations;
    weighted strongly, it makes the policy take the demonstrated action (here
    action 3, away from the goal) against the reward, and its loss falls."""
    from jaxbroncho.agents.bc import demo_arrays
    from jaxbroncho.agents.data import Demos

    cfg = preset("tiny")
    ppo = dataclasses.replace(cfg.ppo, num_envs=8, rollout_steps=8, epochs=2, minibatches=2,
                              lr=1e-3, hidden=32, layers=2, freeze_encoder=True,
                              mask_actions=True, bc_trials=1, bc_weight=10.0, bc_decay=1.0)
    agent = Agent(cfg.encoder, SIZE, 3 * N_BACKBONE, ppo.hidden, ppo.layers, mask_actions=True)
    params = init_params(agent, cfg, jax.random.PRNGKey(0))
    wrapper = CachedAutoReset(Corridor())
    tx = make_optimizer(ppo, params)
    norm = Normaliser(jnp.zeros(3 * N_BACKBONE), jnp.ones(3 * N_BACKBONE))
    obs = Corridor().reset(None).obs
    many = {k: np.repeat(np.asarray(v)[None], 32, 0) for k, v in obs.items()}
    demos = demo_arrays(agent, params, norm, Demos(obs=many, action=np.full(32, 3, np.int32),
                                                   ret=np.zeros(32, np.float32)))
    ts = TrainState(params=params, opt_state=tx.init(params),
                    env_state=wrapper.reset(jax.random.split(jax.random.PRNGKey(1), 8)),
                    norm=norm, key=jax.random.PRNGKey(2), update=jnp.zeros((), jnp.int32),
                    env_steps=jnp.zeros((), jnp.int32), ep_return=jnp.zeros(8))
    update = jax.jit(make_update(agent, wrapper, ppo, tx, demos=demos))
    ce = []
    for _ in range(15):
        ts, m = update(ts)
        ce.append(float(m["loss/demo_ce"]))
    assert float(m["loss/demo_weight"]) == 10.0
    assert ce[-1] < 0.2 * ce[0], ce
    logits, _ = agent.apply(ts.params, obs["pixels/frames"][None], obs["proprio"][None])
    assert int(jnp.argmax(logits[0])) == 3
