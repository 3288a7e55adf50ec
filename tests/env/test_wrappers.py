"""The cached auto-reset in a jitted lax.scan rollout that finishes episodes,
and the reset jitter seen on that rollout's batch of resets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbroncho.env import NUM_ACTIONS
from jaxbroncho.env.wrappers import FIRST_OBS, FIRST_PIPELINE_STATE, CachedAutoReset

BATCH, STEPS = 8, 8


def _equal(a, b):
    """(B,) bool: per environment, every leaf of the pytrees ``a`` and ``b`` equal."""
    same = jax.tree.map(lambda x, y: jnp.all((x == y).reshape(x.shape[0], -1), axis=1), a, b)
    return jnp.all(jnp.stack(jax.tree.leaves(same)), axis=0)


# Compiling the rollout (two batched resets and a batched step) takes minutes on
# a 2-core machine; the timeout is for a hang like docs/lapack_deadlock.md's.
# method="thread": a hung XLA call blocks the main thread in C++, where a
# SIGALRM handler never runs; the timer thread dumps the stacks and exits.
TIMEOUT = pytest.mark.timeout(1800, method="thread")


@pytest.fixture(scope="module")
def rollout(short_env):
    """Reset, STEPS scanned steps of random actions, then a refresh, in one jit.

    Returns (reset state, state after the scan, that state refreshed, per-step
    outputs stacked on axis 0)."""
    wrapped = CachedAutoReset(short_env)

    def body(state, key):
        action = jax.random.randint(key, (BATCH,), 0, NUM_ACTIONS)
        nxt = wrapped.step(state, action)
        done = nxt.done > 0
        swapped_in = (_equal(nxt.pipeline_state, state.info[FIRST_PIPELINE_STATE])
                      & _equal(nxt.obs, state.info[FIRST_OBS]))
        kept = _equal(nxt.obs, nxt.info["final_obs"])
        return nxt, dict(done=done, swapped_in=swapped_in, kept=kept, reward=nxt.reward,
                         truncation=nxt.info["truncation"],
                         actions=nxt.info["final_metrics"]["episode/actions"],
                         first_tip=state.info[FIRST_PIPELINE_STATE].robot.nodes[:, -1])

    @jax.jit
    def run(key):
        k_reset, k_steps, k_refresh = jax.random.split(key, 3)
        state = wrapped.reset(jax.random.split(k_reset, BATCH))
        start = state
        state, out = jax.lax.scan(body, state, jax.random.split(k_steps, STEPS))
        return start, state, wrapped.refresh(state, k_refresh), out

    return jax.block_until_ready(run(jax.random.PRNGKey(0)))


@TIMEOUT
def test_reset_jitters_the_start(short_env, rollout):
    """Resets with different keys start at different insertions, bends and
    stiffness factors, within the jitters' bounds (the zero-jitter case is in
    test_env.py; the factors' effect on the step in
    test_stiffness_factors_reach_the_step_by_hand)."""
    start = rollout[0]
    robot = jax.tree.map(np.asarray, start.pipeline_state.robot)
    cfg = short_env.config
    assert cfg.insertion_jitter > 0 and cfg.bend_jitter > 0  # the defaults
    delta = np.asarray(jax.vmap(lambda a: a.vector)(start.pipeline_state.robot.actuation))
    delta = delta - np.asarray(short_env.model.act_init)
    assert np.all(np.abs(delta[:, 0]) <= cfg.insertion_jitter + 1e-7)
    assert np.all(np.abs(delta[:, [1, 2, 4, 5]]) <= cfg.bend_jitter + 1e-7)
    np.testing.assert_array_equal(delta[:, 3], 0.0)  # the extension is not jittered
    assert len(np.unique(delta[:, 0])) == BATCH and len(np.unique(delta[:, 1])) == BATCH
    # stiffness_jitter j: each tube's factor uniform in [1 - j, 1 + j], drawn apart.
    f = np.asarray(start.pipeline_state.stiffness)
    j = cfg.stiffness_jitter
    assert j == 0.2 and f.shape == (BATCH, 2)
    assert np.all(np.abs(f - 1.0) <= j + 1e-6) and len(np.unique(f)) == 2 * BATCH
    tips = robot.nodes[:, -1]
    gaps = np.linalg.norm(tips[:, None] - tips[None], axis=-1)[np.triu_indices(BATCH, 1)]
    assert gaps.min() > 1e-5
    assert np.all(robot.converged) and np.all(np.isfinite(robot.nodes))


@TIMEOUT
def test_cached_auto_reset_rollout_under_scan(rollout):
    start, end, refreshed, out = rollout
    out = jax.tree.map(np.asarray, out)
    done = out["done"]
    for name in ("reward", "first_tip"):
        assert np.all(np.isfinite(out[name])), name
    for leaf in jax.tree.leaves(end.obs) + jax.tree.leaves(end.pipeline_state.robot.nodes):
        assert np.all(np.isfinite(np.asarray(leaf)))
    # 3-action episodes: every environment finished, truncated at its third
    # action unless it exited earlier, and again three or fewer actions later.
    assert np.all(done.sum(0) >= 2)
    assert np.all(out["actions"][done] <= 3) and np.all(out["actions"][done] >= 1)
    timed_out = done & (out["actions"] == 3)
    assert np.all(out["truncation"][timed_out] == 1)
    # Where an episode finished, the env is now exactly its stored first state;
    # elsewhere it is the step's own result.
    assert np.all(out["swapped_in"][done])
    assert np.all(out["kept"][~done]) and not np.any(out["kept"][done])
    # No refresh inside the rollout: the stored first states stay the same draw.
    np.testing.assert_array_equal(out["first_tip"], np.broadcast_to(out["first_tip"][0],
                                                                    out["first_tip"].shape))
    # Reset's episodes and stored first states are separate draws (with reset
    # jitter, different starts), and refresh draws new ones without touching
    # the episodes under way.
    tip = np.asarray(start.pipeline_state.robot.nodes[:, -1])
    first = np.asarray(start.info[FIRST_PIPELINE_STATE].robot.nodes[:, -1])
    assert np.all(np.linalg.norm(tip - first, axis=-1) > 1e-5)
    new_first = np.asarray(refreshed.info[FIRST_PIPELINE_STATE].robot.nodes[:, -1])
    assert np.all(np.linalg.norm(new_first - first, axis=-1) > 1e-5)
    np.testing.assert_array_equal(np.asarray(refreshed.pipeline_state.robot.nodes),
                                  np.asarray(end.pipeline_state.robot.nodes))
    # The state keeps its structure and types through step and refresh (a scan
    # carry and one compilation).
    def avals(s):
        return [(jax.tree_util.keystr(p), x.shape, x.dtype)
                for p, x in jax.tree_util.tree_flatten_with_path(s)[0]]

    assert avals(start) == avals(end) == avals(refreshed)


@TIMEOUT
def test_restart_spread_draws_sources_evenly_over_the_branches(short_env, rollout):
    """``restart_spread`` replaces ``count`` stored first states with restarted copies
    (same robot and frames, fresh counters, ``restarted`` set) of running episodes,
    drawn a path branch first: one episode alone in branch 1 is the source of about
    half the copies, not 1/B. The running states are untouched."""
    wrapped = CachedAutoReset(short_env)
    state = rollout[2]
    ps = state.pipeline_state
    k = np.zeros(BATCH, np.int32)
    k[3] = 1  # env 3 alone in branch 1, the rest in the trachea
    state = state.replace(pipeline_state=ps.replace(k=jnp.asarray(k, ps.k.dtype)))
    count = BATCH
    out = jax.jit(wrapped.restart_spread, static_argnums=2)(state, jax.random.PRNGKey(5), count)
    assert bool(np.all(np.asarray(_equal(out.pipeline_state, state.pipeline_state))))
    assert bool(np.all(np.asarray(_equal(out.obs, state.obs))))
    first = out.info[FIRST_PIPELINE_STATE]
    nodes = np.asarray(state.pipeline_state.robot.nodes)
    sources = []
    for i in range(BATCH):  # count = BATCH: every slot holds a copy
        j = [s for s in range(BATCH) if np.array_equal(np.asarray(first.robot.nodes[i]), nodes[s])]
        assert len(j) >= 1
        sources.append(j[0])
        np.testing.assert_array_equal(np.asarray(out.info[FIRST_OBS]["pixels/frames"][i]),
                                      np.asarray(state.obs["pixels/frames"][j[0]]))
        assert int(first.steps[i]) == 0 and float(first.force_max[i]) == 0.0
        assert bool(first.restarted[i]) and int(first.k[i]) == int(k[j[0]])
    # Branch 1 is drawn with probability 1/2 per copy: 8 draws with this key give 5;
    # a draw uniform over the episodes would give about 1.
    assert sources.count(3) >= 3, sources
    assert not np.asarray(state.pipeline_state.restarted).any()
    with pytest.raises(ValueError, match="count"):
        wrapped.restart_spread(state, jax.random.PRNGKey(0), BATCH + 1)
