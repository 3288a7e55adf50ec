"""The O(N) chain solve of the Newton system against dense LU, and the LAPACK-free step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbroncho.physics import RobotConfig, init_state, make_model, newton, rod, solve, step

ENTRY = jnp.zeros(3)
DOWN = jnp.asarray([0.0, 0.0, -1.0])
TINY = RobotConfig(n_sheath=8, n_endo=4)


def _random_chain(key, n=16, r=9):
    """A chain whose dense matrix has condition ~10-100 (diagonal blocks ~r, generators ~0.5)."""
    ks = jax.random.split(key, 6)
    gn = 0.5 * jax.random.normal(ks[0], (n, 2, 2)) + r * jnp.eye(2)
    geo = 0.5 * jax.random.normal(ks[1], (n, 2, 2))
    gens = [0.5 * jax.random.normal(k, (n, r, 2)) for k in ks[2:]]
    return newton.Chain(gn, geo, *gens)


def _rel(a, b):
    return float(jnp.max(jnp.linalg.norm((a - b).reshape(a.shape[0], -1), axis=1)
                         / jnp.linalg.norm(b.reshape(b.shape[0], -1), axis=1)))


def test_chain_solve_matches_dense_on_random_generators():
    keys = jax.random.split(jax.random.PRNGKey(0), 64)
    chains = jax.vmap(_random_chain)(keys)
    b = jax.random.normal(jax.random.PRNGKey(1), (64, 16, 2))
    for mu in (0.0, 1e-2, 1.0):
        mats = jax.jit(jax.vmap(lambda c, mu=mu: c.damped(mu)))(chains)
        dense = jax.jit(jax.vmap(jnp.linalg.solve))(mats, b.reshape(64, -1)).reshape(b.shape)
        fast = jax.jit(jax.vmap(lambda c, v, mu=mu: c.solve(mu, v)))(chains, b)
        assert _rel(fast, dense) < 1e-5
        prod = jax.jit(jax.vmap(lambda c, v, mu=mu: c.matvec(mu, v)))(chains, b)
        np.testing.assert_allclose(np.asarray(prod).reshape(64, -1),
                                   np.einsum("bij,bj->bi", np.asarray(mats),
                                             np.asarray(b).reshape(64, -1)), rtol=0, atol=1e-4)
    # Without refinement, in float64, the elimination alone is exact to rounding.
    with jax.enable_x64(True):
        c64 = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64), chains)
        b64 = b.astype(jnp.float64)
        mats = jax.vmap(lambda c: c.damped(1e-2))(c64)
        dense = np.linalg.solve(np.asarray(mats), np.asarray(b64).reshape(64, -1, 1))
        fast = jax.jit(jax.vmap(lambda c, v: c.solve(1e-2, v, refine=0)))(c64, b64)
        assert _rel(fast, jnp.asarray(dense.reshape(b.shape))) < 1e-12


def test_a_singular_pivot_gives_nonfinite_output():
    ch = _random_chain(jax.random.PRNGKey(2), n=4)
    zero = jnp.zeros_like(ch.up_l)
    ch = ch.replace(gn=jnp.zeros_like(ch.gn), geo=jnp.zeros_like(ch.geo), up_l=zero, lo_l=zero)
    x = jax.jit(lambda c: c.solve(0.0, jnp.ones((4, 2))))(ch)
    assert not bool(jnp.all(jnp.isfinite(x)))


def test_chain_solve_matches_dense_on_real_jacobians(tube):
    """Damped Jacobians of a robot leaning on the tube wall, jitted under vmap.

    The shape reached after bending into the wall (as ``test_contact_straight_tube``,
    so the step's compilation is shared), and three random shapes 0.02 rad around it.
    """
    model = make_model(TINY)
    s = jax.jit(init_state)(model, tube, ENTRY, DOWN)
    f = jax.jit(step)
    for a in [0] * 15 + [2] * 6:
        s = f(model, tube, s, a, ENTRY, DOWN)
    prob = newton.Problem(model, tube, ENTRY, rod.base_frame(DOWN), jnp.asarray([1e-3, 0, 0]))
    lay = rod.layout(model, s.actuation)
    offsets = 0.02 * jax.random.normal(jax.random.PRNGKey(3), (4,) + s.theta.shape)
    thetas = s.theta + offsets.at[0].set(0.0)

    def system(theta):
        ev = prob.eval(theta, lay)
        ch = newton.jacobian(lay, ev.kin, ev.phi > 0.0, ev.phi, ev.normal, (ev.dn, ev.dphi),
                             ev.w, model.contact_stiffness)
        return ch, -ev.r, jnp.sum(ev.phi > 0.0)

    chains, rhs, touching = jax.jit(jax.vmap(system))(thetas)
    assert int(jnp.min(touching)) > 0
    for mu in (newton.MU_MIN, newton.MU_START):
        mats = jax.jit(jax.vmap(lambda c, mu=mu: c.damped(mu)))(chains)
        dense = jax.jit(jax.vmap(jnp.linalg.solve))(mats, rhs.reshape(4, -1)).reshape(rhs.shape)
        b = np.asarray(rhs, np.float64).reshape(4, -1)
        # Refined once (as the implicit gradient's solve refines) and as a Newton
        # direction is solved (newton.DIRECTION_REFINE, unrefined: 1.4e-6 measured).
        for refine in (1, newton.DIRECTION_REFINE):
            fast = jax.jit(jax.vmap(lambda c, v, mu=mu, n=refine: c.solve(mu, v, refine=n)))(
                chains, rhs)
            assert _rel(fast, dense) < 1e-3
            res = np.einsum("bij,bj->bi", np.asarray(mats, np.float64),
                            np.asarray(fast, np.float64).reshape(4, -1)) - b
            assert np.max(np.linalg.norm(res, axis=1) / np.linalg.norm(b, axis=1)) < 1e-4


def _lapack_calls(text):
    return sorted({line.strip() for line in text.splitlines()
                   if "custom_call" in line and "lapack" in line.lower()})


@pytest.mark.parametrize("batch", [2, 64])  # the plain vmapped loop and the compacted tail
def test_the_batched_solve_calls_no_lapack(tube, batch):
    """jit(vmap(solve)) lowers to no LAPACK custom call (they deadlock XLA's thread pool)."""
    model = make_model(TINY)
    s0 = jax.jit(init_state)(model, tube, ENTRY, DOWN)
    states = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), s0)
    fwd = jax.vmap(solve, in_axes=(None, None, 0, None, None))
    # The check sees LAPACK where there is some: a dense batched solve lowers to getrf.
    assert _lapack_calls(jax.jit(jax.vmap(jnp.linalg.solve)).lower(jnp.ones((batch, 2, 2)),
                                                         jnp.ones((batch, 2))).as_text())
    text = jax.jit(fwd).lower(model, tube, states, ENTRY, DOWN).as_text()
    assert not _lapack_calls(text), _lapack_calls(text)
    if batch == 2:  # the implicit derivative too (the chain in custom_root's tangent solve)
        def tip_x(bend):
            act = s0.actuation.replace(sheath_bend=jnp.stack([bend, 0.0]))
            return solve(model, tube, s0.replace(actuation=act), ENTRY, DOWN).nodes[-1, 0]

        text = jax.jit(jax.vmap(jax.grad(tip_x))).lower(jnp.zeros(batch)).as_text()
        assert not _lapack_calls(text), _lapack_calls(text)
