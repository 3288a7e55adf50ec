"""Independent checks of a grown tree: intersections, angles, morphometry.

These re-derive properties from the finished ``AirwayTree`` alone (not from
the generator's bookkeeping), for reports and tests.
"""

from __future__ import annotations

import numpy as np

from jaxbroncho.airways.config import WEIBEL_DIAMETER
from jaxbroncho.airways.geometry import segment_segment_distance, trimmed_polyline
from jaxbroncho.airways.tree import AirwayTree


def _related(parent: np.ndarray) -> set[tuple[int, int]]:
    """Pairs that legitimately touch: parent-child and siblings."""
    pairs = set()
    for c, p in enumerate(parent):
        if p >= 0:
            pairs.add((min(c, p), max(c, p)))
    for p in set(parent.tolist()) - {-1}:
        kids = np.flatnonzero(parent == p)
        for i in kids:
            for j in kids:
                if i < j:
                    pairs.add((int(i), int(j)))
    return pairs


def self_intersections(tree: AirwayTree) -> int:
    """Number of branch pairs whose tubes overlap, other than at their own junction.

    Every pair that is not parent-child or siblings is tested: two branches
    intersect if their centerlines come closer than the sum of their radii.
    The first part of each branch (inside its parent's junction, one parent
    radius plus its own) is left out of its tests.
    """
    pts = np.asarray(tree.points, np.float64)
    rad = np.asarray(tree.radius, np.float64)
    parent = np.asarray(tree.parent)
    nb = len(pts)
    a_list, b_list, r_list, own = [], [], [], []
    for i in range(nb):
        p = pts[i]
        if parent[i] >= 0:
            p = trimmed_polyline(p, rad[parent[i]].max() + rad[i].max())
        a_list.append(p[:-1])
        b_list.append(p[1:])
        r_list.append(np.maximum(rad[i, :-1], rad[i, 1:]))
        own.append(np.full(len(p) - 1, i))
    a, b = np.concatenate(a_list), np.concatenate(b_list)
    r, own = np.concatenate(r_list), np.concatenate(own)
    related = _related(parent)
    hits = set()
    for s in range(len(a)):
        d = segment_segment_distance(a[s], b[s], a, b)
        close = np.flatnonzero((d < r[s] + r) & (own != own[s]))
        for t in close:
            pair = (int(min(own[s], own[t])), int(max(own[s], own[t])))
            if pair not in related:
                hits.add(pair)
    return len(hits)


def by_generation(values: np.ndarray, generation: np.ndarray, upto: int) -> list[float | None]:
    """Mean of ``values`` per generation 0..upto (None where a generation is empty)."""
    return [
        float(values[generation == g].mean()) if np.any(generation == g) else None
        for g in range(upto + 1)
    ]


def weibel_diameter_error(tree: AirwayTree, upto: int = 6) -> float:
    """Mean absolute relative error of mean diameters vs Weibel, generations 0..upto."""
    d = 2.0 * np.asarray(tree.radius)[:, 0]
    means = by_generation(d, np.asarray(tree.generation), upto)
    errs = [abs(m / WEIBEL_DIAMETER[g] - 1.0) for g, m in enumerate(means) if m is not None]
    return float(np.mean(errs))


def branching_angles(tree: AirwayTree) -> np.ndarray:
    """(nb,) angle between each branch's chord and its parent's, degrees (nan for trachea)."""
    pts = np.asarray(tree.points, np.float64)
    chord = pts[:, -1] - pts[:, 0]
    chord /= np.linalg.norm(chord, axis=1, keepdims=True)
    parent = np.asarray(tree.parent)
    out = np.full(len(pts), np.nan)
    has = parent >= 0
    cos = np.sum(chord[has] * chord[parent[has]], axis=1)
    out[has] = np.degrees(np.arccos(np.clip(cos, -1, 1)))
    return out


def plane_rotations(tree: AirwayTree) -> np.ndarray:
    """Angles between successive branching planes (parent's and own), degrees."""
    pts = np.asarray(tree.points, np.float64)
    chord = pts[:, -1] - pts[:, 0]
    children = np.asarray(tree.children)
    parent = np.asarray(tree.parent)

    def normal(i):
        c = children[i]
        if np.any(c < 0):
            return None
        n = np.cross(chord[c[0]], chord[c[1]])
        norm = np.linalg.norm(n)
        return n / norm if norm > 1e-12 else None

    out = []
    for i in range(len(pts)):
        if parent[i] < 0:
            continue
        n0, n1 = normal(parent[i]), normal(i)
        if n0 is None or n1 is None:
            continue
        out.append(np.degrees(np.arccos(np.clip(abs(n0 @ n1), 0, 1))))
    return np.asarray(out)


def grid_error_samples(tree: AirwayTree, n: int, within: float, seed: int = 0) -> np.ndarray:
    """(n, 3) random points around random branches, up to ``within`` outside the wall.

    Each point lies at a uniform position along a random branch's chord, in a
    random direction, at a radial distance uniform in [0, r + within].
    """
    rng = np.random.default_rng(seed)
    pts = np.asarray(tree.points, np.float64)
    rad = np.asarray(tree.radius, np.float64)
    bi = rng.integers(0, len(pts), n)
    t = rng.uniform(0.0, 1.0, n)
    base = pts[bi, 0] + t[:, None] * (pts[bi, -1] - pts[bi, 0])
    off = rng.normal(size=(n, 3))
    off /= np.linalg.norm(off, axis=1, keepdims=True)
    dist = rng.uniform(0.0, 1.0, n) * (rad[bi, 0] + within)
    return (base + off * dist[:, None]).astype(np.float32)


def grid_max_error(airway, n: int = 200_000, within: float = 5e-3, seed: int = 0) -> float:
    """Max |grid - analytic| SDF (metres) over random samples within ``within`` of the wall."""
    import jax
    import jax.numpy as jnp

    from jaxbroncho.airways.sdf import analytic_distance, grid_distance

    p = grid_error_samples(airway.tree, n, within, seed)
    far = float(airway.grid.far)
    exact = jax.jit(jax.vmap(lambda q: analytic_distance(airway.caps, q, far)))
    baked = jax.jit(jax.vmap(lambda q: grid_distance(airway.grid, q)))
    chunks = np.array_split(p, max(1, n // 10_000))
    da = np.concatenate([np.asarray(exact(jnp.asarray(c))) for c in chunks])
    dg = np.concatenate([np.asarray(baked(jnp.asarray(c))) for c in chunks])
    near = np.abs(da) <= within
    return float(np.abs(da - dg)[near].max())
