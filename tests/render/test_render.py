"""The endoscope camera against closed forms: a straight tube, the light's falloff.

Tiny images (8x8 to 16x16) and one baked tube keep the file fast.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbroncho.airways.sdf import Capsules, bake_capsules
from jaxbroncho.render import (
    AnalyticField,
    CameraConfig,
    OverlayConfig,
    Polyline,
    ShadingConfig,
    bake_render_grid,
    camera_rays,
    look_at,
    project,
    render,
    render_depth,
    trace_image,
)
from jaxbroncho.render.shade import radiance

R = 6e-3  # tube radius, metres
TOP, BOTTOM = 0.0, -0.08  # tube axis ends (z), metres; the axis is x = y = 0
CAPS = Capsules(
    a=jnp.array([[[0.0, 0.0, TOP]]]), b=jnp.array([[[0.0, 0.0, BOTTOM]]]),
    ra=jnp.array([[R]]), rb=jnp.array([[R]]), k=jnp.array([1e-3]),
)
CFG = CameraConfig(width=16, height=16, fov_deg=100.0)


@pytest.fixture(scope="module")
def grid():
    return bake_capsules(CAPS, spacing=0.5e-3, band=3e-3)


@pytest.fixture(scope="module")
def fast(grid):
    lo, hi = grid.bounds
    return bake_render_grid(AnalyticField(CAPS, jnp.float32(0.02)), lo, hi)


def sideways_pose(offset=(1.5e-3, -1.0e-3)):
    """Camera off the axis, mid-tube, looking at the wall obliquely (never at a cap)."""
    pos = jnp.array([offset[0], offset[1], -0.04])
    rot = look_at(pos, pos + jnp.array([1.0, 0.4, -0.3]), jnp.array([0.0, 0.0, 1.0]))
    return pos, rot


def cylinder_depth(cfg, pos, rot):
    """Analytic z-depth of every pixel's ray to the infinite cylinder x^2 + y^2 = R^2."""
    d = np.asarray(camera_rays(cfg, rot), np.float64)
    o = np.asarray(pos, np.float64)
    a = d[..., 0] ** 2 + d[..., 1] ** 2
    b = 2 * (o[0] * d[..., 0] + o[1] * d[..., 1])
    c = o[0] ** 2 + o[1] ** 2 - R**2
    return (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match="width"):
        CameraConfig(width=0)
    with pytest.raises(ValueError, match="fov_deg"):
        CameraConfig(fov_deg=180.0)
    with pytest.raises(ValueError, match="near"):
        CameraConfig(near=0.2, far=0.1)
    with pytest.raises(ValueError, match="cone_tile"):
        CameraConfig(width=30, height=30, cone_tile=4)
    with pytest.raises(ValueError, match="gamma"):
        ShadingConfig(gamma=0.0)
    with pytest.raises(ValueError, match="width_px"):
        OverlayConfig(width_px=0.0)


def test_project_inverts_the_pixel_rays():
    pos, rot = sideways_pose()
    rays = camera_rays(CFG, rot)
    for i, j in [(0, 0), (3, 11), (15, 15)]:
        uv, z = project(CFG, pos, rot, pos + 0.01 * rays[i, j])
        np.testing.assert_allclose(np.asarray(uv), [i + 0.5, j + 0.5], atol=1e-3)
        np.testing.assert_allclose(float(z), 0.01, rtol=1e-5)
    # Column 2 of the rotation is the viewing direction, column 0 the image's right.
    np.testing.assert_allclose(np.asarray(rays[8, 8] / jnp.linalg.norm(rays[8, 8])),
                               np.asarray(rot[:, 2]), atol=0.1)
    assert float(jnp.dot(rays[8, 15] - rays[8, 0], rot[:, 0])) > 0


@pytest.mark.parametrize("which", ["grid", "fast"])
def test_depth_in_a_straight_tube_matches_the_cylinder(which, grid, fast):
    field = {"grid": grid, "fast": fast}[which]
    pos, rot = sideways_pose()
    depth = np.asarray(jax.jit(lambda p, r: render_depth(CFG, field, p, r))(pos, rot))
    want = cylinder_depth(CFG, pos, rot)
    assert np.all(want < CFG.far)
    err = np.abs(depth - want)
    assert np.median(err) < 0.05e-3, np.median(err)
    assert np.percentile(err, 95) < 0.2e-3
    assert np.all(depth < CFG.far)  # every ray hits


def test_far_lumen_is_a_dark_miss(fast):
    # On the axis, looking down the tube: the centre rays leave through the far plane.
    cfg = dataclasses.replace(CFG, far=0.02)
    pos = jnp.array([0.0, 0.0, -0.01])
    rot = look_at(pos, pos + jnp.array([0.0, 0.0, -1.0]), jnp.array([0.0, 1.0, 0.0]))
    rgb, depth = jax.jit(lambda p, r: render(cfg, fast, p, r))(pos, rot)
    assert float(depth[8, 8]) == pytest.approx(cfg.far)
    assert np.all(np.asarray(rgb[7:9, 7:9]) == 0.0)
    assert float(depth[0, 0]) < cfg.far  # the corners see the wall


def test_light_falls_off_with_inverse_square():
    cfg = ShadingConfig(vessel_width=0.0)
    p = jnp.array([0.001, 0.002, 0.003])
    n = jnp.array([0.0, 0.0, 1.0])
    view = -n
    near, far_ = radiance(cfg, p, n, view, 0.005), radiance(cfg, p, n, view, 0.010)
    np.testing.assert_allclose(np.asarray(far_ / near), 0.25, rtol=1e-5)
    # Lambert: the diffuse part follows the cosine; the highlight is sharper.
    tilted = jnp.array([0.0, jnp.sin(0.5), jnp.cos(0.5)])
    no_spec = dataclasses.replace(cfg, specular=0.0)
    ratio = radiance(no_spec, p, tilted, view, 0.005) / radiance(no_spec, p, n, view, 0.005)
    np.testing.assert_allclose(np.asarray(ratio), np.cos(0.5), rtol=1e-5)


def test_rendered_wall_darkens_with_distance(fast):
    # Facing the bottom cap from two distances along the axis.
    look = jnp.array([0.0, 0.0, -1.0])
    up = jnp.array([0.0, 1.0, 0.0])
    shading = ShadingConfig(vessel_width=0.0, gamma=1.0, vignetting=0.0)

    def centre(z):
        pos = jnp.array([0.0, 0.0, z])
        rgb, _ = render(CFG, fast, pos, look_at(pos, pos + look, up), shading)
        return rgb[7:9, 7:9].mean()

    cap = BOTTOM - R  # the cap's pole
    near, far_ = centre(cap + 0.008), centre(cap + 0.016)
    assert float(far_) < float(near) * 0.5  # inverse square (under a soft tone curve)


def test_jit_vmap_grad_are_finite(fast):
    cfg = CameraConfig(width=8, height=8, fov_deg=100.0)
    pos, rot = sideways_pose()
    poses = jnp.stack([pos, pos + 1e-3]), jnp.stack([rot, rot])
    rgb, depth = jax.jit(jax.vmap(lambda p, r: render(cfg, fast, p, r)))(*poses)
    assert rgb.shape == (2, 8, 8, 3) and depth.shape == (2, 8, 8)
    assert np.all(np.isfinite(np.asarray(rgb))) and float(rgb.min()) >= 0.0
    assert float(rgb.max()) <= 1.0

    def loss(p, r):
        rgb, depth = render(cfg, fast, p, r)
        return rgb.mean() + depth.mean()

    gp, gr = jax.jit(jax.grad(loss, argnums=(0, 1)))(pos, rot)
    assert np.all(np.isfinite(np.asarray(gp))) and np.all(np.isfinite(np.asarray(gr)))
    assert float(jnp.abs(gp).max()) > 0.0


def test_depth_gradient_matches_finite_differences(fast):
    cfg = CameraConfig(width=8, height=8, fov_deg=100.0)
    pos, rot = sideways_pose()

    def depth_sum(p):
        return render_depth(cfg, fast, p, rot).sum()

    g = jax.jit(jax.grad(depth_sum))(pos)
    f = jax.jit(depth_sum)
    h = 2e-5
    fd = np.array([(f(pos + h * e) - f(pos - h * e)) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(np.asarray(g), fd, rtol=0.05, atol=0.05)


def test_centerline_overlay_is_drawn_and_occluded(fast):
    pos = jnp.array([0.0, 0.0, -0.01])
    rot = look_at(pos, pos + jnp.array([0.0, 0.0, -1.0]), jnp.array([0.0, 1.0, 0.0]))
    cfg = dataclasses.replace(CFG, far=0.03)
    axis = np.stack([np.full(8, 2e-3), np.zeros(8), np.linspace(-0.012, -0.07, 8)], 1)
    line = Polyline.of(axis)
    plain, _ = render(cfg, fast, pos, rot)
    drawn, _ = render(cfg, fast, pos, rot, centerline=line)
    green = np.asarray(drawn[..., 1] - drawn[..., 0])
    assert green.max() > 0.5 and np.abs(np.asarray(plain[..., 1] - plain[..., 0])).max() < 0.5
    # A line behind the wall (outside the tube) is hidden by the depth test.
    outside = Polyline.of(axis + np.array([0.02, 0.0, 0.0]))
    hidden, _ = render(cfg, fast, pos, rot, centerline=outside)
    np.testing.assert_allclose(np.asarray(hidden), np.asarray(plain), atol=1e-6)
    # Points behind the camera are clipped, not wrapped into the image.
    behind = Polyline.of(np.stack([np.zeros(2), np.zeros(2), [0.0, 0.02]], 1))
    clipped, _ = render(cfg, fast, pos, rot, centerline=behind)
    np.testing.assert_allclose(np.asarray(clipped), np.asarray(plain), atol=1e-6)


def test_hit_mask_and_normals(fast):
    pos, rot = sideways_pose()
    hit = trace_image(CFG, fast, pos, rot)
    assert bool(hit.hit.all()) and bool(hit.converged.all())
    n = np.asarray(hit.normal)
    p = np.asarray(hit.point)
    radial = -p[..., :2] / np.linalg.norm(p[..., :2], axis=-1, keepdims=True)
    cos = np.sum(n[..., :2] * radial, -1)  # wall normals face the axis
    assert np.median(cos) > 0.99


def test_render_grid_layouts_agree_and_follow_the_field():
    # Both layouts store the same float16 samples, read by different index
    # arithmetic; both must give the same trilinear field, close to the source.
    field = AnalyticField(CAPS, jnp.float32(0.02))
    lo, hi = np.array([-8e-3, -8e-3, -0.05]), np.array([8e-3, 8e-3, -0.03])
    cells = bake_render_grid(field, lo, hi, layout="cells")
    pool = bake_render_grid(field, lo, hi, layout="pool")
    rng = np.random.default_rng(0)
    r = rng.uniform(R - 2e-3, R + 1e-3, 256)  # near the wall (the axis is a kink)
    a = rng.uniform(0.0, 2 * np.pi, 256)
    pts = jnp.asarray(np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(-0.048, -0.032, 256)], 1),
                      jnp.float32)
    dc = jax.jit(jax.vmap(cells.distance))(pts)
    dp = jax.jit(jax.vmap(pool.distance))(pts)
    np.testing.assert_allclose(np.asarray(dc), np.asarray(dp), atol=1e-9)
    exact = np.asarray(jax.vmap(field.distance)(pts))
    assert np.abs(np.asarray(dc) - exact).max() < 0.05e-3
    # The one-read gradient path gives the same value, and its gradient is the
    # interpolant's own (autodiff of the eight-read path).
    d1, g1 = jax.jit(jax.vmap(cells.distance_and_gradient))(pts)
    np.testing.assert_allclose(np.asarray(d1), np.asarray(dc), atol=1e-9)
    g_ad = jax.jit(jax.vmap(jax.grad(cells.distance)))(pts)
    np.testing.assert_allclose(np.asarray(g1), np.asarray(g_ad), atol=1e-4)


def test_value_noise_is_the_lattice_hash_at_lattice_points():
    from jaxbroncho.render.shade import value_noise

    def mix(h):  # the 32-bit finaliser, in numpy
        m = np.uint64(0xFFFFFFFF)
        h = h ^ (h >> np.uint64(16))
        h = (h * np.uint64(0x7FEB352D)) & m
        h = h ^ (h >> np.uint64(15))
        h = (h * np.uint64(0x846CA68B)) & m
        h = h ^ (h >> np.uint64(16))
        return float(h >> np.uint64(8)) / (1 << 24)

    mul = [0x8DA6B343, 0xD8163841, 0xCB1AB31F]
    for i in [(0, 0, 0), (1, -2, 3), (-7, 5, 11), (40, 41, -42)]:
        h = np.uint64(0)
        for k in range(3):
            h ^= np.uint64((i[k] * mul[k]) & 0xFFFFFFFF)
        got = float(value_noise(jnp.asarray(i, jnp.float32)))
        assert got == pytest.approx(mix(h), abs=1e-6)
    # Between lattice points it stays in [0, 1] and is continuous.
    x = jnp.linspace(-3.0, 3.0, 601)
    v = np.asarray(jax.vmap(lambda t: value_noise(jnp.stack([t, 0.3 * t, 0.7 - t])))(x))
    assert v.min() >= 0.0 and v.max() <= 1.0
    assert np.abs(np.diff(v)).max() < 0.05
