"""Batching and auto-reset for training, in the style of Brax's wrappers.

Brax's ``AutoResetWrapper`` restores the *first* state of an episode, so a
random-target or domain-randomised env would replay one draw forever. These
wrappers restart finished environments with fresh draws instead (a new
target, stiffness and start), keeping the finishing step's reward, done and
truncation so that GAE can bootstrap truncated episodes:

- ``CachedAutoReset`` (for training): each environment carries a fresh first
  state drawn in advance, swapped in where an episode ends, and ``refresh``
  draws them anew for the whole batch once per rollout, so a step costs
  little more than the env's own step;
- ``ResampleAutoReset``: a full reset for every environment at every step,
  selected where an episode ended (1.55 plain steps' time per step at batch
  128, docs/env.md).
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


# What CachedAutoReset keeps in ``State.info`` besides the env's own entries.
FIRST_PIPELINE_STATE, FIRST_OBS = "first_pipeline_state", "first_obs"
CACHED_INFO_KEYS = (FIRST_PIPELINE_STATE, FIRST_OBS, "final_obs", "final_metrics")


def _where_done(done: jax.Array, a, b):
    """Per environment, the pytree ``a`` where ``done`` (B,) bool, else ``b``."""

    def pick(x, y):
        return jnp.where(jnp.reshape(done, done.shape + (1,) * (x.ndim - 1)), x, y)

    return jax.tree.map(pick, a, b)


class CachedAutoReset(Wrapper):
    """Batched env (vmap inside) whose finished episodes restart from stored first states.

    Each environment carries a fresh first state, drawn with its own key, in
    ``state.info['first_pipeline_state']`` and ``state.info['first_obs']``.
    Where a step finishes an episode, that state and observation are swapped
    in with ``jnp.where``; no reset is computed in ``step``. ``refresh(state,
    rng)`` draws all of them anew in one batched reset: call it once per
    rollout (before it), so that resets cost 1/T of a step for a T-step
    rollout.

    As in ``ResampleAutoReset``, the state after a step holds the finishing
    step's ``reward``, ``done``, ``info['truncation']`` and ``metrics``;
    ``obs`` and ``pipeline_state`` are the next episode's first where an
    episode finished, and the finished episode's last observation and
    metrics are in ``info['final_obs']`` and ``info['final_metrics']``.

    The trade-off: an environment that finishes twice between two refreshes
    restarts from the same draw both times (same target, stiffness and
    start), since its stored first state is replaced only by ``refresh``. With
    episodes longer than a rollout this is rare; where episodes are short
    (an early exit), refresh more often.

    Works under ``jit`` and as a ``lax.scan`` carry: ``step`` and ``refresh``
    keep the state's structure, shapes and dtypes.
    """

    def __init__(self, env: Env):
        super().__init__(env)

    def reset(self, rng: jax.Array) -> State:
        """rng: (B, 2) keys, one per environment. Each is split into the key
        of the first episode and the key of the stored next first state; both
        are drawn in one batched reset of 2B environments."""
        batch = rng.shape[0]
        keys = jax.vmap(jax.random.split)(rng)  # (B, 2, 2)
        both = jax.vmap(self.env.reset)(jnp.concatenate([keys[:, 0], keys[:, 1]]))
        state = jax.tree.map(lambda x: x[:batch], both)
        first = jax.tree.map(lambda x: x[batch:], both)
        info = dict(state.info)
        info.update({
            FIRST_PIPELINE_STATE: first.pipeline_state,
            FIRST_OBS: first.obs,
            "final_obs": state.obs,
            "final_metrics": state.metrics,
        })
        return state.replace(info=info)

    def refresh(self, state: State, rng: jax.Array) -> State:
        """New stored first states for all B environments, in one batched reset.

        rng: one PRNG key, split into B. The episodes under way are untouched.
        """
        batch = state.done.shape[0]
        first = jax.vmap(self.env.reset)(jax.random.split(rng, batch))
        info = dict(state.info)
        info.update({FIRST_PIPELINE_STATE: first.pipeline_state, FIRST_OBS: first.obs})
        return state.replace(info=info)

    def restart_deepest(self, state: State, rng: jax.Array, count: int) -> tuple[State, jax.Array]:
        """Cut ``count`` running episodes, drawn at random, and restart them from
        the states of the ``count`` running episodes deepest along their paths
        (a training curriculum in the spirit of Go-Explore: the hard end of the
        path is practised without walking to it every time).

        The sources are the ``count`` environments of largest ``env.depth`` (m
        along the path); each is copied by ``env.restart`` (same robot and
        frames, fresh episode counters, ``restarted`` set) into a target slot;
        the sources run on as they were. A target whose source is itself is
        left alone. Call it between rollouts: a cut episode's last transition
        then bootstraps from V of its last observation, as a truncation would.

        state: the batched state; rng: one PRNG key; count: static int in [0, B].
        Returns (state, (B,) bool: the environments restarted).
        """
        batch = state.done.shape[0]
        if not 0 <= count <= batch:
            raise ValueError(f"restart_deepest: count = {count} must be in [0, {batch}]")
        if count == 0:
            return state, jnp.zeros(batch, bool)
        k_tie, k_slot = jax.random.split(rng)
        depth = jax.vmap(self.env.depth)(state)
        # A tiny random tie-break, so that equal depths do not always favour low indices.
        depth = depth + 1e-6 * jax.random.uniform(k_tie, depth.shape)
        _, src = jax.lax.top_k(depth, count)
        dst = jax.random.permutation(k_slot, batch)[:count]
        env_keys = [k for k in state.info if k not in CACHED_INFO_KEYS]
        base = state.replace(info={k: state.info[k] for k in env_keys})
        fresh = jax.vmap(self.env.restart)(jax.tree.map(lambda x: x[src], base))
        use = src != dst
        replaced = jnp.zeros(batch, bool).at[dst].set(use)

        def put(old, new):
            keep = jnp.reshape(use, use.shape + (1,) * (new.ndim - 1))
            return old.at[dst].set(jnp.where(keep, new, old[dst]))

        out = jax.tree.map(put, base, fresh)
        info = dict(state.info)
        info.update(out.info)  # the cached first states and finals are untouched
        return out.replace(info=info), replaced

    def step(self, state: State, action: jax.Array) -> State:
        """action: (B,) int."""
        info = {k: v for k, v in state.info.items() if k not in CACHED_INFO_KEYS}
        nxt = jax.vmap(self.env.step)(state.replace(info=info), action)
        done = nxt.done > 0
        first_ps, first_obs = state.info[FIRST_PIPELINE_STATE], state.info[FIRST_OBS]
        info = dict(nxt.info)
        info.update({
            FIRST_PIPELINE_STATE: first_ps,
            FIRST_OBS: first_obs,
            "final_obs": nxt.obs,
            "final_metrics": nxt.metrics,
        })
        return nxt.replace(
            pipeline_state=_where_done(done, first_ps, nxt.pipeline_state),
            obs=_where_done(done, first_obs, nxt.obs),
            info=info,
        )
