"""Tests of the robot mechanics: analytic cases, contact, jit/vmap/grad, limits, NaN guard."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbroncho.physics import (
    ACTION_NAMES,
    Actuation,
    RobotConfig,
    action_moves,
    apply_action,
    apply_actuation,
    backbone,
    contact_force_max,
    init_state,
    make_model,
    solve,
    step,
    step_units,
    tip_pose,
    validate,
)

ENTRY = jnp.zeros(3)
DOWN = jnp.asarray([0.0, 0.0, -1.0])
TINY = RobotConfig(n_sheath=8, n_endo=4)
NO_LOAD = jnp.zeros(3)  # N: solve's tip force, always passed, so that every call shares one program


def _act(ins, sb, ext, eb):
    """An ``Actuation`` of float32 arrays (not weakly typed, so a state holding it has the
    types ``apply_actuation`` gives and shares its compiled programs)."""
    f = jnp.float32
    return Actuation(jnp.asarray(ins, f), jnp.asarray(sb, f), jnp.asarray(ext, f),
                     jnp.asarray(eb, f))


def test_config_validation():
    with pytest.raises(ValueError, match="sheath_E"):
        RobotConfig(sheath_E=-1.0)
    with pytest.raises(ValueError, match="endo_diameter"):
        RobotConfig(endo_diameter=5e-3)
    with pytest.raises(ValueError, match="n_endo"):
        RobotConfig(n_endo=0)


def test_analytic_cases():
    assert validate.arc_case() < 0.01
    assert validate.cantilever_case() < 0.01
    assert validate.large_deflection_case() < 0.03


def test_action_order_and_limits(free):
    model = make_model(TINY)
    s = jax.jit(init_state)(model, free, ENTRY, DOWN)
    assert len(ACTION_NAMES) == 12
    v0 = np.asarray(s.actuation.vector)
    for a, (slot, sign) in enumerate([(0, 1), (0, -1), (1, 1), (1, -1), (2, 1), (2, -1)] * 2):
        slot += 3 * (a // 6)
        v = np.asarray(apply_action(model, s, a).actuation.vector)
        size = TINY.step_translation if slot % 3 == 0 else TINY.step_bend
        expect = np.clip(v0[slot] + sign * size, np.asarray(model.act_lo)[slot],
                         np.asarray(model.act_hi)[slot])
        assert v[slot] == pytest.approx(expect, abs=1e-7)
    with pytest.raises(ValueError, match="action"):
        apply_action(model, s, 12)
    with pytest.raises(ValueError, match="insertion"):
        apply_actuation(model, s, _act(1.0, [0, 0], 0.01, [0, 0]))
    # Inside jit: clipped and flagged.
    s2 = jax.jit(apply_actuation)(model, s, _act(1.0, [3.0, 0.0], 0.01, [0, 0]))
    assert bool(s2.clipped)
    assert float(s2.actuation.insertion) == pytest.approx(TINY.insertion_max)
    assert float(jnp.linalg.norm(s2.actuation.sheath_bend)) == pytest.approx(TINY.sheath_bend_max)
    # Retracting at the minimum is a clipped no-op.
    s3 = jax.jit(apply_action)(model, s.replace(actuation=_act(TINY.insertion_min, [0, 0], 0.01,
                                                                [0, 0])), 1)
    assert bool(s3.clipped)


def test_action_moves_marks_the_actions_spent_at_a_limit(free):
    """``action_moves`` by hand at three actuations, and cross-checked with what
    ``apply_action`` does: an action is spent exactly when it moves the
    actuation by less than a quarter of its step."""
    model = make_model(TINY)
    v0 = np.asarray(model.act_init, np.float32)

    def moves(v):
        return np.asarray(action_moves(model, Actuation.from_vector(jnp.asarray(v))))

    assert moves(v0).all()  # the start is inside every limit
    t, b = TINY.step_translation, TINY.step_bend  # slots: insertion, 2 bends, x 2 tubes
    np.testing.assert_allclose(np.asarray(step_units(model)), [t, b, b, t, b, b], rtol=1e-6)
    # Fully inserted, the endoscope fully retracted: insert (0) and retract (7) spent.
    v = v0.copy()
    v[0], v[3] = TINY.insertion_max, TINY.extension_min
    assert np.flatnonzero(~moves(v)).tolist() == [0, 7]
    # Less than a quarter step below the maximum is spent; half a step is not.
    v[3] = v0[3]
    v[0] = TINY.insertion_max - 0.2 * TINY.step_translation
    assert not moves(v)[0]
    v[0] = TINY.insertion_max - 0.5 * TINY.step_translation
    assert moves(v)[0]
    # Sheath bent to its disc's edge along +x: bending on in +x (2) is spent, back (3)
    # and across (4, 5: the bend turns along the edge) are not.
    v = v0.copy()
    v[1] = TINY.sheath_bend_max
    m = moves(v)
    assert not m[2] and m[3] and m[4] and m[5]
    s = jax.jit(init_state)(model, free, ENTRY, DOWN)  # as in the test above
    s = s.replace(actuation=Actuation.from_vector(jnp.asarray(v)))
    for a in range(12):
        moved = np.abs(np.asarray(apply_action(model, s, a).actuation.vector) - v)
        step = TINY.step_translation if a % 6 < 2 else TINY.step_bend
        assert (np.linalg.norm(moved) >= 0.25 * step) == m[a], a


def test_tip_pose_backbone_and_bend_direction(free):
    model = make_model(TINY)
    s = jax.jit(init_state)(model, free, ENTRY, DOWN)
    s = jax.jit(solve)(model, free, apply_actuation(model, s, _act(0.06, [0, 0], 0.03, [0.8, 0])),
                       ENTRY, DOWN, NO_LOAD)
    pos, rot = tip_pose(model, s)
    assert bool(s.converged)
    assert float(pos[0]) > 0.0  # +xOz bend turns the tip towards local (= world) +x
    np.testing.assert_allclose(np.asarray(rot.T @ rot), np.eye(3), atol=1e-5)
    bb = backbone(model, s, 10)
    assert bb.shape == (10, 3)
    np.testing.assert_allclose(np.asarray(bb[0]), 0.0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(bb[-1]), np.asarray(pos), atol=1e-6)


def test_contact_straight_tube(tube):
    """A bent tip pushed into a straight tube leans on the wall, without deep penetration."""
    model = make_model(TINY)
    s = jax.jit(init_state)(model, tube, ENTRY, DOWN)
    f = jax.jit(step)
    for a in [0] * 15 + [2] * 6:
        s = f(model, tube, s, a, ENTRY, DOWN)
    assert bool(s.converged) and not bool(s.nonfinite)
    assert float(contact_force_max(s)) > 0.0
    assert float(s.penetration) < 0.5e-3
    assert float(jnp.max(jnp.linalg.norm(s.nodes[:, :2], axis=1))) < 5e-3


def test_jacobian_matches_autodiff(tube):
    """The analytic chain Jacobian (contact, bending, geometric) is jacfwd of the residual."""
    from jaxbroncho.physics import newton, rod

    model = make_model(TINY)
    s = jax.jit(init_state)(model, tube, ENTRY, DOWN)
    f = jax.jit(step)
    for a in [0] * 15 + [2] * 6:
        s = f(model, tube, s, a, ENTRY, DOWN)
    assert float(contact_force_max(s)) > 0.0
    prob = newton.Problem(model, tube, ENTRY, rod.base_frame(DOWN), jnp.asarray([1e-3, 0, 0]))
    lay = rod.layout(model, s.actuation)
    # At the shape found, with a small tip load on top. (0.01 rad off it the
    # closed-form geometric part is off by 4e-4 of the largest entry.)
    theta = s.theta

    def both(theta):
        ev = prob.eval(theta, lay)
        ch = newton.jacobian(lay, ev.kin, ev.phi > 0.0, ev.phi, ev.normal, (ev.dn, ev.dphi),
                             ev.w, model.contact_stiffness)
        auto = jax.jacfwd(lambda t: prob.eval(t, lay).r)(theta).reshape(ch.matrix().shape)
        return ch.matrix(), auto, jnp.sum(ev.phi > 0.0)

    mat, auto, touching = jax.jit(both)(theta)
    assert int(touching) > 0
    np.testing.assert_allclose(np.asarray(mat), np.asarray(auto),
                               atol=5e-5 * float(jnp.max(jnp.abs(auto))))


def test_contact_around_bend(bent):
    """Inserted past the bend, the rod follows the tube (tip moves towards +x)."""
    model = make_model(TINY)
    s = jax.jit(init_state)(model, bent, ENTRY, DOWN)
    f = jax.jit(step)
    for _ in range(30):
        s = f(model, bent, s, 6 if float(s.actuation.extension) < 0.02 else 0, ENTRY, DOWN)
    assert bool(s.converged)
    assert float(s.penetration) < 0.5e-3
    assert float(s.nodes[-1, 0]) > 5e-3


def test_vmap_and_warm_start(tube):
    model = make_model(TINY)
    s0 = jax.jit(init_state)(model, tube, ENTRY, DOWN)
    # 8 robots: test_batched_search_agrees_with_plain_vmap steps the same program.
    batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (8,) + x.shape), s0)
    f = jax.jit(jax.vmap(step, in_axes=(None, None, 0, 0, None, None)))
    out = f(model, tube, batch, jnp.asarray([0, 2, 6, 10, 1, 3, 7, 11]), ENTRY, DOWN)
    single = jax.jit(step)(model, tube, s0, 2, ENTRY, DOWN)
    np.testing.assert_allclose(np.asarray(out.nodes[1]), np.asarray(single.nodes), atol=1e-6)
    # Re-solving an equilibrium from itself takes no Newton iteration.
    again = jax.jit(solve)(model, tube, single, ENTRY, DOWN, NO_LOAD)
    assert int(again.iterations) == 0


def test_grad_matches_finite_differences(free):
    model = make_model(TINY)
    s0 = jax.jit(init_state)(model, free, ENTRY, DOWN)
    load = jnp.asarray([0.0, 5e-3, 0.0])

    def commanded(bend):
        return s0.replace(actuation=_act(0.05, [bend, 0.1], 0.02, [0.3, 0.0]))

    def tip_x(bend):
        return solve(model, free, commanded(bend), ENTRY, DOWN, load).nodes[-1, 0]

    g = jax.jit(jax.grad(tip_x))(0.4)
    h = 1e-3
    # The differences from the one jitted solve the other tests share.
    tip = [jax.jit(solve)(model, free, commanded(b), ENTRY, DOWN, load).nodes[-1, 0]
           for b in (0.4 + h, 0.4 - h)]
    fd = (tip[0] - tip[1]) / (2 * h)
    assert float(g) == pytest.approx(float(fd), rel=2e-3)


def test_nonfinite_solve_is_rejected(tube):
    model = make_model(TINY)
    s = jax.jit(init_state)(model, tube, ENTRY, DOWN)
    bad = s.replace(actuation=_act(0.05, [0, 0], 0.01, [0, 0]))
    out = jax.jit(solve)(model, tube, bad, ENTRY, DOWN, jnp.asarray([jnp.nan, 0.0, 0.0]))
    assert bool(out.nonfinite) and not bool(out.converged)
    np.testing.assert_array_equal(np.asarray(out.nodes), np.asarray(s.nodes))
    np.testing.assert_array_equal(np.asarray(out.actuation.vector),
                                  np.asarray(s.actuation.vector))
    assert np.all(np.isfinite(np.asarray(out.theta)))


def test_actuators_stall_at_the_force_limit(tube):
    """Bending hard against the wall stalls the tendons below ``force_limit``."""
    cfg = RobotConfig(n_sheath=8, n_endo=4, force_limit=1.0)
    model = make_model(cfg)
    s = jax.jit(init_state)(model, tube, ENTRY, DOWN)
    f = jax.jit(step)
    for a in [0] * 15 + [2] * 6:
        s = f(model, tube, s, a, ENTRY, DOWN)
        assert bool(s.converged)
        assert float(contact_force_max(s)) <= cfg.force_limit * (1 + 1e-3)
    assert bool(s.stalled)
    # The bend reached stays below the command of 6 x 0.2 rad.
    assert float(s.actuation.sheath_bend[0]) < 6 * cfg.step_bend - 1e-3
    assert float(s.penetration) < 0.5e-3


def test_a_slow_solve_is_no_stall(tube):
    """A command Newton needs many iterations for is not cut back.

    With ``trial_iters=1`` the old search cut back every command not solved
    in one iteration; bending the sheath into the tube's wall needs several,
    and stays whole as long as the converged force is under the limit.
    """
    cfg = RobotConfig(n_sheath=8, n_endo=4, trial_iters=1, force_limit=50.0)
    model = make_model(cfg)
    s = jax.jit(init_state)(model, tube, ENTRY, DOWN)
    f = jax.jit(step)
    for a in [0] * 15:
        s = f(model, tube, s, a, ENTRY, DOWN)
    for _ in range(4):  # bend the sheath towards the wall
        s = f(model, tube, s, 2, ENTRY, DOWN)
        assert bool(s.converged) and not bool(s.stalled)
    assert int(s.iterations) > 1
    assert float(s.actuation.sheath_bend[0]) == pytest.approx(4 * cfg.step_bend, rel=1e-5)
    assert float(contact_force_max(s)) > 0.0


def test_contact_field_matches_the_stencil(tube):
    """One read of the baked field gives the stencil's depth and normal, with exact derivatives."""
    from jaxbroncho.physics.wall import contact_field, field_depth_and_normal, wall_depth_and_normal

    field = contact_field(tube)
    rng = np.random.default_rng(0)
    r = rng.uniform(2.5e-3, 5.5e-3, 200)
    a = rng.uniform(0, 2 * np.pi, 200)
    p = jnp.asarray(np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-0.1, -0.02, 200)], 1),
                    jnp.float32)
    d0, n0, _, _ = jax.jit(jax.vmap(lambda q: wall_depth_and_normal(tube, q)))(p)
    d1, n1, dn1, dd1 = jax.jit(jax.vmap(lambda q: field_depth_and_normal(field, q)))(p)
    # Against the exact cylinder (the field's lattice is 1 mm here) and the stencil.
    radial = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)
    np.testing.assert_allclose(np.asarray(d1), r - 5e-3, atol=5e-5)
    np.testing.assert_allclose(np.asarray(n1), radial, atol=0.05)
    np.testing.assert_allclose(np.asarray(d1), np.asarray(d0), atol=5e-5)
    jn = jax.jit(jax.vmap(jax.jacfwd(lambda q: field_depth_and_normal(field, q)[1])))(p)
    jd = jax.jit(jax.vmap(jax.grad(lambda q: field_depth_and_normal(field, q)[0])))(p)
    np.testing.assert_allclose(np.asarray(dn1), np.asarray(jn), atol=1e-3)
    np.testing.assert_allclose(np.asarray(dd1), np.asarray(jd), atol=1e-4)


def test_contact_through_the_field(tube):
    """Stepping against the baked field: jit, vmap and grad, as against the grid."""
    from jaxbroncho.physics import contact_field

    field = contact_field(tube)
    model = make_model(TINY)
    s0 = jax.jit(init_state)(model, field, ENTRY, DOWN)
    batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (2,) + x.shape), s0)
    f = jax.jit(jax.vmap(step, in_axes=(None, None, 0, 0, None, None)))
    for a in [0] * 15 + [2] * 6:
        batch = f(model, field, batch, jnp.asarray([a, 0]), ENTRY, DOWN)
    assert bool(jnp.all(batch.converged)) and float(jnp.max(batch.contact_force[0])) > 0.0
    assert float(jnp.max(batch.penetration)) < 0.5e-3
    s = jax.tree_util.tree_map(lambda x: x[0], batch)

    def tip_x(bend):
        act = s.actuation.replace(sheath_bend=jnp.asarray([bend, 0.0]))
        return solve(model, field, s.replace(actuation=act), ENTRY, DOWN).nodes[-1, 0]

    b = s.actuation.sheath_bend[0]
    g = jax.jit(jax.grad(tip_x))(b)
    h = 1e-3
    fd = (jax.jit(tip_x)(b + h) - jax.jit(tip_x)(b - h)) / (2 * h)
    assert float(g) == pytest.approx(float(fd), rel=2e-2, abs=1e-4)


def _assert_same_equilibrium(model, grid, batch, ref, other):
    """Two searches' shapes are one equilibrium up to their residuals.

    Both residuals are under the tolerance (up to ~3e-5 N m here), and the
    softest joint (~0.08 N m/rad) lets a shape move by 1e-3 rad within it: a
    lane that rounds one more Newton iteration out of the same start ends up
    to 8e-5 rad away. So the shape difference must be the one the residual
    difference implies, J^{-1} (r(other) - r(ref)) with J the exact Jacobian
    of the residual (``jacfwd``) at the reference shape, and both residuals
    must be within tolerance. ref, other: ``stall_search`` outputs for the
    (8,) robots of ``batch``.
    """
    from jaxbroncho.physics import newton, rod, solver

    prob = newton.Problem(model, grid, ENTRY, rod.base_frame(DOWN), jnp.zeros(3))

    def one(st, frac, a, b):  # a, b: (N, 2) rad
        lay = rod.layout(model, solver._lerp(st.solved_actuation, st.actuation, frac))

        def r(v):  # (2N,) -> (2N,) N m
            return prob.eval(v.reshape(b.shape), lay).r.reshape(-1)

        jac = jax.jacfwd(r)(b.reshape(-1))
        implied = jnp.linalg.solve(jac, r(a.reshape(-1)) - r(b.reshape(-1)))
        res = jnp.max(jnp.abs(r(a.reshape(-1))))
        return (a - b).reshape(-1), implied, res, prob.tolerance(lay, prob.eval(b, lay))

    diff, implied, res, tol = jax.jit(jax.vmap(one))(batch, ref[0], other[1], ref[1])
    # The other shape is converged too, to the rounding of one float32
    # evaluation of a shape (up to 5e-6 N m between the loop's and this one).
    assert bool(jnp.all(res <= tol + TINY.tol))
    np.testing.assert_allclose(np.asarray(diff), np.asarray(implied), atol=1e-6)


def test_batched_search_agrees_with_plain_vmap(tube, monkeypatch):
    """The compacted batch rule of the stall search gives each robot its plain result.

    Eight robots in the tube under random actions, so some need many more
    Newton iterations than others and the tail runs in buffers of 2 and 1
    lanes (several per stage), against ``vmap`` of the one-robot search, where
    every lane runs until the slowest is done. Also under ``jvp`` (the search
    carries no tangent) and with a batched model (per-env stiffness).
    """
    from jaxbroncho.physics import rod, solver

    model = make_model(TINY)
    s0 = jax.jit(init_state)(model, tube, ENTRY, DOWN)
    batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (8,) + x.shape), s0)
    # The plain batched step (below _COMPACT_MIN_BATCH): test_vmap_and_warm_start's
    # program, which the persistent cache then serves.
    f = jax.jit(jax.vmap(step, in_axes=(None, None, 0, 0, None, None)))
    acts = validate.random_actions(jax.random.PRNGKey(3), (30, 8), p_insert=0.6)
    for a in acts[:24]:
        batch = f(model, tube, batch, a, ENTRY, DOWN)
    monkeypatch.setattr(solver, "_COMPACT_MIN_BATCH", 8)  # compact this small batch too
    batch = jax.vmap(apply_action, in_axes=(None, 0, 0))(model, batch, acts[24])
    args = (tube, batch, ENTRY, rod.base_frame(DOWN), jnp.zeros(3))
    axes = (None, 0, None, None, None)
    # The rule with a shared model (the env's) is traced here, the tail compacted;
    # it is compiled and checked below with a batched model under forward mode,
    # the same rule, so that the test compiles the compacted search once.
    batched = jax.vmap(solver.stall_search, in_axes=(None,) + axes)
    assert "top_k" in str(jax.make_jaxpr(batched)(model, *args))
    plain = jax.jit(jax.vmap(solver._search_one, in_axes=(None,) + axes))(model, *args)
    assert bool(jnp.all(plain[3]))
    its = np.asarray(plain[2])
    assert its.max() > its.min() + 2  # the batch has a tail to compact
    # A batched model (per-robot stiffness, here all the same) under forward mode.
    models = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (8,) + x.shape), model)

    def search_of(bend):  # (8,) rad: the sheath's xOz bend command of each robot
        act = batch.actuation.replace(
            sheath_bend=batch.actuation.sheath_bend.at[:, 0].set(bend))
        b = batch.replace(actuation=act)
        return jax.vmap(solver.stall_search, in_axes=(0,) + axes)(models, tube, b, *args[2:])

    bend = batch.actuation.sheath_bend[:, 0]
    out, tan = jax.jit(lambda x: jax.jvp(search_of, (x,), (jnp.ones_like(x),)))(bend)
    # Same fraction and convergence; iterations and shapes to rounding (a
    # lane's arithmetic can round differently in a batch of another size, and
    # at a tolerance of 1e-5 N m that can cost one more Newton iteration).
    for i in (0, 3):
        np.testing.assert_array_equal(np.asarray(out[i]), np.asarray(plain[i]))
    assert int(jnp.max(jnp.abs(out[2] - plain[2]))) <= 1
    _assert_same_equilibrium(model, tube, batch, plain, out)
    assert float(jnp.max(jnp.abs(tan[1]))) == 0.0
