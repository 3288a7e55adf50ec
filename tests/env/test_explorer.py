"""The explorer's geometry and the bending convention it relies on.

The explorers are called through functions jitted once for the file (``look``), with
the task table and the explorer's settings as arguments: each eager call of the
look-ahead traced its eight solves anew, and each setting or moved path compiled again.
"""

import collections
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbroncho import physics
from jaxbroncho.env.explorer import (
    BENDX_POS,
    BENDY_NEG,
    BENDY_POS,
    ExplorerConfig,
    aim_point,
    explorer_action,
    lookahead_action,
    lookahead_scores,
)


def test_aim_point_walks_along_the_path():
    lines = jnp.array([
        [[0, 0, 0], [0, 0, -0.05]],
        [[0, 0, -0.05], [0.03, 0, -0.05]],
        [[0.03, 0, -0.05], [0.03, 0, -0.05]],  # padding
    ], jnp.float32)
    aim = aim_point(lines, jnp.int32(2), jnp.array([0.002, 0.0, -0.04]), 0.02)
    np.testing.assert_allclose(np.asarray(aim), [0.01, 0.0, -0.05], atol=1e-6)
    end = aim_point(lines, jnp.int32(2), jnp.array([0.029, 0.0, -0.05]), 0.02)
    np.testing.assert_allclose(np.asarray(end), [0.03, 0.0, -0.05], atol=1e-6)


# One compilation of the free-space step for every bend below (eagerly, each call
# traced and compiled the solver's loops again).
_free_step = jax.jit(physics.step)


@pytest.mark.parametrize("offset, column", [(BENDX_POS, 0), (BENDY_POS, 1)])
def test_bend_actions_turn_the_tip_towards_their_axis(offset, column):
    model = physics.make_model(physics.RobotConfig(n_sheath=10, n_endo=4))
    grid = physics.free_space_grid()
    entry, down = jnp.zeros(3), jnp.array([0.0, 0.0, -1.0])
    s0 = jax.jit(physics.init_state)(model, grid, entry, down)
    _, r0 = physics.tip_pose(model, s0)
    for action in (offset, offset + 6):  # sheath, then endoscope
        s1 = _free_step(model, grid, s0, jnp.int32(action), entry, down)
        _, r1 = physics.tip_pose(model, s1)
        turn = np.asarray(r0).T @ np.asarray(r1[:, 2] - r0[:, 2])
        assert turn[column] > 0.02 and abs(turn[1 - column]) < 1e-3 * turn[column] + 1e-6


_Settings = collections.namedtuple(
    "_Settings", [f.name for f in dataclasses.fields(ExplorerConfig)])


def _traced(cfg: ExplorerConfig) -> _Settings:
    """``cfg``'s values as a pytree with its field names: under jit they are arguments, not
    constants, so one compiled explorer serves every setting. (``cfg`` is an
    ``ExplorerConfig``, so its checks still run.)"""
    return _Settings(*dataclasses.astuple(cfg))


def _with_tasks(env, **fields):
    """``env`` whose task table has ``fields`` replaced."""
    return env.replace(tasks=env.tasks.replace(**fields))


class _Explorers:
    """``explorer_action``, ``lookahead_scores`` and ``lookahead_action`` on ``env`` or a
    ``_with_tasks`` copy of it, each jitted once: the copy's task table and the settings
    are traced arguments."""

    def __init__(self, env):
        self.env = env
        self._heuristic = jax.jit(
            lambda tasks, es, key, cfg: explorer_action(env.replace(tasks=tasks), es, key, cfg))
        self._scores = jax.jit(
            lambda tasks, es, cfg: lookahead_scores(env.replace(tasks=tasks), es, cfg))
        self._lookahead = jax.jit(
            lambda tasks, es, key, cfg: lookahead_action(env.replace(tasks=tasks), es, key, cfg))

    def _tasks(self, env):
        # Only the task table may differ: the rest is the compiled programs' own env.
        assert all(v is self.env.__dict__[k] for k, v in env.__dict__.items() if k != "tasks")
        return env.tasks

    def heuristic(self, env, es, key, cfg):
        return int(self._heuristic(self._tasks(env), es, key, _traced(cfg)))

    def scores(self, env, es, cfg):
        return self._scores(self._tasks(env), es, _traced(cfg))

    def lookahead(self, env, es, key, cfg):
        return int(self._lookahead(self._tasks(env), es, key, _traced(cfg)))


@pytest.fixture(scope="module")
def look(env):
    return _Explorers(env)


def test_explorer_inserts_when_aligned_and_bends_otherwise(env, first_state, look):
    es = first_state.pipeline_state
    quiet = ExplorerConfig(noise=0.0)
    act = look.heuristic(env, es, jax.random.PRNGKey(0), quiet)
    assert act == 0  # straight down the trachea: insert the sheath
    # Pretend the path turns sharply: the explorer bends the sheath instead.
    t = env.tasks
    bent = t.lines.at[:, 0, 1:].set(t.lines[:, 0, :1] + jnp.array([0.03, 0.0, -0.005]))
    env2 = _with_tasks(env, lines=bent)
    act = look.heuristic(env2, es, jax.random.PRNGKey(0), quiet)
    assert act in range(2, 6)
    with pytest.raises(ValueError, match="noise"):
        ExplorerConfig(noise=2.0)


def test_explorer_retracts_the_tube_that_bears_the_force(env, first_state, look):
    es = first_state.pipeline_state
    quiet = ExplorerConfig(noise=0.0)
    n_sheath = env.model.n_sheath
    force = jnp.zeros_like(es.robot.contact_force)
    on_sheath = es.replace(robot=es.robot.replace(contact_force=force.at[n_sheath].set(2.0)))
    assert look.heuristic(env, on_sheath, jax.random.PRNGKey(0), quiet) == 1
    on_endo = es.replace(robot=es.robot.replace(contact_force=force.at[-1].set(2.0)))
    assert look.heuristic(env, on_endo, jax.random.PRNGKey(0), quiet) == 7
    # Held back by the wall below the retract threshold, the sheath hands over.
    held = es.replace(robot=es.robot.replace(contact_force=force.at[n_sheath].set(1.0)))
    assert look.heuristic(env, held, jax.random.PRNGKey(0), quiet) == 6


def _sideways(lines):
    """(T, K, P, 3): a path that runs sideways (+x) from the first path point."""
    _, nk, npts, _ = lines.shape
    along = jnp.linspace(0.0, 0.1, nk * npts).reshape(1, nk, npts, 1)
    return lines[:, :1, :1] + along * jnp.array([1.0, 0.0, 0.0])


def test_lookahead_inserts_down_the_trachea_and_bends_into_a_turn(env, first_state, look):
    es = first_state.pipeline_state
    quiet = ExplorerConfig(noise=0.0, temperature=0.0)
    assert look.lookahead(env, es, jax.random.PRNGKey(0), quiet) == 0  # insert the sheath
    # A path that runs sideways from the entry: no insertion makes progress
    # along it, and a bend of the sheath towards +x lowers the misalignment.
    env2 = _with_tasks(env, lines=_sideways(env.tasks.lines))
    assert look.lookahead(env2, es, jax.random.PRNGKey(0), quiet) == BENDX_POS
    with pytest.raises(ValueError, match="temperature"):
        ExplorerConfig(temperature=-1.0)


def test_lookahead_weighs_the_simulated_contact_force(env, first_state, look):
    # Push the sheath straight down until the wall holds it, then let the
    # force term dominate: the pick is the candidate whose simulated outcome
    # loads the wall least, and it unloads the wall.
    es = first_state.pipeline_state
    model = env.model

    @jax.jit
    def solve(r, a):
        r = physics.apply_action(model, r, a)
        return physics.solve(model, env.contact, r, *env.insertion(es.task))

    robot = es.robot
    for _ in range(60):
        robot = solve(robot, jnp.int32(0))  # an int32 as the candidates below: one compilation
        if float(jnp.max(robot.contact_force)) > 0.3:
            break
    f_now = float(jnp.max(robot.contact_force))
    assert f_now > 0.3
    es = es.replace(robot=robot)
    cfg = ExplorerConfig(noise=0.0, temperature=0.0, w_align=0.0, w_off=0.0, w_stall=0.0,
                         force_soft=0.0, w_force=100.0, follow_bonus=0.0, switch_cost=0.0)
    pick = look.lookahead(env, es, jax.random.PRNGKey(0), cfg)
    candidates, _ = look.scores(env, es, cfg)
    assert sorted(np.asarray(candidates).tolist()) == list(range(8))  # sheath's six, endo in/out
    forces = {int(a): float(jnp.max(solve(robot, a).contact_force)) for a in candidates}
    assert forces[pick] <= min(forces.values()) + 1e-3
    assert forces[pick] < f_now


def test_lookahead_respects_the_sheath_bend_cap_and_takes_the_goal(env, first_state, look):
    es = first_state.pipeline_state
    # The sideways path of the test above: bending the sheath towards +x wins,
    # unless the cap rules out any sheath bend past 0.1 rad.
    t = env.tasks
    env2 = _with_tasks(env, lines=_sideways(t.lines))
    quiet = dict(noise=0.0, temperature=0.0)
    key = jax.random.PRNGKey(0)
    assert look.lookahead(env2, es, key, ExplorerConfig(**quiet)) == BENDX_POS
    capped = ExplorerConfig(sheath_bend_max=0.1, **quiet)
    candidates, scores = look.scores(env2, es, capped)
    sheath_bends = np.isin(np.asarray(candidates), [2, 3, 4, 5])
    assert np.all(np.asarray(scores)[sheath_bends] < -100.0)
    assert look.lookahead(env2, es, jax.random.PRNGKey(0), capped) not in (2, 3, 4, 5)
    # A target 9 mm ahead of the tip: an insertion (3 mm) reaches it (7 mm)
    # and gets the bonus; a bend or a retraction does not.
    tip, rot = physics.tip_pose(env.model, es.robot)
    near = t.target.at[:].set(tip + 0.009 * rot[:, 2])
    env3 = _with_tasks(env, target=near)
    plain = ExplorerConfig(goal_bonus=0.0, **quiet)
    candidates, s0 = look.scores(env3, es, plain)
    _, s1 = look.scores(env3, es, ExplorerConfig(goal_bonus=5.0, **quiet))
    gain = dict(zip(np.asarray(candidates).tolist(), np.asarray(s1 - s0).tolist(), strict=True))
    assert gain == {a: pytest.approx(5.0 if a in (0, 6) else 0.0, abs=1e-5) for a in range(8)}
    with pytest.raises(ValueError, match="sheath_bend_max"):
        ExplorerConfig(sheath_bend_max=-1.0)


def test_lookahead_does_not_undo_the_last_bend_and_keeps_the_sheath_in_one_plane(
    env, jitted, first_state, look
):
    es = first_state.pipeline_state
    assert int(es.last_action) == -1
    step = jitted[1]
    assert int(step(first_state, jnp.int32(BENDX_POS)).pipeline_state.last_action) == BENDX_POS
    quiet = dict(noise=0.0, temperature=0.0)

    off = dict(w_reverse=0.0, w_sheath_planar=0.0)

    def gain(state, **weights):
        candidates, s0 = look.scores(env, state, ExplorerConfig(**off, **quiet))
        _, s1 = look.scores(env, state, ExplorerConfig(**{**off, **weights}, **quiet))
        return dict(zip(np.asarray(candidates).tolist(), np.asarray(s1 - s0).tolist(), strict=True))

    def expect(costs):
        return {a: pytest.approx(-costs.get(a, 0.0), abs=1e-5) for a in range(8)}

    # Only the bend that undoes the last one (same tube and plane) pays.
    assert gain(es.replace(last_action=jnp.int32(BENDX_POS)), w_reverse=1.5) == expect({3: 1.5})
    assert gain(es.replace(last_action=jnp.int32(BENDY_NEG)), w_reverse=1.5) == expect({4: 1.5})
    for last in (-1, 0, 1, 8):  # none yet, insert, retract, the other tube's bend
        assert gain(es.replace(last_action=jnp.int32(last)), w_reverse=1.5) == expect({})
    # A sheath bent 0.2 rad in xOz: bending it in yOz too costs one step's bend.
    act = es.robot.actuation.replace(sheath_bend=jnp.array([0.2, 0.0], jnp.float32))
    bent = es.replace(robot=es.robot.replace(actuation=act))
    assert gain(bent, w_sheath_planar=2.0) == expect({4: 2.0, 5: 2.0})


@pytest.mark.parametrize("bad, says", [
    ('{"sheath_bend_max": -1}', "sheath_bend_max"),
    ('{"no_such_field": 1}', "no_such_field"),
    ("[1, 2]", "JSON object"),
    ("{not json", "--explorer"),
])
def test_rollout_rejects_bad_explorer_settings_before_building_the_env(bad, says):
    from jaxbroncho.env import rollout

    with pytest.raises(SystemExit, match=says):
        rollout.main(["--task", "UL5", "--explorer", bad, "--json"])
