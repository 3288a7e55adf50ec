"""The environment: Brax contract and wrappers, observations, actions, failures, Gym."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers.training import AutoResetWrapper, EpisodeWrapper, VmapWrapper

from jaxbroncho import physics
from jaxbroncho.airways import build_airway
from jaxbroncho.env import EnvConfig, EnvData
from jaxbroncho.env.bronchoscopy import BronchoEnv
from jaxbroncho.env.config import EXIT_ANGLE, EXIT_NUMERICAL, EXIT_TIME, anatomy_configs
from jaxbroncho.env.tasks import target_branches


def test_reset_and_step_observations(env, jitted):
    reset, step = jitted
    s = reset(jax.random.PRNGKey(0))
    frames = np.asarray(s.obs["pixels/frames"])
    assert frames.shape == (3, 16, 16, 3) and frames.dtype == np.uint8
    np.testing.assert_array_equal(frames[0], frames[2])  # first frame repeated
    assert frames.max() > 0  # the camera sees the lit wall
    assert s.obs["proprio"].shape == (24,)
    s2 = step(s, jnp.int32(0))  # insert the sheath 3 mm
    tip0 = np.asarray(s.pipeline_state.robot.nodes[-1])
    tip1 = np.asarray(s2.pipeline_state.robot.nodes[-1])
    assert np.linalg.norm(tip1 - tip0) == pytest.approx(3e-3, rel=0.1)
    np.testing.assert_array_equal(np.asarray(s2.obs["pixels/frames"])[:2], frames[1:])
    assert np.isfinite(float(s2.reward)) and float(s2.done) == 0.0
    assert int(s2.pipeline_state.steps) == 1
    assert float(s2.metrics["episode/tl"]) > 0
    # The brightness metric is the new frame's mean intensity.
    assert float(s2.metrics["step/brightness"]) == pytest.approx(
        np.asarray(s2.obs["pixels/frames"])[2].mean() / 255.0, abs=2e-3
    )


def test_step_reward_in_the_straight_trachea_by_hand(env, jitted, first_state):
    """Eq. 1-3 recomputed with numpy from the step's own pose: r_d is the distance from
    the tip to g_0 (the trachea's end), r_a from the angle between the tip's last two
    elements and the trachea, r_p the tip's advance along the trachea's axis."""
    s0 = first_state
    s1 = jitted[1](s0, jnp.int32(0))  # insert 3 mm
    es, t = s1.pipeline_state, env.tasks
    assert int(es.k) == 0
    nodes = np.asarray(es.robot.nodes, np.float64)
    tip, tip0 = nodes[-1], np.asarray(s0.pipeline_state.robot.nodes[-1], np.float64)
    g0 = np.asarray(t.ends[es.task, 0], np.float64)
    axis = g0 - np.asarray(t.starts[es.task, 0], np.float64)
    r_d = -np.linalg.norm(tip - g0)
    d = nodes[-1] - nodes[-3]
    angle = np.arccos(np.dot(d, axis) / np.linalg.norm(d) / np.linalg.norm(axis))
    r_a = -(np.exp(angle / np.pi) - 1.0)
    terms = s1.info["terms"]
    assert float(terms["r_d"]) == pytest.approx(r_d, rel=1e-4)
    assert float(terms["r_a"]) == pytest.approx(r_a, rel=1e-3, abs=1e-6)
    cfg = env.config
    assert float(s1.reward) == pytest.approx(cfg.w_distance * r_d + cfg.w_angle * r_a, rel=1e-4)
    # The generated trachea is nearly straight: progress is the advance along its chord.
    advance = np.dot(tip - tip0, axis / np.linalg.norm(axis))
    assert advance == pytest.approx(3e-3, rel=0.1)
    assert float(terms["r_p"]) == pytest.approx(advance, rel=0.02)
    assert float(terms["r_b"]) == 0.0 and float(terms["r_g"]) == 0.0


def test_time_limit_is_a_truncation(env, jitted, first_state):
    """The step that reaches max_actions ends the episode as a truncation ('max_actions'),
    with the step's own reward and no exit penalty."""
    last = first_state.replace(pipeline_state=first_state.pipeline_state.replace(
        steps=jnp.int32(env.config.max_actions - 1)))
    s = jitted[1](last, jnp.int32(0))
    assert int(s.pipeline_state.reason) == EXIT_TIME
    assert float(s.done) == 1.0 and float(s.info["truncation"]) == 1.0
    assert float(s.info["terms"]["r_b"]) == 0.0
    one_before = first_state.replace(pipeline_state=first_state.pipeline_state.replace(
        steps=jnp.int32(env.config.max_actions - 2)))
    s = jitted[1](one_before, jnp.int32(0))
    assert float(s.done) == 0.0 and float(s.info["truncation"]) == 0.0
    # A shorter limit for training: a copy on the same fixed data, limit checked.
    short = env.with_max_actions(7)
    assert short.config.max_actions == 7 and env.config.max_actions != 7
    assert short.grid is env.grid and short.tasks is env.tasks and short.field is env.field
    with pytest.raises(ValueError, match="max_actions"):
        env.with_max_actions(0)


def test_terminal_exit_on_the_last_step_is_a_termination(env, jitted, first_state):
    """An exit on the step that also reaches max_actions ends the episode as that exit,
    a termination with its penalty, not as a truncation. The exit is made real: with the
    current branch set to the LUL path's fourth (which points 2.2 rad from the trachea,
    by the task table), the robot's angle to its branch passes angle_exit (1.9 rad)."""
    t = env.tasks
    d = np.asarray(t.ends[0] - t.starts[0], np.float64)
    cos = d[3] @ d[0] / np.linalg.norm(d[3]) / np.linalg.norm(d[0])
    assert np.arccos(cos) > env.config.angle_exit
    es = first_state.pipeline_state
    last = first_state.replace(pipeline_state=es.replace(
        k=jnp.int32(3), steps=jnp.int32(env.config.max_actions - 1)))
    s = jitted[1](last, jnp.int32(0))
    assert int(s.pipeline_state.reason) == EXIT_ANGLE
    assert float(s.done) == 1.0 and float(s.info["truncation"]) == 0.0
    assert float(s.info["terms"]["r_b"]) == env.config.break_penalty
    # The angle is the robot's (third-last node to tip) against the branch it is held to.
    k = int(s.pipeline_state.k)
    nodes = np.asarray(s.pipeline_state.robot.nodes, np.float64)
    u = nodes[-1] - nodes[-3]
    angle = np.arccos(u @ d[k] / np.linalg.norm(u) / np.linalg.norm(d[k]))
    assert float(s.info["terms"]["angle"]) == pytest.approx(angle, rel=1e-3)


def test_stiffness_factors_reach_the_step_by_hand(env, jitted, first_state):
    """The step builds its robot from the state's stiffness factors (what reset's
    stiffness_jitter draws). Hand value: from the straight start in free space the rod's
    joints sit at their rest angles, so a sheath bend of 0.2 rad turns the tip by
    0.2 * w * min(insertion, 3 cm) / 3 cm, where the endoscope inside the sheath's
    bending section weights it by w = f_s EI_s / (f_s EI_s + f_e EI_e)."""
    rc = env.robot_config
    ei_s, ei_e = rc.sheath_E * rc.sheath_I, rc.endo_E * rc.endo_I
    es = first_state.pipeline_state
    entry = np.asarray(env.insertion(es.task)[1], np.float64)  # the clamp's direction
    for f_s, f_e in ((1.0, 1.0), (0.5, 1.9)):
        state = first_state.replace(pipeline_state=es.replace(
            stiffness=jnp.array([f_s, f_e], jnp.float32)))
        s = jitted[1](state, jnp.int32(2))  # sheath bend +0.2 rad in xOz
        robot = s.pipeline_state.robot
        assert float(jnp.max(robot.contact_force)) == 0.0  # free space
        nodes = np.asarray(robot.nodes, np.float64)
        u = nodes[-1] - nodes[-2]
        turned = np.arccos(u @ entry / np.linalg.norm(u) / np.linalg.norm(entry))
        w = f_s * ei_s / (f_s * ei_s + f_e * ei_e)
        deployed = min(float(robot.actuation.insertion), rc.sheath_bend_length)
        assert turned == pytest.approx(0.2 * w * deployed / rc.sheath_bend_length, rel=1e-3)


def test_step_gradient_matches_finite_differences(env, jitted, first_state):
    """d(tip x)/d(sheath bend) through a whole env.step (action, equilibrium solve, frame),
    reverse mode, against central differences of the session's compiled step."""
    es = first_state.pipeline_state
    act = es.robot.actuation

    def state_at(bend):
        bends = jnp.stack([bend, jnp.float32(0.1)])
        robot = es.robot.replace(actuation=act.replace(sheath_bend=bends))
        return first_state.replace(pipeline_state=es.replace(robot=robot))

    def tip_x(bend):
        return env.step(state_at(bend), jnp.int32(0)).pipeline_state.robot.nodes[-1, 0]

    bend, h = jnp.float32(0.3), jnp.float32(0.01)
    g = float(jax.jit(jax.grad(tip_x))(bend))
    ahead = jitted[1](state_at(bend + h), jnp.int32(0)).pipeline_state.robot.nodes[-1, 0]
    behind = jitted[1](state_at(bend - h), jnp.int32(0)).pipeline_state.robot.nodes[-1, 0]
    fd = float(ahead - behind) / (2 * float(h))
    assert abs(g) > 1e-3  # the tip moves sideways with the bend: m/rad
    assert g == pytest.approx(fd, rel=1e-2)


def test_replace_swaps_fixed_data_only(env):
    moved = env.tasks.replace(target=env.tasks.target + 1e-3)
    copy = env.replace(tasks=moved)
    assert copy.tasks is moved and env.tasks is not moved  # the original is unchanged
    assert copy.contact is env.contact and copy.field is env.field and copy.model is env.model
    with pytest.raises(ValueError, match=r"\['model'\] are not fixed data"):
        env.replace(model=env.model)
    # The four as one pytree (EnvData), swapped whole, or traced as one argument.
    data = env.data
    assert isinstance(data, EnvData) and all(getattr(data, k) is getattr(env, k) for k in env.DATA)
    assert len(jax.tree_util.tree_leaves(data)) == sum(
        len(jax.tree_util.tree_leaves(getattr(env, k))) for k in env.DATA)
    via = env.replace(data=data.replace(tasks=moved))
    assert via.tasks is moved and via.grid is env.grid and via.field is env.field
    with pytest.raises(ValueError, match="data must be an EnvData"):
        env.replace(data={"tasks": moved})
    s0 = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    s1 = jax.eval_shape(lambda d, s: env.replace(data=d).step(s, jnp.int32(0)), data, s0)
    assert jax.tree_util.tree_structure(s1) == jax.tree_util.tree_structure(s0)


def test_reset_without_jitter_is_one_fixed_start(env, jitted):
    """Zero jitter: any key starts the robot straight at its initial insertion
    (the jittered starts are checked in test_wrappers.py, on a batch of resets)."""
    fixed = [jitted[0](k).pipeline_state.robot for k in jax.random.split(jax.random.PRNGKey(5))]
    np.testing.assert_array_equal(np.asarray(fixed[0].nodes), np.asarray(fixed[1].nodes))
    np.testing.assert_array_equal(np.asarray(fixed[0].actuation.vector),
                                  np.asarray(env.model.act_init))


def test_step_keeps_the_state_types(env):
    """step's output state has reset's shapes, dtypes and weak types leaf by leaf,
    so a jitted step is compiled once and the state can be a lax.scan carry."""
    s0 = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    s1 = jax.eval_shape(env.step, s0, jnp.int32(0))
    assert jax.tree_util.tree_structure(s0) == jax.tree_util.tree_structure(s1)

    def avals(s):
        return [(jax.tree_util.keystr(p), a.shape, a.dtype, a.weak_type)
                for p, a in jax.tree_util.tree_flatten_with_path(s)[0]]

    assert avals(s1) == avals(s0)


def test_action_validation(env, jitted, first_state):
    _, step = jitted
    s = first_state
    for bad in (12, -1, 2.5, np.array([1, 2])):
        with pytest.raises(ValueError, match="action"):
            env.step(s, bad)
    out = step(s, jnp.int32(40))  # traced: clipped and flagged
    assert float(out.info["action_clipped"]) == 1.0


def test_non_finite_physics_ends_the_episode_cleanly(env, jitted):
    reset, step = jitted
    s = reset(jax.random.PRNGKey(0))
    # float32 as reset's own stiffness: a weakly typed one would compile the step again.
    nan = jnp.full(2, jnp.nan, jnp.float32)
    broken = s.replace(pipeline_state=s.pipeline_state.replace(stiffness=nan))
    out = step(broken, jnp.int32(0))
    assert float(out.done) == 1.0
    assert int(out.pipeline_state.reason) == EXIT_NUMERICAL
    assert float(out.info["truncation"]) == 1.0
    assert float(out.reward) == 0.0  # no fault of the policy: no reward, no penalty
    assert np.all(np.isfinite(np.asarray(out.obs["proprio"])))
    # On the last step, with the angle exit holding too (branch 3, as in
    # test_terminal_exit_on_the_last_step_is_a_termination), the numerical exit
    # still wins: a truncation with no reward and no break penalty.
    both = broken.replace(pipeline_state=broken.pipeline_state.replace(
        k=jnp.int32(3), steps=jnp.int32(env.config.max_actions - 1)))
    out = step(both, jnp.int32(0))
    assert int(out.pipeline_state.reason) == EXIT_NUMERICAL
    assert float(out.info["truncation"]) == 1.0 and float(out.reward) == 0.0
    assert float(out.info["terms"]["r_b"]) == env.config.break_penalty  # the exit it beat


@pytest.fixture(scope="module")
def prior_env(env):
    """``env`` with the convenience prior, a stall cost and the approach term, and its
    jitted step."""
    e = BronchoEnv(env.config.replace(prior=True, w_stall=0.5, w_off=50.0, w_aim=2.0),
                   airway=env.airway,
                   robot=env.robot_config, camera=env.camera, progress=False)
    return e, jax.jit(e.step)


def _path_distance(p, lines, num):
    """numpy: distance from p (3,) to the nearest segment of the path's first ``num``
    branch polylines (K, P, 3)."""
    best = np.inf
    for line in np.asarray(lines[:num], np.float64):
        a, ab = line[:-1], np.diff(line, axis=0)
        t = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0, 1)
        best = min(best, np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=-1)))
    return best


def test_stall_cost_and_path_approach_by_hand(prior_env, first_state):
    """A sheath bent fully to one side and pushed on stalls against the trachea's wall
    at the actuators' force limit; that step's reward carries w_stall * r_s with
    r_s = -1. As the bent tip swings off the trachea's centerline, r_o is the tip's
    distance from the path (recomputed with numpy) before the step less after it.
    Every step's reward is the sum of its weighted terms."""
    e, step = prior_env
    cfg = e.config
    s = first_state
    task = int(s.pipeline_state.task)
    lines, num = np.asarray(e.tasks.lines[task]), int(e.tasks.num[task])
    stalled, approach, turn = [], [], []
    for a in [2] * 8 + [0] * 40:
        before = _path_distance(np.asarray(s.pipeline_state.robot.nodes[-1], np.float64),
                                lines, num)
        s = step(s, jnp.int32(a))
        t = {k: float(v) for k, v in s.info["terms"].items()}
        want = (cfg.w_distance * t["r_d"] + cfg.w_angle * t["r_a"] + cfg.w_progress * t["r_p"]
                + cfg.w_off * t["r_o"] + cfg.w_aim * t["r_m"] + cfg.w_stall * t["r_s"]
                + t["r_b"] + t["r_g"])
        assert float(s.reward) == pytest.approx(want, rel=1e-5, abs=1e-6)
        assert t["r_s"] == -float(s.pipeline_state.robot.stalled)
        after = _path_distance(np.asarray(s.pipeline_state.robot.nodes[-1], np.float64),
                               lines, num)
        assert t["r_o"] == pytest.approx(before - after, abs=2e-6)
        stalled.append(bool(s.pipeline_state.robot.stalled))
        approach.append(t["r_o"])
        turn.append(t["r_m"])
        if float(s.done):
            break
    assert any(stalled), "the bent sheath should stall on the wall"
    assert min(approach) < -1e-4, "bending the sheath should move its tip off the path"
    # Bending away from the trachea's axis turns the tip from the path ahead.
    assert sum(turn[:8]) < -0.1


def test_blocked_actions_leave_the_mask_until_the_robot_moves(env, jitted, first_state):
    """The sheath bent on towards the trachea's wall: the bend that stalls before a
    quarter of its 0.2 rad step joins ``blocked`` and leaves the observed mask,
    and from that state the same bend stalls again (the quasi-static step is a
    function of the state). Bending back, which moves the robot, clears the set
    and the bend is offered again."""
    from jaxbroncho.physics import action_moves

    quarter = 0.25 * env.robot_config.step_bend
    step = jitted[1]
    s = first_state
    for _ in range(8):
        before = s.pipeline_state.robot.actuation.sheath_bend[0]
        s = step(s, jnp.int32(2))
        if float(s.pipeline_state.robot.actuation.sheath_bend[0] - before) < quarter:
            break
        assert not np.asarray(s.pipeline_state.blocked).any()  # a bend that moves
    else:
        raise AssertionError("bending the sheath on should stall on the trachea's wall")
    es = s.pipeline_state
    assert bool(es.robot.stalled)
    assert np.flatnonzero(np.asarray(es.blocked)).tolist() == [2]
    model = env.robot_model(es.stiffness)
    limits = np.asarray(action_moves(model, es.robot.actuation))
    np.testing.assert_array_equal(np.asarray(s.obs["action_mask"]), limits & (np.arange(12) != 2))
    again = step(s, jnp.int32(2)).pipeline_state
    assert float(again.robot.actuation.sheath_bend[0] - es.robot.actuation.sheath_bend[0]) < quarter
    assert np.flatnonzero(np.asarray(again.blocked)).tolist() == [2]
    back = step(s, jnp.int32(3))
    assert not np.asarray(back.pipeline_state.blocked).any()
    assert bool(back.obs["action_mask"][2])


def test_mask_undo_leaves_the_inverse_of_the_last_moving_action_out(env, first_state):
    """With ``mask_undo`` a moving action leaves only its inverse (index ^ 1: the
    same slot's other sign) in the blocked set, so the observed mask offers
    every action but that one; a stalled action joins the set as without it;
    without ``mask_undo`` a moving action clears the set."""

    undo = env.with_settings(mask_undo=True)
    none = np.zeros(12, bool)
    yes, no = jnp.asarray(True), jnp.asarray(False)
    for action, inverse in ((0, 1), (1, 0), (2, 3), (5, 4), (6, 7), (9, 8), (11, 10)):
        got = np.asarray(undo.next_blocked(jnp.asarray(none), jnp.int32(action), yes))
        assert np.flatnonzero(got).tolist() == [inverse]
        assert not np.asarray(env.next_blocked(jnp.asarray(got), jnp.int32(action), yes)).any()
    # A stall adds the action to what is there: the inverse of the last move stays.
    after = undo.next_blocked(jnp.asarray(none).at[3].set(True), jnp.int32(8), no)
    assert np.flatnonzero(np.asarray(after)).tolist() == [3, 8]
    es = first_state.pipeline_state.replace(blocked=after)
    model = env.robot_model(es.stiffness)
    mask = np.asarray(undo.action_mask(model, es))
    assert np.flatnonzero(~mask).tolist() == [3, 8]  # the start is inside every limit
    with pytest.raises(ValueError, match="mask_undo must be a bool"):
        EnvConfig(mask_undo=1)


def test_mask_revisit_leaves_out_the_actions_that_return_to_a_visited_actuation(env, first_state):
    """With ``mask_revisit`` an action is left out when its commanded actuation
    is within half a step in every slot of a remembered one: here the sheath's
    retraction (one insertion step back), its bend +x (one step on), and the
    endoscope's bend +x (0.4 step off in another slot); 0.6 step off is not a
    revisit. When every action would revisit, the rule is dropped. The memory
    rolls only on a step that moved."""

    es = first_state.pipeline_state
    assert es.visited.shape == (1, 6)  # off by default: one row, never read
    model = env.robot_model(es.stiffness)
    v = es.robot.actuation.vector
    u = physics.step_units(model)
    e = jnp.eye(6)
    visited = jnp.stack([v - u * e[0], v + u * e[1], v + u * (e[4] + 0.4 * e[5]),
                         v + u * (e[3] + 0.6 * e[5])])
    rev = env.with_settings(mask_revisit=4)
    es4 = es.replace(visited=visited)
    assert np.flatnonzero(np.asarray(rev.revisits(model, es4))).tolist() == [1, 2, 8]
    assert np.flatnonzero(~np.asarray(rev.action_mask(model, es4))).tolist() == [1, 2, 8]
    assert not np.asarray(env.revisits(model, es)).any()
    # Every target remembered: the rule is dropped, the mask is the plain one.
    everything = env.with_settings(mask_revisit=12)
    es12 = es.replace(visited=physics.action_targets(model, es.robot.actuation))
    assert np.asarray(everything.revisits(model, es12)).all()
    np.testing.assert_array_equal(everything.action_mask(model, es12), env.action_mask(model, es))
    w = v + u * e[0]
    rolled = np.asarray(rev.next_visited(visited, w, jnp.asarray(True)))
    np.testing.assert_array_equal(rolled, np.concatenate([visited[1:], w[None]]))
    np.testing.assert_array_equal(rev.next_visited(visited, w, jnp.asarray(False)), visited)
    with pytest.raises(ValueError, match="mask_revisit"):
        env.with_settings(mask_revisit=-1)
    with pytest.raises(ValueError, match="change the fixed data"):
        env.with_settings(task="UR5")


def test_prior_through_step(env, jitted, first_state, prior_env):
    """With prior=True, step moves the tube the prior allows: before generation 3 an
    endoscope bend moves the robot exactly as the sheath's same bend does without the
    prior, and from generation 3 a sheath insertion as an endoscope extension."""
    step_prior = prior_env[1]
    s0 = first_state
    deep = s0.replace(pipeline_state=s0.pipeline_state.replace(k=jnp.int32(3)))
    for state, asked, allowed in ((s0, 8, 2), (deep, 0, 6)):
        got = step_prior(state, jnp.int32(asked)).pipeline_state
        want = jitted[1](state, jnp.int32(allowed)).pipeline_state
        # The same solve (to float rounding of a separately compiled program): within 1 um.
        np.testing.assert_allclose(np.asarray(got.robot.nodes), np.asarray(want.robot.nodes),
                                   rtol=0, atol=1e-6)
        assert int(got.last_action) == allowed
        # Without the prior the asked action moves the robot otherwise.
        plain = jitted[1](state, jnp.int32(asked)).pipeline_state
        assert np.abs(np.asarray(plain.robot.nodes) - np.asarray(want.robot.nodes)).max() > 1e-4


def test_prior_maps_actions_to_the_allowed_tube(env, first_state):
    es = first_state.pipeline_state
    assert int(env.apply_prior(es, jnp.int32(8))) == 2  # endoscope bend -> sheath bend at gen 0
    deep = es.replace(k=jnp.int32(3))
    assert int(env.apply_prior(deep, jnp.int32(0))) == 6
    assert np.asarray(env.allowed_actions(es)).tolist() == [True] * 6 + [False] * 6


def test_observed_action_mask(env, jitted, first_state, prior_env):
    """The observation's ``action_mask`` is ``physics.action_moves`` of the state's
    actuation, and under the prior the mapped action's. Retracting the sheath from
    its 20 mm start to its 10 mm minimum takes four steps (the fourth moves 1 mm,
    a third of a step); after them retracting is spent."""
    from jaxbroncho.physics import action_moves

    rc = env.robot_config
    assert rc.insertion_init - 4 * rc.step_translation < rc.insertion_min
    assert rc.insertion_init - 3 * rc.step_translation > rc.insertion_min
    s = first_state
    assert np.asarray(s.obs["action_mask"]).dtype == bool
    assert np.asarray(s.obs["action_mask"]).all()  # the start is inside every limit
    masks = []
    for _ in range(4):
        s = jitted[1](s, jnp.int32(1))
        masks.append(np.asarray(s.obs["action_mask"]))
    assert all(m.all() for m in masks[:3])
    assert np.flatnonzero(~masks[3]).tolist() == [1]
    es = s.pipeline_state
    model = env.robot_model(es.stiffness)
    # The observed actuation: the insertion at its minimum reads -1, and every
    # value is the actuation scaled from [act_lo, act_hi] onto [-1, 1].
    act, lo, hi = (np.asarray(v, np.float64) for v in
                   (es.robot.actuation.vector, model.act_lo, model.act_hi))
    np.testing.assert_allclose(np.asarray(s.obs["actuation"]), 2 * (act - lo) / (hi - lo) - 1,
                               atol=1e-6)
    assert float(s.obs["actuation"][0]) == pytest.approx(-1.0, abs=1e-6)
    np.testing.assert_array_equal(masks[3], np.asarray(action_moves(model, es.robot.actuation)))
    # Under the prior, before generation 3 the endoscope's retraction (7) is the
    # sheath's (1), spent too; from generation 3 the sheath's (1) is the endoscope's (7).
    prior = prior_env[0]
    assert np.flatnonzero(~np.asarray(prior.action_mask(model, es))).tolist() == [1, 7]
    deep = es.replace(k=jnp.int32(3))
    assert np.asarray(prior.action_mask(model, deep)).all()


def test_endo_lead_leaves_the_endoscope_extension_out_before_generation_3(env, first_state):
    """With ``endo_lead`` the mask leaves out extending the endoscope (6) once it leads
    the sheath by that much past its initial extension, only before generation 3; the
    sheath's insertion (0) stays in."""
    lead = env.with_settings(endo_lead=0.03)
    es = first_state.pipeline_state
    model = env.robot_model(es.stiffness)
    act = es.robot.actuation

    @jax.jit  # one compilation for the seven masks below, not each one op by op
    def lead_mask(extension, k):
        return lead.action_mask(model, es.replace(k=k, robot=es.robot.replace(
            actuation=act.replace(extension=env.robot_config.extension_init + extension))))

    def mask(extension, k):
        return np.asarray(lead_mask(jnp.float32(extension), jnp.int32(k)))

    assert mask(0.029, 0)[6] and mask(0.029, 2)[6]
    assert not mask(0.030, 0)[6] and not mask(0.05, 2)[6] and mask(0.05, 2)[0]
    assert mask(0.05, 3)[6]  # from generation 3 the endoscope leads
    assert np.asarray(env.action_mask(model, es.replace(robot=es.robot.replace(
        actuation=act.replace(extension=jnp.float32(0.05)))))).all()  # off by default
    with pytest.raises(ValueError, match="endo_lead"):
        EnvConfig(endo_lead=-0.01)


def test_restart_keeps_the_robot_and_starts_the_counters_afresh(env, jitted, first_state):
    """``restart``: a running state as a new episode's first (robot, frames, branch
    kept; actions, travel, forces, exit and reward zeroed; ``restarted`` in the
    state and the metrics), and ``path_branch`` reads the branch."""
    s = first_state
    for _ in range(3):
        s = jitted[1](s, jnp.int32(0))
    r = env.restart(s)
    es, rs = s.pipeline_state, r.pipeline_state
    np.testing.assert_array_equal(np.asarray(rs.robot.nodes), np.asarray(es.robot.nodes))
    np.testing.assert_array_equal(np.asarray(r.obs["pixels/frames"]),
                                  np.asarray(s.obs["pixels/frames"]))
    assert int(es.steps) == 3 and int(rs.steps) == 0
    assert float(es.travel) > 0 and float(rs.travel) == 0.0 and float(rs.force_sum) == 0.0
    assert int(rs.k) == int(es.k) and int(rs.last_action) == -1
    assert float(r.reward) == 0.0 and float(r.done) == 0.0
    assert bool(rs.restarted) and not bool(es.restarted)
    assert float(r.metrics["episode/restarted"]) == 1.0
    assert float(s.metrics["episode/restarted"]) == 0.0
    assert int(env.path_branch(r)) == int(es.k)


def test_random_target_mode(small_airway_env, env):
    cfg = EnvConfig(task="random", random_generations=(2, 4), image_size=16, n_backbone=8)
    branches = target_branches(small_airway_env, cfg)
    assert len(branches) > 10
    renv = BronchoEnv(cfg, airway=small_airway_env, robot=env.robot_config, camera=env.camera)
    # The draw reset makes (BronchoEnv.draw_task), over 20 keys: many targets, all
    # in the generations asked for (a path to generation g has g + 1 branches).
    draws = np.asarray(jax.jit(jax.vmap(renv.draw_task))(jax.random.split(jax.random.PRNGKey(0),
                                                                            20)))
    assert len(set(draws.tolist())) > 5
    generations = np.asarray(renv.tasks.num)[draws] - 1
    assert generations.min() >= 2 and generations.max() <= 4
    with pytest.raises(ValueError, match="random_generations"):
        EnvConfig(task="random", random_generations=(5, 2))


def test_bad_config_values():
    for kw, field in (
        (dict(task="XX9"), "task"),
        (dict(case="nope"), "case"),
        (dict(force_exit=-1.0), "force_exit"),
        (dict(max_actions=0), "max_actions"),
        (dict(image_size=3), "image_size"),
        (dict(anatomies=0), "anatomies"),
        (dict(anatomies=2.0), "anatomies"),
        (dict(insertion_jitter=-1e-3), "insertion_jitter"),
        (dict(insertion_jitter=0.02), "insertion_jitter"),
        (dict(bend_jitter=0.6), "bend_jitter"),
        (dict(bend_jitter=float("nan")), "bend_jitter"),
        (dict(bend_jitter=True), "bend_jitter"),
    ):
        with pytest.raises(ValueError, match=field):
            EnvConfig(**kw)


def test_gymnasium_adapter(env, jitted, first_state):
    """The Gymnasium adapter over ``ResampleAutoReset``, with the reset jitters on
    so that a replayed start could be told from a fresh draw."""
    from jaxbroncho.env.gym import BronchoVectorEnv

    jit_env = env.with_settings(insertion_jitter=3e-3, bend_jitter=0.05, stiffness_jitter=0.1)
    venv = BronchoVectorEnv(jit_env, num_envs=2, seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.array([0, 0]))
    other, _ = venv.reset(seed=1)
    obs, _ = venv.reset(seed=0)
    again, _ = venv.reset(seed=0)
    np.testing.assert_array_equal(obs["proprio"], again["proprio"])  # reset(seed) repeats
    assert not np.allclose(obs["actuation"], other["actuation"])  # another seed, other draws
    assert not np.allclose(obs["actuation"][0], obs["actuation"][1])
    assert venv.single_observation_space["frames"].contains(obs["frames"][0])
    assert venv.single_observation_space["action_mask"].contains(obs["action_mask"][0])
    assert venv.single_observation_space["actuation"].contains(obs["actuation"][0])
    # Env 0 one action before the limit: this step truncates it. Env 1 held to the
    # LUL path's branch 3 (2.2 rad from the trachea, as in
    # test_terminal_exit_on_the_last_step_is_a_termination): the angle exit
    # terminates it. Same-step auto-reset: both return their next episode's first
    # observation, with the finished episodes' last ones and metrics in infos.
    st = venv._state
    ps = st.pipeline_state
    venv._state = st.replace(pipeline_state=ps.replace(
        steps=ps.steps.at[0].set(env.config.max_actions - 1), k=ps.k.at[1].set(3)))
    before = venv._state
    obs, rew, term, trunc, infos = venv.step(np.array([0, 0]))
    assert obs["proprio"].shape == (2, 24) and rew.shape == (2,)
    assert term.dtype == bool and trunc.dtype == bool
    assert trunc.tolist() == [True, False] and term.tolist() == [False, True]
    assert infos["_final_obs"].tolist() == [True, True]
    assert infos["metrics"]["episode/actions"].tolist() == [env.config.max_actions, 1]
    fresh, last = obs["frames"][0], infos["final_obs"]["frames"][0]
    np.testing.assert_array_equal(fresh[0], fresh[2])  # a reset repeats its first frame
    assert not np.array_equal(last[1], last[2])  # the finished episode had moved
    # A fresh draw, not a replay of the first start (the reset key is split on).
    act0 = np.asarray(jit_env.model.act_init)
    for i in (0, 1):
        assert not np.allclose(obs["actuation"][i], again["actuation"][i])
        assert np.all(np.abs(obs["actuation"][i] - act0)[[1, 2, 4, 5]] <= 0.05 + 1e-6)
    after = venv._state
    # Truncated again at once: the next auto-reset draws again (a key that was not
    # advanced would give env 0 the same start twice).
    venv._state = after.replace(pipeline_state=after.pipeline_state.replace(
        steps=after.pipeline_state.steps.at[0].set(env.config.max_actions - 1)))
    nxt, _, _, trunc2, _ = venv.step(np.array([0, 0]))
    assert trunc2[0] and not np.allclose(nxt["actuation"][0], obs["actuation"][0])
    # The finished episode's last observation and metrics are those of a plain step
    # of env 0's state (the unwrapped env, one robot: another program, so to rounding).
    plain = first_state.replace(
        pipeline_state=jax.tree.map(lambda x: x[0], before.pipeline_state),
        obs=jax.tree.map(lambda x: x[0], before.obs),
        metrics=jax.tree.map(lambda x: x[0], before.metrics),
        info={k: jax.tree.map(lambda x: x[0], before.info[k]) for k in first_state.info})
    ref = jitted[1](plain, jnp.int32(0))
    np.testing.assert_allclose(infos["final_obs"]["proprio"][0], np.asarray(ref.obs["proprio"]),
                               atol=1e-4)
    np.testing.assert_allclose(infos["final_obs"]["frames"][0],
                               np.asarray(ref.obs["pixels/frames"]), atol=2e-2)
    for k, v in ref.metrics.items():
        np.testing.assert_allclose(infos["metrics"][k][0], np.asarray(v), rtol=1e-3, atol=1e-4,
                                   err_msg=k)
    with pytest.raises(ValueError, match="actions"):
        venv.step(np.array([0, 12]))


def test_brax_wrappers_over_two_anatomies(small_airway_env, env):
    """Brax's Vmap, Episode and AutoReset wrappers over two trees side by side: resets
    draw both, each episode starts at its own (shifted) entry and sees its own walls,
    the robot steps in either, and episodes end (truncated) and restart. (One batched
    reset and step, compiled once for both checks.)"""
    second = build_airway(anatomy_configs(small_airway_env.config, 2)[1])
    assert second.config.seed == small_airway_env.config.seed + 1
    both = BronchoEnv(env.config.replace(anatomies=2), airways=[small_airway_env, second],
                      robot=env.robot_config, camera=env.camera)
    assert both.shifts.shape == (2, 3) and both.shifts[1][0] > 0.1
    wrapped = AutoResetWrapper(EpisodeWrapper(VmapWrapper(both), episode_length=3,
                                              action_repeat=1))
    reset, step = jax.jit(wrapped.reset), jax.jit(wrapped.step)
    s = reset(jax.random.split(jax.random.PRNGKey(3), 8))
    anatomy = np.asarray(s.metrics["episode/anatomy"]).astype(int)
    assert set(anatomy) == {0, 1}
    airways = (small_airway_env, second)
    first = np.asarray(s.pipeline_state.robot.nodes)
    for i, k in enumerate(anatomy):
        np.testing.assert_allclose(first[i, 0], np.asarray(airways[k].entry) + both.shifts[k],
                                   atol=1e-6)
    # Backbone coordinates are relative to each episode's own entry.
    np.testing.assert_allclose(np.asarray(s.obs["proprio"])[:, :3], 0.0, atol=1e-5)
    assert np.all(np.asarray(s.obs["pixels/frames"]).max(axis=(1, 2, 3, 4)) > 0)
    out = step(s, jnp.zeros(8, jnp.int32))  # insert the sheath 3 mm
    tips = np.asarray(out.pipeline_state.robot.nodes)[:, -1]
    np.testing.assert_allclose(np.linalg.norm(tips - first[:, -1], axis=-1), 3e-3, rtol=0.1)
    assert np.all(np.asarray(out.done) == 0.0)
    assert np.all(np.asarray(out.pipeline_state.robot.penetration) < 1e-4)
    for _ in range(2):
        out = step(out, jnp.zeros(8, jnp.int32))
    assert np.all(np.asarray(out.done) == 1) and np.all(np.asarray(out.info["truncation"]) == 1)
    # Auto-reset restored the first pipeline state.
    np.testing.assert_allclose(np.asarray(out.pipeline_state.robot.nodes), first, atol=1e-7)
