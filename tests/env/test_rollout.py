"""The rollout driver: replanning failed episodes, and replaying what it reports."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbroncho import physics
from jaxbroncho.env import BronchoEnv, EnvConfig, rollout
from jaxbroncho.env.explorer import INSERT, RETRACT


def _coin_policy(es, key):
    """Insert or retract the sheath on a coin flip: a random walk down the trachea."""
    del es
    return jnp.where(jax.random.uniform(key) < 0.5, INSERT, RETRACT).astype(jnp.int32)


@pytest.fixture(scope="module")
def walk_env(env):
    # The target counts as reached three net insertions (9 mm) down the
    # trachea, so whether a 12-action walk gets there depends on its coins.
    # A fixed start, as ``env``'s: the radius is measured from its tip.
    cfg = EnvConfig(task="LUL:4", image_size=16, n_backbone=8, max_actions=12,
                    insertion_jitter=0.0, bend_jitter=0.0)
    fixed = BronchoEnv(cfg, airway=env.airway, robot=env.robot_config, camera=env.camera,
                       progress=False)
    # The start from the batched reset that run_trials compiles below (the
    # success radius does not enter a reset: one program, from the persistent
    # cache the second time, instead of compiling ``env``'s reset as well).
    start = jax.jit(jax.vmap(fixed.reset))(rollout.reset_keys(3, 8)).pipeline_state
    tips = np.asarray(jax.vmap(lambda r: physics.tip_pose(fixed.model, r)[0])(start.robot))
    np.testing.assert_allclose(tips, np.broadcast_to(tips[0], tips.shape), atol=1e-7)
    dist = float(np.linalg.norm(tips[0] - np.asarray(fixed.tasks.target[0])))
    return BronchoEnv(cfg.replace(success_radius=dist - 8e-3), airway=env.airway,
                      robot=env.robot_config, camera=env.camera, progress=False)


def test_replanning_keeps_first_attempts_and_recovers_failed_ones(walk_env):
    plain, _ = rollout.run_trials(walk_env, _coin_policy, 8, seed=3, progress=False)
    again, _, actions = rollout.run_trials(walk_env, _coin_policy, 8, seed=3, progress=False,
                                           replan=3, replan_generation=0, return_actions=True)
    first_ok = plain["episode/success"] > 0
    assert 0 < first_ok.sum() < 8  # the walk reaches the target only sometimes
    replanned = again["episode/replanned"] > 0
    assert replanned.sum() >= 1
    # Replanned episodes are failed first attempts that now reach the target
    # within the action budget; the rest are exactly the first attempts.
    assert not np.any(replanned & first_ok)
    assert np.all(again["episode/success"][replanned] > 0)
    assert np.all(again["episode/actions"][replanned] <= walk_env.config.max_actions)
    for name, v in plain.items():
        np.testing.assert_array_equal(again[name][~replanned], v[~replanned], err_msg=name)
    summary = rollout.summarise(again)
    assert summary["replanned"] == int(replanned.sum())
    assert summary["success_rate"] == pytest.approx((first_ok | replanned).mean())
    # Each reported episode, replanned ones included, is what its logged
    # actions produce from the reset, with no policy in the loop.
    np.testing.assert_array_equal((actions >= 0).sum(1), again["episode/actions"])
    step = jax.jit(jax.vmap(walk_env.step))
    state = jax.jit(jax.vmap(walk_env.reset))(rollout.reset_keys(3, 8))
    for column in actions.T:
        live = jnp.asarray(column >= 0)
        state = rollout._where_episode(live, step(state, jnp.asarray(np.maximum(column, 0))), state)
    for name in ("episode/success", "episode/actions", "episode/tl", "episode/f_max",
                 "episode/exit_reason"):
        np.testing.assert_allclose(np.asarray(state.metrics[name]), again[name], rtol=1e-6,
                                   err_msg=name)


def test_rollout_rejects_a_bad_replan_count_before_building_the_env():
    with pytest.raises(SystemExit, match="--replan"):
        rollout.main(["--task", "UL5", "--replan", "-1", "--json"])
    with pytest.raises(SystemExit, match="--replan-generation"):
        rollout.main(["--task", "UL5", "--replan", "2", "--replan-generation", "-1", "--json"])


def test_rollout_rejects_a_bad_reset_jitter_before_building_the_env():
    with pytest.raises(SystemExit, match="bend_jitter"):
        rollout.main(["--task", "UL5", "--bend-jitter", "2", "--json"])
    with pytest.raises(SystemExit, match="insertion_jitter"):
        rollout.main(["--task", "UL5", "--insertion-jitter", "-0.001", "--json"])
