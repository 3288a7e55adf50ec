"""The AEA baseline (agents/baselines.py): its rules by hand, its view of the centreline
against the renderer's own projection, and its first decisions in the airway."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbroncho import physics
from jaxbroncho.agents.baselines import AEAConfig, aea_action, aea_decision, centreline_in_view
from jaxbroncho.render.camera import project

CFG = AEAConfig()


@pytest.mark.parametrize("u, v, visible, k, want", [
    (0.1, -0.1, True, 0, 0),    # centred: sheath insert
    (0.5, 0.1, True, 0, 2),     # right: sheath bend x+
    (-0.5, 0.1, True, 1, 3),    # left: sheath bend x-
    (0.1, 0.6, True, 2, 4),     # down: sheath bend y+
    (0.2, -0.7, True, 2, 5),    # up: sheath bend y-
    (0.0, 0.0, False, 1, 1),    # nothing in view: sheath retract
    (0.0, 0.0, True, 3, 6),     # generation 3 on: the endoscope extends
    (0.9, 0.0, True, 4, 8),     # ... and bends
    (0.0, 0.0, False, 3, 7),    # ... and retracts
])
def test_decision_rules(u, v, visible, k, want):
    got = aea_decision(jnp.float32(u), jnp.float32(v), jnp.bool_(visible), jnp.int32(k), CFG)
    assert int(got) == want


@pytest.fixture(scope="module")
def view(env):
    """``centreline_in_view`` and ``aea_action`` jitted once, the task table traced (so a
    moved path does not compile them again)."""

    seen = jax.jit(lambda tasks, es: centreline_in_view(env.replace(tasks=tasks), es, CFG))
    act = jax.jit(lambda tasks, es: aea_action(env.replace(tasks=tasks), es,
                                               jax.random.PRNGKey(0), CFG))
    return seen, act


def test_view_matches_the_camera_projection_and_the_start_inserts(env, first_state, view):
    seen, act = view
    es = first_state.pipeline_state
    u, v, visible = (np.asarray(x) for x in seen(env.tasks, es))
    # In the straight trachea the path ahead is in view and near the centre.
    assert visible[:4].all()
    assert int(act(env.tasks, es)) == 0  # sheath insert
    # The same points through the renderer's projection (pixels, row/column).
    pos, rot = physics.tip_pose(env.model, es.robot)
    lines, num = env.tasks.lines[es.task], env.tasks.num[es.task]
    from jaxbroncho.env.reward import project_on_path

    pts, s, s_tip, _ = project_on_path(lines, num, pos, es.k)
    along = min(float(s_tip) + CFG.ahead / CFG.samples, float(s[-1]))
    p = jnp.stack([jnp.interp(along, s, pts[:, i]) for i in range(3)])
    (row, col), z = project(env.camera, pos, rot, p)
    assert float(z) > 0
    half = 0.5 * env.camera.width
    assert u[0] == pytest.approx((float(col) - half) / half, abs=1e-4)
    assert v[0] == pytest.approx((float(row) - half) / half, abs=1e-4)


def test_a_path_behind_the_wall_is_not_seen_and_aea_retracts(env, first_state, view):
    seen, act = view
    es = first_state.pipeline_state
    # The path moved 40 mm sideways: outside the trachea (radius ~9 mm), so every
    # sight line from the tip crosses the wall.
    moved = env.tasks.replace(lines=env.tasks.lines + jnp.array([0.04, 0.0, 0.0]))
    _, _, visible = seen(moved, es)
    assert not np.asarray(visible).any()
    assert int(act(moved, es)) == 1  # sheath retract
