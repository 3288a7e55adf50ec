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

    def restart_spread(self, state: State, rng: jax.Array, count: int,
                       sources: State | None = None) -> State:
        """Replace ``count`` stored first states, in slots drawn at random, with
        restarted copies of running episodes spread over the depths reached (a
        training curriculum in the spirit of Go-Explore: the far parts of the
        path are practised without walking to them every time).

        Each copy's source is drawn in two steps: a path branch uniformly among
        those the running episodes are in (``env.path_branch``), then an episode
        in it uniformly; so every branch reached gets the same share, however
        few episodes got there. The copy is ``env.restart`` of the source (same
        robot and frames, fresh episode counters, ``restarted`` set); it starts
        where that slot's episode next finishes. No running episode is cut, and
        the batch's running states are untouched. Call it after ``refresh``.

        state: the batched state; rng: one PRNG key; count: static int in [0, B];
        sources: a batched env ``State`` (N, ...) to draw from instead of the
        running episodes (``agents.data.explorer_starts``' states, say), with
        the env's own info entries.
        """
        batch = state.done.shape[0]
        if not 0 <= count <= batch:
            raise ValueError(f"restart_spread: count = {count} must be in [0, {batch}]")
        if count == 0:
            return state
        k_bin, k_src, k_slot = jax.random.split(rng, 3)
        env_keys = [k for k in state.info if k not in CACHED_INFO_KEYS]
        base = state.replace(info={k: state.info[k] for k in env_keys})
        if sources is not None:
            if sorted(sources.info) != sorted(env_keys):
                raise ValueError(f"restart_spread: the sources' info keys {sorted(sources.info)} "
                                 f"are not the env's {sorted(env_keys)}")
            base = jax.tree.map(jnp.asarray, sources)  # host arrays cannot take traced indices
        branch = jax.vmap(self.env.path_branch)(base)  # (N,) int
        bins = jnp.arange(self.env.max_path_branches)
        present = jnp.any(branch[:, None] == bins[None], axis=0)
        chosen = jax.random.categorical(k_bin, jnp.where(present, 0.0, -jnp.inf), shape=(count,))
        src = jax.random.categorical(
            k_src, jnp.where(branch[None] == chosen[:, None], 0.0, -jnp.inf))  # (count,)
        dst = jax.random.permutation(k_slot, batch)[:count]
        copies = jax.vmap(self.env.restart)(jax.tree.map(lambda x: x[src], base))
        info = dict(state.info)
        info[FIRST_PIPELINE_STATE] = jax.tree.map(
            lambda old, new: old.at[dst].set(new), info[FIRST_PIPELINE_STATE],
            copies.pipeline_state)
        info[FIRST_OBS] = jax.tree.map(lambda old, new: old.at[dst].set(new), info[FIRST_OBS],
                                       copies.obs)
        return state.replace(info=info)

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
