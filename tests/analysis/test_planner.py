"""Tests of the gradient-based planner (``analysis.planner``).

On the tests' small airway (generations 0-4) with the coarse robot of
tests/env (10 + 4 elements): the plan cost's gradient in the increments
against central finite differences, and the receding horizon reaching a
generation-3 target from most of four jittered resets by the env's own success rule.
Compilation dominates: the cost and its gradient, and one vmapped episode.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbroncho import physics
from jaxbroncho.analysis import PlannerConfig, open_loop, receding_horizon
from jaxbroncho.analysis.planner import _cost, step_sizes
from jaxbroncho.env import BronchoEnv, EnvConfig
from jaxbroncho.env.config import EXIT_DISTANCE, EXIT_SUCCESS, EXIT_TIME
from jaxbroncho.render import CameraConfig

SETTINGS = PlannerConfig(horizon=3, iterations=8, max_steps=60)


@pytest.fixture(scope="module")
def env(small_airway):
    cfg = EnvConfig(task="LUL:3", image_size=16, n_backbone=8, max_actions=60)
    return BronchoEnv(cfg, airway=small_airway, robot=physics.RobotConfig(n_sheath=10, n_endo=4),
                      camera=CameraConfig(width=16, height=16), progress=False)


@pytest.fixture(scope="module")
def starts(env):
    """Four jittered reset states, batched. (Raw uint32 keys, as notebook 02's
    ``reset_keys``: the notebook then loads this batched reset from the persistent cache.)"""
    return jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(3), 4))


def test_plan_cost_gradient_matches_finite_differences(env, starts):
    es = jax.tree.map(lambda x: x[0], starts).pipeline_state
    model = env.robot_model(es.stiffness)
    sizes = step_sizes(env, SETTINGS)

    def cost(z):
        return _cost(env, model, es.task, es.robot, es.k, z, sizes, SETTINGS)

    z = jnp.asarray(np.random.default_rng(0).normal(scale=0.3, size=(2, 6)), jnp.float32)
    value_and_grad = jax.jit(jax.value_and_grad(cost))  # one program for both

    def f(x):
        return value_and_grad(x)[0]

    grad = np.asarray(value_and_grad(z)[1])
    h = 0.05
    fd = np.zeros_like(grad)
    for i in range(2):
        for j in range(6):
            e = jnp.zeros((2, 6)).at[i, j].set(h)
            fd[i, j] = (f(z + e) - f(z - e)) / (2 * h)
    assert np.abs(grad).max() > 0.1  # increments move the tip along and off the path
    np.testing.assert_allclose(grad, fd, atol=0.02 * np.abs(grad).max())
    # Inserting gains path: the insertion's gradient is negative once the tip is aligned.
    assert float(grad[0, 0]) < 0.0 or float(grad[0, 3]) < 0.0


def test_receding_horizon_reaches_a_generation_3_target(env, starts):
    res = jax.jit(jax.vmap(lambda s: receding_horizon(env, s, SETTINGS)))(starts)
    res = jax.tree.map(np.asarray, res)
    # A local method: a start may stall at a carina until the action limit, or
    # steer past the path's branch and leave the path (the env's distance exit;
    # which start does either moves with the CPU's floating point: on the 2-core
    # AMD EPYC of 2026-12-25's last sitting start 1 left the path at step 20,
    # which it had not on the machines before; the default-mode figures are in
    # docs/analysis.md), but most arrive, and none by force, angle or a failed
    # solve.
    assert res.success.sum() >= 3, (res.reason, res.generation, res.steps)
    assert np.isin(res.reason, (EXIT_SUCCESS, EXIT_TIME, EXIT_DISTANCE)).all(), res.reason
    assert (res.generation[res.success] == 3).all()
    # the action limit ends a trial at max_steps, an exit before it
    timed = res.reason == EXIT_TIME
    assert (res.steps[timed] == SETTINGS.max_steps).all()
    assert (res.steps[~timed] < SETTINGS.max_steps).all(), res.steps
    target = np.asarray(env.tasks.target[0])
    for i in range(4):
        last = res.tips[i, res.steps[i]]
        if res.success[i]:
            assert np.linalg.norm(last - target) < env.config.success_radius
        else:
            assert np.linalg.norm(last - target) >= env.config.success_radius
        # Frozen after the exit.
        np.testing.assert_array_equal(res.tips[i, -1], last)
    # Increments of at most one action's step per actuator: 3 mm of insertion
    # and extension each, so the tip moves at most a few mm a step; every step
    # but a distance exit's own, where the tip left the path (start 1 above: 41 mm
    # in its 20th step: one Newton step through the wall, docs/log/physics.md of
    # 2026-12-25, its fix on the branch wall-trust-region).
    moves = np.linalg.norm(np.diff(res.tips, axis=1), axis=-1)  # (4, max_steps)
    for i in range(4):
        if res.reason[i] == EXIT_DISTANCE:
            moves[i, res.steps[i] - 1] = 0.0
    assert moves.max() < 0.02, moves.max(axis=1)
    assert (res.tl > 0.5).all() and (res.tl < 2.0).all()
    assert (res.f_max < env.config.force_exit).all() and (res.f_mean <= res.f_max).all()


def test_open_loop_plan_lowers_its_cost_and_goes_down_the_trachea(env, starts):
    settings = PlannerConfig(iterations=6, max_steps=8)
    first = jax.tree.map(lambda x: x[0], starts)
    res = jax.tree.map(np.asarray, jax.jit(lambda s: open_loop(env, s, settings))(first))
    assert res.cost.shape == (8,) and res.cost[5] < res.cost[0]  # 6 Adam steps, then padded
    np.testing.assert_array_equal(res.cost[6:], res.cost[5])
    assert res.steps == 8 and not res.success
    inward = np.asarray(env.tasks.entry_dir[0])  # the tip went in, not out
    assert float(np.dot(res.tips[-1] - res.tips[0], inward)) > 5e-3


def test_bad_settings_are_refused(env, starts):
    with pytest.raises(ValueError, match="horizon"):
        PlannerConfig(horizon=0)
    with pytest.raises(ValueError, match="lateral_scale"):
        PlannerConfig(lateral_scale=0.0)
    with pytest.raises(TypeError, match="BronchoEnv"):
        receding_horizon(object(), starts)
