"""Evaluation of a trained agent: the paper's metrics over N randomised trials.

Each trial is one episode from its own reset key (the env's reset jitter and
stiffness jitter make them differ), run to success, an exit or
``max_actions``; the greedy policy takes the most probable action, the
sampled one draws from the policy. Metrics as ``env.rollout.summarise``: SR,
NA and TL over the successful trials, F max and F mean over all.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxbroncho.agents.data import Normaliser
from jaxbroncho.agents.networks import Agent
from jaxbroncho.agents.ppo import policy_apply
from jaxbroncho.env.rollout import reset_keys, run_episodes, step_unfinished, summarise
from jaxbroncho.physics.config import ACTION_NAMES


def make_step(env, agent: Agent):
    """jit: (params, norm, state (n, ...), keys (n, 2), greedy () bool) -> (state, action (n,)).

    Finished episodes stay as they ended. ``greedy`` is data, not a Python
    switch, so that the greedy and the sampled evaluations share one compiled
    step (each compile of the batched step is minutes on a CPU).
    """

    def step(params, norm, state, keys, greedy):
        logits, _ = policy_apply(agent, params, norm, state.obs)
        sampled = jax.vmap(jax.random.categorical)(keys, logits)
        action = jnp.where(greedy, jnp.argmax(logits, axis=-1), sampled).astype(jnp.int32)
        return step_unfinished(env, state, action), action

    return jax.jit(step)


class Evaluator:
    """The compiled reset and step of one env and agent, for any number of
    evaluations (greedy and sampled, several checkpoints)."""

    def __init__(self, env, agent: Agent):
        self.env = env
        self._step = make_step(env, agent)
        self._reset = jax.jit(jax.vmap(env.reset))

    def __call__(self, params, norm: Normaliser, trials: int, greedy: bool = True,
                 seed: int = 0, record: bool = False, progress: bool = True):
        """Run ``trials`` episodes; returns (summary dict, per-trial metrics, trace of trial 0).

        The summary has ``success_rate``, ``mean_actions`` (NA), ``tl``,
        ``f_max``, ``f_mean`` (N), ``generation_reached``, ``exits``, ``trials``
        and ``action_share`` (the fraction of steps on which it took each action).
        """
        if trials < 1:
            raise ValueError(f"trials = {trials}: evaluate at least one episode")
        flag = jnp.asarray(bool(greedy))

        def step(state, keys):
            return self._step(params, norm, state, keys, flag)

        state = self._reset(reset_keys(seed, trials))
        key = jax.random.fold_in(jax.random.PRNGKey(seed), 7)
        log = np.full((trials, self.env.config.max_actions), -1, np.int32)
        state, trace = run_episodes(self.env, step, state, key, log, record=record,
                                    progress=progress,
                                    desc="eval greedy" if greedy else "eval sampled")
        metrics = {k: np.array(v) for k, v in state.metrics.items()}
        return dict(summarise(metrics), action_share=action_share(log)), metrics, trace


def action_share(log: np.ndarray) -> dict:
    """{action name: fraction of all the actions taken} from an action log (trials,
    max_actions) int, -1 where no action was taken (rounded to 4 digits)."""
    taken = log[log >= 0]
    counts = np.bincount(taken, minlength=len(ACTION_NAMES))
    total = max(int(counts.sum()), 1)
    return {name: round(int(c) / total, 4) for name, c in zip(ACTION_NAMES, counts, strict=True)}


def evaluate(env, agent: Agent, params, norm: Normaliser, trials: int, greedy: bool = True,
             seed: int = 0, record: bool = False, progress: bool = True):
    """One evaluation with a fresh ``Evaluator`` (see ``Evaluator.__call__``);
    use an ``Evaluator`` to run several without compiling again."""
    return Evaluator(env, agent)(params, norm, trials, greedy, seed, record, progress)
