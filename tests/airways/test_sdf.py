"""SDF sign, accuracy (analytic vs exact tube distance, grid vs analytic), gradients."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbroncho.airways import (
    Capsules,
    analytic_distance,
    bake_capsules,
    combine_grids,
    grid_distance,
    grid_distance_and_gradient,
    pad_grids,
)
from jaxbroncho.airways.checks import grid_error_samples, grid_max_error
from jaxbroncho.airways.sdf import BRICK


def straight_tube(radius=4e-3, length=40e-3):
    return Capsules(
        a=jnp.array([[[0.0, 0.0, 0.0]]]),
        b=jnp.array([[[0.0, 0.0, -length]]]),
        ra=jnp.array([[radius]]),
        rb=jnp.array([[radius]]),
        k=jnp.array([1e-3]),
    )


def test_sign_convention_and_exact_tube_distance():
    caps = straight_tube()
    f = jax.vmap(lambda p: analytic_distance(caps, p))
    rho = np.array([0.0, 1.0, 2.0, 3.5, 4.0, 5.0, 7.0]) * 1e-3
    p = np.stack([rho, np.zeros_like(rho), np.full_like(rho, -20e-3)], 1)
    d = np.asarray(f(jnp.asarray(p)))
    assert d[0] < 0 and d[4] == pytest.approx(0.0, abs=1e-7) and d[-1] > 0
    # Exact distance (rho - r) outside the 0.5 mm core.
    np.testing.assert_allclose(d[1:], rho[1:] - 4e-3, atol=1e-7)


def test_grid_matches_analytic_on_a_tree(small_airway):
    err = grid_max_error(small_airway, n=40_000, within=float(small_airway.grid.band))
    assert err <= 0.05e-3


def test_gradient_unit_near_wall_under_jit_and_vmap(small_airway):
    grid = small_airway.grid
    p = jnp.asarray(grid_error_samples(small_airway.tree, 4000, 1e-3, seed=3))
    d, g = jax.jit(jax.vmap(lambda q: grid_distance_and_gradient(grid, q)))(p)
    d0 = jax.jit(jax.vmap(lambda q: grid_distance(grid, q)))(p)
    np.testing.assert_allclose(d, d0, atol=1e-9)
    near = np.abs(np.asarray(d)) < 0.3e-3
    norm = np.linalg.norm(np.asarray(g), axis=1)[near]
    assert near.sum() > 100
    assert np.all(np.isfinite(norm))
    # Unit length along the walls; the smooth union lowers it where branches
    # blend at junctions (a smooth minimum is no exact distance there).
    assert np.median(np.abs(norm - 1.0)) < 0.02
    assert np.percentile(np.abs(norm - 1.0), 90) < 0.1
    assert norm.min() > 0.3 and norm.max() < 1.2


def test_gradient_is_unit_at_a_tube_wall():
    grid = bake_capsules(straight_tube(), spacing=0.25e-3, band=2e-3)
    ang = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    p = np.stack([4e-3 * np.cos(ang), 4e-3 * np.sin(ang), np.full_like(ang, -20e-3)], 1)
    d, g = jax.vmap(lambda q: grid_distance_and_gradient(grid, q))(jnp.asarray(p, jnp.float32))
    np.testing.assert_allclose(np.asarray(d), 0.0, atol=0.02e-3)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(g), axis=1), 1.0, atol=0.02)
    radial = np.sum(np.asarray(g) * p / 4e-3, axis=1)  # points into the tissue
    assert radial.min() > 0.98


def test_grad_of_lookup_matches_analytic_gradient_and_fd(small_airway):
    grid = small_airway.grid
    p = jnp.asarray(grid_error_samples(small_airway.tree, 256, 1e-3, seed=4))
    auto = jax.vmap(jax.grad(lambda q: grid_distance(grid, q)))(p)
    _, g = jax.vmap(lambda q: grid_distance_and_gradient(grid, q))(p)
    np.testing.assert_allclose(auto, g, atol=1e-4)
    # Central finite differences of the analytic field agree with its autodiff gradient.
    caps = small_airway.caps
    fa = jax.vmap(lambda q: analytic_distance(caps, q))
    ga = np.asarray(jax.vmap(jax.grad(lambda q: analytic_distance(caps, q)))(p))
    eps = 1e-6
    fd = np.stack(
        [
            (np.asarray(fa(p + eps * e)) - np.asarray(fa(p - eps * e))) / (2 * eps)
            for e in np.eye(3, dtype=np.float32)
        ],
        1,
    )
    assert np.all(np.isfinite(ga))
    assert np.median(np.abs(fd - ga)) < 1e-2


def test_far_outside_reads_far():
    caps = straight_tube()
    grid = bake_capsules(caps, spacing=0.5e-3, band=2e-3)
    d = grid_distance(grid, jnp.array([0.5, 0.5, 0.5]))
    assert float(d) == pytest.approx(float(grid.far))
    _, g = grid_distance_and_gradient(grid, jnp.array([0.05, 0.0, -0.02]))
    assert np.all(np.asarray(g) == 0.0)


def test_combined_grids_read_each_anatomy_at_its_shift():
    """Two anatomies side by side: each reads exactly its own grid, moved by
    its shift; the gap between them reads far; mismatched grids are refused."""
    tube = bake_capsules(straight_tube(), spacing=0.5e-3, band=2e-3)
    bent = Capsules(
        a=jnp.array([[[0.0, 0.0, 0.0], [0.0, 0.0, -20e-3]]]),
        b=jnp.array([[[0.0, 0.0, -20e-3], [15e-3, 5e-3, -35e-3]]]),
        ra=jnp.array([[3e-3, 3e-3]]),
        rb=jnp.array([[3e-3, 2.5e-3]]),
        k=jnp.array([1e-3]),
    )
    other = bake_capsules(bent, spacing=0.5e-3, band=2e-3)
    grid, shifts = combine_grids([tube, other])
    assert shifts.shape == (2, 3) and np.all(shifts[0] == 0) and shifts[1][0] > 0
    assert grid.num_bricks == tube.num_bricks + other.num_bricks
    rng = np.random.default_rng(0)
    look = jax.jit(jax.vmap(lambda g, p: grid_distance_and_gradient(g, p), (None, 0)))
    for k, (g, caps) in enumerate(((tube, straight_tube()), (other, bent))):
        ends = np.concatenate([np.asarray(x).reshape(-1, 3) for x in (caps.a, caps.b)])
        p = rng.uniform(ends.min(0) - 5e-3, ends.max(0) + 5e-3, (2000, 3))
        d0, g0 = look(g, jnp.asarray(p, jnp.float32))
        d1, g1 = look(grid, jnp.asarray(p + shifts[k], jnp.float32))
        assert np.mean(np.asarray(d0) < 0) > 0.05  # some samples in the lumen
        np.testing.assert_allclose(np.asarray(d1), np.asarray(d0), atol=2e-6)
        np.testing.assert_allclose(np.asarray(g1), np.asarray(g0), atol=2e-3)
    # Midway between the slots (in the gap brick row) is far from both.
    gap_x = tube.bounds[1][0] + 0.5 * 2 * BRICK * 0.5e-3
    assert float(grid_distance(grid, jnp.array([gap_x, 0.0, -20e-3]))) == pytest.approx(
        float(grid.far)
    )
    finer = bake_capsules(straight_tube(), spacing=0.25e-3, band=2e-3)
    with pytest.raises(ValueError, match="spacing"):
        combine_grids([tube, finer])
    with pytest.raises(ValueError, match="at least one"):
        combine_grids([])


def test_padded_grids_share_shapes_and_read_as_before():
    """``pad_grids``: one set of array shapes (so one compiled program), the same field
    at every point of each grid's own box and beyond it; mixed dtypes are refused."""
    short = bake_capsules(straight_tube(length=20e-3), spacing=0.5e-3, band=2e-3)
    wide = bake_capsules(straight_tube(radius=6e-3), spacing=0.5e-3, band=2e-3)
    padded = pad_grids([short, wide])
    shapes = [jax.tree.map(np.shape, g) for g in padded]
    assert shapes[0] == shapes[1]
    assert padded[0].table.shape == tuple(np.maximum(short.table.shape, wide.table.shape))
    look = jax.jit(jax.vmap(grid_distance_and_gradient, (None, 0)))
    rng = np.random.default_rng(1)
    p = jnp.asarray(rng.uniform([-0.02, -0.02, -0.06], [0.02, 0.02, 0.01], (3000, 3)),
                    jnp.float32)
    for g, q in zip((short, wide), padded, strict=True):
        (d0, g0), (d1, g1) = look(g, p), look(q, p)
        assert np.mean(np.asarray(d0) < 0) > 0.005  # some samples in the lumen
        np.testing.assert_array_equal(np.asarray(d1), np.asarray(d0))
        np.testing.assert_array_equal(np.asarray(g1), np.asarray(g0))
    with pytest.raises(ValueError, match="at least one"):
        pad_grids([])
    with pytest.raises(ValueError, match="dtype"):
        pad_grids([short, short.replace(pool=short.pool.astype(jnp.float16))])


def test_grid_cache_saves_through_a_temporary_of_its_own(small_airway, tmp_path, monkeypatch):
    """A baked grid saved to the cache loads back equal, through a temporary
    file named for the saving process: two processes baking the same airway
    at once (parallel test workers, two jobs) never write one temporary, and
    nothing temporary is left behind."""
    from jaxbroncho.airways import airway

    path = tmp_path / "airways" / "test-small-0123456789abcdef.npz"
    written, savez = [], np.savez

    def record(file, **arrays):
        written.append(Path(file).name)
        savez(file, **arrays)

    monkeypatch.setattr(airway.np, "savez", record)
    for pid in (1001, 1002):  # two processes, one after the other
        monkeypatch.setattr(airway.os, "getpid", lambda pid=pid: pid)
        airway._save_grid(path, small_airway.grid)
    assert len(set(written)) == 2 and path.name not in written
    loaded = airway._load_grid(path)
    assert loaded is not None
    for name in ("origin", "spacing", "table", "subtable", "pool", "far", "band"):
        np.testing.assert_array_equal(np.asarray(getattr(loaded, name)),
                                      np.asarray(getattr(small_airway.grid, name)))
    assert [p.name for p in path.parent.iterdir()] == [path.name]
