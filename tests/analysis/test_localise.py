"""Tests of localisation by differentiable rendering (``analysis.localise``).

The scene is a Y of analytic capsules (a trachea dividing into two main
bronchi), baked into the renderer's grid, seen by a 16 x 16 camera from the
trachea looking at the carina. The frame's gradient in the pose is checked
against central finite differences of the rendered loss, and both
minimisers must bring the pose back from offsets of 3 mm and 10 degrees.
Compilation dominates: one ``localise`` program per method, the gradient and
the loss, each compiled once in this module.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbroncho.airways.sdf import Capsules
from jaxbroncho.analysis import (
    LocaliseConfig,
    localise,
    offset_pose,
    pose_error,
    rotation_from_vector,
)
from jaxbroncho.analysis.localise import _spd_solve, blur, pose_of
from jaxbroncho.render import AnalyticField, CameraConfig, bake_render_grid, look_at, render

CAM = CameraConfig(width=16, height=16)
# Trachea (radius 8 mm) down -z to the carina at z = -60 mm, then two bronchi
# (6 and 5 mm) that leave at different angles, so the view has no symmetry.
CAPS = Capsules(
    a=np.asarray([[[0.0, 0.0, 0.01]], [[0.0, 0.0, -0.06]], [[0.0, 0.0, -0.06]]]),
    b=np.asarray([[[0.0, 0.0, -0.06]], [[0.03, 0.005, -0.09]], [[-0.02, -0.01, -0.1]]]),
    ra=np.asarray([[8e-3], [6e-3], [5e-3]]), rb=np.asarray([[8e-3], [6e-3], [5e-3]]),
    k=np.full((3,), 2e-3))
TRUE_POSITION = np.asarray([1.0e-3, -0.5e-3, -0.03], np.float32)
OFFSET_MM, OFFSET_DEG = 3.0, 10.0


@pytest.fixture(scope="module")
def scene():
    """(render field, true position (3,), true rotation (3, 3), observed frame (16, 16, 3))."""
    field = bake_render_grid(AnalyticField(CAPS, jnp.float32(0.02)),
                             np.asarray([-0.04, -0.03, -0.12]), np.asarray([0.05, 0.03, 0.02]),
                             layout="cells", progress=False)
    p = jnp.asarray(TRUE_POSITION)
    rot = look_at(p, jnp.asarray([0.004, 0.0, -0.06]), jnp.asarray([0.0, 1.0, 0.0]))
    frame = jax.jit(lambda p, r: render(CAM, field, p, r)[0])(p, rot)
    return field, p, rot, frame


def test_rotation_vector_and_pose_error_by_hand():
    quarter = np.asarray(rotation_from_vector(jnp.asarray([0.0, 0.0, np.pi / 2])))
    np.testing.assert_allclose(quarter, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    # Near zero the series: d exp([w]x) / dw_k at 0 is the generator of axis k.
    gen = jax.jacfwd(rotation_from_vector)(jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(gen[:, :, 2]), [[0, -1, 0], [1, 0, 0], [0, 0, 0]])
    small = np.asarray(rotation_from_vector(jnp.asarray([1e-4, -2e-4, 3e-4])))
    np.testing.assert_allclose(small.T @ small, np.eye(3), atol=1e-6)
    p, r = jnp.zeros(3), jnp.eye(3)
    q, s = offset_pose(p, r, 3e-3, 10.0, jax.random.key(0))
    dist, ang = pose_error(q, s, p, r)
    assert float(dist) == pytest.approx(3e-3, rel=1e-5)
    assert float(ang) == pytest.approx(10.0, rel=1e-4)
    # Accurate near zero, where arccos((trace - 1) / 2) would read 0 in float32.
    tiny = rotation_from_vector(jnp.asarray([0.0, 1e-4, 0.0]))
    assert float(pose_error(p, tiny, p, r)[1]) == pytest.approx(np.degrees(1e-4), rel=1e-3)


def test_small_cholesky_solve_and_blur_by_hand():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(6, 6))
    a = m @ m.T + 0.1 * np.eye(6)
    b = rng.normal(size=6)
    x = np.asarray(_spd_solve(jnp.asarray(a), jnp.asarray(b)))
    np.testing.assert_allclose(a @ x, b, atol=1e-4)
    # A delta blurred by sigma = 1 px, away from the edges: the Gaussian
    # 1 : e^-1/2 : e^-2 : e^-9/2, cut at 3 sigma and normalised, in each direction.
    img = jnp.zeros((15, 15, 1)).at[7, 7, 0].set(1.0)
    out = np.asarray(blur(img, jnp.float32(1.0)))[..., 0]
    g = np.exp(-0.5 * np.arange(-3, 4) ** 2)
    g /= g.sum()
    np.testing.assert_allclose(out[7, 4:11], g[3] * g, rtol=1e-5)
    np.testing.assert_allclose(out[4:11, 7], g[3] * g, rtol=1e-5)
    assert out.sum() == pytest.approx(1.0, rel=1e-5)
    # Near an edge the kernel is renormalised over the pixels it covers.
    edge = np.asarray(blur(jnp.ones((15, 15, 1)), jnp.float32(2.0)))
    np.testing.assert_allclose(edge, 1.0, rtol=1e-5)


def test_frame_gradient_in_the_pose_matches_finite_differences(scene):
    field, p, rot, frame = scene
    start = offset_pose(p, rot, 1e-3, 3.0, jax.random.key(5))
    settings = LocaliseConfig()

    def loss(q):
        pos, r = pose_of(q, *start, settings)
        img = render(CAM, field, pos, r)[0]
        return jnp.mean((blur(img, 1.5) - blur(frame, 1.5)) ** 2)

    grad = np.asarray(jax.jit(jax.grad(loss))(jnp.zeros(6)))
    f = jax.jit(loss)
    h = 0.1  # mm and degrees; float32 rendering makes smaller steps noisy
    fd = np.asarray([(f(h * e) - f(-h * e)) / (2 * h) for e in jnp.eye(6)])
    assert np.abs(grad).max() > 0.0
    np.testing.assert_allclose(grad, fd, atol=0.03 * np.abs(grad).max())


def _recover(scene, settings, seeds=(0, 1)):
    """[(start error, end error, result)] of ``localise`` from offsets of 3 mm and 10
    degrees; errors are (mm, degrees)."""
    field, p, rot, frame = scene
    run = jax.jit(lambda o, q, r: localise(CAM, field, o, q, r, settings))
    out = []
    for seed in seeds:
        start = offset_pose(p, rot, OFFSET_MM * 1e-3, OFFSET_DEG, jax.random.key(seed))
        res = run(frame, *start)
        d0, a0 = pose_error(*start, p, rot)
        d1, a1 = pose_error(res.position, res.rotation, p, rot)
        out.append(((1e3 * float(d0), float(a0)), (1e3 * float(d1), float(a1)), res))
    return out


def test_gauss_newton_recovers_the_pose_within_1mm_and_3_degrees(scene):
    for start, end, res in _recover(scene, LocaliseConfig(steps=30)):
        assert start == pytest.approx((OFFSET_MM, OFFSET_DEG), rel=1e-4)
        assert end[0] < 1.0 and end[1] < 3.0, end
        assert float(res.loss[-1]) < 1e-3 * float(res.loss[0])
        np.testing.assert_array_equal(np.asarray(res.params[0]), np.zeros(6))
        assert res.params.shape == (31, 6) and res.sigma[0] == 3.0 and res.sigma[-1] < 0.31


def test_adam_descends_towards_the_pose(scene):
    """Plain gradient descent goes the right way but, in the valley where a sideways
    move and a turn look alike, more slowly than Gauss-Newton (docs/analysis.md)."""
    for _, end, res in _recover(scene, LocaliseConfig(method="adam", steps=200)):
        assert end[0] < 0.5 * OFFSET_MM and end[1] < 0.7 * OFFSET_DEG, end
        assert float(res.loss[-1]) < 0.1 * float(res.loss[0])


def test_bad_input_is_refused_before_tracing(scene):
    field, p, rot, frame = scene
    with pytest.raises(ValueError, match="method 'newton' unknown"):
        LocaliseConfig(method="newton")
    with pytest.raises(ValueError, match="blur_min_px"):
        LocaliseConfig(blur_px=1.0, blur_min_px=2.0)
    with pytest.raises(ValueError, match="observed must have shape"):
        localise(CAM, field, frame[:8], p, rot)
    with pytest.raises(ValueError, match="values in"):
        localise(CAM, field, frame * jnp.nan, p, rot)
    with pytest.raises(ValueError, match="rotation0 must be a rotation"):
        localise(CAM, field, frame, p, 2.0 * rot)
    with pytest.raises(ValueError, match="position0 must be finite"):
        localise(CAM, field, frame, p * jnp.inf, rot)
