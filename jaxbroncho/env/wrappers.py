"""Batching and auto-reset for training, in the style of Brax's wrappers.

Brax's ``AutoResetWrapper`` restores the *first* state of an episode, so a
random-target or domain-randomised env would replay one draw forever. This
wrapper resets finished environments with a fresh key instead (a new target,
new stiffness), keeping the finishing step's reward, done and truncation so
that GAE can bootstrap truncated episodes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper


class ResampleAutoReset(Wrapper):
    """Batched env (vmap inside) whose finished episodes restart with new draws.

    ``state.obs`` after a step is the *next* episode's first observation where
    an episode finished; the finished episode's last observation and metrics
    are in ``state.info['final_obs']`` and ``state.info['final_metrics']``.
    """

    def __init__(self, env: Env):
        super().__init__(env)

    def reset(self, rng: jax.Array) -> State:
        """rng: (B, 2) keys, one per environment."""
        keys = jax.vmap(jax.random.split)(rng)
        state = jax.vmap(self.env.reset)(keys[:, 0])
        state.info["reset_rng"] = keys[:, 1]
        state.info["final_obs"] = state.obs
        state.info["final_metrics"] = state.metrics
        return state

    def step(self, state: State, action: jax.Array) -> State:
        """action: (B,) int."""
        rng = state.info["reset_rng"]
        keys = jax.vmap(jax.random.split)(rng)
        info = {
            k: v
            for k, v in state.info.items()
            if k not in ("reset_rng", "final_obs", "final_metrics")
        }
        nxt = jax.vmap(self.env.step)(state.replace(info=info), action)
        fresh = jax.vmap(self.env.reset)(keys[:, 0])
        done = nxt.done > 0

        def pick(a, b):
            return jnp.where(jnp.reshape(done, done.shape + (1,) * (a.ndim - 1)), a, b)

        out = nxt.replace(
            pipeline_state=jax.tree.map(pick, fresh.pipeline_state, nxt.pipeline_state),
            obs=jax.tree.map(pick, fresh.obs, nxt.obs),
        )
        out.info["reset_rng"] = keys[:, 1]
        out.info["final_obs"] = nxt.obs
        out.info["final_metrics"] = nxt.metrics
        return out
