"""The generator against the anatomy tables (trees only: no baking, fast)."""

import numpy as np
import pytest

from jaxbroncho.airways import LOBES, get_case
from jaxbroncho.airways.checks import (
    branching_angles,
    plane_rotations,
    self_intersections,
    weibel_diameter_error,
)
from jaxbroncho.airways.generator import generate_tree

SEEDS = [1, 7, 42, 1234]


@pytest.fixture(scope="module", params=SEEDS)
def tree(request):
    return generate_tree(get_case("default", seed=request.param))[0]


def test_lobes_and_generations(tree):
    assert tree.lobes_present() == list(LOBES)
    gen, lobe = np.asarray(tree.generation), np.asarray(tree.lobe)
    assert gen.max() == 8
    for lab in range(1, 6):
        assert gen[lobe == lab].max() >= 6


def test_diameters_follow_weibel(tree):
    assert weibel_diameter_error(tree, upto=6) <= 0.15


def test_no_self_intersections(tree):
    assert self_intersections(tree) == 0


def test_branching_geometry_is_anatomical(tree):
    gen = np.asarray(tree.generation)
    ang = branching_angles(tree)[gen >= 2]
    assert 25.0 <= np.nanmean(ang) <= 50.0  # Horsfield: 28-39 degrees
    assert np.mean(plane_rotations(tree)) >= 45.0  # successive planes turn


def test_main_bronchi_asymmetry(tree):
    pts = np.asarray(tree.points)
    rad = np.asarray(tree.radius)
    rmb, lmb = 1, 2  # children of the trachea, right first
    assert pts[rmb, -1, 0] < 0 < pts[lmb, -1, 0]  # right is -x

    def steep(i):
        v = pts[i, -1] - pts[i, 0]
        return np.degrees(np.arccos(-v[2] / np.linalg.norm(v)))

    length = tree.lengths()
    assert length[rmb] < length[lmb]
    assert rad[rmb, 0] > rad[lmb, 0]
    assert steep(rmb) < steep(lmb)


def test_upper_lobe_bronchi_point_up(tree):
    pts = np.asarray(tree.points)
    lobe, gen = np.asarray(tree.lobe), np.asarray(tree.generation)
    for lab in (1, 4):  # RUL, LUL
        lobar = np.flatnonzero((lobe == lab) & (gen == 2))[0]
        v = pts[lobar, -1] - pts[lobar, 0]
        assert v[2] > 0.0


def test_tree_pytree_is_consistent(tree):
    parent, children = np.asarray(tree.parent), np.asarray(tree.children)
    gen = np.asarray(tree.generation)
    pts = np.asarray(tree.points)
    assert parent[0] == -1 and np.all(parent[1:] < np.arange(1, len(parent)))
    for i in range(1, len(parent)):
        assert gen[i] == gen[parent[i]] + 1
        assert i in children[parent[i]]
        np.testing.assert_allclose(pts[i, 0], pts[parent[i], -1], atol=1e-7)


def test_seeds_are_reproducible_and_distinct():
    a = generate_tree(get_case("default", seed=5))[0]
    b = generate_tree(get_case("default", seed=5))[0]
    c = generate_tree(get_case("default", seed=6))[0]
    np.testing.assert_array_equal(np.asarray(a.points), np.asarray(b.points))
    n = min(a.num_branches, c.num_branches)
    assert np.abs(np.asarray(a.points)[:n] - np.asarray(c.points)[:n]).max() > 5e-3


def test_named_cases_differ_in_shape():
    trees = {n: generate_tree(get_case(n))[0] for n in ("default", "case1", "case2", "case3")}
    extent = {n: np.ptp(np.asarray(t.points).reshape(-1, 3), axis=0) for n, t in trees.items()}
    assert extent["case1"][0] < extent["default"][0] < extent["case2"][0]  # smaller / larger
    for t in trees.values():
        assert weibel_diameter_error(t) <= 0.15
